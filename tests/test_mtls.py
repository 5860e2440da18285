"""Mutual TLS between sites, as shipped in deploy/zenoh/router-{master,slave}-mtls.json5.

Two routers on loopback stand for the two sites: the slave site's router dials the master site's
over ``tls/`` with certificates made by scripts/make-test-certs.sh, each demanding the other's
certificate (``enable_mtls``). The real services run as clients of their own site's router over
plain TCP (master and netem at the master site, the slave at the other), so every message between
the sites crosses the TLS link and nothing else: multicast and gossip are off, the routers have no
other link. Checked, on the lockstep clock: every step of both sites arrives, and the slave acts on the master's
message of exactly T earlier, which only that link can have carried; a
client presenting no certificate, or one signed by another CA, is refused and receives nothing;
one with a certificate of the right CA (the positive control) receives the streams.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest
import zenoh

from teleop_lab.shared.messages import SlaveState
from teleop_lab.shared.transport import live_metrics as live
from tests.harness.net import free_port
from tests.harness.procs import ROOT
from tests.harness.router import open_session
from tests.harness.stack import SCENARIO, K, Stack
from tests.harness.tls import make_certs, tls_client, tls_flags

DEPLOY = ROOT / "deploy" / "zenoh"
DELAY = 0.25


class MtlsStack(Stack):
    """Master site (router_m, netem, master) and slave site (router_s, slave) joined only by TLS."""

    def boot_sites(self, certs: Path) -> MtlsStack:
        from teleop_lab.shared.transport.lockstep import SeqStream

        self.m_tcp, self.s_tcp = self.endpoint, f"tcp/127.0.0.1:{free_port()}"
        self.tls = f"tls/127.0.0.1:{free_port()}"
        self.start("router_m", "-c", str(DEPLOY / "router-master-mtls.json5"), "-l", self.m_tcp, "-l", self.tls,
                   *tls_flags(certs, "router_m", "listen"), command="router")
        self.start("router_s", "-c", str(DEPLOY / "router-slave-mtls.json5"), "-l", self.s_tcp, "-e", self.tls,
                   *tls_flags(certs, "router_s", "connect"), command="router")
        # The test's monitor sits at the slave site: what it sees of the master site came over TLS.
        self.session = open_session(self.s_tcp, mode="client")
        self.slave_stream, self.stats = live.StreamRecorder(), live.StatsRecorder()
        self.slave_seq, self.master_seq = SeqStream(), SeqStream()
        self._subs = [self.session.declare_subscriber(k, cb) for k, cb in
                      ((K.slave_state, self.slave_stream), (K.all_stats, self.stats), (K.master_state,
                                                                                      self.master_seq),
                       (K.slave_state, self.slave_seq))]
        m, s = ["-m", "client", "-e", self.m_tcp], ["-m", "client", "-e", self.s_tcp]
        lockstep = ["--clock", "lockstep"]
        self.start("netem", *m, *lockstep, "--delay", str(DELAY))
        self.start("master", *m, *lockstep, "--scenario", SCENARIO)
        self.start("slave", *s, *lockstep, "--scenario", SCENARIO)
        self.wait_alive({"netem", "master", "slave"})
        assert self.wait_tracking(60), "the slave never tracked over the TLS link"
        return self


@pytest.fixture
def sites(tmp_path: Path) -> Iterator[tuple[MtlsStack, Path, Path]]:
    certs = make_certs(tmp_path / "certs", "router_m", "router_s", "operator")
    other = make_certs(tmp_path / "other-ca", "rogue")  # a second, unrelated CA
    s = MtlsStack(tmp_path)
    try:
        yield s.boot_sites(certs), certs, other
    finally:
        s.close()


def test_slave_tracks_over_mtls_and_strangers_are_refused(sites: tuple[MtlsStack, Path, Path]) -> None:
    s, certs, other = sites
    assert s.wait_steps(1500)
    dec = msgspec.msgpack.Decoder(SlaveState)
    ss = [dec.decode(p) for p in s.slave_seq.messages()]
    d = round(DELAY / 1e-3)
    # Every step of both sites crossed to this monitor (at the slave's site), and the slave acted on
    # the master's message of exactly T earlier: the master's stream crossed the TLS link too.
    assert [x.seq for x in ss] == list(range(len(ss))) and len(s.master_seq) >= len(ss) - 1
    assert all(x.echo_seq == (x.seq - d if x.seq >= d else -1) for x in ss)
    assert not any(x.hold for x in ss[d:])
    track = live.tracking(live.slave_series([(0.0, p) for p in s.slave_seq.messages()]))
    print(f"\nover mutual TLS: {len(ss)} steps, tracking nrmse {track['tracking_nrmse']:.4f}")

    # Strangers at the TLS port. Positive control first: the right CA's certificate gets the streams.
    ca = certs / "ca.pem"
    cases = {"no client certificate": None, "certificate of another CA": (other / "rogue.pem", other / "rogue-key.pem"),
             "certificate of the sites' CA (control)": (certs / "operator.pem", certs / "operator-key.pem")}
    for what, pair in cases.items():
        t_try = time.monotonic()
        try:
            with zenoh.open(tls_client(s.tls, ca, pair)) as c:
                opened = f"opened in {time.monotonic() - t_try:.1f} s"
                got = _received(c)
        except zenoh.ZError as exc:
            opened, got = f"refused after {time.monotonic() - t_try:.1f} s ({str(exc).split(' at ')[0]})", 0
        # A peer does not fail to open when its endpoint refuses it: it runs alone. It must hear nothing.
        with zenoh.open(tls_client(s.tls, ca, pair, mode="peer")) as p:
            got_peer = _received(p)
        print(f"{what}: client {opened}, received {got}; as a peer received {got_peer}")
        if pair is not None and pair[0].parent == certs:
            assert got > 100 and got_peer > 100, "a client of the right CA must get the streams (control)"
        else:
            assert got == 0 and got_peer == 0, f"{what}: the TLS port let a stranger in"
    assert all(p.poll() is None for p in s.procs.values()), "a service died"


def _received(session: zenoh.Session, seconds: float = 2.0) -> int:
    """How many messages of the control streams reach ``session`` in ``seconds``."""
    got: list[int] = []
    sub = session.declare_subscriber(f"{K.prefix}/**/state", lambda _: got.append(1))
    time.sleep(seconds)
    sub.undeclare()
    return len(got)
