"""What a horizon problem is asked to do: the cost weights and the altitude constraint.

Validated on construction (an invalid weight raises InvalidParameterError
naming the field), so a problem built from them is always well posed.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import CONTROL_DIM, STATE_DIM
from quad2d_sim.settings import check_settings, setting

# The report's tuned weight set (design §2) and its initial identity set.
TUNED_STATE_WEIGHTS = (31.25, 0.03125, 31.25, 0.03125, 3.125, 0.03125)
TUNED_CONTROL_WEIGHTS = (0.75, 0.75)


def _check_diagonal(name: str, values, size: int) -> tuple[float, ...]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.size != size:
        raise InvalidParameterError(name, f"expected {size} entries, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise InvalidParameterError(name, f"entries must be finite, got {arr.tolist()}")
    if np.any(arr < 0.0):
        raise InvalidParameterError(name, f"entries must be >= 0, got {arr.tolist()}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class CostWeights:
    """Diagonals of Q (6), R (2) and the terminal weight Q_N (6); all >= 0."""

    state: tuple[float, ...] = setting(
        TUNED_STATE_WEIGHTS, description="diagonal of Q", param="state_weights", low=0.0,
        high=1e6,
    )  # fmt: skip
    control: tuple[float, ...] = setting(
        TUNED_CONTROL_WEIGHTS, description="diagonal of R", param="control_weights", low=0.0,
        high=1e6,
    )  # fmt: skip
    terminal: tuple[float, ...] = setting(
        TUNED_STATE_WEIGHTS, description="diagonal of the terminal weight (default Q; the "
        "report had none)", param="terminal_weights", low=0.0, high=1e6,
    )  # fmt: skip

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", _check_diagonal("state_weights", self.state, STATE_DIM))
        object.__setattr__(
            self, "control", _check_diagonal("control_weights", self.control, CONTROL_DIM)
        )
        object.__setattr__(
            self, "terminal", _check_diagonal("terminal_weights", self.terminal, STATE_DIM)
        )

    @classmethod
    def named(cls, name: str) -> CostWeights:
        """``tuned`` (the report's tuned Q, R; Q_N = Q) or ``identity`` (Q = I6, R = I2)."""
        if name == "tuned":
            return cls()
        if name == "identity":
            return cls((1.0,) * STATE_DIM, (1.0,) * CONTROL_DIM, (1.0,) * STATE_DIM)
        raise InvalidParameterError("weights", f"{name!r} is not one of tuned, identity")


class AltitudeMode(StrEnum):
    """How ``py >= py_min`` enters the horizon problem."""

    HARD = "hard"  # py_k >= py_min as a bound (offline planner)
    SOFT = "soft"  # exact L1 + quadratic penalty on a slack (MPC, design §4)
    OFF = "off"


@dataclass(frozen=True)
class AltitudeConstraint:
    """``py >= py_min`` (m) and, when soft, its penalty weights.

    ``l1_penalty`` (cost per m of violation per step) must exceed the
    constraint's multiplier for the penalty to be exact (docs/ground.md
    measures the multipliers); ``l2_penalty`` adds curvature so the QP stays
    strictly convex in the slacks.
    """

    mode: AltitudeMode = setting(
        AltitudeMode.HARD, description="py >= py_min: soft (exact penalty), hard or off",
        param="altitude_constraint", choices=AltitudeMode,
    )  # fmt: skip
    py_min: float = setting(
        0.0, description="lowest allowed altitude of the plan, m (0: the ground)", low=-100.0,
        high=100.0,
    )  # fmt: skip
    l1_penalty: float = setting(
        1e4, description="exact (L1) penalty per m below py_min per step",
        param="altitude_l1_penalty", low=0.0, high=1e7,
    )  # fmt: skip
    l2_penalty: float = setting(
        30.0, description="quadratic penalty on the altitude slack", param="altitude_l2_penalty",
        low=0.0, high=1e7,
    )  # fmt: skip

    def __post_init__(self) -> None:
        check_settings(self)


# The report's soft altitude penalty (docs/ground.md: w1 = 300 is below the
# multipliers the closed loop meets, so it is not exact there).
PLAIN_ALTITUDE = AltitudeConstraint(mode=AltitudeMode.SOFT, l1_penalty=300.0, l2_penalty=30.0)
