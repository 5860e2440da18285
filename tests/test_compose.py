"""The compose stack, really built and run: two sites joined only by the netem proxy.

Where a Docker engine answers (``docker info``), this builds the image (on a local Debian base made
by ``scripts/make-base-image.sh`` when no registry can be reached), brings ``docker-compose.yml``
up with a 250 ms delay under a unique project name, and checks from inside each site, with a small
Zenoh client run in the site's containers by ``docker exec`` (what ``docker compose exec -T`` does):

* netem is the only container on both site networks, and neither site can open a TCP connection
  to the other site's router;
* the delay measured four ways (the proxy's hold and age statistics, the age of the delayed
  streams at each site, the slave's echo of the master's send time) is 250 ms;
* the slave tracks the delayed master: its reference is the master's state it echoes (but for
  the ticks its rate limit spends catching up after a stall), and its position follows it;
* the delay changes at run time through the proxy's queryable;
* with netem stopped, nothing crosses and the slave enters its watchdog hold; restarted, the
  slave resumes.

Everything is brought down in a ``finally``, whatever failed. Where no engine answers, the test
is skipped with the reason. The checks and the probe are shared with ``tests/test_netns.py``.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import pytest

from shared.messages import MasterState, SlaveState
from shared.transport.keys import Keys
from tests.harness.net import free_port

ROOT = Path(__file__).resolve().parents[1]
K = Keys("teleop")
DELAY = 0.25
# Tolerances (ms) of the measured delay. The proxy's hold is its own sleep, late only by its wake-up;
# an age adds the transport, which on an idle machine has a median of about 1 ms, but on a loaded
# 2-core one (other jobs, ~10 Python processes here) was seen at 64 ms for a whole window. So the
# delay itself is judged by the hold and by the least age (within a few ms of it), the median age
# only against gross errors (a doubled delay).
HOLD_TOL_MS, AGE_MIN_TOL_MS, AGE_P50_TOL_MS = 5.0, 5.0, 200.0


@dataclass(frozen=True)
class Bounds:
    """Upper bounds of the timing checks for how well the sites' loops kept time in the sample
    (``tests.test_services.conditions`` on their own stats). ``None``: not judged. The lower bounds
    (nothing arrives before the delay, nothing dropped, the slave's reference is the master's state)
    hold on any machine and are always checked."""

    hold_ms: float | None  # proxy hold above the delay
    age_min_ms: float | None  # least age above the delay
    age_p50_ms: float | None  # median age above the delay
    held: float | None  # fraction of slave states on watchdog hold while the link is up
    exact: float | None  # least fraction of slave references equal to the echoed master state
    rms_rad: float | None  # tracking error, rms(q_s - q_ref)


# Loaded: seen on a 2-core host slowed ~3x (a 10M-step Python loop 1.9-2.9 s instead of ~0.6 s) with
# the loops overrunning up to 30 %: hold +6 ms, tracking 0.12 rad. Overloaded: the loops run at a
# fraction of 1 kHz and timing says nothing about the system; what cannot depend on time is kept.
BOUNDS = {"quiet": Bounds(HOLD_TOL_MS, AGE_MIN_TOL_MS, AGE_P50_TOL_MS, 0.05, 0.95, 0.1),
          "loaded": Bounds(20.0, 20.0, 400.0, 0.2, 0.8, 0.2),
          "overloaded": Bounds(None, None, None, None, None, None)}


def within(value: float, bound: float | None) -> bool:
    return bound is None or value <= bound


OFFICIAL_BASE = "python:3.11-slim"
LOCAL_BASE = "teleop-base:bookworm"
IMAGE_REPO = "teleop-lab"

# A Zenoh client small enough to pass as `python3 -c` into a container or a network namespace.
# argv[1] is a JSON spec: "tcp" [[host, port]] to try to connect to (before Zenoh), "connect" one
# router endpoint, "get" [[selector, payload]], "sub" [keys] collected for "seconds", "alive" a
# liveliness key expression. Prints one JSON object; payloads come back base64-encoded.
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
    c = zenoh.Config()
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
        time.sleep(spec.get("seconds", 0))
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
# The checks, shared with test_netns.py: what a deployment across two sites must show.

def sample_sites(master_run: Runner, slave_run: Runner, master_ep: str, slave_ep: str,
                 seconds: float = 3.0) -> tuple[Probe, Probe]:
    """Sample both sites at once (so the master's states and the slave's echoes overlap)."""
    pm = master_run({"connect": master_ep, "seconds": seconds,
                     "sub": [K.stats("netem"), K.stats("master"), K.master_state, K.link_slave_state]})
    ps = slave_run({"connect": slave_ep, "seconds": seconds,
                    "sub": [K.stats("slave"), K.link_master_state, K.slave_state]})
    return finish(pm), finish(ps)


def check_delay_and_tracking(m: Probe, s: Probe, delay: float = DELAY) -> dict[str, float | str]:
    """The delay measured four ways is ``delay``; the slave tracks the delayed master.

    The timing bounds follow how well the loops kept time meanwhile (``BOUNDS``, the level returned
    under ``level``); when they are not judged, a warning says so in the run's summary."""
    from tests.test_services import conditions

    d_ms = delay * 1e3
    level, why = conditions([m.json(K.stats("master")), s.json(K.stats("slave"))], proxy=m.json(K.stats("netem")))
    b = BOUNDS[level]
    print(f"sites during the sample: {why}")
    report: dict[str, float | str] = {"level": level, "conditions": why}
    if level == "overloaded":
        warnings.warn(f"timing upper bounds and tracking not judged, {why}", stacklevel=2)
    # 1. The proxy's own statistics (its monotonic clock for hold, wall clock for age).
    windows = [w for w in m.json(K.stats("netem")) if w["master/state"]["window_released"] > 100]
    assert windows, f"no netem statistics with traffic at the master site: {m.json(K.stats('netem'))[-1:]}"
    last = windows[-1]
    assert last["settings"]["delay"] == pytest.approx(delay)
    for name in ("master/state", "slave/state"):
        w = last[name]
        print(f"netem {name}: hold {w['hold_ms']}, age {w['age_ms']}, wake late {w['wake_late_ms']}, "
              f"release {w['release_ms']}, dropped {w['dropped']}")
        assert d_ms <= w["hold_ms"]["p50"] and within(w["hold_ms"]["p50"] - d_ms, b.hold_ms), (level, w)
        assert d_ms <= w["age_ms"]["p50"] and within(w["age_ms"]["p50"] - d_ms, b.age_p50_ms), (level, w)
        assert w["dropped"] == 0, w
    report["netem_hold_p50_ms"] = last["master/state"]["hold_ms"]["p50"]
    # 2. The age of each delayed stream where it arrives (the sites share one clock here).
    for probe_, key, cls in ((m, K.link_slave_state, SlaveState), (s, K.link_master_state, MasterState)):
        got = probe_.states(key, cls)
        assert len(got) > 500, f"{key}: only {len(got)} samples in the window"
        age = np.array([t - msg.t_send for t, msg in got]) * 1e3
        print(f"{key} age at its site ({len(got)} samples): {ms(age)}")
        assert d_ms - 0.5 <= age.min() and within(age.min() - d_ms, b.age_min_ms), (level, ms(age))
        assert within(np.median(age) - d_ms, b.age_p50_ms), (level, ms(age))
        report[f"{key}_age_p50_ms"] = float(np.median(age))
    # 3. The slave's echo of the master's send time: delay, plus at most a tick, plus transport.
    slave = [msg for _, msg in s.states(K.slave_state, SlaveState)]
    assert len(slave) > 500, f"only {len(slave)} slave states"
    echo = np.array([x.t_send - x.echo_t_send for x in slave if x.echo_seq >= 0]) * 1e3
    print(f"slave t_send - echoed master t_send: {ms(echo)}")
    assert d_ms <= echo.min() and within(echo.min() - d_ms, b.age_min_ms), (level, ms(echo))
    assert within(np.median(echo) - d_ms, b.age_p50_ms), (level, ms(echo))
    report["slave_echo_p50_ms"] = float(np.median(echo))
    # 4. Tracking: the reference is exactly the echoed master state (K_p = 1 in the scenario), and
    # the slave follows it. While the link is up the slave should not hold, but its watchdog (0.1 s)
    # rightly trips when a loaded machine stalls a stream that long: a few per cent are tolerated,
    # and held states (reference = where it stopped) are left out of the comparison.
    master = {msg.seq: np.asarray(msg.q) for _, msg in m.states(K.master_state, MasterState)}
    rate = len(master) / (max(master) - min(master) + 1) if master else 0.0
    print(f"master states seen at the master site: {len(master)} (seq coverage {rate:.2f})")
    held = sum(x.hold for x in slave)
    print(f"slave on hold in {held} of {len(slave)} states while the link was up")
    assert within(held / len(slave), b.held), f"slave on hold in {held} of {len(slave)} states ({level})"
    report["hold_fraction"] = held / len(slave)
    pairs = [(np.asarray(x.q_ref), master[x.echo_seq]) for x in slave if x.echo_seq in master and not x.hold]
    assert len(pairs) > 200, f"only {len(pairs)} slave states echo a master state sampled in the window"
    ref, qm = map(np.array, zip(*pairs, strict=True))
    # The slave rate-limits its reference (v_max), so after a stalled stream catches up in a burst
    # it reaches the master's position a few ticks later; otherwise the two are the same numbers.
    diff = np.abs(ref - qm).max(axis=1)
    exact = float(np.mean(diff < 1e-9))
    print(f"slave reference == echoed master position in {exact:.1%} of {len(pairs)} states, max diff {diff.max():.4f}")
    if b.exact is not None:
        assert exact >= b.exact and diff.max() < 0.05, (exact, diff.max(), level)
    report["reference_exact_fraction"] = exact
    q, q_ref = np.array([x.q for x in slave]), np.array([x.q_ref for x in slave])
    err = np.sqrt(np.mean((q - q_ref) ** 2, axis=0))
    travel = np.ptp(q_ref, axis=0)
    print(f"tracking: rms(q_s - q_ref) {err} rad over a window where q_ref moved {travel} rad")
    # Bounds that tell following from not following (the master swings about +-0.6 rad), not the
    # controller's accuracy: a loaded 2-core machine makes the 1 kHz loops overrun, seen up to 0.06.
    assert within(float(err.max()), b.rms_rad), (err, level)
    moved = np.ptp(q, axis=0)
    if b.rms_rad is not None:
        assert np.all((moved >= 0.5 * travel) | (travel < 0.1)), f"slave moved {moved} rad, its reference {travel}"
    report["tracking_rms_rad"] = float(err.max())
    return report


