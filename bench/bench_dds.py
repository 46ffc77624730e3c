"""End to end over DDS: simulator and MPC as separate OS processes.

For each MPC mode (``rti``, ``sqp``) the benchmark starts
``python -m quad2d_mpc.ros.mpc_node --ros-args -p mode:=<mode>`` and then
``python -m quad2d_sim.ros.simulator_node --ros-args -p mode:=realtime -p steps:=N
-p wait_for_subscribers:=2``; an observer node in this process subscribes to
the state, the thrust and ``/diagnostics``.  For each state it measures the
time from the state's arrival at the observer to the arrival of the thrust
that answers it (the MPC's diagnostics name the state stamp each tick
answered, and the thrust is the one published just before that diagnostic),
and takes the MPC's own ``solve_time_ms`` from the same diagnostic, so that
the DDS part (round trip minus solve time) can be read off.  Arrival =
the middleware's ``received_timestamp`` (rmw message info); the time at which
the observer's callback ran is reported too.  The publishers'
``source_timestamp`` split the round trip further into: state transport, the
MPC's span (its receipt, executor wake-up, solve and publish) and thrust
transport.

Then a pure DDS ping-pong between this process and an echo node in a child
process (``std_msgs/Float64MultiArray``, same QoS as state/thrust) shows the
transport's own round trip.

DDS stays on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``), in a
private domain (checked to be empty of other nodes first), logs in a temp
dir.  Children are stopped with SIGINT and their exit status is reported.

    python -m bench.bench_dds [--steps 300] [--modes rti sqp] [--pings 1000] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from bench.common import (
    DOMAIN_COUNT,
    DOMAIN_FIRST,
    MONITOR,
    REPO,
    SpinningNode,
    exit_report,
    fmt,
    header_lines,
    output_dir,
    private_ros_env,
    stats,
    table,
    write_outputs,
)
from quad2d_sim.ros.processes import ProcessGroup

DT = 0.04
PING_TOPIC = "bench/ping"
PONG_TOPIC = "bench/pong"


# ------------------------------------------------------------------- children
def echo_child_main() -> int:
    """The echo node (runs in the child): answers each ping with its own arrival times.

    The pong carries the ping's data with entries 1 and 2 replaced by the
    echo's rmw receive time and callback time (ns since ``--base-ns``).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    from quad2d_sim.ros.common import CONTROL_QOS

    base = int(sys.argv[sys.argv.index("--base-ns") + 1])
    rclpy.init()
    node = Node("bench_echo")
    pub = node.create_publisher(Float64MultiArray, PONG_TOPIC, CONTROL_QOS)

    def on_ping(msg, info):
        cb = time.time_ns()
        data = list(msg.data)
        data[1] = float(info["received_timestamp"] - base)
        data[2] = float(cb - base)
        msg.data = data
        pub.publish(msg)

    node.create_subscription(Float64MultiArray, PING_TOPIC, on_ping, CONTROL_QOS)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# ------------------------------------------------------------------- parent side
