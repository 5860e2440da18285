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
import re
import signal
import sys
import threading

import zenoh

from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.secure import refuse_template


def add_zenoh_arguments(
    parser: argparse.ArgumentParser,
    *,
    default_mode: str | None = None,
    default_listen: list[str] | None = None,
    forced_mode: str | None = None,
) -> argparse.ArgumentParser:
    """Add the Zenoh and key-prefix flags to ``parser`` (returned for chaining).

    Args:
        parser: The service's parser.
        default_mode: Mode used when neither ``--mode`` nor the configuration sets one.
        default_listen: Listen endpoints used when ``--listen`` is not given.
        forced_mode: The mode the program always runs in, whatever ``--mode`` or the file says
            (the router); its help says so.
    """
    g = parser.add_argument_group("zenoh")
    mode_help = (f"session mode: always {forced_mode} for this program, whatever this flag or the configuration says"
                 if forced_mode else f"session mode (default: {default_mode or 'from the configuration, else peer'})")
    g.add_argument("-m", "--mode", choices=["peer", "client", "router"], default=None, help=mode_help)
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


def zenoh_error_text(exc: BaseException) -> str:
    """What a Zenoh error says, in one line without the Rust source locations it appends.

    ``Json5Err(Message { msg: "...", ... }) at /root/.cargo/.../config.rs:86.`` becomes the message.
    """
    text = str(exc)
    if m := re.search(r'msg: "((?:[^"\\]|\\.)*)"', text):
        text = m.group(1)
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", text).replace("\\n", " ")
    return re.sub(r"\s+", " ", text).strip()


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """Build the session configuration from the parsed flags.

    Raises:
        ValueError: naming the flag (or ``ZENOH_CONFIG``) for a bad file, endpoint or value, in one line.
    """
    try:
        return _config_from_args(args)
    except zenoh.ZError as exc:
        raise ValueError(f"Zenoh configuration ({_config_source(args)}): {zenoh_error_text(exc)}") from None


def _config_source(args: argparse.Namespace) -> str:
    """Which flags and file made the configuration, for an error message."""
    parts = [f"--config {args.config}" if args.config else
             f"ZENOH_CONFIG={os.environ['ZENOH_CONFIG']}" if os.environ.get("ZENOH_CONFIG") else ""]
    parts += [f"-e {e}" for e in args.connect or []] + [f"-l {e}" for e in args.listen or []]
    parts += [f"--cfg {c}" for c in args.cfg]
    return " ".join(p for p in parts if p) or "defaults"


#: Where this lab's sessions differ from Zenoh's defaults; a ``--config`` file, ``ZENOH_CONFIG`` or
#: ``--cfg`` that sets the key keeps its value (a file that sets Zenoh's own default gets ours).
#:
#: ``real_time`` queue, 16 batches (Zenoh's maximum) instead of 2: a 1 kHz stream's messages are
#: express, one batch each, so 2 batches hold 2 ms. A process the host did not run for longer (a
#: starved 2-core machine) dropped the next samples on every link at once: 71 of the 83 messages
#: lost in a 1-minute soak (``bench/soak.py``) were lost so. With 16 (16 ms) that soak lost 0; the
#: memory is 16 × the batch size (64 KiB) per link.
LAB_DEFAULTS = {"transport/link/tx/queue/size/real_time": 16}


def _config_from_args(args: argparse.Namespace) -> zenoh.Config:
    if args.config:
        refuse_template(args.config, f"--config {args.config}")
        conf = zenoh.Config.from_file(args.config)
    elif os.environ.get("ZENOH_CONFIG"):
        refuse_template(os.environ["ZENOH_CONFIG"], f"ZENOH_CONFIG={os.environ['ZENOH_CONFIG']}")
        conf = zenoh.Config.from_env()
    else:
        conf = zenoh.Config()
    zenoh_default = zenoh.Config()
    for key, value in LAB_DEFAULTS.items():
        if conf.get_json(key) == zenoh_default.get_json(key):
            conf.insert_json5(key, json.dumps(value))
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


def init_zenoh_log(level: str = "error") -> None:
    """Start Zenoh's own (Rust) logger at ``level`` unless ``RUST_LOG`` says otherwise.

    Its lines are coloured with ANSI codes by default, which a log file or a launcher's pipe
    (``teleop demo``) keeps as escape sequences: colour only when stderr is a terminal.
    ``NO_COLOR`` (https://no-color.org), which that logger honours, is set for it otherwise; a value
    the user set is left alone.
    """
    if not sys.stderr.isatty():
        os.environ.setdefault("NO_COLOR", "1")
    zenoh.init_log_from_env_or(level)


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
