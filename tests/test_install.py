"""The package as a user installs it: README's `pip install '.[ros]'` into a fresh venv, the
`quad2d-warm-up` step, the lib/quad2d wrappers from a shell without the venv, and what a
start says (the kernels' compile, unknown parameters).

The fresh-venv tests are marked ``slow`` (minutes: `make test-install` runs them).
"""

from __future__ import annotations

import configparser
import os
import re
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from tests.test_colcon_layout import CLEAN_PATH, EXECUTABLES, ROOT, copy_checkout, ros2_run

ANNOUNCE = "compiling the solver's kernels once per install"

# setup.cfg's requirement -> package.xml's keys (rosdep keys; -pip: from PyPI).
ROSDEP_KEYS = {
    "numpy": ["python3-numpy"],
    "scipy": ["python3-scipy"],
    "qpsolvers": ["python3-qpsolvers-pip"],
    "osqp": ["python3-osqp-pip"],
    "piqp": ["python3-piqp-pip"],
    "numba": ["python3-numba"],
    "matplotlib": ["python3-matplotlib"],
    "pillow": ["python3-pil"],
    "ros-jazzy-rclpy": ["rclpy"],
    "ros-jazzy-common-interfaces": [
        "std_msgs", "geometry_msgs", "nav_msgs", "diagnostic_msgs", "visualization_msgs"
    ],
    "rosbags": ["python3-rosbags-pip"],
    "pytest": ["python3-pytest"],
    "hypothesis": ["python3-hypothesis"],
    "colcon-core": ["python3-colcon-common-extensions"],
    "colcon-ros": ["python3-colcon-common-extensions"],
    "ruff": ["python3-ruff-pip"],
    "mcap": ["python3-mcap-pip"],
    "pyyaml": ["python3-yaml"],
}  # fmt: skip


def requirement_names(text: str) -> set[str]:
    return {
        re.split(r"[\[<>=!~ ]", line.strip())[0].lower()
        for line in text.splitlines()
        if line.strip()
    }


def test_package_xml_declares_every_run_and_test_requirement_of_setup_cfg():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    run = requirement_names(cfg["options"]["install_requires"])
    run |= requirement_names(cfg["options.extras_require"]["ros"])
    test = requirement_names(cfg["options.extras_require"]["test"])
    xml = ET.parse(ROOT / "package.xml").getroot()
    declared = {tag: {e.text for e in xml.iter(tag)} for tag in ("exec_depend", "test_depend")}
    assert run | test <= set(ROSDEP_KEYS), "a new requirement: give it its rosdep key here"
    assert {k for name in run for k in ROSDEP_KEYS[name]} <= declared["exec_depend"]
    assert {k for name in test for k in ROSDEP_KEYS[name]} <= declared["test_depend"]
    # the keys rosdistro lacks, defined here for rosdep: each one package.xml uses
    own = re.findall(r"^(\S+):$", (ROOT / "rosdep/quad2d.yaml").read_text(), re.MULTILINE)
    assert own and set(own) <= declared["exec_depend"] | declared["test_depend"]


@pytest.mark.dds  # (starts a process)
def test_the_kernel_cache_check_sees_a_filled_and_an_empty_cache(tmp_path):
    from quad2d_mpc.compiled import kernels, uncached

    found = kernels()  # conftest has compiled or loaded them all
    assert len(found) >= 20 and uncached(found) == []
    code = "from quad2d_mpc.compiled import kernels, uncached; k = kernels(); "
    code += "print(len(k), len(uncached(k)))"
    empty = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert empty.returncode == 0, empty.stderr
    assert empty.stdout.split() == [str(len(found))] * 2  # a cache of its own: all missing


@pytest.mark.dds
def test_an_unknown_parameter_is_named_with_the_closest_declared_one():
    import rclpy
    from rclpy.context import Context

    from quad2d_sim.ros.common import undeclared_overrides, unknown_parameters_warning
    from tests.ros_helpers import fresh_domain_id

    ctx = Context()
    args = ["--ros-args", "-p", "horizn:=40", "-p", "horizon:=30", "-p", "zzz:=1"]
    rclpy.init(context=ctx, domain_id=fresh_domain_id(), args=args)
    try:
        node = rclpy.create_node("mpc", context=ctx)
        node.declare_parameter("horizon", 20)
        assert node.get_parameter("horizon").value == 30  # a declared one is taken
        assert undeclared_overrides(node) == ["horizn", "zzz"]
        warning = unknown_parameters_warning(node)
        assert "horizn (did you mean horizon?)" in warning and "zzz" in warning
        assert "ros2 param list /mpc" in warning
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=fresh_domain_id(), args=["--ros-args", "-p", "steps:=3"])
    try:
        node = rclpy.create_node("sim", context=ctx)
        node.declare_parameter("steps", 0)
        assert unknown_parameters_warning(node) is None
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


# --- a fresh `pip install '.[ros]'` (non-editable), as the README's pip path shows --------


