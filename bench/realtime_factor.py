"""How fast the in-process loop runs: realtime factor of ``paper-2dof-random`` and where a tick goes.

Prints a markdown table and writes it to ``docs/bench-core.md``. Every figure is a median over
repeats measured in this one run, and is also given as a ratio to one Pinocchio ``aba`` call
measured in the same run (these machines are noisy: compare ratios, not absolute figures across
runs). Where a tick's time goes is measured on the real loop: each compiled site step (the
rigid-body passes run inside them) and message constructor is wrapped with a timer while the loop
runs, so the parts are the calls a tick really makes, with their real arguments. Each compiled call
is then split into its body (the same call repeated in a compiled loop) and the crossing from
Python into compiled code and back (an empty compiled function with the same arguments).

    python bench/realtime_factor.py [--repeats 5] [--duration 10]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import timeit
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import pinocchio as pin
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.machine import describe  # noqa: E402
from teleop_lab.shared import robots, sites  # noqa: E402
from teleop_lab.shared.experiment import run  # noqa: E402
from teleop_lab.shared.loop import build, warm_up  # noqa: E402
from teleop_lab.shared.scenario import load  # noqa: E402

AIM_RTF = 50.0  # issue 13: paper-2dof-random at >= 50x real time
AIM_TICK_ABA = 25.0  # issue 13: a whole tick <= 25 aba calls

# (label, module holding the name the sites call, name): wrapped with a timer while the loop runs.
PARTS = [
    ("compiled master step: law, plant, its pass (site_step.master_tick)", sites, "master_tick"),
    ("compiled slave step: sensors, estimators, law, safety, plant, its 2 passes (site_step.slave_tick)", sites,
     "slave_tick"),
    ("MasterState built", sites, "MasterState"),
    ("SlaveState built", sites, "SlaveState"),
]


def aba_us(r: robots.Robot, q: np.ndarray, dq: np.ndarray, repeats: int) -> float:
    env = {"pin": pin, "r": r, "q": q, "dq": dq}
    n = 2000
    return statistics.median(timeit.repeat("pin.aba(r.model, r.data, q, dq, dq)", globals=env, number=n,
                                           repeat=repeats)) / n * 1e6


def timed_parts(scenario_name: str, ticks: int) -> tuple[float, dict[str, float]]:
    """Run ``ticks`` ticks with every part of :data:`PARTS` timed; returns µs per tick (whole, parts)."""
    spent = {label: 0.0 for label, _, _ in PARTS}
    originals = []

    def wrap(label: str, f: Callable) -> Callable:
        clock = time.perf_counter

        def timed(*a: object, **kw: object) -> object:
            t0 = clock()
            out = f(*a, **kw)
            spent[label] += clock() - t0
            return out

        return timed

    for label, module, name in PARTS:
        originals.append((module, name, getattr(module, name)))
        setattr(module, name, wrap(label, getattr(module, name)))
    try:
        scenario = load(scenario_name, {"duration": ticks * 1e-3 + 1.0})
        loop = build(scenario)
        for k in range(200):
            loop.step(k * scenario.dt)
        for label in spent:
            spent[label] = 0.0
        t0 = time.perf_counter()
        for k in range(200, 200 + ticks):
            loop.step(k * scenario.dt)
        whole = (time.perf_counter() - t0) / ticks * 1e6
    finally:
        for module, name, f in originals:
            setattr(module, name, f)
    return whole, {label: s / ticks * 1e6 for label, s in spent.items()}


def _compiled_loop(f: Callable, n_args: int) -> Callable:
    """A compiled loop that calls the compiled ``f`` ``N`` times with the same arguments."""
    names = ", ".join(f"a{i}" for i in range(n_args))
    src = (f"def repeat(N, {names}):\n    s = 0.0\n    for _ in range(N):\n        s += f({names})[0]\n"
           "    return s\n")
    env: dict = {"f": f}
    exec(src, env)  # noqa: S102 - the source is the line above
    return njit(env["repeat"])


def _empty_call(n_args: int, first_array: int) -> Callable:
    """A compiled function of ``n_args`` arguments that returns its argument ``first_array``."""
    names = ", ".join(f"a{i}" for i in range(n_args))
    env: dict = {}
    exec(f"def empty({names}):\n    return a{first_array}\n", env)  # noqa: S102
    return njit(env["empty"])


def compiled_calls(repeats: int, n: int = 5000) -> list[tuple[str, int, int, float, float, float]]:
    """Per compiled site step, with the arguments of a real tick: ``(name, arguments, arrays, µs
    called from Python, µs of its body in a compiled loop, µs of an empty compiled call with the
    same arguments)``. The arrays are copies: the loop's own state is not touched."""
    captured: dict[str, tuple] = {}
    originals = {name: getattr(sites, name) for name in ("master_tick", "slave_tick")}

    def capture(name: str, f: Callable) -> Callable:
        def recorded(*a: object) -> object:
            captured[name] = a
            return f(*a)
        return recorded

    for name, f in originals.items():
        setattr(sites, name, capture(name, f))
    try:
        loop = build(load("paper-2dof-random", {"duration": 10.0}))
        for k in range(300):
            loop.step(k * 1e-3)
    finally:
        for name, f in originals.items():
            setattr(sites, name, f)
    out = []
    for name, f in originals.items():
        args = [a.copy() if isinstance(a, np.ndarray) else a for a in captured[name]]
        arrays = [i for i, a in enumerate(args) if isinstance(a, np.ndarray)]
        repeat, empty = _compiled_loop(f, len(args)), _empty_call(len(args), arrays[0])
        repeat(1, *args)
        empty(*args)
        py = statistics.median(timeit.repeat(partial(f, *args), number=n, repeat=repeats)) / n * 1e6
        body = statistics.median(timeit.repeat(partial(repeat, n, *args), number=1, repeat=repeats)) / n * 1e6
        call = statistics.median(timeit.repeat(partial(empty, *args), number=n, repeat=repeats)) / n * 1e6
        out.append((name, len(args), len(arrays), py, body, call))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=10.0)
    args = ap.parse_args()

    warm_up()
    scenario = load("paper-2dof-random", {"duration": args.duration})
    run(scenario=load("paper-2dof-random", {"duration": 0.5}))
    rtf = [run(scenario=scenario).metrics["realtime_factor"] for _ in range(args.repeats)]

    loop = build(load("paper-2dof-random", {"duration": 1e3}))
    for k in range(500):
        loop.step(k * scenario.dt)
    r, x = loop.slave.robot, loop.slave.x
    q, dq = x.q.copy(), x.dq.copy()
    # Untimed ticks (the loop alone), then the same with the parts timed, alternated with aba.
    ticks, abas, parts, k0 = [], [], [], 500
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for k in range(k0, k0 + 3000):
            loop.step(k * scenario.dt)
        k0 += 3000
        ticks.append((time.perf_counter() - t0) / 3000 * 1e6)
        abas.append(aba_us(r, q, dq, 3))
        parts.append(timed_parts("paper-2dof-random", 3000)[1])
    tick, aba = statistics.median(ticks), statistics.median(abas)
    part = {label: statistics.median(p[label] for p in parts) for label, _, _ in PARTS}
    rest = tick - sum(part.values())
    median_rtf = statistics.median(rtf)

    lines = [
        "# Core loop benchmark",
        "",
        f"Machine: {describe()}.",
        "",
        f"`paper-2dof-random`, {args.duration:g} s simulated at 1 kHz, {args.repeats} runs of `teleop experiment`'s "
        f"loop: realtime factor median **{median_rtf:.1f}x** (min {min(rtf):.1f}, max {max(rtf):.1f}).",
        "",
        "| part of a tick | median µs per tick | × Pinocchio aba |",
        "|---|---|---|",
        f"| whole tick (both sites, channel) | {tick:.1f} | {tick / aba:.1f} |",
    ]
    lines += [f"| {label} | {us:.1f} | {us / aba:.1f} |" for label, us in part.items()]
    lines += [
        f"| the rest: Python between the calls (channel, receive, operator, output views) | {rest:.1f} | "
        f"{rest / aba:.1f} |",
        f"| one Pinocchio aba call (the reference) | {aba:.2f} | 1.0 |",
        "",
        "The parts are timed inside the running loop (each part's figure includes its timer's own cost); the "
        "whole tick is timed without timers, and the rest is the whole less the parts.",
        "",
        f"- Realtime factor: aim ≥ {AIM_RTF:.0f}x; measured {median_rtf:.1f}x: "
        + ("met." if median_rtf >= AIM_RTF else f"not met, short by a factor {AIM_RTF / median_rtf:.1f}."),
        f"- Whole tick: aim ≤ {AIM_TICK_ABA:.0f} aba calls; measured {tick / aba:.1f}: "
        + ("met." if tick / aba <= AIM_TICK_ABA else f"not met, by a factor {tick / aba / AIM_TICK_ABA:.1f}."),
        f"- Largest part: {max(part, key=part.get)} ({max(part.values()) / tick:.0%} of a tick); the Python "
        f"between the calls takes {rest / tick:.0%}.",
    ]
    calls = compiled_calls(args.repeats)
    lines += [
        "",
        "## The compiled calls: their bodies and the crossing into them",
        "",
        "Each compiled site step called from Python with the arguments of a real tick, the same call "
        "repeated inside a compiled loop (its body alone), and an empty compiled function with the same "
        "arguments that returns one of them (what crossing from Python into compiled code and back costs "
        "with these arguments):",
        "",
        "| compiled step | arguments (arrays) | from Python (µs) | its body (µs) | an empty call with its "
        "arguments (µs) |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {name} | {k} ({a}) | {py:.2f} | {body:.2f} | {call:.2f} |" for name, k, a, py, body, call in calls]
    py_all, body_all = sum(c[3] for c in calls), sum(c[4] for c in calls)
    lines += ["", f"- Of the two calls' {py_all:.1f} µs from Python, their bodies take {body_all:.1f} µs "
              f"({body_all / py_all:.0%}); the rest, {py_all - body_all:.1f} µs, is the crossing of their arguments "
              "and result."]
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(__file__).resolve().parents[1] / "docs" / "bench-core.md"
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