def make_ros(domain: int):
    """rclpy pieces, imported only after the environment is set."""
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import QoSProfile
    from std_msgs.msg import Float64MultiArray

    from quad2d_msgs_util import diagnostic_values, time_to_nanoseconds
    from quad2d_sim.ros.common import CONTROL_QOS, DIAGNOSTICS_TOPIC, STATE_TOPIC, THRUST_TOPIC

    class Observer(Node):
        """Records arrivals of states, thrusts and MPC / simulator diagnostics."""

        def __init__(self, **kwargs):
            super().__init__("bench_observer", **kwargs)
            self.clear()
            self.create_subscription(Odometry, STATE_TOPIC, self._state, CONTROL_QOS)
            self.create_subscription(Float64MultiArray, THRUST_TOPIC, self._thrust, CONTROL_QOS)
            self.create_subscription(
                DiagnosticArray, DIAGNOSTICS_TOPIC, self._diag, QoSProfile(depth=100)
            )
            self.ping_pub = self.create_publisher(Float64MultiArray, PING_TOPIC, CONTROL_QOS)
            self.create_subscription(Float64MultiArray, PONG_TOPIC, self._pong, CONTROL_QOS)
            self.expect()
            # Another run that lands on this domain would mix its messages in.
            self.create_timer(1.0, self._check_graph)

        def expect(self, *names: str) -> None:
            """The nodes that belong in the domain now (besides this one)."""
            self.expected = Counter(("bench_observer",) + names)

        def _check_graph(self) -> None:
            seen = Counter(n for n, _ in self.get_node_names_and_namespaces())
            extra = seen - self.expected
            for name, count in extra.items():
                self.foreign[name] = max(self.foreign.get(name, 0), count)

        def clear(self) -> None:
            self.foreign: dict[str, int] = {}
            self.states: list[tuple[int, int, int, int]] = []  # step, src, rcv, cb (ns)
            self.thrusts: list[tuple[int, int, int]] = []  # src, rcv, cb
            self.mpc_diag: list[tuple[int, dict]] = []  # src, values
            self.sim_diag: list[dict] = []
            self.pongs: dict[int, tuple] = {}

        def _state(self, msg, info):
            cb = time.time_ns()
            step = round(time_to_nanoseconds(msg.header.stamp) / (DT * 1e9))
            self.states.append((step, info["source_timestamp"], info["received_timestamp"], cb))

        def _thrust(self, msg, info):
            cb = time.time_ns()
            self.thrusts.append((info["source_timestamp"], info["received_timestamp"], cb))

        def _diag(self, msg, info):
            for status in msg.status:
                values = diagnostic_values(status)
                if status.name.endswith("mpc"):
                    self.mpc_diag.append((info["source_timestamp"], values))
                elif status.name.endswith("simulator"):
                    self.sim_diag.append(values)

        def _pong(self, msg, info):
            cb = time.time_ns()
            seq = int(msg.data[0])
            self.pongs[seq] = (
                info["source_timestamp"],
                info["received_timestamp"],
                cb,
                msg.data[1],
                msg.data[2],
            )

    ros = SpinningNode(Observer, domain)
    node, executor, spin_until, shutdown = ros.node, ros.executor, ros.spin_until, ros.shutdown
    return node, executor, spin_until, shutdown, Float64MultiArray, STATE_TOPIC, THRUST_TOPIC


def pick_domain(first: int, tries: int = DOMAIN_COUNT):
    """The first domain from ``first`` on where no other node shows up within 1.5 s."""
    for i in range(tries):
        domain = DOMAIN_FIRST + (first - DOMAIN_FIRST + i) % DOMAIN_COUNT
        os.environ["ROS_DOMAIN_ID"] = str(domain)
        ros = make_ros(domain)
        node, _, spin_until, shutdown = ros[0], ros[1], ros[2], ros[3]
        spin_until(lambda: False, 1.5)
        others = [
            (n, ns) for n, ns in node.get_node_names_and_namespaces() if n != "bench_observer"
        ]
        if not others:
            return domain, ros
        print(f"domain {domain} has other nodes ({others[:3]}...), trying another", flush=True)
        shutdown()
    raise RuntimeError("no free DDS domain found")


def ping_pong(ros, env, out: Path, n: int, payload: int, period: float, base_ns: int) -> dict:
    node, _, spin_until, _, Float64MultiArray, _, _ = ros
    MONITOR.sample()
    spin_until(
        lambda: {n for n, _ in node.get_node_names_and_namespaces()} <= {"bench_observer"}, 10.0
    )
    node.clear()
    node.expect("bench_echo")
    procs = ProcessGroup(env, out, cwd=REPO)
    proc = procs.start(
        f"echo_{payload}", "bench.bench_dds", "--echo-child", "--base-ns", str(base_ns)
    )
    try:
        ok = spin_until(
            lambda: (
                node.ping_pub.get_subscription_count() >= 1
                and node.count_publishers(PONG_TOPIC) >= 1
            ),
            60.0,
        )
        if not ok:
            raise RuntimeError("echo child did not come up")
        spin_until(lambda: False, 0.5)  # let the reverse match settle
        node.pongs.clear()
        warmup = 50
        sent: dict[int, tuple[int, int]] = {}
        lost = 0
        for seq in range(-warmup, n):
            msg = Float64MultiArray()
            msg.data = [float(seq), 0.0, 0.0] + [0.5] * max(payload - 3, 0)
            t_app = time.time_ns()
            node.ping_pub.publish(msg)
            sent[seq] = (t_app, 0)
            if not spin_until(lambda s=seq: s in node.pongs, 1.0):
                lost += int(seq >= 0)
            next_at = time.monotonic() + period
            while time.monotonic() < next_at:
                time.sleep(max(0.0, next_at - time.monotonic()))
    finally:
        exit_info = exit_report(proc.stop(20.0))
    app, rmw, out_way, turn, in_way = [], [], [], [], []
    for seq in range(n):
        if seq not in node.pongs:
            continue
        t_app = sent[seq][0]
        p_src, p_rcv, p_cb, e_rcv, e_cb = node.pongs[seq]
        e_rcv, e_cb = int(e_rcv) + base_ns, int(e_cb) + base_ns
        app.append(p_cb - t_app)
        rmw.append(p_rcv - t_app)
        out_way.append(e_rcv - t_app)
        turn.append(p_src - e_rcv)
        in_way.append(p_rcv - p_src)
    return {
        "payload_doubles": payload,
        "pings": n,
        "period_s": period,
        "lost": lost,
        "foreign_nodes": dict(node.foreign),
        "rtt_app_ms": stats(app, 1e-6),
        "rtt_rmw_ms": stats(rmw, 1e-6),
        "one_way_out_ms": stats(out_way, 1e-6),
        "echo_turnaround_ms": stats(turn, 1e-6),
        "one_way_back_ms": stats(in_way, 1e-6),
        "echo_exit": exit_info,
    }


