"""The compose stack, really built and run: two sites joined only by the netem proxy.

Where a Docker engine answers (``docker info``), this builds the image (on a local Debian base made
by ``scripts/make-base-image.sh`` when no registry can be reached), brings ``docker-compose.yml``
up on the lockstep clock (``TELEOP_CLOCK=lockstep``) with a 250 ms delay under a unique project
name, and checks from inside each site, with a small Zenoh client run in the site's containers by
``docker exec`` (what ``docker compose exec -T`` does):

* netem is the only container on both site networks, and neither site can open a TCP connection
  to the other site's router;
* every step of both sites is published once; with 20 ms jitter and 5 % loss on the channel, each
  site acts on a message of the other's at least T old; every message equals the in-process
  experiment's with that channel, bit for bit;
* the delay changes at run time through the proxy's queryable (then it holds exactly the new T);
* with netem stopped, nothing crosses and nothing steps; restarted, the run goes on.

Everything is brought down in a ``finally``, whatever failed. Where no engine answers, the test
is skipped with the reason. The probe and the checks are ``tests/harness/sites.py``'s.
"""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.harness.compose import JITTER, LOSS, Stack, compose_up, torn_down
from tests.harness.docker import BUILD, compose_command, docker_engine
from tests.harness.docker import run as _run
from tests.harness.net import free_port
from tests.harness.sites import (
    DELAY,
    PROBE,
    K,
    check_link_cut,
    check_lockstep_run,
    check_runtime_delay,
    check_unreachable,
    finish,
    sample_sites,
    wait_resumed,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def stack() -> Iterator[Stack]:
    with compose_up(["docker-compose.yml"]) as st:
        yield st


# Cold (no image in the engine), the session's background build debootstraps a base and builds the
# image: 3-7 min here; a test run with this test alone waits for all of it, so the run's 15-min
# bound per test (pyproject.toml) would be short on a host a few times slower.
@pytest.mark.docker
@pytest.mark.timeout(1800)
def test_compose_two_sites_through_netem(stack: Stack) -> None:
    t0 = time.monotonic()
    m_ep, s_ep = "tcp/router_m:7447", "tcp/router_s:7447"
    # The layout: netem is the only container on both site networks.
    nets = {s: stack.networks(s) for s in stack.services}
    print(f"networks: {nets}")
    both = [s for s, n in nets.items() if {"master_site", "slave_site"} <= n.keys()]
    assert both == ["netem"], both
    assert "slave_site" not in nets["router_m"] and "master_site" not in nets["router_s"]
    rm, rs = (nets["router_m"]["master_site"], 7447), (nets["router_s"]["slave_site"], 7447)
    # No TCP path from one site to the other's router (from the router and the service of each site).
    sites = (("router_m", rm, rs), ("master", rm, rs), ("router_s", rs, rm), ("slave", rs, rm))
    probes = [(svc, stack.runner(svc)({"tcp": [own, other]}), own, other) for svc, own, other in sites]
    for svc, proc, own, other in probes:
        print(f"{svc}:", end=" ")
        check_unreachable(finish(proc), [own], [other])
    wait_resumed(stack.runner("slave"), s_ep)  # the link is up end to end: the slave left its start-up hold
    m, s = sample_sites(stack.runner("master"), stack.runner("slave"), m_ep, s_ep)
    report = check_lockstep_run(m, s, DELAY, JITTER, LOSS)
    if "web" in stack.services:
        import urllib.request

        with urllib.request.urlopen(f"http://127.0.0.1:{stack.env['TELEOP_WEB_PORT']}/", timeout=10) as r:
            assert r.status == 200
    check_runtime_delay(stack.runner("master"), m_ep, 0.1, JITTER)
    stack("stop", "--timeout", "10", "netem")
    check_link_cut(stack.runner("master"), stack.runner("slave"), m_ep, s_ep)
    stack("start", "netem")
    resumed = wait_resumed(stack.runner("slave"), s_ep)
    print(f"slave resumed {resumed:.1f} s after netem restarted; checks took {time.monotonic() - t0:.0f} s")
    print(f"report: {json.dumps(report)}")


@pytest.fixture
def secure_stack(tmp_path: Path) -> Iterator[tuple[Stack, Path]]:
    secrets = tmp_path / "secrets"
    made = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli", "secure", "init", str(secrets), "--tls",
                           "--mount-point", "/secrets"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    with compose_up(["docker-compose.yml", "docker-compose.secure.yml"], {"TELEOP_SECRETS": str(secrets)}) as st:
        yield st, secrets


def stranger(stack: Stack, image: str, network: str, spec: dict, mounts: list[tuple[Path, str]] = ()) -> \
        subprocess.CompletedProcess:
    """The probe in a fresh container on ``network`` of the stack (not one of its services)."""
    vols = [a for src, dst in mounts for a in ("-v", f"{src}:{dst}:ro")]
    return _run(["docker", "run", "--rm", "--network", f"{stack.env['COMPOSE_PROJECT_NAME']}_{network}", *vols,
                 "--entrypoint", "python3", image, "-c", PROBE, json.dumps(spec)], timeout=120, check=False)


@pytest.mark.docker
@pytest.mark.timeout(1800)
def test_secure_compose_tracks_over_mtls_and_strangers_cannot_publish_to_the_slave(
        secure_stack: tuple[Stack, Path]) -> None:
    """docker-compose.secure.yml: every link mutual TLS, access control by certificate identity.

    The run is still the in-process experiment's, bit for bit (lockstep, jitter and loss); on the
    slave's network a container without a certificate cannot open a session (plain TCP, or TLS
    without a client certificate); one holding the web's valid certificate is connected (its
    operator command reaches the slave's site) but its ``link/master/state`` never does.
    """
    stack, secrets = secure_stack
    m_ep, s_ep = "tls/router_m:7447", "tls/router_s:7447"
    master = stack.runner("master", "/secrets/tls-master.json5")
    slave = stack.runner("slave", "/secrets/tls-slave.json5")
    wait_resumed(slave, s_ep)
    m, s = sample_sites(master, slave, m_ep, s_ep)
    report = check_lockstep_run(m, s, DELAY, JITTER, LOSS)
    print(f"over mutual TLS: {json.dumps(report)}")
    image = stack.env["TELEOP_IMAGE"]
    refused = {"plain TCP, no certificate": {"connect": "tcp/router_s:7447"},
               "TLS, no client certificate": {"connect": s_ep, "config": "/secrets/ca-only.json5"}}
    (secrets / "ca-only.json5").write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": "/secrets/ca.pem"}}}}))
    (secrets / "ca-only.json5").chmod(0o644)
    for what, spec in refused.items():
        out = stranger(stack, image, "slave_site", {**spec, "put": [[K.link_master_state, "cm9ndWU=", 5]]},
                       [(secrets / "ca.pem", "/secrets/ca.pem"), (secrets / "ca-only.json5", "/secrets/ca-only.json5")])
        print(f"{what}: exit {out.returncode}, {out.stderr.strip().splitlines()[-1][:200] if out.stderr else ''}")
        assert out.returncode != 0 and "ZError" in out.stderr, f"{what}: a session opened\n{out.stdout[-500:]}"
    # Another node's valid certificate: connected, but it may write only what the web may write.
    rogue = b"rogue"
    listen = slave({"connect": s_ep, "seconds": 12.0, "sub": [K.link_master_state, K.operator_command]})
    time.sleep(4.0)  # the listener's subscriptions reach the router first
    web = [(secrets / n, f"/secrets/{n}") for n in ("ca.pem", "web.pem", "web-key.pem", "tls-web.json5")]
    b64 = base64.b64encode(rogue).decode()
    puts = [[K.operator_command, b64, 200], [K.link_master_state, b64, 200]]
    out = stranger(stack, image, "slave_site", {"connect": s_ep, "config": "/secrets/tls-web.json5", "put": puts},
                   web)
    assert out.returncode == 0, out.stderr[-2000:]
    heard = finish(listen)
    commands = sum(1 for _, p in heard.samples.get(K.operator_command, []) if p == rogue)
    links = sum(1 for _, p in heard.samples.get(K.link_master_state, []) if p == rogue)
    real = len(heard.samples.get(K.link_master_state, []))
    print(f"with the web's certificate on the slave's network: operator/command {commands} of 200 arrived, "
          f"link/master/state {links} of 200 (the proxy's own {real} meanwhile)")
    assert commands > 0, "the control failed: the web's certificate did not connect, so nothing was tested"
    assert links == 0 and real > 0, "a stranger's link/master/state reached the slave's site"


# ---------------------------------------------------------------------------------------------
# docker-compose.sweep.yml: a Dask scheduler and 2 workers from the same image.


@pytest.mark.docker
@pytest.mark.timeout(1800)
def test_compose_sweep_cluster_gives_the_csvs_of_this_process(tmp_path: Path) -> None:
    """The same seeded grid on the compose cluster and in this process: byte-identical sweep.csv and
    summary.csv, the workers reached only through the scheduler's port on 127.0.0.1."""
    from teleop_lab.shared import dispatch, sweep
    from teleop_lab.shared.analysis import seedstats

    reason = docker_engine() or (None if compose_command() else "no docker compose nor docker-compose")
    if reason:
        pytest.skip(reason)
    image = BUILD.image()  # the session's background build (tests/conftest.py)
    project = f"teleop-sweep-test-{os.getpid()}-{int(time.time()) % 100000}"
    port = free_port()
    env = {**os.environ, "COMPOSE_PROJECT_NAME": project, "TELEOP_IMAGE": image,
           "TELEOP_SCHEDULER_PORT": str(port), "TELEOP_DASHBOARD_PORT": str(free_port())}
    st = Stack([*compose_command(), "-f", str(ROOT / "docker-compose.sweep.yml")], env, ["scheduler", "worker"])
    axes = dict(scenario="paper-1dof", controllers=["ismc", "wave"], delays=[0.2], seeds=[0, 1], duration=1.0,
                jitters=[0.0, 0.02])
    with torn_down(st):
        st("up", "-d", "--no-build", "--scale", "worker=2", timeout=300)
        published = st("port", "scheduler", "8786").stdout.strip()
        assert published == f"127.0.0.1:{port}", published  # loopback only
        # The published port accepts connections before the scheduler behind it listens: connect()
        # tries again (as teleop sweep does, for its 10 s); here the containers may still be starting.
        client = dispatch.connect(f"tcp://127.0.0.1:{port}", timeout=300)
        assert client is not None, "the compose scheduler did not answer within 300 s"
        with client:
            client.wait_for_workers(2, timeout=300)
            assert sorted(client.nthreads().values()) == [1, 1]
        there = sweep.run_grid(**axes, scheduler=f"tcp://127.0.0.1:{port}", progress=False)  # type: ignore[arg-type]
    here = sweep.run_grid(**axes, jobs=1, progress=False)  # type: ignore[arg-type]
    files = {}
    for name, rows in (("here", here), ("compose", there)):
        (tmp_path / name).mkdir()
        sweep.write_csv(rows, tmp_path / name / "sweep.csv")
        seedstats.write_summary(seedstats.summarize(rows, sweep.CELL, sweep.METRICS), tmp_path / name / "summary.csv",
                                sweep.CELL, sweep.METRICS)
        files[name] = [(tmp_path / name / f).read_bytes() for f in ("sweep.csv", "summary.csv")]
    assert len(there) == 12 and all(r["status"] == "ok" for r in there)
    assert files["compose"] == files["here"]
