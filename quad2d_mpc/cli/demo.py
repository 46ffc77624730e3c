"""``quad2d-demo``: the whole closed loop as separate processes, recorded and reported.

Starts the recorder, the MPC, the disturbance node and the simulator as four
OS processes talking over DDS, runs the report's scenario (x0 = 0, 300 steps,
a push every 25 steps), stops them with SIGINT, and writes the bag and the
report into ``--out`` (default ``runs/<timestamp>/``).

The start is a hand-shake that no discovery order can break: every writer
waits for its readers (``wait_for_subscribers``: the MPC's thrust and the
pushes for the simulator and the recorder, the state for the MPC, the
disturbance node and the recorder), the recorder subscribes at start and the
simulator is started only once the recorder reports (on /diagnostics) that
it has matched the MPC's and the disturbance node's writers; the simulator
waits for the MPC's thrust writer and, in realtime, for the first command
before it steps (``wait_for_controller``, its default).  At the end the demo waits until
the MPC has answered the last state and the recorder holds what was sent,
then checks the bag (:mod:`quad2d_mpc.report.completeness`) and exits 1 naming the
topic and the gap when something is missing.

The demo's processes use their own DDS domain (``--domain-id``, default one
derived from the PID) and, unless ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is set in
the environment already, ``LOCALHOST`` discovery: everything runs on this
machine, so nothing needs to leave it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from datetime import datetime
from pathlib import Path

from quad2d_sim.errors import Quad2dError
from quad2d_sim.ros.processes import ProcessGroup, ros_env

NODES = {
    "recorder": "quad2d_sim.ros.record_node",
    "mpc": "quad2d_mpc.ros.mpc_node",
    "disturbance": "quad2d_sim.ros.disturbance_node",
    "simulator": "quad2d_sim.ros.simulator_node",
}
STOP_ORDER = ("simulator", "disturbance", "mpc", "recorder")
START_TIMEOUT = 30.0  # s for the recorder to match the MPC's and the disturbance node's writers
DRAIN_TIMEOUT = 10.0  # s for the last answer and the recorder to catch up after the finish
STALL_TIMEOUT = 3.0  # s without a step after a deliberate kill: the run is over
BREAKS = ("late-recorder", "kill-mpc")  # deliberately broken runs, to see the check fail


class DemoError(Quad2dError, RuntimeError):
    """A demo process failed; the message names it."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="quad2d-demo", description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=300, help="simulation steps (default 300)")
    p.add_argument("--seed", type=int, default=3, help="disturbance seed (default 3)")
    p.add_argument("--amplitude", type=float, default=1.0, help="push amplitude (default 1)")
    p.add_argument("--no-disturbance", action="store_true", help="no pushes")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="lockstep hand-shake: exact, reproducible, as fast as the MPC allows",
    )
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<time>/)")
    p.add_argument("--domain-id", type=int, default=None, help="DDS domain of the demo")
    p.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    p.add_argument("--no-animation", action="store_true", help="skip the GIF in the report")
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        help="give up after this many seconds of running (default: generous)",
    )
    p.add_argument(
        "--mpc-param",
        action="append",
        default=[],
        metavar="NAME:=VALUE",
        help="an MPC node parameter, repeatable (e.g. --mpc-param solver:=piqp)",
    )
    p.add_argument(
        "--break",
        dest="break_run",
        choices=BREAKS,
        default=None,
        help="break the run on purpose (start the recorder, or kill the MPC, a third of the "
        "way in) to see the completeness check fail",
    )
    return p


def node_args(name: str, args, out: Path) -> list[str]:
    lockstep = "true" if args.lockstep else "false"
    recorder = 0 if args.break_run == "late-recorder" else 1  # readers the recorder adds
    if name == "recorder":
        return ["-o", str(out / "bag"), "--storage", args.storage]
    if name == "mpc":
        # commands go to the simulator and the recorder
        return [
            "--ros-args",
            "-p",
            f"lockstep:={lockstep}",
            "-p",
            f"wait_for_subscribers:={1 + recorder}",
            *(arg for param in args.mpc_param for arg in ("-p", param)),
        ]
    if name == "disturbance":
        enabled = "false" if args.no_disturbance else "true"
        return [
            "--ros-args",
            "-p",
            f"seed:={args.seed}",
            "-p",
            f"amplitude:={args.amplitude}",
            "-p",
            f"enabled:={enabled}",
            "-p",
            f"wait_for_subscribers:={1 + recorder}",  # pushes: to the simulator and recorder
        ]
    period = 0 if (args.no_disturbance or not args.lockstep) else 25
    return [
        "--ros-args",
        "-p",
        f"steps:={args.steps}",
        "-p",
        f"mode:={'lockstep' if args.lockstep else 'realtime'}",
        "-p",
        f"lockstep_disturbance_period:={period}",
        # mpc, disturbance and recorder must listen before state 0 goes out (the
        # simulator's wait_for_controller default then waits for the MPC's thrust writer)
        "-p",
        f"wait_for_subscribers:={2 + recorder}",
    ]


