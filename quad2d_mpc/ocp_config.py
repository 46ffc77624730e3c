"""What a horizon problem is asked to do: the cost weights and the altitude constraint.

Validated on construction (an invalid weight raises InvalidParameterError
naming the field), so a problem built from them is always well posed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import CONTROL_DIM, STATE_DIM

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

    state: tuple[float, ...] = TUNED_STATE_WEIGHTS
    control: tuple[float, ...] = TUNED_CONTROL_WEIGHTS
    terminal: tuple[float, ...] = TUNED_STATE_WEIGHTS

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


class AltitudeMode(str, Enum):
    HARD = "hard"  # py_k >= py_min as a bound (offline planner)
    SOFT = "soft"  # exact L1 + quadratic penalty on a slack (MPC, design §4)
    OFF = "off"


@dataclass(frozen=True)
class AltitudeConstraint:
    """``py >= py_min`` (m) and, when soft, its penalty weights.

    ``l1_penalty`` (cost per m of violation per step) must exceed the
    constraint's multiplier for the penalty to be exact; ``l2_penalty`` adds
    curvature so the QP stays strictly convex in the slacks.
    """

    mode: AltitudeMode = AltitudeMode.HARD
    py_min: float = 0.0
    # w1: docs/ground.md measures the multipliers it must exceed; the report's
    # 300 / 30 is PLAIN_ALTITUDE.
    l1_penalty: float = 1e4
    l2_penalty: float = 30.0

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "mode", AltitudeMode(self.mode))
        except ValueError:
            raise InvalidParameterError(
                "altitude_mode", f"{self.mode!r} is not one of hard, soft, off"
            ) from None
        for name in ("py_min", "l1_penalty", "l2_penalty"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InvalidParameterError(name, f"must be a finite number, got {value!r}")
        if self.l1_penalty < 0.0 or self.l2_penalty < 0.0:
            raise InvalidParameterError("l1_penalty", "penalty weights must be >= 0")


# The report's soft altitude constraint as the MPC had it before issue 13
# (docs/ground.md measures that w1 = 300 is below the multipliers it meets).
PLAIN_ALTITUDE = AltitudeConstraint(mode=AltitudeMode.SOFT, l1_penalty=300.0, l2_penalty=30.0)
