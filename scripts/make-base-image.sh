#!/usr/bin/env bash
# Make what `docker build` needs on a machine whose Docker engine cannot pull from a registry:
#   1. a local base image built from Debian's packages (debootstrap -> docker import), and
#   2. a wheel folder (docker/wheels/) with every Python dependency, for the image's Python,
#      because pip inside a fresh Debian may not trust the TLS proxy the host trusts.
# A user with a registry never needs this: the Dockerfile defaults to python:3.11-slim and
# installs from the package index when docker/wheels/ holds no wheels.
#
# Idempotent and cached: the image is skipped if it exists; the root file system is kept as a
# tarball in the cache folder (engines here start with no images, so re-importing it takes
# seconds instead of a 40 s debootstrap); the wheel folder is skipped when its stamp matches the
# project's dependencies.
#
# Usage: scripts/make-base-image.sh [--image-only | --wheels-only]
# Environment:
#   TELEOP_BASE_IMAGE  tag to create            (default teleop-base:bookworm)
#   TELEOP_CACHE_DIR   root-fs tarball cache    (default ${XDG_CACHE_HOME:-$HOME/.cache}/teleop-lab)
#   DEBIAN_MIRROR      debootstrap mirror       (default http://deb.debian.org/debian)
#   WHEELS_DIR         wheel folder             (default docker/wheels, in the build context)
# Prints the base image's tag on its last line, so a caller can pass it as BASE_IMAGE.
set -euo pipefail

cd "$(dirname "$0")/.."
TAG="${TELEOP_BASE_IMAGE:-teleop-base:bookworm}"
SUITE=bookworm              # Python 3.11, like the official python:3.11-slim default
CACHE_DIR="${TELEOP_CACHE_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/teleop-lab}"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
WHEELS_DIR="${WHEELS_DIR:-docker/wheels}"
# libgomp1 and libquadmath0: runtime libraries that Pinocchio's and Boost's wheels link against
# but do not bundle (minbase, like python:3.11-slim, has neither).
PACKAGES="python3,python3-venv,python3-pip,ca-certificates,libgomp1,libquadmath0"
PKG_HASH="$(printf '%s' "$PACKAGES" | sha256sum | cut -c1-8)"
ROOTFS_TAR="$CACHE_DIR/rootfs-$SUITE-$PKG_HASH.tar"
DO_IMAGE=1
DO_WHEELS=1
case "${1:-}" in
    --image-only) DO_WHEELS=0 ;;
    --wheels-only) DO_IMAGE=0 ;;
    "") ;;
    *) echo "usage: $0 [--image-only | --wheels-only]" >&2; exit 2 ;;
esac

log() { echo "make-base-image: $*" >&2; }

mkdir -p "$CACHE_DIR"
# One builder at a time (a test and a user may run this together); the lock dies with us.
exec 9>"$CACHE_DIR/.lock"
flock 9

as_root() {
    if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi
}

build_rootfs_tar() {
    if ! command -v debootstrap >/dev/null 2>&1; then
        log "installing debootstrap (apt-get)"
        as_root env DEBIAN_FRONTEND=noninteractive apt-get update -q >&2
        as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends debootstrap >&2
    fi
    local root
    root="$(mktemp -d "$CACHE_DIR/rootfs.XXXXXX")"
    # debootstrap mounts /proc inside the target; unmount and remove it whatever happens.
    trap 'as_root umount -l "'"$root"'/proc" 2>/dev/null || true; as_root rm -rf "'"$root"'"' EXIT
    log "debootstrap $SUITE from $MIRROR (about 40 s)"
    as_root debootstrap --variant=minbase --include="$PACKAGES" "$SUITE" "$root" "$MIRROR" >&2
    # Shrink the image: package caches and lists are rebuilt by apt-get update if ever needed.
    as_root rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root"/var/log/*
    # Docker provides /dev, /proc and /sys; device nodes in a layer are at best useless.
    as_root tar -C "$root" --numeric-owner --exclude=./dev/* --exclude=./proc/* --exclude=./sys/* \
        -cf "$ROOTFS_TAR.part" .
    as_root chown "$(id -u):$(id -g)" "$ROOTFS_TAR.part"
    mv "$ROOTFS_TAR.part" "$ROOTFS_TAR"
    as_root umount -l "$root/proc" 2>/dev/null || true
    as_root rm -rf "$root"
    trap - EXIT
}

if [ "$DO_IMAGE" -eq 1 ]; then
    # The label says which packages an existing image was made with: an older one is remade.
    have="$(docker image inspect -f '{{index .Config.Labels "org.teleop-lab.base-packages"}}' "$TAG" 2>/dev/null || true)"
    if [ "$have" = "$PACKAGES" ]; then
        log "$TAG exists: skipped"
    else
        [ -s "$ROOTFS_TAR" ] || build_rootfs_tar
        log "docker import $ROOTFS_TAR as $TAG"
        docker import \
            --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
            --change 'ENV LANG=C.UTF-8' \
            --change 'CMD ["/bin/bash"]' \
            --change "LABEL org.teleop-lab.base-packages=$PACKAGES" \
            "$ROOTFS_TAR" "$TAG" >&2
    fi
fi

if [ "$DO_WHEELS" -eq 1 ]; then
    # Every runtime dependency of pyproject.toml and of the cluster extra the image installs
    # (dask.distributed, for docker-compose.sweep.yml), plus the build backend the image needs to
    # install the project itself without an index.
    reqs="$(python3 -c '
import tomllib
p = tomllib.load(open("pyproject.toml", "rb"))
print("\n".join(p["project"]["dependencies"] + p["project"]["optional-dependencies"]["cluster"]
                + p["build-system"]["requires"]))')"
    # The image's Python: CPython 3.11 on glibc 2.36 (bookworm), x86_64. pip does not infer older
    # manylinux tags from a newer one, so every tag glibc 2.36 runs is listed; abi3 wheels (zenoh)
    # and pure-Python ones (none) match too.
    platform_args=(--only-binary=:all: --implementation cp --python-version 3.11
                   --abi cp311 --abi abi3 --abi none)
    for minor in $(seq 36 -1 17); do platform_args+=(--platform "manylinux_2_${minor}_x86_64"); done
    platform_args+=(--platform manylinux2014_x86_64 --platform manylinux2010_x86_64 --platform manylinux1_x86_64
                    --platform any)
    stamp="$(printf '%s\n' "$reqs" "${platform_args[*]}" | sha256sum | cut -c1-16)"
    mkdir -p "$WHEELS_DIR"
    if [ "$(cat "$WHEELS_DIR/.stamp" 2>/dev/null || true)" = "$stamp" ]; then
        log "$WHEELS_DIR is up to date: skipped"
    else
        log "pip download into $WHEELS_DIR"
        # Old versions of a changed dependency would otherwise stay and bloat the build context.
        find "$WHEELS_DIR" -maxdepth 1 -name '*.whl' -delete
        printf '%s\n' "$reqs" > "$WHEELS_DIR/.requirements.txt"
        python3 -m pip download -q --dest "$WHEELS_DIR" "${platform_args[@]}" \
            -r "$WHEELS_DIR/.requirements.txt" >&2
        echo "$stamp" > "$WHEELS_DIR/.stamp"
    fi
fi

echo "$TAG"