def start(procs: ProcessGroup, name: str, args, out: Path) -> None:
    procs.start(name, NODES[name], *node_args(name, args, out))


class Progress:
    """Follows /diagnostics in the demo process: the simulator, the MPC, the recorder."""

    def __init__(self, domain_id: int):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        from quad2d_sim.ros.common import DEFAULT_QOS, DIAGNOSTICS_TOPIC

        self._rclpy = rclpy
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain_id, args=[])
        self.node = rclpy.create_node("quad2d_demo_progress", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.sim: dict[str, str] = {}
        self.mpc: dict[str, str] = {}  # the MPC's last tick status
        self.recorder: dict[str, str] = {}
        self.answered: set[int] = set()  # steps the MPC answered
        self.solve_ms: list[float] = []
        self.node.create_subscription(
            DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diag, DEFAULT_QOS
        )

    def _on_diag(self, msg) -> None:
        from quad2d_msgs_util import diagnostic_values

        for status in msg.status:
            values = diagnostic_values(status)
            if status.name.endswith("simulator"):
                self.sim = values
            elif status.name.endswith("mpc") and "solve_time_ms" in values:
                self.mpc = values
                self.answered.add(int(values["step"]))
                self.solve_ms.append(float(values["solve_time_ms"]))
            elif status.name.endswith("quad2d_recorder"):
                self.recorder = values

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(end - time.monotonic(), 0.0)))

    def recorder_count(self, kind: str, topic: str) -> int:
        """The recorder's ``publishers`` or ``messages`` count of a topic (0 if unknown)."""
        return int(self.recorder.get(f"{kind} /{topic.lstrip('/')}", 0))

    def unmatched_by_recorder(self, topics: list[str]) -> list[str]:
        return [t for t in topics if self.recorder_count("publishers", t) < 1]

    @property
    def finished(self) -> bool:
        return self.sim.get("finished") == "True"

    def drained(self) -> bool:
        """The MPC answered the last state, and the recorder holds every state and command."""
        from quad2d_msgs_util.topics import STATE_TOPIC, THRUST_TOPIC

        last = int(self.sim.get("step", -1))
        states = last + 1 + int(self.sim.get("resent_states", 0))
        commands = int(self.mpc.get("ticks", 0))
        return (
            last in self.answered
            and self.recorder_count("messages", STATE_TOPIC) >= states
            and self.recorder_count("messages", THRUST_TOPIC) >= commands
        )

    def line(self, steps: int) -> str:
        from quad2d_mpc.reference import N_WAVE

        t = float(self.sim.get("sim_time_s", 0.0))
        k = int(self.sim.get("step", 0))
        rtf = float(self.sim.get("real_time_factor", "nan"))
        recent = sorted(self.solve_ms[-25:])
        solve = f"{recent[len(recent) // 2]:.1f} ms" if recent else "-"
        rtf_text = f"x{rtf:.2f}" if math.isfinite(rtf) else "-"
        loop = k // N_WAVE + 1
        if steps > 0:
            loops = -(-steps // N_WAVE)
            loop_text = f"{min(loop, loops)}/{loops}"
        else:
            loop_text = str(loop)
        return (
            f"  sim time {t:6.2f} s ({rtf_text} real time)  step {k:4d}/{steps}  "
            f"loop {loop_text}  MPC solve (median of last 25) {solve}"
        )

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.ctx)


def _died(procs: ProcessGroup, expected: set[str]) -> str | None:
    """The first process that exited unexpectedly, described with its log's tail."""
    child = procs.died(expected)
    if child is None:
        return None
    return f"the {child.name} process died (exit {child.returncode}):\n{child.log(tail=2000)}"


def _wait_for_recorder(progress: Progress, procs: ProcessGroup) -> None:
    """Until the recorder's reader has matched the MPC's and the disturbance node's writers
    (/diagnostics: the MPC's and the recorder's own)."""
    from quad2d_msgs_util.topics import (
        DIAGNOSTICS_TOPIC,
        DISTURBANCE_TOPIC,
        PLAN_TOPIC,
        REFERENCE_TOPIC,
        THRUST_TOPIC,
    )

    topics = [THRUST_TOPIC, PLAN_TOPIC, REFERENCE_TOPIC, DISTURBANCE_TOPIC]
    deadline = time.monotonic() + START_TIMEOUT
    while (
        progress.unmatched_by_recorder(topics)
        or progress.recorder_count("publishers", DIAGNOSTICS_TOPIC) < 2
    ):
        progress.spin(0.05)
        died = _died(procs, set())
        if died:
            raise DemoError(died)
        if time.monotonic() > deadline:
            missing = ", ".join(progress.unmatched_by_recorder(topics)) or DIAGNOSTICS_TOPIC
            raise DemoError(
                f"the recorder matched no publisher of {missing} in {START_TIMEOUT:.0f} s"
            )


