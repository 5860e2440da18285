"""Shared fixtures (the helpers themselves live in ``tests/harness/``)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from teleop_lab.shared.loop import warm_up
from tests.harness.docker import BUILD
from tests.harness.web import two_sessions

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "tests" / "artifacts"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests marked ``docker`` run last, and the image they need is built meanwhile.

    The build (minutes, cold) then overlaps every other test instead of holding the first compose
    test; the order of the other tests is unchanged.
    """
    docker = [item for item in items if item.get_closest_marker("docker")]
    if not docker or config.option.collectonly:
        return
    items[:] = [item for item in items if not item.get_closest_marker("docker")] + docker
    if BUILD.start():
        print(f"\nbuilding the test image in the background for the {len(docker)} docker test(s), run last")


@pytest.fixture(scope="session", autouse=True)
def _compiled_site_steps() -> None:
    # Compile (or load) the site steps once, before any test starts services: on a fresh clone each
    # service would otherwise compile them itself, for minutes, while the test waits for it.
    warm_up()


@pytest.fixture
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


@pytest.fixture(autouse=True)
def _no_zenoh_env(monkeypatch: pytest.MonkeyPatch) -> None:
    # A user's ZENOH_CONFIG must not leak into tests that build their own configs.
    if "ZENOH_CONFIG" in os.environ:
        monkeypatch.delenv("ZENOH_CONFIG")


@pytest.fixture
def web_sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two peer sessions on loopback: the page's, and a test session that watches and fakes."""
    yield from two_sessions()
