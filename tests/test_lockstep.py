"""Lockstep: the separate services, through a real router and the proxy, compute bit for bit what
the in-process loop computes, for every built-in scenario and control law, also with jitter and
loss. Nothing here depends on how fast the host is: every participant waits for the step."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from teleop_lab.shared.factory import CONTROLLERS
from teleop_lab.shared.scenario import builtin_names, load
from tests.harness import lockstep
from tests.harness.lockstep import Case
from tests.harness.router import running_router

DURATION = 0.4  # s: past the start-up hold and a 50 ms delay; every law has acted
JITTER_LOSS = (("channel.jitter", 0.02), ("channel.loss", 0.05))


def _cases() -> list[Case]:
    out = []
    for name in builtin_names():
        # The scenario's delay, capped so that the short run sees the slave follow; paper-1dof keeps
        # T = 0, which steps the sites one after the other within a step.
        delay = min(load(name).channel.delay, 0.05)
        base = (("duration", DURATION), ("channel.delay", delay))
        for c in CONTROLLERS:
            out += [Case(name, c, base), Case(name, c, base + JITTER_LOSS)]
    # The paper's T1 != T2: each direction its own delay, also with jitter and loss.
    split = (("duration", DURATION), ("channel.delay_forward", 0.05), ("channel.delay_back", 0.02))
    # A delay that changes in time: a ramp that rises and falls (a falling delay queues messages),
    # and a sine about 30 ms on the slave's messages only, jitter and loss on top.
    ramps = (("duration", DURATION), ("channel.delay", 0.03), ("channel.profile.kind", "ramps"),
             ("channel.profile.points", ((0.0, 0.01), (0.2, 0.06), (0.3, 0.005))))
    sine = (("duration", DURATION), ("channel.delay", 0.03), ("channel.delay_forward", 0.02),
            ("channel.profile.kind", "sine"), ("channel.profile.amplitude", 0.02),
            ("channel.profile.frequency_hz", 5.0))
    return out + [Case("paper-2dof-random", "ismc", split), Case("paper-2dof-random", "ismc", split + JITTER_LOSS),
                  Case("paper-2dof-random", "ismc", ramps), Case("paper-2dof-random", "wave", sine + JITTER_LOSS)]


CASES = _cases()


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[Case, lockstep.Run]]:
    log_dir = tmp_path_factory.mktemp("lockstep")
    with running_router(log_dir) as (endpoint, _, session):
        yield lockstep.run_cases(session, endpoint, CASES, log_dir)


def test_the_matrix_covers_every_scenario_and_controller() -> None:
    assert {(c.scenario, c.controller) for c in CASES} == {(n, c) for n in builtin_names() for c in CONTROLLERS}
    assert any(c.load().channel.delay == 0 for c in CASES) and any(c.load().channel.loss > 0 for c in CASES)
    assert any(c.load().channel.forward != c.load().channel.back for c in CASES)
    assert {c.load().channel.profile.kind for c in CASES} == {"constant", "ramps", "sine"}


# The first case's set-up runs the whole matrix (38-42 s here, idle): on a host several times slower,
# or one shared with other work, the 15-min bound per test (pyproject.toml) would be short. A run
# itself is given up only when it makes no progress for two minutes (tests/harness/lockstep.py).
@pytest.mark.timeout(2400)
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_distributed_lockstep_equals_in_process(runs: dict[Case, lockstep.Run], case: Case) -> None:
    run = runs[case]
    assert not run.error, run.error
    assert run.codes == [0, 0, 0], f"exit statuses of netem, slave, master: {run.codes}"
    want_m, want_s = lockstep.in_process(case)
    assert not run.master.conflicts and not run.slave.conflicts, "a repeated step was answered differently"
    got_m, got_s = run.master.messages(), run.slave.messages()
    assert len(got_m) == len(want_m) and len(got_s) == len(want_s)
    # Bytes of the msgpack encoding: equal bytes are equal fields, bit for bit (floats as float64).
    bad_m = [k for k, (a, b) in enumerate(zip(got_m, want_m, strict=True)) if a != b]
    bad_s = [k for k, (a, b) in enumerate(zip(got_s, want_s, strict=True)) if a != b]
    assert not bad_m and not bad_s, f"master differs at steps {bad_m[:5]}, slave at {bad_s[:5]}"
