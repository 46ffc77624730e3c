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
``-ground_tol``, it does not crash and every command is within the thrust
bounds.

Crashes are the headline figure.  Without the ground model (the default, the
report's scenario) a run *crashes* when py falls below ``-crash_depth``
(0.25 m: a push alone dips 0.22 m at most up to amplitude 3) and *touches the
ground* when py goes below ``-ground_tol``.  With ``--ground`` the simulator
core has the ground model on (quad2d_sim.ground, default crash_speed and
crash_tilt, ``after_crash="continue"`` so the rest of the run is still scored):
a run crashes when the core counts a crash, and touches the ground when a
touchdown is faster than ``--touch-speed`` (the undisturbed run rides the
ground-level reference with touchdowns below 1 mm/s).  Its results go to
``robustness_<mode>-ground.json``, beside the runs without it.

Modes (controllers): ``sqp`` and ``rti``, our MPC with its defaults (full
SQP or one QP per tick); ``plain``, the report's formulation with our SQP
(``MPCConfig.plain()``: altitude penalty w1 = 300, w2 = 30, no recovery
start, spelled out so it does not follow the defaults); ``ipopt-plain``, the
same plain problem solved by CasADi + Ipopt every tick (``bench.casadi_models``,
primal warm start from the shifted solution, tolerance 1e-4 as bench_compare's
NMPC; needs the ``crosscheck`` extra).

Each mode's runs go to ``robustness_<mode>.json`` in ``--out``; the table
(``robustness.md``) and the figure (``robustness.png``, or ``--figure``) are rebuilt from every
mode's file there, so a long ``sqp`` run and a short ``rti`` run made one
after the other (or in parallel) end up side by side.  ``--run-time-cap``
stops a run that takes longer (wall clock) and reports it as timed out
(left out of the rates, counted in the table).

    python -m bench.robustness --seeds 100 --amplitudes 0.5 1 2 3 --mode rti --workers 1
    python -m bench.robustness --seeds 100 --modes sqp rti [--run-time-cap 60]
    python -m bench.robustness --seeds 100 --mode sqp --ground
    python -m bench.robustness --seeds 100 --modes sqp plain ipopt-plain --workers 1 [--ground]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from bench.bench_plan import machine
from quad2d_mpc.closed_loop import run_closed_loop, tracking_rmse
from quad2d_mpc.mpc import MPCConfig, MPCController, RecoveryStart
from quad2d_sim.ground import GroundConfig
from quad2d_sim.model import PX, PY, QuadrotorParams
from quad2d_sim.simulation import disturbance_schedule

STEPS, PERIOD = 300, 25
DT = 0.04
# The controllers compared: our MPC with its defaults (full SQP, or RTI), the
# report's plain formulation with our SQP, and the same plain formulation solved
# by CasADi + Ipopt every tick (the peer).
MODES = ("sqp", "rti", "plain", "ipopt-plain")
IPOPT_TOL = 1e-4  # Ipopt's tolerance per tick, as bench_compare's NMPC


class RunTimeCap(Exception):
    """A run took longer than its wall-clock cap."""


class CappedController:
    """The controller, but its ``step`` raises RunTimeCap once ``deadline`` has passed."""

    def __init__(self, controller: MPCController, deadline: float | None):
        self._controller = controller
        self._deadline = deadline

    def __getattr__(self, name):
        return getattr(self._controller, name)

    def step(self, *args, **kwargs):
        if self._deadline is not None and time.perf_counter() > self._deadline:
            raise RunTimeCap
        return self._controller.step(*args, **kwargs)


# The ground model of --ground: the core's defaults, and runs go on after a crash.
BENCH_GROUND = GroundConfig(enabled=True, after_crash="continue")


# --l1-penalty etc.: MPC settings changed from the defaults (sqp and rti only),
# for measuring a change before it becomes the default.
ALTITUDE_OVERRIDES = ("py_min", "l1_penalty", "l2_penalty")
CONFIG_OVERRIDES = ("horizon", "recovery_start", "recovery_threshold")


def mpc_config(mode: str, overrides: dict | None = None) -> MPCConfig:
    """The MPC settings of a benchmark mode (``ipopt-plain``: the plain problem Ipopt solves)."""
    overrides = overrides or {}
    if mode in ("plain", "ipopt-plain"):
        if overrides:
            raise ValueError(f"mode {mode} is fixed: no {', '.join(overrides)}")
        return MPCConfig.plain()
    config = MPCConfig(mode=mode)
    altitude = {k: v for k, v in overrides.items() if k in ALTITUDE_OVERRIDES}
    rest = {k: v for k, v in overrides.items() if k in CONFIG_OVERRIDES}
    return replace(config, altitude=replace(config.altitude, **altitude), **rest)


def make_controller(mode: str, overrides: dict | None = None):
    """The controller of ``mode``: an :class:`MPCController`, or the Ipopt NMPC behind its API."""
    params = QuadrotorParams()
    if mode == "ipopt-plain":
        from bench.casadi_models import IpoptController  # CasADi: the crosscheck extra

        return IpoptController(mpc_config(mode, overrides), params, IPOPT_TOL)
    return MPCController(params, mpc_config(mode, overrides))


def closed_loop(
    mode: str,
    seed: int | None,
    amplitude: float,
    cap_s: float | None = None,
    ground: GroundConfig | None = None,
    overrides: dict | None = None,
):
    controller = make_controller(mode, overrides)
    deadline = None if cap_s is None else time.perf_counter() + cap_s
    pushes = None if seed is None else disturbance_schedule(STEPS, seed, amplitude, PERIOD)
    return run_closed_loop(
        CappedController(controller, deadline), np.zeros(6), STEPS, pushes, ground=ground
    )


def evaluate(args) -> dict:
    (
        mode,
        seed,
        amplitude,
        nominal_x,
        recover_m,
        ground_tol,
        cap_s,
        ground,
        crash_depth,
        touch_speed,
        overrides,
    ) = args
    start = time.perf_counter()
    try:
        run = closed_loop(mode, seed, amplitude, cap_s, ground, overrides)
    except RunTimeCap:
        return {"seed": seed, "amplitude": amplitude, "timed_out": True, "wall_s": cap_s}
    wall = time.perf_counter() - start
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
    cap = mpc_config(mode, overrides).sqp.max_iterations
    if ground is not None and ground.enabled:
        crashed = run.counters.crashes > 0
        touched = run.ground_state.max_touchdown_speed > touch_speed
    else:
        crashed, touched = min_py < -crash_depth, min_py < -ground_tol
    return {
        "seed": seed,
        "amplitude": amplitude,
        "timed_out": False,
        "success": recovered and in_bounds and min_py >= -ground_tol and not crashed,
        "crashed": crashed,
        "touched_ground": touched,
        "crashes": run.counters.crashes,
        "touchdowns": run.counters.touchdowns,
        "max_touchdown_speed_mps": run.ground_state.max_touchdown_speed,
        "crash_reason": run.ground_state.crash_reason,
        "recovered_all": recovered,
        "recovery_steps": recovery,
        "min_py_m": min_py,
        "rmse_m": tracking_rmse(run.x, run.x_ref),
        "in_bounds": in_bounds,
        "fallbacks": run.fallbacks,
        "sqp_iterations_mean": float(run.sqp_iterations.mean()),
        "ticks_at_iteration_cap": (
            int(np.sum(run.sqp_iterations >= cap)) if mode not in ("rti", "ipopt-plain") else 0
        ),
        "tick_ms_median": float(np.median(run.solve_time) * 1e3),
        "wall_s": wall,
    }


def summarize(rows: list[dict], amplitudes: list[float], ground_tol: float) -> list[dict]:
    table = []
    for amp in amplitudes:
        all_runs = [r for r in rows if r["amplitude"] == amp]
        runs = [r for r in all_runs if not r["timed_out"]]
        if not runs:
            table.append({"amplitude": amp, "runs": 0, "timed_out": len(all_runs)})
            continue
        times = [t for r in runs for t in r["recovery_steps"] if t is not None]
        pushes = sum(len(r["recovery_steps"]) for r in runs)
        ticks = len(runs) * STEPS
        table.append(
            {
                "amplitude": amp,
                "runs": len(runs),
                "timed_out": len(all_runs) - len(runs),
                "success_rate": float(np.mean([r["success"] for r in runs])),
                "crash_rate": float(np.mean([r["crashed"] for r in runs])),
                "touching_runs": int(sum(r["touched_ground"] for r in runs)),
                "pushes_recovered": len(times) / pushes,
                "recovery_steps_median": float(np.median(times)) if times else None,
                "recovery_steps_p90": float(np.percentile(times, 90)) if times else None,
                "rmse_median_m": float(np.median([r["rmse_m"] for r in runs])),
                "rmse_p90_m": float(np.percentile([r["rmse_m"] for r in runs], 90)),
                "min_py_worst_m": float(min(r["min_py_m"] for r in runs)),
                "below_ground_runs": int(sum(r["min_py_m"] < -ground_tol for r in runs)),
                "fallbacks": int(sum(r["fallbacks"] for r in runs)),
                "ticks_at_iteration_cap": sum(r["ticks_at_iteration_cap"] for r in runs) / ticks,
                "wall_s_median": float(np.median([r["wall_s"] for r in runs])),
            }
        )
    return table


def markdown(results: dict[str, dict]) -> str:
    """One table: per ground setting and amplitude, a row per controller (side by side)."""
    lines = []
    for name, res in results.items():
        a = res["args"]
        changed = ", ".join(f"{k} {v}" for k, v in res.get("overrides", {}).items())
        lines.append(
            f"- `{name}` (QP solver {res.get('solver', '?')}, "
            + (f"changed from the defaults: {changed}, " if changed else "")
            + "ground model "
            f"{'on' if a.get('ground') else 'off'}): {a['seeds']} seeds per amplitude, "
            f"{res['wall_s']:.0f} s "
            f"with {a['workers']} worker(s); `{res['command']}`"
        )
    first = next(iter(results.values()))["args"]
    lines += [
        "",
        f"recovered = back within {first['recover_m']} m of the undisturbed run before the "
        f"next push; success = all pushes recovered, py >= -{first['ground_tol']} m, "
        "commands in bounds, no crash; recovery in steps of 40 ms; crash = py below "
        f"-{first.get('crash_depth', 0.25)} m without the ground model, a touchdown faster than "
        "crash_speed or tilted past crash_tilt with it (`-ground`); touching = py below "
        f"-{first['ground_tol']} m, or a touchdown faster than {first.get('touch_speed', 0.05)} "
        "m/s with it",
        "",
        "| mode | push amplitude | runs | crash rate | runs touching the ground | success "
        "| pushes recovered "
        "| recovery steps median / p90 | RMSE median / p90 m | worst min py m "
        "| fallbacks | ticks at the SQP cap |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows = [
        (bool(res["args"].get("ground")), t["amplitude"], MODES.index(res["mode"]), name, t)
        for name, res in results.items()
        for t in res["table"]
    ]
    for _, _, _, name, t in sorted(rows, key=lambda r: r[:3]):
        if not t["runs"]:
            lines.append(
                f"| {name} | {t['amplitude']:g} | 0 (+{t['timed_out']} timed out) "
                "| - | - | - | - | - | - | - | - | - |"
            )
            continue
        rec = (
            f"{t['recovery_steps_median']:.0f} / {t['recovery_steps_p90']:.0f}"
            if t["recovery_steps_median"] is not None
            else "-"
        )
        runs = f"{t['runs']}" + (f" (+{t['timed_out']} timed out)" if t["timed_out"] else "")
        sqp_like = name.startswith(("sqp", "plain"))
        cap = f"{100 * t['ticks_at_iteration_cap']:.1f} %" if sqp_like else "-"
        crash = f"{100 * t['crash_rate']:.0f} %" if "crash_rate" in t else "-"
        touching = str(t["touching_runs"]) if "touching_runs" in t else "-"
        lines.append(
            f"| {name} | {t['amplitude']:g} | {runs} | {crash} | {touching} "
            f"| {100 * t['success_rate']:.0f} % "
            f"| {100 * t['pushes_recovered']:.1f} % | {rec} "
            f"| {t['rmse_median_m']:.3f} / {t['rmse_p90_m']:.3f} "
            f"| {t['min_py_worst_m']:.3f} | {t['fallbacks']} | {cap} |"
        )
    return "\n".join(lines)


def variant(mode: str, ground: bool) -> str:
    """The name of a mode's results: ``sqp``, or ``sqp-ground`` with the ground model."""
    return f"{mode}-ground" if ground else mode


def load_results(out: Path) -> dict[str, dict]:
    results = {}
    for mode in MODES:
        for ground in (False, True):
            path = out / f"robustness_{variant(mode, ground)}.json"
            if path.exists():
                results[variant(mode, ground)] = json.loads(path.read_text())
    return results


def run_mode(mode: str, args, command: str) -> dict:
    start = time.perf_counter()
    ground = BENCH_GROUND if args.ground else None
    overrides = config_overrides(args)
    nominal = closed_loop(mode, None, 0.0, ground=ground, overrides=overrides).x
    jobs = [
        (
            mode,
            seed,
            amp,
            nominal,
            args.recover_m,
            args.ground_tol,
            args.run_time_cap,
            ground,
            args.crash_depth,
            args.touch_speed,
            overrides,
        )
        for amp in args.amplitudes
        for seed in range(args.seeds)
    ]
    rows = []
    every = max(1, len(jobs) // 40)
    with multiprocessing.Pool(args.workers) as pool:
        for i, row in enumerate(pool.imap(evaluate, jobs, chunksize=1), 1):
            rows.append(row)
            if i % every == 0 or i == len(jobs):
                elapsed = time.perf_counter() - start
                eta = elapsed / i * (len(jobs) - i)
                done = [r for r in rows if r["amplitude"] == row["amplitude"]]
                ok = sum(bool(r.get("success")) for r in done)
                crashed = sum(bool(r.get("crashed")) for r in done)
                print(
                    f"[{variant(mode, args.ground)}] {i}/{len(jobs)} runs, {elapsed / 60:.1f} min, "
                    f"ETA {eta / 60:.1f} min; amplitude {row['amplitude']:g}: "
                    f"{ok}/{len(done)} succeeded, {crashed} crashed",
                    flush=True,
                )
    return {
        "mode": mode,
        "ground": None if ground is None else asdict(ground),
        "solver": "ipopt" if mode == "ipopt-plain" else mpc_config(mode, overrides).qp_solver,
        "overrides": overrides,
        "machine": machine(),
        "command": command,
        "args": {
            "seeds": args.seeds,
            "amplitudes": args.amplitudes,
            "recover_m": args.recover_m,
            "ground_tol": args.ground_tol,
            "ground": args.ground,
            "crash_depth": args.crash_depth,
            "touch_speed": args.touch_speed,
            "workers": args.workers,
            "run_time_cap_s": args.run_time_cap,
        },
        "wall_s": time.perf_counter() - start,
        "table": summarize(rows, args.amplitudes, args.ground_tol),
        "runs": rows,
    }


def config_overrides(args) -> dict:
    """The MPC settings given on the command line (``--l1-penalty`` ...), by field name."""
    names = ALTITUDE_OVERRIDES + CONFIG_OVERRIDES
    return {n: getattr(args, n) for n in names if getattr(args, n) is not None}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--amplitudes", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0])
    parser.add_argument("--mode", choices=MODES, help="one mode (same as --modes MODE)")
    parser.add_argument("--modes", choices=MODES, nargs="+", default=None)
    parser.add_argument("--recover-m", type=float, default=0.25)
    parser.add_argument("--ground-tol", type=float, default=0.05)
    parser.add_argument(
        "--ground", action="store_true", help="the simulator's ground model on (crashes counted)"
    )
    parser.add_argument(
        "--crash-depth",
        type=float,
        default=0.25,
        help="without --ground: a crash is py below -this",
    )
    parser.add_argument(
        "--touch-speed",
        type=float,
        default=0.05,
        help="with --ground: a run touches the ground with a touchdown faster than this, m/s",
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--run-time-cap", type=float, default=None, help="wall seconds per run (default: none)"
    )
    parser.add_argument("--py-min", type=float, help="sqp/rti: MPC py_min, m")
    parser.add_argument("--l1-penalty", type=float, help="sqp/rti: altitude L1 penalty w1")
    parser.add_argument("--l2-penalty", type=float, help="sqp/rti: altitude quadratic w2")
    parser.add_argument("--horizon", type=int, help="sqp/rti: MPC horizon, steps")
    parser.add_argument(
        "--recovery-start", choices=[r.value for r in RecoveryStart], help="sqp/rti"
    )
    parser.add_argument("--recovery-threshold", type=float, help="sqp/rti: m/s or rad/s")
    parser.add_argument("--out", type=Path, default=Path("runs/bench/robustness"))
    parser.add_argument(
        "--table-only",
        action="store_true",
        help="run nothing: rebuild the table and the figure from the results in --out",
    )
    parser.add_argument(
        "--figure",
        type=Path,
        help="where the figure goes (default --out/robustness.png; docs/ground.md's is "
        "docs/figures/ground/robustness_formulations.png)",
    )
    args = parser.parse_args(argv)
    modes = [] if args.table_only else args.modes or [args.mode or "sqp"]
    args.out.mkdir(parents=True, exist_ok=True)
    command = "python -m bench.robustness " + " ".join(argv if argv is not None else sys.argv[1:])
    for mode in modes:
        result = run_mode(mode, args, command)
        path = args.out / f"robustness_{variant(mode, args.ground)}.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(result, indent=1))
        os.replace(tmp, path)
    results = load_results(args.out)
    if not results:
        print(f"no robustness_*.json in {args.out}")
        return
    text = f"machine: {machine()}\n\n" + markdown(results)
    print(text)
    (args.out / "robustness.md").write_text(text + "\n")
    figure_path = args.figure or args.out / "robustness.png"
    figure(results, figure_path)
    print(f"\nwritten: {args.out / 'robustness.md'}, {figure_path}")


COLORS = {"sqp": "tab:blue", "rti": "tab:orange", "plain": "tab:gray", "ipopt-plain": "tab:red"}


def figure(results: dict[str, dict], path: Path) -> None:
    """A row per ground setting: crash and touching rates, pushes recovered, recovery time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = sorted({bool(res["args"].get("ground")) for res in results.values()})
    fig, axes = plt.subplots(len(settings), 3, figsize=(15, 4 * len(settings)), squeeze=False)
    all_amps = sorted({t["amplitude"] for res in results.values() for t in res["table"]})
    for row, ground in zip(axes, settings):
        mine = {n: r for n, r in results.items() if bool(r["args"].get("ground")) == ground}
        names = sorted(mine, key=lambda n: MODES.index(mine[n]["mode"]))
        width = 0.8 / max(len(names), 1)
        a, b, c = row
        where = "ground model on" if ground else "no ground model"
        for i, name in enumerate(names):
            res = mine[name]
            color = COLORS[res["mode"]]
            by_amp = {t["amplitude"]: t for t in res["table"] if t["runs"]}
            offsets = [j + (i - (len(names) - 1) / 2) * width for j in range(len(all_amps))]
            crash = [100 * by_amp[x]["crash_rate"] if x in by_amp else 0.0 for x in all_amps]
            touch = [
                100 * by_amp[x]["touching_runs"] / by_amp[x]["runs"] if x in by_amp else 0.0
                for x in all_amps
            ]
            a.bar(offsets, touch, width * 0.9, color=color, alpha=0.35)
            a.bar(offsets, crash, width * 0.9, color=color, label=res["mode"])
            rec = [100 * by_amp[x]["pushes_recovered"] if x in by_amp else 0.0 for x in all_amps]
            b.bar(offsets, rec, width * 0.9, color=color, label=res["mode"])
            data = [
                [
                    s * DT
                    for r in res["runs"]
                    if r["amplitude"] == amp and not r["timed_out"]
                    for s in r["recovery_steps"]
                    if s is not None
                ]
                or [np.nan]
                for amp in all_amps
            ]
            box = c.boxplot(data, positions=offsets, widths=width * 0.9, patch_artist=True)
            for patch in box["boxes"]:
                patch.set_facecolor(color)
                patch.set_alpha(0.5)
            c.plot([], [], color=color, linewidth=6, alpha=0.5, label=res["mode"])
        labels = [f"{amp:g}" for amp in all_amps]
        for ax in row:
            ax.set_xticks(range(len(all_amps)), labels)
            ax.set_xlabel("push amplitude [m/s, m/s, rad/s]")
            ax.grid(True, axis="y", alpha=0.4)
        a.set_ylabel("% of runs")
        a.set_ylim(0, 105)
        a.set_title(f"{where}: runs crashing (dark), touching (light)", fontsize=10)
        a.legend(fontsize=8, loc="upper left")
        b.set_ylabel("% of pushes")
        b.set_ylim(0, 105)
        b.set_title(f"{where}: pushes recovered", fontsize=10)
        b.legend(fontsize=8, loc="lower left")
        c.set_ylabel("recovery time [s] (recovered pushes)")
        c.set_ylim(0, PERIOD * DT * 1.25)
        recover_m = next(iter(mine.values()))["args"]["recover_m"]
        c.set_title(f"{where}: recovery time (within {recover_m:g} m of undisturbed)", fontsize=10)
        c.legend(fontsize=8, loc="upper left", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
