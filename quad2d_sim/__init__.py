"""Planar quadrotor model and simulator core (no ROS imports outside the ``ros`` package).

The public API::

    from quad2d_sim import QuadrotorParams, SimulatorCore, disturbance_schedule

- the model: :class:`QuadrotorParams` (every field a node parameter),
  :func:`euler_step`, :func:`vector_field`, :func:`discrete_jacobians`,
  :func:`hover_state` and the state layout (``PX, VX, PY, VY, THETA, OMEGA``,
  ``STATE_NAMES``, ``STATE_UNITS``, ``CONTROL_NAMES``);
- the simulation: :class:`SimulatorCore`, :func:`disturbance_schedule`,
  :class:`PushSequence`, :class:`SimulatorCounters`;
- the ground: :class:`GroundConfig`, :class:`CrashedError`;
- the errors: :class:`Quad2dError` (the root of every error quad2d raises on
  purpose), :class:`InvalidParameterError`, :class:`InvalidInputError`.
"""

from quad2d_sim.errors import InvalidInputError, InvalidParameterError, Quad2dError
from quad2d_sim.ground import CrashedError, GroundConfig
from quad2d_sim.model import (
    CONTROL_DIM,
    CONTROL_NAMES,
    OMEGA,
    PX,
    PY,
    STATE_DIM,
    STATE_NAMES,
    STATE_UNITS,
    THETA,
    VX,
    VY,
    QuadrotorParams,
    discrete_jacobians,
    euler_step,
    hover_state,
    vector_field,
)
from quad2d_sim.simulation import (
    PushSequence,
    SimulatorCore,
    SimulatorCounters,
    disturbance_schedule,
)

__all__ = [
    "CONTROL_DIM",
    "CONTROL_NAMES",
    "OMEGA",
    "PX",
    "PY",
    "STATE_DIM",
    "STATE_NAMES",
    "STATE_UNITS",
    "THETA",
    "VX",
    "VY",
    "CrashedError",
    "GroundConfig",
    "InvalidInputError",
    "InvalidParameterError",
    "PushSequence",
    "Quad2dError",
    "QuadrotorParams",
    "SimulatorCore",
    "SimulatorCounters",
    "disturbance_schedule",
    "discrete_jacobians",
    "euler_step",
    "hover_state",
    "vector_field",
]
