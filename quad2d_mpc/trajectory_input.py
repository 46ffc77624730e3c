"""The ``topic`` reference without the messages: hover, then the trajectories that arrive.

Until the first trajectory the MPC hovers where the first state is; a
trajectory is flown from its start time (its stamp), or from the next tick
when its stamp is zero, and replaces whatever was scheduled from then on.
The MPC node feeds it the trajectories of ``quad2d/trajectory``; the
:class:`~quad2d_mpc.tick.MPCTicker` calls :meth:`TrajectoryInput.before_tick`.
"""

from __future__ import annotations

import math

import numpy as np

from quad2d_mpc.mpc import MPCController
from quad2d_mpc.reference import (
    HoverReference,
    ScheduledReference,
    TrajectoryReference,
    step_nanoseconds,
)
from quad2d_sim.errors import InvalidInputError
from quad2d_sim.model import PX, PY, THETA
from quad2d_sim.trajectory import Trajectory

# A first state this close (m) to the hover point is hovered at the hover point itself.
HOVER_POINT_TOLERANCE = 1e-9
# A stamp further ahead of the states' clock (sim time) than this, s, is refused: it
# is most likely in another clock (wall time) and would never start.
MAX_STAMP_AHEAD = 3600.0


class TrajectoryInput:
    """The schedule of ``controller``'s reference for the ``topic`` choice.

    Args:
        controller: the MPC; its reference becomes the schedule.
        hover_point: (px, py), m: hovered at until the first state (and then
            where that state is, until a trajectory arrives).
    """

    def __init__(self, controller: MPCController, hover_point: tuple[float, float]):
        self.controller = controller
        self.params = controller.params
        self.hover = HoverReference(*hover_point, self.params)
        self.schedule = ScheduledReference(self.hover)
        self._received = False
        # in arrival order, from a zero stamp (the next tick's) on: (trajectory, stamp_ns)
        self._pending: list[tuple[Trajectory, int]] = []
        self._ticked = False
        self._set_reference()

    @property
    def received(self) -> bool:
        """Whether a trajectory was offered (accepted) yet."""
        return self._received

    def offer(self, trajectory: Trajectory, stamp_ns: int, now_step: int = 0) -> int | None:
        """Fly ``trajectory`` from sim time ``stamp_ns`` (int ns; 0: from the next tick).

        ``now_step``: the last step answered (0 before any).  Returns the step it
        takes over from, or None when that is known at the next tick only (a zero
        stamp, or one after it: they are scheduled in arrival order).

        Raises:
            InvalidInputError: the stamp is more than MAX_STAMP_AHEAD after now.
        """
        ahead = (stamp_ns - int(step_nanoseconds(now_step, self.params.dt))) * 1e-9
        if ahead > MAX_STAMP_AHEAD:
            raise InvalidInputError(
                f"stamp {stamp_ns * 1e-9:.3f} s is {ahead:.0f} s ahead of the states' clock "
                "(sim time; a zero stamp starts at the next tick)"
            )
        self._received = True
        if stamp_ns == 0 or self._pending:
            self._pending.append((trajectory, stamp_ns))
            return None
        step = self._schedule(TrajectoryReference(trajectory, self.params, stamp_ns))
        self._set_reference()
        return step

    def _schedule(self, reference: TrajectoryReference) -> int:
        step = reference.first_step
        self.schedule.replace_from(step, reference)
        return step

    def before_tick(self, step: int, x: np.ndarray) -> None:
        """Called with the state ``x`` (6,) of ``step`` before it is solved."""
        self.schedule.drop_before(step)
        if not self._ticked:
            self._ticked = True
            if not self._received:
                self._hover_where(step, x)
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        for trajectory, stamp_ns in pending:
            start_ns = stamp_ns or int(step_nanoseconds(step, self.params.dt))
            self._schedule(TrajectoryReference(trajectory, self.params, start_ns))
        self.controller.set_reference(self.schedule)

    def _hover_where(self, step: int, x: np.ndarray) -> None:
        here = np.array([x[PX], x[PY]])
        if np.max(np.abs(here - self.hover.state[[PX, PY]])) <= HOVER_POINT_TOLERANCE:
            return
        upright = math.tau * round(float(x[THETA]) / math.tau)
        self.schedule.replace_from(step, HoverReference(*here, self.params, theta=upright))
        self.controller.set_reference(self.schedule)

    def continue_from(self, previous: TrajectoryInput) -> None:
        """Carry on the schedule of ``previous`` (the input of a ticker this one replaces)."""
        self.schedule.pieces = list(previous.schedule.pieces)
        self._received, self._pending = previous._received, list(previous._pending)
        self._ticked = previous._ticked
        self._set_reference()

    def _set_reference(self) -> None:
        """The schedule as the controller's reference; before the first tick (outside it:
        a message or parameter callback) step 0 is solved ahead for it again."""
        self.controller.set_reference(self.schedule)
        if not self._ticked:
            self.controller.prime_solvers()
