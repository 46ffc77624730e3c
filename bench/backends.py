"""The closed loop and the offline plan on every QP backend, in one table each.

Closed loop: the public MPC API on our Euler plant, default ``MPCConfig`` with
only ``solver`` changed, 300 ticks back to back, no pushes and the unit pushes of
seed 5 (``disturbance_schedule``); ticks converged, tick p50 / p99 / max, QPs
per tick, RMSE and its difference to the active set's.  Plan: ``plan_loop`` of
``PlanConfig(solver=...)`` (warm: the median of ``--plan-repeats`` runs after
one untimed), beside CasADi + Ipopt on the same NLP in the same run.  Writes
``backends.md`` / ``backends.json`` (runs/bench/backends/ by default) and the
markdown to ``--doc`` (docs/results/backends.md).  Not a test: it measures.

    python -m bench.backends [--steps 300] [--solvers osqp-persistent osqp] [--plan-repeats 3]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.common import MONITOR, REPO, fmt, header_lines, output_dir, stats, table, write_outputs
from quad2d_mpc.closed_loop import loop_metrics, run_closed_loop
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.planner import PlanConfig, build_plan_problem, plan_loop
from quad2d_mpc.qp import solver_choices
from quad2d_sim.model import QuadrotorParams
from quad2d_sim.simulation import disturbance_schedule

SEED = 5


def count_solves(backend) -> list[int]:
    """Wrap ``backend.solve`` in place; the returned one-item list counts its calls."""
    calls = [0]
    solve = backend.solve

    def counted(*args, **kwargs):
        calls[0] += 1
        return solve(*args, **kwargs)

    backend.solve = counted
    return calls


def closed_loop(solver: str, seed: int | None, steps: int) -> dict:
    params = QuadrotorParams()
    controller = MPCController(params, replace(MPCConfig(), solver=solver))
    controller.reset()  # tick 0 solved in the run, not by the priming
    calls = count_solves(controller.backend)
    pushes = disturbance_schedule(steps, seed) if seed is not None else None
    MONITOR.sample()
    run = run_closed_loop(controller, np.zeros(6), steps, pushes)
    metrics = loop_metrics(run.x, run.u, run.x_ref, (params.thrust_min, params.thrust_max))
    return {
        "solver": solver,
        "pushes": "none" if seed is None else f"seed {seed}",
        "steps": int(run.steps),
        "converged": float(run.converged.mean()),
        "fallbacks": run.fallbacks,
        "tick_ms": stats(run.solve_time, 1e3),
        "qps_per_tick": calls[0] / run.steps,
        "sqp_iterations_median": float(np.median(run.sqp_iterations)),
        "rmse_m": metrics["rmse_m"],
    }


def plan(solver: str, repeats: int) -> dict:
    plan_loop(PlanConfig(solver=solver))  # warm: imports, compiled kernels, workspaces
    walls = []
    for _ in range(repeats):
        MONITOR.sample()
        t0 = time.perf_counter()
        result = plan_loop(PlanConfig(solver=solver)).sqp
        walls.append(time.perf_counter() - t0)
    qp = float(result.history_arrays()["qp_time"].sum())
    return {
        "solver": solver,
        "status": result.status.value,
        "iterations": result.iterations,
        "cost": result.cost,
        "wall_s": stats(walls),
        "qp_s": qp,
    }


def ipopt_plan(repeats: int, tol: float = 1e-8) -> dict | None:
    """CasADi + Ipopt on the same plan NLP from y = 0 (None without CasADi)."""
    try:
        from bench.casadi_models import build_ipopt_plan
    except ImportError:
        return None
    problem = build_plan_problem(PlanConfig())
    solver, lbx, ubx = build_ipopt_plan(problem, tol)
    z0 = problem.initial_guess("zero")[: problem.n_y]
    solver(x0=z0, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
    walls = []
    for _ in range(repeats):
        MONITOR.sample()
        t0 = time.perf_counter()
        res = solver(x0=z0, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
        walls.append(time.perf_counter() - t0)
    status = solver.stats()
    return {
        "solver": f"CasADi + Ipopt (tol {tol:g})",
        "status": status["return_status"],
        "iterations": int(status["iter_count"]),
        "cost": float(res["f"]),
        "wall_s": stats(walls),
        "qp_s": None,
    }


def markdown(header: list[str], loops: list[dict], plans: list[dict]) -> str:
    reference = {r["pushes"]: r["rmse_m"] for r in loops if r["solver"] == "active-set"}
    loop_rows = [
        [
            f"`{r['solver']}`",
            r["pushes"],
            f"{100 * r['converged']:.1f} %",
            fmt(r["tick_ms"]["median"], 1),
            fmt(r["tick_ms"]["p99"], 1),
            fmt(r["tick_ms"]["max"], 1),
            fmt(r["qps_per_tick"], 2),
            fmt(r["sqp_iterations_median"], 0),
            fmt(r["rmse_m"], 4),
            fmt(r["rmse_m"] - reference[r["pushes"]], 4) if r["pushes"] in reference else "—",
        ]
        for r in loops
    ]
    plan_rows = [
        [
            f"`{r['solver']}`" if not r["solver"].startswith("CasADi") else r["solver"],
            r["status"],
            r["iterations"],
            f"{r['cost']:.6f}",
            fmt(r["wall_s"]["median"], 3),
            fmt(r["wall_s"]["max"], 3),
            fmt(r["qp_s"], 3),
        ]
        for r in plans
    ]
    loop_header = [
        "solver", "pushes", "ticks converged", "tick p50 ms", "tick p99 ms", "tick max ms",
        "QPs per tick", "SQP iterations p50", "RMSE m", "RMSE − active set's m",
    ]  # fmt: skip
    plan_header = ["plan solver", "status", "SQP iterations", "cost", "wall s", "max s", "QP s"]
    return "\n".join(
        header
        + [MONITOR.line(), "", "## Closed loop", "", table(loop_header, loop_rows)]
        + ["", "## Offline plan (warm)", "", table(plan_header, plan_rows)]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--solvers", nargs="+", default=list(solver_choices()))
    parser.add_argument("--plan-repeats", type=int, default=3, help="0: no plan table")
    parser.add_argument("--out", help="folder of backends.json / .md (default runs/bench/backends)")
    parser.add_argument("--doc", default=str(REPO / "docs" / "results" / "backends.md"))
    args = parser.parse_args()
    command = "python -m bench.backends " + " ".join(
        f"--{k.replace('_', '-')} {' '.join(v) if isinstance(v, list) else v}"
        for k, v in vars(args).items()
        if k in ("steps", "solvers", "plan_repeats")
    )
    header = header_lines("QP backends: closed loop and plan", command)
    MONITOR.start()
    solvers = ["active-set"] + [s for s in args.solvers if s != "active-set"]
    loops = [closed_loop(s, seed, args.steps) for s in solvers for seed in (None, SEED)]
    plans = [plan(s, args.plan_repeats) for s in solvers] if args.plan_repeats else []
    ipopt = ipopt_plan(args.plan_repeats) if args.plan_repeats else None
    plans += [ipopt] if ipopt else []
    text = markdown(header, loops, plans)
    write_outputs(
        output_dir(args.out, "backends"), "backends", {"loops": loops, "plans": plans}, text
    )
    Path(args.doc).parent.mkdir(parents=True, exist_ok=True)
    Path(args.doc).write_text(text + "\n")
    print(f"written: {args.doc}")


if __name__ == "__main__":
    main()
