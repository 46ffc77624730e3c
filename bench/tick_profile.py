"""Where an MPC tick's time goes, function by function (full SQP, the report's pushes).

Runs the closed loop of ``bench_mpc`` (300 steps, seed 3, the MPC's defaults) with a
timer around each step of an SQP iteration and prints, per function, the total over
the run, the calls and the mean per call, with the tick median / p99.  The timers
add about 1 us per call.  ``--period-ms 40`` paces the ticks like the 25 Hz loop
(``bench_mpc --period-ms``); the best of ``--repeats`` runs is kept per row.  The
table is printed and written to the result file (default docs/results/tick_profile.md).

    python -m bench.tick_profile [--seed 3] [--period-ms 0] [--repeats 3] [--result FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from bench.bench_mpc import pace
from bench.common import add_result_argument, header_lines, write_result
from quad2d_mpc import mpc as mpc_module
from quad2d_mpc import ocp
from quad2d_mpc.closed_loop import run_closed_loop
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.qp import active_set
from quad2d_sim.model import QuadrotorParams
from quad2d_sim.simulation import disturbance_schedule

# (owner, attribute, label): what is timed; nested entries are inside the ones above them
TIMED = (
    (mpc_module, "solve_sqp", "solve_sqp (the whole SQP of a tick)"),
    (active_set.ActiveSetBackend, "solve", "  QP: active set, all corrections"),
    (active_set, "block_pdas_solve", "    compiled active-set loop (per QP)"),
    (active_set.ActiveSetBackend, "_to_fallback", "    PIQP fallback"),
    (ocp.TrajectoryProblem, "exact_qp", "  exact QP assembly"),
    (ocp, "riccati_convexify", "    compiled Riccati convexification"),
    (ocp.TrajectoryProblem, "qp", "    Gauss-Newton QP data"),
    (ocp.TrajectoryProblem, "violation", "  violation (line search, per trial)"),
    (ocp.TrajectoryProblem, "cost", "  cost (line search, per trial)"),
    (ocp.TrajectoryProblem, "stationarity", "  stationarity (per iteration)"),
    (ocp.TrajectoryProblem, "shift", "warm start: shift of the plan"),
    (ocp.TrajectoryProblem, "shift_multipliers", "warm start: shift of the multipliers"),
)


def timed(totals: Counter, calls: Counter, label: str, f):
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return f(*args, **kwargs)
        finally:
            totals[label] += time.perf_counter() - start
            calls[label] += 1

    return wrapper


def profile(seed: int, period: float) -> tuple[dict, np.ndarray]:
    """One closed-loop run with every function of TIMED wrapped; (label -> (s, calls), ticks s)."""
    totals, calls = Counter(), Counter()
    originals = [(owner, name, getattr(owner, name)) for owner, name, _ in TIMED]
    # built (and primed) before the wrapping: only the run's ticks are counted; reset,
    # so tick 0 is solved in the run, not answered with the priming's step-0 solve
    controller = MPCController(QuadrotorParams(), MPCConfig(mode="sqp"))
    controller.reset()
    try:
        for (owner, name, label), (_, _, f) in zip(TIMED, originals):
            setattr(owner, name, timed(totals, calls, label, f))
        if period > 0.0:
            pace(controller, period)
        run = run_closed_loop(controller, np.zeros(6), 300, disturbance_schedule(300, seed))
    finally:
        for owner, name, f in originals:
            setattr(owner, name, f)
    return {label: (totals[label], calls[label]) for _, _, label in TIMED}, run.solve_time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--period-ms", type=float, default=0.0)
    parser.add_argument("--repeats", type=int, default=3)
    add_result_argument(parser, "tick_profile")
    args = parser.parse_args()
    command = " ".join(["python -m bench.tick_profile"] + sys.argv[1:])
    lines = header_lines("tick_profile", command)
    profile(args.seed, 0.0)  # compile / load every kernel, warm the caches
    runs = [profile(args.seed, 1e-3 * args.period_ms) for _ in range(args.repeats)]
    ticks = min((r[1] for r in runs), key=lambda t: float(np.sum(t))) * 1e3
    pacing = f"each tick {args.period_ms:g} ms after the last" if args.period_ms else "back to back"
    spread = f"{np.median(ticks):.2f} / {np.percentile(ticks, 99):.2f} / {ticks.max():.2f}"
    lines += [
        "",
        f"Seed {args.seed}, ticks {pacing}, best of {args.repeats} runs per row.",
        f"Tick median / p99 / max: {spread} ms over {ticks.size} ticks (the least total run).",
        "",
        "| function | total ms (best of runs) | calls | us per call |",
        "|---|---|---|---|",
    ]
    for _, _, label in TIMED:
        total = min(r[0][label][0] for r in runs)
        n = runs[0][0][label][1]
        per_call = f"{1e6 * total / n:.1f}" if n else "-"
        lines.append(f"| {label} | {1e3 * total:.1f} | {n} | {per_call} |")
    md = "\n".join(lines)
    print(md)
    if args.result:
        write_result(Path(args.result), md)
        print(f"\nwritten: {args.result}")


if __name__ == "__main__":
    main()
