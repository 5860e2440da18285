"""Run the fuzz targets of this folder, each in its own process, with seeds and bounds.

    .venv/bin/python fuzz/run.py                                  # every target, 20 000 runs each
    .venv/bin/python fuzz/run.py codec --runs 0 --max-time 600    # one target for 10 minutes

A target fails on an uncaught exception (a crash: its input is written to ``--artifacts``), on an
input taking longer than ``--timeout`` seconds (a hang) or on running out of memory. The seed
corpus (valid and nearly valid inputs, built here from the code's own encoders and the built-in
scenarios) is written to a fresh folder each run, since libFuzzer adds what it finds to its corpus
folder. Exit status: 0 if every target ran clean, else 1.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _filled(cls: type, **given: object) -> object:
    """A message with every required field set: vectors to [0, 0], numbers to 1."""
    import msgspec

    values: dict[str, object] = {}
    for f in msgspec.structs.fields(cls):
        if f.required:
            values[f.name] = [0.0, 0.0] if "tuple" in str(f.type) or "Vector" in str(f.type) else 1
    values.update(given)
    return cls(**values)


# Deep nesting overflows recursive parsers (json, tomllib): a length libFuzzer's mutations, growing
# inputs a few bytes at a time, did not reach in 4 million runs, so it is given as a seed.
DEEP_JSON = b'{"delay": ' + b"[" * 1500


def _codec_seeds() -> list[bytes]:
    import msgspec

    from teleop_lab.shared.codec import encode
    from teleop_lab.shared.messages import MasterState, OperatorCommand, SlaveState

    msgs = [_filled(MasterState, t_send=1.5), _filled(SlaveState, t_send=1.5, hold=True),
            OperatorCommand(seq=1, t_send=1.0, kind="sine", amplitude=[1.0, 2.0], frequency_hz=0.5, seed=3),
            OperatorCommand(seq=2, t_send=1.0, kind="coupling", target=[0.1, 0.25]),
            # Nearly valid: a short vector, a NaN, the decoder must name each.
            _filled(MasterState, t_send=1.5, q=[0.0]), _filled(MasterState, t_send=float("nan"))]
    deep = b"\x91" * 3000  # a msgpack array of an array of ... (fixarray of one)
    return [encode(m) for m in msgs] + [msgspec.msgpack.encode([2, 7, 1.5]), b"\x93\x01\x07\xcb", deep]


def _netem_seeds() -> list[bytes]:
    return [json.dumps(s).encode() for s in ({"delay": 0.25}, {"delay": 0.1, "jitter": 0.01, "loss": 0.05, "seed": 7},
                                             {"seed": 2**70}, {"delay": 1e308}, {"loss": 2}, [0.1], {"x": 1})] + [
        b'{"delay": NaN}', b'{"delay": Infinity}', b'{"delay": -0.0}', b"\xff{", DEEP_JSON]


def _scenario_seeds() -> list[bytes]:
    from teleop_lab.shared.scenario import _BUILTIN, builtin_names

    seeds = [(_BUILTIN / f"{name}.toml").read_bytes() for name in builtin_names()]
    return seeds + [b'base = "paper-2dof-sine"\nduration = 2.0\n[channel]\ndelay = 0.1\n',
                    b'base = "paper-2dof-sine"\n[slave]\nK_p = [[1.0, 0.0], [0.0, 1.0]]\n', b'base = "nope"\n',
                    b'base = "paper-2dof-sine"\nchannel = 5\n', b"x = " + b"[" * 1200]


TARGETS: dict[str, tuple[str, Callable[[], list[bytes]]]] = {
    "codec": ("fuzz_codec.py", _codec_seeds),
    "netem_settings": ("fuzz_netem_settings.py", _netem_seeds),
    "scenario": ("fuzz_scenario.py", _scenario_seeds),
}


def seed_corpus(target: str, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, seed in enumerate(TARGETS[target][1]()):
        (folder / f"seed-{i:03d}").write_bytes(seed)
    return folder


def command(target: str, corpus: Path, artifacts: Path, runs: int, max_time: int, timeout: int) -> list[str]:
    """The libFuzzer command line of one target (``runs`` 0: until ``max_time``)."""
    flags = [f"-timeout={timeout}", f"-max_total_time={max_time}", "-rss_limit_mb=2048", "-max_len=4096",
             f"-artifact_prefix={artifacts}/{target}-", "-print_final_stats=1"]
    if runs:
        flags.append(f"-runs={runs}")
    return [sys.executable, str(HERE / TARGETS[target][0]), *flags, str(corpus)]


def run_target(target: str, work: Path, artifacts: Path, runs: int, max_time: int, timeout: int,
               ) -> subprocess.CompletedProcess[str]:
    artifacts.mkdir(parents=True, exist_ok=True)
    corpus = seed_corpus(target, work / f"corpus-{target}")
    cmd = command(target, corpus, artifacts, runs, max_time, timeout)
    # The fuzzer's own bound is max_time; the process gets a margin for start-up (imports).
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=max_time + 120)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("targets", nargs="*", choices=[*TARGETS, []], help="default: all")
    ap.add_argument("--runs", type=int, default=20_000, help="inputs per target (0: until --max-time)")
    ap.add_argument("--max-time", type=int, default=300, help="seconds per target at most")
    ap.add_argument("--timeout", type=int, default=10, help="seconds one input may take (else: a hang)")
    ap.add_argument("--artifacts", type=Path, default=ROOT / "fuzz" / "artifacts", help="where crashing inputs go")
    args = ap.parse_args(argv)
    failed = []
    with tempfile.TemporaryDirectory(prefix="fuzz-") as work:
        for target in args.targets or list(TARGETS):
            t0 = time.monotonic()
            r = run_target(target, Path(work), args.artifacts, args.runs, args.max_time, args.timeout)
            stats = [line for line in r.stderr.splitlines() if line.startswith(("stat::number_of_executed_units",
                                                                                 "Done "))]
            print(f"{target}: exit {r.returncode} in {time.monotonic() - t0:.1f} s; {'; '.join(stats)}")
            if r.returncode != 0:
                failed.append(target)
                # atheris prints the uncaught exception on stdout, libFuzzer its verdict on stderr.
                print(r.stdout[-4000:], r.stderr[-1500:], sep="\n")
    print("clean" if not failed else f"FAILED: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
