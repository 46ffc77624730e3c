"""How large are the altitude constraint's multipliers in the closed loop?

The MPC's altitude constraint is soft: ``py_k + s_j >= py_min`` with the
penalty ``w1 Σ s + ½ w2 Σ s²`` (``l1_penalty`` w1, ``l2_penalty`` w2).  The
penalty is *exact* (the soft problem's solution is the hard one's whenever
the hard one has a solution) when w1 exceeds the hard problem's multipliers.
This runs the closed loop of the report's scenario (offline, lockstep budget,
the MPC defaults) and, at every tick whose plan uses a slack (``s > 0``: the
plan goes below ``py_min``), solves the same tick with the constraint hard
(warm-started from the soft solution, PIQP) and records whether it has a
solution and its largest multiplier.

    python -m bench.altitude_multipliers --seeds 0 1 2 3 4 5 6 7 8 9 --amplitudes 1 2

Prints, per amplitude: ticks, ticks with a slack, of those how many the hard
problem solves, and the hard multipliers' median / p99 / max against w1.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from bench.common import fmt, header_lines, output_dir, table, write_outputs
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.ocp import TrajectoryProblem
from quad2d_mpc.ocp_config import AltitudeConstraint, AltitudeMode
from quad2d_mpc.qp import make_backend
from quad2d_mpc.sqp import solve_sqp
from quad2d_sim.model import PY, QuadrotorParams
from quad2d_sim.simulation import SimulatorCore, disturbance_schedule

SLACK_TOL = 1e-6  # m: a slack above this is a plan below py_min


def hard_twin(soft: TrajectoryProblem) -> TrajectoryProblem:
    """The same horizon problem with the altitude constraint as a bound."""
    hard = AltitudeConstraint(mode=AltitudeMode.HARD, py_min=soft.altitude.py_min)
    return TrajectoryProblem(soft.params, soft.horizon, soft.weights, hard)


def hard_multipliers(controller: MPCController, hard: TrajectoryProblem, z_soft: np.ndarray):
    """Solve the tick's problem with the hard constraint; (converged, multipliers (M,))."""
    soft = controller.problem
    hard.set_reference(soft.x_ref)
    hard.set_initial_state(soft.x_init.copy())
    z0 = z_soft[: soft.n_y].copy()
    result = solve_sqp(hard, z0, controller.config.sqp, make_backend("piqp"))
    rows = hard.state_index[hard.altitude_steps, PY]
    # the bound py >= py_min is active from below: its multiplier is the box one there
    return result.converged, np.abs(result.multipliers.box[rows])


def run(seed: int, amplitude: float, steps: int, altitude: AltitudeConstraint) -> dict:
    controller = MPCController(QuadrotorParams(), MPCConfig(altitude=altitude))
    hard = hard_twin(controller.problem)
    sim = SimulatorCore(controller.params)
    pushes = disturbance_schedule(steps, seed, amplitude)
    soft_max, slack_ticks, hard_ok, hard_lams, min_py = [], 0, 0, [], np.inf
    p = controller.problem
    for k in range(steps):
        out = controller.step(sim.state, k)
        result = out.result
        if result is not None:
            slacks = result.z[p.slack_index]
            soft_max.append(float(np.max(result.multipliers.ineq, initial=0.0)))
            if np.max(slacks, initial=0.0) > SLACK_TOL:
                slack_ticks += 1
                ok, lam = hard_multipliers(controller, hard, result.z)
                if ok:
                    hard_ok += 1
                    hard_lams.append(float(np.max(lam, initial=0.0)))
        sim.step(out.command)
        if k in pushes:
            sim.apply_disturbance(pushes[k])
        min_py = min(min_py, float(sim.state[PY]))
    return {
        "seed": seed,
        "amplitude": amplitude,
        "ticks": steps,
        "soft_multiplier_max": soft_max,
        "slack_ticks": slack_ticks,
        "hard_solved": hard_ok,
        "hard_multiplier_max": hard_lams,
        "min_py": min_py,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--amplitudes", type=float, nargs="+", default=[1.0, 2.0])
    parser.add_argument("--steps", type=int, default=300)
    d = AltitudeConstraint(mode=AltitudeMode.SOFT)
    parser.add_argument("--l1", type=float, default=d.l1_penalty, help="l1_penalty w1")
    parser.add_argument("--l2", type=float, default=d.l2_penalty, help="l2_penalty w2")
    parser.add_argument("--out", help="output folder (default runs/bench/altitude_multipliers)")
    args = parser.parse_args(argv)
    out = output_dir(args.out, "altitude_multipliers")
    altitude = AltitudeConstraint(mode=AltitudeMode.SOFT, l1_penalty=args.l1, l2_penalty=args.l2)
    w1 = args.l1
    runs, rows = [], []
    started = time.perf_counter()
    for amplitude in args.amplitudes:
        mine = [run(seed, amplitude, args.steps, altitude) for seed in args.seeds]
        runs += mine
        soft = np.concatenate([r["soft_multiplier_max"] for r in mine])
        hard = np.array([v for r in mine for v in r["hard_multiplier_max"]])
        slack = sum(r["slack_ticks"] for r in mine)
        solved = sum(r["hard_solved"] for r in mine)
        below = sum(r["min_py"] < -0.05 for r in mine)

        def q(v, p):
            return fmt(float(np.percentile(v, p)), 1) if v.size else "-"

        rows.append(
            [
                fmt(amplitude, 1),
                len(mine),
                int(soft.size),
                slack,
                solved,
                f"{q(hard, 50)} / {q(hard, 99)} / {q(hard, 100)}",
                int(np.sum(hard > w1)),
                f"{q(soft, 50)} / {q(soft, 99)} / {q(soft, 100)}",
                below,
            ]
        )
    header = [
        "amplitude",
        "runs",
        "ticks",
        "ticks whose plan uses a slack",
        "of those, hard problem solved",
        "hard multiplier max per tick, median / p99 / max",
        f"ticks with a hard multiplier > w1 = {w1:g}",
        "soft multiplier max per tick, median / p99 / max",
        "runs below −0.05 m",
    ]
    command = "python -m bench.altitude_multipliers " + " ".join(argv or sys.argv[1:])
    lines = header_lines("altitude_multipliers", command.strip())
    md = "\n".join(
        [*lines, "", table(header, rows), "", f"wall {time.perf_counter() - started:.0f} s", ""]
    )
    print(md)
    write_outputs(out, "altitude_multipliers", {"runs": runs, "w1": w1, "w2": args.l2}, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