def closed_loop(ros, env, out: Path, mode: str, steps: int, extra: list[str]) -> dict:
    node, _, spin_until, _, _, STATE_TOPIC, THRUST_TOPIC = ros
    # Let the previous phase's nodes leave the graph first.
    spin_until(
        lambda: {n for n, _ in node.get_node_names_and_namespaces()} <= {"bench_observer"}, 10.0
    )
    node.clear()
    node.expect("mpc", "simulator")
    MONITOR.sample()
    procs = ProcessGroup(env, out, cwd=REPO)
    exits = {}
    try:
        procs.start(
            f"mpc_{mode}", "quad2d_mpc.ros.mpc_node", "--ros-args", "-p", f"mode:={mode}", *extra
        )
        if not spin_until(
            lambda: (
                node.count_subscribers(STATE_TOPIC) >= 2
                and node.count_publishers(THRUST_TOPIC) >= 1
            ),
            60.0,
        ):
            raise RuntimeError(f"mpc ({mode}) did not come up; see {out / f'mpc_{mode}.log'}")
        t_start = time.monotonic()
        procs.start(
            f"simulator_{mode}",
            "quad2d_sim.ros.simulator_node",
            "--ros-args",
            "-p",
            "mode:=realtime",
            "-p",
            f"steps:={steps}",
            "-p",
            "wait_for_subscribers:=2",
        )
        finished = spin_until(
            lambda: any(d.get("finished") == "True" for d in node.sim_diag),
            steps * DT + 60.0,
        )
        spin_until(lambda: False, 1.0)  # trailing thrusts and diagnostics
        wall = time.monotonic() - t_start
        MONITOR.sample()
    finally:
        for name, code in procs.stop_all([f"simulator_{mode}", f"mpc_{mode}"], 20.0).items():
            exits[name.rsplit("_", 1)[0]] = exit_report(code)
        spin_until(lambda: False, 0.3)
    return analyse(node, mode, steps, finished, wall, exits)


