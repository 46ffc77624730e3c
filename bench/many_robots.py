"""Many robots at once: K simulator + MPC pairs on this machine, realtime.

For each MPC mode and K = 1, 2, 3, ... the benchmark starts K MPC nodes and K
simulators as 2K separate OS processes in one DDS domain, pair i in its own
namespace (``--ros-args -r __ns:=/quad<i>``): first the MPCs, then — once every
MPC's state subscription is in the graph — the simulators (realtime, default
parameters, unbounded).  When every simulator has stepped ``--warmup-steps``
and every MPC has answered, a window of ``--seconds`` of wall time (= sim
time at 25 Hz) is measured, then all processes are stopped with SIGINT.

Per K, from ``/diagnostics`` (absolute: every robot's nodes publish there;
they are told apart by the status name, ``quad<i>/mpc`` and
``quad<i>/simulator``), differences of the counters over the window:

* MPC ``deadline_misses`` (a tick that took longer than dt) and the
  simulator's ``stale_ticks`` (a step taken without a fresh command): the
  closed loop kept its deadline when both are zero for every robot;
* states not answered (1 − the MPC's tick rate over the simulator's state
  rate; the MPC answers the newest state, so a late MPC skips states),
  fallbacks, ticks not converged;
* the state rate of each simulator (steps between its diagnostics at the
  window's ends over their source timestamps; the simulators run with
  ``diagnostics_period:=5`` so that the ends are at most 5 steps apart);
* the MPC tick (``solve_time_ms`` of every tick in the window): p50, p99, max;
* CPU: each child's user + system time over the window (``/proc/<pid>/stat``;
  100 % = one core), this observer process, and the whole machine
  (``/proc/stat``, 200 % = both cores), which includes anything else running.

Modes: ``sqp`` (the default full SQP, 14 ms budget) and ``rti`` (one QP per
tick).  K grows until a K misses deadlines on more than ``--stop-fraction``
(1 %) of its steps (``--keep-going``: up to ``--max-k``).  Writes
``many_robots.json``, ``many_robots.md`` and ``many_robots.png`` to
``runs/bench/many_robots/`` (or ``--out``).

    python -m bench.many_robots [--modes sqp rti] [--max-k 12] [--seconds 11]
        [--domain-id N] [--keep-going] [--ks 1 2 4]
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import (
    MONITOR,
    REPO,
    SpinningNode,
    add_result_argument,
    exit_report,
    fmt,
    header_lines,
    other_quad2d_processes,
    output_dir,
    private_ros_env,
    stats,
    table,
    write_outputs,
)
from quad2d_mpc.mpc import MPCConfig
from quad2d_sim.ros.processes import ProcessGroup

DT = 0.04
# The simulators publish diagnostics every this many steps (default 25): the
# window's ends are read off them, so this is the steps-resolution of a window.
SIM_DIAG_PERIOD = 5
CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE = os.sysconf("SC_PAGE_SIZE")


# ------------------------------------------------------------------ processes / CPU
def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process, s (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime (fields 14, 15)


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * PAGE / 2**20
    except (OSError, IndexError, ValueError):
        return None


def machine_cpu() -> tuple[float, float]:
    """(busy, total) jiffies of all CPUs together, from /proc/stat."""
    with open("/proc/stat") as f:
        values = [int(v) for v in f.readline().split()[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)  # idle + iowait
    return float(sum(values) - idle), float(sum(values))


# ------------------------------------------------------------------ the observer
def make_observer(domain: int):
    """rclpy pieces, imported only after the environment is set."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.qos import QoSProfile

    from quad2d_msgs_util import diagnostic_values

    class Observer(Node):
        """Keeps every robot's diagnostics: (source time ns, values) per status name."""

        def __init__(self, **kwargs):
            super().__init__("many_robots_observer", **kwargs)
            self.diag: dict[str, list[tuple[int, dict]]] = {}
            self.create_subscription(
                DiagnosticArray, "/diagnostics", self._diag, QoSProfile(depth=1000)
            )

        def _diag(self, msg, info) -> None:
            for status in msg.status:
                self.diag.setdefault(status.name, []).append(
                    (info["source_timestamp"], diagnostic_values(status))
                )

        def latest(self, name: str) -> tuple[int, dict] | None:
            entries = self.diag.get(name)
            return entries[-1] if entries else None

        def latest_step_diag(self, name: str, period: int = 25) -> tuple[int, dict] | None:
            """The simulator's newest diagnostics sent with a state (step % period == 0):
            the first of that step (the 1 Hz ones come between steps)."""
            entries = self.diag.get(name, [])
            for i in range(len(entries) - 1, -1, -1):
                step = int(entries[i][1]["step"])
                if step % period == 0:
                    while i > 0 and int(entries[i - 1][1]["step"]) == step:
                        i -= 1
                    return entries[i]
            return None

        def foreign_nodes(self, expected: set[tuple[str, str]]) -> list[str]:
            return sorted(
                f"{ns.rstrip('/')}/{n}"
                for n, ns in self.get_node_names_and_namespaces()
                if (n, ns) not in expected and n != "many_robots_observer"
            )

    ros = SpinningNode(Observer, domain)
    return ros.node, ros.spin_until, ros.shutdown


