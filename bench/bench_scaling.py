"""How tick and plan time grow with the horizon.

MPC: tick time of the full SQP (``sqp``, warm-started from the shifted
previous solution, tolerance or 30 iterations, no wall-clock budget) and of
RTI (``rti``), persistent PIQP workspace, for horizons H = 10, 25, 50, 100,
200 over the first ``--ticks`` steps of the report's scenario (x0 = 0, unit
pushes, seed 3).  Offline plan: N = 50, 100, 200, 400 from y = 0 (tuned
weights, hard py >= 0, the loop reference repeated beyond 100 steps), status
reported, since the SQP may not converge within its iteration cap for every N.

A fitted log-log slope of time against size says whether growth is linear
(slope ≈ 1).  Because iteration counts change with the size, the slope is
given for the whole tick / plan and per SQP iteration (per QP), which is
what a banded KKT factorization makes linear.

    python -m bench.bench_scaling [--ticks 100] [--repeats 5] [--out DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

from bench.common import (
    MONITOR,
    TimedBackend,
    fmt,
    header_lines,
    loglog_slope,
    output_dir,
    stats,
    table,
    write_outputs,
)
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.planner import PlanConfig, build_plan_problem
from quad2d_mpc.qp import make_backend
from quad2d_mpc.sqp import solve_sqp
from quad2d_sim.model import STATE_DIM, QuadrotorParams
from quad2d_sim.simulation import SimulatorCore, disturbance_schedule


def mpc_run(horizon: int, mode: str, solver: str, ticks: int, seed: int, runs: int) -> dict:
    """``runs`` identical closed-loop runs (deterministic); stats pooled and min of runs."""
    params = QuadrotorParams()
    pushes = disturbance_schedule(ticks, seed)
    all_ticks, all_qp_t, all_qp_n = [], [], []
    for _ in range(runs):
        MONITOR.sample()
        controller = MPCController(params, MPCConfig(horizon=horizon, mode=mode, solver=solver))
        controller.reset()  # tick 0 solved in the run, not answered with the priming's
        timed = TimedBackend(controller.backend)
        controller.backend = timed
        sim = SimulatorCore(params, np.zeros(STATE_DIM))
        tick, iters, conv, qp_t, qp_n = [], [], [], [], []
        for k in range(ticks):
            t0, n0 = timed.time, timed.calls
            out = controller.step(sim.state.copy(), k)
            tick.append(out.solve_time)
            iters.append(out.result.iterations if out.result else 0)
            conv.append(bool(out.result and out.result.converged))
            qp_t.append(timed.time - t0)
            qp_n.append(timed.calls - n0)
            sim.step(out.command)
            if k in pushes:
                sim.apply_disturbance(pushes[k])
        all_ticks.append(tick)
        all_qp_t.append(qp_t)
        all_qp_n.append(qp_n)
    tick, qp_t, qp_n = np.array(all_ticks), np.array(all_qp_t), np.array(all_qp_n)
    p = controller.problem
    return {
        "horizon": horizon,
        "mode": mode,
        "solver": MPCConfig(mode=mode, solver=solver).qp_solver,
        "ticks": ticks,
        "runs": runs,
        "n_variables": p.n_z,
        "n_constraints": p.n_eq + p.n_ineq,
        "tick_ms": stats(tick.ravel(), 1e3),
        "tick_ms_min_of_runs": stats(tick.min(axis=0), 1e3),
        "iterations": stats(iters),
        "converged_fraction": float(np.mean(conv)),
        "qp_calls_per_tick_mean": float(qp_n.mean()),
        "ms_per_qp": 1e3 * float(qp_t.sum() / max(qp_n.sum(), 1)),
        "ms_per_sqp_iteration": 1e3 * float(tick.sum() / max(qp_n.sum(), 1)),
        "qp_share_of_tick": float(qp_t.sum() / tick.sum()),
    }


def plan_run(horizon: int, solver: str, repeats: int, max_iterations: int) -> dict:
    config = PlanConfig(horizon=horizon, solver=solver)
    problem = build_plan_problem(config)
    z0 = problem.initial_guess("zero")
    settings = config.sqp
    if max_iterations:
        settings = replace(settings, max_iterations=max_iterations)
    walls, qp_times, statuses = [], [], set()
    MONITOR.sample()
    for _ in range(repeats):
        backend = make_backend(solver)
        t0 = time.perf_counter()
        r = solve_sqp(problem, z0, settings, backend)
        walls.append(time.perf_counter() - t0)
        qp_times.append(float(r.history_arrays()["qp_time"].sum()))
        statuses.add(r.status.value)
    walls = np.array(walls)
    x, _ = problem.split(r.z)
    return {
        "horizon": horizon,
        "solver": solver,
        "repeats": repeats,
        "max_iterations": settings.max_iterations,
        "n_variables": problem.n_z,
        "status": sorted(statuses),
        "iterations": r.iterations,
        "cost": r.cost,
        "violation": r.violation,
        "final_theta_rad": float(x[-1, 4]),
        "wall_s": stats(walls),
        "ms_per_sqp_iteration": 1e3 * float(np.median(walls)) / max(r.iterations, 1),
        "qp_share": float(np.mean(qp_times) / np.mean(walls)),
    }


def verdict(slope: float) -> str:
    if slope < 0.8:
        return "sub-linear (fixed per-call overhead dominates)"
    if slope <= 1.2:
        return "linear"
    return "super-linear"


def plot(mpc_rows, plan_rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.8))
    for mode, marker in (("sqp", "o"), ("rti", "s")):
        rows = [r for r in mpc_rows if r["mode"] == mode]
        h = [r["horizon"] for r in rows]
        a1.plot(h, [r["tick_ms"]["median"] for r in rows], marker + "-", label=f"{mode} median")
        a1.plot(
            h,
            [r["tick_ms_min_of_runs"]["p99"] for r in rows],
            marker + ":",
            label=f"{mode} p99 (min of runs)",
        )
        if mode == "sqp":
            a1.plot(h, [r["ms_per_sqp_iteration"] for r in rows], marker + "--", label="sqp / iter")
    h = np.array([r["horizon"] for r in mpc_rows if r["mode"] == "rti"], dtype=float)
    a1.plot(h, h / h[0] * 1.0, "k-", alpha=0.3, label="slope 1")
    a1.set_xscale("log")
    a1.set_yscale("log")
    a1.set_xlabel("MPC horizon H, steps")
    a1.set_ylabel("time per tick, ms")
    a1.set_title(f"MPC tick ({mpc_rows[0]['solver']})")
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=7)
    n = np.array([r["horizon"] for r in plan_rows], dtype=float)
    a2.plot(n, [r["wall_s"]["median"] for r in plan_rows], "o-", label="plan wall median, s")
    a2.plot(
        n,
        [r["ms_per_sqp_iteration"] * 1e-3 for r in plan_rows],
        "s--",
        label="per SQP iteration, s",
    )
    a2.plot(
        n, n / n[0] * plan_rows[0]["ms_per_sqp_iteration"] * 1e-3, "k-", alpha=0.3, label="slope 1"
    )
    for r in plan_rows:
        a2.annotate(
            f"{','.join(r['status'])}\n{r['iterations']} it",
            (r["horizon"], r["wall_s"]["median"]),
            fontsize=7,
        )
    a2.set_xscale("log")
    a2.set_yscale("log")
    a2.set_xlabel("plan horizon N, steps")
    a2.set_ylabel("time, s")
    a2.set_title(f"offline plan ({plan_rows[0]['solver']})")
    a2.grid(True, which="both", alpha=0.3)
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizons", type=int, nargs="+", default=[10, 25, 50, 100, 200])
    parser.add_argument("--plan-horizons", type=int, nargs="+", default=[50, 100, 200, 400])
    parser.add_argument("--ticks", type=int, default=100)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--runs", type=int, default=2, help="identical MPC runs per point")
    parser.add_argument("--solver", default=MPCConfig().solver, help="MPC QP solver")
    parser.add_argument("--plan-solver", default="active-set", help="offline plan QP solver")
    parser.add_argument("--repeats", type=int, default=5, help="plan repeats per N")
    parser.add_argument(
        "--plan-max-iterations", type=int, default=0, help="0: the planner's default cap"
    )
    parser.add_argument("--out", help="output folder (default runs/bench/bench_scaling)")
    args = parser.parse_args()
    out = output_dir(args.out, "bench_scaling")
    head = header_lines("bench_scaling", " ".join(["python -m bench.bench_scaling"] + sys.argv[1:]))
    monitor = MONITOR.start()

    mpc_rows = []
    for mode in ("sqp", "rti"):
        for h in args.horizons:
            print(f"MPC {mode} H={h} ...", flush=True)
            mpc_rows.append(mpc_run(h, mode, args.solver, args.ticks, args.seed, args.runs))
    plan_rows = []
    for n in args.plan_horizons:
        print(f"plan N={n} ...", flush=True)
        plan_rows.append(plan_run(n, args.plan_solver, args.repeats, args.plan_max_iterations))

    fits = {}
    notes = {}
    for mode in ("sqp", "rti"):
        rows = [r for r in mpc_rows if r["mode"] == mode]
        h = [r["horizon"] for r in rows]
        fits[f"MPC {mode}: tick median"] = loglog_slope(h, [r["tick_ms"]["median"] for r in rows])
        fits[f"MPC {mode}: tick p99 (min of runs)"] = loglog_slope(
            h, [r["tick_ms_min_of_runs"]["p99"] for r in rows]
        )
        fits[f"MPC {mode}: per QP"] = loglog_slope(h, [r["ms_per_qp"] for r in rows])
        fits[f"MPC {mode}: per SQP iteration (whole tick / QPs)"] = loglog_slope(
            h, [r["ms_per_sqp_iteration"] for r in rows]
        )
        if len(rows) >= 4:
            key = f"MPC {mode}: per QP, largest 3 horizons"
            fits[key] = loglog_slope(h[-3:], [r["ms_per_qp"] for r in rows[-3:]])
            notes[key] = "fixed per-call cost amortized"
    if mpc_rows and mpc_rows[0]["mode"] == "sqp":
        notes["MPC sqp: tick median"] = "includes the iteration count, which grows with H"
    n = [r["horizon"] for r in plan_rows]
    fits["plan: wall median"] = loglog_slope(n, [r["wall_s"]["median"] for r in plan_rows])
    notes["plan: wall median"] = "includes the iteration count (14 at N = 50, ~170-200 beyond)"
    big = [r for r in plan_rows if r["horizon"] >= 100]
    if len(big) >= 2:
        fits["plan: wall median, N >= 100"] = loglog_slope(
            [r["horizon"] for r in big], [r["wall_s"]["median"] for r in big]
        )
    fits["plan: per SQP iteration"] = loglog_slope(
        n, [r["ms_per_sqp_iteration"] for r in plan_rows]
    )

    plot(mpc_rows, plan_rows, out / "scaling_loglog.png")

    mrows = [
        [
            r["mode"],
            r["horizon"],
            r["n_variables"],
            fmt(r["tick_ms"]["median"], 2),
            fmt(r["tick_ms"]["p90"], 2),
            fmt(r["tick_ms"]["p99"], 2),
            fmt(r["tick_ms"]["max"], 2),
            fmt(r["tick_ms_min_of_runs"]["p99"], 2)
            + " / "
            + fmt(r["tick_ms_min_of_runs"]["max"], 2),
            f"{r['iterations']['median']:.0f} / {r['iterations']['max']:.0f}",
            f"{100 * r['converged_fraction']:.0f} %" if r["mode"] == "sqp" else "—",
            fmt(r["ms_per_qp"], 3),
            fmt(r["ms_per_sqp_iteration"], 3),
            f"{100 * r['qp_share_of_tick']:.0f} %",
        ]
        for r in mpc_rows
    ]
    prows = [
        [
            r["horizon"],
            r["n_variables"],
            ",".join(r["status"]),
            r["iterations"],
            fmt(r["cost"], 4),
            fmt(r["final_theta_rad"], 2),
            fmt(r["wall_s"]["median"], 3),
            fmt(r["wall_s"]["p90"], 3),
            fmt(r["ms_per_sqp_iteration"], 3),
            f"{100 * r['qp_share']:.0f} %",
        ]
        for r in plan_rows
    ]
    fit_rows = [[k, f"{v:.2f}", verdict(v), notes.get(k, "")] for k, v in fits.items()]
    head.append(monitor.line())
    md = head + [
        "",
        f"### MPC tick vs horizon ({args.solver}, first {args.ticks} steps of the scenario, "
        f"unit pushes seed {args.seed}, no wall-clock budget, {args.runs} identical runs: "
        "times pooled, and each tick's minimum over the runs to filter VM stalls)",
        "",
        table(
            [
                "mode",
                "H",
                "variables",
                "tick median ms",
                "p90 ms",
                "p99 ms",
                "max ms",
                "p99 / max ms, min of runs",
                "SQP iters median / max",
                "converged",
                "ms / QP",
                "ms / SQP iteration (whole tick)",
                "QP share",
            ],
            mrows,
        ),
        "",
        f"### Offline plan vs N ({args.plan_solver}, y = 0 start, {args.repeats} repeats, "
        f"iteration cap {plan_rows[0]['max_iterations']})",
        "",
        table(
            [
                "N",
                "variables",
                "status",
                "SQP iterations",
                "cost",
                "final θ rad",
                "median s",
                "p90 s",
                "ms / SQP iteration",
                "QP share",
            ],
            prows,
        ),
        "",
        "### Fitted log-log slopes (time ∝ size^slope)",
        "",
        table(["quantity", "slope", "growth", "note"], fit_rows),
        "",
        "Plot: `scaling_loglog.png`.",
    ]
    write_outputs(
        out,
        "bench_scaling",
        {
            "args": vars(args),
            "mpc": mpc_rows,
            "plan": plan_rows,
            "slopes": fits,
            "concurrent_processes": monitor.stop(),
        },
        "\n".join(md),
    )


if __name__ == "__main__":
    main()