def check_runtime_delay(master_run: Runner, master_ep: str, new_delay: float, level: str = "quiet") -> None:
    """Set the delay through the proxy's queryable; the proxy then holds messages for it (late by at
    most the hold bound of ``level``, how the loops kept time in the last sample)."""
    p = probe(master_run, {"connect": master_ep, "get": [[K.netem_config, json.dumps({"delay": new_delay})]]})
    assert len(p.get[0]) == 1 and p.get[0][0][0], p.get
    assert json.loads(p.get[0][0][1])["delay"] == pytest.approx(new_delay)
    # Messages held at the old delay drain first (order is kept), so skip a window.
    p = probe(master_run, {"connect": master_ep, "seconds": 2.6, "sub": [K.stats("netem")]})
    last = p.json(K.stats("netem"))[-1]
    print(f"after setting delay {new_delay}: settings {last['settings']}, hold {last['master/state']['hold_ms']}")
    assert last["settings"]["delay"] == pytest.approx(new_delay)
    hold = last["master/state"]["hold_ms"]["p50"]
    assert new_delay * 1e3 <= hold and within(hold - new_delay * 1e3, BOUNDS[level].hold_ms), (level, hold)


def check_link_cut(master_run: Runner, slave_run: Runner, master_ep: str, slave_ep: str) -> None:
    """With the proxy gone, nothing crosses between the sites and the slave holds (watchdog)."""
    time.sleep(0.5)  # the last messages the proxy held are released or lost with it
    pm = master_run({"connect": master_ep, "seconds": 1.5, "sub": [K.link_slave_state], "alive": K.all_alive})
    ps = slave_run({"connect": slave_ep, "seconds": 1.5, "sub": [K.link_master_state, K.slave_state],
                    "alive": K.all_alive})
    m, s = finish(pm), finish(ps)
    print(f"link cut: alive at master site {sorted(m.alive)}, at slave site {sorted(s.alive)}")
    assert not m.samples[K.link_slave_state], "slave states reach the master site without the proxy"
    assert not s.samples[K.link_master_state], "master states reach the slave site without the proxy"
    assert K.alive("netem") not in m.alive + s.alive
    assert K.alive("master") not in s.alive and K.alive("slave") not in m.alive
    slave = [msg for _, msg in s.states(K.slave_state, SlaveState)]
    assert len(slave) > 300, f"only {len(slave)} slave states"
    assert all(x.hold for x in slave), f"slave not on hold: {sum(not x.hold for x in slave)} of {len(slave)}"
    print(f"slave on hold in all {len(slave)} states after the link was cut")