def run_demo(args) -> Path:
    out = args.out or Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    domain_id = args.domain_id if args.domain_id is not None else 30 + os.getpid() % 70
    env = ros_env(domain_id, out / "ros")
    os.environ.update(
        {
            k: env[k]
            for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_HOME", "ROS_LOG_DIR")
        }
    )
    print(
        f"quad2d-demo: {args.steps} steps, {'lockstep' if args.lockstep else 'realtime'}, "
        f"domain {domain_id}, output {out}/"
    )
    progress = Progress(domain_id)
    procs = ProcessGroup(env, out)
    timeout = args.timeout or (args.steps * 0.04 * (20 if args.lockstep else 1) + 120)
    late_recorder = args.break_run == "late-recorder"
    killed: set[str] = set()
    failure = None
    try:
        for name in ("mpc", "disturbance") if late_recorder else ("recorder", "mpc", "disturbance"):
            start(procs, name, args, out)
        if not late_recorder:
            _wait_for_recorder(progress, procs)
        start(procs, "simulator", args, out)
        start_time, last_print = time.monotonic(), 0.0
        moved = (start_time, -1)  # (wall time, step) when the simulator last stepped
        while not progress.finished:
            progress.spin(0.1)
            step = int(progress.sim.get("step", 0))
            if late_recorder and "recorder" not in procs and step >= args.steps // 3:
                start(procs, "recorder", args, out)
            if args.break_run == "kill-mpc" and not killed and step >= args.steps // 3:
                procs["mpc"].kill()
                killed.add("mpc")
            failure = _died(procs, killed)
            if failure:
                break
            now = time.monotonic()
            if step != moved[1]:
                moved = (now, step)
            elif killed and now - moved[0] > STALL_TIMEOUT:
                break  # a lockstep simulator waits for the killed MPC forever
            if now - last_print > 1.0:
                print(progress.line(args.steps), flush=True)
                last_print = now
            if now - start_time > timeout:
                failure = f"no finish after {timeout:.0f} s; simulator said {progress.sim}"
                break
        print(progress.line(args.steps), flush=True)
        if not failure:
            # the last answer, its diagnostics and the recorder's copies of everything sent
            deadline = time.monotonic() + DRAIN_TIMEOUT
            while not progress.drained() and time.monotonic() < deadline and not killed:
                progress.spin(0.05)
    finally:
        codes = procs.stop_all(STOP_ORDER)
        progress.close()
    bad = {n: c for n, c in codes.items() if c != 0 and n not in killed}
    if bad and not failure:
        failure = f"processes did not stop cleanly: {bad} (logs in {out}/)"
    problems = _report(args, out)
    if failure or problems:
        lines = ([failure] if failure else []) + [f"incomplete run: {p}" for p in problems]
        raise DemoError("\n".join(lines))
    return out


def _report(args, out: Path) -> list[str]:
    """Write the report of the bag (if there is one); the completeness problems found."""
    from quad2d_mpc.report.bag import ReportError
    from quad2d_mpc.report.summary import build_report

    bag = out / "bag"
    if not bag.exists():
        return [f"no bag was written in {bag}"]
    try:
        summary = build_report(bag, out / "report", animation=not args.no_animation)
    except ReportError as exc:
        return [f"the bag cannot be reported on: {exc}"]
    return list(summary.completeness["problems"])


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.mpc_param:
        from quad2d_mpc.ros.mpc_node import mpc_param_specs

        names = {spec.name for spec in mpc_param_specs()}
        for param in args.mpc_param:
            if ":=" not in param:
                parser.error(f"--mpc-param {param!r}: expected NAME:=VALUE")
            if param.split(":=", 1)[0] not in names:  # ROS would ignore it silently
                parser.error(f"--mpc-param {param!r}: the MPC node has no such parameter")
    try:
        out = run_demo(args)
    except DemoError as exc:
        print(f"quad2d-demo: FAILED: {exc}", file=sys.stderr)
        return 1
    summary = (out / "report" / "summary.md").read_text()
    print(f"\nquad2d-demo: done. Bag: {out / 'bag'}  Report: {out / 'report'}/\n")
    print(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
