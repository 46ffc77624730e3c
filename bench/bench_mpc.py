"""MPC tick benchmark over the report's scenario (300 steps, lockstep-style).

Full SQP (``sqp``) and the real-time iteration (``rti``, one QP per tick),
warm-started from the shifted previous solution, iteration cap as in lockstep
(no wall-clock budget, so the numbers show the real cost).
Back to back by default; ``--period-ms 40`` starts each tick one period after the
last one started, sleeping between them as the 25 Hz loop does (a tick after an
idle wait costs more on this VM: docs/benchmarks.md, "Back to back, or paced like the loop").
Prints tick median / p99 / max, SQP iterations per tick, the converged
fraction and the closed-loop figures, without and with unit pushes.

    python bench/bench_mpc.py [--seed 3] [--solver osqp-persistent] [--plain] [--period-ms 40]
        [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import numpy as np

from bench.bench_plan import machine
from quad2d_mpc.closed_loop import loop_metrics, run_closed_loop
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.sqp import Indefinite
from quad2d_sim.model import QuadrotorParams
from quad2d_sim.simulation import disturbance_schedule


def run(
    mode: str,
    solver: str,
    seed: int | None,
    steps: int,
    max_iterations: int,
    plain: bool = False,
    indefinite: str | None = None,
    period: float = 0.0,
) -> dict:
    params = QuadrotorParams()
    config = replace(MPCConfig.plain(mode) if plain else MPCConfig(mode=mode), solver=solver)
    sqp = replace(config.sqp, max_iterations=max_iterations)
    config = replace(config, sqp=replace(sqp, indefinite=indefinite or sqp.indefinite))
    controller = MPCController(params, config)
    controller.reset()  # tick 0 solved in the run, as the Ipopt NMPC's (not the priming's)
    if period > 0.0:
        pace(controller, period)
    pushes = disturbance_schedule(steps, seed) if seed is not None else None
    run = run_closed_loop(controller, np.zeros(6), steps, pushes)
    ms = run.solve_time * 1e3
    return {
        "mode": mode,
        "solver": solver,
        "pushes": "none" if seed is None else f"U(-1,1) every 25 steps, seed {seed}",
        "tick_median_ms": float(np.median(ms)),
        "tick_p99_ms": float(np.percentile(ms, 99)),
        "tick_max_ms": float(ms.max()),
        "sqp_iterations_median": float(np.median(run.sqp_iterations)),
        "sqp_iterations_p99": float(np.percentile(run.sqp_iterations, 99)),
        "converged_fraction": float(run.converged.mean()),
        "fallbacks": run.fallbacks,
        "period_ms": 1e3 * period,
        **loop_metrics(run.x, run.u, run.x_ref, (params.thrust_min, params.thrust_max)),
    }


def pace(controller: MPCController, period: float) -> None:
    """Start each of ``controller``'s ticks ``period`` s after the last one started."""
    step = controller.step
    next_start = time.perf_counter()

    def paced_step(x, k):
        nonlocal next_start
        wait = next_start - time.perf_counter()
        if wait > 0.0:
            time.sleep(wait)
        next_start = time.perf_counter() + period
        return step(x, k)

    controller.step = paced_step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--solver", default=MPCConfig().solver)
    parser.add_argument("--max-iterations", type=int, default=MPCConfig().sqp.max_iterations)
    parser.add_argument("--modes", nargs="+", default=["sqp", "rti"], choices=["sqp", "rti"])
    parser.add_argument(
        "--plain", action="store_true", help="the plain formulation (MPCConfig.plain())"
    )
    parser.add_argument(
        "--indefinite",
        choices=[i.value for i in Indefinite],
        help="SQPSettings.indefinite (default: the MPC's)",
    )
    parser.add_argument(
        "--period-ms", type=float, default=0.0,
        help="start a tick this long after the last one started (0: back to back)",
    )  # fmt: skip
    parser.add_argument("--json")
    args = parser.parse_args()
    rows = [
        run(
            mode,
            args.solver,
            s,
            args.steps,
            args.max_iterations,
            args.plain,
            args.indefinite,
            1e-3 * args.period_ms,
        )  # fmt: skip
        for mode in args.modes
        for s in (None, args.seed)
    ]
    print(f"machine: {machine()}")
    pacing = f"each tick {args.period_ms:g} ms after the last" if args.period_ms else "back to back"
    print(f"ticks: {pacing}")
    print(
        "| mode | pushes | tick median ms | p99 ms | max ms | SQP iters median / p99 | converged "
        "| RMSE m | RMSE per loop m | max abs theta err rad | final theta | min py m "
        "| thrust N |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        loops = " / ".join(f"{v:.3f}" for v in r["rmse_per_loop_m"])
        print(
            f"| {r['mode']} | {r['pushes']} | {r['tick_median_ms']:.1f} | {r['tick_p99_ms']:.1f} "
            f"| {r['tick_max_ms']:.1f} | {r['sqp_iterations_median']:.0f} / "
            f"{r['sqp_iterations_p99']:.0f} | {100 * r['converged_fraction']:.0f} % "
            f"| {r['rmse_m']:.3f} | {loops} | {r['max_abs_theta_error_rad']:.2f} "
            f"| {r['final_theta_rad']:.2f} | {r['min_py_m']:.3f} "
            f"| [{r['thrust_min_N']:.2f}, {r['thrust_max_N']:.2f}] |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine(), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
