"""Planar quadrotor model: parameters, vector field, Euler step and Jacobians.

State ``x = [px, vx, py, vy, theta, omega]`` in (m, m/s, m, m/s, rad, rad/s),
control ``u = [u1, u2]`` rotor thrusts in N.  Every function accepts a single
state of shape (6,) or a stack of shape (..., 6) and broadcasts over the
leading dimensions, so a whole horizon is evaluated in one call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.settings import check_settings, setting

# State layout, defined once for the whole project.
PX, VX, PY, VY, THETA, OMEGA = range(6)
STATE_DIM = 6
STATE_NAMES = ("px", "vx", "py", "vy", "theta", "omega")
STATE_UNITS = ("m", "m/s", "m", "m/s", "rad", "rad/s")
# Control layout.
U1, U2 = range(2)
CONTROL_DIM = 2
CONTROL_NAMES = ("u1", "u2")

GRAVITY = 9.81  # m/s², the course's value


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical and discretization parameters, validated on construction.

    Every field is a node parameter of the same name (:mod:`quad2d_sim.settings`).

    Attributes:
        mass: kg, > 0.
        inertia: moment of inertia about the body axis, kg m², > 0.
        arm_length: distance from the centre of mass to each rotor (the
            report's ``r``), m, > 0.
        gravity: m/s², >= 0.
        dt: Euler step, s, in [1e-4, 1].
        thrust_min: lower rotor thrust bound, N.
        thrust_max: upper rotor thrust bound, N, > thrust_min.
    """

    mass: float = setting(0.5, description="mass, kg", low=0.0, positive=True)
    inertia: float = setting(
        0.1, description="moment of inertia, kg m^2", low=0.0, positive=True
    )
    arm_length: float = setting(
        0.15, description="centre of mass to rotor, m", low=0.0, positive=True
    )
    gravity: float = setting(GRAVITY, description="gravity, m/s^2", low=0.0)
    dt: float = setting(
        0.04, description="time step, s (structural)", low=1e-4, high=1.0, read_only=True
    )
    thrust_min: float = setting(0.0, description="lower rotor thrust bound, N")
    thrust_max: float = setting(10.0, description="upper rotor thrust bound, N")

    def __post_init__(self) -> None:
        check_settings(self)
        if self.thrust_max <= self.thrust_min:
            raise InvalidParameterError(
                "thrust_max",
                f"must be > thrust_min ({self.thrust_min!r}), got {self.thrust_max!r}",
            )

    @property
    def hover_thrust(self) -> float:
        """Thrust per rotor that holds a level hover, N (``m g / 2``)."""
        return 0.5 * self.mass * self.gravity


def vector_field(x: np.ndarray, u: np.ndarray, params: QuadrotorParams) -> np.ndarray:
    """Continuous dynamics ``x' = f(x, u)``; shapes (..., 6), (..., 2) -> (..., 6)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    total = u[..., U1] + u[..., U2]
    theta = x[..., THETA]
    xdot = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (STATE_DIM,)))
    xdot[..., PX] = x[..., VX]
    xdot[..., VX] = -total * np.sin(theta) / params.mass
    xdot[..., PY] = x[..., VY]
    xdot[..., VY] = total * np.cos(theta) / params.mass - params.gravity
    xdot[..., THETA] = x[..., OMEGA]
    xdot[..., OMEGA] = params.arm_length * (u[..., U1] - u[..., U2]) / params.inertia
    return xdot


def euler_step(x: np.ndarray, u: np.ndarray, params: QuadrotorParams) -> np.ndarray:
    """One explicit Euler step ``x + dt f(x, u)``; broadcasts like :func:`vector_field`."""
    return np.asarray(x, dtype=float) + params.dt * vector_field(x, u, params)


def continuous_jacobians(
    x: np.ndarray, u: np.ndarray, params: QuadrotorParams
) -> tuple[np.ndarray, np.ndarray]:
    """Analytic ``df/dx`` (..., 6, 6) and ``df/du`` (..., 6, 2)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    total = u[..., U1] + u[..., U2]
    sin_t = np.sin(x[..., THETA])
    cos_t = np.cos(x[..., THETA])
    a = np.zeros(lead + (STATE_DIM, STATE_DIM))
    b = np.zeros(lead + (STATE_DIM, CONTROL_DIM))
    a[..., PX, VX] = 1.0
    a[..., VX, THETA] = -total * cos_t / params.mass
    a[..., PY, VY] = 1.0
    a[..., VY, THETA] = -total * sin_t / params.mass
    a[..., THETA, OMEGA] = 1.0
    b[..., VX, U1] = b[..., VX, U2] = -sin_t / params.mass
    b[..., VY, U1] = b[..., VY, U2] = cos_t / params.mass
    b[..., OMEGA, U1] = params.arm_length / params.inertia
    b[..., OMEGA, U2] = -params.arm_length / params.inertia
    return a, b


def discrete_jacobians(
    x: np.ndarray, u: np.ndarray, params: QuadrotorParams
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`euler_step`: ``I + dt df/dx`` and ``dt df/du``."""
    a, b = continuous_jacobians(x, u, params)
    return np.eye(STATE_DIM) + params.dt * a, params.dt * b


def hover_state(px: float = 0.0, py: float = 0.0, theta: float = 0.0) -> np.ndarray:
    """A state at rest at (px, py) with angle ``theta`` (rad; default level), shape (6,)."""
    x = np.zeros(STATE_DIM)
    x[PX], x[PY], x[THETA] = px, py, theta
    return x