def wait_resumed(slave_run: Runner, slave_ep: str, timeout: float = 60) -> float:
    """After the proxy is back, the slave leaves its hold; returns the seconds it took."""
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
# Docker plumbing.

def _run(argv: list[str], *, timeout: float = 120, env: dict[str, str] | None = None,
         check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, env=env)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(argv[:6])}... failed ({p.returncode}):\n"
                             f"{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return p


def docker_engine() -> str | None:
    """None if a Docker engine answers, else why not."""
    if shutil.which("docker") is None:
        return "no docker client on PATH"
    try:
        p = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"], capture_output=True, text=True,
                           timeout=30)
    except subprocess.TimeoutExpired:
        return "docker info did not answer within 30 s"
    if p.returncode != 0 or not p.stdout.strip():
        return f"docker info: no engine answers ({(p.stderr or p.stdout).strip()[:300]})"
    return None


def compose_command() -> list[str] | None:
    for cmd in (["docker", "compose"], ["docker-compose"]):
        if shutil.which(cmd[0]) and subprocess.run([*cmd, "version"], capture_output=True).returncode == 0:
            return cmd
    return None


def image_exists(tag: str) -> bool:
    return subprocess.run(["docker", "image", "inspect", tag], capture_output=True).returncode == 0


def base_image() -> str:
    """The official slim image if here or pullable, else the local Debian base (made if missing)."""
    if os.environ.get("TELEOP_BASE_IMAGE"):
        return os.environ["TELEOP_BASE_IMAGE"]
    for tag in (OFFICIAL_BASE, LOCAL_BASE):
        if image_exists(tag):
            break
    else:
        pulled = subprocess.run(["docker", "pull", OFFICIAL_BASE], capture_output=True, text=True, timeout=300)
        if pulled.returncode == 0:
            return OFFICIAL_BASE
        print(f"no registry ({pulled.stderr.strip()[:200]}): making {LOCAL_BASE} from Debian's packages")
        tag = LOCAL_BASE
    if tag == LOCAL_BASE:
        # Also refreshes the wheel folder (skipped when its stamp matches the dependencies).
        _run(["bash", str(ROOT / "scripts" / "make-base-image.sh")], timeout=1800)
    return tag


