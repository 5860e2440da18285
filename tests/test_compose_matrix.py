"""The lockstep matrix across the compose stack's two sites (tests/test_compose.py checks the stack
itself; tests/test_netns.py runs the matrix over network namespaces).

Each run's master in the master site's container, its slave in the slave's and its proxy in netem's
(the only container on both site networks), through the stack's two routers, each run under its own
key prefix beside the stack's own run: the matrix of tests/test_lockstep.py, every built-in scenario
with every law at a constant delay and with 20 ms jitter and 5 % loss drawn by the proxy from the
scenario's seed, and the split, ramped and sine delays (88 runs; the same over the namespaces,
tests/test_netns.py). A file of its own, so that a second pytest worker can take it while the first
runs the other compose tests.
"""

from __future__ import annotations

import pytest

from tests.harness.compose import Stack, compose_up
from tests.harness.docker import run as _run
from tests.harness.sites import check_matrix_across_sites

# Paced: the stack's own lockstep run (prefix teleop) goes on beside the matrix at 50 steps a
# second, so that it takes little of the two cores.
MATRIX_PACE = 0.05


@pytest.mark.docker
@pytest.mark.timeout(2400)
def test_compose_lockstep_matrix_equals_in_process() -> None:
    """Each run's services forked by a fork server in their containers, heard by a client at each
    site: byte for byte the in-process loop's messages, every step, each service exiting 0."""
    with compose_up(["docker-compose.yml"], {"TELEOP_PACE": str(MATRIX_PACE)}) as st:
        # TELEOP_PACE=0: the stack's pace is in the containers' environment, and the forks would take it.
        python = {n: ["docker", "exec", "-i", "-e", "TELEOP_PACE=0", st.container(n), "python3"]
                  for n in ("netem", "master", "slave")}
        check_matrix_across_sites(
            python, "tcp/router_m:7447", "tcp/router_s:7447", "/tmp/lockstep",
            lambda prefix, name: tail(st, name, f"/tmp/lockstep/{prefix}/{name}.log"),
            ["--cfg", "scouting/gossip/enabled:false"])


def tail(st: Stack, service: str, path: str) -> str:
    """The end of a file in ``service``'s container (the error if it cannot be read)."""
    out = _run(["docker", "exec", st.container(service), "tail", "-n", "5", path], check=False)
    return out.stdout if out.returncode == 0 else out.stderr
