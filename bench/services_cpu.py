"""CPU of the services against the floor of a minimal 1 kHz Python Zenoh service, in one run.

The floor: two minimal site-like services (a deadline loop at 1 kHz that sleeps, never spins; per
tick one 160-byte ``put`` and a drain of a ``FifoChannel`` subscriber, no Python callback) talking
through a Python router, with a minimal forwarder between them on the path the proxy takes
(publisher → router → forwarder → router → subscriber; the forwarder blocks on its channel).
Then ``teleop demo --headless`` (real time) and ``teleop demo`` with the web UI (no browser) on the
same machine, minutes later in the same invocation. Every figure is a share of one core over the
same window length, and the services' figures are printed as ratios to the floor's: site services
to the minimal service, netem to the forwarder, the demo supervisor to the minimal service.

Run ``python bench/services_cpu.py`` (about 2 minutes); it prints a markdown report and writes
``docs/bench-cpu.md``. Nothing here is a test: the numbers move with the host's load, which the
report gives at the start and the end.
"""

from __future__ import annotations

import os
import platform
import socket
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

from services_latency import children, cpu_s, spawn  # bench/ is this script's directory: on sys.path

ROOT = Path(__file__).resolve().parents[1]
WINDOW_S = 20.0
WARMUP_S = 4.0

# Both floor programs: a client session to the router at argv[1], keys argv[2] (theirs out) and argv[3] (in).
SESSION = """
import sys, time, zenoh
ep, out_key, in_key = sys.argv[1:4]
conf = zenoh.Config()
for k, v in (("mode", '"client"'), ("connect/endpoints", f'["{ep}"]'), ("scouting/multicast/enabled", "false")):
    conf.insert_json5(k, v)
"""

MINIMAL = SESSION + """
with zenoh.open(conf) as s:
    pub = s.declare_publisher(out_key, congestion_control=zenoh.CongestionControl.DROP,
                              priority=zenoh.Priority.REAL_TIME, express=True)
    sub = s.declare_subscriber(in_key, zenoh.handlers.FifoChannel(1024))
    payload, period, got = bytes(160), 0.001, 0
    t = time.monotonic()
    while True:
        t += period
        pub.put(payload)
        while sub.try_recv() is not None:
            got += 1
        late = t - time.monotonic()
        if late > 0:
            time.sleep(late)
        else:
            t = time.monotonic()  # an overrun: re-anchor, never replay a burst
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


def shares(pids: dict[str, int], seconds: float) -> dict[str, float]:
    """Per process: CPU seconds over ``seconds`` of wall time, as a share of one core."""
    t0, c0 = time.monotonic(), {n: cpu_s(p) for n, p in pids.items()}
    time.sleep(seconds)
    dt = time.monotonic() - t0
    return {n: (cpu_s(p) - c0[n]) / dt for n, p in pids.items()}


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            p.kill()


def floor() -> dict[str, float]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs = [spawn("-m", "teleop_lab.shared.transport.router", "-l", ep)]
    try:
        time.sleep(2.0)
        # a publishes on a/out, which the forwarder carries to b/in; b answers on a/in, straight through the router.
        procs.append(spawn("-c", FORWARDER, ep, "b/in", "a/out"))  # out_key, in_key: carries a/out to b/in
        procs.append(spawn("-c", MINIMAL, ep, "a/out", "a/in"))
        procs.append(spawn("-c", MINIMAL, ep, "a/in", "b/in"))
        time.sleep(WARMUP_S)
        return shares(dict(zip(("router", "forwarder", "site a", "site b"), (p.pid for p in procs), strict=True)),
                      WINDOW_S)
    finally:
        stop(procs)


def demo(*extra: str) -> dict[str, float]:
    """CPU of every process of ``teleop demo`` with ``extra`` flags (``--headless``, or none: with
    the web UI, no browser attached)."""
    proc = subprocess.Popen([sys.executable, "-m", "teleop_lab.shared.cli", "demo", *extra, "--port", str(free_port()),
                             "--web-port", str(free_port())], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        for line in proc.stdout:  # type: ignore[union-attr]
            if "all services up" in line:
                break
        time.sleep(WARMUP_S)
        pids = children(proc.pid) | {"demo (supervisor)": proc.pid}
        return shares(pids, WINDOW_S)
    finally:
        proc.terminate()
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


def machine() -> str:
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), "unknown CPU")
    return (f"`{platform.node()}`: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"eclipse-zenoh {version('eclipse-zenoh')}")


def main() -> None:
    load0, t0 = os.getloadavg()[0], time.monotonic()
    fl = floor()
    dm = demo("--headless")
    dw = demo()
    load1 = os.getloadavg()[0]
    site_floor = (fl["site a"] + fl["site b"]) / 2
    ref = {"master": site_floor, "slave": site_floor, "netem": fl["forwarder"], "router": fl["router"],
           "demo (supervisor)": site_floor}
    aims = {"master": 2.0, "slave": 2.0, "netem": 2.5, "demo (supervisor)": 0.3}
    rows = ["# Services' CPU against the floor (`bench/services_cpu.py`)", "",
            f"Machine: {machine()}. Load average (1 min) {load0:.1f} at the start, {load1:.1f} at the end; "
            f"run took {time.monotonic() - t0:.0f} s. Each figure: CPU over {WINDOW_S:g} s, after {WARMUP_S:g} s "
            "of warm-up, as a share of one core.", "",
            "| floor process | CPU (cores) |", "|---|---|"]
    rows += [f"| {n} | {v:.3f} |" for n, v in fl.items()]
    for title, run in (("`teleop demo --headless`", dm), ("`teleop demo` with the web UI (no browser)", dw)):
        rows += ["", f"| {title} process | CPU (cores) | floor it is held against | ratio | aim |",
                 "|---|---|---|---|---|"]
        for n, v in run.items():
            r = ref.get(n)
            against = {"netem": "forwarder", "router": "router"}.get(n, "minimal site")
            aim = aims.get(n)
            ratio = f"{v / r:.2f}×" if r else "–"
            verdict = "–" if aim is None or not r else (f"≤ {aim:g}×: " + ("met" if v / r <= aim else "not met"))
            rows.append(f"| {n} | {v:.3f} | {against} ({r:.3f}) | {ratio} | {verdict} |" if r else
                        f"| {n} | {v:.3f} | – | – | – |")
    total, total_web = sum(dm.values()), sum(dw.values())
    rows += ["", f"The whole headless demo: {total:.2f} cores (aim ≤ 0.6: {'met' if total <= 0.6 else 'not met'}); "
             f"with the web UI: {total_web:.2f} cores of the machine's {os.cpu_count()}."]
    cores = os.cpu_count() or 1
    if total_web >= 0.9 * cores:
        rows.append(f"With the web UI the processes took {total_web / cores:.0%} of the machine (≥ 90 %: saturated), "
                    "so its figures are what each process got, not what it asked for: its ratios are not judged "
                    "against the aims' meaning (a starved process looks cheap).")
    text = "\n".join(rows) + "\n"
    print(text)
    (ROOT / "docs" / "bench-cpu.md").write_text(text)


if __name__ == "__main__":
    main()
