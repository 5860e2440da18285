"""What many tests need: free loopback ports, Zenoh configs from the services' own flags, polling."""

from __future__ import annotations

import argparse
import socket
import time
from collections.abc import Callable

import zenoh

from teleop_lab.shared.transport.zenoh_cli import add_zenoh_arguments, config_from_args


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    """A Zenoh TCP endpoint on a free loopback port."""
    return f"tcp/127.0.0.1:{free_port()}"


def zconf(*flags: str) -> zenoh.Config:
    """A Zenoh config built from the flags every ``teleop`` program takes (``-l``, ``-e``, ``-m``...)."""
    return config_from_args(add_zenoh_arguments(argparse.ArgumentParser()).parse_args(list(flags)))


def wait_for(cond: Callable[[], object], timeout: float, step: float = 0.02) -> bool:
    """Poll ``cond`` every ``step`` seconds until it is truthy (True) or ``timeout`` passes (False)."""
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(step)
    return True
