"""``teleop secure init DIR``: a secured deployment's passwords and configuration files, made here.

Writes DIR/credentials.txt (a fresh random password per role), DIR/router.json5 (authentication and
access control, pointing at it) and one client file per role (master, slave, netem, web, monitor),
each readable by its owner only, from the templates in the repository's deploy/zenoh. The
templates themselves hold placeholders, and a router or service started with one refuses to run.
"""

from __future__ import annotations

import sys
from pathlib import Path

from teleop_lab.shared.scenario_flags import parser as plain_parser
from teleop_lab.shared.transport.secure import TEMPLATES, TemplateError, client_roles, init


def main(argv: list[str] | None = None) -> int:
    """``teleop secure init DIR [--force] [--templates DIR]``: the exit status (2 for a refusal)."""
    ap = plain_parser("teleop secure", __doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("init", help="write fresh credentials and the router's and clients' files into DIR",
                       formatter_class=ap.formatter_class)
    p.add_argument("directory", type=Path, metavar="DIR", help="where to write them (created if missing)")
    p.add_argument("--force", action="store_true", help="replace a deployment already in DIR (its passwords "
                                                        "stop working)")
    p.add_argument("--templates", type=Path, default=TEMPLATES, metavar="DIR",
                   help="the templates (default: the repository's deploy/zenoh)")
    p.add_argument("--tls", action="store_true",
                   help="also a certificate authority, a certificate per node and the mutual-TLS configurations "
                        "with access control by certificate identity (docker-compose.secure.yml)")
    p.add_argument("--mount-point", metavar="PATH",
                   help="where the services see DIR (the compose stack: /secrets); the TLS files name their "
                        "certificates under it (default: DIR itself)")
    p.add_argument("--san", action="append", default=[], metavar="NODE=SAN,...",
                   help="with --tls: the subjectAltNames of NODE's certificate, the names others dial it by "
                        "(e.g. router_s=DNS:slave-lab.example.org,IP:10.0.0.2; default: DNS:NODE,DNS:localhost,"
                        "IP:127.0.0.1); repeat per node")
    args = ap.parse_args(argv)
    sans = {}
    for item in args.san:
        node, sep, entries = item.partition("=")
        if not sep or not entries:
            print(f"error: teleop secure init: --san {item}: expected NODE=DNS:NAME,IP:ADDRESS,...", file=sys.stderr)
            return 2
        sans[node] = entries
    if sans and not args.tls:
        print("error: teleop secure init: --san needs --tls", file=sys.stderr)
        return 2
    try:
        written = init(args.directory, args.templates, args.force, args.tls, args.mount_point, sans)
    except (TemplateError, OSError) as exc:
        print(f"error: teleop secure init: {exc}", file=sys.stderr)
        return 2
    roles = client_roles(args.templates)
    print(f"wrote {len(written)} files into {args.directory} (a directory only its owner may enter): "
          + ", ".join(p.name for p in written))
    print(f"roles: {', '.join(sorted(set(roles.values())))}; start the router with "
          f"`teleop router -c {args.directory / 'router.json5'}` and each service with its own file, e.g. "
          f"`teleop master -c {args.directory / 'master.json5'} -m client`")
    return 0


if __name__ == "__main__":
    sys.exit(main())
