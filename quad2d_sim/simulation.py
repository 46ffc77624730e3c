"""The simulator's pure core: integration, rotor saturation, disturbances.

No middleware: the simulator node and the offline closed loop both use it,
which is what makes a lockstep ROS run equal to the offline run.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from quad2d_sim.errors import InvalidInputError, InvalidParameterError
from quad2d_sim.ground import CrashedError, GroundConfig, resolve_contact
from quad2d_sim.model import CONTROL_DIM, OMEGA, PY, STATE_DIM, VX, VY, QuadrotorParams, euler_step
from quad2d_sim.settings import check_settings, setting

# Disturbances act on these state entries (velocities and angular rate).
DISTURBED_STATES = (VX, VY, OMEGA)


def step_of_stamp(stamp_ns: int, dt: float) -> int:
    """Step index k of a sim-time stamp (integer ns) taken at ``k * dt`` seconds."""
    return int(round(stamp_ns / (dt * 1e9)))


def validate_command(u) -> np.ndarray:
    """A thrust command as a (2,) float array; raises InvalidInputError if malformed."""
    try:
        arr = np.asarray(u, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"thrust command is not numeric: {exc}") from None
    if arr.shape != (CONTROL_DIM,):
        raise InvalidInputError(f"thrust command needs {CONTROL_DIM} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"thrust command has non-finite values: {arr.tolist()}")
    return arr


def validate_disturbance(dv, max_push: float = np.inf) -> np.ndarray:
    """A velocity increment (dvx, dvy, domega) as (3,); refuses non-finite or > max_push."""
    try:
        arr = np.asarray(dv, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"disturbance is not numeric: {exc}") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"disturbance must be 3 finite numbers, got {arr.tolist()}")
    if np.max(np.abs(arr)) > max_push:
        raise InvalidInputError(f"disturbance {arr.tolist()} exceeds max_push {max_push}")
    return arr


@dataclass
class SimulatorCounters:
    """What the simulator core counted: steps taken, commands clamped into the thrust
    bounds or rejected, pushes applied or rejected, touchdowns and crashes."""

    steps: int = 0
    clamped_commands: int = 0
    rejected_commands: int = 0
    disturbances_applied: int = 0
    rejected_disturbances: int = 0
    touchdowns: int = 0
    crashes: int = 0


@dataclass
class GroundState:
    """Where the body stands with respect to the ground (all zero/None with it off).

    Attributes:
        touching: the last step touched the ground (or the run started on it).
        crashed: a crash happened in this run.
        crash_step: step index of the state that crashed first (-1: none).
        crash_reason: why it crashed first ("" if not).
        last_crash_reason: why it crashed last ("" if not).
        last_touchdown_speed: m/s, of the last touchdown (0 before any).
        max_touchdown_speed: m/s, of all touchdowns (0 before any).
    """

    touching: bool = False
    crashed: bool = False
    crash_step: int = -1
    crash_reason: str = ""
    last_crash_reason: str = ""
    last_touchdown_speed: float = 0.0
    max_touchdown_speed: float = 0.0
    crashed_this_stay: bool = False  # a crash counts once per stay on the ground


@dataclass
class SimulatorCore:
    """The integrated quadrotor.

    Attributes:
        params: model parameters (dt, thrust bounds).
        state: current state (6,), theta unwrapped.
        step_index: k, the state's time is ``k * dt``.
        ground: the ground model (:mod:`quad2d_sim.ground`), off by default:
            then every step is the plain Euler step, bit for bit.
        ground_state: contact and crash bookkeeping.
    """

    params: QuadrotorParams
    state: np.ndarray = field(default_factory=lambda: np.zeros(STATE_DIM))
    step_index: int = 0
    counters: SimulatorCounters = field(default_factory=SimulatorCounters)
    ground: GroundConfig = field(default_factory=GroundConfig)
    ground_state: GroundState = field(default_factory=GroundState)

    def __post_init__(self) -> None:
        self.state = np.asarray(self.state, dtype=float).reshape(-1).copy()
        if self.state.shape != (STATE_DIM,) or not np.all(np.isfinite(self.state)):
            raise InvalidParameterError("initial_state", "must be 6 finite numbers")
        if self.ground.enabled:
            if self.state[PY] < self.ground.ground_height:
                raise InvalidParameterError(
                    "initial_state",
                    f"py {self.state[PY]!r} is below ground_height {self.ground.ground_height!r}",
                )
            # Starting on the ground is a stay on it, not a touchdown.
            self.ground_state.touching = bool(self.state[PY] == self.ground.ground_height)

    @property
    def stopped(self) -> bool:
        """Crashed with ``after_crash="stop"``: no more steps or pushes."""
        return self.ground_state.crashed and self.ground.after_crash == "stop"

    def _refuse_if_stopped(self, what: str) -> None:
        if self.stopped:
            g = self.ground_state
            raise CrashedError(
                f"{what} refused: crashed at step {g.crash_step} ({g.crash_reason}); "
                "after_crash is 'stop'"
            )

    @property
    def time(self) -> float:
        return self.step_index * self.params.dt

    def saturate(self, u: np.ndarray) -> tuple[np.ndarray, bool]:
        """The rotors saturate: clip into the thrust bounds; report whether it clipped."""
        clipped = np.clip(u, self.params.thrust_min, self.params.thrust_max)
        return clipped, bool(np.any(clipped != u))

    def step(self, u) -> np.ndarray:
        """Advance one Euler step under command ``u``; a malformed one raises, state unchanged.

        With the ground on, the step is then put on the ground (see
        :mod:`quad2d_sim.ground`); after a crash with ``after_crash="stop"``
        every call raises :class:`CrashedError`, state unchanged.
        """
        self._refuse_if_stopped("step")
        try:
            command = validate_command(u)
        except InvalidInputError:
            self.counters.rejected_commands += 1
            raise
        command, clipped = self.saturate(command)
        nxt = euler_step(self.state, command, self.params)
        if not np.all(np.isfinite(nxt)):
            self.counters.rejected_commands += 1
            raise InvalidInputError("the step produced a non-finite state; state kept")
        self.counters.clamped_commands += int(clipped)  # a refused step is not counted here
        if self.ground.enabled:
            nxt = self._ground_step(nxt)
        self.state = nxt
        self.step_index += 1
        self.counters.steps += 1
        return self.state.copy()

    def _ground_step(self, nxt: np.ndarray) -> np.ndarray:
        g = self.ground_state
        nxt, contact = resolve_contact(
            self.state, nxt, self.ground, self.params, g.touching, g.crashed_this_stay
        )
        g.touching = contact is not None
        if contact is None:
            g.crashed_this_stay = False  # airborne again
            return nxt
        if contact.touchdown:
            self.counters.touchdowns += 1
            g.last_touchdown_speed = contact.speed
            g.max_touchdown_speed = max(g.max_touchdown_speed, contact.speed)
        if contact.crash_reason is not None:
            self.counters.crashes += 1
            g.crashed_this_stay = True
            g.last_crash_reason = contact.crash_reason
            if not g.crashed:
                g.crashed, g.crash_reason = True, contact.crash_reason
                g.crash_step = self.step_index + 1  # the state this step makes
        return nxt

    def apply_disturbance(self, dv, max_push: float = np.inf) -> None:
        """Add (dvx, dvy, domega) to the velocities; positions and angle untouched.

        A malformed push, or one that would make the state non-finite, raises
        InvalidInputError and leaves the state unchanged; after a crash with
        ``after_crash="stop"`` every push raises :class:`CrashedError` (both
        counted as rejected disturbances).
        """
        try:
            self._refuse_if_stopped("push")
        except CrashedError:
            self.counters.rejected_disturbances += 1
            raise
        try:
            push = validate_disturbance(dv, max_push)
        except InvalidInputError:
            self.counters.rejected_disturbances += 1
            raise
        idx = list(DISTURBED_STATES)
        with np.errstate(over="ignore", invalid="ignore"):
            pushed = self.state[idx] + push
        if not np.all(np.isfinite(pushed)):
            self.counters.rejected_disturbances += 1
            raise InvalidInputError("the push produced a non-finite state; state kept")
        self.state[idx] = pushed
        self.counters.disturbances_applied += 1


class PushSequence:
    """The n-th push of a seeded sequence, for any n, in any order of asking.

    Push n is the n-th draw of ``default_rng(seed).uniform(-amplitude, amplitude, 3)``.
    """

    def __init__(self, seed: int, amplitude: float = 1.0):
        if not np.isfinite(amplitude) or amplitude < 0.0:
            raise InvalidParameterError("amplitude", f"must be finite and >= 0, got {amplitude}")
        self.seed, self.amplitude = int(seed), float(amplitude)
        self._rng = np.random.default_rng(self.seed)
        self._draws: list[np.ndarray] = []

    def push(self, n: int) -> np.ndarray:
        while len(self._draws) <= n:
            self._draws.append(self._rng.uniform(-self.amplitude, self.amplitude, 3))
        return self._draws[n].copy()


@dataclass(frozen=True)
class DisturbanceSettings:
    """The disturbance node's settings (each a node parameter of the same name): push n
    of the run, after the state stamped n * period_steps * dt, is :class:`PushSequence`'s
    n-th draw."""

    period_steps: int = setting(25, description="steps between pushes", low=1, high=10**6)
    amplitude: float = setting(
        1.0, description="pushes are U(-amplitude, amplitude) on vx, vy, omega", low=0.0,
        high=1e3,
    )  # fmt: skip
    seed: int = setting(0, description="random seed (reproducible sequence)", low=0,
                        high=2**31 - 1)  # fmt: skip
    enabled: bool = setting(True, description="publish pushes at all")
    wait_for_subscribers: int = setting(
        1, description="publish pushes only once quad2d/disturbance has this many matched "
        "subscribers", low=1, high=1000, read_only=True,
    )  # fmt: skip

    def __post_init__(self) -> None:
        check_settings(self)


def disturbance_schedule(
    steps: int, seed: int, amplitude: float = 1.0, period_steps: int = 25
) -> dict[int, np.ndarray]:
    """Pushes of design §4: after the step from i to i+1 with ``i % period == 0``.

    Returns {i: (dvx, dvy, domega)}; push n (at i = n * period) is the n-th
    draw of :class:`PushSequence` (U(-amplitude, amplitude) on each entry).
    """
    if period_steps < 1:
        raise InvalidParameterError("period_steps", f"must be >= 1, got {period_steps}")
    sequence = PushSequence(seed, amplitude)
    return {i: sequence.push(i // period_steps) for i in range(0, steps, period_steps)}
