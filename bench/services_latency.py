"""Latency, delay accuracy, loop timing and CPU of the services, measured in one run on this machine.

1. One-way latency master → slave at ``T = 0`` (master → netem → ``link/master/state``, timed on
   arrival here) next to raw Zenoh between two plain Python processes (same QoS, same router).
2. Delay accuracy for T ∈ {0.25, 0.5, 2} s, set at run time through netem's queryable: the age of
   each delayed master message on arrival minus T.
3. Loop period and overruns of master and slave and CPU per process while ``teleop demo`` runs.

Run ``python bench/services_latency.py``: it prints a markdown report and writes ``docs/benchmarks.md``
(about 2 minutes). Every figure depends on the machine's load; the report names the machine and the
load average at the start and at the end.
"""

from __future__ import annotations

import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # a plain `python bench/…` run, without the editable install

from teleop_lab.shared.codec import peek_header  # noqa: E402
from teleop_lab.shared.transport.keys import Keys  # noqa: E402

K = Keys("bench")
AIMS: dict[str, float] = {}  # the measured values the table holds against its aims (checks below)
RAW_PUB = """
import sys, time, zenoh, msgspec
conf = zenoh.Config()
for k, v in (("mode", '"peer"'), ("connect/endpoints", f'["{sys.argv[1]}"]'), ("scouting/multicast/enabled", "false")):
    conf.insert_json5(k, v)
with zenoh.open(conf) as s:
    pub = s.declare_publisher("bench/raw", congestion_control=zenoh.CongestionControl.DROP,
                              priority=zenoh.Priority.REAL_TIME, express=True)
    pad = [0.0] * 20  # ~200 B, the size of a 2-DOF MasterState
    time.sleep(1.0)
    for seq in range(int(sys.argv[2])):
        pub.put(msgspec.msgpack.encode([1, seq, time.time(), pad]))
        time.sleep(0.001)  # sleep, never spin: a spinning thread delays Zenoh's callbacks (shared/transport/rtloop.py)
"""


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def session(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    for k, v in (("mode", '"peer"'), ("connect/endpoints", json.dumps([endpoint])),
                 ("scouting/multicast/enabled", "false")):
        conf.insert_json5(k, v)
    return zenoh.open(conf)


def ages_ms(s: zenoh.Session, key: str, seconds: float) -> np.ndarray:
    """``arrival − t_send`` of every message on ``key`` for ``seconds`` (ms)."""
    got: list[float] = []
    sub = s.declare_subscriber(key, lambda x: got.append(time.time() - peek_header(x.payload.to_bytes()).t_send))
    time.sleep(seconds)
    sub.undeclare()
    return np.array(got) * 1e3


def pct(a: np.ndarray) -> tuple[float, float, float]:
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9]) if a.size else (np.nan,) * 3
    return float(p50), float(p99), float(p999)


def latency_and_delay(rows: list[str]) -> None:
    ep = free_endpoint()
    procs = [spawn("-m", "teleop_lab.shared.cli", "router", "--listen", ep)]
    try:
        time.sleep(2.0)
        s = session(ep)
        procs.append(spawn("-c", RAW_PUB, ep, "6000"))
        time.sleep(2.0)
        raw = ages_ms(s, "bench/raw", 4.0)
        procs += [spawn("-m", "teleop_lab.shared.cli", name, "-e", ep, "--prefix", K.prefix, *extra)
                  for name, extra in (("netem", ["--delay", "0"]), ("slave", []), ("master", []))]
        end = time.monotonic() + 40
        while not {"netem", "slave", "master"} <= {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in
                                                    s.liveliness().get(K.all_alive, timeout=1.0) if r.ok}:
            assert time.monotonic() < end, "services did not start"
            time.sleep(0.2)
        time.sleep(1.0)
        app = ages_ms(s, K.link_master_state, 5.0)
        r50, r99, r999 = pct(raw)
        a50, a99, a999 = pct(app)
        AIMS["ratio"] = a50 / r50
        rows += ["| One-way latency | p50 (ms) | p99 (ms) | p99.9 (ms) | n |", "|---|---|---|---|---|",
                 f"| raw Zenoh, 2 Python processes via the router | {r50:.3f} | {r99:.3f} | {r999:.3f} | {raw.size} |",
                 f"| app master → netem (T = 0) → link/master/state | {a50:.3f} | {a99:.3f} | {a999:.3f} "
                 f"| {app.size} |",
                 f"| ratio app / raw | {a50 / r50:.2f}× | {a99 / r99:.2f}× | | |", "",
                 "| Delay T | error p50 (ms) | error p99 (ms) | error max (ms) | n |", "|---|---|---|---|---|"]
        for T in (0.25, 0.5, 2.0):
            reply = next(iter(s.get(K.netem_config, payload=json.dumps({"delay": T}), timeout=2.0)))
            assert reply.ok is not None, reply.err.payload.to_string()
            time.sleep(T + 1.0)  # let messages sent before the change drain
            err = ages_ms(s, K.link_master_state, 4.0) - T * 1e3
            e50, e99, _ = pct(err)
            rows.append(f"| {T:g} s | {e50:+.3f} | {e99:+.3f} | {err.max():+.3f} | {err.size} |")
            AIMS["delay_p99"] = max(AIMS.get("delay_p99", 0.0), abs(e99))
        s.close()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(3)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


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