def analyse(node, mode: str, steps: int, finished: bool, wall: float, exits: dict) -> dict:
    states = sorted(node.states, key=lambda s: s[2])
    first_state = {}
    for step, src, rcv, cb in states:
        first_state.setdefault(step, (src, rcv, cb))
    thrusts = sorted(node.thrusts)  # by source timestamp
    t_src = np.array([t[0] for t in thrusts], dtype=np.int64)
    answers = {}
    for d_src, values in node.mpc_diag:
        if "solve_time_ms" not in values or "state_stamp_ns" not in values:
            continue
        step = round(int(values["state_stamp_ns"]) / (DT * 1e9))
        j = int(np.searchsorted(t_src, d_src, side="right")) - 1
        if j < 0:
            continue
        answers[step] = (thrusts[j], float(values["solve_time_ms"]), int(values["sqp_iterations"]))
    rtt, rtt_cb, solve, dds, state_tr, span, span_minus, thrust_tr, iters = ([] for _ in range(9))
    unanswered = []
    for step, (s_src, s_rcv, s_cb) in first_state.items():
        if step not in answers:
            unanswered.append(step)
            continue
        (th_src, th_rcv, th_cb), solve_ms, it = answers[step]
        r = (th_rcv - s_rcv) * 1e-6
        rtt.append(r)
        rtt_cb.append((th_cb - s_cb) * 1e-6)
        solve.append(solve_ms)
        dds.append(r - solve_ms)
        state_tr.append((s_rcv - s_src) * 1e-6)
        span.append((th_src - s_src) * 1e-6)
        span_minus.append((th_src - s_src) * 1e-6 - solve_ms)
        thrust_tr.append((th_rcv - th_src) * 1e-6)
        iters.append(it)
    # The brief's literal pairing: the first thrust to arrive after each state arrived.
    t_rcv = np.sort(np.array([t[1] for t in thrusts], dtype=np.int64))
    next_thrust = []
    for _, s_rcv, _ in first_state.values():
        j = int(np.searchsorted(t_rcv, s_rcv, side="right"))
        if j < t_rcv.size:
            next_thrust.append((t_rcv[j] - s_rcv) * 1e-6)
    sim_last = node.sim_diag[-1] if node.sim_diag else {}
    return {
        "mode": mode,
        "steps": steps,
        "finished": finished,
        "wall_s": wall,
        "states_seen": len(first_state),
        "thrusts_seen": len(node.thrusts),
        "answered": len(rtt),
        "unanswered_states": len(unanswered),
        "unanswered_steps": unanswered,
        "stale_ticks": sim_last.get("stale_ticks"),
        "rtt_ms": stats(rtt),
        "rtt_callback_ms": stats(rtt_cb),
        "rtt_next_thrust_ms": stats(next_thrust),
        "solve_time_ms": stats(solve),
        "rtt_minus_solve_ms": stats(dds),
        "state_transport_ms": stats(state_tr),
        "mpc_span_ms": stats(span),
        "mpc_span_minus_solve_ms": stats(span_minus),
        "thrust_transport_ms": stats(thrust_tr),
        "sqp_iterations": stats(iters),
        "exits": exits,
        "foreign_nodes": dict(node.foreign),
        "rtt_raw": rtt,
        "answered_steps": [step for step in first_state if step in answers],
        "solve_raw": solve,
        "dds_raw": dds,
    }


def _foreign(r: dict) -> str:
    f = r.get("foreign_nodes") or {}
    if not f:
        return "none"
    return "**" + ", ".join(f"{k} ×{v}" for k, v in f.items()) + " (run contaminated)**"


def markdown(loops: list[dict], pings: list[dict], domain: int, args, head: list[str]) -> str:
    def cell(s):
        return f"{fmt(s['median'], 2)} / {fmt(s['p99'], 2)} / {fmt(s['max'], 2)}"

    rows = []
    for r in loops:
        for label, key in (
            ("**round trip** (state arrival → thrust arrival at observer)", "rtt_ms"),
            ("round trip, pairing each state with the next thrust to arrive", "rtt_next_thrust_ms"),
            ("MPC solve_time_ms (/diagnostics)", "solve_time_ms"),
            ("**round trip − solve time** (DDS + executors)", "rtt_minus_solve_ms"),
            ("round trip, observer callback times", "rtt_callback_ms"),
            ("state transport (sim publish → observer receive)", "state_transport_ms"),
            ("MPC span (state publish → thrust publish)", "mpc_span_ms"),
            ("MPC span − solve time", "mpc_span_minus_solve_ms"),
            ("thrust transport (mpc publish → observer receive)", "thrust_transport_ms"),
        ):
            rows.append([r["mode"], label, cell(r[key])])
    summary = [
        [
            r["mode"],
            r["steps"],
            "yes" if r["finished"] else "NO",
            r["states_seen"],
            r["answered"],
            r["unanswered_states"],
            r["stale_ticks"],
            f"{r['sqp_iterations']['median']:.0f} / {r['sqp_iterations']['max']:.0f}",
            ", ".join(
                f"{k} {v['returncode']}{' (killed)' if v['killed'] else ''}"
                for k, v in r["exits"].items()
            ),
            "yes" if (r["rtt_ms"]["p99"] or 1e9) <= 5.0 else "no",
            _foreign(r),
        ]
        for r in loops
    ]
    prow = [
        [
            p["payload_doubles"],
            p["pings"] - p["lost"],
            p["lost"],
            cell(p["rtt_rmw_ms"]),
            cell(p["rtt_app_ms"]),
            cell(p["one_way_out_ms"]),
            cell(p["echo_turnaround_ms"]),
            cell(p["one_way_back_ms"]),
            f"{p['echo_exit']['returncode']}{' (killed)' if p['echo_exit']['killed'] else ''}",
            _foreign(p),
        ]
        for p in pings
    ]
    lines = head + [
        f"- DDS: Fast DDS, domain {domain}, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; "
        "simulator and MPC are separate OS processes, the observer runs in the benchmark process",
        "",
        f"### Closed loop over DDS (simulator realtime, {args.steps} steps, no disturbance node; "
        "MPC node defaults: H = 50, solver auto (active-set for sqp, PIQP for rti), "
        "realtime budget 0.35·dt = 14 ms)",
        "",
        table(
            [
                "MPC mode",
                "steps",
                "finished",
                "states seen",
                "answered",
                "unanswered",
                "stale ticks (sim)",
                "SQP iters median / max",
                "exit status (SIGINT)",
                "round trip p99 ≤ 5 ms",
                "foreign nodes in the domain",
            ],
            summary,
        ),
        "",
        "Per state, ms (median / p99 / max):",
        "",
        table(["MPC mode", "quantity", "median / p99 / max ms"], rows),
        "",
        f"### DDS ping-pong between two processes (Float64MultiArray, reliable, keep last 50; "
        f"one ping every {args.ping_period * 1e3:.0f} ms, 50 warm-up pings dropped)",
        "",
        table(
            [
                "payload doubles",
                "answered",
                "lost",
                "round trip rmw ms (med / p99 / max)",
                "round trip app callback ms",
                "one way out",
                "echo turnaround (rmw receive → pong publish)",
                "one way back",
                "echo exit",
                "foreign nodes",
            ],
            prow,
        ),
        "",
        "Arrival times are the rmw `received_timestamp` of each message; publish times its "
        "`source_timestamp` (same machine clock).  'round trip rmw' = pong receive − "
        "ping publish call; 'app callback' = when the parent's callback ran.",
    ]
    return "\n".join(lines)