def user_env(venv: Path, home: Path, **extra: str) -> dict[str, str]:
    """A shell whose PATH lacks the venv; `ros2 run` finds the package by AMENT_PREFIX_PATH."""
    from tests.ros_helpers import fresh_domain_id

    env = {k: v for k, v in os.environ.items() if k in ("HOME", "LANG", "USER")}
    env.update(
        PATH=CLEAN_PATH,
        AMENT_PREFIX_PATH=str(venv),
        ROS_DOMAIN_ID=str(fresh_domain_id()),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        ROS_HOME=str(home),
        ROS_LOG_DIR=str(home / "log"),
        PYTHONUNBUFFERED="1",
        **extra,
    )
    return env


@pytest.fixture(scope="module")
def pip_venv(tmp_path_factory):
    work = tmp_path_factory.mktemp("pip-install")
    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    src = copy_checkout(work / "src")
    done = subprocess.run(  # the README's command, with CI's pins
        [venv / "bin/python", "-m", "pip", "install", "-q", "-c", ROOT / "constraints.txt",
         f"{src}[ros]"],
        capture_output=True, text=True, timeout=1200, cwd=work,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return venv


class Started:
    """A process whose merged output goes to a file, read while it runs."""

    def __init__(self, cmd: list, env: dict[str, str], log: Path):
        self.log = log
        with open(log, "w") as out:
            self.proc = subprocess.Popen(
                cmd, env=env, stdout=out, stderr=subprocess.STDOUT, cwd="/"
            )

    def text(self) -> str:
        return self.log.read_text()

    def wait_for(self, *needles: str, timeout: float = 300.0) -> str:
        """The output once it holds every needle (fails if the process exits first)."""
        deadline = time.monotonic() + timeout
        while not all(n in self.text() for n in needles):
            assert self.proc.poll() is None, f"exited {self.proc.returncode}:\n{self.text()}"
            assert time.monotonic() < deadline, f"no {needles} in:\n{self.text()}"
            time.sleep(0.2)
        return self.text()


@pytest.mark.dds
@pytest.mark.slow
def test_a_first_start_without_warm_up_says_first_that_it_compiles(pip_venv, tmp_path):
    # the fresh install's state: numba's cache (a folder of its own here) is empty
    env = user_env(pip_venv, tmp_path, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    mpc = Started([pip_venv / "lib/quad2d/mpc"], env, tmp_path / "mpc.log")
    try:
        first = mpc.wait_for(ANNOUNCE).splitlines()[0]
        assert first.startswith("quad2d: " + ANNOUNCE) and "quad2d-warm-up" in first
    finally:
        mpc.proc.kill()  # (mid-compile: nothing to stop cleanly)
        mpc.proc.wait(timeout=30)


@pytest.mark.dds
@pytest.mark.slow
def test_warm_up_then_the_mpc_starts_from_a_shell_without_the_venv(pip_venv, tmp_path):
    env = user_env(pip_venv, tmp_path)
    warm = subprocess.run(
        [pip_venv / "bin/quad2d-warm-up"], env=env, capture_output=True, text=True, timeout=600
    )
    assert warm.returncode == 0, warm.stderr
    assert warm.stdout.startswith("quad2d: " + ANNOUNCE)  # the fresh install compiles
    assert re.search(r"compiled [1-9]\d* and loaded 0 kernels", warm.stdout), warm.stdout
    again = subprocess.run(
        [pip_venv / "bin/quad2d-warm-up"], env=env, capture_output=True, text=True, timeout=600
    )
    assert re.search(r"compiled 0 and loaded [1-9]\d* kernels", again.stdout), again.stdout
    # what `ros2 run quad2d mpc --ros-args -p horizn:=40` execs
    cmd = [pip_venv / "lib/quad2d/mpc", "--ros-args", "-p", "horizn:=40"]
    mpc = Started(cmd, env, tmp_path / "mpc.log")
    try:
        log = mpc.wait_for("mpc ready", "horizn", timeout=120)
    finally:
        mpc.proc.send_signal(signal.SIGINT)
        code = mpc.proc.wait(timeout=60)
    assert code == 0, mpc.text()
    assert ANNOUNCE not in log  # loaded from the cache the warm-up filled
    warn = next(line for line in log.splitlines() if "horizn" in line)
    assert "WARN" in warn and "did you mean horizon?" in warn


@pytest.mark.dds
@pytest.mark.slow
@pytest.mark.parametrize("exe", EXECUTABLES)
def test_every_wrapper_of_the_pip_install_runs_without_the_venv(pip_venv, tmp_path, exe):
    ros2_run(pip_venv, exe, user_env(pip_venv, tmp_path))


def test_dds_domains_stay_in_the_range_ros2_calls_safe():
    from bench.common import DOMAIN_COUNT, DOMAIN_FIRST
    from tests.ros_helpers import TEST_DOMAIN_COUNT, TEST_DOMAIN_FIRST, fresh_domain_id

    run = [fresh_domain_id() for _ in range(TEST_DOMAIN_COUNT)]
    assert len(set(run)) == TEST_DOMAIN_COUNT  # distinct in a row
    assert set(run) == set(range(TEST_DOMAIN_FIRST, TEST_DOMAIN_FIRST + TEST_DOMAIN_COUNT))
    tests = range(TEST_DOMAIN_FIRST, TEST_DOMAIN_FIRST + TEST_DOMAIN_COUNT)
    bench = range(DOMAIN_FIRST, DOMAIN_FIRST + DOMAIN_COUNT)
    assert set(tests).isdisjoint(bench) and min(tests) >= 0 and max(bench) <= 101
