"""``quad2d-report BAG``: the command line of :mod:`quad2d_mpc.report.summary`."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from quad2d_mpc.reference import ReferenceMode
from quad2d_mpc.report.summary import build_report, summary_markdown
from quad2d_sim.errors import Quad2dError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="quad2d-report",
        description="Figures and a summary of a recorded quad2d run (rosbag2, MCAP or sqlite3).",
    )
    parser.add_argument("bag", type=Path, help="the bag folder")
    parser.add_argument("--out", type=Path, help="report folder (default <bag>/report)")
    parser.add_argument("--no-animation", action="store_true", help="skip the GIF/MP4 (faster)")
    parser.add_argument("--namespace", help="robot namespace, e.g. robot1 for /robot1/quad2d/state")
    parser.add_argument(
        "--thrust-bounds",
        nargs=2,
        type=float,
        metavar=("MIN", "MAX"),
        help="rotor thrust bounds, N (default: the simulator's, from its diagnostics, else 0 10)",
    )
    parser.add_argument(
        "--dt",
        type=float,
        help="step, s (default: the simulator's recorded dt, else from the state stamps)",
    )
    parser.add_argument(
        "--reference-mode",
        choices=[m.value for m in ReferenceMode],
        default=ReferenceMode.REPEAT.value,
        help="the loop reference after the first loop (default repeat)",
    )
    parser.add_argument(
        "--max-frames", type=int, default=150, help="most animation frames (default 150)"
    )
    parser.add_argument(
        "--require-complete",
        action="store_true",
        help="exit 1 when the bag misses states, commands or pushes (see summary.md)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.thrust_bounds is not None:
        lo, hi = args.thrust_bounds
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            parser.error(f"--thrust-bounds: need finite MIN < MAX, got {lo} {hi}")
    if args.dt is not None and not (math.isfinite(args.dt) and args.dt > 0):
        parser.error(f"--dt: must be > 0, got {args.dt}")
    if args.max_frames < 1:
        parser.error(f"--max-frames: must be >= 1, got {args.max_frames}")
    try:
        summary = build_report(
            args.bag,
            args.out,
            namespace=args.namespace,
            thrust_bounds=args.thrust_bounds,
            dt=args.dt,
            reference_mode=args.reference_mode,
            animation=not args.no_animation,
            max_frames=args.max_frames,
        )
    except Quad2dError as exc:
        print(f"quad2d-report: {exc}", file=sys.stderr)
        return 2
    print(summary_markdown(summary))
    print(f"report: {summary.out_dir}")
    for problem in summary.completeness["problems"]:
        print(f"quad2d-report: incomplete: {problem}", file=sys.stderr)
    return 1 if args.require_complete and not summary.complete else 0


if __name__ == "__main__":
    sys.exit(main())
