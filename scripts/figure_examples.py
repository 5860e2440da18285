"""Write one example of each figure type that ``teleop reproduce`` does not already put under
``docs/figures/``: the experiment's, the report's and the sweep's (docs/figures.md shows them).

    .venv/bin/python scripts/figure_examples.py                  # into docs/figures/examples/
    .venv/bin/python scripts/figure_examples.py --quick --out /tmp/examples   # seconds, for tests

Each figure is drawn by the code its command runs (``shared.experiment.write``,
``shared.record.report.write_report``, ``shared.sweep.plot``), so the examples are what
``teleop experiment``, ``teleop report`` and ``teleop sweep`` write; only the PNGs are kept.

- ``experiment/``: ``paper-2dof-contact`` (a push into a wall, ``T = 2 s``), long enough to see
  the contact force rise at the slave and reach the master ``T`` later.
- ``report/``: ``teleop report`` of the record of a ``paper-2dof-sine`` experiment, a scenario
  without a wall: its force panel is drawn and titled as the sensor's noise.
- ``sweep/``: ``paper-1dof``, every control law, three delays.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from teleop_lab.shared import experiment, sweep
from teleop_lab.shared.factory import CONTROLLERS
from teleop_lab.shared.record.report import write_report
from teleop_lab.shared.scenario import load

ROOT = Path(__file__).resolve().parents[1]

# (overrides, overrides with --quick) per example; --quick keeps what the figure shows (the
# contact, the missing wall) in about a second of simulated time.
EXPERIMENT = ("paper-2dof-contact", {"duration": 18.0},
              {"duration": 1.0, "operator.start_s": 0.0, "operator.stop_s": 1.0, "channel.delay": 0.05})
REPORT = ("paper-2dof-sine", {"duration": 6.0}, {"duration": 0.5})
SWEEP = ("paper-1dof", {"delays": [0.25, 0.5, 1.0], "controllers": list(CONTROLLERS), "duration": 4.0},
         {"delays": [0.1], "controllers": ["ismc", "pd"], "duration": 1.5})


def _keep_pngs(src: Path, dst: Path) -> list[Path]:
    dst.mkdir(parents=True, exist_ok=True)
    for old in dst.glob("*.png"):
        old.unlink()  # a figure no longer drawn must not linger in the docs
    return [Path(shutil.copy2(p, dst / p.name)) for p in sorted(src.glob("*.png"))]


def write_examples(out: Path, quick: bool = False) -> dict[str, list[Path]]:
    """The three example sets under ``out/experiment``, ``out/report`` and ``out/sweep``."""
    written: dict[str, list[Path]] = {}
    with tempfile.TemporaryDirectory() as tmp_:
        tmp = Path(tmp_)
        name, full, short = EXPERIMENT
        res = experiment.run(scenario=load(name, short if quick else full), keep_messages=True)
        experiment.write(res, tmp / "experiment")
        written["experiment"] = _keep_pngs(tmp / "experiment", out / "experiment")

        name, full, short = REPORT
        res = experiment.run(scenario=load(name, short if quick else full), keep_messages=True)
        experiment.write(res, tmp / "report-run")
        write_report(tmp / "report-run" / "record.mcap", tmp / "report")
        written["report"] = _keep_pngs(tmp / "report", out / "report")

        name, full_grid, short_grid = SWEEP
        grid = short_grid if quick else full_grid
        rows = sweep.run_grid(name, grid["controllers"], grid["delays"], [0], duration=grid["duration"], jobs=1,
                              progress=False)
        (tmp / "sweep").mkdir()
        sweep.plot(rows, tmp / "sweep", sweep.limits(name), name)
        written["sweep"] = _keep_pngs(tmp / "sweep", out / "sweep")
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/figure_examples.py", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "examples",
                    help="folder for experiment/, report/ and sweep/ (default: docs/figures/examples)")
    ap.add_argument("--quick", action="store_true", help="about a second of simulated time per run (tests)")
    args = ap.parse_args(argv)
    written = write_examples(args.out, args.quick)
    for kind, paths in written.items():
        print(f"{kind}: {', '.join(p.name for p in paths)} in {args.out / kind}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