def plot(loops, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(loops), figsize=(6 * len(loops), 4.2), squeeze=False)
    for ax, r in zip(axes[0], loops):
        for key, label in (
            ("rtt_raw", "round trip"),
            ("solve_raw", "solve_time_ms"),
            ("dds_raw", "round trip − solve"),
        ):
            v = np.sort(r[key])
            if v.size:
                ax.plot(v, np.arange(1, v.size + 1) / v.size, label=label)
        ax.set_xscale("log")
        ax.set_xlabel("ms")
        ax.set_title(f"MPC {r['mode']} over DDS")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("fraction of states ≤ t")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    if "--echo-child" in sys.argv:
        return echo_child_main()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--modes", nargs="+", default=["rti", "sqp"], choices=["rti", "sqp"])
    parser.add_argument("--pings", type=int, default=1000, help="pings per payload size")
    parser.add_argument("--payloads", type=int, nargs="+", default=[4, 100])
    parser.add_argument("--ping-period", type=float, default=0.005, help="s between pings")
    parser.add_argument(
        "--mpc-arg",
        action="append",
        default=[],
        help="extra '-p name:=value' for the MPC node (repeatable, give 'name:=value')",
    )
    parser.add_argument("--out", help="output folder (default runs/bench/bench_dds)")
    args = parser.parse_args()
    out = output_dir(args.out, "bench_dds")
    head = header_lines("bench_dds", " ".join(["python -m bench.bench_dds"] + sys.argv[1:]))
    monitor = MONITOR.start()
    env = private_ros_env()
    domain, ros = pick_domain(int(env["ROS_DOMAIN_ID"]))
    env["ROS_DOMAIN_ID"] = str(domain)
    print(f"DDS domain {domain}, logs in {env['ROS_LOG_DIR']}", flush=True)
    extra = [x for a in args.mpc_arg for x in ("-p", a)]
    loops, pings = [], []
    base_ns = time.time_ns()
    try:
        for payload in args.payloads:
            print(f"ping-pong, {payload} doubles ...", flush=True)
            pings.append(ping_pong(ros, env, out, args.pings, payload, args.ping_period, base_ns))
        for mode in args.modes:
            print(f"closed loop, MPC {mode}, {args.steps} steps ...", flush=True)
            loops.append(closed_loop(ros, env, out, mode, args.steps, extra))
    finally:
        ros[3]()
    if loops:
        plot(loops, out / "dds_latency_cdf.png")
    head.append(monitor.line())
    md = markdown(loops, pings, domain, args, head)
    if loops:
        md += "\n\nPlot: `dds_latency_cdf.png`; child logs: `*.log` in the output folder."
    write_outputs(
        out,
        "bench_dds",
        {
            "args": vars(args),
            "domain": domain,
            "closed_loop": loops,
            "ping_pong": pings,
            "concurrent_processes": monitor.stop(),
        },
        md,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
