import json

import numpy as np
import pytest

from quad2d_mpc.cli.plan import main


def test_quad2d_plan_writes_every_output(tmp_path, capsys):
    out = tmp_path / "plan"
    assert main(["--out", str(out), "-N", "100"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "status",
        "iterations",
        "cost",
        "violation",
        "stationarity",
        "wall_time_s",
        "parameters",
    ):
        assert key in summary
    assert summary["status"] == "converged"
    assert summary["parameters"]["horizon"] == 100
    assert summary["parameters"]["solver"] == "active-set"  # the default: the fastest plan
    assert summary["parameters"]["sqp"]["indefinite"] == "shift"
    assert summary["cost"] == pytest.approx(2117.97, abs=0.01)  # the loop, not the stop
    data = np.load(out / "trajectory.npz")
    assert data["t"].shape == (101,) and data["x"].shape == (101, 6)
    assert data["u"].shape == (100, 2) and data["x_ref"].shape == (101, 6)
    csv = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True)
    np.testing.assert_allclose(csv["px"], data["x"][:, 0])
    np.testing.assert_allclose(csv["u2"][:-1], data["u"][:, 1])
    assert summary["cost"] == pytest.approx(float(summary["cost"]))
    names = [
        "state_px",
        "state_vx",
        "state_py",
        "state_vy",
        "state_theta",
        "state_omega",
        "controls",
        "convergence",
        "path",
    ]
    for name in names:
        assert (out / f"{name}.png").stat().st_size > 1000
    assert (out / "animation.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    printed = capsys.readouterr().out
    assert "converged" in printed and str(out) in printed


def test_quad2d_plan_reports_bad_options(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "-N", "1"]) == 2
    assert "horizon" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--weights", "heavy"])
    with pytest.raises(SystemExit):
        main(["--indefinite", "mirror"])


def test_every_plan_setting_is_an_option_and_reaches_the_config():
    from quad2d_mpc.cli.plan import build_parser
    from quad2d_mpc.planner import (
        PLAN_FIELDS_NOT_OPTIONS,
        PlanConfig,
        plan_config_from,
        plan_settings,
        plan_specs,
    )
    from quad2d_sim.settings import given_settings, leaf_settings

    parser = build_parser()
    options = {a.dest for a in parser._actions}
    leaves = [path for path, _, _ in leaf_settings(PlanConfig())]
    assert len(plan_specs()) == len(leaves) - len(PLAN_FIELDS_NOT_OPTIONS)
    assert {s.name for s in plan_specs()} <= options
    args = parser.parse_args(
        ["--solver", "active-set", "--mass", "0.6", "--no-second-order-correction", "-N", "40"]
    )
    config = plan_config_from(given_settings(args, plan_specs()))
    assert config.params.mass == 0.6 and config.horizon == 40
    assert config.sqp.second_order_correction is False
    # what is not given is the planner's choice for that solver
    assert config.sqp.indefinite == plan_settings("active-set").indefinite == "shift"
    assert plan_config_from({}) == PlanConfig()
