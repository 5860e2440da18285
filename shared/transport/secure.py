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


def init(directory: Path, templates: Path = TEMPLATES, force: bool = False) -> list[Path]:
    """Write a deployment with fresh passwords into ``directory``; the files written.

    Raises:
        TemplateError: the templates are missing or hold no client, or ``directory`` already holds
            a deployment and ``force`` is off (nothing is written then).
    """
    router = templates / ROUTER
    if not router.is_file():
        raise TemplateError(f"no {ROUTER} in {templates}: pass --templates DIR (the repository's deploy/zenoh)")
    roles = client_roles(templates)
    if not roles:
        raise TemplateError(f"no client template in {templates} (a *.json5 with user and password {PLACEHOLDER!r})")
    names = ["credentials.txt", ROUTER, *roles]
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
    for path, text in files.items():
        # Written whole under a temporary name, then renamed: a deployment is never half-written.
        tmp = path.with_name(f".{path.name}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
    for path in files:
        os.replace(path.with_name(f".{path.name}.tmp"), path)
    return list(files)


def _instance(template: Path, secret: str) -> str:
    """The template's text with ``secret`` for the placeholder, marked as generated, not a template."""
    lines = [line for line in template.read_text().splitlines(keepends=True) if not line.startswith("// A TEMPLATE")]
    head = f"// Written by `teleop secure init` from {template.name}: it holds a working secret, keep it private.\n"
    return head + "".join(lines).replace(PLACEHOLDER, secret)
