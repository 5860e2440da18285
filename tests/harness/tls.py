"""Certificates for the TLS tests (scripts/make-test-certs.sh) and sessions that present them."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import zenoh

from tests.harness.procs import ROOT
from tests.harness.router import peer_config


def make_certs(folder: Path, *names: str) -> Path:
    subprocess.run(["bash", str(ROOT / "scripts" / "make-test-certs.sh"), str(folder), *names], check=True,
                   capture_output=True)
    return folder


def tls_flags(certs: Path, name: str, side: str) -> list[str]:
    """``--cfg`` flags pointing the shipped file's certificate paths at ``certs`` (the file's other
    settings, enable_mtls and verify_name_on_connect among them, are what runs)."""
    files = {"root_ca_certificate": certs / "ca.pem", f"{side}_certificate": certs / f"{name}.pem",
             f"{side}_private_key": certs / f"{name}-key.pem"}
    return [a for k, v in files.items() for a in ("--cfg", f"transport/link/tls/{k}:{json.dumps(str(v))}")]


def tls_client(endpoint: str, ca: Path, pair: tuple[Path, Path] | None, mode: str = "client") -> zenoh.Config:
    """A session dialling ``endpoint`` over TLS, trusting ``ca``, presenting ``pair`` (cert, key) or none."""
    conf = peer_config(endpoint, mode)
    tls: dict[str, object] = {"root_ca_certificate": str(ca)}
    if pair is not None:
        tls |= {"connect_certificate": str(pair[0]), "connect_private_key": str(pair[1]), "enable_mtls": True}
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "3000" if mode == "client" else "0")
    return conf
