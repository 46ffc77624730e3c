"""A ground under the quadrotor: contact, friction, touchdowns and crashes (pure, no rclpy).

Contact model (applied by :class:`quad2d_sim.simulation.SimulatorCore` after
each Euler step, only when :attr:`GroundConfig.enabled`):

* The step *touches* the ground when it ends below ``ground_height``, or on
  it with a downward velocity.  Then the state is put on the ground:
  ``py = ground_height`` and ``vy = max(vy, 0)`` (inelastic in y, no bounce).
* The ground's normal impulse per unit mass is ``dvy = max(-vy, 0)`` (the
  downward velocity it removed).  Coulomb friction with coefficient
  ``friction`` takes at most ``friction * dvy`` off ``|vx|`` and, acting at
  the rotor arm's end, at most ``friction * dvy * m r / I`` off ``|omega|``;
  it stops a slide or a spin but never reverses it.  While the thrust cannot
  lift the body, every step touches again and removes the gravity's share of
  ``vy``: the body *rests*, and friction then is ``friction * (m g - T cos
  theta) * dt`` per step as for a body pressed on the ground.
* px, theta and the step's other entries follow the Euler step unchanged.

A *touchdown* is a touching step after one that did not touch (airborne ->
ground); a state that starts on the ground counts as touching already.  Its
speed is the downward velocity at the instant the step's straight-line
position crosses the ground (``vy`` interpolated linearly along the step).
A touchdown faster than ``crash_speed``, or any touching step while
``|theta|`` (wrapped to (-pi, pi]) exceeds ``crash_tilt``, is a *crash*,
counted once per stay on the ground.  After a crash the core either stops
(``after_crash="stop"``: :class:`CrashedError` on every later step or push)
or goes on (``"continue"``).

The defaults and the measurements behind ``crash_speed`` and ``crash_tilt``
are in docs/ground.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from quad2d_sim.errors import Quad2dError
from quad2d_sim.model import OMEGA, PY, THETA, VX, VY, QuadrotorParams
from quad2d_sim.settings import check_settings, setting


class AfterCrash(StrEnum):
    """What the simulator does after a crash."""

    STOP = "stop"  # no more steps or pushes (like finished)
    CONTINUE = "continue"


AFTER_CRASH = tuple(m.value for m in AfterCrash)


class CrashedError(Quad2dError, RuntimeError):
    """The simulator crashed and ``after_crash`` is ``stop``: it takes no more steps or pushes."""


def wrap_angle(theta: float) -> float:
    """theta wrapped to (-pi, pi]."""
    wrapped = math.remainder(theta, math.tau)
    return math.pi if wrapped == -math.pi else wrapped


@dataclass(frozen=True)
class GroundConfig:
    """The ground model's settings, validated on construction.

    Attributes:
        enabled: a ground at all; off by default (design §4's closed loop goes
            below 0 and reports how far; the plain Euler model is the reference).
        ground_height: m, the level the body cannot go below.
        crash_speed: m/s, > 0: a touchdown faster than this is a crash.
        crash_tilt: rad, in (0, pi]: touching the ground tilted past it is a crash.
        friction: Coulomb coefficient, >= 0, of the contact on vx and omega.
        after_crash: ``stop`` (no more steps) or ``continue``.
    """

    enabled: bool = setting(
        False, description="a ground at ground_height: no penetration, touchdowns, crashes",
        param="ground_enabled", read_only=True,
    )  # fmt: skip
    ground_height: float = setting(
        0.0, description="ground level, m", low=-1e6, high=1e6, read_only=True
    )
    crash_speed: float = setting(
        2.5, description="a touchdown faster than this crashes, m/s (docs/ground.md)",
        low=0.0, high=1e3, positive=True,
    )  # fmt: skip
    crash_tilt: float = setting(
        math.pi / 2, description="on the ground tilted past this (|theta| wrapped to "
        "(-pi, pi]) crashes, rad (default: on its side, a rotor hits first)",
        low=0.0, high=math.pi, positive=True,
    )  # fmt: skip
    friction: float = setting(
        0.5, description="Coulomb friction of the contact on vx, omega", param="ground_friction",
        low=0.0, high=1e3,
    )  # fmt: skip
    after_crash: AfterCrash = setting(
        AfterCrash.STOP, description="stop (stepping stops, like finished) or continue",
        choices=AfterCrash, read_only=True,
    )  # fmt: skip

    def __post_init__(self) -> None:
        check_settings(self)


@dataclass(frozen=True)
class Contact:
    """What the ground did to one step.

    Attributes:
        touchdown: airborne before this step, on the ground after it.
        speed: downward speed at the crossing, m/s (touchdowns; else 0).
        tilt: |theta| wrapped to (-pi, pi] at the end of the step, rad.
        crash_reason: why this step is a crash, or None.
    """

    touchdown: bool
    speed: float
    tilt: float
    crash_reason: str | None


def touches(state: np.ndarray, ground: GroundConfig) -> bool:
    """The state is on (or in) the ground: below it, or on it moving down."""
    return bool(
        state[PY] < ground.ground_height or (state[PY] == ground.ground_height and state[VY] < 0.0)
    )


def crossing_speed(before: np.ndarray, after: np.ndarray, ground_height: float) -> float:
    """Downward speed where the Euler step's straight-line py crosses ``ground_height``, m/s."""
    drop = before[PY] - after[PY]
    fraction = (before[PY] - ground_height) / drop if drop > 0.0 else 0.0
    fraction = min(max(fraction, 0.0), 1.0)
    vy = before[VY] + fraction * (after[VY] - before[VY])
    return max(-float(vy), 0.0)


def resolve_contact(
    before: np.ndarray,
    after: np.ndarray,
    ground: GroundConfig,
    params: QuadrotorParams,
    was_touching: bool,
    crashed_this_stay: bool,
) -> tuple[np.ndarray, Contact | None]:
    """The Euler step ``before -> after`` with the ground applied; None when it did not touch.

    ``was_touching``: the previous step touched (or the run started on the
    ground); ``crashed_this_stay``: a crash was already counted since the last
    lift-off (a crash counts once per stay on the ground).
    """
    if not touches(after, ground):
        return after, None
    x = after.copy()
    normal = max(-float(x[VY]), 0.0)  # the normal impulse per unit mass
    x[PY] = ground.ground_height
    x[VY] = max(float(x[VY]), 0.0)
    slide = ground.friction * normal
    spin = slide * params.mass * params.arm_length / params.inertia
    x[VX] = math.copysign(max(abs(float(x[VX])) - slide, 0.0), x[VX])
    x[OMEGA] = math.copysign(max(abs(float(x[OMEGA])) - spin, 0.0), x[OMEGA])
    touchdown = not was_touching
    speed = crossing_speed(before, after, ground.ground_height) if touchdown else 0.0
    tilt = abs(wrap_angle(float(x[THETA])))
    reason = None
    if not crashed_this_stay:
        if touchdown and speed > ground.crash_speed:
            reason = f"touchdown at {speed:.3f} m/s > crash_speed {ground.crash_speed:g} m/s"
        elif tilt > ground.crash_tilt:
            reason = f"on the ground tilted {tilt:.3f} rad > crash_tilt {ground.crash_tilt:g} rad"
    return x, Contact(touchdown, speed, tilt, reason)
