"""The graph on two hosts: simulator and MPC in different network namespaces.

Host A runs the simulator, the disturbance node, the recorder and an observer
node; host B runs the MPC.  The hosts are Linux network namespaces made by
:class:`tests.netns.NetnsLab` (root needed), joined by a veth pair, with
default (SUBNET) discovery inside them and UDP only (the namespaces share
``/dev/shm``, real hosts do not).  ``one-host`` is the same graph in this
machine's own namespace with localhost discovery and the default transports.

Scenarios: ``one-host``, ``two-hosts`` (clean link), ``delay`` (tbf queueing
on both veth ends: a rate limit kept full by a filler flow, so every packet
waits about ``--latency-ms``), ``loss`` (iptables random drop of ``--loss``
of the UDP packets arriving at each host), ``delay+loss``.

For each: the round trip (a state's arrival at the observer on host A to the
arrival of the thrust answering it, rmw receive times; minus the MPC's own
solve time it is the transport), states answered late (the answer arrived
after the next state) or never, the simulator's stale ticks, the MPC's late
states, the packets the link dropped, and the tracking RMSE of the recorded
states.  In lockstep it also compares the recorded states with the one-host
run's.

    sudo python -m bench.two_hosts [--mode realtime|lockstep] [--steps 300]
        [--scenarios one-host two-hosts delay loss delay+loss] [--latency-ms 10] [--loss 0.05]

The driver role (``--drive``) is what runs on host A; the parent starts it there.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import (
    DOMAIN_COUNT,
    DOMAIN_FIRST,
    REPO,
    fmt,
    header_lines,
    output_dir,
    spin_executor_until,
    stats,
    table,
    write_outputs,
)

DT = 0.04
SCENARIOS = ("one-host", "two-hosts", "delay", "loss", "delay+loss")
NODES = {
    "recorder": "quad2d_sim.ros.record_node",
    "mpc": "quad2d_mpc.ros.mpc_node",
    "disturbance": "quad2d_sim.ros.disturbance_node",
    "simulator": "quad2d_sim.ros.simulator_node",
}
START_TIMEOUT = 60.0
DRAIN_TIMEOUT = 5.0  # s; over a lossy link the recorder never holds everything


# ---------------------------------------------------------------------- host A
def _params(pairs: list[str]) -> list[str]:
    out: list[str] = []
    for p in pairs:
        out += ["-p", p]
    return out


def drive(args) -> int:
    """Host A: start the nodes (the MPC behind ``--mpc-prefix``), observe, stop, write
    ``observed.json`` into ``--out``.  Runs in the network namespace it was started in."""
    from quad2d_sim.ros.processes import ProcessGroup, ros_env

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = ros_env(args.domain, out / "ros", python_path=[REPO])
    for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_HOME", "ROS_LOG_DIR"):
        os.environ[key] = env[key]

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from std_msgs.msg import Float64MultiArray

    from quad2d_msgs_util import diagnostic_values, time_to_nanoseconds
    from quad2d_sim.ros.common import (
        CONTROL_QOS,
        DIAGNOSTICS_TOPIC,
        STATE_TOPIC,
        THRUST_TOPIC,
        loop_reader_qos,
    )

    lockstep = args.mode == "lockstep"
    ctx = Context()
    rclpy.init(context=ctx, domain_id=args.domain, args=[])
    node = rclpy.create_node("two_hosts_observer", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    seen: dict = {"states": [], "thrusts": [], "mpc": [], "sim": {}, "recorder": {}}

    def on_state(msg, info):
        step = round(time_to_nanoseconds(msg.header.stamp) / (DT * 1e9))
        seen["states"].append((step, info["source_timestamp"], info["received_timestamp"]))

    def on_thrust(msg, info):
        seen["thrusts"].append((info["source_timestamp"], info["received_timestamp"]))

    def on_diag(msg, info):
        for status in msg.status:
            values = diagnostic_values(status)
            if status.name.endswith("mpc") and "step" in values:
                seen["mpc"].append((info["source_timestamp"], values))
            elif status.name.endswith("simulator"):
                seen["sim"] = values
            elif status.name.endswith("quad2d_recorder"):
                seen["recorder"] = values

    # The observer reads state and thrust as the simulator reads the thrust (same
    # host, same QoS): its arrivals are the simulator's.
    chosen = [p.split(":=", 1)[1] for p in args.sim_param if p.startswith("command_reliability")]
    loop_qos = loop_reader_qos((chosen or ["auto"])[-1], lockstep, CONTROL_QOS.depth)
    node.create_subscription(Odometry, STATE_TOPIC, on_state, loop_qos)
    node.create_subscription(Float64MultiArray, THRUST_TOPIC, on_thrust, loop_qos)
    node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diag, QoSProfile(depth=200))

    def spin_until(cond, timeout: float) -> bool:
        return spin_executor_until(executor, cond, timeout)

    def recorded(kind: str, topic: str) -> int:
        return int(seen["recorder"].get(f"{kind} /{topic}", 0))

    procs = ProcessGroup(env, out)
    mpc_prefix = json.loads(args.mpc_prefix)
    result: dict = {"ok": False}
    try:
        procs.start("recorder", NODES["recorder"], "-o", str(out / "bag"))
        procs.start(
            "mpc",
            NODES["mpc"],
            "--ros-args",
            *_params([f"lockstep:={str(lockstep).lower()}", "wait_for_subscribers:=3"]),
            *_params(args.mpc_param),
            prefix=mpc_prefix,
        )
        procs.start(
            "disturbance",
            NODES["disturbance"],
            "--ros-args",
            *_params([f"seed:={args.seed}", "wait_for_subscribers:=2"]),
        )
        # the recorder and this observer hold the MPC's writers before the first state
        topics = ["quad2d/thrust", "quad2d/plan", "quad2d/reference", "quad2d/disturbance"]
        started = spin_until(
            lambda: (
                all(recorded("publishers", t) >= 1 for t in topics)
                and recorded("publishers", "diagnostics") >= 2
                and node.count_publishers(THRUST_TOPIC) >= 1
            ),
            START_TIMEOUT,
        )
        if not started:
            result["error"] = f"no match in {START_TIMEOUT} s: recorder {seen['recorder']}"
            return 1
        procs.start(
            "simulator",
            NODES["simulator"],
            "--ros-args",
            *_params(
                [
                    f"steps:={args.steps}",
                    f"mode:={args.mode}",
                    f"lockstep_disturbance_period:={25 if lockstep else 0}",
                    "wait_for_subscribers:=4",  # mpc, disturbance, recorder, observer
                    "wait_for_controller:=true",
                ]
            ),
            *_params(args.sim_param),
        )
        t0 = time.monotonic()
        limit = args.steps * DT * (30 if lockstep else 1) + START_TIMEOUT
        finished = spin_until(
            lambda: seen["sim"].get("finished") == "True" or procs.died() is not None, limit
        )
        wall = time.monotonic() - t0

        def drained() -> bool:
            last = int(seen["sim"].get("step", -1))
            answered = {int(v["step"]) for _, v in seen["mpc"]}
            states = last + 1 + int(seen["sim"].get("resent_states", 0))
            ticks = int(seen["mpc"][-1][1].get("ticks", 0)) if seen["mpc"] else 0
            return (
                last in answered
                and recorded("messages", "quad2d/state") >= states
                and recorded("messages", "quad2d/thrust") >= ticks
            )

        spin_until(drained, DRAIN_TIMEOUT)
        spin_until(lambda: False, 0.5)  # the last diagnostics
        died = procs.died()
        result.update(ok=finished and died is None, finished=finished, wall_s=wall)
        if died is not None:
            result["error"] = f"{died.name} died:\n{died.log(tail=3000)}"
    finally:
        result["exits"] = procs.stop_all(("simulator", "disturbance", "mpc", "recorder"))
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        result.update(seen)
        (out / "observed.json").write_text(json.dumps(result) + "\n")
    return 0 if result["ok"] else 1


def ping(args) -> int:
    """Host A: DDS ping-pong with ``bench.bench_dds``'s echo node on host B (behind
    ``--mpc-prefix``): the transport's own round trip, state/thrust QoS, 20 doubles."""
    from quad2d_sim.ros.processes import ProcessGroup, ros_env

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = ros_env(args.domain, out / "ros", python_path=[REPO])
    for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_HOME", "ROS_LOG_DIR"):
        os.environ[key] = env[key]
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray

    from bench.bench_dds import PING_TOPIC, PONG_TOPIC
    from quad2d_sim.ros.common import CONTROL_QOS

    ctx = Context()
    rclpy.init(context=ctx, domain_id=args.domain, args=[])
    node = rclpy.create_node("two_hosts_ping", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    pongs: dict[int, int] = {}
    pub = node.create_publisher(Float64MultiArray, PING_TOPIC, CONTROL_QOS)
    node.create_subscription(
        Float64MultiArray,
        PONG_TOPIC,
        lambda msg, info: pongs.setdefault(int(msg.data[0]), info["received_timestamp"]),
        CONTROL_QOS,
    )

    def spin_until(cond, timeout: float) -> bool:
        return spin_executor_until(executor, cond, timeout, step=0.002)

    procs = ProcessGroup(env, out)
    sent: dict[int, int] = {}
    result: dict = {"ok": False}
    try:
        procs.start(
            "echo", "bench.bench_dds", "--echo-child", "--base-ns", "0",
            prefix=json.loads(args.mpc_prefix),
        )  # fmt: skip
        # both directions matched: the echo's reader and its writer
        ok = spin_until(
            lambda: pub.get_subscription_count() >= 1 and node.count_publishers(PONG_TOPIC) >= 1,
            START_TIMEOUT,
        )
        for seq in range(-20, args.pings) if ok else ():
            msg = Float64MultiArray(data=[float(seq)] + [0.5] * 19)
            sent[seq] = time.time_ns()
            pub.publish(msg)
            spin_until(lambda s=seq: s in pongs, 1.0)
            due = time.monotonic() + args.ping_period
            spin_until(lambda d=due: time.monotonic() >= d, args.ping_period + 0.01)
        result["ok"] = ok
    finally:
        result["exits"] = procs.stop_all()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    rtt = [(pongs[s] - sent[s]) * 1e-6 for s in range(args.pings) if s in pongs]
    result.update(pings=args.pings, lost=args.pings - len(rtt), rtt_ms=rtt)
    (out / "ping.json").write_text(json.dumps(result) + "\n")
    return 0 if result["ok"] else 1


# ---------------------------------------------------------------------- parent
def run_scenario(
    scenario: str,
    out: Path,
    mode: str = "realtime",
    steps: int = 300,
    seed: int = 3,
    latency_ms: float = 10.0,
    loss: float = 0.05,
    rate_mbit: float = 10.0,
    domain: int | None = None,
    mpc_params: tuple[str, ...] = (),
    sim_params: tuple[str, ...] = (),
    pings: int = 0,
) -> dict:
    """One run of ``scenario``; what the observer saw and the link's counters, analysed."""
    import subprocess

    from quad2d_sim.ros.processes import ros_env
    from tests.netns import NetnsLab

    out.mkdir(parents=True, exist_ok=True)
    domain = domain if domain is not None else DOMAIN_FIRST + os.getpid() % DOMAIN_COUNT
    base = ros_env(domain, out / "parent-ros", python_path=[REPO])
    drive_cmd = [
        sys.executable, "-m", "bench.two_hosts", "--drive", "--out", str(out),
        "--mode", mode, "--steps", str(steps), "--seed", str(seed), "--domain", str(domain),
    ]  # fmt: skip
    drive_cmd += [f"--mpc-param={p}" for p in mpc_params]
    drive_cmd += [f"--sim-param={p}" for p in sim_params]
    link: dict = {}
    ping_cmd = [*drive_cmd, "--pings", str(pings), "--out", str(out / "ping")]

    def on_host_a(prefix: list[str], mpc_prefix: list[str], env: dict) -> int:
        code = subprocess.run(
            [*prefix, *drive_cmd, "--mpc-prefix", json.dumps(mpc_prefix)], env=env, cwd=REPO
        ).returncode
        if pings:
            subprocess.run(
                [*prefix, *ping_cmd, "--mpc-prefix", json.dumps(mpc_prefix)], env=env, cwd=REPO
            )
        return code

    if scenario == "one-host":
        code = on_host_a([], [], dict(base, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"))
    else:
        with NetnsLab() as lab:
            if "delay" in scenario:
                lab.delay(0, rate_mbit, latency_ms)
                lab.delay(1, rate_mbit, latency_ms)
            if "loss" in scenario:
                lab.drop(0, loss)
                lab.drop(1, loss)
            code = on_host_a(lab.prefix(0), lab.prefix(1), lab.host_env(base))
            link = {
                "host_a": lab.link_stats(0),
                "host_b": lab.link_stats(1),
                "dropped_at_a": lab.dropped(0),
                "dropped_at_b": lab.dropped(1),
            }
    observed = json.loads((out / "observed.json").read_text())
    result = analyse(observed, out / "bag", steps)
    result.update(scenario=scenario, mode=mode, exit=code, link=link, out=str(out))
    if pings:
        pinged = json.loads((out / "ping" / "ping.json").read_text())
        result["ping_ms"] = stats(pinged["rtt_ms"])
        result["ping_values"] = pinged["rtt_ms"]
        result["ping_lost"] = pinged["lost"]
    return result


def analyse(observed: dict, bag: Path, steps: int) -> dict:
    """Round trips, late/never answered states, counters and RMSE of one run."""
    from quad2d_mpc.closed_loop import tracking_rmse
    from quad2d_mpc.reference import loop_reference
    from quad2d_mpc.report.bag import read_run
    from quad2d_sim.model import THETA

    arrival: dict[int, int] = {}
    for step, _src, rcv in observed["states"]:
        arrival.setdefault(step, rcv)
    thrusts = sorted(observed["thrusts"])  # by source time: the MPC's order
    thrust_src = np.array([s for s, _ in thrusts], dtype=np.int64)
    thrust_rcv = np.array([r for _, r in thrusts], dtype=np.int64)
    round_trip, transport, late, lost = [], [], [], []
    answered: set[int] = set()
    previous = -1
    for src, values in sorted(observed["mpc"], key=lambda item: item[0]):
        step = int(values["step"])
        answered.add(step)
        # its thrust was published just before it (after the previous tick's status);
        # none in between: that command never reached host A
        i = int(np.searchsorted(thrust_src, src, side="right")) - 1
        first_after_previous = int(np.searchsorted(thrust_src, previous, side="right"))
        previous = src
        if i < first_after_previous:
            lost.append(step)
            continue
        if step not in arrival:
            continue
        rt = (thrust_rcv[i] - arrival[step]) * 1e-6
        round_trip.append(rt)
        transport.append(rt - float(values.get("solve_time_ms", "nan")))
        nxt = arrival.get(step + 1)
        if nxt is not None and thrust_rcv[i] > nxt:
            late.append(step)
    last_mpc = observed["mpc"][-1][1] if observed["mpc"] else {}
    sim = observed.get("sim", {})
    result = {
        "ok": observed.get("ok"),
        "error": observed.get("error"),
        "exits": observed.get("exits"),
        "wall_s": observed.get("wall_s"),
        "states_seen": len(arrival),
        "answered": len(answered),
        "never": sorted(set(range(steps + 1)) - answered),
        "late": late,
        "commands_lost": lost,
        "round_trip_ms": stats(round_trip),
        "transport_ms": stats([t for t in transport if math.isfinite(t)]),
        "round_trip_values": round_trip,
        "transport_values": [t for t in transport if math.isfinite(t)],
        "stale_ticks": int(sim.get("stale_ticks", -1)),
        "superseded_commands": int(sim.get("superseded_commands", -1)),
        "late_states": int(last_mpc.get("late_states", -1)),
        "mpc_deadline_misses": int(last_mpc.get("deadline_misses", -1)),
        "real_time_factor": float(sim.get("real_time_factor", "nan")),
        "sim_finished": sim.get("finished") == "True",
    }
    try:
        run = read_run(bag)
    except Exception as exc:  # noqa: BLE001 - reported, the table says so
        result["bag_error"] = str(exc)
        return result
    x_ref = loop_reference(0, run.states.shape[0])
    result["recorded_states"] = int(run.states.shape[0])
    result["recorded_steps_ok"] = bool(
        np.array_equal(run.steps(DT), np.arange(run.states.shape[0]))
    )
    result["rmse_m"] = tracking_rmse(run.states, x_ref)
    result["flips"] = float(run.states[-1, THETA] / (2 * math.pi))
    result["states"] = run.states
    return result


def markdown(results: list[dict], head: list[str], lockstep_diff: float | None) -> str:
    header = [
        "scenario", "mode", "states answered / published", "answered late", "answer lost",
        "never", "round trip ms median / p99", "minus solve ms median / p99", "stale ticks",
        "superseded commands",
        "MPC late states", "link drops (iptables / tbf)", "flips", "RMSE m",
        "DDS ping-pong ms median / p99 (lost)", "load after",
    ]  # fmt: skip
    rows = []
    for r in results:
        rt, tr = r["round_trip_ms"], r["transport_ms"]
        link = r.get("link") or {}
        drops = "—"
        if link:
            ipt = link["dropped_at_a"] + link["dropped_at_b"]
            tbf = link["host_a"]["qdisc_dropped"] + link["host_b"]["qdisc_dropped"]
            drops = f"{ipt} / {tbf}"
        rows.append([
            r["scenario"], r["mode"], f"{r['answered']} / {r['states_seen']}", len(r["late"]),
            len(r["commands_lost"]), len(r["never"]), f"{fmt(rt['median'])} / {fmt(rt['p99'])}",
            f"{fmt(tr['median'])} / {fmt(tr['p99'])}", r["stale_ticks"],
            r["superseded_commands"], r["late_states"], drops,
            fmt(r.get("flips")), fmt(r.get("rmse_m"), 3),
            (f"{fmt(r['ping_ms']['median'], 3)} / {fmt(r['ping_ms']['p99'], 3)} "
             f"({r['ping_lost']})") if "ping_ms" in r else "—",
            fmt(r.get("load_after")),
        ])  # fmt: skip
    text = "\n".join(head) + "\n\n" + table(header, rows)
    if lockstep_diff is not None:
        text += f"\n\nlockstep: max |two hosts - one host| of the states: {lockstep_diff:.3g}"
    pooled = {}
    for r in results:
        if " #" in r["scenario"]:
            pooled.setdefault(r["scenario"].split(" #")[0], []).append(r)
    for name, runs in pooled.items():
        rt = stats([v for r in runs for v in r["round_trip_values"]])
        tr = stats([v for r in runs for v in r["transport_values"]])
        text += (
            f"\n\n{name}, {len(runs)} runs pooled: round trip median {fmt(rt['median'])} / "
            f"p99 {fmt(rt['p99'])} ms, minus solve {fmt(tr['median'])} / {fmt(tr['p99'])} ms"
        )
        if all("ping_values" in r for r in runs):
            pg = stats([v for r in runs for v in r["ping_values"]])
            text += f", DDS ping-pong {fmt(pg['median'], 3)} / {fmt(pg['p99'], 3)} ms"
        text += f", states never answered {sum(len(r['never']) for r in runs)}"
    bad = [r for r in results if not r["ok"]]
    for r in bad:
        text += f"\n\n**{r['scenario']} failed**: {r.get('error') or r.get('bag_error')}"
    return text


def reanalyse(out: Path) -> int:
    """The table of an earlier run folder, from what it stored (observed.json, bags)."""
    old = json.loads((out / "two_hosts.json").read_text())
    results = []
    for r in old["runs"]:
        folder = Path(r["out"])
        folder = folder if folder.is_absolute() else REPO / folder
        observed = json.loads((folder / "observed.json").read_text())
        new = analyse(observed, folder / "bag", int(r.get("recorded_states", 301)) - 1)
        new.pop("states", None)
        keep = ("scenario", "mode", "exit", "link", "out", "load_after")
        new.update({k: r[k] for k in keep if k in r})
        if (folder / "ping" / "ping.json").exists():
            pinged = json.loads((folder / "ping" / "ping.json").read_text())
            new.update(ping_ms=stats(pinged["rtt_ms"]), ping_values=pinged["rtt_ms"])
            new["ping_lost"] = pinged["lost"]
        results.append(new)
    head = [f"# two hosts (re-analysed from {out})"]
    lockstep = old.get("lockstep_diff") if results and results[0]["mode"] == "lockstep" else None
    print(markdown(results, head, lockstep))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench.two_hosts", description=__doc__.splitlines()[0])
    p.add_argument("--drive", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--mpc-prefix", default="[]", help=argparse.SUPPRESS)
    p.add_argument("--domain", type=int, default=None)
    p.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS))
    p.add_argument("--latency-ms", type=float, default=10.0, help="tbf queue per direction")
    p.add_argument("--rate-mbit", type=float, default=10.0, help="tbf rate per direction")
    p.add_argument("--loss", type=float, default=0.05, help="drop probability per direction")
    p.add_argument("--mpc-param", action="append", default=[], help="extra MPC -p k:=v")
    p.add_argument("--sim-param", action="append", default=[], help="extra simulator -p k:=v")
    p.add_argument("--out", default=None)
    p.add_argument("--pings", type=int, default=0, help="also a DDS ping-pong of this many pings")
    p.add_argument("--ping-period", type=float, default=0.02, help="s between pings")
    p.add_argument("--repeat", type=int, default=1, help="run the scenarios this many times")
    p.add_argument("--reanalyse", default=None, help="print the table of a run folder again")
    args = p.parse_args(argv)
    if args.drive:
        return ping(args) if args.pings else drive(args)
    if args.reanalyse:
        return reanalyse(Path(args.reanalyse))
    from tests.netns import netns_unavailable

    reason = netns_unavailable()
    if reason and any(s != "one-host" for s in args.scenarios):
        print(f"two_hosts: cannot make test hosts: {reason}", file=sys.stderr)
        return 2
    out = output_dir(args.out, "two_hosts")
    command = "python -m bench.two_hosts " + " ".join(sys.argv[1:] if argv is None else argv)
    head = header_lines("two hosts", command.strip())
    head.append(
        f"- link: tbf {args.rate_mbit} Mbit/s, queue {args.latency_ms} ms per direction (delay); "
        f"random drop {args.loss:.0%} per direction (loss); UDP only on the test hosts"
    )
    results = []
    for rep in range(args.repeat):  # alternating, so a load change hits every scenario
        for scenario in args.scenarios:
            print(f"--- {scenario} ({args.mode}) {rep + 1}/{args.repeat}", flush=True)
            folder = scenario.replace("+", "_") + (f"_{rep + 1}" if args.repeat > 1 else "")
            run = run_scenario(
                scenario, out / folder, args.mode, args.steps, args.seed,
                args.latency_ms, args.loss, args.rate_mbit, args.domain,
                tuple(args.mpc_param), tuple(args.sim_param), args.pings,
            )  # fmt: skip
            run["load_after"] = os.getloadavg()[0]
            if args.repeat > 1:
                run["scenario"] += f" #{rep + 1}"
            results.append(run)
    states = {r["scenario"].split(" #")[0]: r.get("states") for r in results}
    diff = None
    if states.get("one-host") is not None and states.get("two-hosts") is not None:
        a, b = states["one-host"], states["two-hosts"]
        diff = float(np.max(np.abs(a - b))) if a.shape == b.shape else math.inf
    for r in results:
        r.pop("states", None)
    write_outputs(out, "two_hosts", {"runs": results, "lockstep_diff": diff}, markdown(
        results, head, diff if args.mode == "lockstep" else None))  # fmt: skip
    return 0 if all(r["ok"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