# ------------------------------------------------------------------ one K
def run_k(obs, spin_until, env, out: Path, mode: str, k: int, args) -> dict:
    names = [f"quad{i}" for i in range(1, k + 1)]
    logs = out / "logs" / f"{mode}_K{k}"
    logs.mkdir(parents=True, exist_ok=True)
    expected = {(n, f"/{ns}") for ns in names for n in ("mpc", "simulator")}
    # The previous K's nodes must have left the graph.
    spin_until(lambda: not obs.foreign_nodes(set()), 20.0)
    foreign_before = obs.foreign_nodes(set())
    obs.diag.clear()
    MONITOR.sample()
    procs = ProcessGroup(env, logs, cwd=REPO)
    result: dict = {"mode": mode, "K": k, "foreign_nodes_before": foreign_before}
    try:
        for ns in names:
            procs.start(
                f"{ns}/mpc",
                "quad2d_mpc.ros.mpc_node",
                *("--ros-args", "-r", f"__ns:=/{ns}", "-p", f"mode:={mode}"),
                *(arg for param in args.mpc_param for arg in ("-p", param)),
            )
        up = spin_until(
            lambda: all(obs.count_subscribers(f"/{ns}/quad2d/state") >= 1 for ns in names),
            60.0 + 15.0 * k,
        )
        if not up:
            raise RuntimeError(f"K={k}: not every MPC came up; logs in {logs}")
        for ns in names:
            procs.start(
                f"{ns}/simulator",
                "quad2d_sim.ros.simulator_node",
                *("--ros-args", "-r", f"__ns:=/{ns}", "-p", "mode:=realtime"),
                *("-p", "wait_for_subscribers:=1", "-p", f"diagnostics_period:={SIM_DIAG_PERIOD}"),
            )

        def steady() -> bool:
            for ns in names:
                sim = obs.latest_step_diag(f"{ns}/simulator", SIM_DIAG_PERIOD)
                mpc = obs.latest(f"{ns}/mpc")
                if sim is None or mpc is None or int(sim[1]["step"]) < args.warmup_steps:
                    return False
            return True

        if not spin_until(steady, 60.0 + 15.0 * k):
            dead = [n for n, p in procs.children.items() if not p.running]
            raise RuntimeError(f"K={k}: the robots did not all start (exited: {dead})")
        a = snapshot(obs, procs, names)
        spin_until(lambda: False, args.seconds)
        b = snapshot(obs, procs, names)
        result["foreign_nodes_during"] = obs.foreign_nodes(expected)
        MONITOR.sample()
    finally:
        codes = procs.stop_all(timeout=20.0, together=True)
        result["exits"] = {n: exit_report(c) for n, c in codes.items()}
    spin_until(lambda: False, 0.5)
    result.update(analyse(obs, a, b, names, args))
    return result


