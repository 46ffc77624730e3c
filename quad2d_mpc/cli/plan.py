"""``quad2d-plan`` (``ros2 run quad2d plan``): optimize the loop and write its results."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from quad2d_mpc.compiled import warm_up
from quad2d_mpc.planner import PlanResult, plan_config_from, plan_loop, plan_specs
from quad2d_sim.errors import Quad2dError
from quad2d_sim.model import CONTROL_NAMES, PY, STATE_NAMES, THETA
from quad2d_sim.settings import add_setting_options, given_settings


def build_parser() -> argparse.ArgumentParser:
    """The options: one per :class:`PlanConfig` field (:func:`plan_specs`), and the outputs."""
    parser = argparse.ArgumentParser(
        prog="quad2d-plan",
        description="Optimize the planar quadrotor's loop with SQP and a filter line search. "
        "Every option not given keeps PlanConfig's default (the SQP's: plan_settings of the "
        "solver); docs/parameters.md lists them.",
    )
    # -N and --max-iterations: the options' names before they were derived from PlanConfig
    aliases = {"horizon": "-N", "max_sqp_iterations": "--max-iterations"}
    add_setting_options(parser, plan_specs(), aliases=aliases)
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
        config = plan_config_from(given_settings(args, plan_specs()))
        warm_up()  # says so first when the kernels still have to be compiled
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
