"""What the MPC tracks: the looping reference of design §3 and the other references.

One loop lasts ``N_WAVE = 100`` steps.  Positions follow five plateaus; the
desired angle grows linearly, ``theta_des = 2 pi k / N_WAVE``, so one loop is
one full flip.  Desired velocities and angular rate are zero.

A :class:`Reference` gives the desired states of steps ``start .. start + count - 1``
and the thrusts to feed forward there (or None: zero, the report's cost):
:class:`LoopReference` (the default), :class:`FileReference` (a ``quad2d-plan``
result), :class:`HoverReference`, :class:`TrajectoryReference` (a sampled
:class:`~quad2d_sim.trajectory.Trajectory`) and :class:`ScheduledReference`
(references taking over from given steps).  Step k is at time ``k dt``.
"""

from __future__ import annotations

import math
import zipfile
from collections.abc import Callable
from enum import StrEnum

import numpy as np

from quad2d_sim.errors import InvalidInputError, InvalidParameterError
from quad2d_sim.model import (
    CONTROL_DIM,
    OMEGA,
    PX,
    PY,
    STATE_DIM,
    THETA,
    VX,
    VY,
    QuadrotorParams,
    hover_state,
)
from quad2d_sim.trajectory import Trajectory, feed_forward_thrusts

N_WAVE = 100

# (first step of the plateau within a loop, px, py); each lasts until the next.
# The report wrote the last segment as 80 < k < 100; design §3 fixes it to 80 <= k.
LOOP_CORNERS = (
    (0, 0.0, 0.0),
    (20, 1.0, 3.0),
    (40, 0.0, 3.0),
    (60, -1.0, 3.0),
    (80, 0.0, 0.0),
)


class ReferenceMode(StrEnum):
    """What the reference does after the first loop."""

    REPEAT = "repeat"  # positions repeat every N_WAVE steps, theta keeps growing
    HOLD = "hold"  # stays at the end of the first loop: (0, 0), theta = 2 pi


def parse_reference_mode(mode: str | ReferenceMode) -> ReferenceMode:
    try:
        return ReferenceMode(mode)
    except ValueError:
        choices = ", ".join(m.value for m in ReferenceMode)
        raise InvalidParameterError("reference_mode", f"{mode!r} is not one of {choices}") from None


def loop_reference(
    start: int, count: int, mode: str | ReferenceMode = ReferenceMode.REPEAT
) -> np.ndarray:
    """Desired states for steps ``start .. start + count - 1``, shape (count, 6).

    Args:
        start: first step index (>= 0); step k is at time ``k dt``.
        count: number of steps.
        mode: ``repeat`` or ``hold`` (see :class:`ReferenceMode`).
    """
    mode = parse_reference_mode(mode)
    if start < 0 or count < 0:
        raise InvalidParameterError("start", f"start and count must be >= 0, got {start}, {count}")
    k = np.arange(start, start + count)
    if mode is ReferenceMode.HOLD:
        k = np.minimum(k, N_WAVE)
    phase = k % N_WAVE
    starts = np.array([c[0] for c in LOOP_CORNERS])
    segment = np.searchsorted(starts, phase, side="right") - 1
    ref = np.zeros((count, STATE_DIM))
    ref[:, PX] = np.array([c[1] for c in LOOP_CORNERS])[segment]
    ref[:, PY] = np.array([c[2] for c in LOOP_CORNERS])[segment]
    ref[:, THETA] = 2.0 * math.pi * k / N_WAVE
    return ref


class ReferenceSource(StrEnum):
    """Where the MPC node takes its reference from (its ``reference`` parameter)."""

    LOOP = "loop"  # the loop of design §3 (reference_mode after the first loop)
    FILE = "file"  # a quad2d-plan trajectory.npz (trajectory_file): states and thrusts
    HOVER = "hover"  # hold hover_point at rest
    TOPIC = "topic"  # hover where it is until a trajectory arrives on quad2d/trajectory


# A reference provider maps (first step, count) to desired states (count, 6).
ReferenceFn = Callable[[int, int], np.ndarray]


