"""Secrets made on the user's machine, never shipped: ``teleop secure init DIR``.

The repository's ``deploy/zenoh/`` holds *templates*: every password and the router's credentials
file are the placeholder :data:`PLACEHOLDER`. :func:`init` writes a deployment from them into a
directory of the user's: a random password per role (``secrets.token_urlsafe``), the router's
``credentials.txt`` holding them, the router's file pointing at it, and one client file per role,
all readable by their owner only. A session started with a template (``--config`` or
``ZENOH_CONFIG``) refuses to run (:func:`refuse_template`), naming the file and the command.
"""

from __future__ import annotations

import os
import re
import secrets
from pathlib import Path

#: What the templates hold where a secret goes.
PLACEHOLDER = "@teleop-secure-init@"
#: Where the templates are in a checkout.
TEMPLATES = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
#: The router's template (authentication and access control) and the client templates it serves.
ROUTER = "router.json5"
_USER = re.compile(r'usrpwd:\s*\{\s*user:\s*"([^"]+)",\s*password:\s*"' + re.escape(PLACEHOLDER) + '"')


class TemplateError(ValueError):
    """A configuration that is a template, or templates that cannot make a deployment."""


def refuse_template(path: str | os.PathLike, source: str) -> None:
    """Raise :class:`TemplateError` if the configuration file at ``path`` still holds the placeholder.

    Args:
        path: The file given by ``--config`` or ``ZENOH_CONFIG``.
        source: How it was given, for the message (``--config deploy/zenoh/master.json5``).
    """
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError):
        return  # Zenoh's own loader says what is wrong with an unreadable file
    if PLACEHOLDER in text:
        raise TemplateError(f"{source} is a template: its secrets are the placeholder {PLACEHOLDER!r}, which no "
                            f"router accepts; run `teleop secure init DIR` and pass DIR/{Path(path).name} instead")


def client_roles(templates: Path) -> dict[str, str]:
    """Template file name -> the role (user name) it logs in as, for every client template."""
    roles = {}
    for f in sorted(templates.glob("*.json5")):
        if m := _USER.search(f.read_text()):
            roles[f.name] = m.group(1)
    return roles


def init(directory: Path, templates: Path = TEMPLATES, force: bool = False, tls: bool = False,
         mount_point: str | None = None, sans: dict[str, str] | None = None) -> list[Path]:
    """Write a deployment with fresh passwords into ``directory``; the files written.

    Args:
        directory: Where to write (created 0700 if missing).
        templates: The templates (the repository's deploy/zenoh).
        force: Replace a deployment already there.
        tls: Also a certificate authority, a certificate per node (:data:`NODES`) and the
            configuration of mutual TLS with access control by certificate identity (:func:`tls_files`).
        mount_point: Where the services will see ``directory`` (``/secrets`` in the compose
            stack); the TLS files name their certificates under it. Default: ``directory`` itself.
        sans: Node -> its certificate's subjectAltName entries (``DNS:slave-lab.example.org,IP:10.0.0.2``),
            instead of the default ``DNS:NODE,DNS:localhost,IP:127.0.0.1``: the names other nodes dial.

    Raises:
        TemplateError: the templates are missing or hold no client, or ``directory`` already holds
            a deployment and ``force`` is off (nothing is written then).
    """
    router = templates / ROUTER
    sans = check_sans(sans or {})
    if not router.is_file():
        raise TemplateError(f"no {ROUTER} in {templates}: pass --templates DIR (the repository's deploy/zenoh)")
    roles = client_roles(templates)
    if not roles:
        raise TemplateError(f"no client template in {templates} (a *.json5 with user and password {PLACEHOLDER!r})")
    names = ["credentials.txt", ROUTER, *roles, *(tls_names() if tls else [])]
    if (taken := [n for n in names if (directory / n).exists()]) and not force:
        raise TemplateError(f"{directory} already holds {', '.join(taken)}: pass --force to replace them "
                            f"(the old passwords then stop working)")
    passwords = {role: secrets.token_urlsafe(24) for role in sorted(set(roles.values()))}
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    credentials = directory / "credentials.txt"
    files = {credentials: "".join(f"{r}:{p}\n" for r, p in passwords.items()),
             directory / ROUTER: _instance(router, str(credentials.resolve()))}
    for name, role in roles.items():
        files[directory / name] = _instance(templates / name, passwords[role])
    modes = dict.fromkeys(files, 0o600)
    if tls:
        for name, (text, mode) in tls_files(router, mount_point or str(directory.resolve()), sans).items():
            files[directory / name], modes[directory / name] = text, mode
    for path, text in files.items():
        # Written whole under a temporary name, then renamed: a deployment is never half-written.
        tmp = path.with_name(f".{path.name}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, modes[path])
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, modes[path])  # not narrowed by the umask
    for path in files:
        os.replace(path.with_name(f".{path.name}.tmp"), path)
    return list(files)


#: The nodes that get a certificate (its common name and its DNS name in the compose stack).
NODES = ("router_m", "router_s", "master", "slave", "netem", "web", "monitor")
#: The clients among them: each gets ``tls-NODE.json5``; the routers share ``tls-router.json5``.
TLS_CLIENTS = ("master", "slave", "netem", "web", "monitor")


def default_san(node: str) -> str:
    """A node's subjectAltNames unless given: its name (as in the compose stack) and loopback."""
    return f"DNS:{node},DNS:localhost,IP:127.0.0.1"


