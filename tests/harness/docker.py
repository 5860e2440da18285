"""Docker plumbing of the tests: the engine, the compose command, and the image the stacks run.

The image takes minutes to build cold (a Debian base made by ``scripts/make-base-image.sh`` where no
registry answers, then ``docker build``), and nothing else in the suite needs it. So
``tests/conftest.py`` starts :data:`BUILD` in the background when the session collects a test
marked ``docker`` and runs those tests last: the build overlaps every other test, and the first
stack only waits for what is left of it. An unchanged tree reuses its image without a build
(:func:`source_digest`).
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
OFFICIAL_BASE = "python:3.11-slim"
LOCAL_BASE = "teleop-base:bookworm"
IMAGE_REPO = "teleop-lab"


def run(argv: list[str], *, timeout: float = 120, env: dict[str, str] | None = None,
        check: bool = True) -> subprocess.CompletedProcess:
    """``argv``'s completed process; with ``check``, an AssertionError with its output if it failed."""
    p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, env=env)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(argv[:6])}... failed ({p.returncode}):\n"
                             f"{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return p


def docker_engine() -> str | None:
    """None if a Docker engine answers, else why not."""
    if shutil.which("docker") is None:
        return "no docker client on PATH"
    try:
        p = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"], capture_output=True, text=True,
                           timeout=30)
    except subprocess.TimeoutExpired:
        return "docker info did not answer within 30 s"
    if p.returncode != 0 or not p.stdout.strip():
        return f"docker info: no engine answers ({(p.stderr or p.stdout).strip()[:300]})"
    return None


def compose_command() -> list[str] | None:
    for cmd in (["docker", "compose"], ["docker-compose"]):
        if shutil.which(cmd[0]) and subprocess.run([*cmd, "version"], capture_output=True).returncode == 0:
            return cmd
    return None


def image_exists(tag: str) -> bool:
    return subprocess.run(["docker", "image", "inspect", tag], capture_output=True).returncode == 0


def base_image() -> str:
    """The official slim image if here or pullable, else the local Debian base (made if missing)."""
    if os.environ.get("TELEOP_BASE_IMAGE"):
        return os.environ["TELEOP_BASE_IMAGE"]
    for tag in (OFFICIAL_BASE, LOCAL_BASE):
        if image_exists(tag):
            break
    else:
        pulled = subprocess.run(["docker", "pull", OFFICIAL_BASE], capture_output=True, text=True, timeout=300)
        if pulled.returncode == 0:
            return OFFICIAL_BASE
        print(f"no registry ({pulled.stderr.strip()[:200]}): making {LOCAL_BASE} from Debian's packages")
        tag = LOCAL_BASE
    if tag == LOCAL_BASE:
        # Also refreshes the wheel folder (skipped when its stamp matches the dependencies).
        run(["bash", str(ROOT / "scripts" / "make-base-image.sh")], timeout=1800)
    return tag


BUILD_INPUTS = ["Dockerfile", ".dockerignore", "pyproject.toml", "README.md", "docker/wheels/.stamp"]
BUILD_DIRS = ["shared", "master_app", "slave_app", "netem", "web"]


def source_digest(base: str) -> str:
    """A digest of what goes into the image: an unchanged tree reuses the image without a build."""
    h = hashlib.sha256(run(["docker", "image", "inspect", "-f", "{{.Id}}", base]).stdout.encode())
    files = [ROOT / f for f in BUILD_INPUTS] + sorted(
        p for d in BUILD_DIRS for p in (ROOT / d).rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix not in (".pyc", ".nbi", ".nbc"))
    for p in files:
        if p.exists():
            h.update(str(p.relative_to(ROOT)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:12]


#: Held while an image is made: another test session on this machine (a second pytest worker)
#: waits for it, then finds the image made, instead of building the same one beside it.
BUILD_LOCK = Path(os.environ.get("TMPDIR", "/tmp")) / "teleop-lab-image-build.lock"


def build_image() -> str:
    if os.environ.get("TELEOP_TEST_IMAGE"):  # an image built beforehand, e.g. by `docker compose build`
        return os.environ["TELEOP_TEST_IMAGE"]
    with open(BUILD_LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _build_image()


def _build_image() -> str:
    base = base_image()
    tag = f"{IMAGE_REPO}:test-{source_digest(base)}"
    if image_exists(tag):
        print(f"image {tag} is up to date (base {base}): no build")
        return tag
    t0 = time.monotonic()
    run(["docker", "build", "--build-arg", f"BASE_IMAGE={base}", "-t", tag, str(ROOT)], timeout=3000)
    print(f"built {tag} on {base} in {time.monotonic() - t0:.0f} s")
    # Older test images of this repository only take disk space now.
    old = run(["docker", "image", "ls", IMAGE_REPO, "--format", "{{.Repository}}:{{.Tag}}"]).stdout.split()
    stale = [t for t in old if t.startswith(f"{IMAGE_REPO}:test-") and t != tag]
    if stale:
        run(["docker", "rmi", *stale], check=False)
    return tag


class BackgroundBuild:
    """:func:`build_image` on a thread, started once; :meth:`image` waits for it."""

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._tag: str | None = None
        self._error: BaseException | None = None
        self.seconds = 0.0

    def start(self) -> bool:
        """Start the build if a Docker engine answers (and no image was given); whether it started."""
        with self._lock:
            if self._thread is not None:
                return True
            if os.environ.get("TELEOP_TEST_IMAGE") or docker_engine() is not None:
                return False
            self._thread = threading.Thread(target=self._build, name="docker image build", daemon=True)
            self._thread.start()
            return True

    def _build(self) -> None:
        t0 = time.monotonic()
        try:
            self._tag = build_image()
        except BaseException as exc:  # re-raised by image(), in the test that needs it
            self._error = exc
        self.seconds = time.monotonic() - t0

    def image(self) -> str:
        """The image's tag: built here if no build was started, else what the build made (or raised)."""
        self.start()
        if self._thread is None:  # TELEOP_TEST_IMAGE, or no engine (the caller skipped already)
            return build_image()
        self._thread.join()
        if self._error is not None:
            raise self._error
        assert self._tag is not None
        return self._tag


#: The session's one image build.
BUILD = BackgroundBuild()
