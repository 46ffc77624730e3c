"""What the nodes' message conversions cost per call (no DDS): the per-tick extras.

    python -m bench.messages

Prints median and p99 per call, in ms, of the conversions a node makes every
tick besides its solve: the MPC's two Paths of H + 1 = 51 poses (new, and
written into the previous tick's message, as the node does), its
diagnostics, its thrust; the simulator's state, markers.
"""

from __future__ import annotations

import time

import numpy as np

from bench.common import fmt, header_lines, output_dir, table, write_outputs
from quad2d_msgs_util import (
    diagnostic_array,
    diagnostic_status,
    quadrotor_markers,
    state_to_odometry,
    states_to_path,
    thrust_to_msg,
)
from quad2d_sim.model import QuadrotorParams


def per_call_ms(f, calls: int = 2000) -> np.ndarray:
    f()
    out = np.empty(calls)
    for i in range(calls):
        start = time.perf_counter()
        f()
        out[i] = time.perf_counter() - start
    return out * 1e3


def main() -> int:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(51, 6))
    u = np.array([2.4, 2.5])
    params = QuadrotorParams()
    values = {f"key_{i}": float(i) for i in range(30)}
    used = states_to_path(x, 0.0, 0.04)
    cases = {
        "Path, 51 poses, new message": lambda: states_to_path(x, 1.0, 0.04),
        "Path, 51 poses, into the last tick's message": lambda: states_to_path(
            x, 1.0, 0.04, into=used
        ),
        "DiagnosticArray, one status of 30 values": lambda: diagnostic_array(
            [diagnostic_status("mpc", 0, "ok", values)], 1.0
        ),
        "thrust Float64MultiArray": lambda: thrust_to_msg(u),
        "state Odometry": lambda: state_to_odometry(x[0], 1.0),
        "markers MarkerArray": lambda: quadrotor_markers(x[0], u, params, 1.0),
    }
    rows = []
    for name, f in cases.items():
        ms = per_call_ms(f)
        rows.append([name, fmt(float(np.median(ms)), 3), fmt(float(np.percentile(ms, 99)), 3)])
    md = "\n".join(
        [
            *header_lines("messages", "python -m bench.messages"),
            "",
            table(["conversion", "median ms", "p99 ms"], rows),
            "",
        ]
    )
    write_outputs(output_dir(None, "messages"), "messages", {"rows": rows}, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