def _check_window(start: int, count: int) -> None:
    if start < 0 or count < 0:
        raise InvalidParameterError("start", f"start and count must be >= 0, got {start}, {count}")


class Reference:
    """Desired states and feed-forward thrusts by step; calling it gives the states.

    Subclasses implement :meth:`states` and, when they have thrusts to feed
    forward, :meth:`controls`.
    """

    def states(self, start: int, count: int) -> np.ndarray:
        """Desired states of steps ``start .. start + count - 1``, shape (count, 6)."""
        raise NotImplementedError

    def controls(self, start: int, count: int) -> np.ndarray | None:
        """Thrusts [u1, u2] (N) to feed forward at those steps, shape (count, 2), or None
        (the cost's control reference is zero)."""
        return None

    def __call__(self, start: int, count: int) -> np.ndarray:
        return self.states(start, count)


class FunctionReference(Reference):
    """A plain :data:`ReferenceFn` as a reference (no feed-forward)."""

    def __init__(self, fn: ReferenceFn):
        self.fn = fn

    def states(self, start: int, count: int) -> np.ndarray:
        return self.fn(start, count)


def as_reference(reference: Reference | ReferenceFn) -> Reference:
    """``reference`` as a :class:`Reference` (a plain function is wrapped)."""
    return reference if isinstance(reference, Reference) else FunctionReference(reference)


class LoopReference(Reference):
    """The loop of design §3 (:func:`loop_reference`); no feed-forward (the report's cost)."""

    def __init__(self, mode: str | ReferenceMode = ReferenceMode.REPEAT):
        self.mode = parse_reference_mode(mode)

    def states(self, start: int, count: int) -> np.ndarray:
        return loop_reference(start, count, self.mode)


def rest_thrusts(theta: np.ndarray, params: QuadrotorParams) -> np.ndarray:
    """Feed-forward thrusts (n, 2) of resting at angles ``theta`` (n,): zero acceleration."""
    theta = np.asarray(theta, dtype=float).reshape(-1)
    return feed_forward_thrusts(theta, np.zeros((theta.size, 3)), params)


class HoverReference(Reference):
    """Hold (px, py) at rest at angle ``theta`` (rad), hover thrusts fed forward."""

    def __init__(self, px: float, py: float, params: QuadrotorParams, theta: float = 0.0):
        values = np.array([px, py, theta], dtype=float)
        if not np.all(np.isfinite(values)):
            raise InvalidInputError(f"hover point must be finite, got {values.tolist()}")
        self.state = hover_state(*values)
        self.thrust = rest_thrusts(values[2:], params)[0]

    def states(self, start: int, count: int) -> np.ndarray:
        _check_window(start, count)
        return np.repeat(self.state[None, :], count, axis=0)

    def controls(self, start: int, count: int) -> np.ndarray:
        _check_window(start, count)
        return np.repeat(self.thrust[None, :], count, axis=0)


def step_nanoseconds(steps: np.ndarray, dt: float) -> np.ndarray:
    """Sim time of steps ``k`` in integer ns: ``round(k dt 1e9)``, the states' stamps."""
    return np.round(np.asarray(steps) * dt * 1e9).astype(np.int64)


