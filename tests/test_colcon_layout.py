"""colcon builds the package where `ros2 run quad2d <exe>` looks for it."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = ["plan", "simulator", "mpc", "disturbance", "record", "report", "demo"]


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    colcon = shutil.which("colcon") or str(Path(sys.executable).with_name("colcon"))
    if not Path(colcon).exists():
        pytest.skip("colcon is not installed (pip install colcon-core colcon-ros)")
    work = tmp_path_factory.mktemp("colcon")
    src = work / "src" / "quad2d"
    # Build from a copy so the checkout gets no build artefacts.
    shutil.copytree(
        ROOT,
        src,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "build", "install", "log", "runs", "*.egg-info", "__pycache__", ".ros"
        ),
    )
    subprocess.run(
        [
            colcon,
            "--log-base",
            str(work / "log"),
            "build",
            "--base-paths",
            str(work / "src"),
            "--build-base",
            str(work / "build"),
            "--install-base",
            str(work / "install"),
        ],
        check=True,
        cwd=work,
        capture_output=True,
        text=True,
        timeout=300,
    )
    return work / "install" / "quad2d"


def test_ament_index_and_package_xml(colcon_install):
    assert (colcon_install / "share/ament_index/resource_index/packages/quad2d").is_file()
    assert (colcon_install / "share/quad2d/package.xml").is_file()


def test_visualization_configs_are_installed(colcon_install):
    import json

    import yaml

    layout = json.loads((colcon_install / "share/quad2d/config/quad2d.foxglove.json").read_text())
    topics = layout["configById"]["3D!quad2d"]["topics"]
    assert {"/quad2d/markers", "/quad2d/plan", "/quad2d/reference"} <= set(topics)
    rviz = yaml.safe_load((colcon_install / "share/quad2d/config/quad2d.rviz").read_text())
    manager = rviz["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == "world"
    shown = {d["Topic"]["Value"] for d in manager["Displays"] if "Topic" in d}
    assert shown == {"quad2d/markers", "quad2d/plan", "quad2d/reference"}


@pytest.mark.parametrize("exe", EXECUTABLES)
def test_executables_in_lib_quad2d(colcon_install, exe):
    path = colcon_install / "lib" / "quad2d" / exe
    assert path.is_file() and os.access(path, os.X_OK)
    site = next((colcon_install / "lib").glob("python3*/site-packages"))
    env = {
        **os.environ,
        "PYTHONPATH": f"{site}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "AMENT_PREFIX_PATH": str(colcon_install),
    }
    # What `ros2 run quad2d <exe>` does: find lib/<pkg>/<exe> under the prefix, run it.
    if exe in ("plan", "record", "report", "demo"):
        args = ["--help"]
    else:  # a node: it starts, reads its parameters and refuses a bad one by name
        bad = "period_steps:=0" if exe == "disturbance" else "dt:=-1.0"
        args = ["--ros-args", "-p", bad]
    done = subprocess.run(
        [sys.executable, str(path), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
    )
    if args == ["--help"]:
        assert done.returncode == 0, done.stderr
        assert "usage" in done.stdout.lower()
    else:
        assert done.returncode == 2, done.stderr
        assert args[-1].split(":=")[0] in done.stderr
    imported = subprocess.run(
        [sys.executable, "-c", "import quad2d_mpc, sys; print(quad2d_mpc.__file__)"],
        env=env,
        capture_output=True,
        text=True,
        cwd="/",
        timeout=60,
    )
    assert str(site) in imported.stdout  # the installed copy, not the checkout
