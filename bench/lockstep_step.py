"""How fast the lockstep clock steps the distributed run, against the in-process loop in the same run.

Runs ``teleop demo --lockstep --headless`` (router, netem, slave, master as processes) for
``--duration`` simulated seconds at a positive delay (both sites step at once) and at ``T = 0`` (the
slave steps after the master), and the in-process loop of the same scenario; prints a markdown table
and writes it to ``docs/bench-lockstep.md``. Medians over ``--repeats``; compare the ratios, not the
absolute figures across runs (a shared 2-core machine is noisy).

    python bench/lockstep_step.py [--duration 10] [--repeats 3]
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.machine import describe  # noqa: E402
from teleop_lab.shared.loop import build  # noqa: E402
from teleop_lab.shared.scenario import load  # noqa: E402

SCENARIO = "paper-2dof-sine"


def lockstep_ms(delay: float, duration: float) -> float:
    """Wall-clock ms a step of ``teleop demo --lockstep`` (its own figure, from first to last step)."""
    out = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli",
                          "demo", "--lockstep", "--headless", "--router-port", "0",
                          "--scenario", SCENARIO, "--delay", repr(delay), "--duration", repr(duration)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    m = re.search(r"steps in [0-9.]+ s of wall time, ([0-9.]+) ms a step", out.stdout)
    if out.returncode != 0 or m is None:
        raise RuntimeError(f"teleop demo --lockstep failed ({out.returncode}):\n{out.stdout[-2000:]}")
    return float(m.group(1))


def in_process_ms(duration: float) -> float:
    sc = load(SCENARIO, {"duration": duration})
    loop, steps = build(sc), int(round(duration / sc.dt))
    t0 = time.perf_counter()
    for k in range(steps):
        loop.step(k * sc.dt)
    return (time.perf_counter() - t0) / steps * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "bench-lockstep.md")
    args = ap.parse_args()
    in_process_ms(0.2)  # compile and warm the kernels first
    ref = statistics.median(in_process_ms(args.duration) for _ in range(args.repeats))
    rows = [("in process (reference): both sites and the channel, one process", ref)]
    for delay, what in ((0.25, "lockstep, T = 0.25 s: both sites step at once"),
                        (0.0, "lockstep, T = 0: the slave steps after the master")):
        rows.append((what, statistics.median(lockstep_ms(delay, args.duration) for _ in range(args.repeats))))
    dt_ms = load(SCENARIO).dt * 1e3
    lines = [f"# Lockstep clock: step time ({SCENARIO}, {args.duration:g} s simulated, median of {args.repeats})",
             "", f"Machine: {describe()}. Measured {time.strftime('%Y-%m-%d %H:%M')}; `python bench/lockstep_step.py`.",
             "", "| run | ms a step | × the in-process step | × real time (dt / step) |", "|---|---|---|---|"]
    lines += [f"| {what} | {ms:.3f} | {ms / ref:.1f} | {dt_ms / ms:.2f} |" for what, ms in rows]
    lines += ["", "A lockstep step is the sites' own work plus the messages of one step through the router: "
              "with T > 0 one round trip (proxy → sites → proxy), with T = 0 two. The in-process step is "
              "the same control code with no transport."]
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
