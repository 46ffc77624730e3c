"""Offline closed loop: the MPC against the simulator core, no middleware."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from quad2d_mpc.mpc import MPCController
from quad2d_sim.ground import CrashedError, GroundConfig
from quad2d_sim.model import CONTROL_DIM, PX, PY, STATE_DIM
from quad2d_sim.simulation import GroundState, SimulatorCore, SimulatorCounters


@dataclass
class ClosedLoopRun:
    """What :func:`run_closed_loop` returns: the states, commands and reference of the
    run and per-tick figures (one row per tick; shapes in the field comments)."""

    x: np.ndarray  # (steps+1, 6) states, row k at time k dt
    u: np.ndarray  # (steps, 2) commands applied
    x_ref: np.ndarray  # (steps+1, 6)
    solve_time: np.ndarray  # (steps,) s
    sqp_iterations: np.ndarray  # (steps,)
    converged: np.ndarray  # (steps,) bool
    fallbacks: int
    pushes: dict
    # the simulator's counters (touchdowns, crashes) and ground bookkeeping at the end
    counters: SimulatorCounters = field(default_factory=SimulatorCounters)
    ground_state: GroundState = field(default_factory=GroundState)

    @property
    def steps(self) -> int:
        """Steps taken: fewer than asked when a crash stopped the simulator."""
        return self.u.shape[0]


def run_closed_loop(
    controller: MPCController,
    x0,
    steps: int,
    pushes: dict | None = None,
    ground: GroundConfig | None = None,
) -> ClosedLoopRun:
    """``steps`` ticks: command from state k, Euler step, then the push of step k if any.

    ``ground``: the simulator's ground model (default off, the plain Euler
    step).  A crash with ``after_crash="stop"`` ends the run at the state
    that crashed (its push is refused, as the simulator node does), so the
    arrays are shorter than ``steps``.
    """
    pushes = pushes or {}
    sim = SimulatorCore(
        controller.params, np.asarray(x0, dtype=float), ground=ground or GroundConfig()
    )
    xs = np.zeros((steps + 1, STATE_DIM))
    us = np.zeros((steps, CONTROL_DIM))
    times = np.zeros(steps)
    iters = np.zeros(steps, dtype=int)
    conv = np.zeros(steps, dtype=bool)
    fallbacks = 0
    xs[0] = sim.state
    for k in range(steps):
        out = controller.step(sim.state, k)
        us[k] = out.command
        times[k] = out.solve_time
        iters[k] = out.result.iterations if out.result else 0
        conv[k] = bool(out.result and out.result.converged)
        fallbacks += int(out.fallback)
        sim.step(out.command)
        if k in pushes:
            try:
                sim.apply_disturbance(pushes[k])
            except CrashedError:
                pass  # counted by the core as refused, as in the node
        xs[k + 1] = sim.state
        if sim.stopped:
            n = k + 1
            xs, us, times, iters, conv = xs[: n + 1], us[:n], times[:n], iters[:n], conv[:n]
            break
    x_ref = controller.reference(0, xs.shape[0])
    return ClosedLoopRun(
        xs, us, x_ref, times, iters, conv, fallbacks, pushes, sim.counters, sim.ground_state
    )


def tracking_rmse(x: np.ndarray, x_ref: np.ndarray) -> float:
    """RMSE of the (px, py) distance to the reference, m."""
    d = x[:, [PX, PY]] - x_ref[:, [PX, PY]]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def loop_metrics(
    x: np.ndarray,
    u: np.ndarray,
    x_ref: np.ndarray,
    thrust_bounds: tuple[float, float],
    steps_per_loop: int = 100,
) -> dict:
    """The closed-loop figures the README and reports give.

    Args:
        x: states (T+1, 6); x_ref: reference (T+1, 6); u: commands (T, 2).
        thrust_bounds: (thrust_min, thrust_max), N.
        steps_per_loop: steps of one loop of the reference.

    Returns: total and per-loop RMSE of (px, py) (m), max |theta - theta_ref|
    (rad), min py (m), final theta (rad), thrust range (N) and the number of
    commands outside the bounds.
    """
    n = x.shape[0]
    loops = [
        tracking_rmse(x[i : i + steps_per_loop], x_ref[i : i + steps_per_loop])
        for i in range(0, n - 1, steps_per_loop)
    ]
    lo, hi = thrust_bounds
    return {
        "rmse_m": tracking_rmse(x, x_ref),
        "rmse_per_loop_m": loops,
        "max_abs_theta_error_rad": float(np.max(np.abs(x[:, 4] - x_ref[:, 4]))),
        "final_theta_rad": float(x[-1, 4]),
        "min_py_m": float(np.min(x[:, PY])),
        "thrust_min_N": float(np.min(u)),
        "thrust_max_N": float(np.max(u)),
        "thrust_bound_violations": int(np.sum((u < lo) | (u > hi))),
    }
