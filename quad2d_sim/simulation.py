"""The simulator's pure core: integration, rotor saturation, disturbances.

No middleware: the simulator node and the offline closed loop both use it,
which is what makes a lockstep ROS run equal to the offline run.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from quad2d_sim.errors import InvalidInputError, InvalidParameterError
from quad2d_sim.model import CONTROL_DIM, OMEGA, STATE_DIM, VX, VY, QuadrotorParams, euler_step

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
    steps: int = 0
    clamped_commands: int = 0
    rejected_commands: int = 0
    disturbances_applied: int = 0
    rejected_disturbances: int = 0


@dataclass
class SimulatorCore:
    """The integrated quadrotor.

    Attributes:
        params: model parameters (dt, thrust bounds).
        state: current state (6,), theta unwrapped.
        step_index: k, the state's time is ``k * dt``.
    """

    params: QuadrotorParams
    state: np.ndarray = field(default_factory=lambda: np.zeros(STATE_DIM))
    step_index: int = 0
    counters: SimulatorCounters = field(default_factory=SimulatorCounters)

    def __post_init__(self) -> None:
        self.state = np.asarray(self.state, dtype=float).reshape(-1).copy()
        if self.state.shape != (STATE_DIM,) or not np.all(np.isfinite(self.state)):
            raise InvalidParameterError("initial_state", "must be 6 finite numbers")

    @property
    def time(self) -> float:
        return self.step_index * self.params.dt

    def saturate(self, u: np.ndarray) -> tuple[np.ndarray, bool]:
        """The rotors saturate: clip into the thrust bounds; report whether it clipped."""
        clipped = np.clip(u, self.params.thrust_min, self.params.thrust_max)
        return clipped, bool(np.any(clipped != u))

    def step(self, u) -> np.ndarray:
        """Advance one Euler step under command ``u``; a malformed one raises, state unchanged."""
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
        self.state = nxt
        self.step_index += 1
        self.counters.steps += 1
        return self.state.copy()

    def apply_disturbance(self, dv, max_push: float = np.inf) -> None:
        """Add (dvx, dvy, domega) to the velocities; positions and angle untouched.

        A malformed push, or one that would make the state non-finite, raises
        InvalidInputError and leaves the state unchanged.
        """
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


def disturbance_schedule(
    steps: int, seed: int, amplitude: float = 1.0, period_steps: int = 25
) -> dict[int, np.ndarray]:
    """Pushes of SPEC §4: after the step from i to i+1 with ``i % period == 0``.

    Returns {i: (dvx, dvy, domega)}; push n (at i = n * period) is the n-th
    draw of :class:`PushSequence` (U(-amplitude, amplitude) on each entry).
    """
    if period_steps < 1:
        raise InvalidParameterError("period_steps", f"must be >= 1, got {period_steps}")
    sequence = PushSequence(seed, amplitude)
    return {i: sequence.push(i // period_steps) for i in range(0, steps, period_steps)}
