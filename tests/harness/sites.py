"""Two sites and the proxy between them, seen from inside each site (compose containers, network
namespaces): a small Zenoh probe run there, and the checks a two-site deployment must pass.

The sites run on the lockstep clock, so every check is exact: the delay in steps, every step once,
the messages equal to the in-process experiment's, the watchdog's hold by its rule.
"""

from __future__ import annotations

import base64
import json
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import msgspec
import numpy as np
import pytest

from teleop_lab.shared.codec import encode
from teleop_lab.shared.loop import build
from teleop_lab.shared.messages import MasterState, SlaveState
from teleop_lab.shared.scenario import load
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.lockstep import SeqStream
from tests.harness import forkserver, lockstep, procs

K = Keys("teleop")
DELAY = 0.25
SCENARIO = "paper-2dof-sine"
DT = 1e-3


# A Zenoh client small enough to pass as `python3 -c` into a container or a network namespace.
# argv[1] is a JSON spec: "tcp" [[host, port]] to try to connect to (before Zenoh), "connect" one
# router endpoint, "config" a Zenoh configuration file to start from (e.g. a TLS client's), "get"
# [[selector, payload]], "sub" [keys] collected for "seconds" (with "until" {key: count}: until
# every such key has that many samples, "seconds" then being the most it waits), "put" [[key, base64
# payload, count]] sent 100 a second once the subscribers are declared, "alive" a liveliness key
# expression. Prints one JSON object; payloads come back base64-encoded.
PROBE = r"""
import base64, json, socket, sys, time
spec = json.loads(sys.argv[1])
out = {"tcp": [], "get": [], "samples": {}, "alive": []}
for host, port in spec.get("tcp", []):
    try:
        socket.create_connection((host, port), timeout=2).close()
        out["tcp"].append([host, port, "open"])
    except OSError as e:
        out["tcp"].append([host, port, type(e).__name__])
if spec.get("connect"):
    import zenoh
    c = zenoh.Config.from_file(spec["config"]) if spec.get("config") else zenoh.Config()
    for k, v in (("mode", '"client"'), ("connect/endpoints", json.dumps([spec["connect"]])),
                 ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
        c.insert_json5(k, v)
    with zenoh.open(c) as s:
        for sel, payload in spec.get("get", []):
            replies = []
            for r in s.get(sel, payload=payload, timeout=3):
                ok = r.ok is not None
                replies.append([ok, (r.ok if ok else r.err).payload.to_string()])
            out["get"].append(replies)
        got = {k: [] for k in spec.get("sub", [])}
        subs = [s.declare_subscriber(k, lambda x, l=l: l.append((time.time(), x.payload.to_bytes())))
                for k, l in got.items()]
        t_end = time.time() + spec.get("seconds", 0)
        for key, payload, count in spec.get("put", []):
            for _ in range(count):
                s.put(key, base64.b64decode(payload))
                time.sleep(0.01)
        until = spec.get("until", {})
        while time.time() < t_end and not (until and all(len(got[k]) >= n for k, n in until.items())):
            time.sleep(min(0.05, max(0.0, t_end - time.time())))
        for sub in subs:
            sub.undeclare()
        if spec.get("alive"):
            out["alive"] = [str(r.ok.key_expr) for r in s.liveliness().get(spec["alive"], timeout=2)
                            if r.ok is not None]
    out["samples"] = {k: [[t, base64.b64encode(p).decode()] for t, p in v] for k, v in got.items()}
print(json.dumps(out))
"""


@dataclass
class Probe:
    """What one PROBE run saw: TCP results, query replies, samples (arrival time, bytes), alive keys."""

    tcp: list[tuple[str, int, str]]
    get: list[list[tuple[bool, str]]]
    samples: dict[str, list[tuple[float, bytes]]]
    alive: list[str] = field(default_factory=list)

    @classmethod
    def parse(cls, stdout: str) -> Probe:
        d = json.loads(stdout.strip().splitlines()[-1])
        samples = {k: [(t, base64.b64decode(p)) for t, p in v] for k, v in d["samples"].items()}
        return cls([tuple(x) for x in d["tcp"]], [[tuple(r) for r in g] for g in d["get"]], samples, d["alive"])

    def json(self, key: str) -> list[dict]:
        return [json.loads(p) for _, p in self.samples.get(key, [])]

    def states(self, key: str, cls: type[msgspec.Struct]) -> list[tuple[float, msgspec.Struct]]:
        dec = msgspec.msgpack.Decoder(cls)
        return [(t, dec.decode(p)) for t, p in self.samples.get(key, [])]