BUILD_INPUTS = ["Dockerfile", ".dockerignore", "pyproject.toml", "README.md", "docker/wheels/.stamp"]
BUILD_DIRS = ["shared", "master_app", "slave_app", "netem", "web"]


def source_digest(base: str) -> str:
    """A digest of what goes into the image: an unchanged tree reuses the image without a build."""
    h = hashlib.sha256(_run(["docker", "image", "inspect", "-f", "{{.Id}}", base]).stdout.encode())
    files = [ROOT / f for f in BUILD_INPUTS] + sorted(
        p for d in BUILD_DIRS for p in (ROOT / d).rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix not in (".pyc", ".nbi", ".nbc"))
    for p in files:
        if p.exists():
            h.update(str(p.relative_to(ROOT)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def build_image() -> str:
    if os.environ.get("TELEOP_TEST_IMAGE"):  # an image built beforehand, e.g. by `docker compose build`
        return os.environ["TELEOP_TEST_IMAGE"]
    base = base_image()
    tag = f"{IMAGE_REPO}:test-{source_digest(base)}"
    if image_exists(tag):
        print(f"image {tag} is up to date (base {base}): no build")
        return tag
    t0 = time.monotonic()
    _run(["docker", "build", "--build-arg", f"BASE_IMAGE={base}", "-t", tag, str(ROOT)], timeout=3000)
    print(f"built {tag} on {base} in {time.monotonic() - t0:.0f} s")
    # Older test images of this repository only take disk space now.
    old = _run(["docker", "image", "ls", IMAGE_REPO, "--format", "{{.Repository}}:{{.Tag}}"]).stdout.split()
    stale = [t for t in old if t.startswith(f"{IMAGE_REPO}:test-") and t != tag]
    if stale:
        _run(["docker", "rmi", *stale], check=False)
    return tag


@dataclass
class Stack:
    cmd: list[str]
    env: dict[str, str]
    services: list[str]

    def __call__(self, *args: str, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess:
        return _run([*self.cmd, *args], timeout=timeout, env=self.env, check=check)

    def container(self, service: str) -> str:
        cid = self("ps", "-q", service).stdout.strip()
        assert cid, f"no container for {service}"
        return cid

    def runner(self, service: str) -> Runner:
        # `docker exec` on the service's container: what `compose exec -T` does, without starting
        # a compose process (docker-compose v1 is a Python program) for every probe.
        cid = self.container(service)
        return lambda spec: start_probe(["docker", "exec", cid, "python3"], spec)

    def networks(self, service: str) -> dict[str, str]:
        """Network name (without the project prefix) -> the container's address on it."""
        out = _run(["docker", "inspect", "-f", "{{json .NetworkSettings.Networks}}", self.container(service)]).stdout
        project = self.env["COMPOSE_PROJECT_NAME"]
        return {name.removeprefix(f"{project}_"): n["IPAddress"] for name, n in json.loads(out).items()}

    def wait_healthy(self, timeout: float = 600) -> float:
        t0 = time.monotonic()
        ids = {s: self.container(s) for s in self.services}
        while True:
            fmt = "{{.State.Status}} {{.State.Health.Status}}"
            states = {s: _run(["docker", "inspect", "-f", fmt, cid]).stdout.split() for s, cid in ids.items()}
            if all(st == ["running", "healthy"] for st in states.values()):
                return time.monotonic() - t0
            # "unhealthy" may still turn healthy (a slow start on a loaded machine); a restart may not.
            bad = {s: st for s, st in states.items() if st[0] != "running"}
            if bad or time.monotonic() - t0 > timeout:
                raise AssertionError(f"services not healthy after {time.monotonic() - t0:.0f} s: {states}")
            time.sleep(1)


@pytest.fixture
def stack() -> Iterator[Stack]:
    reason = docker_engine()
    if reason:
        print(f"SKIP test_compose: {reason}")
        pytest.skip(reason)
    cmd = compose_command()
    if cmd is None:
        pytest.skip("a Docker engine answers but neither `docker compose` nor `docker-compose` is installed")
    t0 = time.monotonic()
    image = build_image()
    t_build = time.monotonic() - t0
    project = f"teleop-test-{os.getpid()}-{int(time.time()) % 100000}"
    env = {**os.environ, "COMPOSE_PROJECT_NAME": project, "TELEOP_IMAGE": image, "TELEOP_DELAY": str(DELAY),
           "TELEOP_WEB_PORT": str(free_port()), "TELEOP_SCENARIO": "paper-2dof-sine"}
    for var in ("TELEOP_PREFIX", "TELEOP_JITTER", "TELEOP_LOSS", "ZENOH_CONFIG"):
        env.pop(var, None)
    services = ["router_m", "router_s", "master", "slave", "netem"]
    if (ROOT / "web" / "app.py").exists():
        services.append("web")
    else:
        print("web/app.py is not there yet: the stack runs without the web service")
    st = Stack([*cmd, "-f", str(ROOT / "docker-compose.yml")], env, services)
    try:
        st("up", "-d", "--no-build", *services, timeout=900)
        t_up = st.wait_healthy()
        print(f"image ready in {t_build:.0f} s; stack {project} healthy {t_up:.0f} s after up")
        yield st
    except BaseException:
        print(st("logs", "--no-color", "--tail", "40", check=False).stdout[-8000:], file=sys.stderr)
        raise
    finally:
        down = st("down", "--volumes", "--remove-orphans", "--timeout", "10", timeout=180, check=False)
        assert down.returncode == 0, down.stderr
        left = _run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"]).stdout
        assert not left.strip(), f"containers left after down: {left}"


# Cold (no image in the engine), the fixture debootstraps a base and builds the image: 3-5 min here,
# so the run's 15-min bound per test (pyproject.toml) would be short on a host a few times slower.
@pytest.mark.timeout(1800)
def test_compose_two_sites_through_netem(stack: Stack) -> None:
    t0 = time.monotonic()
    m_ep, s_ep = "tcp/router_m:7447", "tcp/router_s:7447"
    # The layout: netem is the only container on both site networks.
    nets = {s: stack.networks(s) for s in stack.services}
    print(f"networks: {nets}")
    both = [s for s, n in nets.items() if {"master_site", "slave_site"} <= n.keys()]
    assert both == ["netem"], both
    assert "slave_site" not in nets["router_m"] and "master_site" not in nets["router_s"]
    rm, rs = (nets["router_m"]["master_site"], 7447), (nets["router_s"]["slave_site"], 7447)
    # No TCP path from one site to the other's router (from the router and the service of each site).
    sites = (("router_m", rm, rs), ("master", rm, rs), ("router_s", rs, rm), ("slave", rs, rm))
    probes = [(svc, stack.runner(svc)({"tcp": [own, other]}), own, other) for svc, own, other in sites]
    for svc, proc, own, other in probes:
        print(f"{svc}:", end=" ")
        check_unreachable(finish(proc), [own], [other])
    wait_resumed(stack.runner("slave"), s_ep)  # the link is up end to end: the slave left its start-up hold
    m, s = sample_sites(stack.runner("master"), stack.runner("slave"), m_ep, s_ep)
    report = check_delay_and_tracking(m, s)
    if "web" in stack.services:
        import urllib.request

        with urllib.request.urlopen(f"http://127.0.0.1:{stack.env['TELEOP_WEB_PORT']}/", timeout=10) as r:
            assert r.status == 200
    check_runtime_delay(stack.runner("master"), m_ep, 0.1, str(report["level"]))
    stack("stop", "--timeout", "10", "netem")
    check_link_cut(stack.runner("master"), stack.runner("slave"), m_ep, s_ep)
    stack("start", "netem")
    resumed = wait_resumed(stack.runner("slave"), s_ep)
    print(f"slave resumed {resumed:.1f} s after netem restarted; checks took {time.monotonic() - t0:.0f} s")
    print(f"report: {json.dumps(report)}")
