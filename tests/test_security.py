"""Who may command the slave: Zenoh user/password authentication and access control, as
``teleop secure init`` makes them from the templates in deploy/zenoh/ (router.json5, one client file
per service, credentials.txt with fresh passwords; the test makes its own).

A router started with the generated ``router.json5`` on loopback; test sessions log in as each role
and publish on keys they may and may not write; a read-only ``monitor`` session says what got
through. Then the real services run under it, and a session with valid credentials of another role
tries to take over the slave with a message that would lock the real master out: it never arrives.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from teleop_lab.shared.codec import encode
from teleop_lab.shared.messages import MasterState
from tests.harness.net import wait_for
from tests.harness.procs import ROOT
from tests.harness.stack import SCENARIO, K, Stack

ROLES = ("master", "slave", "netem", "web", "monitor")

# (who, key, allowed): every write key of the system, by its owner and by somebody else.
MATRIX = [
    ("master", K.master_state, True), ("slave", K.slave_state, True),
    ("netem", K.link_master_state, True), ("netem", K.link_slave_state, True),
    ("web", K.operator_command, True), ("web", K.slave_config, True), ("web", K.netem_config, True),
    ("web", K.master_state, False), ("web", K.link_master_state, False), ("slave", K.link_master_state, False),
    ("master", K.link_slave_state, False), ("slave", K.master_state, False), ("netem", K.master_state, False),
    ("master", K.operator_command, False), ("slave", K.operator_command, False),
    ("netem", K.operator_command, False), ("master", K.slave_config, False), ("monitor", K.slave_config, False),
    ("monitor", K.link_master_state, False), ("web", K.stats("slave"), False),
]


@pytest.fixture(scope="module")
def deploy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A deployment made by the real command, as a user makes one."""
    where = tmp_path_factory.mktemp("deploy") / "zenoh"
    out = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli", "secure", "init", str(where)],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return where


