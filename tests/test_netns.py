"""Three hosts on one machine: network namespaces joined by veth pairs, the real services inside.

    master host 10.77.1.1 --veth-- 10.77.1.2 proxy host 10.77.2.1 --veth-- 10.77.2.2 slave host
    router + master                 netem (peer, both)                       router + slave

The proxy host is the only one with a leg in both nets, and it does not forward IP (the master and
slave hosts even have their default route through it, so only that stops them). Every service is
started with ``ip netns exec`` and explicit ``--listen``/``--connect`` endpoints, exactly as on real
hosts, on the lockstep clock (``TELEOP_CLOCK=lockstep``), and the checks are those of
``tests/test_compose.py`` (``tests/harness/sites.py``): the layout, every step once and equal to the
in-process experiment's, the delay exact in steps, changed at run time, netem stopped -> nothing
crosses and nothing steps, restarted -> the run goes on.
The lockstep matrix of tests/test_lockstep.py (88 runs) runs across the three hosts too,
each run's services forked on their hosts (tests/harness/forkserver.py), byte for byte the
in-process loop's messages.

The addresses exist only inside the namespaces this test creates, so nothing leaves the machine,
and several runs at once do not clash. A fixture finalizer kills every process and deletes the
namespaces (with their veths), also when the test fails. Needs Linux, root and iproute2; skipped
otherwise, with the reason.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import pytest

from teleop_lab.shared.messages import SlaveState
from tests.harness.sites import (
    DELAY,
    DT,
    K,
    Runner,
    check_link_cut,
    check_lockstep_run,
    check_matrix_across_sites,
    check_runtime_delay,
    check_unreachable,
    contiguous,
    finish,
    probe,
    sample_sites,
    start_probe,
    wait_resumed,
)

ROOT = Path(__file__).resolve().parents[1]
M_ADDR, P_M_ADDR, P_S_ADDR, S_ADDR = "10.77.1.1", "10.77.1.2", "10.77.2.1", "10.77.2.2"
PORT = 7447
M_EP, S_EP = f"tcp/{M_ADDR}:{PORT}", f"tcp/{S_ADDR}:{PORT}"
NO_GOSSIP = ["--cfg", "scouting/gossip/enabled:false"]


def why_not() -> str | None:
    if not sys.platform.startswith("linux"):
        return f"network namespaces need Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    if shutil.which("ip") is None:
        return "no `ip` (iproute2) on PATH"
    name = f"tlprobe{os.getpid()}"
    p = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if p.returncode != 0:
        return f"ip netns add fails here: {p.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


def ip(*args: str) -> None:
    p = subprocess.run(["ip", *args], capture_output=True, text=True)
    assert p.returncode == 0, f"ip {' '.join(args)}: {p.stderr.strip()}"


def teleop_argv() -> list[str]:
    script = Path(sys.executable).with_name("teleop")
    return [str(script)] if script.exists() else [sys.executable, "-m", "teleop_lab.shared.cli"]


@dataclass
class Hosts:
    ns: dict[str, str]
    logs: Path
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    def start(self, host: str, name: str, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        log = open(self.logs / f"{name}.log", "ab")  # noqa: SIM115 - owned by the process
        env = {**os.environ, "PYTHONPATH": str(ROOT), "TELEOP_CLOCK": "lockstep", **(env or {})}
        env.pop("ZENOH_CONFIG", None)
        p = subprocess.Popen(["ip", "netns", "exec", self.ns[host], *teleop_argv(), *args], stdout=log,
                             stderr=subprocess.STDOUT, cwd=ROOT, env=env)
        log.close()
        self.procs[name] = p
        return p

    def stop(self, name: str) -> int:
        p = self.procs.pop(name)
        p.terminate()
        try:
            return p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait()

    def runner(self, host: str) -> Runner:
        return lambda spec: start_probe(["ip", "netns", "exec", self.ns[host], sys.executable], spec)

    def start_netem(self, *flags: str) -> None:
        """netem on the proxy host, a peer connected to both routers; the delay as in compose, by env."""
        self.start("proxy", "netem", "netem", "-m", "peer", "-e", M_EP, "-e", S_EP, *NO_GOSSIP, *flags,
                   env={"TELEOP_DELAY": str(DELAY)})

    def wait_alive(self, master_ep: str = M_EP, slave_ep: str = S_EP, timeout: float = 420) -> float:
        """Until each site sees its own services and the proxy (liveliness through its router)."""
        t0 = time.monotonic()
        want = {"master": {K.alive("router"), K.alive("master"), K.alive("netem")},
                "slave": {K.alive("router"), K.alive("slave"), K.alive("netem")}}
        while True:
            dead = {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}
            assert not dead, f"services exited: {dead}\n{self.tails()}"
            seen: dict[str, set[str]] = {}
            for host, ep in (("master", master_ep), ("slave", slave_ep)):
                try:
                    seen[host] = set(probe(self.runner(host), {"connect": ep, "alive": K.all_alive}).alive)
                except AssertionError as e:  # the router is not listening yet
                    seen[host] = {f"(probe failed: {str(e)[-120:]})"}
            if all(want[h] <= seen[h] for h in want):
                return time.monotonic() - t0
            assert time.monotonic() - t0 < timeout, f"not all alive after {timeout} s: {seen}\n{self.tails()}"
            time.sleep(0.5)

    def tails(self) -> str:
        logs = sorted(self.logs.glob("*.log"))
        return "\n".join(f"--- {f.name}\n{f.read_text(errors='replace')[-1500:]}" for f in logs)


@pytest.fixture
def hosts(tmp_path: Path) -> Iterator[Hosts]:
    reason = why_not()
    if reason:
        print(f"SKIP test_netns: {reason}")
        pytest.skip(reason)
    tag = f"tl{os.getpid()}"
    ns = {h: f"{tag}{h[0]}" for h in ("master", "proxy", "slave")}
    h = Hosts(ns, tmp_path)
    try:
        for name in ns.values():
            ip("netns", "add", name)
            ip("-n", name, "link", "set", "lo", "up")
        # veth pairs created directly inside their namespaces: nothing appears in the root namespace.
        ip("-n", ns["master"], "link", "add", f"{tag}mp", "type", "veth", "peer", "name", f"{tag}pm",
           "netns", ns["proxy"])
        ip("-n", ns["proxy"], "link", "add", f"{tag}ps", "type", "veth", "peer", "name", f"{tag}sp",
           "netns", ns["slave"])
        for n, dev, addr in ((ns["master"], f"{tag}mp", M_ADDR), (ns["proxy"], f"{tag}pm", P_M_ADDR),
                             (ns["proxy"], f"{tag}ps", P_S_ADDR), (ns["slave"], f"{tag}sp", S_ADDR)):
            ip("-n", n, "addr", "add", f"{addr}/24", "dev", dev)
            ip("-n", n, "link", "set", dev, "up")
        # Routes to everywhere through the proxy host, which does not forward: it is not a router.
        ip("-n", ns["master"], "route", "add", "default", "via", P_M_ADDR)
        ip("-n", ns["slave"], "route", "add", "default", "via", P_S_ADDR)
        subprocess.run(["ip", "netns", "exec", ns["proxy"], "sysctl", "-qw", "net.ipv4.ip_forward=0"], check=True)
        yield h
    finally:
        print(h.tails())  # shown by pytest when the test failed
        for name in list(h.procs):
            h.stop(name)
        for name in ns.values():
            # Anything still running inside (a probe cut short by a failure) goes with its namespace.
            pids = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except ProcessLookupError:
                    pass
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert not any(n in left for n in ns.values()), f"namespaces left: {left}"


def test_three_hosts_through_netem(hosts: Hosts) -> None:
    t0 = time.monotonic()
    h = hosts
    h.start("master", "router_m", "router", "-l", M_EP, *NO_GOSSIP)
    h.start("slave", "router_s", "router", "-l", S_EP, *NO_GOSSIP)
    time.sleep(1.0)  # the sites' clients exit if their router is not there yet (Zenoh's client default)
    h.start("master", "master", "master", "-m", "client", "-e", M_EP, *NO_GOSSIP)
    h.start("slave", "slave", "slave", "-m", "client", "-e", S_EP, *NO_GOSSIP)
    h.start_netem("--delay", str(DELAY))  # the flag; the restart below takes TELEOP_DELAY
    up = h.wait_alive()
    print(f"services alive {up:.1f} s after start")
    # Only the proxy host reaches both routers; each site reaches its own only.
    reach = {host: finish(h.runner(host)({"tcp": [(M_ADDR, PORT), (S_ADDR, PORT)]}))
             for host in ("master", "proxy", "slave")}
    check_unreachable(reach["master"], [(M_ADDR, PORT)], [(S_ADDR, PORT)])
    check_unreachable(reach["slave"], [(S_ADDR, PORT)], [(M_ADDR, PORT)])
    check_unreachable(reach["proxy"], [(M_ADDR, PORT), (S_ADDR, PORT)], [])
    wait_resumed(h.runner("slave"), S_EP)  # the link is up end to end: the slave left its start-up hold
    m, s = sample_sites(h.runner("master"), h.runner("slave"), M_EP, S_EP)
    report = check_lockstep_run(m, s)
    check_runtime_delay(h.runner("master"), M_EP, 0.1)
    assert h.stop("netem") == 0, h.tails()
    check_link_cut(h.runner("master"), h.runner("slave"), M_EP, S_EP)
    h.start_netem()
    resumed = wait_resumed(h.runner("slave"), S_EP)
    print(f"slave resumed {resumed:.1f} s after netem restarted; test took {time.monotonic() - t0:.0f} s")
    print(f"report: {report}")


def test_three_hosts_lockstep_matrix_equals_in_process(hosts: Hosts) -> None:
    """The lockstep matrix (tests/test_lockstep.py's): every built-in scenario with every law at a
    constant delay and with jitter and loss, and the split, ramped and sine delays (the same in
    compose, tests/test_compose_matrix.py), each run under its own prefix across the three
    hosts: its master on the master host, its slave on the slave host, its proxy on the proxy host,
    each a fork of a fork server on that host, heard by a client at each site. Byte for byte the
    in-process loop's messages, every step, and each service exits 0 when stopped."""
    h = hosts
    h.start("master", "router_m", "router", "-l", M_EP, *NO_GOSSIP)
    h.start("slave", "router_s", "router", "-l", S_EP, *NO_GOSSIP)
    python = {name: ["ip", "netns", "exec", h.ns[host], sys.executable]
              for name, host in (("netem", "proxy"), ("master", "master"), ("slave", "slave"))}
    logs = h.logs / "matrix"
    check_matrix_across_sites(
        python, M_EP, S_EP, str(logs),
        lambda prefix, name: (logs / prefix / f"{name}.log").read_text(errors="replace")[-800:], NO_GOSSIP)


def zenoh_file(path: Path, tls: dict[str, object]) -> Path:
    """A JSON5 configuration with a ``transport/link/tls`` section, as docs/deploy.md shows."""
    path.write_text(json.dumps({"transport": {"link": {"tls": tls}}, "scouting": {"gossip": {"enabled": False}}},
                               indent=2))
    return path


def test_tls_between_sites(hosts: Hosts, tmp_path: Path) -> None:
    """The inter-site link over mutual TLS: data flows; no certificate, or plain TCP, is refused."""
    h, certs = hosts, tmp_path / "certs"
    subprocess.run(["bash", str(ROOT / "scripts" / "make-test-certs.sh"), str(certs), f"router_m=IP:{M_ADDR}",
                    f"router_s=IP:{S_ADDR}", "netem"], check=True, capture_output=True)
    tls_port, local = 7448, f"tcp/127.0.0.1:{PORT}"
    ca = str(certs / "ca.pem")
    for name, host, addr in (("router_m", "master", M_ADDR), ("router_s", "slave", S_ADDR)):
        conf = zenoh_file(tmp_path / f"{name}.json5", {
            "root_ca_certificate": ca, "listen_certificate": str(certs / f"{name}.pem"),
            "listen_private_key": str(certs / f"{name}-key.pem"), "enable_mtls": True})
        # Plain TCP for the site's own services on loopback only; the other site gets TLS only.
        h.start(host, name, "router", "-c", str(conf), "-l", local, "-l", f"tls/{addr}:{tls_port}")
    netem_conf = zenoh_file(tmp_path / "netem.json5", {
        "root_ca_certificate": ca, "connect_certificate": str(certs / "netem.pem"),
        "connect_private_key": str(certs / "netem-key.pem"), "enable_mtls": True, "verify_name_on_connect": True})
    time.sleep(1.0)
    h.start("master", "master", "master", "-m", "client", "-e", local, *NO_GOSSIP)
    h.start("slave", "slave", "slave", "-m", "client", "-e", local, *NO_GOSSIP)
    h.start("proxy", "netem", "netem", "-c", str(netem_conf), "-m", "peer", "-e", f"tls/{M_ADDR}:{tls_port}",
            "-e", f"tls/{S_ADDR}:{tls_port}", "--delay", str(DELAY))
    print(f"services alive over TLS {h.wait_alive(local, local):.1f} s after start")
    wait_resumed(h.runner("slave"), local)
    s = probe(h.runner("slave"), {"connect": local, "seconds": 120.0,
                                  "sub": [K.link_master_state, K.slave_state, K.stats("slave"), K.stats("netem")],
                                  "until": {K.link_master_state: 400, K.slave_state: 400}})
    # Every master state crossed the TLS link, once, in order; the slave acted on each exactly T later.
    got = [msgspec.msgpack.decode(p, type=list)[1] for _, p in s.samples[K.link_master_state]]
    assert len(got) > 300 and contiguous(got), f"{len(got)} master states crossed over TLS, not one per step"
    slave = [x for _, x in s.states(K.slave_state, SlaveState)]
    d = round(DELAY / DT)
    assert slave and all(x.echo_seq == x.seq - d and not x.hold for x in slave if x.seq >= 2 * d), slave[-1:]
    print(f"over TLS: {len(got)} master states, {len(slave)} slave states, each exactly {d} steps behind")
    # From the proxy host: no certificate -> refused; plain TCP to the TLS port -> refused; the
    # routers' TCP listeners are not reachable from outside their host.
    for ep in (f"tls/{S_ADDR}:{tls_port}", f"tcp/{S_ADDR}:{tls_port}"):
        p = h.runner("proxy")({"connect": ep})
        _, err = p.communicate(timeout=60)
        assert p.returncode != 0 and "Unable to connect" in err, (ep, p.returncode, err[-500:])
    check_unreachable(finish(h.runner("proxy")({"tcp": [(S_ADDR, tls_port), (S_ADDR, PORT)]})),
                      [(S_ADDR, tls_port)], [(S_ADDR, PORT)])