# A site runner: (argv of the probe's python, spec) -> Popen; compose and netns differ only there.
Runner = Callable[[dict], subprocess.Popen]


def start_probe(argv_prefix: list[str], spec: dict, env: dict[str, str] | None = None) -> subprocess.Popen:
    # stdin closed: an exec that inherits an open stdin may wait on it forever.
    return subprocess.Popen([*argv_prefix, "-c", PROBE, json.dumps(spec)], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def finish(proc: subprocess.Popen, timeout: float = 180) -> Probe:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"probe failed ({proc.returncode}):\n{err[-3000:]}\n{out[-1000:]}"
    return Probe.parse(out)


def probe(run: Runner, spec: dict) -> Probe:
    return finish(run(spec))


def ms(a: np.ndarray | list[float]) -> str:
    a = np.asarray(a)
    return f"p50 {np.median(a):.2f} p99 {np.percentile(a, 99):.2f} min {a.min():.2f} max {a.max():.2f} ms"


# ---------------------------------------------------------------------------------------------
# The checks: what a deployment across two sites must show.


#: Samples of each stream :func:`sample_sites` waits for (the checks want more than 200 steps),
#: and the proxy's stats windows (one a second of wall time).
SAMPLES, STATS_WINDOWS = 300, 2


def sample_sites(master_run: Runner, slave_run: Runner, master_ep: str, slave_ep: str,
                 seconds: float = 120.0) -> tuple[Probe, Probe]:
    """Sample both sites at once (so the master's states and the slave's echoes overlap), until each
    stream has :data:`SAMPLES` samples and the proxy :data:`STATS_WINDOWS` stats windows: a count of
    steps, not a time, so that a slow host gives the checks as much of the run as a fast one
    (``seconds`` is only the most it waits)."""
    pm = master_run({"connect": master_ep, "seconds": seconds,
                     "sub": [K.stats("netem"), K.master_state, K.link_slave_state],
                     "until": {K.master_state: SAMPLES, K.link_slave_state: SAMPLES, K.stats("netem"): STATS_WINDOWS}})
    ps = slave_run({"connect": slave_ep, "seconds": seconds, "sub": [K.link_master_state, K.slave_state],
                    "until": {K.link_master_state: SAMPLES, K.slave_state: SAMPLES}})
    return finish(pm), finish(ps)


def contiguous(seqs: list[int]) -> bool:
    return bool(seqs) and seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def without_repeats(samples: list[tuple[float, bytes]]) -> list[tuple[float, bytes]]:
    """``samples`` of a site's state key without a seq seen before, which must then be the same
    bytes (a site's answer to a resent step, shared/transport/lockstep.py SiteClock)."""
    first: dict[int, bytes] = {}
    out = []
    for t, p in samples:
        seq = msgspec.msgpack.decode(p, type=list)[1]
        if seq in first:
            assert first[seq] == p, f"seq {seq} published twice with different contents"
            continue
        first[seq] = p
        out.append((t, p))
    return out


def check_lockstep_run(m: Probe, s: Probe, delay: float = DELAY, jitter: float = 0.0, loss: float = 0.0,
                       scenario: str = SCENARIO) -> dict[str, float]:
    """What each site saw of the run, exactly: every step once; each site acting on the other's
    message of exactly ``delay`` earlier (with jitter or loss: never a newer one); the proxy holding
    each message ``delay`` (to ``delay + jitter``) of simulated time, dropping none without loss; and
    every message equal to the in-process experiment's with that channel, bit for bit."""
    d = round(delay / DT)
    streams = {key: probe_.samples.get(key, []) for probe_, key in
               ((m, K.master_state), (m, K.link_slave_state), (s, K.slave_state), (s, K.link_master_state))}
    # A site answers a step the proxy sent again (no answer within RESEND_S of wall time: a starved
    # host) with the state it already sent, on its own key; the proxy forwards no such repeat.
    for key in (K.master_state, K.slave_state):
        streams[key] = without_repeats(streams[key])
    seqs = {key: [msgspec.msgpack.decode(p, type=list)[1] for _, p in got] for key, got in streams.items()}
    for key, seq in seqs.items():
        # The sites publish every step; the proxy's copies lack only what its loss draws dropped.
        assert len(seq) > 200 and (contiguous(seq) if key in (K.master_state, K.slave_state) or not loss
                                   else seq == sorted(set(seq))), f"{key}: {len(seq)} samples, not one per step"
    master = dict(zip(seqs[K.master_state], (p for _, p in streams[K.master_state]), strict=True))
    slave = dict(zip(seqs[K.slave_state], (p for _, p in streams[K.slave_state]), strict=True))
    exact = not jitter and not loss
    for key, dec in ((K.master_state, msgspec.msgpack.Decoder(MasterState)),
                     (K.slave_state, msgspec.msgpack.Decoder(SlaveState))):
        for _, p in streams[key]:
            x = dec.decode(p)
            want = x.seq - d if x.seq >= d else -1
            assert (x.echo_seq == want if exact else x.echo_seq <= want) and x.t_send == x.seq * DT, (key, x.seq)
    # The proxy: its hold is simulated time, the delay (plus at most the jitter); nothing dropped
    # without loss, something with it.
    windows = [w for w in m.json(K.stats("netem")) if w["master/state"]["window_released"]]
    assert windows and windows[-1]["clock"]["kind"] == "lockstep", m.json(K.stats("netem"))[-1:]
    for name in ("master/state", "slave/state"):
        w = windows[-1][name]
        assert delay * 1e3 - 1e-6 <= w["hold_ms"]["p50"] <= w["hold_ms"]["max"] <= (delay + jitter) * 1e3 + 1e-6, w
        assert (w["dropped"] > 0) if loss else (w["dropped"] == 0), w
    # The run itself: what the in-process loop computes, step for step.
    loop = build(load(scenario, {"channel.delay": delay, "channel.jitter": jitter, "channel.loss": loss}))
    last, bad = max(max(master), max(slave)), []
    for k in range(last + 1):
        mm, ss, _ = loop.step(k * DT)
        if (k in master and master[k] != encode(mm)) or (k in slave and slave[k] != encode(ss)):
            bad.append(k)
    print(f"sampled steps {min(slave)}-{max(slave)} of the slave, {min(master)}-{max(master)} of the master; "
          f"{len(bad)} differ from the in-process run (delay {delay} s, jitter {jitter} s, loss {loss})")
    assert not bad, f"steps differing from the in-process run: {bad[:10]}"
    return {"steps_sampled": float(len(slave)), "last_step": float(last)}


def check_runtime_delay(master_run: Runner, master_ep: str, new_delay: float, jitter: float = 0.0) -> None:
    """Set the delay through the proxy's queryable; the proxy then holds messages for it exactly
    (to it plus the jitter)."""
    p = probe(master_run, {"connect": master_ep, "get": [[K.netem_config, json.dumps({"delay": new_delay})]]})
    assert len(p.get[0]) == 1 and p.get[0][0][0], p.get
    assert json.loads(p.get[0][0][1])["delay"] == pytest.approx(new_delay)
    # Messages held at the old delay drain first (order is kept): wait until a whole window holds
    # only messages sent after the change.
    end = time.monotonic() + 120
    while time.monotonic() < end:
        p = probe(master_run, {"connect": master_ep, "seconds": 30.0, "sub": [K.stats("netem")],
                               "until": {K.stats("netem"): STATS_WINDOWS}})
        last = p.json(K.stats("netem"))[-1]
        hold = last["master/state"]["hold_ms"]
        if hold["p50"] is not None and new_delay * 1e3 - 1e-6 <= hold["p50"] <= hold["max"] <= \
                (new_delay + jitter) * 1e3 + 1e-6:
            print(f"after setting delay {new_delay}: settings {last['settings']}, hold {hold}")
            assert last["settings"]["delay"] == pytest.approx(new_delay)
            return
    raise AssertionError(f"the proxy never held for exactly {new_delay} s: {last['master/state']}")


def check_link_cut(master_run: Runner, slave_run: Runner, master_ep: str, slave_ep: str) -> None:
    """With the proxy gone, nothing crosses between the sites, and on the lockstep clock nothing
    steps: the sites stay up, waiting for it."""
    time.sleep(0.5)  # the step under way when it went completes or is lost with it
    pm = master_run({"connect": master_ep, "seconds": 1.5, "sub": [K.link_slave_state, K.master_state],
                     "alive": K.all_alive})
    ps = slave_run({"connect": slave_ep, "seconds": 1.5, "sub": [K.link_master_state, K.slave_state],
                    "alive": K.all_alive})
    m, s = finish(pm), finish(ps)
    print(f"link cut: alive at master site {sorted(m.alive)}, at slave site {sorted(s.alive)}")
    assert not m.samples[K.link_slave_state], "slave states reach the master site without the proxy"
    assert not s.samples[K.link_master_state], "master states reach the slave site without the proxy"
    assert not m.samples[K.master_state] and not s.samples[K.slave_state], "a site steps without the clock"
    assert K.alive("netem") not in m.alive + s.alive
    assert K.alive("master") in m.alive and K.alive("slave") in s.alive
    assert K.alive("master") not in s.alive and K.alive("slave") not in m.alive


def wait_resumed(slave_run: Runner, slave_ep: str, timeout: float = 120) -> float:
    """Until the slave steps again and tracks (out of its hold); returns the seconds it took."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        s = probe(slave_run, {"connect": slave_ep, "seconds": 0.5, "sub": [K.slave_state]})
        states = [msg for _, msg in s.states(K.slave_state, SlaveState)]
        if states and not states[-1].hold:
            return time.monotonic() - t0
    raise AssertionError(f"slave still on hold {timeout} s after the proxy came back")


def check_unreachable(p: Probe, open_: list[tuple[str, int]], closed: list[tuple[str, int]]) -> None:
    result = {(h, port): r for h, port, r in p.tcp}
    print(f"tcp from the site: {result}")
    for target in open_:
        assert result[target] == "open", f"{target} should be reachable: {result[target]}"
    for target in closed:
        assert result[target] != "open", f"{target} is reachable from the other site"


# ---------------------------------------------------------------------------------------------
# The lockstep matrix across the sites: many runs, each under its own key prefix, through the
# deployment's routers and a proxy started beside the deployment's own.

# A Zenoh client that prints every sample of the key expression argv[2] (on the router argv[1], retried
# for a minute while it does not listen) as one JSON line [key, base64 payload], after a first line
# "ready" once it has subscribed, until its stdin closes.
BUS = r"""
import base64, json, sys, threading, time, zenoh
c = zenoh.Config()
for k, v in (("mode", '"client"'), ("connect/endpoints", json.dumps([sys.argv[1]])),
             ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
    c.insert_json5(k, v)
lines, lock = [], threading.Lock()
def out(x):  # never blocks Zenoh's thread on the pipe: a writer sends what came, every 20 ms
    line = json.dumps([str(x.key_expr), base64.b64encode(x.payload.to_bytes()).decode()]) + "\n"
    with lock:
        lines.append(line)
def writer():
    while True:
        time.sleep(0.02)
        with lock:
            batch = "".join(lines)
            lines.clear()
        if batch:
            sys.stdout.write(batch)
            sys.stdout.flush()
threading.Thread(target=writer, daemon=True).start()
for attempt in range(120):  # a client's open fails while its router is not listening yet
    try:
        s = zenoh.open(c)
        break
    except zenoh.ZError:
        time.sleep(0.5)
else:
    sys.exit(f"no router answered on {sys.argv[1]} for a minute")
with s:
    sub = s.declare_subscriber(sys.argv[2], out)
    with lock:
        lines.append('"ready"\n')
    sys.stdin.read()
    sub.undeclare()
    time.sleep(0.1)  # the writer's last batch
"""


class Bus:
    """:data:`BUS` run where ``argv_prefix`` runs Python (a site's container); its samples fed to
    the streams subscribed by key."""

    def __init__(self, argv_prefix: list[str], endpoint: str, key_expr: str, timeout: float = 120.0) -> None:
        self.proc = subprocess.Popen([*argv_prefix, "-c", BUS, endpoint, key_expr], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.streams: dict[str, SeqStream] = {}
        self.ready = threading.Event()
        self.reader = threading.Thread(target=self._read, daemon=True, name=f"bus {key_expr}")
        self.reader.start()
        if not self.ready.wait(timeout):
            err = self.proc.stderr.read() if self.proc.poll() is not None and self.proc.stderr else ""
            raise AssertionError(f"the bus on {endpoint} did not subscribe (exit status {self.proc.poll()}) {err}")

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            got = json.loads(line)
            if got == "ready":
                self.ready.set()
                continue
            stream = self.streams.get(got[0])
            if stream is not None:
                stream.add(base64.b64decode(got[1]))

    def subscribe(self, key: str, stream: SeqStream) -> Callable[[], None]:
        self.streams[key] = stream
        return lambda: self.streams.pop(key, None)

    def close(self) -> str:
        """Stop it; its error output (empty when all went well)."""
        assert self.proc.stderr is not None
        procs.end_by_stdin(self.proc)
        self.reader.join(30)
        return self.proc.stderr.read()


class SiteServers:
    """A lockstep run's services started in the sites' own places, as forks of a fork server there
    (tests/harness/forkserver.py), each with its site's transport flags; the sites' messages heard
    through a :class:`Bus` at each site. Meets :class:`tests.harness.lockstep.Sites`.

    Args:
        servers: For ``netem``, ``master`` and ``slave``: the fork server where it runs.
        flags: For each of them, its Zenoh flags there (mode, endpoints, ``--cfg``).
        buses: Key suffix (``master/state``, ``slave/state``) -> the bus that hears it.
        log_dir: Where the logs go, in the servers' file systems.
    """

    def __init__(self, servers: dict[str, forkserver.Server], flags: dict[str, list[str]], buses: dict[str, Bus],
                 log_dir: str) -> None:
        self.servers, self.flags, self.buses, self.log_dir = servers, flags, buses, log_dir

    def start(self, prefix: str, name: str, args: list[str]) -> forkserver.Forked:
        return self.servers[name].start(f"{self.log_dir}/{prefix}/{name}.log", name, *self.flags[name],
                                        "--prefix", prefix, *args)

    def subscribe(self, key: str, stream: SeqStream) -> Callable[[], None]:
        return self.buses[key.split("/", 1)[1]].subscribe(key, stream)


def check_matrix_across_sites(python: dict[str, list[str]], master_ep: str, slave_ep: str, log_dir: str,
                              tail: Callable[[str, str], str], flags: list[str]) -> None:
    """The lockstep matrix (:func:`tests.harness.lockstep.matrix_cases`) across the sites: each
    run's proxy, master and slave forked by a fork server where ``python[name]`` runs Python (the
    proxy a peer of both routers, each site a client of its own), heard by a :class:`Bus` at each
    site; every run equal to the in-process loop's (:func:`tests.harness.lockstep.check_equal`).

    Args:
        python: For ``netem``, ``master`` and ``slave``: the command that runs Python there.
        master_ep, slave_ep: The sites' routers.
        log_dir: Where the services' logs go, there.
        tail: ``(prefix, name)`` -> the end of that service's log, shown for a run that failed.
        flags: Zenoh flags every service gets (``--cfg ...``).
    """
    site_flags = {"netem": ["-m", "peer", "-e", master_ep, "-e", slave_ep, *flags],
                  "master": ["-m", "client", "-e", master_ep, *flags],
                  "slave": ["-m", "client", "-e", slave_ep, *flags]}
    cases = lockstep.matrix_cases()
    t0 = time.monotonic()
    servers = {name: forkserver.Server(argv) for name, argv in python.items()}
    buses: dict[str, Bus] = {}
    try:
        # The buses are the routers' first clients: they retry until their router listens.
        buses["master/state"] = Bus(python["master"], master_ep, "*/master/state")
        buses["slave/state"] = Bus(python["slave"], slave_ep, "*/slave/state")
        runs = lockstep.run_cases(SiteServers(servers, site_flags, buses, log_dir), cases)
    finally:
        errors = {key: bus.close() for key, bus in buses.items()}
        for server in servers.values():
            server.close()
    print(f"{len(runs)} lockstep runs across the sites in {time.monotonic() - t0:.0f} s")
    assert not any(errors.values()), errors
    failed = {}
    for case, run in runs.items():
        try:
            lockstep.check_equal(run)
        except AssertionError as exc:
            failed[case.id] = f"{exc}\n" + "\n".join(f"{n}: {tail(run.prefix, n)}" for n in python)
    assert len(runs) == len(cases), f"{len(runs)} of {len(cases)} runs"
    assert not failed, "\n".join(f"{k}: {v}" for k, v in failed.items())
