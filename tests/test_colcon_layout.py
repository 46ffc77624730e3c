"""colcon builds the package where `ros2 run quad2d <exe>` looks for it."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = [
    "plan", "simulator", "mpc", "planner", "disturbance", "record", "report", "demo", "warm_up"
]
# A shell whose PATH lacks the venv: the wrappers must not depend on which python3 is first.
CLEAN_PATH = "/usr/local/bin:/usr/bin:/bin"


def console_script(exe: str) -> str:
    """The console script a lib/quad2d wrapper runs (setup.cfg's entry points)."""
    return "quad2d-" + exe.replace("_", "-")


def copy_checkout(dest: Path) -> Path:
    """A copy of the checkout to build from, so the checkout gets no build artefacts."""
    shutil.copytree(
        ROOT,
        dest,
        ignore=shutil.ignore_patterns(
            ".git", ".venv*", "build", "install", "log", "runs", "*.egg-info", "__pycache__", ".ros"
        ),
    )
    return dest


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    colcon = shutil.which("colcon") or str(Path(sys.executable).with_name("colcon"))
    if not Path(colcon).exists():
        pytest.skip("colcon is not installed (pip install colcon-core colcon-ros)")
    work = tmp_path_factory.mktemp("colcon")
    copy_checkout(work / "src" / "quad2d")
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


def ros2_run(prefix: Path, exe: str, env: dict[str, str]) -> None:
    """Find ``exe`` as ``ros2 run quad2d <exe>`` does (the package's prefix from the ament
    index on AMENT_PREFIX_PATH, then an executable file lib/quad2d/<exe> under it), exec it
    from a PATH without the venv and check that it starts: a tool prints its usage, a node
    refuses a bad parameter."""
    env = {**env, "AMENT_PREFIX_PATH": str(prefix)}
    found = subprocess.run(
        [
            sys.executable,
            "-c",
            "from ament_index_python.packages import get_package_prefix; "
            "print(get_package_prefix('quad2d'))",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert found.returncode == 0, found.stderr
    path = Path(found.stdout.strip()) / "lib" / "quad2d" / exe
    assert path.is_file() and os.access(path, os.X_OK)
    if exe in ("plan", "record", "report", "demo", "warm_up"):
        args = ["--help"]
    else:  # a node: it starts, reads its parameters and refuses a bad one by name
        bad = "period_steps:=0" if exe == "disturbance" else "dt:=-1.0"
        args = ["--ros-args", "-p", bad]
    done = subprocess.run(
        [str(path), *args],  # as ros2 run does: the file's #! line picks the interpreter
        env={**env, "PATH": CLEAN_PATH},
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


@pytest.mark.parametrize("exe", EXECUTABLES)
def test_executables_in_lib_quad2d(colcon_install, exe):
    site = next((colcon_install / "lib").glob("python3*/site-packages"))
    # the README's `source install/setup.bash` (colcon-bash); colcon-core writes setup.sh
    sourced = subprocess.run(
        ["sh", "-c", f'. "{colcon_install.parent}/setup.sh" && env -0'],
        env={"HOME": os.environ.get("HOME", "/"), "PATH": CLEAN_PATH},
        capture_output=True,
        check=True,
        timeout=60,
    )
    setup = dict(v.split("=", 1) for v in sourced.stdout.decode().split("\0") if "=" in v)
    assert str(site) in setup["PYTHONPATH"].split(os.pathsep)
    env = {**os.environ, **setup}
    ros2_run(colcon_install, exe, env)
    imported = subprocess.run(
        [sys.executable, "-c", "import quad2d_mpc, sys; print(quad2d_mpc.__file__)"],
        env={**env, "AMENT_PREFIX_PATH": str(colcon_install)},
        capture_output=True,
        text=True,
        cwd="/",
        timeout=60,
    )
    assert str(site) in imported.stdout  # the installed copy, not the checkout


@pytest.fixture(scope="module")
def editable_prefix(tmp_path_factory):
    """What `make` adds to its editable venv: the data files, next to the console scripts
    pip installed with this Python (prefix/bin is this interpreter's folder)."""
    bin_dir = Path(sys.executable).parent
    if not (bin_dir / console_script("mpc")).exists():
        pytest.skip(f"no quad2d console scripts in {bin_dir} (not a pip-installed venv)")
    prefix = tmp_path_factory.mktemp("venv-prefix")
    (prefix / "bin").symlink_to(bin_dir)
    subprocess.run(
        [sys.executable, str(ROOT / "tools" / "install_ros_layout.py"), "--prefix", str(prefix)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return prefix


@pytest.mark.parametrize("exe", EXECUTABLES)
def test_ros2_run_finds_the_editable_install(editable_prefix, exe):
    ros2_run(editable_prefix, exe, dict(os.environ))


def test_make_venv_has_what_ros2_run_needs():
    if Path(sys.prefix).resolve() != (ROOT / ".venv").resolve():
        pytest.skip("not running in the Makefile's .venv")
    prefix = Path(sys.prefix)
    assert (prefix / "share/ament_index/resource_index/packages/quad2d").is_file()
    for exe in EXECUTABLES:
        wrapper = prefix / "lib" / "quad2d" / exe
        assert os.access(wrapper, os.X_OK)
        assert wrapper.read_bytes() == (ROOT / "scripts" / exe).read_bytes()
        script = prefix / "bin" / console_script(exe)
        assert script.read_text().splitlines()[0] == f"#!{prefix / 'bin' / 'python'}"
