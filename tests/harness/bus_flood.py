"""A bus flood as its own process: random payloads at a fixed rate on a list of keys.

Run by ``tests/test_faults.py`` at the lowest CPU priority (``nice 19``): the flood models an
attacker on another host, whose CPU is not the robot's. On the test's 2 cores, a flood published
from the test's own process took a core the services then lacked, and measured the machine more
than the services. What the services pay for receiving, decoding and counting every payload is
still theirs, as it would be.

    python -m tests.harness.bus_flood ENDPOINT PAYLOADS.msgpack HZ SECONDS KEY [KEY ...]

``PAYLOADS`` is a msgpack list of byte strings. Prints one JSON object: ``sent`` per key and the
wall-clock ``t0`` and ``t1`` of the flood.
"""

from __future__ import annotations

import json
import random
import sys
import time
from pathlib import Path

import msgspec
import zenoh

from teleop_lab.shared.transport.publish import declare_control_publisher
from tests.harness.router import peer_config


def main(argv: list[str]) -> int:
    endpoint, payload_file, hz, seconds, *keys = argv
    payloads = msgspec.msgpack.decode(Path(payload_file).read_bytes(), type=list[bytes])
    rng = random.Random(1)
    with zenoh.open(peer_config(endpoint)) as session:
        pubs = [declare_control_publisher(session, k) for k in keys]
        sent = [0] * len(keys)
        time.sleep(1.0)  # let the declarations reach the router before the clock starts
        burst, period = 50, 50 / float(hz)
        t0, nxt = time.time(), time.monotonic()
        end, i = nxt + float(seconds), 0
        while time.monotonic() < end:
            for _ in range(burst):  # a burst, then sleep to the schedule (never spin: see rtloop.py)
                j = i % len(keys)
                pubs[j].put(payloads[rng.randrange(len(payloads))])
                sent[j] += 1
                i += 1
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))
        t1 = time.time()
        for p in pubs:
            p.undeclare()
    print(json.dumps({"sent": dict(zip(keys, sent, strict=True)), "t0": t0, "t1": t1}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
