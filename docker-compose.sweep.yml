# A Dask cluster for `teleop sweep --scheduler`: one scheduler and N workers, all from the project's
# image (the one docker-compose.yml runs; it has the cluster extra, dask.distributed):
#
#   docker compose -f docker-compose.sweep.yml up -d --build --scale worker=2
#   teleop sweep --scheduler tcp://127.0.0.1:8786 --seeds 0:30 --out runs/study     # on the host
#   docker compose -f docker-compose.sweep.yml down
#
# The client (`teleop sweep` on the host) needs the same teleop-lab and dask versions as the image
# (`pip install -e '.[analysis,cluster]'` of the same checkout). Arguments and results travel through
# the scheduler, so the client reaches only its port; the workers write nothing (no volume).
# The scheduler's port and its dashboard are published on 127.0.0.1 only: Dask's protocol has no
# authentication of its own (README, "A study on a Dask cluster", says how workers on other hosts join).
# Machines without a registry: scripts/make-base-image.sh, then BASE_IMAGE=teleop-base:bookworm.
#
# A separate project from docker-compose.yml's two sites (`-p` or COMPOSE_PROJECT_NAME to run both).

x-image: &image
  image: ${TELEOP_IMAGE:-teleop-lab:latest}
  build:
    context: .
    args:
      BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
  restart: unless-stopped
  stop_grace_period: 10s
  logging:
    driver: json-file
    options: {max-size: "10m", max-file: "3"}
  environment:
    # A worker that dies hands its case back to the client at once, which retries it once (the
    # same rule as a LocalCluster's, shared/dispatch.py); Dask's default would rerun it 3 times first.
    DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "0"

services:
  scheduler:
    <<: *image
    entrypoint: [dask, scheduler]
    command: [--host, 0.0.0.0, --port, "8786", --dashboard-address, ":8787"]
    ports:
      # TELEOP_SCHEDULER_BIND: an address of a trusted network, for workers on other hosts.
      - "${TELEOP_SCHEDULER_BIND:-127.0.0.1}:${TELEOP_SCHEDULER_PORT:-8786}:8786"
      - "127.0.0.1:${TELEOP_DASHBOARD_PORT:-8787}:8787"

  worker:
    <<: *image
    entrypoint: [dask, worker]
    # One single-threaded worker process per container: the cases are CPU-bound Python, so a
    # container is one core's worth; --scale worker=N sets how many. No nanny: its
    # MALLOC_TRIM_THRESHOLD_ slows a case (shared/dispatch.py, WORKER_TUNING), and a dead worker's
    # container is restarted by the engine (restart: unless-stopped) instead.
    command: [tcp://scheduler:8786, --no-nanny, --nthreads, "1", --no-dashboard]
    environment:
      DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "0"
      DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED: "False"  # its stack sampling slows a case too
    depends_on: [scheduler]
