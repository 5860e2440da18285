"""The in-process loop against its recorded golden outputs (tests/harness/golden.py): every field
of every message, every built-in scenario with each control law. A refactor of the step must keep
them; a change meant to alter them re-records the file and says so in its commit."""

from __future__ import annotations

import numpy as np
import pytest

from tests.harness import golden

DATA = np.load(golden.PATH)
CASES = sorted({tuple(k.split("|")[:2]) for k in DATA.files})


def test_golden_file_covers_every_case_that_builds() -> None:
    assert CASES == sorted(golden.cases())
    assert len(CASES) >= 25


@pytest.mark.parametrize(("name", "controller"), CASES, ids=[f"{n}-{c}" for n, c in CASES])
def test_loop_reproduces_golden_outputs(name: str, controller: str) -> None:
    now = golden.arrays(name, controller)
    recorded = {k.split("|", 2)[2]: DATA[k] for k in DATA.files if k.startswith(f"{name}|{controller}|")}
    assert now.keys() == recorded.keys()
    for field, want in recorded.items():
        got = now[field]
        assert got.shape == want.shape, field
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12, equal_nan=True, err_msg=field)
