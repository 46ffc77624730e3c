"""Robustness of the closed loop to pushes: success rate and recovery time.

The report's scenario (x0 = 0, 300 steps, a push every 25 steps), headless
and lockstep-style (pure library, as fast as the CPU allows), for every push
amplitude and seed.  A push is *recovered* when, by the step before the next
push, the distance to the reference is back within ``--recover-m`` of the
undisturbed closed-loop run's distance at that step (same controller, no
pushes: the reference has step corners the undisturbed run is 0.68 m RMSE
away from, so "near the reference" alone is the wrong yardstick); the
recovery time is the number of steps after the push from which it stays so.
A run *succeeds* when every push is recovered, py never goes below
``-ground_tol`` and every command is within the thrust bounds.

    python -m bench.robustness --seeds 100 --amplitudes 0.5 1 2 3 [--mode sqp|rti]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from pathlib import Path

import numpy as np

from bench.bench_plan import machine
from quad2d_mpc.closed_loop import run_closed_loop, tracking_rmse
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_sim.model import PX, PY, QuadrotorParams
from quad2d_sim.simulation import disturbance_schedule

STEPS, PERIOD = 300, 25


def closed_loop(mode: str, seed: int | None, amplitude: float):
    controller = MPCController(QuadrotorParams(), MPCConfig(mode=mode))
    pushes = None if seed is None else disturbance_schedule(STEPS, seed, amplitude, PERIOD)
    return run_closed_loop(controller, np.zeros(6), STEPS, pushes)


def evaluate(args) -> dict:
    mode, seed, amplitude, nominal_x, recover_m, ground_tol = args
    run = closed_loop(mode, seed, amplitude)
    # how much farther from the reference than the undisturbed run, m
    ref = run.x_ref[:, [PX, PY]]
    err = np.linalg.norm(run.x[:, [PX, PY]] - ref, axis=1)
    err_nominal = np.linalg.norm(nominal_x[:, [PX, PY]] - ref, axis=1)
    deviation = np.maximum(err - err_nominal, 0.0)
    recovery = []
    for push_step in range(0, STEPS, PERIOD):
        # states after the push up to the one before the next push
        window = deviation[push_step + 1 : min(push_step + 1 + PERIOD, STEPS + 1)]
        if window[-1] >= recover_m:
            recovery.append(None)  # still off when the next push comes
            continue
        above = np.flatnonzero(window >= recover_m)
        recovery.append(int(above[-1]) + 1 if above.size else 0)  # steps until it stays back
    in_bounds = bool(np.all((run.u >= 0.0) & (run.u <= 10.0)))
    min_py = float(run.x[:, PY].min())
    recovered = all(r is not None for r in recovery)
    return {
        "seed": seed,
        "amplitude": amplitude,
        "success": recovered and in_bounds and min_py >= -ground_tol,
        "recovered_all": recovered,
        "recovery_steps": recovery,
        "min_py_m": min_py,
        "rmse_m": tracking_rmse(run.x, run.x_ref),
        "in_bounds": in_bounds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--amplitudes", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0])
    parser.add_argument("--mode", choices=["sqp", "rti"], default="sqp")
    parser.add_argument("--recover-m", type=float, default=0.25)
    parser.add_argument("--ground-tol", type=float, default=0.05)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/bench/robustness"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    nominal = closed_loop(args.mode, None, 0.0).x
    jobs = [
        (args.mode, seed, amp, nominal, args.recover_m, args.ground_tol)
        for amp in args.amplitudes
        for seed in range(args.seeds)
    ]
    with multiprocessing.Pool(args.workers) as pool:
        rows = pool.map(evaluate, jobs, chunksize=4)
    table = []
    for amp in args.amplitudes:
        runs = [r for r in rows if r["amplitude"] == amp]
        times = [t for r in runs for t in r["recovery_steps"] if t is not None]
        pushes = sum(len(r["recovery_steps"]) for r in runs)
        table.append(
            {
                "amplitude": amp,
                "runs": len(runs),
                "success_rate": float(np.mean([r["success"] for r in runs])),
                "pushes_recovered": len(times) / pushes,
                "recovery_steps_median": float(np.median(times)) if times else None,
                "recovery_steps_p90": float(np.percentile(times, 90)) if times else None,
                "rmse_median_m": float(np.median([r["rmse_m"] for r in runs])),
                "rmse_p90_m": float(np.percentile([r["rmse_m"] for r in runs], 90)),
                "min_py_worst_m": float(min(r["min_py_m"] for r in runs)),
            }
        )
    header = (
        f"machine: {machine()}; mode {args.mode}; {args.seeds} seeds per amplitude; "
        f"recovered = back within {args.recover_m} m of the undisturbed run before the "
        f"next push; success = all pushes recovered, py >= -{args.ground_tol} m, "
        f"commands in bounds; {time.perf_counter() - start:.0f} s"
    )
    lines = [
        header,
        "",
        "| push amplitude | success | pushes recovered | recovery steps median / p90 "
        "| RMSE median / p90 m | worst min py m |",
        "|---|---|---|---|---|---|",
    ]
    for t in table:
        rec = (
            f"{t['recovery_steps_median']:.0f} / {t['recovery_steps_p90']:.0f}"
            if t["recovery_steps_median"] is not None
            else "-"
        )
        lines.append(
            f"| {t['amplitude']:g} | {100 * t['success_rate']:.0f} % "
            f"| {100 * t['pushes_recovered']:.0f} % | {rec} "
            f"| {t['rmse_median_m']:.3f} / {t['rmse_p90_m']:.3f} "
            f"| {t['min_py_worst_m']:.3f} |"
        )
    text = "\n".join(lines)
    print(text)
    (args.out / "robustness.md").write_text(text + "\n")
    (args.out / "robustness.json").write_text(json.dumps({"table": table, "runs": rows}, indent=1))
    figure(table, rows, args.out / "robustness.png")


def figure(table, rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    amps = [t["amplitude"] for t in table]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    a.plot(amps, [100 * t["success_rate"] for t in table], "o-", label="runs succeeding")
    a.plot(amps, [100 * t["pushes_recovered"] for t in table], "s--", label="pushes recovered")
    a.set_xlabel("push amplitude [m/s, rad/s]")
    a.set_ylabel("%")
    a.set_ylim(0, 105)
    a.grid(True, alpha=0.4)
    a.legend()
    data = [
        [
            s * 0.04
            for r in rows
            if r["amplitude"] == amp
            for s in r["recovery_steps"]
            if s is not None
        ]
        for amp in amps
    ]
    b.boxplot(data, tick_labels=[f"{amp:g}" for amp in amps])
    b.set_xlabel("push amplitude")
    b.set_ylabel("recovery time [s]")
    b.grid(True, alpha=0.4)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