def client_conf(deploy: Path, who: str, endpoint: str, credentials: tuple[str, str] | None = None) -> zenoh.Config:
    """The generated client file of ``who``, pointed at ``endpoint``; ``credentials`` replace its login
    (``("", "")``: none at all)."""
    conf = zenoh.Config.from_file(str(deploy / f"{who}.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "3000")
    if credentials == ("", ""):
        conf.insert_json5("transport/auth/usrpwd", "{}")
    elif credentials is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": credentials[0], "password": credentials[1]}))
    return conf


def open_retry(conf: zenoh.Config, timeout: float = 60.0) -> zenoh.Session:
    end = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if time.monotonic() > end:
                raise
            time.sleep(0.5)


class SecuredStack(Stack):
    """The generated router.json5's router, and the services as its clients (real time)."""

    def __init__(self, tmp: Path, deploy: Path) -> None:
        super().__init__(tmp, clock="realtime")
        self.deploy = deploy

    def boot_router(self) -> SecuredStack:
        self.start("router", "-c", str(self.deploy / "router.json5"), "--listen", self.endpoint)
        self.session = open_retry(client_conf(self.deploy, "monitor", self.endpoint))
        return self

    def boot_services(self) -> SecuredStack:
        from teleop_lab.shared.transport import live_metrics as live

        self.slave_stream, self.stats = live.StreamRecorder(), live.StatsRecorder()
        self.truth_stream = live.StreamRecorder()
        self._subs = [self.session.declare_subscriber(K.slave_state, self.slave_stream),
                      self.session.declare_subscriber(K.slave_truth, self.truth_stream),
                      self.session.declare_subscriber(K.all_stats, self.stats)]
        ep = ["-e", self.endpoint]
        self.start("netem", "-c", str(self.deploy / "netem.json5"), *ep, "--delay", "0.25")
        for name in ("slave", "master"):
            self.start(name, "-c", str(self.deploy / f"{name}.json5"), "-m", "client", *ep, "--scenario", SCENARIO)
        self.wait_alive({"netem", "slave", "master"})
        assert self.wait_tracking(60), "the slave never tracked under access control"
        return self


@pytest.fixture
def secured(tmp_path: Path, deploy: Path) -> Iterator[SecuredStack]:
    s = SecuredStack(tmp_path, deploy)
    try:
        yield s.boot_router()
    finally:
        s.close()


def test_each_role_writes_only_its_keys(secured: SecuredStack) -> None:
    got: list[tuple[str, bytes]] = []
    sub = secured.session.declare_subscriber("teleop/**", lambda x: got.append((str(x.key_expr), x.payload.to_bytes())))
    sessions = {who: open_retry(client_conf(secured.deploy, who, secured.endpoint)) for who in ROLES}
    try:
        time.sleep(1.0)  # the monitor's subscription reaches the router before the puts
        for who, key, _ in MATRIX:
            for _ in range(3):
                sessions[who].put(key, f"{who}->{key}".encode())
        assert wait_for(lambda: sum(1 for _, p in got if p.startswith(b"web->teleop/operator")) == 3, 10)
        time.sleep(1.0)
    finally:
        for s in sessions.values():
            s.close()
        sub.undeclare()
    delivered = {(who, key): sum(1 for k, p in got if k == key and p == f"{who}->{key}".encode())
                 for who, key, _ in MATRIX}
    print("\n" + "\n".join(f"{who:8s} {key:28s} {'allowed' if ok else 'refused'}: {delivered[who, key]} of 3 delivered"
                           for who, key, ok in MATRIX))
    for who, key, ok in MATRIX:
        assert delivered[who, key] == (3 if ok else 0), f"{who} on {key}"


@pytest.mark.parametrize("credentials", [("master", "wrong-password"), ("rogue", "rogue"), ("", "")],
                         ids=["wrong-password", "unknown-user", "no-credentials"])
def test_bad_credentials_cannot_connect(secured: SecuredStack, credentials: tuple[str, str]) -> None:
    got: list[bytes] = []
    sub = secured.session.declare_subscriber(K.master_state, lambda x: got.append(x.payload.to_bytes()))
    with pytest.raises(zenoh.ZError):
        rogue = zenoh.open(client_conf(secured.deploy, "master", secured.endpoint, credentials))
        try:  # if it ever opens, what it sends must still not arrive (and the test fails above)
            rogue.put(K.master_state, b"rogue")
            time.sleep(0.5)
        finally:
            rogue.close()
    time.sleep(0.3)
    sub.undeclare()
    assert got == []


def test_services_run_and_a_rogue_cannot_take_the_slave(secured: SecuredStack) -> None:
    """The real services under the generated configs; then the operator's login (valid, wrong role)
    floods ``link/master/state`` with a valid message whose seq is far in the future: taken, it
    would lock the real master out for good (tests/test_faults.py::test_slave_recovers_from_future_seq)
    and drive the slave to q = 2 rad."""
    s = secured.boot_services()
    time.sleep(2.0)
    stale0 = s.counter("slave", "master_stale")
    z = [0.0, 0.0]
    evil = encode(MasterState(seq=10**15, t_send=time.time(), q=[2.0, 2.0], dq=z, ddq=z, tau_h=z, tau_f=z,
                              f_h=z, f_e_echo=z))
    with open_retry(client_conf(s.deploy, "web", s.endpoint)) as rogue:
        t0 = time.time()
        for _ in range(200):
            rogue.put(K.link_master_state, evil)
            time.sleep(0.005)
    time.sleep(2.5)
    series = s.slave_since(t0)
    stale = s.counter("slave", "master_stale") - stale0
    print(f"\nafter 200 rogue messages: slave in hold {series['hold'].mean():.1%}, max |q_ref| "
          f"{abs(series['q_ref']).max():.3f} rad, stale counted {stale}")
    # Taken, the rogue's message would make every later real one stale (thousands a second) and hold
    # the slave for good; a loaded machine's own stalls trip the watchdog now and then, never for good.
    assert stale < 10 and not series["hold"][-200:].all(), "the real master was locked out"
    assert abs(series["q_ref"]).max() < 1.5, "the slave took the rogue's reference"
    assert all(p.poll() is None for p in s.procs.values())
