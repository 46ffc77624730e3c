"""Could any controller have avoided the fall? The altitude reserve after each push.

For a state x, the *reserve* is the highest floor some thrust sequence keeps py
above over the next ``--horizon`` steps (``bench.casadi_models.AltitudeReserve``:
CasADi + Ipopt from seven starts, each answer re-simulated). A reserve below
``-depth`` means no controller keeps py >= -depth from x: the fall was decided
before the controller's first command after the push could act.

Two questions, both for the report's scenario (x0 = 0, 300 steps, a push every
25 steps, U(-A, A) on vx, vy and omega):

- ``--runs``: for every closed-loop run of ``--mode`` that goes below
  ``-depth``, the reserve right after the last push before it (and right
  before that push, with no push). "Avoidable" runs had a reserve above
  ``-depth`` after the push: the controller lost altitude it could have kept.
- ``--nominal``: for the undisturbed run of ``--mode``, ``--samples`` pushes
  drawn at each of the 12 push steps: the fraction after which the reserve is
  below ``-depth``. With every push meeting the undisturbed flight, a run
  avoids every one of them with probability at most the product of (1 - that
  fraction) over the 12 push steps: an estimate of the crash rate that no
  controller flying this undisturbed flight can avoid.

    python -m bench.crash_avoidability --runs --mode sqp --amplitude 2 --depth 0.25
    python -m bench.crash_avoidability --nominal --mode sqp --amplitude 1 --depth 0.05

Needs the ``crosscheck`` extra (CasADi). Writes ``runs/bench/crash_avoidability/``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys

import numpy as np

from bench.common import fmt, header_lines, output_dir, table, write_outputs
from bench.robustness import MODES, PERIOD, STEPS, closed_loop
from quad2d_mpc.mpc import righting_rollout
from quad2d_sim.model import OMEGA, PY, THETA, VX, VY, QuadrotorParams

_RESERVE = {}  # per worker process: horizon -> AltitudeReserve (built once, ~1 s)


def reserve(x: np.ndarray, horizon: int, extra_starts: tuple = ()) -> float:
    """The altitude reserve (m) from ``x``.

    Starts: hover, zero and full thrust, the righting feedback's rollout, two
    uniformly random sequences (seeded) and ``extra_starts``: the NLP has local
    maxima (e.g. upside down at 1 m falling at 4 m/s, 40 steps: -17.6 m from
    hover or zero thrust, -12.0 m from the righting rollout and random starts).
    """
    from bench.casadi_models import AltitudeReserve  # CasADi: the crosscheck extra

    params = QuadrotorParams()
    if horizon not in _RESERVE:
        _RESERVE[horizon] = AltitudeReserve(params, horizon)
    starts = [
        np.full((horizon, 2), params.hover_thrust),
        np.full((horizon, 2), params.thrust_min),
        np.full((horizon, 2), params.thrust_max),
        righting_rollout(x, horizon, params)[1],
        *np.random.default_rng(0).uniform(params.thrust_min, params.thrust_max, (2, horizon, 2)),
        *extra_starts,
    ]
    return _RESERVE[horizon].floor(x, starts)[0]


def _padded(u: np.ndarray, start: int, horizon: int) -> np.ndarray:
    """``u[start : start + horizon]``, its last row repeated past the end."""
    part = u[start : start + horizon]
    return np.vstack([part, np.repeat(part[-1:], horizon - len(part), axis=0)])


def analyse_run(job) -> dict | None:
    """The reserve after the last push before a run first goes below ``-depth`` (None: never)."""
    mode, seed, amplitude, depth, horizon, nominal_theta = job
    run = closed_loop(mode, seed, amplitude)
    below = np.flatnonzero(run.x[:, PY] < -depth)
    if below.size == 0:
        return None
    first = int(below[0])
    push = max(i for i in range(0, STEPS, PERIOD) if i + 1 <= first)
    after, before = run.x[push + 1], run.x[push]
    return {
        "seed": seed,
        "first_below_step": first,
        "push_step": push,
        "push_step_in_loop": push % 100,
        "min_py_m": float(run.x[:, PY].min()),
        "state_after_push": after.tolist(),
        "theta_behind_undisturbed_rad": float(nominal_theta[push + 1] - after[THETA]),
        "reserve_after_push_m": reserve(after, horizon, (_padded(run.u, push + 1, horizon),)),
        "reserve_before_push_m": reserve(before, horizon, (_padded(run.u, push, horizon),)),
    }


def analyse_push(job) -> float:
    """The reserve after one push added to the undisturbed state ``x``."""
    x, push, u_nominal, horizon = job
    pushed = x.copy()
    pushed[[VX, VY, OMEGA]] += push
    return reserve(pushed, horizon, (u_nominal,))


RUN_COLUMNS = [
    "seed",
    "push step (in loop)",
    "first below",
    "min py m",
    "reserve before push m",
    "reserve after push m",
    "after the push: py, vy, theta mod 2 pi, omega",
    "theta behind the undisturbed run, rad",
]
NOMINAL_COLUMNS = [
    "push step (in loop)",
    "py m",
    "vy m/s",
    "theta mod 2 pi",
    "omega rad/s",
    "reserve after push: min m",
    "median m",
    "unavoidable",
]


def _run_row(r: dict) -> list:
    x = r["state_after_push"]
    return [
        r["seed"],
        f"{r['push_step']} ({r['push_step_in_loop']})",
        r["first_below_step"],
        fmt(r["min_py_m"], 3),
        fmt(r["reserve_before_push_m"], 3),
        fmt(r["reserve_after_push_m"], 3),
        ", ".join(fmt(v, 2) for v in (x[PY], x[VY], x[THETA] % (2 * np.pi), x[OMEGA])),
        fmt(r["theta_behind_undisturbed_rad"], 2),
    ]


def runs_report(args, pool) -> tuple[dict, str]:
    nominal_theta = closed_loop(args.mode, None, 0.0).x[:, THETA]
    jobs = [
        (args.mode, s, args.amplitude, args.depth, args.horizon, nominal_theta)
        for s in range(args.seeds)
    ]
    rows = [r for r in pool.map(analyse_run, jobs) if r is not None]
    avoidable = [r for r in rows if r["reserve_after_push_m"] >= -args.depth]
    lines = [
        f"{args.mode}, amplitude {args.amplitude}, {args.seeds} seeds: {len(rows)} runs below "
        f"-{args.depth} m; {len(avoidable)} of them had an altitude reserve above -{args.depth} m "
        f"right after the push (avoidable), {len(rows) - len(avoidable)} did not "
        f"(horizon {args.horizon} steps)",
        "",
        table(RUN_COLUMNS, [_run_row(r) for r in rows]),
    ]
    return {"runs": rows, "avoidable": len(avoidable)}, "\n".join(lines)


def nominal_report(args, pool) -> tuple[dict, str]:
    run = closed_loop(args.mode, None, 0.0)
    rng = np.random.default_rng(args.push_seed)
    slots, table_rows, survive = [], [], 1.0
    for i in range(0, STEPS, PERIOD):
        pushes = rng.uniform(-args.amplitude, args.amplitude, (args.samples, 3))
        u_nominal = _padded(run.u, i + 1, args.horizon)
        jobs = [(run.x[i + 1], p, u_nominal, args.horizon) for p in pushes]
        reserves = np.array(pool.map(analyse_push, jobs))
        lost = float(np.mean(reserves < -args.depth))
        survive *= 1.0 - lost
        x = run.x[i + 1]
        slots.append({"push_step": i, "unavoidable_fraction": lost, "reserves_m": reserves})
        table_rows.append([
            f"{i} ({i % 100})", fmt(x[PY], 2), fmt(x[VY], 2), fmt(x[THETA] % (2 * np.pi), 2),
            fmt(x[OMEGA], 2), fmt(float(np.min(reserves)), 3), fmt(float(np.median(reserves)), 3),
            f"{100 * lost:.1f} %",
        ])  # fmt: skip
    estimate = 1.0 - survive
    lines = [
        f"{args.mode}, undisturbed flight, {args.samples} pushes U(-{args.amplitude}, "
        f"{args.amplitude}) per push step: pushes after which no thrust sequence keeps py >= "
        f"-{args.depth} m (horizon {args.horizon} steps). Unavoidable runs, estimated as "
        f"1 - prod(1 - fraction): **{100 * estimate:.1f} %**",
        "",
        table(NOMINAL_COLUMNS, table_rows),
    ]
    return {"slots": slots, "unavoidable_runs_estimate": estimate}, "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--runs", action="store_true", help="the closed-loop runs that fell")
    what.add_argument("--nominal", action="store_true", help="pushes on the undisturbed flight")
    parser.add_argument("--mode", choices=MODES, default="sqp")
    parser.add_argument("--amplitude", type=float, default=2.0)
    parser.add_argument("--depth", type=float, default=0.25, help="m below the ground")
    parser.add_argument("--seeds", type=int, default=100, help="--runs: disturbance seeds")
    parser.add_argument("--samples", type=int, default=100, help="--nominal: pushes per step")
    parser.add_argument("--push-seed", type=int, default=0, help="--nominal: their RNG seed")
    parser.add_argument("--horizon", type=int, default=75, help="steps of the reserve NLP")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    command = "python -m bench.crash_avoidability " + " ".join(argv or sys.argv[1:])
    header = header_lines("crash avoidability", command)
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        data, text = (runs_report if args.runs else nominal_report)(args, pool)
    name = f"{'runs' if args.runs else 'nominal'}_{args.mode}_a{args.amplitude:g}"
    write_outputs(
        output_dir(args.out, "crash_avoidability"), name, {"args": vars(args), **data},
        "\n".join(header) + "\n\n" + text,
    )  # fmt: skip


if __name__ == "__main__":
    main()
