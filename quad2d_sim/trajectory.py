"""A sampled trajectory of the planar quadrotor and the thrusts that fly it.

:class:`Trajectory` is what a trajectory input carries (``quad2d/trajectory``
messages, :mod:`quad2d_msgs_util.trajectory`): times, poses, velocities and,
optionally, accelerations.  :func:`feed_forward_thrusts` inverts the model of
:mod:`quad2d_sim.model` for the thrusts that give an acceleration.  No rclpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quad2d_sim.errors import InvalidInputError
from quad2d_sim.model import CONTROL_DIM, QuadrotorParams

POSE_DIM = 3  # [px, py, theta]: m, m, rad
POSE_NAMES = ("px", "py", "theta")
VELOCITY_NAMES = ("vx", "vy", "omega")
ACCELERATION_NAMES = ("ax", "ay", "alpha")

__all__ = ["POSE_DIM", "Trajectory", "feed_forward_thrusts"]


def _points(value, what: str, names: tuple[str, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{what}: not convertible to a float array ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != POSE_DIM:
        raise InvalidInputError(f"{what}: expected shape (T, {POSE_DIM}), got {arr.shape}")
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        i, j = bad[0]
        raise InvalidInputError(
            f"{what}: non-finite {names[j]} = {arr[i, j]!r} at point {i}"
            + (f" ({len(bad)} non-finite values in all)" if len(bad) > 1 else "")
        )
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True)
class Trajectory:
    """Points of a trajectory in the flight plane (the README's frame: x right, y up).

    Attributes:
        times: (T,) s from the trajectory's start, >= 0 and strictly increasing, T >= 2.
        poses: (T, 3) ``[px, py, theta]`` (m, m, rad); theta unwrapped along the
            trajectory (successive points differ by at most pi).
        velocities: (T, 3) ``[vx, vy, omega]`` (m/s, m/s, rad/s).
        accelerations: (T, 3) ``[ax, ay, alpha]`` (m/s², m/s², rad/s²) or None.

    Raises:
        InvalidInputError: a non-finite value, fewer than two points, times not
            increasing, theta jumping by more than pi, or sizes that disagree
            (the message names the reason).
    """

    times: np.ndarray
    poses: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray | None = None

    def __post_init__(self) -> None:
        try:
            times = np.array(self.times, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"times: not convertible to a float array ({exc})") from None
        poses = _points(self.poses, "poses", POSE_NAMES)
        velocities = _points(self.velocities, "velocities", VELOCITY_NAMES)
        accelerations = None
        if self.accelerations is not None:
            accelerations = _points(self.accelerations, "accelerations", ACCELERATION_NAMES)
        n = times.size
        sizes = {"times": n, "poses": poses.shape[0], "velocities": velocities.shape[0]}
        if accelerations is not None:
            sizes["accelerations"] = accelerations.shape[0]
        if len(set(sizes.values())) != 1:
            raise InvalidInputError(
                "size mismatch: " + ", ".join(f"{k} {v}" for k, v in sizes.items())
            )
        if n < 2:
            raise InvalidInputError(f"fewer than two points ({n})")
        bad = np.flatnonzero(~np.isfinite(times))
        if bad.size:
            raise InvalidInputError(f"times: non-finite {times[bad[0]]!r} at point {bad[0]}")
        if times[0] < 0.0:
            raise InvalidInputError(f"times: the first point is at {times[0]!r} s (< 0)")
        steps = np.diff(times)
        bad = np.flatnonzero(steps <= 0.0)
        if bad.size:
            i = bad[0] + 1
            raise InvalidInputError(
                f"times not increasing: point {i} at {times[i]!r} s after {times[i - 1]!r} s"
            )
        jumps = np.abs(np.diff(poses[:, 2]))
        bad = np.flatnonzero(jumps > math.pi)
        if bad.size:
            i = bad[0] + 1
            raise InvalidInputError(
                f"theta jumps by {jumps[i - 1]:.3f} rad (more than pi) from point {i - 1} to {i}"
            )
        times.flags.writeable = False
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "velocities", velocities)
        object.__setattr__(self, "accelerations", accelerations)

    def __len__(self) -> int:
        return self.times.size

    @property
    def duration(self) -> float:
        """Time of the last point, s."""
        return float(self.times[-1])


def feed_forward_thrusts(
    theta: np.ndarray, acceleration: np.ndarray, params: QuadrotorParams
) -> np.ndarray:
    """Thrusts [u1, u2] (N), shape (n, 2), that give ``acceleration`` (n, 3) at ``theta`` (n,).

    The model's inverse: the total thrust is m (a + g) along the body axis
    (-sin theta, cos theta) -- exact when a + g is parallel to it, as on any
    trajectory the model can fly -- and u1 - u2 = I alpha / r.  Not clipped
    into the thrust bounds.
    """
    theta = np.asarray(theta, dtype=float).reshape(-1)
    a = np.asarray(acceleration, dtype=float).reshape(-1, POSE_DIM)
    total = params.mass * (-a[:, 0] * np.sin(theta) + (a[:, 1] + params.gravity) * np.cos(theta))
    difference = params.inertia * a[:, 2] / params.arm_length
    u = np.empty((theta.size, CONTROL_DIM))
    u[:, 0] = 0.5 * (total + difference)
    u[:, 1] = 0.5 * (total - difference)
    return u
