"""The MPC tracking the optimized plan against tracking the raw loop reference, same pushes.

The plan is the planner node's default (one loop of design §3 and 50 steps of
rest, tuned weights, y = 0 start); flown as a trajectory (its states, its
thrusts fed forward: :class:`~quad2d_mpc.reference.TrajectoryReference`) or
replaced by the raw loop reference it was planned from (the loop, then held at
its end: ``LoopReference("hold")``).  Both controllers are the MPC's defaults,
in the offline closed loop (pure library, lockstep-style), over the plan's 150
steps, without pushes and with the report's pushes (every 25 steps, amplitude
``--amplitude``) for ``--seeds`` seeds.  Per run: RMSE of (px, py) to the plan
and to the raw reference (m), thrust effort dt Σ (u1² + u2²) (N² s), and the
ticks' cost (solve time, SQP iterations).

    python -m bench.trajectory_tracking --seeds 20 --out docs/results
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from bench.common import MONITOR, fmt, header_lines, output_dir, stats, table, write_outputs
from quad2d_mpc.closed_loop import run_closed_loop, tracking_rmse
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.planner import PlannerNodeSettings, plan_loop, plan_trajectory
from quad2d_mpc.reference import LoopReference, TrajectoryReference
from quad2d_sim.model import OMEGA, THETA, VY, QuadrotorParams
from quad2d_sim.simulation import disturbance_schedule

NAME = "trajectory_tracking"


def run_one(reference, params, steps: int, pushes: dict, plan_x, loop_x) -> dict:
    controller = MPCController(params, MPCConfig(), reference)
    run = run_closed_loop(controller, np.zeros(6), steps, pushes)
    return {
        "rmse_plan_m": tracking_rmse(run.x, plan_x),
        "rmse_loop_m": tracking_rmse(run.x, loop_x),
        "effort_N2s": float(params.dt * np.sum(run.u**2)),
        "solve_ms": (run.solve_time * 1e3).tolist(),
        "iterations": run.sqp_iterations.tolist(),
        "fallbacks": run.fallbacks,
    }


def plan_end(params, hold_steps: int) -> list:
    """A table row: the plan with ``hold_steps`` of rest flown without pushes, to its end."""
    plan = plan_loop(PlannerNodeSettings(hold_steps=hold_steps).plan_config(params))
    reference = TrajectoryReference(plan_trajectory(plan), params)
    steps = plan.config.horizon
    run = run_closed_loop(MPCController(params, MPCConfig(), reference), np.zeros(6), steps)
    end = plan.sqp.x[-1]
    return [
        hold_steps,
        fmt(tracking_rmse(run.x, plan.sqp.x), 3),
        fmt(run.x[-1, THETA] - end[THETA], 3),
        f"({end[VY]:.2f}, {end[THETA]:.2f}, {end[OMEGA]:.2f})",
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--amplitude", type=float, default=1.0)
    parser.add_argument("--out", default=None, help="output folder (default runs/bench/...)")
    args = parser.parse_args(argv)
    command = "python -m bench.trajectory_tracking " + " ".join(argv or sys.argv[1:])
    header = header_lines("MPC tracking the optimized plan vs the raw loop reference", command)
    MONITOR.start()
    params = QuadrotorParams()
    plan = plan_loop(PlannerNodeSettings().plan_config(params))
    steps = plan.config.horizon
    plan_x = plan.sqp.x
    loop = LoopReference("hold")
    loop_x = loop.states(0, steps + 1)
    references = {
        "plan (states + thrusts)": TrajectoryReference(plan_trajectory(plan), params),
        "raw loop reference": loop,
    }
    pushed = f"pushes, amplitude {args.amplitude}"
    scenarios = {"no pushes": [None], pushed: list(range(args.seeds))}
    results: dict = {}
    for scenario, seeds in scenarios.items():
        for name, reference in references.items():
            runs = []
            for seed in seeds:
                pushes = {} if seed is None else disturbance_schedule(steps, seed, args.amplitude)
                runs.append(run_one(reference, params, steps, pushes, plan_x, loop_x))
                MONITOR.sample()
            results[f"{scenario} | {name}"] = runs
    rows = []
    for key, runs in results.items():
        scenario, name = key.split(" | ")
        solve = stats(np.concatenate([r["solve_ms"] for r in runs]))
        iters = stats(np.concatenate([r["iterations"] for r in runs]))
        rows.append(
            [
                scenario,
                name,
                len(runs),
                fmt(np.median([r["rmse_plan_m"] for r in runs]), 3),
                fmt(np.median([r["rmse_loop_m"] for r in runs]), 3),
                fmt(np.median([r["effort_N2s"] for r in runs]), 1),
                f"{fmt(solve['median'])} / {fmt(solve['p99'])}",
                f"{fmt(iters['median'], 0)} / {fmt(iters['p99'], 0)}",
                sum(r["fallbacks"] for r in runs),
            ]
        )
    markdown = "\n".join(
        [
            *header,
            MONITOR.line(),
            "",
            f"Plan: {steps} steps (one loop and {PlannerNodeSettings().hold_steps} of rest), "
            f"cost {plan.sqp.cost:.2f}, {plan.sqp.status.value}; the plan itself is "
            f"{tracking_rmse(plan_x, loop_x):.3f} m RMSE from the raw reference. Medians over "
            "the runs; ticks: median / p99 over every tick of every run.",
            "",
            table(
                [
                    "scenario",
                    "MPC tracks",
                    "runs",
                    "RMSE to plan (m)",
                    "RMSE to raw reference (m)",
                    "effort dt Σu² (N² s)",
                    "tick solve (ms)",
                    "SQP iterations",
                    "fallbacks",
                ],
                rows,
            ),
        ]
    )
    ends = table(
        [
            "hold_steps",
            "RMSE to plan (m)",
            "θ − plan's θ at its end (rad)",
            "plan's end (vy, θ, ω)",
        ],
        [plan_end(params, h) for h in (0, PlannerNodeSettings().hold_steps)],
    )
    markdown += (
        "\n\nThe plan's end, no pushes: `hold_steps` 0 is quad2d-plan's plan (it ends falling and "
        "turning); the MPC holds a trajectory's last pose at rest after it and previews that.\n\n"
        + ends
    )
    write_outputs(output_dir(args.out, NAME), NAME, {"runs": results}, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
