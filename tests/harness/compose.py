"""The compose stack of docker-compose.yml, brought up for a test on the lockstep clock under a
unique project name, with jitter and loss, and brought down whatever happened."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from tests.harness.docker import BUILD, compose_command, docker_engine
from tests.harness.docker import run as _run
from tests.harness.net import free_port
from tests.harness.procs import ROOT
from tests.harness.sites import DELAY, Runner, start_probe

# The channel of the compose run: jittered and lossy, drawn by the proxy from the scenario's seed
# (its --scenario), so that the run is still the in-process experiment's, bit for bit. The network
# namespaces' run (tests/test_netns.py) keeps a constant delay: the two cover both.
JITTER, LOSS = 0.02, 0.05


@dataclass
class Stack:
    cmd: list[str]
    env: dict[str, str]
    services: list[str]

    def __call__(self, *args: str, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess:
        return _run([*self.cmd, *args], timeout=timeout, env=self.env, check=check)

    def container(self, service: str) -> str:
        cid = self("ps", "-q", service).stdout.strip()
        assert cid, f"no container for {service}"
        return cid

    def runner(self, service: str, config: str | None = None) -> Runner:
        """Probes run in ``service``'s container (starting from the Zenoh file ``config`` there, if given)."""
        # `docker exec` on the service's container: what `compose exec -T` does, without starting
        # a compose process (docker-compose v1 is a Python program) for every probe.
        cid = self.container(service)
        extra = {"config": config} if config else {}
        return lambda spec: start_probe(["docker", "exec", cid, "python3"], {**spec, **extra})

    def networks(self, service: str) -> dict[str, str]:
        """Network name (without the project prefix) -> the container's address on it."""
        out = _run(["docker", "inspect", "-f", "{{json .NetworkSettings.Networks}}", self.container(service)]).stdout
        project = self.env["COMPOSE_PROJECT_NAME"]
        return {name.removeprefix(f"{project}_"): n["IPAddress"] for name, n in json.loads(out).items()}

    def wait_healthy(self, timeout: float = 600) -> float:
        t0 = time.monotonic()
        ids = {s: self.container(s) for s in self.services}
        while True:
            fmt = "{{.State.Status}} {{.State.Health.Status}}"
            states = {s: _run(["docker", "inspect", "-f", fmt, cid]).stdout.split() for s, cid in ids.items()}
            if all(st == ["running", "healthy"] for st in states.values()):
                return time.monotonic() - t0
            # "unhealthy" may still turn healthy (a slow start on a loaded machine); a restart may not.
            bad = {s: st for s, st in states.items() if st[0] != "running"}
            if bad or time.monotonic() - t0 > timeout:
                raise AssertionError(f"services not healthy after {time.monotonic() - t0:.0f} s: {states}")
            time.sleep(1)


@contextlib.contextmanager
def compose_up(files: list[str], extra_env: dict[str, str] | None = None) -> Iterator[Stack]:
    """Build the image, bring ``files`` up (lockstep, jitter and loss) under a unique project, tear down."""
    reason = docker_engine()
    if reason:
        print(f"SKIP test_compose: {reason}")
        pytest.skip(reason)
    cmd = compose_command()
    if cmd is None:
        pytest.skip("a Docker engine answers but neither `docker compose` nor `docker-compose` is installed")
    t0 = time.monotonic()
    image = BUILD.image()  # started with the session (tests/conftest.py), in the background
    t_build = time.monotonic() - t0
    project = f"teleop-test-{os.getpid()}-{int(time.time()) % 100000}"
    env = {**os.environ, "COMPOSE_PROJECT_NAME": project, "TELEOP_IMAGE": image, "TELEOP_DELAY": str(DELAY),
           "TELEOP_WEB_PORT": str(free_port()), "TELEOP_SCENARIO": "paper-2dof-sine", "TELEOP_CLOCK": "lockstep",
           "TELEOP_JITTER": str(JITTER), "TELEOP_LOSS": str(LOSS), **(extra_env or {})}
    for var in ("TELEOP_PREFIX", "ZENOH_CONFIG"):
        env.pop(var, None)
    services = ["router_m", "router_s", "master", "slave", "netem", "web"]
    st = Stack([*cmd, *(a for f in files for a in ("-f", str(ROOT / f)))], env, services)
    with torn_down(st):
        st("up", "-d", "--no-build", *services, timeout=900)
        t_up = st.wait_healthy()
        print(f"image ready {t_build:.0f} s after the fixture asked (the build took {BUILD.seconds:.0f} s); "
              f"stack {project} healthy {t_up:.0f} s after up")
        yield st


@contextlib.contextmanager
def torn_down(st: Stack) -> Iterator[None]:
    """Run the block; on a failure print the stack's last logs; then bring it down, whatever happened."""
    project = st.env["COMPOSE_PROJECT_NAME"]
    try:
        yield
    except BaseException:
        print(st("logs", "--no-color", "--tail", "40", check=False).stdout[-8000:], file=sys.stderr)
        raise
    finally:
        down = st("down", "--volumes", "--remove-orphans", "--timeout", "10", timeout=180, check=False)
        assert down.returncode == 0, down.stderr
        left = _run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"]).stdout
        assert not left.strip(), f"containers left after down: {left}"
