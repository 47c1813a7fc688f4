"""A Docker engine for the image tests: found or started, a local base image, the image built.

``engine()`` uses a running daemon or starts ``dockerd`` (root; ``make docker-deps`` installs
docker.io and debootstrap) and stops exactly the daemon it started, by its pid. A lock file
keeps two worktrees' docker tests from sharing (and stopping) one daemon at the same time.
``build_image`` builds the Dockerfile on a base made by ``deploy/docker/debian-base.sh``
(Docker Hub is not needed) with torch from the local CPU wheel where pip finds one.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from servicekit import REPO

LOCK = Path("/tmp/llmi3d-docker-test.lock")
BASE_TAG = "llmi3d-base:bookworm"  # deploy/docker/debian-base.sh's default
IMAGE_TAG = "llmi3d:docker-test"
WHEEL_DIR = ".docker-wheels"  # in the build context; .gitignore'd, not .dockerignore'd
DETECTOR_DIR = ".docker-detector"  # the same, for the 2D detector's TFLite file
SINGLE_STAGE_BYTES = 1.85e9  # the single-stage image of issue 16, before the multi-stage build


def docker(*args: str, timeout: float = 120, check: bool = True) -> str:
    """Run the docker CLI; its stdout (stripped). A failure shows the command's output."""
    result = subprocess.run(
        ["docker", *args], capture_output=True, text=True, timeout=timeout, check=False
    )
    if check and result.returncode != 0:
        raise AssertionError(f"docker {' '.join(args)}: {result.stdout[-2000:]}{result.stderr}")
    return result.stdout.strip()


def daemon_up() -> bool:
    try:
        return subprocess.run(["docker", "info"], capture_output=True, timeout=20).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@contextlib.contextmanager
def engine(log_dir: Path) -> Iterator[None]:
    """A usable daemon for the block; skips (with the reason) where none can be had."""
    if shutil.which("docker") is None:
        pytest.skip("no docker CLI: `make docker-deps` installs docker.io (apt-get, as root)")
    with LOCK.open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one docker test session on this machine at a time
        if daemon_up():
            yield
            return
        if shutil.which("dockerd") is None:
            pytest.skip("no Docker daemon and no dockerd: `make docker-deps` installs docker.io")
        if os.geteuid() != 0:
            pytest.skip("no Docker daemon running, and starting dockerd needs root")
        log = (log_dir / "dockerd.log").open("w")
        dockerd = subprocess.Popen(
            ["dockerd", "--pidfile", str(log_dir / "dockerd.pid")],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # a Ctrl-C of pytest does not kill it half-way
        )
        try:
            end = time.monotonic() + 60
            while not daemon_up():
                if dockerd.poll() is not None or time.monotonic() > end:
                    tail = (log_dir / "dockerd.log").read_text()[-1500:]
                    pytest.skip(f"dockerd could not be started here: {tail}")
                time.sleep(0.5)
            yield
        finally:
            dockerd.terminate()  # dockerd stops the containerd it started itself
            try:
                dockerd.wait(60)
            except subprocess.TimeoutExpired:
                dockerd.kill()
                dockerd.wait(10)
            log.close()