def tls_names() -> list[str]:
    """The files :func:`tls_files` writes."""
    return ["ca.pem", "ca-key.pem", *(f"{n}{x}" for n in NODES for x in (".pem", "-key.pem")), "tls-router.json5",
            *(f"tls-{n}.json5" for n in TLS_CLIENTS)]


def check_sans(sans: dict[str, str]) -> dict[str, str]:
    """``sans`` if every node is one of :data:`NODES` and every entry ``DNS:name`` or ``IP:address``.

    Raises:
        TemplateError: naming the node or entry that is wrong.
    """
    for node, entries in sans.items():
        if node not in NODES:
            raise TemplateError(f"--san {node}=...: no such node (the nodes: {', '.join(NODES)})")
        for entry in entries.split(","):
            kind, _, value = entry.partition(":")
            if kind not in ("DNS", "IP") or not value or any(c.isspace() for c in value):
                raise TemplateError(f"--san {node}={entries}: {entry!r} is not DNS:NAME or IP:ADDRESS")
    return sans


def tls_files(router_template: Path, mount_point: str,
              sans: dict[str, str] | None = None) -> dict[str, tuple[str, int]]:
    """File name -> (text, mode) of a mutual-TLS deployment with access control by certificate CN.

    A certificate authority made here (its key stays in the directory: move it somewhere safe, it
    signs whatever it is given), one EC P-256 certificate per node with CN = the node's name and
    subjectAltNames ``DNS:NAME, DNS:localhost, IP:127.0.0.1`` unless ``sans`` names others (rustls
    checks the name dialled against these); ``tls-router.json5``, a router demanding a client
    certificate, with the access control of ``router_template`` whose subjects name certificate
    common names instead of user names (the routers' own listening certificate is given on their
    command line); and
    ``tls-NODE.json5`` per client, presenting the node's certificate.

    Private keys are 0644 inside the 0700 directory: the container user (uid 10001) reads its key
    through a bind mount, and the directory keeps other users of the host out. The CA key is 0600.

    Raises:
        TemplateError: openssl is missing or fails.
    """
    import json
    import shutil
    import subprocess
    import tempfile

    import zenoh

    if shutil.which("openssl") is None:
        raise TemplateError("--tls needs openssl on PATH")
    out: dict[str, tuple[str, int]] = {}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)

        def openssl(*args: str, stdin: bytes | None = None) -> bytes:
            p = subprocess.run(["openssl", *args], input=stdin, capture_output=True, cwd=tmp)
            if p.returncode != 0:
                raise TemplateError(f"openssl {args[0]} failed: {p.stderr.decode(errors='replace').strip()[:300]}")
            return p.stdout

        def newkey(path: str) -> None:  # PKCS#8 PEM: the format rustls reads as it is
            openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", path)

        newkey("ca-key.pem")
        openssl("req", "-x509", "-new", "-key", "ca-key.pem", "-sha256", "-days", "825", "-subj",
                "/CN=teleop-lab deployment CA", "-addext", "basicConstraints=critical,CA:TRUE",
                "-addext", "keyUsage=critical,keyCertSign,cRLSign", "-out", "ca.pem")
        for node in NODES:
            newkey(f"{node}-key.pem")
            (tmp / "ext").write_text("basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                                     "extendedKeyUsage=serverAuth,clientAuth\n"
                                     f"subjectAltName={(sans or {}).get(node, default_san(node))}\n")
            csr = openssl("req", "-new", "-key", f"{node}-key.pem", "-subj", f"/CN={node}")
            openssl("x509", "-req", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial", "-sha256",
                    "-days", "825", "-extfile", "ext", "-out", f"{node}.pem", stdin=csr)
            out[f"{node}.pem"] = ((tmp / f"{node}.pem").read_text(), 0o644)
            out[f"{node}-key.pem"] = ((tmp / f"{node}-key.pem").read_text(), 0o644)
        out["ca.pem"] = ((tmp / "ca.pem").read_text(), 0o644)
        out["ca-key.pem"] = ((tmp / "ca-key.pem").read_text(), 0o600)
    at = mount_point.rstrip("/")
    acl = json.loads(zenoh.Config.from_json5(router_template.read_text()).get_json("access_control"))
    for subject in acl["subjects"]:
        subject["cert_common_names"] = subject.pop("usernames")
    quiet = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    head = "// Written by `teleop secure init --tls`: mutual TLS, access control by certificate common name.\n"
    router = {"mode": "router", "scouting": quiet, "access_control": acl,
              "transport": {"link": {"tls": {"root_ca_certificate": f"{at}/ca.pem", "enable_mtls": True}}}}
    out["tls-router.json5"] = (head + json.dumps(router, indent=2) + "\n", 0o644)
    for node in TLS_CLIENTS:
        tls = {"root_ca_certificate": f"{at}/ca.pem", "connect_certificate": f"{at}/{node}.pem",
               "connect_private_key": f"{at}/{node}-key.pem", "enable_mtls": True}
        client = {"mode": "client", "scouting": quiet, "transport": {"link": {"tls": tls}}}
        out[f"tls-{node}.json5"] = (head + json.dumps(client, indent=2) + "\n", 0o644)
    return out


def _instance(template: Path, secret: str) -> str:
    """The template's text with ``secret`` for the placeholder, marked as generated, not a template."""
    lines = [line for line in template.read_text().splitlines(keepends=True) if not line.startswith("// A TEMPLATE")]
    head = f"// Written by `teleop secure init` from {template.name}: it holds a working secret, keep it private.\n"
    return head + "".join(lines).replace(PLACEHOLDER, secret)
