"""The services against the floor of a minimal 1 kHz Python Zenoh service, all in one invocation.

1. **The floor**: two minimal site-like services (a deadline loop at 1 kHz that sleeps, never
   spins; per tick one 160-byte ``put`` stamped with its wall time and a drain of a ``FifoChannel``
   subscriber, no Python callback) talking through a Python router, with a minimal forwarder
   between them on the path the proxy takes (publisher → router → forwarder → router →
   subscriber; the forwarder blocks on its channel). Measured: CPU per process, each site's
   overruns and period p99, and the one-way latency through the forwarder (arrival here, a client
   of the same router, minus the sender's stamp).
2. **``teleop demo --headless``** and 3. **``teleop demo`` with the web UI** (no browser), each on
   the real-time clock with ``T = 0``: CPU per process over the same window length, the sites'
   overruns and period p99 from their own 1 Hz statistics in that window, then (the CPU window
   over) the one-way latency master → netem → ``link/master/state`` at ``T = 0`` and the delay
   error at ``T`` = 0.25, 0.5 and 2 s (set at run time through netem's queryable).

Each process's CPU is also split between the threads Python started (a site's tick, netem's
release threads) and the threads of Zenoh's runtime (whose share includes the Python of a callback
subscriber): where a service's time goes beyond the floor's.

Every figure of a service is also printed as a ratio to the floor's in this same run (site services
to the minimal site, netem to the forwarder, the latency to the forwarder's) and held against the
aims of the cost-per-tick issue. The **delay error** is the age on arrival (here, minus the master's
stamp) minus ``T`` minus the median one-way latency at ``T = 0`` of the same run: what the delay
adds beyond the path.

The three runs are repeated in turns (``--rounds``, 3 by default), each service's ratio taken to the
floor of its own round: the same code measured twice here moved netem's ratio from 2.3× to 3.0×
and the slave's from 2.1× to 2.3×, more than the margins to the aims. So an aim is **met** only
when every round meets it, **not met** when none does, and **not resolved** when the rounds fall
on both sides; the detailed tables are the first round's.

Run ``python bench/services_cpu.py [--rounds 3]`` (about 2 minutes a round); it prints a markdown
report and writes ``docs/benchmarks.md``. Nothing here is a test: the numbers move with the host,
whose load the report gives at the start and the end.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # a plain `python bench/…` run, without the editable install

from bench.machine import describe  # noqa: E402
from teleop_lab.shared.codec import peek_header  # noqa: E402
from teleop_lab.shared.transport import live_metrics as live  # noqa: E402
from teleop_lab.shared.transport.keys import Keys  # noqa: E402

WINDOW_S = 20.0  # CPU and loop window of every run
WARMUP_S = 4.0
LATENCY_S = 5.0  # one-way latency window
DELAYS = (0.25, 0.5, 2.0)
DELAY_WINDOW_S = 4.0
K = Keys("teleop")  # the demo's prefix

# Both floor programs: a client session to the router at argv[1], keys argv[2] (theirs out) and argv[3] (in).
SESSION = """
import sys, time, zenoh
ep, out_key, in_key = sys.argv[1:4]
conf = zenoh.Config()
for k, v in (("mode", '"client"'), ("connect/endpoints", f'["{ep}"]'), ("scouting/multicast/enabled", "false")):
    conf.insert_json5(k, v)
