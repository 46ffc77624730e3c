"""Run ``quad2d-demo`` many times in a row and count what every bag holds.

Usage::

    python -m bench.demo_runs [--runs 10] [--steps 100] [--lockstep] [--busy-core]

Per run: exit status, states and thrust commands in the bag, skipped ticks,
whether the completeness check passed, the simulator's real-time factor.
``--busy-core`` keeps one core busy with a spinning process for the whole
series (the "loaded machine" case).  Prints a table, writes
``runs/bench/demo_runs/``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import (
    DOMAIN_COUNT,
    DOMAIN_FIRST,
    REPO,
    fmt,
    header_lines,
    output_dir,
    private_ros_env,
    table,
    write_outputs,
)
from quad2d_mpc.report.completeness import step_ranges


def _spin_forever() -> None:
    while True:
        pass


def one_run(env: dict, domain: int, steps: int, lockstep: bool, out: Path) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "quad2d_mpc.cli.demo",
        "--steps",
        str(steps),
        "--no-animation",
        "--domain-id",
        str(domain),
        "--out",
        str(out),
    ]
    if lockstep:
        cmd.append("--lockstep")
    start = time.monotonic()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=REPO)
    wall = time.monotonic() - start
    summary_path = out / "report" / "summary.json"
    row = {"exit": done.returncode, "wall_s": wall, "stderr": done.stderr[-600:]}
    if summary_path.is_file():
        s = json.loads(summary_path.read_text())
        c = s["completeness"]
        counts = s["topic_counts"]
        row.update(
            states=counts.get("/quad2d/state", 0),
            distinct_states=s["states"],
            thrusts=counts.get("/quad2d/thrust", 0),
            commands_published=c["commands_published"],
            skipped_ticks=len(c["skipped_ticks"]),
            skipped_steps=step_ranges(c["skipped_ticks"]),
            complete=s["complete"],
            problems=c["problems"],
            real_time_factor=(s["simulator_last_diagnostics"] or {}).get("real_time_factor"),
        )
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--lockstep", action="store_true")
    parser.add_argument("--busy-core", action="store_true", help="keep one core busy")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    env = private_ros_env()
    name = "demo_runs"
    command = "python -m bench.demo_runs " + " ".join(sys.argv[1:])
    lines = header_lines(name, command)
    busy = None
    if args.busy_core:
        busy = multiprocessing.Process(target=_spin_forever, daemon=True)
        busy.start()
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix="quad2d-demo-runs-") as tmp:
            for i in range(args.runs):
                domain = DOMAIN_FIRST + i % DOMAIN_COUNT
                row = one_run(env, domain, args.steps, args.lockstep, Path(tmp) / f"run{i}")
                rows.append(row)
                print(
                    f"run {i}: exit {row['exit']} states {row.get('states')} "
                    f"thrusts {row.get('thrusts')} complete {row.get('complete')}",
                    flush=True,
                )
    finally:
        if busy is not None:
            busy.terminate()
    mode = "lockstep" if args.lockstep else "realtime"
    header = [
        "run",
        "exit",
        "states",
        "thrusts",
        "MPC sent",
        "skipped (steps)",
        "complete",
        "RTF",
        "s",
    ]
    cells = [
        [
            i,
            r["exit"],
            r.get("states"),
            r.get("thrusts"),
            r.get("commands_published"),
            f"{r.get('skipped_ticks')} ({r.get('skipped_steps') or '-'})",
            r.get("complete"),
            fmt(float(r["real_time_factor"]), 3) if r.get("real_time_factor") else None,
            f"{r['wall_s']:.1f}",
        ]
        for i, r in enumerate(rows)
    ]
    ok = sum(
        r["exit"] == 0 and r.get("states") == args.steps + 1 and r.get("thrusts") == args.steps + 1
        for r in rows
    )
    md = "\n".join(
        lines
        + [
            "",
            f"{args.runs} runs of {args.steps} steps, {mode}"
            + (", one core kept busy" if args.busy_core else ""),
            "",
            table(header, cells),
            "",
            f"runs with exit 0, {args.steps + 1} states and {args.steps + 1} thrusts: "
            f"{ok} of {args.runs}",
        ]
    )
    write_outputs(output_dir(args.out, name), name, {"args": vars(args), "runs": rows}, md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
