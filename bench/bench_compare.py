"""Our SQP against CasADi + Ipopt, both timed in the same run.

(a) Offline plan (N = 100, tuned weights, hard py >= 0, start y = 0): our
    SQP with each QP backend against Ipopt on the identical NLP (the same
    cost including its constant, the same constraints, the same start).
    The CasADi solver object is built once, outside the timed region; only
    the ``solver(...)`` call is timed.  For ours, the problem and the backend
    object are built outside the timed region as well; the QP workspace set-up
    (on the first QP) is inside, as Ipopt's symbolic analysis is inside its call.
(b) MPC tick over the report's 300-step scenario (with unit pushes, seed 3,
    and without): our full SQP and RTI with the persistent PIQP and OSQP
    workspaces, and a CasADi + Ipopt NMPC on the same horizon problem (H = 50,
    tuned weights, terminal weight Q, soft py >= 0 on steps 2..H with the
    same L1 + L2 penalty, thrust in [0, 10]), warm-started from its previous
    solution shifted by one step, one nlpsol object for all ticks (only the
    parameters x_init and the reference window change).  Every controller
    drives the same plant (``SimulatorCore``, same pushes, applied after the
    step from k to k+1 as in ``run_closed_loop``).  No wall-clock budget:
    ours stops at its tolerance or its SQP iteration cap, as in lockstep.

(c) Optionally (``--seed-sweep 0 1 ... 9``), the closed loop of our MPC and
    of the Ipopt NMPC for several push seeds: RMSE, min py, final theta.

    python -m bench.bench_compare [--repeats 10] [--steps 300] [--out DIR] [--result FILE]

The markdown goes to ``--out`` and to the result file, by default
docs/results/bench_compare.md (docs/results/bench_compare_seed_sweep.md for a run of
the seed sweep alone).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

from bench.casadi_models import FatropNMPC, IpoptNMPC, build_ipopt_plan
from bench.common import (
    MONITOR,
    RESULTS,
    TimedBackend,
    fmt,
    header_lines,
    output_dir,
    stats,
    table,
    write_outputs,
)
from quad2d_mpc.closed_loop import loop_metrics, run_closed_loop
from quad2d_mpc.compiled import warm_up
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.planner import PlanConfig, build_plan_problem, plan_backend
from quad2d_mpc.reference import loop_reference
from quad2d_mpc.sqp import solve_sqp
from quad2d_sim.model import CONTROL_DIM, STATE_DIM, QuadrotorParams
from quad2d_sim.simulation import SimulatorCore, disturbance_schedule

PLAN_BACKENDS = ("osqp", "osqp-persistent", "piqp-persistent", "active-set")
GN, CURVED, EXACT = "gauss-newton", "theta-curvature", "exact"
MPC_CONFIGS = (  # (mode, QP solver, SQP Hessian); OSQP rows left out (slowest, not a default)
    ("sqp", "active-set", EXACT),
    ("sqp", "piqp-persistent", EXACT),
    ("sqp", "active-set", GN),
    ("sqp", "active-set", CURVED),
    ("sqp", "piqp-persistent", GN),
    ("rti", "active-set", EXACT),
    ("rti", "piqp-persistent", EXACT),
    ("rti", "active-set", GN),
    ("rti", "piqp-persistent", GN),
)


def ours_label(mode: str, solver: str, hessian: str = GN) -> str:
    return f"ours {mode} + {solver}" + ("" if hessian == GN else f", {hessian}")


# ------------------------------------------------------------------ (a) offline plan
def bench_plan(repeats: int, horizon: int, ipopt_tols: list[float]) -> dict:
    problem = build_plan_problem(PlanConfig(horizon=horizon))
    z0 = problem.initial_guess("zero")
    warm_up()  # numba's compile (or cache load), untimed like CasADi's build
    settings = PlanConfig().sqp
    rows = []
    plan_configs = [(name, GN, settings.indefinite) for name in PLAN_BACKENDS]
    plan_configs += [(name, EXACT, "shift") for name in ("active-set", "piqp-persistent")]
    plan_configs += [("active-set", EXACT, "gauss-newton")]
    for name, hessian, indefinite in plan_configs:
        MONITOR.sample()
        walls, split = [], []
        run_settings = replace(settings, hessian=hessian, indefinite=indefinite)
        for _ in range(repeats):
            backend = plan_backend(name)
            t0 = time.perf_counter()
            r = solve_sqp(problem, z0, run_settings, backend)
            walls.append(time.perf_counter() - t0)
            h = r.history_arrays()
            split.append(
                [h["assembly_time"].sum(), h["qp_time"].sum(), h["line_search_time"].sum()]
            )
        split = np.mean(split, axis=0)
        qp_iters = r.history_arrays()["qp_iterations"]
        rows.append(
            {
                "solver": f"ours SQP + {name}"
                + ("" if hessian == GN else f", {hessian}")
                + (
                    f" after {run_settings.gauss_newton_start} Gauss-Newton"
                    if hessian != GN and run_settings.gauss_newton_start
                    else ""
                )
                + (f", indefinite: {indefinite}" if hessian != GN else ""),
                "status": r.status.value,
                "iterations": r.iterations,
                "cost": r.cost,
                "violation": r.violation,
                "wall_s": stats(walls),
                "assembly_s": float(split[0]),
                "qp_s": float(split[1]),
                "line_search_s": float(split[2]),
                "per_iteration_ms": 1e3 * float(np.median(walls)) / max(r.iterations, 1),
                "qp_per_iteration_ms": 1e3 * float(split[1]) / max(r.iterations, 1),
                "qp_inner_iterations_median": float(np.median(qp_iters)) if qp_iters.size else None,
            }
        )
    for tol in ipopt_tols:
        MONITOR.sample()
        t_build = time.perf_counter()
        solver, lbx, ubx = build_ipopt_plan(problem, tol)
        build = time.perf_counter() - t_build
        walls, ipopt_walls = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = solver(x0=z0[: problem.n_y], lbx=lbx, ubx=ubx, lbg=0, ubg=0)
            walls.append(time.perf_counter() - t0)
            st = solver.stats()
            ipopt_walls.append(st.get("t_wall_total", np.nan))
        z = np.asarray(res["x"]).ravel()
        fn_keys = [k for k in st if k.startswith("t_wall_nlp_")]
        rows.append(
            {
                "solver": f"CasADi + Ipopt (tol {tol:g})",
                "status": st["return_status"],
                "iterations": int(st["iter_count"]),
                "cost": float(res["f"]),
                "cost_by_our_function": problem.cost(z),
                "violation": problem.violation(z),
                "wall_s": stats(walls),
                "build_s_untimed": build,
                "ipopt_t_wall_total_median_s": float(np.median(ipopt_walls)),
                "nlp_function_eval_s": float(sum(st[k] for k in fn_keys)),
                "per_iteration_ms": 1e3 * float(np.median(walls)) / max(st["iter_count"], 1),
            }
        )
    ours = [r for r in rows if r["solver"].startswith("ours")]
    ipopt = [r for r in rows if r["solver"].startswith("CasADi")]
    ref = ipopt[0]
    # the fastest of ours that reaches Ipopt's optimum (from y = 0 the exact Hessian's
    # globalization can end in the other local minimum, theta ~ 3.7)
    at_optimum = [r for r in ours if abs(r["cost"] - ref["cost"]) <= 1e-3 * abs(ref["cost"])]
    best = min(at_optimum or ours, key=lambda r: r["wall_s"]["median"])
    summary = {
        "best_ours": best["solver"],
        "best_ours_median_s": best["wall_s"]["median"],
        "ipopt_reference": ref["solver"],
        "ipopt_median_s": ref["wall_s"]["median"],
        "ratio_ours_over_ipopt": best["wall_s"]["median"] / ref["wall_s"]["median"],
        "ratios_vs_each_ipopt": {
            r["solver"]: best["wall_s"]["median"] / r["wall_s"]["median"] for r in ipopt
        },
        "cost_rel_diff_vs_ipopt": abs(best["cost"] - ref["cost"]) / abs(ref["cost"]),
    }
    return {"horizon": horizon, "repeats": repeats, "rows": rows, "summary": summary}


def plan_markdown(p: dict) -> str:
    rows = []
    for r in p["rows"]:
        w = r["wall_s"]
        rows.append(
            [
                r["solver"],
                r["status"],
                r["iterations"],
                fmt(r["cost"], 6),
                fmt(w["median"], 3),
                fmt(w["p90"], 3),
                fmt(w["max"], 3),
                fmt(r["per_iteration_ms"], 2),
                fmt(r.get("qp_s"), 3),
            ]
        )
    s = p["summary"]
    lines = [
        f"### (a) Offline plan, N = {p['horizon']}, tuned weights, hard py >= 0, "
        f"start y = 0, {p['repeats']} repeats each",
        "",
        table(
            [
                "solver",
                "status",
                "iterations",
                "final cost",
                "median s",
                "p90 s",
                "max s",
                "ms / iteration",
                "QP solve s",
            ],
            rows,
        ),
        "",
        f"Best of ours: {s['best_ours']} at {s['best_ours_median_s']:.3f} s median; "
        f"{s['ipopt_reference']} at {s['ipopt_median_s']:.3f} s median: "
        f"ratio ours / Ipopt = **{s['ratio_ours_over_ipopt']:.2f}** "
        f"(bar: <= 1.5; "
        + ", ".join(f"vs {k}: {v:.2f}" for k, v in s["ratios_vs_each_ipopt"].items())
        + f"). Cost difference {100 * s['cost_rel_diff_vs_ipopt']:.2e} % (bar: 0.1 %).",
        "",
        "Ipopt: the nlpsol object is built once outside the timed region (build time "
        + ", ".join(f"{r['build_s_untimed']:.2f} s" for r in p["rows"] if "build_s_untimed" in r)
        + "); only the solve call is timed.  Ipopt's own t_wall_total (median): "
        + ", ".join(
            f"{r['ipopt_t_wall_total_median_s']:.3f} s"
            for r in p["rows"]
            if "ipopt_t_wall_total_median_s" in r
        )
        + ".  Ours: problem and backend objects built outside, QP workspace set-up inside.",
    ]
    return "\n".join(lines)


# ------------------------------------------------------------------- (b) MPC tick
def _closed_loop(tick, params: QuadrotorParams, steps: int, pushes: dict) -> dict:
    """Drive SimulatorCore from x0 = 0 with ``tick(x, k) -> (command, record)``."""
    sim = SimulatorCore(params, np.zeros(STATE_DIM))
    xs = np.zeros((steps + 1, STATE_DIM))
    us = np.zeros((steps, CONTROL_DIM))
    records = []
    xs[0] = sim.state
    for k in range(steps):
        u, rec = tick(sim.state.copy(), k)
        us[k] = u
        records.append(rec)
        sim.step(u)
        if k in pushes:
            sim.apply_disturbance(pushes[k])
        xs[k + 1] = sim.state
    x_ref = loop_reference(0, steps + 1, "repeat")
    metrics = loop_metrics(xs, us, x_ref, (params.thrust_min, params.thrust_max))
    arrays = {key: np.array([r[key] for r in records]) for key in records[0] if key != "command"}
    return {"a": arrays, "records": records, "metrics": metrics, "x": xs}


def _repeated(make_tick, params, steps: int, pushes: dict, repeats: int, time_key: str) -> dict:
    """``repeats`` fresh closed-loop runs; tick statistics pooled and per-tick minimum.

    Every controller here is deterministic, so each run repeats the same
    ticks; the minimum over the runs of each tick's time filters the VM's
    stalls out (the same iterations, the cheapest execution seen).
    """
    runs = []
    for _ in range(repeats):
        MONITOR.sample()
        runs.append(_closed_loop(make_tick(), params, steps, pushes))
    t = np.vstack([r["a"][time_key] for r in runs])  # (repeats, steps) s
    it = np.vstack([r["a"]["iterations"] for r in runs])
    return {
        "runs": runs,
        "times": t,
        "summary": {
            "repeats": repeats,
            "tick_ms": stats(t.ravel(), 1e3),
            "tick_ms_per_run_p99": [float(np.percentile(row, 99) * 1e3) for row in t],
            "tick_ms_min_of_repeats": stats(t.min(axis=0), 1e3),
            "iterations": stats(it[0]),
            "identical_across_repeats": bool(
                np.all(it == it[0])
                and max(np.max(np.abs(r["x"] - runs[0]["x"])) for r in runs) == 0
            ),
            "tick_times_ms": (t[0] * 1e3).tolist(),
            **runs[0]["metrics"],
        },
    }


def run_ours(mode: str, solver: str, hessian: str, steps: int, pushes: dict, repeats: int) -> dict:
    params = QuadrotorParams()
    config = MPCConfig(mode=mode, solver=solver)
    config = replace(config, sqp=replace(config.sqp, hessian=hessian))

    def make_tick():
        controller = MPCController(params, config)
        controller.reset()  # tick 0 solved in the run, as the Ipopt NMPC's (not the priming's)
        timed = TimedBackend(controller.backend)
        controller.backend = timed

        def tick(x, k):
            t_qp, n_qp, it_qp = timed.time, timed.calls, timed.qp_iterations
            out = controller.step(x, k)
            r = out.result
            h = r.history_arrays() if r is not None and r.history else None
            return out.command, {
                "tick": out.solve_time,
                "iterations": r.iterations if r else 0,
                "converged": bool(r and r.converged),
                "fallback": out.fallback,
                "qp_time": timed.time - t_qp,
                "qp_calls": timed.calls - n_qp,
                "qp_inner_iterations": timed.qp_iterations - it_qp,
                "assembly_time": float(h["assembly_time"].sum()) if h else 0.0,
                "line_search_time": float(h["line_search_time"].sum()) if h else 0.0,
            }

        return tick

    rep = _repeated(make_tick, params, steps, pushes, repeats, "tick")
    a = {
        k: np.concatenate([r["a"][k] for r in rep["runs"]]).astype(float)
        for k in rep["runs"][0]["a"]
    }
    qp_calls = a["qp_calls"].sum()
    return {
        "controller": ours_label(mode, solver, hessian),
        **rep["summary"],
        "converged_fraction": float(rep["runs"][0]["a"]["converged"].mean()),
        "fallbacks": int(rep["runs"][0]["a"]["fallback"].sum()),
        "qp_ms_per_qp_mean": 1e3 * a["qp_time"].sum() / max(qp_calls, 1),
        "qp_calls_per_tick_mean": float(a["qp_calls"].mean()),
        "qp_inner_iterations_per_qp_mean": float(a["qp_inner_iterations"].sum() / max(qp_calls, 1)),
        "split_mean_ms": {
            "tick": 1e3 * float(a["tick"].mean()),
            "qp_solve": 1e3 * float(a["qp_time"].mean()),
            "qp_assembly": 1e3 * float(a["assembly_time"].mean()),
            "line_search": 1e3 * float(a["line_search_time"].mean()),
            "other_python": 1e3
            * float((a["tick"] - a["qp_time"] - a["assembly_time"] - a["line_search_time"]).mean()),
        },
    }


def run_ipopt(nmpc: IpoptNMPC, steps: int, pushes: dict, label: str, repeats: int) -> dict:
    def make_tick():
        nmpc.reset()

        def tick(x, k):
            r = nmpc.step(x, k)
            return r["command"], r

        return tick

    rep = _repeated(make_tick, nmpc.params, steps, pushes, repeats, "tick_time")
    a = {
        k: np.concatenate([r["a"][k] for r in rep["runs"]])
        for k in ("tick_time", "solve_call_time", "ipopt_wall", "function_eval", "iterations")
    }
    statuses: dict[str, int] = {}
    for r in rep["runs"][0]["records"]:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    return {
        "controller": label,
        **rep["summary"],
        "converged_fraction": float(rep["runs"][0]["a"]["success"].mean()),
        "ms_per_ipopt_iteration": 1e3
        * float(a["solve_call_time"].sum() / max(a["iterations"].sum(), 1)),
        "split_mean_ms": {
            "tick": 1e3 * float(a["tick_time"].mean()),
            "solve_call": 1e3 * float(a["solve_call_time"].mean()),
            "ipopt_t_wall_total": 1e3 * float(a["ipopt_wall"].mean()),
            "nlp_function_evals": 1e3 * float(a["function_eval"].mean()),
        },
        "statuses": statuses,
    }


def bench_mpc(steps: int, seed: int, ipopt_tol: float, warm_duals: bool, repeats: int) -> dict:
    params = QuadrotorParams()
    mpc = MPCConfig()
    t0 = time.perf_counter()
    variants = [("CasADi + Ipopt NMPC (primal warm start)", False)]
    if warm_duals:
        variants.append(("CasADi + Ipopt NMPC (primal + dual warm start)", True))
    nmpcs = [(label, IpoptNMPC(mpc, params, ipopt_tol, wd)) for label, wd in variants]
    nmpcs.append(("CasADi + Fatrop NMPC (primal warm start)", FatropNMPC(mpc, params, ipopt_tol)))
    build = time.perf_counter() - t0
    scenarios = []
    for name, short, pushes in (
        ("no pushes", "none", {}),
        (f"U(-1,1) every 25 steps, seed {seed}", f"seed {seed}", disturbance_schedule(steps, seed)),
    ):
        print(f"  scenario: {name}", flush=True)
        rows = []
        for mode, solver, hessian in MPC_CONFIGS:
            print(f"    {ours_label(mode, solver, hessian)}", flush=True)
            rows.append(run_ours(mode, solver, hessian, steps, pushes, repeats))
        for label, n in nmpcs:
            print(f"    {label}", flush=True)
            rows.append(run_ipopt(n, steps, pushes, label, repeats))
        ipopt = rows[len(MPC_CONFIGS)]
        fatrop = rows[-1]
        for r in rows[: len(MPC_CONFIGS)]:
            raw = ipopt["tick_ms"]["p99"] / r["tick_ms"]["p99"]
            filt = ipopt["tick_ms_min_of_repeats"]["p99"] / r["tick_ms_min_of_repeats"]["p99"]
            r["ipopt_p99_over_ours_p99"] = raw
            r["ipopt_p99_over_ours_p99_min_of_repeats"] = filt
            r["at_least_2x_faster_at_p99"] = bool(raw >= 2.0)
            r["fatrop_p99_over_ours_p99_min_of_repeats"] = (
                fatrop["tick_ms_min_of_repeats"]["p99"] / r["tick_ms_min_of_repeats"]["p99"]
            )
        scenarios.append({"pushes": name, "short": short, "rows": rows})
    return {
        "steps": steps,
        "horizon": mpc.horizon,
        "repeats": repeats,
        "ipopt_tol": ipopt_tol,
        "ipopt_build_s_untimed": build,
        "our_settings": {
            "max_sqp_iterations": mpc.sqp.max_iterations,
            "tolerance": mpc.sqp.tolerance,
            "step_tolerance": mpc.sqp.step_tolerance,
            "time_budget": None,
        },
        "scenarios": scenarios,
    }


def seed_sweep(
    seeds: list[int], steps: int, ipopt_tol: float, max_iterations: int | None = None
) -> dict:
    """Closed-loop figures of our MPC and the Ipopt NMPC on the same pushes, per seed.

    Both solve the same horizon problem at every tick; when both converge,
    the closed loops can only differ by the solvers' tolerances, so equal
    figures say the spread over seeds is the formulation's, not our solver's.
    """
    params = QuadrotorParams()
    nmpc = IpoptNMPC(MPCConfig(), params, ipopt_tol, False)
    ours_config = MPCConfig()
    if max_iterations is not None:  # ours with another SQP cap (Ipopt keeps its own, 3000)
        ours_config = replace(
            ours_config, sqp=replace(ours_config.sqp, max_iterations=max_iterations)
        )
    rows = []
    for seed in seeds:
        print(f"  seed {seed}", flush=True)
        pushes = disturbance_schedule(steps, seed)
        controller = MPCController(params, ours_config)
        ours = run_closed_loop(controller, np.zeros(STATE_DIM), steps, pushes)
        nmpc.reset()

        def tick(x, k):
            r = nmpc.step(x, k)
            return r["command"], r

        ipopt = _closed_loop(tick, params, steps, pushes)
        m_ours = loop_metrics(ours.x, ours.u, ours.x_ref, (params.thrust_min, params.thrust_max))
        keys = ("rmse_m", "min_py_m", "final_theta_rad")
        rows.append(
            {
                "seed": seed,
                "ours": {k: m_ours[k] for k in keys},
                "ipopt": {k: ipopt["metrics"][k] for k in keys},
                "ours_converged_fraction": float(ours.converged.mean()),
                "ipopt_success_fraction": float(ipopt["a"]["success"].mean()),
                "max_state_difference": float(np.max(np.abs(ours.x - ipopt["x"]))),
            }
        )
    return {
        "steps": steps,
        "ipopt_tol": ipopt_tol,
        "ours_max_sqp_iterations": ours_config.sqp.max_iterations,
        "rows": rows,
    }


def seed_sweep_markdown(s: dict) -> str:
    cells = [
        [
            r["seed"],
            fmt(r["ours"]["rmse_m"], 3),
            fmt(r["ipopt"]["rmse_m"], 3),
            f"{r['ours']['rmse_m'] - r['ipopt']['rmse_m']:+.4f}",
            fmt(r["ours"]["min_py_m"], 3),
            fmt(r["ipopt"]["min_py_m"], 3),
            fmt(r["ours"]["final_theta_rad"], 2),
            fmt(r["ipopt"]["final_theta_rad"], 2),
            f"{100 * r['ours_converged_fraction']:.0f} % / "
            f"{100 * r['ipopt_success_fraction']:.0f} %",
            f"{r['max_state_difference']:.2g}",
        ]
        for r in s["rows"]
    ]
    return "\n".join(
        [
            f"### (c) Closed loop per push seed, ours (MPC defaults, SQP cap "
            f"{s.get('ours_max_sqp_iterations', 30)}) vs CasADi + Ipopt NMPC "
            f"(tol {s['ipopt_tol']:g}), {s['steps']} steps, U(-1, 1) pushes every 25 steps",
            "",
            table(
                [
                    "seed",
                    "RMSE ours m",
                    "RMSE Ipopt m",
                    "ours - Ipopt m",
                    "min py ours m",
                    "min py Ipopt m",
                    "final θ ours",
                    "final θ Ipopt",
                    "converged ours / Ipopt",
                    "max |x_ours - x_ipopt|",
                ],
                cells,
            ),
        ]
    )


def mpc_markdown(m: dict) -> str:
    lines = [
        f"### (b) MPC tick, H = {m['horizon']}, {m['steps']} steps, x0 = 0, "
        f"no wall-clock budget (ours: tolerance {m['our_settings']['tolerance']:g} "
        f"or {m['our_settings']['max_sqp_iterations']} SQP iterations; Ipopt tol "
        f"{m['ipopt_tol']:g}, exact Hessian, MUMPS), {m['repeats']} runs of each",
        "",
        "Tick times pooled over all runs (raw, includes the VM's stalls), and the p99 / max "
        "of each tick's minimum over the runs (every controller is deterministic: each run "
        "repeats the same ticks, so the minimum filters the stalls out).  Iterations, "
        "convergence and the closed-loop figures are the first run's.",
        "",
    ]
    header = [
        "controller",
        "tick median ms",
        "p90 ms",
        "p99 ms",
        "max ms",
        "p99 / max ms, min of runs",
        "iters median / p99 / max",
        "converged",
        "RMSE m",
        "min py m",
        "final θ rad",
        "Ipopt p99 / ours p99 (raw; min of runs)",
        "Fatrop p99 / ours p99 (min of runs)",
    ]
    for sc in m["scenarios"]:
        rows = []
        for r in sc["rows"]:
            t, it, tm = r["tick_ms"], r["iterations"], r["tick_ms_min_of_repeats"]
            ratio = r.get("ipopt_p99_over_ours_p99")
            ratio_cell = "—"
            if ratio is not None:
                filt = r["ipopt_p99_over_ours_p99_min_of_repeats"]
                ratio_cell = f"{ratio:.2f}; {filt:.2f} ({'≥ 2×' if ratio >= 2 else '< 2×'})"
            fatrop_ratio = r.get("fatrop_p99_over_ours_p99_min_of_repeats")
            fatrop_cell = "—" if fatrop_ratio is None else f"{fatrop_ratio:.2f}"
            rows.append(
                [
                    r["controller"],
                    fmt(t["median"], 2),
                    fmt(t["p90"], 2),
                    fmt(t["p99"], 2),
                    fmt(t["max"], 2),
                    f"{fmt(tm['p99'], 2)} / {fmt(tm['max'], 2)}",
                    f"{it['median']:.0f} / {it['p99']:.0f} / {it['max']:.0f}",
                    f"{100 * r['converged_fraction']:.0f} %",
                    fmt(r["rmse_m"], 3),
                    fmt(r["min_py_m"], 3),
                    fmt(r["final_theta_rad"], 2),
                    ratio_cell,
                    fatrop_cell,
                ]
            )
        lines += [f"**Pushes: {sc['pushes']}**", "", table(header, rows), ""]
    rows = []
    for sc in m["scenarios"]:
        for r in sc["rows"]:
            s = r["split_mean_ms"]
            if "qp_solve" in s:
                rows.append(
                    [
                        sc["short"],
                        r["controller"],
                        fmt(s["tick"], 2),
                        fmt(r["qp_calls_per_tick_mean"], 1),
                        fmt(r["qp_ms_per_qp_mean"], 3),
                        fmt(r["qp_inner_iterations_per_qp_mean"], 1),
                        fmt(s["qp_solve"], 2),
                        fmt(s["qp_assembly"], 2),
                        fmt(s["line_search"], 2),
                        fmt(s["other_python"], 2),
                    ]
                )
            else:
                rows.append(
                    [
                        sc["short"],
                        r["controller"],
                        fmt(s["tick"], 2),
                        f"{r['iterations']['mean']:.1f} Ipopt it.",
                        f"{r['ms_per_ipopt_iteration']:.3f} / Ipopt it.",
                        "—",
                        f"solve call {s['solve_call']:.2f} (Ipopt t_wall_total "
                        f"{s['ipopt_t_wall_total']:.2f})",
                        f"NLP function evals {s['nlp_function_evals']:.2f}",
                        "—",
                        f"{s['tick'] - s['solve_call']:.2f} (shift, extraction)",
                    ]
                )
    lines += [
        "**Where the tick time goes (means per tick over all runs, ms)**",
        "",
        table(
            [
                "pushes",
                "controller",
                "tick mean",
                "QPs / tick",
                "ms / QP",
                "QP solver iters / QP",
                "QP solve",
                "QP assembly",
                "line search",
                "rest (Python: warm start, filter, KKT check, bookkeeping)",
            ],
            rows,
        ),
        "",
        f"Ipopt: nlpsol objects built once before the runs ({m['ipopt_build_s_untimed']:.2f} s, "
        "untimed); per tick only the parameters (x_init, reference window), the shifted "
        "warm start and the bounds are passed.  Its tick time includes the warm-start shift "
        "and result extraction (as ours includes everything inside MPCController.step).",
    ]
    same = all(r["identical_across_repeats"] for sc in m["scenarios"] for r in sc["rows"])
    lines.append(
        "Runs identical across repeats (iterations and trajectory): "
        + ("yes, all." if same else "NO for some rows (see JSON).")
    )
    return "\n".join(lines)


# The performance bars (docs/benchmarks.md): (name, target, unit, "max" when the measured
# value must not exceed the target, "min" when it must reach it).
BAR_TARGETS = {
    "full-SQP tick p99": (5.0, "ms", "max"),
    "RTI tick p99": (2.0, "ms", "max"),
    "full SQP converged ticks": (99.0, "%", "min"),
    "Ipopt p99 / full-SQP p99": (2.0, "x", "min"),
    "RTI RMSE over full-SQP RMSE": (105.0, "%", "max"),
    "Fatrop p99 / full-SQP p99": (1.0, "x", "min"),  # reported; 1 = as fast
    "plan wall time / Ipopt": (1.0, "x", "max"),
    "plan cost difference vs Ipopt": (0.1, "%", "max"),
}


def _bar(name: str, measured: float, where: str) -> dict:
    target, unit, sense = BAR_TARGETS[name]
    met = measured <= target if sense == "max" else measured >= target
    # how far off, as a factor of the target (> 1 means missed)
    off = measured / target if sense == "max" else target / max(measured, 1e-12)
    return {
        "bar": name,
        "where": where,
        "target": target,
        "unit": unit,
        "sense": sense,
        "measured": measured,
        "met": bool(met),
        "factor": off,
    }


def bars(data: dict) -> list[dict]:
    """Every bar the data of this run can decide, measured against its target.

    Tick p99s are the per-tick minimum over the repeats (the same iterations
    executed with the VM's stalls filtered out); both the full SQP and the
    RTI rows are the MPC's default backends (``solver: auto``).
    """
    out = []
    default = {mode: MPCConfig(mode=mode).qp_solver for mode in ("sqp", "rti")}
    hessian = MPCConfig().sqp.hessian
    for sc in data.get("mpc", {}).get("scenarios", []):
        rows = {r["controller"]: r for r in sc["rows"]}
        sqp = rows[ours_label("sqp", default["sqp"], hessian)]
        rti = rows[ours_label("rti", default["rti"], hessian)]
        curved = rows.get(ours_label("sqp", default["sqp"], CURVED))
        ipopt = next(r for r in sc["rows"] if r["controller"].startswith("CasADi + Ipopt"))
        fatrop = next(r for r in sc["rows"] if r["controller"].startswith("CasADi + Fatrop"))
        where = f"MPC, pushes {sc['short']}"
        out += [
            _bar("full-SQP tick p99", sqp["tick_ms_min_of_repeats"]["p99"], where),
            _bar("RTI tick p99", rti["tick_ms_min_of_repeats"]["p99"], where),
            _bar("full SQP converged ticks", 100 * sqp["converged_fraction"], where),
            _bar(
                "Ipopt p99 / full-SQP p99",
                ipopt["tick_ms_min_of_repeats"]["p99"] / sqp["tick_ms_min_of_repeats"]["p99"],
                where,
            ),
            _bar("RTI RMSE over full-SQP RMSE", 100 * rti["rmse_m"] / sqp["rmse_m"], where),
            _bar(
                "Fatrop p99 / full-SQP p99",
                fatrop["tick_ms_min_of_repeats"]["p99"] / sqp["tick_ms_min_of_repeats"]["p99"],
                where,
            ),
        ]
        if curved is not None:  # the same bars for the option, beside the default
            out += [
                _bar(
                    "full-SQP tick p99",
                    curved["tick_ms_min_of_repeats"]["p99"],
                    where + ", θ-curv.",
                ),
                _bar(
                    "full SQP converged ticks",
                    100 * curved["converged_fraction"],
                    where + ", θ-curv.",
                ),
            ]
    if "plan" in data:
        s = data["plan"]["summary"]
        where = f"plan N = {data['plan']['horizon']} ({s['best_ours']})"
        out += [
            _bar("plan wall time / Ipopt", s["ratio_ours_over_ipopt"], where),
            _bar("plan cost difference vs Ipopt", 100 * s["cost_rel_diff_vs_ipopt"], where),
        ]
    return out


def bars_markdown(rows: list[dict]) -> str:
    cells = [
        [
            r["bar"],
            r["where"],
            f"{'<=' if r['sense'] == 'max' else '>='} {r['target']:g} {r['unit']}",
            f"{r['measured']:.3g} {r['unit']}",
            "met" if r["met"] else f"**missed** ({r['factor']:.2f}x off)",
        ]
        for r in rows
    ]
    return "\n".join(
        [
            "### Bars",
            "",
            table(["bar", "where", "target", "measured", "verdict"], cells),
            "",
            "`x off` = measured / target for an upper bar, target / measured for a lower one. "
            "The DDS round-trip bar is measured by `python -m bench.bench_dds`.",
        ]
    )


def plot_ticks(m: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(m["scenarios"]), figsize=(12, 4.5), sharey=True)
    for ax, sc in zip(np.atleast_1d(axes), m["scenarios"]):
        for r in sc["rows"]:
            t = np.sort(r["tick_times_ms"])
            ax.plot(t, np.arange(1, t.size + 1) / t.size, label=r["controller"])
        ax.set_xscale("log")
        ax.set_xlabel("tick time, ms")
        ax.set_title(sc["pushes"])
        ax.grid(True, which="both", alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("fraction of ticks ≤ t")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10, help="offline plan repeats (>= 10)")
    parser.add_argument("-N", "--horizon", type=int, default=100, help="offline plan N")
    parser.add_argument("--steps", type=int, default=300, help="closed-loop steps")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument(
        "--plan-ipopt-tol",
        type=float,
        nargs="+",
        default=[1e-8, 1e-4],
        help="Ipopt tol for the plan rows (the first is the reference of the ratio)",
    )
    parser.add_argument("--mpc-ipopt-tol", type=float, default=1e-4)
    parser.add_argument(
        "--sweep-max-sqp-iterations", type=int, default=None,
        help="--seed-sweep: our MPC's SQP cap (default: the MPC's)",
    )  # fmt: skip
    parser.add_argument("--mpc-repeats", type=int, default=3, help="closed-loop runs of each")
    parser.add_argument(
        "--no-dual-warm-start",
        action="store_true",
        help="skip the Ipopt NMPC variant warm-started with shifted multipliers",
    )
    parser.add_argument(
        "--seed-sweep",
        type=int,
        nargs="*",
        default=[],
        help="also run ours and the Ipopt NMPC closed loop for these push seeds",
    )
    parser.add_argument("--skip-plan", action="store_true")
    parser.add_argument("--skip-mpc", action="store_true")
    parser.add_argument("--out", help="output folder (default runs/bench/bench_compare)")
    parser.add_argument(
        "--result",
        default=None,
        help="result file (default docs/results/bench_compare.md, or "
        "docs/results/bench_compare_seed_sweep.md for the seed sweep alone; '' for none)",
    )
    args = parser.parse_args()
    if args.result is None:
        alone = args.skip_plan and args.skip_mpc and args.seed_sweep
        name = "bench_compare_seed_sweep" if alone else "bench_compare"
        args.result = str(RESULTS / f"{name}.md")
    out = output_dir(args.out, "bench_compare")
    data: dict = {"args": vars(args)}
    parts = header_lines(
        "bench_compare", "python -m bench." + " ".join(["bench_compare"] + sys.argv[1:])
    )
    monitor = MONITOR.start()
    n_head = len(parts)
    parts.append("")
    if not args.skip_plan:
        print("(a) offline plan ...", flush=True)
        data["plan"] = bench_plan(args.repeats, args.horizon, args.plan_ipopt_tol)
        parts += [plan_markdown(data["plan"]), ""]
    if not args.skip_mpc:
        print("(b) MPC tick ...", flush=True)
        data["mpc"] = bench_mpc(
            args.steps, args.seed, args.mpc_ipopt_tol, not args.no_dual_warm_start, args.mpc_repeats
        )
        parts += [mpc_markdown(data["mpc"]), ""]
        plot_ticks(data["mpc"], out / "tick_time_cdf.png")
        parts.append("Plot: `tick_time_cdf.png` in `--out` (CDF of tick times, log x).")
    if args.seed_sweep:
        print("(c) seed sweep ...", flush=True)
        data["seed_sweep"] = seed_sweep(
            args.seed_sweep, args.steps, args.mpc_ipopt_tol, args.sweep_max_sqp_iterations
        )
        parts += [seed_sweep_markdown(data["seed_sweep"]), ""]
    data["bars"] = bars(data)
    if data["bars"]:
        parts += [bars_markdown(data["bars"]), ""]
    parts.insert(n_head, monitor.line())
    data["concurrent_processes"] = monitor.stop()
    write_outputs(out, "bench_compare", data, "\n".join(parts), result=args.result)


if __name__ == "__main__":
    main()
