"""Scenarios shared by the graph tests: the report's run computed offline.

``offline_run`` is the lockstep graph's scenario with the pure library (the
same ticker, pushes and message conversions as the nodes), so a graph run
over DDS can be compared with it to 1e-9.
"""

from __future__ import annotations

import numpy as np

from quad2d_mpc.ros.mpc_node import build_ticker, mpc_param_specs
from quad2d_msgs_util import odometry_to_state, state_to_odometry
from quad2d_sim.ground import CrashedError, GroundConfig
from quad2d_sim.model import THETA
from quad2d_sim.simulation import SimulatorCore, disturbance_schedule

STEPS = 300
SEED = 3


def offline_run(
    seed: int | None = SEED,
    steps: int = STEPS,
    amplitude: float = 1.0,
    ground: GroundConfig | None = None,
    core: list | None = None,
    mpc_values: dict | None = None,
    before=None,
):
    """The same scenario with the pure library: same ticker, same pushes, same conversions.

    ``core``, if given, receives the SimulatorCore at the end (its counters);
    ``mpc_values``: MPC parameters other than the defaults; ``before(ticker)`` runs
    before state 0 (e.g. offers the trajectories the graph's MPC got first);
    ``seed`` None: no pushes."""
    values = {s.name: s.default for s in mpc_param_specs()}
    values.update(lockstep=True, **(mpc_values or {}))
    ticker = build_ticker(values)
    if before is not None:
        before(ticker)
    params = ticker.controller.params
    sim = SimulatorCore(params, ground=ground or GroundConfig())
    pushes = {} if seed is None else disturbance_schedule(steps, seed, amplitude)
    xs, us = [sim.state.copy()], []
    for k in range(steps + 1):
        stamp_ns = int(round(k * params.dt * 1e9))
        msg = state_to_odometry(sim.state, stamp_ns * 1e-9)
        x = odometry_to_state(msg, theta_hint=ticker.theta_hint(k))
        u = ticker.on_state(stamp_ns, x).output.command
        us.append(u)
        if k == steps or sim.stopped:  # the MPC answers the crashed state too
            break
        sim.step(u)
        if k in pushes:
            try:
                sim.apply_disturbance(pushes[k])
            except CrashedError:
                pass  # refused and counted, as the node does
        xs.append(sim.state.copy())
    if core is not None:
        core.append(sim)
    return np.array(xs), np.array(us)


def unwrapped_states(states):
    out, hint = [], 0.0
    for msg in states:
        x = odometry_to_state(msg, theta_hint=hint)
        hint = x[THETA]
        out.append(x)
    return np.array(out)