"""

# Runs argv[4] seconds, then prints its loop's statistics as JSON (an overrun: a tick that starts
# more than half a period late, as the services' RtLoop counts it).
MINIMAL = SESSION + """
import json, struct
seconds = float(sys.argv[4])
with zenoh.open(conf) as s:
    pub = s.declare_publisher(out_key, congestion_control=zenoh.CongestionControl.DROP,
                              priority=zenoh.Priority.REAL_TIME, express=True)
    sub = s.declare_subscriber(in_key, zenoh.handlers.FifoChannel(1024))
    pad, period, got, overruns, starts = bytes(152), 0.001, 0, 0, []
    t = t_start = time.monotonic()
    while t - t_start < seconds:
        start = time.monotonic()
        starts.append(start)
        if start - t > period / 2:
            overruns += 1
            t = start  # an overrun: re-anchor, never replay a burst
        pub.put(struct.pack("d", time.time()) + pad)
        while sub.try_recv() is not None:
            got += 1
        t += period
        late = t - time.monotonic()
        if late > 0:
            time.sleep(late)
    periods = sorted(b - a for a, b in zip(starts, starts[1:]))
    print(json.dumps({"ticks": len(starts), "overruns": overruns, "received": got,
                      "p99_ms": periods[int(0.99 * (len(periods) - 1))] * 1e3}), flush=True)
"""

FORWARDER = SESSION + """
with zenoh.open(conf) as s:
    pub = s.declare_publisher(out_key, congestion_control=zenoh.CongestionControl.BLOCK,
                              priority=zenoh.Priority.REAL_TIME, express=True)
    sub = s.declare_subscriber(in_key, zenoh.handlers.FifoChannel(4096))
    while True:
        pub.put(sub.recv().payload)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(*args: str, stdout: int = subprocess.DEVNULL) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=stdout, stderr=subprocess.DEVNULL,
                            start_new_session=True, text=True)


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def children(pid: int) -> dict[str, int]:
    """Service name → pid of the demo's children (their command lines are ``-m teleop_lab.shared.cli NAME``)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            argv = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
            out[argv[3].decode() if len(argv) > 3 else child] = int(child)
    return out


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds of a process's live threads, per :data:`GROUPS` (a thread that ended is not counted)."""
    out = dict.fromkeys(GROUPS, 0.0)
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            comm = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended meanwhile
            continue
        group = GROUPS[0] if comm.startswith("python") else GROUPS[1]
        out[group] += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


#: Where a process's CPU goes: threads that Python started (the main thread's tick, a release
#: thread; CPython names them after the executable) and the threads of Zenoh's runtime (tx-, rx-,
#: net-, acc-…; a Python callback subscriber runs its Python on these).
GROUPS = ("Python's threads", "Zenoh's threads")


def shares(pids: dict[str, int], seconds: float) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """Per process: CPU seconds over ``seconds`` of wall time as a share of one core, and that
    share per thread group (:data:`GROUPS`)."""
    t0, c0 = time.monotonic(), {n: cpu_s(p) for n, p in pids.items()}
    g0 = {n: thread_cpu_s(p) for n, p in pids.items()}
    time.sleep(seconds)
    dt = time.monotonic() - t0
    g1 = {n: thread_cpu_s(p) for n, p in pids.items()}
    split = {n: {g: (g1[n][g] - g0[n][g]) / dt for g in GROUPS} for n in pids}
    return {n: (cpu_s(p) - c0[n]) / dt for n, p in pids.items()}, split


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    for k, v in (("mode", '"client"'), ("connect/endpoints", json.dumps([endpoint])),
                 ("scouting/multicast/enabled", "false")):
        conf.insert_json5(k, v)
    return zenoh.open(conf)


def ages_ms(s: zenoh.Session, key: str, seconds: float, stamp: str) -> np.ndarray:
    """Arrival wall time minus the sender's stamp of every message on ``key`` for ``seconds`` (ms).

    ``stamp``: ``"header"`` (a project message's ``t_send``) or ``"double"`` (the floor's first 8 bytes).
    """
    got: list[float] = []
    lock = threading.Lock()

    def on(sample: zenoh.Sample) -> None:
        now, payload = time.time(), sample.payload.to_bytes()
        t_send = peek_header(payload).t_send if stamp == "header" else float(np.frombuffer(payload[:8])[0])
        with lock:
            got.append(now - t_send)

    sub = s.declare_subscriber(key, on)
    time.sleep(seconds)
    sub.undeclare()
    with lock:
        return np.array(got) * 1e3


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


