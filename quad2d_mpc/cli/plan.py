"""``quad2d-plan`` (``ros2 run quad2d plan``): optimize the loop and write its results."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from quad2d_mpc.planner import PlanConfig, PlanResult, plan_loop, plan_settings
from quad2d_mpc.sqp import Hessian, Indefinite
from quad2d_sim.errors import Quad2dError
from quad2d_sim.model import CONTROL_NAMES, PY, STATE_NAMES, THETA


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="quad2d-plan",
        description="Optimize the planar quadrotor's loop with SQP and a filter line search.",
    )
    parser.add_argument(
        "--weights",
        choices=["tuned", "identity"],
        default="tuned",
        help="cost weight set (default: tuned, the report's Q/R)",
    )
    parser.add_argument(
        "-N", "--horizon", type=int, default=100, help="number of steps (default 100)"
    )
    parser.add_argument(
        "--initial-guess",
        choices=["zero", "hover"],
        default="zero",
        help="SQP start: the flat guess y = 0 (default) or hover",
    )
    parser.add_argument("--no-altitude", action="store_true", help="drop the py >= 0 constraint")
    parser.add_argument(
        "--solver",
        default="osqp",
        help="QP solver: osqp (qpsolvers, default), active-set, osqp-persistent, piqp-persistent, "
        "or another qpsolvers solver",
    )
    parser.add_argument("--max-iterations", type=int, default=500, help="SQP iteration cap")
    parser.add_argument(
        "--hessian",
        choices=[h.value for h in Hessian],
        default=PlanConfig().sqp.hessian,
        help="QP Hessian (default exact, after --gauss-newton-start Gauss-Newton iterations)",
    )
    parser.add_argument(
        "--gauss-newton-start",
        type=int,
        default=PlanConfig().sqp.gauss_newton_start,
        help="iterations that take the Gauss-Newton QP first (default 1: from y = 0 the exact "
        "Hessian alone ends at the minimum that stops instead of looping)",
    )
    parser.add_argument(
        "--indefinite",
        choices=[i.value for i in Indefinite],
        default=None,
        help="an exact iteration whose reduced Hessian is indefinite: shift (Ipopt's inertia "
        "correction; the default with --solver active-set or piqp-persistent), gauss-newton "
        "(its QP for that iteration; the default with OSQP, faster there) or lift",
    )
    parser.add_argument("--reference-mode", choices=["repeat", "hold"], default="repeat")
    parser.add_argument(
        "--out", type=Path, default=Path("plan"), help="output folder (default ./plan)"
    )
    parser.add_argument("--no-animation", action="store_true", help="skip the GIF/MP4 (faster)")
    return parser


def write_trajectory(result: PlanResult, out: Path) -> list[Path]:
    """``trajectory.npz`` (t, x, u, x_ref) and ``trajectory.csv`` with the same columns."""
    x, u = result.sqp.x, result.sqp.u
    npz = out / "trajectory.npz"
    np.savez(npz, t=result.t, x=x, u=u, x_ref=result.x_ref)
    path = out / "trajectory.csv"
    header = ["t", *STATE_NAMES, *CONTROL_NAMES, *(f"{n}_ref" for n in STATE_NAMES)]
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        for k, t in enumerate(result.t):
            controls = [repr(float(v)) for v in u[k]] if k < len(u) else ["", ""]
            writer.writerow(
                [
                    repr(float(t)),
                    *(repr(float(v)) for v in x[k]),
                    *controls,
                    *(repr(float(v)) for v in result.x_ref[k]),
                ]
            )
    return [npz, path]


def summary_dict(result: PlanResult) -> dict:
    r = result.sqp
    h = r.history_arrays()
    return {
        "status": r.status.value,
        "iterations": r.iterations,
        "cost": r.cost,
        "violation": r.violation,
        "stationarity": r.stationarity,
        "wall_time_s": r.wall_time,
        "qp_status": r.qp_status,
        "final_theta_rad": float(r.x[-1, THETA]),
        "min_py_m": float(r.x[:, PY].min()),
        "thrust_min_N": float(r.u.min()),
        "thrust_max_N": float(r.u.max()),
        "time_split_s": {
            "qp_assembly": float(h["assembly_time"].sum()),
            "qp_solve": float(h["qp_time"].sum()),
            "line_search": float(h["line_search_time"].sum()),
        },
        "parameters": result.config.as_dict(),
    }


def write_outputs(result: PlanResult, out: Path, animation: bool = True) -> list[Path]:
    from quad2d_mpc.report import figures

    out.mkdir(parents=True, exist_ok=True)
    written = write_trajectory(result, out)
    summary = out / "summary.json"
    summary.write_text(json.dumps(summary_dict(result), indent=2) + "\n")
    written.append(summary)
    params = result.config.params
    r = result.sqp
    written += figures.plot_states(
        result.t, r.x, result.x_ref, out, prefix="state", title="SQP trajectory"
    )
    written.append(
        figures.plot_controls(
            result.t[:-1],
            r.u,
            params.thrust_min,
            params.thrust_max,
            out / "controls.png",
            title="SQP controls",
        )
    )
    written.append(
        figures.plot_convergence(
            r.history_arrays(), out / "convergence.png", title="SQP + filter line search"
        )
    )
    written.append(figures.plot_path(r.x, result.x_ref, out / "path.png", title="SQP path"))
    if animation:
        written += figures.animate(r.x, r.u, params, out, stem="animation", x_ref=result.x_ref)
    return written


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = PlanConfig(
            horizon=args.horizon,
            weights=args.weights,
            initial_guess=args.initial_guess,
            altitude=not args.no_altitude,
            solver=args.solver,
            reference_mode=args.reference_mode,
            sqp=replace(
                plan_settings(args.solver),  # what has no option stays the planner's choice
                max_iterations=args.max_iterations,
                hessian=args.hessian,
                gauss_newton_start=args.gauss_newton_start,
                indefinite=args.indefinite or plan_settings(args.solver).indefinite,
            ),
        )
        result = plan_loop(config)
    except Quad2dError as exc:
        print(f"quad2d-plan: {exc}", file=sys.stderr)
        return 2
    written = write_outputs(result, args.out, animation=not args.no_animation)
    s = summary_dict(result)
    print(
        f"quad2d-plan: {s['status']} after {s['iterations']} SQP iterations "
        f"in {s['wall_time_s']:.3f} s\n"
        f"  cost {s['cost']:.6f}  violation {s['violation']:.2e}  "
        f"stationarity {s['stationarity']:.2e}\n"
        f"  final theta {s['final_theta_rad']:.3f} rad  min py {s['min_py_m']:.2e} m  "
        f"thrust [{s['thrust_min_N']:.3f}, {s['thrust_max_N']:.3f}] N\n"
        f"  wrote {len(written)} files to {args.out}/"
    )
    return 0 if result.sqp.converged else 1


if __name__ == "__main__":
    sys.exit(main())
