"""How fast the in-process loop runs: realtime factor of ``paper-2dof-random`` and where a tick goes.

Prints a markdown table and writes it to ``docs/bench-core.md``. Medians over repeats, measured
in one run (these machines are noisy: compare ratios, not absolute figures across runs).

    python bench/realtime_factor.py [--repeats 5] [--duration 10]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import timeit
from pathlib import Path

import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.machine import describe  # noqa: E402
from teleop_lab.shared import robots  # noqa: E402
from teleop_lab.shared.experiment import run  # noqa: E402
from teleop_lab.shared.loop import build  # noqa: E402
from teleop_lab.shared.scenario import load  # noqa: E402


def per_call_us(stmt: str, env: dict, repeats: int) -> float:
    n = 2000
    return statistics.median(timeit.repeat(stmt, globals=env, number=n, repeat=repeats)) / n * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=10.0)
    args = ap.parse_args()

    scenario = load("paper-2dof-random", {"duration": args.duration})
    run(scenario=load("paper-2dof-random", {"duration": 0.5}))  # compile the kernels first
    rtf = [run(scenario=scenario).metrics["realtime_factor"] for _ in range(args.repeats)]

    loop = build(scenario)
    for k in range(2000):
        loop.step(k * scenario.dt)
    r, x, sl, ms = loop.slave.robot, loop.slave.x, loop.slave, loop.master
    y = sl.encoder.measure(x.q)
    env = dict(pin=pin, robots=robots, r=r, x=x, sl=sl, ms=ms, loop=loop, y=y, t=2.0, np=np)
    rows = [
        ("whole tick (both sites, channel)", "loop.step(t)"),
        ("master site step", "ms.step(t)"),
        ("slave site step", "sl.step(t)"),
        ("super-twisting observer step", "sl.estimator.step(sl.xe, y)"),
        ("finite-difference step", "sl.baseline.step(sl.xb, y)"),
        ("Pinocchio aba (the floor)", "pin.aba(r.model, r.data, x.q, x.dq, x.dq)"),
        ("Pinocchio crba", "pin.crba(r.model, r.data, x.q)"),
        ("Pinocchio nonLinearEffects", "pin.nonLinearEffects(r.model, r.data, x.q, x.dq)"),
        ("Pinocchio frame Jacobian",
         "pin.computeFrameJacobian(r.model, r.data, x.q, r.ee_frame, pin.LOCAL_WORLD_ALIGNED)"),
        ("one small numpy op (a + b, n = 2)", "x.q + x.dq"),
    ]
    costs = [(label, per_call_us(stmt, env, args.repeats)) for label, stmt in rows]
    tick = costs[0][1]
    aba = costs[5][1]

    lines = [
        "# Core loop benchmark",
        "",
        f"Machine: {describe()}.",
        "",
        f"`paper-2dof-random`, {args.duration:g} s simulated at 1 kHz, {args.repeats} runs: realtime factor "
        f"median **{statistics.median(rtf):.1f}x** (min {min(rtf):.1f}, max {max(rtf):.1f}); aim: 50x.",
        "",
        "| part of a tick | median µs per call | × Pinocchio aba |",
        "|---|---|---|",
    ]
    lines += [f"| {label} | {us:.2f} | {us / aba:.1f} |" for label, us in costs]
    lines += [
        "",
        f"A tick costs {tick:.0f} µs, {tick / aba:.0f}x one `aba` call. It makes about 14 Pinocchio calls "
        "(kinematics, M, h and aba on each site; the slave's nominal model again), three compiled numba "
        "kernels (observer, baseline, controllers) and builds two messages; what is left is CPython's cost "
        "per call and per small array, which no kernel removes while the blocks stay separate Python "
        "objects talking in messages.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(__file__).resolve().parents[1] / "docs" / "bench-core.md"
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
