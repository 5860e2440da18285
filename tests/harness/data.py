"""Data the tests read that a package ships: example robots."""

from __future__ import annotations

from pathlib import Path


def robot_data_dir() -> Path | None:
    """Where PyPI ``example-robot-data`` keeps its URDFs (offline), if installed."""
    import sysconfig

    base = Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
    return base if base.is_dir() else None
