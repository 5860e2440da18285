"""``teleop router``: a Zenoh router in a Python session (``mode: router``), no plugins.

Master, slave, netem and web connect to it (``-e tcp/127.0.0.1:7447``) so that no service needs to
know the others' addresses. Runs until SIGINT or SIGTERM, then closes its session.
"""

from __future__ import annotations

import json
import logging
import sys
import threading

import zenoh

from teleop_lab.shared.scenario_flags import parser as plain_parser
from teleop_lab.shared.transport.zenoh_cli import (
    add_zenoh_arguments,
    config_from_args,
    init_zenoh_log,
    install_stop_handlers,
    keys_from_args,
)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
log = logging.getLogger("teleop.router")


def main(argv: list[str] | None = None) -> int:
    parser = plain_parser("teleop router", __doc__.splitlines()[0])
    add_zenoh_arguments(parser, default_listen=[DEFAULT_LISTEN], forced_mode="router")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s")
    args.mode = "router"  # whatever the file says: this program is the router
    try:
        conf = config_from_args(args)
        keys = keys_from_args(args)
    except (ValueError, zenoh.ZError) as e:
        print(f"teleop router: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)
    init_zenoh_log("error")
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        print(f"teleop router: cannot start: {e}", file=sys.stderr)
        return 1
    with session:
        token = session.liveliness().declare_token(keys.alive("router"))
        endpoints = json.loads(conf.get_json("listen/endpoints"))
        # The one line a launcher (teleop demo) or a user needs: where to connect.
        print(f"router {session.zid()} listening on {' '.join(map(str, endpoints))}", flush=True)
        while not stop.wait(0.5):
            pass
        token.undeclare()
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