def demo_loops(rows: list[str], seconds: float = 25.0) -> None:
    summary = Path(tempfile.mkdtemp()) / "summary.json"
    demo = subprocess.Popen([sys.executable, "-m", "teleop_lab.shared.cli", "demo", "--duration", str(seconds),
                             "--port", "0", "--summary-json", str(summary)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)
    for line in demo.stdout:  # type: ignore[union-attr]
        if "all services up" in line:
            break
    time.sleep(3.0)  # past start-up
    pids = children(demo.pid)
    t0, c0 = time.monotonic(), {n: cpu_s(p) for n, p in pids.items()}
    time.sleep(seconds - 6.0)
    cpu = {n: 100 * (cpu_s(p) - c0[n]) / (time.monotonic() - t0) for n, p in pids.items()}
    demo.communicate(timeout=30)
    loops = json.loads(summary.read_text())["loop"]
    AIMS["loop_p99"] = max(lp["p99_ms"] for lp in loops.values())
    AIMS["overruns"] = max(lp["overrun_rate"] for lp in loops.values())
    rows += ["", "| Loop (during the demo) | period p50 (ms) | p99 (ms) | worst window p99 (ms) | overruns "
             "| rate (Hz) |", "|---|---|---|---|---|---|"]
    rows += [f"| {n} | {lp['p50_ms']:.3f} | {lp['p99_ms']:.3f} | {lp['p99_worst_ms']:.3f} | "
             f"{lp['overrun_rate']:.1%} | {lp['rate_hz']:.0f} |" for n, lp in loops.items()]
    rows += ["", "| CPU (during the demo) | " + " | ".join(cpu) + " |", "|---" * (len(cpu) + 1) + "|",
             "| % of one core | " + " | ".join(f"{v:.0f}" for v in cpu.values()) + " |"]


def machine() -> str:
    cpuinfo = Path("/proc/cpuinfo").read_text()
    model = next((line.split(":", 1)[1].strip() for line in cpuinfo.splitlines() if line.startswith("model name")), "?")
    return (f"`{socket.gethostname()}`: {model}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"eclipse-zenoh {version('eclipse-zenoh')}")


def verdicts() -> list[str]:
    checks = [("app/raw one-way p50", AIMS["ratio"], 1.3, "{:.2f}×"),
              ("delay error p99 (worst T)", AIMS["delay_p99"], 0.5, "{:.3f} ms"),
              ("loop period p99 (worse service)", AIMS["loop_p99"], 1.2, "{:.3f} ms"),
              ("overrun rate (worse service)", AIMS["overruns"], 0.01, "{:.1%}")]
    return ["", "| Aim (issue 3) | measured | aim | met |", "|---|---|---|---|"] + [
        f"| {name} | {fmt.format(v)} | ≤ {fmt.format(aim)} | {'yes' if v <= aim else '**no**'} |"
        for name, v, aim, fmt in checks]


def main() -> None:
    load0, t0, rows = os.getloadavg()[0], time.monotonic(), []
    latency_and_delay(rows)
    demo_loops(rows)
    rows += verdicts()
    report = "\n".join(["# Services benchmark (`bench/services_latency.py`)", "", f"Machine: {machine()}.",
                        f"Load average (1 min) {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end; "
                        f"run took {time.monotonic() - t0:.0f} s.", "", *rows, ""])
    print(report)
    (ROOT / "docs" / "benchmarks.md").write_text(report)


if __name__ == "__main__":
    main()
