"""The package as a user installs it: the wheel built from the repository's files, installed with its
dependencies into a fresh virtual environment outside the repository, and ``edge-predict --demo`` run there
from an empty folder.

The dependencies are those of the environment running the tests, seen through a folder of links to its
installed distributions (the project's own editable install left out), so pip resolves every requirement of
the wheel against installed distributions without downloading torch again; ``pip install --no-index`` fails
if one is missing."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from edge import messages
from edge.files import DEMO_CELL, SHIPPED
from tests.conftest import ROOT
from tests.zenoh_util import Collector, open_client, wait_connected

pytestmark = pytest.mark.e2e

SHIPPED_FILES = {f"edge/assets/{f}" for f in [*SHIPPED.values(), "demo_clips.meta.json", DEMO_CELL]}
MODELS = {f for f in SHIPPED_FILES if f.endswith(".safetensors")}


def _run(cmd: list, cwd: Path, timeout: float = 300) -> str:
    out = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                         env=_clean_env(), check=False)
    assert out.returncode == 0, f"{cmd}:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out.stdout


def _clean_env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """``pip wheel --no-deps .`` in a copy of the files git would carry (tracked, and untracked not ignored)."""
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True,
                           check=True).stdout.decode().split("\0")
    for name in filter(None, files):
        if (ROOT / name).is_symlink() or (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name, follow_symlinks=False)
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", ".", "-w", out], cwd=src)
    (built,) = out.glob("transfusion_edge-*.whl")
    return built


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    """A fresh venv (outside the repository) with the wheel installed by pip, dependencies resolved."""
    root = tmp_path_factory.mktemp("install")
    base = Path(sys.base_prefix) / "bin" / "python3"
    _run([base, "-m", "venv", "--without-pip", root / "venv"], cwd=root)
    deps = root / "deps"  # this environment's distributions, the project's own left out
    deps.mkdir()
    for entry in Path(sysconfig.get_paths()["purelib"]).iterdir():
        own = entry.name.startswith(("transfusion_edge-", "__editable__")) or entry.name in ("edge", "trainer")
        if not own and entry.suffix != ".pth" and entry.name != "__pycache__":
            (deps / entry.name).symlink_to(entry)
    python = root / "venv" / "bin" / "python"
    site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=root).strip())
    (site / "dependencies.pth").write_text(f"{deps}\n")
    _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-index", "-q", wheel], cwd=root)
    return root / "venv"


def test_the_wheel_carries_the_shipped_models_and_no_calibration_fold(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    assert len(MODELS) == 4 and SHIPPED_FILES <= names, sorted(SHIPPED_FILES - names)
    assert not [n for n in names if "crossfit" in n]


def _connected(client) -> bool:
    try:
        wait_connected(client, "hrc/cell1/alive/predictor", timeout=120)
    except TimeoutError:
        return False
    return True


@pytest.mark.timeout(600)
def test_the_installed_wheel_runs_the_demo_outside_the_repository(venv, tmp_path, port):
    python, cwd = venv / "bin" / "python", tmp_path / "work"
    cwd.mkdir()
    code = ("import edge, edge.files as f; print(edge.__file__); "
            "print(all(f.shipped_path(n).is_file() for n in f.SHIPPED))")
    where = _run([python, "-c", code], cwd=cwd).split()
    assert Path(where[0]).is_relative_to(venv) and where[1] == "True", where  # the wheel's edge, not the checkout's
    # the live view's ports are fixed in the demo cell and may be held by another test's process: none here
    proc = subprocess.Popen([venv / "bin" / "edge-predict", "--demo", "--view", "none", "--listen",
                             f"tcp/127.0.0.1:{port}"], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=_clean_env())
    client = open_client(port)
    started = received = False
    try:
        started = _connected(client)
        preds = Collector(client, "hrc/cell1/prediction/*")
        received = started and preds.wait(5, timeout=60)
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        client.close()
    assert started, f"no liveliness token within 120 s:\n{out.decode()[-3000:]}"
    assert received, f"fewer than 5 predictions within 60 s:\n{out.decode()[-3000:]}"
    assert proc.returncode == 0, out.decode()[-3000:]
    msg = messages.decode(preds.samples[-1][1], messages.PREDICTION)
    assert msg.hypotheses == 50 and msg.horizon == 100 and len(msg.joint_names) == 17
    assert list((cwd / "recordings").rglob("*.mcap")), "no recording in the current folder"
    package = Path(where[0]).parent
    assert not list(package.rglob("*.mcap")) and not (package / "recordings").exists()  # nothing beside the package