def snapshot(obs, procs: ProcessGroup, names: list[str]) -> dict:
    return {
        "wall_ns": time.time_ns(),
        "cpu": {n: cpu_seconds(p.pid) for n, p in procs.children.items()},
        "rss_mb": {n: rss_mb(p.pid) for n, p in procs.children.items()},
        "self_cpu": sum(os.times()[:2]),
        "machine": machine_cpu(),
        "sim": {ns: obs.latest_step_diag(f"{ns}/simulator", SIM_DIAG_PERIOD) for ns in names},
        "mpc": {ns: obs.latest(f"{ns}/mpc") for ns in names},
        "diag_counts": {ns: len(obs.diag.get(f"{ns}/mpc", [])) for ns in names},
        "others": [p for p in other_quad2d_processes() if "__ns:=/quad" not in p],
    }


def _diff(b: dict, a: dict, key: str) -> int:
    return int(b[key]) - int(a[key])


def analyse(obs, a: dict, b: dict, names: list[str], args) -> dict:
    wall = (b["wall_ns"] - a["wall_ns"]) * 1e-9
    robots = []
    ticks_ms = []
    for ns in names:
        (sa_t, sa), (sb_t, sb) = a["sim"][ns], b["sim"][ns]
        (ma_t, ma), (mb_t, mb) = a["mpc"][ns], b["mpc"][ns]
        sim_steps = _diff(sb, sa, "step")
        span = (sb_t - sa_t) * 1e-9
        window = [
            float(v["solve_time_ms"])
            for t, v in obs.diag.get(f"{ns}/mpc", [])
            if ma_t < t <= mb_t and "solve_time_ms" in v
        ]
        ticks_ms += window
        mpc_ticks = _diff(mb, ma, "ticks")
        mpc_span = (mb_t - ma_t) * 1e-9
        # The two windows' ends differ by up to a few steps: compare rates.
        state_rate = sim_steps / span if span > 0 else None
        tick_rate = mpc_ticks / mpc_span if mpc_span > 0 else None
        answered = min(1.0, tick_rate / state_rate) if state_rate and tick_rate else 0.0
        robots.append(
            {
                "robot": ns,
                "sim_steps": sim_steps,
                "sim_time_s": sim_steps * DT,
                "state_rate_hz": state_rate,
                "mpc_tick_rate_hz": tick_rate,
                "answered_fraction": answered,
                "stale_ticks": _diff(sb, sa, "stale_ticks"),
                "mpc_ticks": mpc_ticks,
                "mpc_tick_samples": len(window),
                "unanswered_states": round((1.0 - answered) * sim_steps),
                "deadline_misses": _diff(mb, ma, "deadline_misses"),
                "fallbacks": _diff(mb, ma, "fallbacks"),
                "not_converged": _diff(mb, ma, "not_converged"),
                "tick_ms": stats(window),
            }
        )
    cpu = {}
    for name, before in a["cpu"].items():
        after = b["cpu"].get(name)
        cpu[name] = None if before is None or after is None else 100.0 * (after - before) / wall
    busy = b["machine"][0] - a["machine"][0]
    total = b["machine"][1] - a["machine"][1]
    n_cpu = os.cpu_count() or 1
    mpc_cpu = [v for n, v in cpu.items() if n.endswith("/mpc") and v is not None]
    sim_cpu = [v for n, v in cpu.items() if n.endswith("/simulator") and v is not None]
    ours = sum(mpc_cpu) + sum(sim_cpu) + 100.0 * (b["self_cpu"] - a["self_cpu"]) / wall
    rates = [r["state_rate_hz"] for r in robots if r["state_rate_hz"]]
    misses = sum(r["deadline_misses"] for r in robots)
    stale = sum(r["stale_ticks"] for r in robots)
    return {
        "other_processes": sorted(set(a["others"]) | set(b["others"])),
        "window_s": wall,
        "robots": robots,
        "deadline_misses": misses,
        "stale_ticks": stale,
        "kept_deadline": misses == 0 and stale == 0,
        # a looser reading, for a machine that stalls now and then (bench/jitter.py)
        "within_1_percent": misses + stale <= 0.01 * sum(r["sim_steps"] for r in robots),
        "unanswered_states": sum(r["unanswered_states"] for r in robots),
        "fallbacks": sum(r["fallbacks"] for r in robots),
        "not_converged": sum(r["not_converged"] for r in robots),
        "mpc_ticks": sum(r["mpc_ticks"] for r in robots),
        "sim_steps": sum(r["sim_steps"] for r in robots),
        "min_sim_time_s": min(r["sim_time_s"] for r in robots),
        "state_rate_hz": {
            "min": min(rates) if rates else None,
            "mean": float(np.mean(rates)) if rates else None,
        },
        "tick_ms": stats(ticks_ms),
        "cpu_percent": {
            "per_process": cpu,
            "mpc_sum": sum(mpc_cpu),
            "mpc_mean": float(np.mean(mpc_cpu)) if mpc_cpu else None,
            "sim_sum": sum(sim_cpu),
            "sim_mean": float(np.mean(sim_cpu)) if sim_cpu else None,
            "observer": 100.0 * (b["self_cpu"] - a["self_cpu"]) / wall,
            "ours": ours,
            "machine": 100.0 * n_cpu * busy / total if total > 0 else None,
            "machine_capacity": 100.0 * n_cpu,
            "others": (100.0 * n_cpu * busy / total - ours) if total > 0 else None,
        },
        "rss_mb_mpc": [v for n, v in b["rss_mb"].items() if n.endswith("/mpc")],
    }


