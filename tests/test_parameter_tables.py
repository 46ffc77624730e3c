"""docs/parameters.md is the tables the node specs give today (derived, never hand-edited)."""

from __future__ import annotations

import pytest

pytest.importorskip("rclpy")  # the disturbance node's specs live in its node module

from tools.parameter_tables import PAGE, render  # noqa: E402


def test_the_parameter_page_is_the_generated_one():
    assert PAGE.read_text() == render(), "run: python tools/parameter_tables.py"


def test_every_mpc_parameter_is_on_the_page():
    from quad2d_mpc.node_settings import mpc_param_specs

    text = PAGE.read_text()
    for spec in mpc_param_specs():
        assert f"| `{spec.name}` |" in text


def test_every_node_parameter_is_a_settings_field_with_its_default():
    """The simulator's, the disturbance node's and the planner's parameters are their
    settings dataclasses' fields (one source), as the MPC's are (tests/test_mpc.py)."""
    from quad2d_mpc.planner import PlannerNodeSettings, planner_param_specs
    from quad2d_sim.ground import GroundConfig
    from quad2d_sim.model import QuadrotorParams
    from quad2d_sim.ros.disturbance_node import disturbance_param_specs
    from quad2d_sim.settings import leaf_settings, param_name
    from quad2d_sim.simulation import DisturbanceSettings
    from quad2d_sim.simulator_params import SimulatorSettings, simulator_param_specs

    nodes = {
        "simulator": (
            simulator_param_specs(),
            (QuadrotorParams(), SimulatorSettings(), GroundConfig()),
        ),
        "disturbance": (disturbance_param_specs()[1:], (DisturbanceSettings(),)),
        "planner": (planner_param_specs(), (QuadrotorParams(), PlannerNodeSettings())),
    }
    for node, (specs, sources) in nodes.items():
        by_name = {s.name: s for s in specs}
        assert len(by_name) == len(specs), node
        for source in sources:
            for path, field, value in leaf_settings(source):
                spec = by_name.pop(param_name(path, field))
                expected = [float(v) for v in value] if isinstance(value, tuple) else value
                assert spec.default == expected, (node, path)
        assert not by_name, (node, sorted(by_name))
