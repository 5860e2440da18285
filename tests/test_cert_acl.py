"""Identity from certificates: the router's access control keyed on the client certificate's CN.

One router listens only on ``tls/`` and demands a client certificate (``enable_mtls``); its access
control is the one of ``teleop secure init``'s router.json5 (the same rules and policies), with
the subjects named by certificate common name (``cert_common_names``) instead of user name.
Asserted: a session presenting CN ``master`` may write ``teleop/master/state``, one presenting CN
``web`` may not (its puts never reach a subscriber) but may write ``teleop/operator/command``;
a session without a certificate cannot connect.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from tests.harness.net import free_port, wait_for
from tests.harness.procs import ROOT, kill, start
from tests.harness.stack import K
from tests.harness.tls import make_certs, tls_client

ROLES = ("master", "slave", "netem", "web", "monitor")
#: The subjects of router.json5, by certificate CN (the operator's side is the CN ``web``).
SUBJECTS = [{"id": "master", "cert_common_names": ["master"]}, {"id": "slave", "cert_common_names": ["slave"]},
            {"id": "netem", "cert_common_names": ["netem"]}, {"id": "operator", "cert_common_names": ["web"]},
            {"id": "anyone", "cert_common_names": list(ROLES)}]


def test_certificate_common_name_is_the_acl_subject(tmp_path: Path) -> None:
    certs = make_certs(tmp_path / "certs", "router", *ROLES)
    deploy = tmp_path / "deploy"
    out = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli", "secure", "init", str(deploy)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    tls = f"tls/127.0.0.1:{free_port()}"
    link = {"root_ca_certificate": str(certs / "ca.pem"), "listen_certificate": str(certs / "router.pem"),
            "listen_private_key": str(certs / "router-key.pem"), "enable_mtls": True}
    router = start(tmp_path, "router", "-c", str(deploy / "router.json5"), "-l", tls,
                   "--cfg", "transport/auth/usrpwd:{}",  # identities come from certificates here
                   "--cfg", f"access_control/subjects:{json.dumps(SUBJECTS)}",
                   "--cfg", f"transport/link/tls:{json.dumps(link)}")
    ca = certs / "ca.pem"

    def session(who: str | None) -> zenoh.Session:
        pair = (certs / f"{who}.pem", certs / f"{who}-key.pem") if who else None
        end = time.monotonic() + 60
        while True:  # the router may still be starting
            try:
                return zenoh.open(tls_client(tls, ca, pair))
            except zenoh.ZError:
                if who is None or time.monotonic() > end:
                    raise
                time.sleep(0.5)

    sessions: dict[str, zenoh.Session] = {}
    try:
        sessions["monitor"] = session("monitor")
        got: list[tuple[str, bytes]] = []
        sub = sessions["monitor"].declare_subscriber("teleop/**", lambda s: got.append((str(s.key_expr),
                                                                                       s.payload.to_bytes())))
        sessions |= {who: session(who) for who in ("master", "web")}
        cases = [("master", K.master_state, True), ("web", K.master_state, False),
                 ("web", K.operator_command, True), ("master", K.operator_command, False)]

        def delivered(who: str, key: str) -> int:
            return sum(1 for k, p in got if k == key and p == f"{who}->{key}".encode())

        # Send until the allowed ones arrive (the monitor's subscription reaches the router first).
        def send_round() -> bool:
            for who, key, _ in cases:
                sessions[who].put(key, f"{who}->{key}".encode())
            time.sleep(0.2)
            return all(delivered(w, k) > 0 for w, k, ok in cases if ok)

        assert wait_for(send_round, 60.0, step=0.0), f"allowed writes never arrived: {got[:5]}"
        for who, key, _ in cases:
            sessions[who].put(key, f"{who}->{key}".encode())
        time.sleep(1.0)
        sub.undeclare()
        counts = {(w, k): delivered(w, k) for w, k, _ in cases}
        print("\n" + "\n".join(f"CN {w:7s} {k:26s} {'allowed' if ok else 'refused'}: {counts[w, k]} delivered"
                               for w, k, ok in cases))
        for who, key, ok in cases:
            assert (counts[who, key] > 0) == ok, f"CN {who} on {key}: {counts[who, key]} delivered"
        # No certificate: the TLS handshake is refused, the session does not open.
        with pytest.raises(zenoh.ZError):
            session(None).close()
        assert router.poll() is None, "the router died"
    finally:
        for s in sessions.values():
            s.close()
        kill(router)