# ------------------------------------------------------------------ output
def markdown(results: list[dict], head: list[str], domain: int, args) -> str:
    rows = []
    for r in results:
        if "error" in r:
            rows.append([r["mode"], r["K"], f"**{r['error']}**"] + [""] * 12)
            continue
        t, c = r["tick_ms"], r["cpu_percent"]
        rows.append(
            [
                r["mode"],
                r["K"],
                fmt(r["min_sim_time_s"], 1),
                f"{fmt(r['state_rate_hz']['min'], 2)} / {fmt(r['state_rate_hz']['mean'], 2)}",
                r["deadline_misses"],
                r["stale_ticks"],
                f"{r['unanswered_states']} / {r['sim_steps']}",
                f"{fmt(t['median'], 1)} / {fmt(t['p99'], 1)} / {fmt(t['max'], 1)}",
                f"{100 * r['not_converged'] / max(r['mpc_ticks'], 1):.0f} %"
                if r["mode"] == "sqp"
                else "-",
                r["fallbacks"],
                f"{fmt(c['mpc_mean'], 0)} / {fmt(c['sim_mean'], 0)}",
                f"{fmt(c['ours'], 0)} / {fmt(c['others'], 0)} / {fmt(c['machine'], 0)}",
                "yes" if r["kept_deadline"] else "**no**",
                ", ".join(r.get("foreign_nodes_during") or []) or "none",
                len(r.get("other_processes") or []),
            ]
        )
    modes = dict.fromkeys(r["mode"] for r in results)

    def largest(key: str) -> str:
        best = {}
        for r in results:
            if r.get(key):
                best[r["mode"]] = max(best.get(r["mode"], 0), r["K"])
        return "; ".join(f"`{mode}`: K = {best.get(mode, 0)}" for mode in modes)

    lines = head + [
        f"- DDS: Fast DDS, domain {domain}, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; one "
        "simulator and one MPC process per robot (namespace /quad<i>), observer in this process",
        f"- per K: {args.seconds:g} s window of wall time after every robot had stepped "
        f"{args.warmup_steps} steps; MPC node defaults (H = 50, solver "
        f"{' / '.join(f'{m}: {MPCConfig(mode=m).qp_solver}' for m in args.modes)}, "
        "realtime budget 14 ms)"
        + (f"; MPC parameters {', '.join(args.mpc_param)}" if args.mpc_param else ""),
        "",
        f"Largest K with no deadline miss and no stale tick: {largest('kept_deadline')}",
        "",
        "Largest K with MPC deadline misses + stale ticks at most 1 % of the steps: "
        f"{largest('within_1_percent')}",
        "",
        table(
            [
                "mode",
                "K",
                "sim time per robot s",
                "state rate Hz min / mean",
                "MPC deadline misses",
                "stale ticks",
                "states unanswered / steps",
                "MPC tick ms p50 / p99 / max",
                "not converged",
                "fallbacks",
                "CPU % per MPC / per sim",
                "CPU % ours / others / machine",
                "deadline kept",
                "foreign nodes",
                "other quad2d / bench processes",
            ],
            rows,
        ),
        "",
        "CPU: 100 % = one core (the machine has "
        f"{os.cpu_count()}); 'ours' = all simulators + MPCs + this observer; 'machine' = "
        "every process on the machine (/proc/stat) over the same window, 'others' the "
        "difference (anything else running, e.g. another benchmark); 'other quad2d / bench "
        "processes' = such processes seen at the window's ends (listed in the JSON).  "
        "Deadline kept = no "
        "MPC tick longer than dt and no simulator step without a fresh command.",
    ]
    return "\n".join(lines)


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, (ax_miss, ax_tick, ax_cpu) = plt.subplots(1, 3, figsize=(15, 4.2))
    colors = {"sqp": "tab:blue", "rti": "tab:orange"}
    for mode in dict.fromkeys(r["mode"] for r in results):
        rs = [r for r in results if r["mode"] == mode and "error" not in r]
        if not rs:
            continue
        ks = [r["K"] for r in rs]
        color = colors.get(mode, "k")
        ax_miss.plot(
            ks,
            [r["stale_ticks"] for r in rs],
            "o-",
            color=color,
            label=f"{mode}: stale ticks (sim)",
        )
        ax_miss.plot(
            ks,
            [r["deadline_misses"] for r in rs],
            "x--",
            color=color,
            label=f"{mode}: MPC ticks > dt",
        )
        ax_tick.plot(
            ks, [r["tick_ms"]["median"] for r in rs], "o-", color=color, label=f"{mode} p50"
        )
        ax_tick.plot(ks, [r["tick_ms"]["p99"] for r in rs], "s--", color=color, label=f"{mode} p99")
        ax_cpu.plot(
            ks, [r["cpu_percent"]["ours"] for r in rs], "o-", color=color, label=f"{mode}: ours"
        )
        ax_cpu.plot(
            ks,
            [r["cpu_percent"]["machine"] for r in rs],
            "s:",
            color=color,
            label=f"{mode}: whole machine",
        )
    ax_miss.set_yscale("symlog", linthresh=1)
    ax_miss.set_title("missed deadlines per K (window)")
    ax_miss.set_xlabel("K robots")
    ax_tick.axhline(DT * 1e3, color="r", linewidth=0.8, label="dt = 40 ms")
    ax_tick.axhline(0.35 * DT * 1e3, color="gray", linewidth=0.8, label="budget 14 ms")
    ax_tick.set_yscale("log")
    ax_tick.yaxis.set_major_locator(matplotlib.ticker.FixedLocator([1, 2, 5, 10, 20, 50, 100]))
    ax_tick.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax_tick.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax_tick.set_title("MPC tick (solve_time_ms)")
    ax_tick.set_xlabel("K robots")
    ax_tick.set_ylabel("ms")
    capacity = 100.0 * (os.cpu_count() or 1)
    ax_cpu.axhline(capacity, color="r", linewidth=0.8, label=f"{capacity:.0f} % = all cores")
    ax_cpu.set_title("CPU use over the window")
    ax_cpu.set_xlabel("K robots")
    ax_cpu.set_ylabel("% of one core")
    for ax in (ax_miss, ax_tick, ax_cpu):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        ax.xaxis.get_major_locator().set_params(integer=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modes", nargs="+", default=["sqp", "rti"], choices=["sqp", "rti"])
    parser.add_argument("--max-k", type=int, default=12)
    parser.add_argument("--ks", type=int, nargs="+", help="these K only (default 1..max-k)")
    parser.add_argument("--seconds", type=float, default=11.0, help="measured window per K, s")
    parser.add_argument("--warmup-steps", type=int, default=50)
    parser.add_argument(
        "--stop-fraction",
        type=float,
        default=0.01,
        help="stop after the first K whose deadline misses + stale ticks exceed this "
        "fraction of its steps (this VM stalls now and then: one miss alone is no overload)",
    )
    parser.add_argument("--keep-going", action="store_true", help="go on up to --max-k")
    parser.add_argument("--domain-id", type=int, default=None)
    parser.add_argument(
        "--mpc-param",
        action="append",
        default=[],
        metavar="NAME:=VALUE",
        help="an MPC node parameter for every robot, repeatable (e.g. solver:=active-set)",
    )
    parser.add_argument("--out", help="output folder (default runs/bench/many_robots)")
    add_result_argument(parser, "many_robots")
    args = parser.parse_args(argv)
    out = output_dir(args.out, "many_robots")
    command = " ".join(["python -m bench.many_robots"] + (argv or sys.argv[1:]))
    head = header_lines("many_robots", command)
    monitor = MONITOR.start()
    env = private_ros_env(args.domain_id)
    domain = int(env["ROS_DOMAIN_ID"])
    print(f"DDS domain {domain}, logs in {out / 'logs'}", flush=True)

    def on_sigterm(signum, frame):
        raise KeyboardInterrupt  # the finally clauses stop every child

    signal.signal(signal.SIGTERM, on_sigterm)
    obs, spin_until, shutdown = make_observer(domain)
    results = []
    try:
        for mode in args.modes:
            for k in args.ks or range(1, args.max_k + 1):
                print(f"{mode}: K = {k} ...", flush=True)
                try:
                    r = run_k(obs, spin_until, env, out, mode, k, args)
                except RuntimeError as exc:
                    print(f"  {exc}", flush=True)
                    results.append({"mode": mode, "K": k, "error": str(exc)})
                    break
                results.append(r)
                print(
                    f"  misses {r['deadline_misses']}, stale {r['stale_ticks']}, unanswered "
                    f"{r['unanswered_states']}/{r['sim_steps']}, tick p50/p99 "
                    f"{fmt(r['tick_ms']['median'], 1)}/{fmt(r['tick_ms']['p99'], 1)} ms, CPU "
                    f"ours {fmt(r['cpu_percent']['ours'], 0)} % machine "
                    f"{fmt(r['cpu_percent']['machine'], 0)} %",
                    flush=True,
                )
                overloaded = (r["deadline_misses"] + r["stale_ticks"]) > args.stop_fraction * max(
                    r["sim_steps"], 1
                )
                if overloaded and not args.keep_going and not args.ks:
                    break
    finally:
        shutdown()
    head.append(monitor.line())
    md = markdown(results, head, domain, args)
    plot(results, out / "many_robots.png")
    md += "\n\nFigure: `many_robots.png` in `--out`; each node's log: `logs/<mode>_K<k>/`."
    write_outputs(
        out,
        "many_robots",
        {"args": vars(args), "domain": domain, "results": results, "concurrent": monitor.stop()},
        md,
        result=args.result,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
