"""``teleop secure init``: no working secret in the repository, fresh ones made on the user's machine.

The real command writes a deployment; the real router and a real service refuse the templates.
"""

from __future__ import annotations

import json
import os
import re
import stat
import subprocess
import sys
from pathlib import Path

from teleop_lab.shared.transport.secure import PLACEHOLDER, TEMPLATES, client_roles
from tests.harness.procs import ROOT


def teleop(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, env=env)


def credentials(directory: Path) -> dict[str, str]:
    return dict(line.split(":", 1) for line in (directory / "credentials.txt").read_text().splitlines())


def test_init_writes_owner_only_files_with_fresh_passwords_and_never_overwrites_unasked(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert teleop("secure", "init", str(a)).returncode == 0
    assert teleop("secure", "init", str(b)).returncode == 0
    roles = client_roles(TEMPLATES)
    assert set(roles.values()) == {"master", "slave", "netem", "web", "monitor"}
    ca, cb = credentials(a), credentials(b)
    assert set(ca) == set(roles.values())
    # Fresh and long: no two the same, within a deployment or across two.
    assert len(set(ca.values()) | set(cb.values())) == 10 and min(len(p) for p in ca.values()) >= 32
    for name in ["credentials.txt", "router.json5", *roles]:
        f = a / name
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f"{name} is readable by others"
        assert PLACEHOLDER not in f.read_text(), f"{name} still holds the placeholder"
    assert stat.S_IMODE(a.stat().st_mode) == 0o700
    # Each client file logs in with its role's password; the router reads this directory's dictionary.
    for name, role in roles.items():
        login = "user: " + json.dumps(role) + ", password: " + json.dumps(ca[role])
        assert login in (a / name).read_text()
    dictionary = json.dumps(str((a / "credentials.txt").resolve()))
    assert f"dictionary_file: {dictionary}" in (a / "router.json5").read_text()
    # A second init into the same place is refused, and changes nothing; --force replaces it all.
    before = {f.name: f.read_bytes() for f in a.iterdir()}
    again = teleop("secure", "init", str(a))
    assert again.returncode == 2 and "pass --force" in again.stderr
    assert {f.name: f.read_bytes() for f in a.iterdir()} == before
    assert teleop("secure", "init", str(a), "--force").returncode == 0
    assert credentials(a) != ca


def test_templates_are_refused_by_the_router_and_the_services_naming_the_fix(tmp_path: Path) -> None:
    for command, template in (("router", "router.json5"), ("master", "master.json5"), ("netem", "netem.json5")):
        out = teleop(command, "-c", str(TEMPLATES / template))
        assert out.returncode == 2, (command, out.stdout, out.stderr)
        assert f"{template} is a template" in out.stderr and "teleop secure init DIR" in out.stderr, out.stderr
    env = {**os.environ, "ZENOH_CONFIG": str(TEMPLATES / "slave.json5")}
    out = teleop("slave", env=env)
    assert out.returncode == 2 and f"ZENOH_CONFIG={TEMPLATES / 'slave.json5'} is a template" in out.stderr


def test_the_repository_holds_no_working_secret() -> None:
    """Every password and credentials file in the tracked files is the placeholder; no private key."""
    tracked = subprocess.run(["git", "-C", str(ROOT), "ls-files"], capture_output=True, text=True,
                             check=True).stdout.split()
    found = []
    for name in tracked:
        path = ROOT / name
        if not path.is_file() or path.suffix in {".png", ".mcap", ".npz", ".pdf", ".ico", ".woff2"}:
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        found += [f"{name}: {m.group(0)}" for m in re.finditer(r'(password|dictionary_file):\s*"([^"\n]*)"', text)
                  if m.group(2) != PLACEHOLDER]
        found += [f"{name}: a private key" for _ in re.finditer(r"-----BEGIN [A-Z ]*PRIVATE KEY-----", text)]
        found += [f"{name}: {m.group(0)}" for m in re.finditer(r"change-me-\w+", text)]
        if name.endswith("credentials.txt"):
            found.append(f"{name}: a credentials file")
    assert not found, "\n".join(found)


def test_init_tls_makes_a_ca_a_certificate_per_node_and_the_certificate_acl(tmp_path: Path) -> None:
    from teleop_lab.shared.transport.secure import NODES, TLS_CLIENTS

    d = tmp_path / "s"
    out = teleop("secure", "init", str(d), "--tls", "--mount-point", "/secrets")
    assert out.returncode == 0, out.stderr
    for node in NODES:
        cert = str(d / f"{node}.pem")
        verified = subprocess.run(["openssl", "verify", "-CAfile", str(d / "ca.pem"), cert], capture_output=True,
                                  text=True)
        assert verified.returncode == 0, verified.stderr
        text = subprocess.run(["openssl", "x509", "-in", cert, "-noout", "-subject", "-ext", "subjectAltName"],
                              capture_output=True, text=True, check=True).stdout
        assert f"CN = {node}" in text and f"DNS:{node}" in text and "IP Address:127.0.0.1" in text
    assert stat.S_IMODE((d / "ca-key.pem").stat().st_mode) == 0o600
    router = json.loads((d / "tls-router.json5").read_text().split("\n", 1)[1])
    assert router["transport"]["link"]["tls"] == {"root_ca_certificate": "/secrets/ca.pem", "enable_mtls": True}
    subjects = {s["id"]: s for s in router["access_control"]["subjects"]}
    assert subjects["master"]["cert_common_names"] == ["master"] and "usernames" not in subjects["master"]
    assert subjects["operator"]["cert_common_names"] == ["web"]
    for node in TLS_CLIENTS:
        tls = json.loads((d / f"tls-{node}.json5").read_text().split("\n", 1)[1])["transport"]["link"]["tls"]
        assert tls["connect_certificate"] == f"/secrets/{node}.pem" and tls["enable_mtls"] is True


def test_init_tls_takes_the_names_nodes_are_dialled_by_and_refuses_bad_ones(tmp_path: Path) -> None:
    d = tmp_path / "s"
    out = teleop("secure", "init", str(d), "--tls", "--san", "router_s=DNS:slave-lab.example.org,IP:10.0.0.2")
    assert out.returncode == 0, out.stderr
    text = subprocess.run(["openssl", "x509", "-in", str(d / "router_s.pem"), "-noout", "-ext", "subjectAltName"],
                          capture_output=True, text=True, check=True).stdout
    assert "DNS:slave-lab.example.org" in text and "IP Address:10.0.0.2" in text and "DNS:router_s" not in text
    # Each mistake named, and nothing written.
    for args, said in ((["--tls", "--san", "robot=DNS:x"], "no such node"),
                       (["--tls", "--san", "slave=host.example"], "is not DNS:NAME"),
                       (["--tls", "--san", "slave"], "expected NODE="),
                       (["--san", "slave=DNS:x"], "--san needs --tls")):
        bad = tmp_path / "bad"
        out = teleop("secure", "init", str(bad), *args)
        assert out.returncode == 2 and said in out.stderr, (args, out.stderr)
        assert not bad.exists()
