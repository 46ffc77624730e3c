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
