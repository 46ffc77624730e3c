"""The MPC node's logic without the messages: one :class:`MPCTicker` per controller.

Maps a state's stamp to the reference step, answers each step once, resets
the warm start when time jumps backwards (a restarted simulator), does not
answer a state older than the newest one answered (a late one), and applies
the tick budget:
iterations only in lockstep (machine-independent results), wall time as
well in realtime.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from quad2d_mpc.mpc import MPCController, MPCMode, MPCOutput
from quad2d_mpc.sqp import SQPSettings
from quad2d_mpc.trajectory_input import TrajectoryInput
from quad2d_sim.model import OMEGA, THETA
from quad2d_sim.simulation import step_of_stamp

# Beyond this many steps without a state, theta is unwrapped against the reference.
MAX_UNWRAP_GAP = 25
# A state at most this many steps older than the newest answered one is *late*
# (delayed on its way, or from a second path) and is not answered: its command
# would reach the simulator after the newer state's.  Step 0, or a state further
# back, is a restarted simulator: the warm start is reset and it is answered.
MAX_LATE_STEPS = 25
# A solve ahead (prepare_next) ends by this fraction of the step after its tick's
# state came in: the rest is margin for the next state arriving early.
PREPARE_END_FRACTION = 0.75
# A solve ahead with less time than this (s) left is not started.
PREPARE_MIN_BUDGET = 1e-3


@dataclass
class TickCounters:
    ticks: int = 0
    duplicates: int = 0
    time_jumps: int = 0
    deadline_misses: int = 0
    fallbacks: int = 0
    not_converged: int = 0
    rejected_states: int = 0
    late_states: int = 0
    repeated_answers: int = 0  # realtime: the last command sent again for a re-sent state
    recovery_starts: int = 0  # ticks that also ran the SQP from the recovery guess
    recovery_wins: int = 0  # of those, ticks whose command came from that second start
    prepared_answers: int = 0  # ticks answered with a solve ahead (prepare_next; the step-0 one)
    trajectories_accepted: int = 0  # reference topic: trajectories taken
    trajectories_refused: int = 0  # reference topic: trajectories refused (invalid)


@dataclass
class TickResult:
    step: int
    stamp_ns: int
    output: MPCOutput
    deadline_missed: bool
    time_jump: bool


@dataclass
class MPCTicker:
    """Drives ``controller`` from stamped states.

    Attributes:
        controller: the MPC.
        lockstep: budget in SQP iterations only (deterministic) when True.
        tick_budget: wall-clock budget per tick in realtime, s.
        counters: running counts for diagnostics.
        reference_input: the ``topic`` reference's schedule (None: the reference is fixed).
    """

    controller: MPCController
    lockstep: bool = False
    tick_budget: float | None = None
    counters: TickCounters = field(default_factory=TickCounters)
    reference_input: TrajectoryInput | None = None
    _last_step: int | None = None
    _last_theta: float | None = None
    _last_omega: float = 0.0
    _tick_started: float | None = None  # time.perf_counter() at the last on_state

    def step_of(self, stamp_ns: int) -> int:
        """Reference step of a state stamped ``stamp_ns`` (sim time)."""
        return step_of_stamp(stamp_ns, self.controller.params.dt)

    def theta_hint(self, step: int) -> float:
        """Where to unwrap a received angle (the quaternion only carries it modulo 2 pi).

        The last angle, advanced by the last rate over the steps since then, as
        long as that is recent (missed states included: the quadrotor can lag
        the reference by more than pi, so the reference would pick the wrong
        turn); the reference only when there is no recent state.
        """
        if self._last_theta is not None and self._last_step is not None:
            gap = step - self._last_step
            if 0 < gap <= MAX_UNWRAP_GAP:
                return self._last_theta + self._last_omega * self.controller.params.dt * gap
        return float(self.controller.reference(step, 1)[0, THETA])

    @property
    def last_step(self) -> int | None:
        """The step of the newest state answered (None before the first)."""
        return self._last_step

    def starts_new_run(self, stamp_ns: int) -> bool:
        """A state at step 0 after later ones: a restarted simulator's first state."""
        return bool(self._last_step) and self.step_of(stamp_ns) == 0

    def is_duplicate(self, stamp_ns: int) -> bool:
        return self._last_step is not None and self.step_of(stamp_ns) == self._last_step

    def is_late(self, stamp_ns: int) -> bool:
        """A state older than the newest answered, by 1..MAX_LATE_STEPS steps, not step 0."""
        if self._last_step is None:
            return False
        step = self.step_of(stamp_ns)
        return step > 0 and 0 < self._last_step - step <= MAX_LATE_STEPS

    def on_state(self, stamp_ns: int, x: np.ndarray) -> TickResult | None:
        """Answer the state ``x`` (theta unwrapped) stamped ``stamp_ns``; None for a
        duplicate or a late state (counted; see :data:`MAX_LATE_STEPS`)."""
        started = time.perf_counter()
        step = self.step_of(stamp_ns)
        if self._last_step is not None and step == self._last_step:
            self.counters.duplicates += 1
            return None
        if self.is_late(stamp_ns):
            self.counters.late_states += 1
            return None
        jump = self._last_step is not None and step < self._last_step
        if jump:
            self.counters.time_jumps += 1
            self.controller.reset()
        self._tick_started = started
        if self.reference_input is not None:
            self.reference_input.before_tick(step, x)
        output = self.controller.step(x, step, self._settings())
        self._last_step, self._last_theta, self._last_omega = step, float(x[THETA]), float(x[OMEGA])
        self.counters.ticks += 1
        self.counters.fallbacks += int(output.fallback)
        self.counters.recovery_starts += int(output.recovery_start)
        self.counters.recovery_wins += int(output.recovery_won)
        self.counters.prepared_answers += int(output.prepared)
        converged = output.result is not None and output.result.converged
        rti = self.controller.config.mode is MPCMode.RTI  # one iteration by design
        self.counters.not_converged += int(not converged and not rti)
        missed = (not self.lockstep) and output.solve_time > self.controller.params.dt
        self.counters.deadline_misses += int(missed)
        return TickResult(step, stamp_ns, output, missed, jump)

    def _settings(self) -> SQPSettings:
        """The controller's SQP settings, with the wall-clock budget in realtime."""
        settings = self.controller.config.sqp
        if not self.lockstep and self.tick_budget is not None:
            settings = replace(settings, time_budget=self.tick_budget)
        return settings

    def prepare_next(self) -> bool:
        """Realtime: solve the next step's tick ahead (:meth:`MPCController.prepare`);
        call it once the answer is out.  Its budget is what is left until
        PREPARE_END_FRACTION of the step after :meth:`on_state` took the last
        state (a solve ahead is a deadline like a tick's, so it ends in time
        for the next state unless the machine stalls).  Not in
        lockstep: there the graph reproduces the offline closed loop, tick by tick."""
        if self.lockstep or self._tick_started is None:
            return False
        elapsed = time.perf_counter() - self._tick_started
        budget = PREPARE_END_FRACTION * self.controller.params.dt - elapsed
        if budget < PREPARE_MIN_BUDGET:
            return False
        settings = replace(self.controller.config.sqp, time_budget=budget)
        return self.controller.prepare(settings)

    def continue_from(self, previous: MPCTicker) -> None:
        """Carry on where ``previous`` (the ticker this one replaces) left off: its
        counters, the step of the last state (duplicates, late states, time jumps)
        and the last angle and rate, which unwrap the next angle (a fresh ticker
        unwraps against the reference, which the quadrotor can lag by more than pi)."""
        self.counters = previous.counters
        if self.reference_input is not None and previous.reference_input is not None:
            self.reference_input.continue_from(previous.reference_input)
        self._last_step = previous._last_step
        self._last_theta, self._last_omega = previous._last_theta, previous._last_omega

    def reset(self) -> None:
        """Forget the states seen and the controller's warm start."""
        self._last_step = None
        self._last_theta = None
        self.controller.reset()


def budget_from_fraction(dt: float, fraction: float) -> float:
    """Wall-clock budget of one tick, s: ``fraction`` of the step (0 < fraction <= 1)."""
    if not (0.0 < fraction <= 1.0) or not math.isfinite(fraction):
        raise ValueError(f"tick budget fraction must be in (0, 1], got {fraction}")
    return dt * fraction
