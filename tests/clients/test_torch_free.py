"""The SDK in a fresh virtual environment with only ``llmi3d[client]``: no torch, no FastAPI.

The venv gets exactly the distributions the ``client`` extra resolves to (linked from this
environment, no network) and the repository on its path. ``import clients`` and
``llmi3d ground --url`` against a real server must work there, and torch must be absent.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import venv
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def _requirement_names(requirements: list[str]) -> list[str]:
    """Names of the requirements that apply here, without the dependency's own extras."""
    names = []
    for text in requirements:
        requirement = Requirement(text)
        if requirement.marker is None or requirement.marker.evaluate({"extra": ""}):
            names.append(requirement.name)
    return names


def client_distributions() -> dict[str, metadata.Distribution]:
    """``llmi3d[client]`` and everything it needs, as installed here."""
    extra = metadata.metadata("llmi3d").get_all("Requires-Dist") or []
    wanted = [r.split(";")[0] for r in extra if re.search(r"extra\s*==\s*.client.", r)]
    assert wanted, "pyproject.toml has no [client] extra"
    found: dict[str, metadata.Distribution] = {}
    todo = _requirement_names(wanted)
    while todo:
        name = todo.pop().lower().replace("_", "-")
        if name in found:
            continue
        dist = metadata.distribution(name)
        found[name] = dist
        todo.extend(_requirement_names(dist.requires or []))
    return found


@pytest.fixture(scope="module")
def client_python(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("client-venv")
    venv.EnvBuilder(with_pip=False, symlinks=True).create(root)
    (site,) = root.glob("lib/python*/site-packages")
    for dist in client_distributions().values():
        top = {Path(str(f)).parts[0] for f in dist.files or []}
        base = Path(str(dist.locate_file("")))
        for entry in top:
            if entry.endswith(".pth") or entry == "..":
                continue
            target = site / entry
            if not target.exists() and (base / entry).exists():
                target.symlink_to(base / entry)
    (site / "llmi3d-repo.pth").write_text(str(REPO) + "\n")
    return root / "bin" / "python"


def _run(python: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(
        [str(python), *args], capture_output=True, text=True, timeout=120, env=env, cwd="/"
    )


def test_the_client_extra_is_the_four_packages():
    names = set(client_distributions())
    assert {"httpx", "websockets", "pydantic", "numpy"} <= names
    assert not names & {"torch", "fastapi", "starlette", "uvicorn", "opencv-python-headless"}


def test_clients_import_without_torch(client_python):
    code = (
        "import sys, clients\n"
        "from clients import GroundingClient, ChatSession, GroundResponse\n"
        "server = ('torch', 'fastapi', 'starlette', 'model', 'cv2')\n"
        "banned = [m for m in server if m in sys.modules]\n"
        "try:\n"
        "    import torch\n"
        "    present = True\n"
        "except ModuleNotFoundError:\n"
        "    present = False\n"
        "print(banned, present)\n"
    )
    done = _run(client_python, "-c", code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[] False"  # nothing server-side loaded; torch not even there


def test_llmi3d_ground_url_from_the_client_venv(client_python, live_server, kitti_frame):
    image = kitti_frame.image_path
    cli = "import sys; from clients.cli import main; sys.exit(main(sys.argv[1:]))"
    done = _run(
        client_python,
        "-c",
        cli,
        "ground",
        str(image),
        "--text",
        "the car",
        "--url",
        live_server.url,
        "--api-key",
        live_server.api_key,
        "--json",
    )
    assert done.returncode == 0, done.stderr
    body = json.loads(done.stdout)
    assert body["model"] == "llmi3d-tiny" and len(body["detections"]) == 1
    assert len(body["detections"][0]["corners_3d"]) == 8  # geometry computed by the server
    commands = _run(client_python, "-c", cli, "--help").stdout.split("positional arguments")[1]
    listed = {line.split()[0] for line in commands.splitlines()[2:] if line.startswith("    ")}
    assert {"ground", "chat"} <= listed
    assert "serve" not in listed  # no server installed to serve with
