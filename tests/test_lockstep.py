"""Lockstep: the separate services, through a real router and the proxy, compute bit for bit what
the in-process loop computes, for every built-in scenario and control law, also with jitter and
loss. Nothing here depends on how fast the host is: every participant waits for the step."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from teleop_lab.shared.factory import CONTROLLERS
from teleop_lab.shared.scenario import builtin_names
from tests.harness import lockstep
from tests.harness.lockstep import Case
from tests.harness.router import running_router

CASES = lockstep.matrix_cases()


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[Case, lockstep.Run]]:
    log_dir = tmp_path_factory.mktemp("lockstep")
    with running_router(log_dir) as (endpoint, _, session):
        yield lockstep.run_cases(lockstep.HostSites(session, endpoint, log_dir), CASES)


def test_the_matrix_covers_every_scenario_and_controller() -> None:
    assert {(c.scenario, c.controller) for c in CASES} == {(n, c) for n in builtin_names() for c in CONTROLLERS}
    assert any(c.load().channel.delay == 0 for c in CASES) and any(c.load().channel.loss > 0 for c in CASES)
    assert any(c.load().channel.forward != c.load().channel.back for c in CASES)
    assert {c.load().channel.profile.kind for c in CASES} == {"constant", "ramps", "sine"}


# The first case's set-up runs the whole matrix (23-24 s here, idle): on a host several times slower,
# or one shared with other work, the 15-min bound per test (pyproject.toml) would be short. A run
# itself is given up only when it makes no progress for two minutes (tests/harness/lockstep.py).
@pytest.mark.timeout(2400)
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_distributed_lockstep_equals_in_process(runs: dict[Case, lockstep.Run], case: Case) -> None:
    lockstep.check_equal(runs[case])
