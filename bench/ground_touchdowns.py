"""Touchdowns of the default MPC on the ground model: the numbers behind crash_speed / crash_tilt.

The report's scenario (x0 = 0, 300 steps, a push every 25 steps) in the pure
closed loop with the ground on, ``after_crash="continue"`` and crash limits
out of reach (nothing counts as a crash), so every touchdown of every seed is
seen: its downward speed, the tilt on the ground, and the step.

    python -m bench.ground_touchdowns --seeds 0 1 2 3 4 5 --amplitude 1
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_sim.ground import GroundConfig, wrap_angle
from quad2d_sim.model import THETA, QuadrotorParams
from quad2d_sim.simulation import SimulatorCore, disturbance_schedule

STEPS, PERIOD = 300, 25
# Limits nothing reaches: every touchdown is recorded, none stops the run.
OBSERVE = GroundConfig(enabled=True, crash_speed=1e6, crash_tilt=math.pi, after_crash="continue")


def touchdowns(seed: int | None, amplitude: float, mode: str = "sqp") -> dict:
    """Every touchdown and the largest tilt on the ground of one closed-loop run."""
    params = QuadrotorParams()
    controller = MPCController(params, MPCConfig(mode=mode))
    pushes = {} if seed is None else disturbance_schedule(STEPS, seed, amplitude, PERIOD)
    sim = SimulatorCore(params, np.zeros(6), ground=OBSERVE)
    events, tilt_on_ground = [], 0.0
    for k in range(STEPS):
        before = sim.counters.touchdowns
        sim.step(controller.step(sim.state, k).command)
        if sim.ground_state.touching:
            tilt_on_ground = max(tilt_on_ground, abs(wrap_angle(float(sim.state[THETA]))))
        if sim.counters.touchdowns > before:
            events.append(
                {
                    "step": sim.step_index,
                    "speed_mps": sim.ground_state.last_touchdown_speed,
                    "tilt_rad": abs(wrap_angle(float(sim.state[THETA]))),
                    "after_push": max((p for p in pushes if p < sim.step_index), default=None),
                }
            )
        if k in pushes:
            sim.apply_disturbance(pushes[k])
    return {
        "seed": seed,
        "amplitude": amplitude,
        "touchdowns": events,
        "max_speed_mps": max((e["speed_mps"] for e in events), default=0.0),
        "max_tilt_on_ground_rad": tilt_on_ground,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    parser.add_argument("--amplitude", type=float, default=1.0)
    parser.add_argument("--nominal", action="store_true", help="also the run without pushes")
    parser.add_argument("--json", help="write every run's touchdowns here")
    args = parser.parse_args(argv)
    runs = []
    seeds = ([None] if args.nominal else []) + args.seeds
    for seed in seeds:
        start = time.perf_counter()
        r = touchdowns(seed, 0.0 if seed is None else args.amplitude)
        runs.append(r)
        speeds = ", ".join(f"{e['speed_mps']:.3f}@{e['step']}" for e in r["touchdowns"])
        print(
            f"seed {seed}: {len(r['touchdowns'])} touchdowns (m/s@step: {speeds or '-'}); "
            f"max speed {r['max_speed_mps']:.3f} m/s, max tilt on the ground "
            f"{r['max_tilt_on_ground_rad']:.3f} rad ({time.perf_counter() - start:.0f} s)",
            flush=True,
        )
    pushed = [r for r in runs if r["seed"] is not None]
    if pushed:
        print(
            f"amplitude {args.amplitude:g}, {len(pushed)} seeds: max touchdown speed "
            f"{max(r['max_speed_mps'] for r in pushed):.3f} m/s, max tilt on the ground "
            f"{max(r['max_tilt_on_ground_rad'] for r in pushed):.3f} rad"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(runs, f, indent=1)


if __name__ == "__main__":
    main()
