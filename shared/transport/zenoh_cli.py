"""The Zenoh command-line flags every service takes, like the zenoh-python examples.

``-m/--mode``, ``-e/--connect``, ``-l/--listen``, ``-c/--config`` (JSON5 file), ``--cfg KEY:VALUE``,
``--multicast-scouting``/``--no-multicast-scouting`` and ``--prefix``. The base configuration is
the ``--config`` file if given, else ``ZENOH_CONFIG`` if set, else Zenoh's defaults; flags are
applied on top of it.

Multicast scouting is off unless ``--multicast-scouting`` is given, even if the file enables it:
it does not cross Docker bridges, and a deployment should connect to explicit endpoints.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading

import zenoh

from teleop_lab.shared.transport.keys import Keys


def add_zenoh_arguments(
    parser: argparse.ArgumentParser,
    *,
    default_mode: str | None = None,
    default_listen: list[str] | None = None,
) -> argparse.ArgumentParser:
    """Add the Zenoh and key-prefix flags to ``parser`` (returned for chaining).

    Args:
        parser: The service's parser.
        default_mode: Mode used when neither ``--mode`` nor the configuration sets one.
        default_listen: Listen endpoints used when ``--listen`` is not given.
    """
    g = parser.add_argument_group("zenoh")
    g.add_argument("-m", "--mode", choices=["peer", "client", "router"], default=None,
                   help=f"session mode (default: {default_mode or 'from the configuration, else peer'})")
    g.add_argument("-e", "--connect", metavar="ENDPOINT", action="append",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("-l", "--listen", metavar="ENDPOINT", action="append", default=None,
                   help=f"endpoint to listen on (repeatable; default: {default_listen or 'Zenoh default'})")
    g.add_argument("-c", "--config", metavar="FILE", help="Zenoh JSON5 configuration file")
    g.add_argument("--cfg", metavar="KEY:VALUE", action="append", default=[],
                   help="set one configuration key to a JSON5 value, e.g. 'transport/unicast/max_links:2'")
    scouting = g.add_mutually_exclusive_group()
    scouting.add_argument("--multicast-scouting", dest="multicast_scouting", action="store_true",
                          default=False, help="enable multicast scouting (off by default)")
    scouting.add_argument("--no-multicast-scouting", dest="multicast_scouting", action="store_false",
                          help="disable multicast scouting (the default)")
    g.add_argument("--prefix", default="teleop", help="key expression prefix (default: %(default)s)")
    parser.set_defaults(_default_listen=default_listen, _default_mode=default_mode)
    return parser


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """Build the session configuration from the parsed flags.

    Raises:
        ValueError: for a malformed ``--cfg`` item.
        zenoh.ZError: for a bad file, ``ZENOH_CONFIG`` or value.
    """
    if args.config:
        conf = zenoh.Config.from_file(args.config)
    elif os.environ.get("ZENOH_CONFIG"):
        conf = zenoh.Config.from_env()
    else:
        conf = zenoh.Config()
    # A config file's mode wins over the program's default: a secured client configuration must not
    # silently become a peer (peers link directly, around the router's access control).
    from_file = bool(args.config or os.environ.get("ZENOH_CONFIG"))
    mode = args.mode or (None if from_file else getattr(args, "_default_mode", None))
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    listen = args.listen or getattr(args, "_default_listen", None)
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(args.multicast_scouting)))
    for item in args.cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ValueError(f"--cfg {item!r}: expected KEY:VALUE")
        conf.insert_json5(key, value)
    return conf


def keys_from_args(args: argparse.Namespace) -> Keys:
    """The :class:`Keys` of ``--prefix``."""
    return Keys(args.prefix)


def install_stop_handlers(stop: threading.Event, reasons: list[str] | None = None) -> None:
    """Set ``stop`` on SIGINT and SIGTERM, appending the signal's name to ``reasons`` if given.

    Call from the main thread (Python delivers signals there); every long-running program does,
    so a Ctrl-C or a ``docker stop`` closes its session and files rather than killing it mid-write.
    """

    def handler(signum: int, _frame: object) -> None:
        if reasons is not None:
            reasons.append(signal.Signals(signum).name)
        # Not stop.set() here: the handler runs on the main thread between two bytecodes, and if that
        # thread is inside stop.wait() re-taking the event's lock, set() waits for that same lock
        # forever (seen: `teleop demo` hung on SIGTERM in 1 of 6 stops). A thread takes it when free.
        threading.Thread(target=stop.set, name="stop-signal", daemon=True).start()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
