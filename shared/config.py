"""The envelope of every run-time setting a service takes: one JSON object of known keys.

A site's ``configure`` (``<prefix>/master/config``, ``<prefix>/slave/config``) and the proxy's
``netem/config`` both parse their payload here; each then checks its own values.
"""

from __future__ import annotations

import json


def parse_object(payload: bytes | str, known: tuple[str, ...] | dict, what: str = "config") -> dict:
    """``payload`` as a JSON object whose keys are all in ``known``.

    Raises:
        ValueError: naming what is wrong: ``<what>: not JSON (...)``, ``<what> = ...: must be a JSON
            object``, ``<what>.<key>: unknown setting (known: ...)``.
    """
    try:
        changes = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what}: not JSON ({exc})") from None
    except RecursionError:  # json recurses per nesting level: [[[[... deep enough would end the tick
        raise ValueError(f"{what}: not JSON (nested too deeply)") from None
    if not isinstance(changes, dict):
        raise ValueError(f"{what} = {changes!r}: must be a JSON object")
    unknown = set(changes) - set(known)
    if unknown:
        raise ValueError(f"{what}.{sorted(unknown)[0]}: unknown setting (known: {', '.join(sorted(known))})")
    return changes