def base_image() -> str:
    """``LLMI3D_DOCKER_BASE_IMAGE`` (e.g. python:3.11-slim where Docker Hub answers) or the
    local Debian bookworm base, built once and then reused by its tag."""
    if "LLMI3D_DOCKER_BASE_IMAGE" in os.environ:
        return os.environ["LLMI3D_DOCKER_BASE_IMAGE"]
    if shutil.which("debootstrap") is None and not docker("images", "-q", BASE_TAG):
        pytest.fail("no debootstrap for the local base image: run `make docker-deps`")
    script = REPO / "deploy" / "docker" / "debian-base.sh"
    result = subprocess.run(
        ["bash", str(script), BASE_TAG], capture_output=True, text=True, timeout=900, check=False
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return BASE_TAG


def local_torch_wheel_dir() -> str | None:
    """Where pip on this machine takes torch==2.13.0 from, if that is a local CPU wheel.

    ``pip download --no-index`` looks only at the configured ``find-links`` folders (no
    download); the wheel is copied into the build context. None: use ``TORCH_INDEX_URL``.
    """
    target = REPO / WHEEL_DIR
    download = ["download", "--no-index", "--no-deps", "--only-binary=:all:", "--dest", str(target)]
    result = subprocess.run(
        [sys.executable, "-m", "pip", *download, "torch==2.13.0"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    wheels = sorted(target.glob("torch-2.13.0+cpu-*.whl")) if result.returncode == 0 else []
    return WHEEL_DIR if wheels else None


def local_detector_dir() -> str | None:
    """The 2D detectors' files that `make setup` put in place (Objectron's TFLite file, the COCO
    detector's nanodet.json + nanodet.bin), copied into the build context (``DETECTOR_DIR``);
    None when there are none (the image then runs without a detector)."""
    from model.pipeline.coco_detector import MODEL_FILE, WEIGHTS_FILE
    from model.pipeline.coco_detector import default_dir as coco_dir
    from model.pipeline.detector import default_path

    sources = [p for p in (default_path(),) if p is not None and p.is_file()]
    coco = coco_dir()
    if coco is not None and (coco / MODEL_FILE).is_file() and (coco / WEIGHTS_FILE).is_file():
        sources += [coco / MODEL_FILE, coco / WEIGHTS_FILE]
    if not sources:
        return None
    target = REPO / DETECTOR_DIR
    target.mkdir(exist_ok=True)
    for source in sources:
        shutil.copy2(source, target / source.name)
    return DETECTOR_DIR


def build_image(log_dir: Path) -> str:
    """Build the Dockerfile as ``IMAGE_TAG``; the layers are cached between runs."""
    args = ["--build-arg", f"BASE_IMAGE={base_image()}"]
    wheel_dir = local_torch_wheel_dir()
    if wheel_dir is not None:
        args += ["--build-arg", f"TORCH_WHEEL_DIR={wheel_dir}"]
    detector_dir = local_detector_dir()
    if detector_dir is not None:
        args += ["--build-arg", f"DETECTOR_DIR={detector_dir}"]
    previous = docker("image", "inspect", "--format", "{{.Id}}", IMAGE_TAG, check=False)
    started = time.monotonic()
    result = subprocess.run(
        ["docker", "build", "--tag", IMAGE_TAG, *args, str(REPO)],
        capture_output=True,
        text=True,
        timeout=1500,
        check=False,
        env={**os.environ, "DOCKER_BUILDKIT": "0"},  # the classic builder: no buildx plugin here
    )
    (log_dir / "build.log").write_text(result.stdout + result.stderr)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    if previous and previous != docker("image", "inspect", "--format", "{{.Id}}", IMAGE_TAG):
        # The image this test built last time, now untagged: its environment layer (~1.2 GB)
        # is not a cache of anything. By id; the cached build-stage layers stay.
        docker("rmi", previous, check=False)
    print(f"built {IMAGE_TAG} in {time.monotonic() - started:.0f} s ({' '.join(args)})")
    return IMAGE_TAG


def compose_command() -> list[str]:
    """``docker compose`` (v2 plugin) or ``docker-compose`` (Debian's v1); skips without one."""
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.skip("no docker compose: `make docker-deps` installs Debian's docker-compose")


def host_port(container: str, port: int = 8000) -> int:
    """The loopback port docker mapped the container's ``port`` to."""
    mapping = json.loads(
        docker("inspect", "--format", "{{json .NetworkSettings.Ports}}", container)
    )
    return int(mapping[f"{port}/tcp"][0]["HostPort"])


def wait_healthy(container: str, timeout: float = 240) -> float:
    """Seconds until the HEALTHCHECK reports healthy; fails with the logs otherwise."""
    started = time.monotonic()
    while time.monotonic() - started < timeout:
        state = json.loads(docker("inspect", "--format", "{{json .State}}", container))
        status = state.get("Health", {}).get("Status")
        if status == "healthy":
            return time.monotonic() - started
        if status == "unhealthy" or not state["Running"]:
            break
        time.sleep(1)
    raise AssertionError(f"container not healthy ({status}): {logs(container)[-3000:]}")


def logs(container: str) -> str:
    """The container's stdout and stderr, interleaved."""
    result = subprocess.run(
        ["docker", "logs", container],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=60,
        check=False,
    )
    return result.stdout
