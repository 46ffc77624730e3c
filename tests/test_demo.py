"""`quad2d-demo` end to end: four OS processes over DDS, a bag, a report."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")

from tests.ros_helpers import fresh_domain_id  # noqa: E402


def run_demo(tmp_path, *args, timeout=240):
    tmp_path.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "quad2d_mpc.cli.demo",
            "--domain-id",
            str(fresh_domain_id()),
            "--out",
            str(tmp_path / "run"),
            *args,
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=tmp_path,
    )


def test_short_demo_records_and_reports(tmp_path):
    done = run_demo(tmp_path, "--steps", "60", "--no-animation")
    assert done.returncode == 0, done.stdout + done.stderr
    run = tmp_path / "run"
    summary = json.loads((run / "report" / "summary.json").read_text())
    assert (run / "bag" / "metadata.yaml").is_file()
    # states 0..60 each once, one command per state: none lost to discovery at the start
    c = summary["completeness"]
    assert summary["complete"], c["problems"]
    assert summary["states"] == 61 and c["missing_state_steps"] == []
    # (realtime: a state the busy MPC skipped is no command; the machine is shared)
    # (a re-sent state 0 gets its command again: repeated_answers, counted as published)
    published = 61 - len(c["skipped_ticks"]) + c["repeated_answers"]
    assert c["commands_recorded"] == c["commands_published"] == published
    assert len(c["skipped_ticks"]) <= 6, c["skipped_ticks"]  # speed is not the subject here
    assert summary["thrust_bound_violations"] == 0
    assert "report" in done.stdout and "RMSE" in done.stdout
    assert "sim time" in done.stdout  # progress was shown
    assert re.search(r"\(x\d+\.\d\d real time\)", done.stdout)  # the simulator's factor


def test_lockstep_demo_is_reproducible(tmp_path):
    a = run_demo(tmp_path / "a", "--steps", "40", "--lockstep", "--no-animation")
    b = run_demo(tmp_path / "b", "--steps", "40", "--lockstep", "--no-animation")
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    sa = json.loads((tmp_path / "a" / "run" / "report" / "summary.json").read_text())
    sb = json.loads((tmp_path / "b" / "run" / "report" / "summary.json").read_text())
    assert sa["rmse_m"] == sb["rmse_m"] and sa["min_py_m"] == sb["min_py_m"]


def test_demo_names_the_process_that_died(tmp_path):
    done = run_demo(tmp_path, "--steps", "-5", "--no-animation", timeout=120)
    assert done.returncode == 1
    assert "simulator" in done.stderr and "died" in done.stderr


@pytest.mark.parametrize(
    ("broken", "named"),
    [
        # what a late reader gets of a volatile writer's history varies; the start is gone
        ("late-recorder", r"quad2d/(state: \d+ of 151 states|thrust: .*) missing"),
        ("kill-mpc", r"quad2d/thrust: the MPC answered none of steps \d+-150"),
    ],
)
def test_a_broken_run_fails_naming_what_is_missing(tmp_path, broken, named):
    # long enough that the recorder starts (or the MPC dies) a third of the way in
    done = run_demo(tmp_path, "--steps", "150", "--no-animation", "--break", broken)
    assert done.returncode == 1, done.stdout + done.stderr
    assert re.search(named, done.stderr), done.stderr


def test_mpc_params_reach_the_mpc_node_and_a_malformed_one_is_refused(tmp_path, capsys):
    from quad2d_mpc.cli.demo import build_parser, main, node_args

    args = build_parser().parse_args(["--mpc-param", "solver:=piqp", "--mpc-param", "horizon:=30"])
    mpc = node_args("mpc", args, tmp_path)
    assert mpc[-4:] == ["-p", "solver:=piqp", "-p", "horizon:=30"]
    assert "solver:=piqp" not in node_args("simulator", args, tmp_path)
    for bad, said in [("solver=piqp", "NAME:=VALUE"), ("solvr:=piqp", "no such parameter")]:
        with pytest.raises(SystemExit) as exited:
            main(["--mpc-param", bad])
        assert exited.value.code == 2 and said in capsys.readouterr().err