def floor() -> dict:
    """CPU, loop and forwarder latency of the floor (module docstring, 1)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    run_s = WARMUP_S + WINDOW_S + LATENCY_S + 3.0
    procs = [spawn("-m", "teleop_lab.shared.transport.router", "-l", ep)]
    try:
        time.sleep(2.0)
        # a publishes on a/out, which the forwarder carries to b/in; b answers on a/in, straight through the router.
        procs.append(spawn("-c", FORWARDER, ep, "b/in", "a/out"))  # out_key, in_key: carries a/out to b/in
        procs.append(spawn("-c", MINIMAL, ep, "a/out", "a/in", repr(run_s), stdout=subprocess.PIPE))
        procs.append(spawn("-c", MINIMAL, ep, "a/in", "b/in", repr(run_s), stdout=subprocess.PIPE))
        time.sleep(WARMUP_S)
        cpu, split = shares(dict(zip(("router", "forwarder", "site a", "site b"), (p.pid for p in procs),
                                     strict=True)), WINDOW_S)
        with client(ep) as s:
            lat = ages_ms(s, "b/in", LATENCY_S, "double")
        loops = [json.loads(p.communicate(timeout=30)[0].strip().splitlines()[-1]) for p in procs[2:]]
        return {"cpu": cpu, "split": split, "latency_ms": lat,
                "loops": dict(zip(("site a", "site b"), loops, strict=True))}
    finally:
        stop(procs)


def demo(*extra: str) -> dict:
    """CPU, loops, latency and delay error of ``teleop demo`` with ``extra`` flags (module docstring, 2-3)."""
    port = free_port()
    argv = ["-m", "teleop_lab.shared.cli", "demo", *extra, "--delay", "0", "--router-port", str(port),
            "--web-port", str(free_port())]
    proc = subprocess.Popen([sys.executable, *argv], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        for line in proc.stdout:  # type: ignore[union-attr]
            if "all services up" in line:
                break
        else:
            raise RuntimeError("the demo stopped before its services were up")
        with client(f"tcp/127.0.0.1:{port}") as s:
            stats = live.StatsRecorder()
            sub = s.declare_subscriber(K.all_stats, stats)
            time.sleep(WARMUP_S)
            pids = children(proc.pid) | {"demo (supervisor)": proc.pid}
            t0 = time.time()
            cpu, split = shares(pids, WINDOW_S)
            t1 = time.time()
            loops = {n: live.loop_summary([w for w in stats.get(n) if t0 <= w["loop"]["t"] <= t1], skip=0)
                     for n in ("master", "slave")}
            sub.undeclare()
            lat = ages_ms(s, K.link_master_state, LATENCY_S, "header")
            errors = {}
            for T in DELAYS:
                reply = next(iter(s.get(K.netem_config, payload=json.dumps({"delay": T}), timeout=5.0)))
                if reply.ok is None:
                    raise RuntimeError(f"netem refused delay {T}: {reply.err.payload.to_string()}")
                time.sleep(T + 1.0)  # let what was sent before the change drain
                errors[T] = ages_ms(s, K.link_master_state, DELAY_WINDOW_S, "header") - T * 1e3 - pct(lat, 50)
        return {"cpu": cpu, "split": split, "loops": loops, "latency_ms": lat, "delay_error_ms": errors}
    finally:
        proc.terminate()
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


def machine() -> str:
    """The machine line every bench table carries, with the Zenoh version this run used."""
    return f"{describe()}, eclipse-zenoh {version('eclipse-zenoh')}"


def verdict(value: float, aim: float, unit: str = "") -> str:
    """``≤ aim: met``, or by how much it is not."""
    if value != value:
        return "not measured"
    return f"≤ {aim:g}{unit}: " + ("met" if value <= aim else f"**not met** (× {value / aim:.1f})")


# The aims of the cost-per-tick issue: CPU as a ratio to the floor process each is held against,
# the whole headless demo in cores, the loops, the latency ratio to the forwarder's, the delay error.
AIMS_CPU = {"master": 2.0, "slave": 2.0, "netem": 2.5, "demo (supervisor)": 0.3}
AIM_DEMO_CORES, AIM_OVERRUNS_PCT, AIM_P99_MS, AIM_LATENCY, AIM_DELAY_ERROR_MS = 0.6, 0.5, 1.5, 1.3, 0.5


def floor_cpu(fl: dict) -> dict[str, float]:
    """Per demo process, the CPU of the floor's process it is held against (a site: the two minimal sites' mean)."""
    site = (fl["cpu"]["site a"] + fl["cpu"]["site b"]) / 2
    return {"master": site, "slave": site, "demo (supervisor)": site, "netem": fl["cpu"]["forwarder"],
            "router": fl["cpu"]["router"]}


def measures(fl: dict, run: dict, headless: bool) -> dict[str, tuple[float, float]]:
    """Every figure of ``run`` that an aim bounds, against the floor ``fl`` of its round: name -> (value, aim)."""
    ref = floor_cpu(fl)
    out = {f"{n} CPU ÷ floor": (run["cpu"][n] / ref[n], aim) for n, aim in AIMS_CPU.items() if n in run["cpu"]}
    if headless:
        out["whole demo (cores)"] = (sum(run["cpu"].values()), AIM_DEMO_CORES)
    for n, lp in run["loops"].items():
        if lp.get("windows"):
            out[f"{n} overruns (%)"] = (lp["overrun_rate"] * 100, AIM_OVERRUNS_PCT)
            out[f"{n} period p99 (ms)"] = (lp["p99_ms"], AIM_P99_MS)
    out["latency p50 ÷ forwarder's"] = (pct(run["latency_ms"], 50) / pct(fl["latency_ms"], 50), AIM_LATENCY)
    for T, e in run["delay_error_ms"].items():
        out[f"delay error p99 at T = {T:g} s (ms)"] = (abs(pct(e, 99)), AIM_DELAY_ERROR_MS)
    return out


def judged(values: list[float], aim: float) -> str:
    """Met if every round is within ``aim``, not met if none is, else not resolved."""
    if any(v != v for v in values):
        return "not measured"
    if max(values) <= aim:
        return f"≤ {aim:g}: met in every round"
    if min(values) > aim:
        return f"≤ {aim:g}: **not met** in any round (median × {float(np.median(values)) / aim:.2f})"
    return f"≤ {aim:g}: not resolved (the rounds lie on both sides)"


def summary(rounds: list[tuple[dict, dict[str, dict]]]) -> list[str]:
    """The table of every aim across the rounds (each against its own round's floor)."""
    rows = [f"## Every aim across {len(rounds)} rounds in turns", "",
            "Each round ran the floor, then the headless demo, then the demo with the web UI; each figure is "
            "held against its own round's floor.", ""]
    for title in rounds[0][1]:
        per = [measures(fl, runs[title], "headless" in title) for fl, runs in rounds]
        rows += [f"### {title}", "", "| figure | rounds | median | aim |", "|---|---|---|---|"]
        for name, (_, aim) in per[0].items():
            values = [m[name][0] for m in per if name in m]
            rows.append(f"| {name} | {', '.join(f'{v:.3g}' for v in values)} | {float(np.median(values)):.3g} | "
                        f"{judged(values, aim)} |")
        rows.append("")
    return rows


def floor_overrun_rate(fl: dict) -> float:
    """The floor's minimal sites' overruns over their ticks, both sites together (NaN without ticks)."""
    ticks = sum(lp["ticks"] for lp in fl["loops"].values())
    return sum(lp["overruns"] for lp in fl["loops"].values()) / ticks if ticks else float("nan")


def floor_against_aims(fl: dict) -> list[str]:
    """Sentences for the aims the floor itself misses in this run: the minimal services' own
    overruns and the spread of the minimal forwarder's one-way latency (p99 − p50, what a delay
    error's p99 would be on that path with the median taken out). Empty when the floor meets both."""
    over = 100 * floor_overrun_rate(fl)
    lat = fl["latency_ms"]
    spread = pct(lat, 99) - pct(lat, 50)
    out = []
    if over > AIM_OVERRUNS_PCT:
        out.append(f"The floor's own loops overran {over:.2f} % of their ticks, above the overrun aim "
                   f"(≤ {AIM_OVERRUNS_PCT:g} %): in this round the aim is below what a minimal "
                   "1 kHz Python service reaches.")
    if spread > AIM_DELAY_ERROR_MS:
        out.append(f"The minimal forwarder's one-way latency spread by p99 − p50 = {spread:.3f} ms, "
                   f"{spread / AIM_DELAY_ERROR_MS:.1f}× the delay error's aim (p99 ≤ {AIM_DELAY_ERROR_MS:g} ms): "
                   "in this round the aim is below what that path reaches.")
    return out


def report(fl: dict, runs: dict[str, dict], load0: float, load1: float, took: float) -> str:
    ref = floor_cpu(fl)
    fl_over = floor_overrun_rate(fl)
    fl_p99 = max(lp["p99_ms"] for lp in fl["loops"].values())
    fl_lat = pct(fl["latency_ms"], 50)
    cores = os.cpu_count() or 1
    rows = ["# Services against the floor (`bench/services_cpu.py`)", "",
            f"Machine: {machine()}. Load average (1 min) {load0:.1f} at the start, {load1:.1f} at the end; the run "
            f"took {took:.0f} s. CPU: a share of one core over {WINDOW_S:g} s after {WARMUP_S:g} s of warm-up; "
            "loops: the sites' own statistics over the same window; latencies: arrival at a client of the same "
            "router minus the sender's stamp.", "",
            "## The floor", "",
            f"| process | CPU (cores) | {' | '.join(GROUPS)} | overruns | period p99 (ms) |",
            "|---|---|---|---|---|---|"]
    for n, v in fl["cpu"].items():
        lp = fl["loops"].get(n)
        rows.append(f"| {n} | {v:.3f} | {_split(fl, n)} | "
                    + (f"{lp['overruns'] / lp['ticks']:.2%} | {lp['p99_ms']:.3f} |" if lp else "– | – |"))
    lat = fl["latency_ms"]
    rows += ["", f"One-way latency site a → router → forwarder → router → here: p50 {fl_lat:.3f} ms, p99 "
             f"{pct(lat, 99):.3f} ms (n = {lat.size}).", ""]
    if context := floor_against_aims(fl):
        rows += [*context, ""]
    for title, run in runs.items():
        total = sum(run["cpu"].values())
        rows += [f"## {title}", "", f"| process | CPU (cores) | {' | '.join(GROUPS)} | floor it is held against | "
                 "ratio | aim |", "|---|---|---|---|---|---|---|"]
        for n, v in run["cpu"].items():
            r = ref.get(n)
            against = {"netem": "forwarder", "router": "router"}.get(n, "minimal site")
            if r:
                aim = f"{verdict(v / r, AIMS_CPU[n])}" if n in AIMS_CPU else "–"
                rows.append(f"| {n} | {v:.3f} | {_split(run, n)} | {against} ({r:.3f}) | {v / r:.2f}× | {aim} |")
            else:
                rows.append(f"| {n} | {v:.3f} | {_split(run, n)} | – | – | – |")
        rows += ["", "| loop | overruns | floor's | period p99 (ms) | floor's | ratio | rate (Hz) |",
                 "|---|---|---|---|---|---|---|"]
        for n, lp in run["loops"].items():
            if not lp.get("windows"):
                rows.append(f"| {n} | no statistics in the window | | | | | |")
                continue
            over = verdict(lp["overrun_rate"] * 100, AIM_OVERRUNS_PCT, " %")
            rows.append(f"| {n} | {lp['overrun_rate']:.2%} ({over}) | {fl_over:.2%} | {lp['p99_ms']:.3f} "
                        f"({verdict(lp['p99_ms'], AIM_P99_MS, ' ms')}) | {fl_p99:.3f} | "
                        f"{lp['p99_ms'] / fl_p99:.2f}× | {lp['rate_hz']:.0f} |")
        a = run["latency_ms"]
        a50 = pct(a, 50)
        rows += ["", f"One-way latency master → netem (T = 0) → here: p50 {a50:.3f} ms, p99 {pct(a, 99):.3f} ms "
                 f"(n = {a.size}); against the forwarder's p50: **{a50 / fl_lat:.2f}×** "
                 f"({verdict(a50 / fl_lat, AIM_LATENCY)}).", "",
                 "| delay T | error p50 (ms) | error p99 (ms) | error max (ms) | n | aim p99 |",
                 "|---|---|---|---|---|---|"]
        for T, e in run["delay_error_ms"].items():
            rows.append(f"| {T:g} s | {pct(e, 50):+.3f} | {pct(e, 99):+.3f} | {e.max():+.3f} | {e.size} | "
                        f"{verdict(abs(pct(e, 99)), AIM_DELAY_ERROR_MS, ' ms')} |")
        met = "met" if total <= AIM_DEMO_CORES else "not met"
        rows += ["", f"The whole demo: {total:.2f} cores of the machine's {cores}"
                 + (f" (aim ≤ {AIM_DEMO_CORES:g}: {met})." if "headless" in title else ".")]
        if total >= 0.9 * cores:
            rows.append(f"Its processes took {total / cores:.0%} of the machine (≥ 90 %: saturated), so their "
                        "figures are what each process got, not what it asked for.")
        rows.append("")
    return "\n".join(rows)


def _split(run: dict, name: str) -> str:
    """A process's CPU per thread group (:data:`GROUPS`), as table cells."""
    return " | ".join(f"{run['split'][name][g]:.3f}" for g in GROUPS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="floor and both demos, this many times in turns")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error(f"--rounds {args.rounds}: must be at least 1")
    load0, t0 = os.getloadavg()[0], time.monotonic()
    rounds = []
    for i in range(args.rounds):
        print(f"round {i + 1} of {args.rounds}: the floor, the headless demo, the demo with the web UI",
              file=sys.stderr)
        rounds.append((floor(), {"`teleop demo --headless`": demo("--headless"),
                                 "`teleop demo` with the web UI (no browser)": demo()}))
    fl, runs = rounds[0]
    text = report(fl, runs, load0, os.getloadavg()[0], time.monotonic() - t0)
    first, rest = text.split("\n## The floor", 1)
    text = "\n".join([first.rstrip(), "", *summary(rounds),
                      "The tables below are the first round's, each aim judged on that round alone.", "",
                      "## The floor" + rest])
    print(text)
    out = ROOT / "docs" / "benchmarks.md"
    out.write_text(text.rstrip() + "\n" + kept_sections(out.read_text() if out.exists() else "", text))


def kept_sections(old: str, mine: str) -> str:
    """The sections of ``old`` that other benchmarks wrote (e.g. bench/sweep_scale.py's "Sweep scaling"):
    every ``## `` section from the first whose heading this report does not have, kept as it is."""
    own = {line for line in mine.splitlines() if line.startswith("## ")}
    lines = old.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("## ") and line not in own), len(lines))
    return "".join("\n" + line for line in lines[start:]) + ("\n" if start < len(lines) else "")


if __name__ == "__main__":
    main()