class TrajectoryReference(Reference):
    """A sampled :class:`Trajectory` flown from sim time ``start_ns`` (integer ns) on.

    Step k (time ``k dt``) takes the trajectory at ``k dt - start_ns``,
    interpolated linearly between its points (angles unwrapped); before its
    first point the first point, after its last point the last pose at rest.
    The feed-forward thrusts are :func:`~quad2d_sim.trajectory.feed_forward_thrusts`
    of the accelerations (interpolated likewise) or, without them, of the slope
    of the interpolated velocities; at rest after the end, hover thrust.
    """

    def __init__(self, trajectory: Trajectory, params: QuadrotorParams, start_ns: int = 0):
        if not isinstance(trajectory, Trajectory):
            raise InvalidInputError(f"expected a Trajectory, got {type(trajectory).__name__}")
        self.trajectory = trajectory
        self.params = params
        self.start_ns = int(start_ns)
        self._point_ns = self.start_ns + np.round(trajectory.times * 1e9).astype(np.int64)
        t, p, v = trajectory.times, trajectory.poses, trajectory.velocities
        self._slopes = np.diff(v, axis=0) / np.diff(t)[:, None]  # (T-1, 3)
        self._end = hover_state(p[-1, 0], p[-1, 1], p[-1, 2])

    @property
    def first_step(self) -> int:
        """The first step at or after the trajectory's first point."""
        dt_ns = self.params.dt * 1e9
        k = max(int(math.ceil(self._point_ns[0] / dt_ns)) - 1, 0)
        while step_nanoseconds(k, self.params.dt) < self._point_ns[0]:
            k += 1
        return k

    @property
    def end_step(self) -> int:
        """The first step after the trajectory's last point (at rest from there on)."""
        dt_ns = self.params.dt * 1e9
        k = max(int(math.floor(self._point_ns[-1] / dt_ns)) - 1, 0)
        while step_nanoseconds(k, self.params.dt) <= self._point_ns[-1]:
            k += 1
        return k

    def _locate(self, start: int, count: int):
        """Per step: the segment index (T-1 after the end), fraction in it, before/after."""
        _check_window(start, count)
        ns = step_nanoseconds(np.arange(start, start + count), self.params.dt)
        pts = self._point_ns
        seg = np.clip(np.searchsorted(pts, ns, side="right") - 1, 0, pts.size - 2)
        frac = (ns - pts[seg]) / (pts[seg + 1] - pts[seg])
        before, after = ns < pts[0], ns > pts[-1]
        frac = np.where(before, 0.0, np.where(after, 1.0, frac))
        return seg, frac[:, None], before, after

    @staticmethod
    def _lerp(values: np.ndarray, seg: np.ndarray, frac: np.ndarray) -> np.ndarray:
        a, b = values[seg], values[seg + 1]
        # an exact point is its own value (no rounding of a + 0 (b - a))
        return np.where(frac == 0.0, a, np.where(frac == 1.0, b, a + frac * (b - a)))

    def states(self, start: int, count: int) -> np.ndarray:
        seg, frac, _, after = self._locate(start, count)
        pose = self._lerp(self.trajectory.poses, seg, frac)
        velocity = self._lerp(self.trajectory.velocities, seg, frac)
        x = np.empty((count, STATE_DIM))
        x[:, PX], x[:, PY], x[:, THETA] = pose[:, 0], pose[:, 1], pose[:, 2]
        x[:, VX], x[:, VY], x[:, OMEGA] = velocity[:, 0], velocity[:, 1], velocity[:, 2]
        x[after] = self._end
        return x

    def controls(self, start: int, count: int) -> np.ndarray:
        seg, frac, before, after = self._locate(start, count)
        theta = self._lerp(self.trajectory.poses, seg, frac)[:, 2]
        if self.trajectory.accelerations is not None:
            a = self._lerp(self.trajectory.accelerations, seg, frac)
        else:
            a = self._slopes[seg]
        a[after] = 0.0
        theta[after] = self._end[THETA]
        return feed_forward_thrusts(theta, a, self.params)


