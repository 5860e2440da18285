# One image for every service: `teleop router|netem|master|slave|web ...` (ENTRYPOINT is `teleop`).
#
#   docker build -t teleop-lab .                                  # with a registry: python:3.11-slim
#   docker build --build-arg BASE_IMAGE=teleop-base:bookworm .    # without: scripts/make-base-image.sh
#
# Works on both bases: only `python3` is assumed (Debian's base has no `python`), and everything
# goes into a virtual environment at /opt/venv. If docker/wheels/ holds wheels (made on the host by
# scripts/make-base-image.sh), pip installs from them alone (--no-index): a fresh Debian may not
# trust the TLS proxy the host trusts. Otherwise pip uses the package index.
# Builds with the classic builder too (no BuildKit-only syntax), as docker-compose v1 uses it.
# One stage, not two: copying the virtual environment between stages doubles the slowest part of
# the build on storage drivers like fuse-overlayfs (tens of thousands of small files); the wheel
# layer this leaves in the image is a few large files. Without an argument the image prints
# `teleop`'s usage.

ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
# Seven steps: on storage drivers like fuse-overlayfs every step commits a layer over what is
# already there, ~12 s each (measured: 20 steps took 4.5 min, most of it commits). So one COPY of
# what the image needs (.dockerignore lists it: the packages, pyproject.toml, README.md and the
# wheel folder) and one RUN that installs, checks and warms up.
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 \
    PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/home/teleop/.cache/matplotlib \
    NUMBA_CACHE_DIR=/home/teleop/.cache/numba
COPY . /src/
# libgomp1, libquadmath0: runtime libraries Pinocchio's and Boost's wheels link against without
# bundling them; the local base has them already, python:3.11-slim gets them from apt. A fixed uid,
# so that files written to bind mounts have a predictable owner. A regular (not editable) install:
# the image must not depend on /src. With wheels, nothing may come from the index (a dependency
# missing from the folder fails here, by name). Then, as the user that runs them: fail the build,
# not the first start, if a service cannot even be imported (a missing library), and compile the
# JIT kernels once (a site's step), so that no container start pays for it; a failed warm-up only
# costs that time later. The cluster extra (dask.distributed): the same image is the scheduler and
# the workers of docker-compose.sweep.yml.
RUN set -eu; \
    if ! ldconfig -p | grep -q libgomp.so.1 || ! ldconfig -p | grep -q libquadmath.so.0; then \
        apt-get update; apt-get install -y --no-install-recommends libgomp1 libquadmath0; \
        rm -rf /var/lib/apt/lists/*; \
    fi; \
    useradd --create-home --uid 10001 --user-group teleop; \
    python3 -m venv /opt/venv; \
    wheels=/src/docker/wheels; \
    if ls "$wheels"/*.whl >/dev/null 2>&1; then \
        /opt/venv/bin/pip install --no-index --find-links "$wheels" -r "$wheels/.requirements.txt"; \
        /opt/venv/bin/pip install --no-index --find-links "$wheels" --no-build-isolation "/src[cluster]"; \
    else \
        /opt/venv/bin/pip install "/src[cluster]"; \
    fi; \
    rm -rf /src; \
    cd /home/teleop; \
    as_teleop() { setpriv --reuid=teleop --regid=teleop --init-groups env HOME=/home/teleop "$@"; }; \
    as_teleop python3 -c "import pinocchio, zenoh, teleop_lab.shared.loop, teleop_lab.shared.transport.router, \
teleop_lab.master_app.service, teleop_lab.slave_app.service, teleop_lab.netem.service, teleop_lab.web.app, \
teleop_lab.shared.sweep, distributed, bokeh"; \
    as_teleop python3 -c "from teleop_lab.shared.loop import warm_up; print('site steps compiled in %.0f s' % warm_up()[0])" \
    || echo "warm-up run failed: kernels will be compiled at first start"
USER teleop
WORKDIR /home/teleop
ENTRYPOINT ["teleop"]
