"""Benchmark of the offline loop plan (N = 100, tuned weights, y = 0 start).

Prints median and p90 wall time over repeated runs, the SQP iterations, and
where the time goes (QP assembly, QP solve, line search, the rest), for the
qpsolvers + OSQP path (the planner's default) and the persistent OSQP and
PIQP workspaces.  Not a test: it measures, it does not assert.

    python bench/bench_plan.py --repeats 10 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from quad2d_mpc.planner import PlanConfig, plan_backend, plan_loop
from quad2d_mpc.qp import OsqpBackend, PiqpBackend, QpsolversBackend


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def run(name: str, make_backend, repeats: int, horizon: int) -> dict:
    walls, iters, split = [], [], np.zeros(3)
    status = set()
    for _ in range(repeats):
        start = time.perf_counter()
        result = plan_loop(PlanConfig(horizon=horizon), backend=make_backend()).sqp
        walls.append(time.perf_counter() - start)
        iters.append(result.iterations)
        status.add(result.status.value)
        h = result.history_arrays()
        split += [h["assembly_time"].sum(), h["qp_time"].sum(), h["line_search_time"].sum()]
    walls = np.array(walls)
    split /= repeats
    median = float(np.median(walls))
    return {
        "backend": name,
        "horizon": horizon,
        "repeats": repeats,
        "status": sorted(status),
        "cost": result.cost,
        "wall_median_s": median,
        "wall_p90_s": float(np.percentile(walls, 90)),
        "iterations_median": float(np.median(iters)),
        "qp_assembly_s": float(split[0]),
        "qp_solve_s": float(split[1]),
        "line_search_s": float(split[2]),
        "other_s": float(np.mean(walls) - split.sum()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("-N", "--horizon", type=int, default=100)
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args()
    rows = [
        run("qpsolvers+osqp", lambda: QpsolversBackend("osqp"), args.repeats, args.horizon),
        run("osqp-persistent", OsqpBackend, args.repeats, args.horizon),
        run("piqp-persistent", PiqpBackend, args.repeats, args.horizon),
        run("active-set", lambda: plan_backend("active-set"), args.repeats, args.horizon),
    ]
    print(f"machine: {machine()}")
    print(
        "| backend | status | SQP iters | cost | median s | p90 s | assembly s | QP solve s "
        "| line search s | other s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['backend']} | {','.join(r['status'])} | {r['iterations_median']:.0f} "
            f"| {r['cost']:.4f} | {r['wall_median_s']:.3f} | {r['wall_p90_s']:.3f} "
            f"| {r['qp_assembly_s']:.3f} | {r['qp_solve_s']:.3f} | {r['line_search_s']:.3f} "
            f"| {r['other_s']:.3f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine(), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