class ScheduledReference(Reference):
    """References taking over from given steps: step k follows the last one started by k.

    Args:
        initial: the reference from step 0 on.
    """

    def __init__(self, initial: Reference | ReferenceFn):
        self.pieces: list[tuple[int, Reference]] = [(0, as_reference(initial))]

    def replace_from(self, step: int, reference: Reference | ReferenceFn) -> None:
        """``reference`` from ``step`` (>= 0) on; whatever was scheduled there is dropped."""
        if step < 0:
            raise InvalidParameterError("step", f"must be >= 0, got {step}")
        kept = [(s, r) for s, r in self.pieces if s < step]
        self.pieces = [*kept, (int(step), as_reference(reference))]

    def drop_before(self, step: int) -> None:
        """Forget the references that ended before ``step`` (a stream of trajectories
        would grow the schedule forever); earlier steps then get the one active at ``step``."""
        starts = [s for s, _ in self.pieces]
        first = max(i for i, s in enumerate(starts) if s <= step) if starts[0] <= step else 0
        self.pieces = self.pieces[first:]

    @property
    def current(self) -> Reference:
        """The reference scheduled last."""
        return self.pieces[-1][1]

    def _windows(self, start: int, count: int):
        """(piece, its first step in the window, count) covering the window."""
        _check_window(start, count)
        end = start + count
        out = []
        for i, (s, ref) in enumerate(self.pieces):
            nxt = self.pieces[i + 1][0] if i + 1 < len(self.pieces) else end
            lo, hi = (start if i == 0 else max(s, start)), min(nxt, end)  # the first: from 0
            if lo < hi:
                out.append((ref, lo, hi - lo))
        return out

    def states(self, start: int, count: int) -> np.ndarray:
        parts = [ref.states(lo, n) for ref, lo, n in self._windows(start, count)]
        return np.concatenate(parts) if parts else np.zeros((0, STATE_DIM))

    def controls(self, start: int, count: int) -> np.ndarray | None:
        parts = [(ref.controls(lo, n), n) for ref, lo, n in self._windows(start, count)]
        if all(u is None for u, _ in parts):
            return None
        return np.concatenate([np.zeros((n, CONTROL_DIM)) if u is None else u for u, n in parts])


class FileReference(Reference):
    """A ``quad2d-plan`` result: its states ``x`` (T+1, 6) and thrusts ``u`` (T, 2) fed forward.

    Beyond the last state the reference holds it (``hold``: the thrusts of
    resting at its angle) or repeats the loop shape (``repeat``: positions and
    thrusts periodic, theta advanced by the total turn per period).
    """

    def __init__(
        self,
        states: np.ndarray,
        controls: np.ndarray | None,
        params: QuadrotorParams,
        mode: str | ReferenceMode = ReferenceMode.HOLD,
    ):
        self.x = np.asarray(states, dtype=float)
        self.u = None if controls is None else np.asarray(controls, dtype=float)
        self.mode = parse_reference_mode(mode)
        self.period = self.x.shape[0] - 1
        self._rest = rest_thrusts(self.x[-1:, THETA], params)[0]

    @classmethod
    def load(cls, path, params: QuadrotorParams, mode: str | ReferenceMode = "hold"):
        """From a ``trajectory.npz`` (``x``, and ``u`` when present)."""
        try:
            with np.load(path, allow_pickle=False) as npz:
                data = {name: npz[name] for name in npz.files}
        except (OSError, ValueError, zipfile.BadZipFile, AttributeError) as exc:
            raise InvalidParameterError("trajectory_file", f"{path}: not an npz: {exc}") from None
        if "x" not in data:
            raise InvalidParameterError("trajectory_file", f"{path} has no array 'x'")
        x = np.asarray(data["x"], dtype=float)
        if x.ndim != 2 or x.shape[1] != STATE_DIM or x.shape[0] < 2 or not np.all(np.isfinite(x)):
            raise InvalidParameterError("trajectory_file", f"{path}: 'x' must be finite (T, 6)")
        u = None
        if "u" in data:
            u = np.asarray(data["u"], dtype=float)
            if u.shape != (x.shape[0] - 1, CONTROL_DIM) or not np.all(np.isfinite(u)):
                raise InvalidParameterError(
                    "trajectory_file", f"{path}: 'u' must be finite ({x.shape[0] - 1}, 2)"
                )
        return cls(x, u, params, mode)

    def states(self, start: int, count: int) -> np.ndarray:
        _check_window(start, count)
        k = np.arange(start, start + count)
        if self.mode is ReferenceMode.HOLD:
            return self.x[np.minimum(k, self.period)]
        loops, phase = np.divmod(k, self.period)
        out = self.x[phase].copy()
        out[:, THETA] += loops * (self.x[-1, THETA] - self.x[0, THETA])
        return out

    def controls(self, start: int, count: int) -> np.ndarray | None:
        _check_window(start, count)
        if self.u is None:
            return None
        k = np.arange(start, start + count)
        if self.mode is ReferenceMode.REPEAT:
            return self.u[k % self.period]
        out = np.repeat(self._rest[None, :], count, axis=0)
        inside = k < self.period
        out[inside] = self.u[k[inside]]
        return out
