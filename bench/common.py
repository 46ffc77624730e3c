"""Shared helpers of the benchmark scripts: statistics, output folder, result files, ROS env.

Nothing here imports rclpy; :func:`private_ros_env` must run before anything
that does.
"""

from __future__ import annotations

import datetime
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.bench_plan import machine
from quad2d_mpc.qp import QPBackend
from quad2d_sim.ros.processes import KILLED, ros_env

REPO = Path(__file__).resolve().parent.parent
# Where a benchmark writes its result file by default (docs/benchmarks.md cites them).
RESULTS = REPO / "docs" / "results"


def stats(values, scale: float = 1.0) -> dict:
    """n, median, p90, p99, max and mean of ``values * scale`` (NaN-free input)."""
    a = np.asarray(values, dtype=float) * scale
    if a.size == 0:
        return {"n": 0, "median": None, "p90": None, "p99": None, "max": None, "mean": None}
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


def fmt(value, digits: int = 2) -> str:
    """A table cell: fixed digits, '—' for None/NaN."""
    if value is None:
        return "—"
    if isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            return "—"
        return f"{value:.{digits}f}"
    return str(value)


def table(header: list[str], rows: list[list]) -> str:
    """A markdown table from a header and rows of already-formatted cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def git_revision() -> str:
    try:
        rev = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _parent(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return 0


def other_quad2d_processes() -> list[str]:
    """Command lines of quad2d / pytest processes on this machine that are not ours.

    Ours: this process, its parent, and its descendants (the benchmark's children).
    """
    me = os.getpid()
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        pid = int(entry)
        if pid in (me, os.getppid()):
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        if not (("quad2d" in cmd or "pytest" in cmd or "bench." in cmd) and "python" in cmd):
            continue
        ancestor, hops = pid, 0
        while ancestor > 1 and ancestor != me and hops < 20:
            ancestor, hops = _parent(ancestor), hops + 1
        if ancestor != me:
            found.append(f"{entry}: {cmd[:120]}")
    return found


class ConcurrencyMonitor:
    """Records other quad2d / pytest processes on the (shared) machine.

    ``sample()`` is called between measurements, never inside a timed region
    (a sampling thread would take the GIL from the code being timed).
    """

    def __init__(self):
        self.seen: dict[str, int] = {}
        self.samples = 0
        self.busy_samples = 0
        self.max_at_once = 0

    def sample(self) -> None:
        procs = other_quad2d_processes()
        self.samples += 1
        self.busy_samples += int(bool(procs))
        self.max_at_once = max(self.max_at_once, len(procs))
        for p in procs:
            self.seen[p] = self.seen.get(p, 0) + 1

    def start(self) -> ConcurrencyMonitor:
        self.sample()
        return self

    def stop(self) -> dict:
        return {
            "samples": self.samples,
            "samples_with_others": self.busy_samples,
            "max_at_once": self.max_at_once,
            "distinct": sorted(self.seen),
        }

    def line(self) -> str:
        self.sample()
        d = self.stop()
        if not d["distinct"]:
            return (
                f"- other quad2d/pytest processes: none in {d['samples']} checks between "
                "measurements (ran alone)"
            )
        shown = "; ".join(d["distinct"][:3])
        return (
            f"- other quad2d/pytest processes: seen in {d['samples_with_others']} of "
            f"{d['samples']} checks between measurements, up to {d['max_at_once']} at once — "
            f"the numbers include that contention ({shown})"
        )


MONITOR = ConcurrencyMonitor()


def utc_now() -> str:
    """The date and time of a result, UTC, to the minute."""
    now = datetime.datetime.now(datetime.UTC)
    return now.strftime("%Y-%m-%d %H:%M UTC")


def header_lines(name: str, command: str) -> list[str]:
    """A result's header: machine, commit, date, command, load, concurrent quad2d processes.

    Call at the start of the run (the load and the processes are the start's).
    """
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    others = other_quad2d_processes()
    return [
        f"# {name}",
        "",
        f"- machine: {machine()}",
        f"- commit: {git_revision()}",
        f"- date: {utc_now()}",
        f"- command: `{command}`",
        f"- load average at start: {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}",
        f"- other quad2d/pytest processes at start: {len(others)}"
        + (" (" + "; ".join(others[:4]) + ")" if others else ""),
    ]


def add_result_argument(parser, name: str) -> None:
    """``--result PATH``: where the run's markdown goes besides ``--out``.

    Default ``docs/results/<name>.md``, the file docs/benchmarks.md cites; ``--result ''``
    writes none (a trial run that should not replace the kept result).
    """
    parser.add_argument(
        "--result",
        default=str(RESULTS / f"{name}.md"),
        help=f"result file (default docs/results/{name}.md; '' for none)",
    )


def output_dir(out: str | None, name: str) -> Path:
    path = Path(out) if out else REPO / "runs" / "bench" / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_outputs(
    out: Path, name: str, data: dict, markdown: str, result: str | Path | None = None
) -> None:
    """``<name>.json`` and ``<name>.md`` in ``out``, the markdown also to ``result``; prints it.

    ``markdown`` starts with :func:`header_lines`, so a result file names its machine,
    commit and date.
    """
    data = {"machine": machine(), "revision": git_revision(), **data}
    (out / f"{name}.json").write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    (out / f"{name}.md").write_text(markdown + "\n")
    written = [out / f"{name}.json", out / f"{name}.md"]
    if result:
        write_result(Path(result), markdown)
        written.append(Path(result))
    print(markdown)
    print("\nwritten: " + ", ".join(str(w) for w in written))


def write_result(path: Path, markdown: str) -> None:
    """Write a result file (its folder made if needed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(markdown + "\n")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o)}")


def loglog_slope(sizes, times) -> float:
    """Least-squares slope of log(time) against log(size)."""
    x = np.log(np.asarray(sizes, dtype=float))
    y = np.log(np.asarray(times, dtype=float))
    return float(np.polyfit(x, y, 1)[0])


# DDS domains stay in 0..101 (ROS 2's safe range on Linux): the tests take 1..87
# (tests/ros_helpers.py), the demo 30..99.  The benchmarks use 88..101, and check
# that the domain is empty before and while they measure.
DOMAIN_FIRST = 88
DOMAIN_COUNT = 14


def private_ros_env(domain_id: int | None = None) -> dict[str, str]:
    """Keep DDS on this machine, in a domain of our own, logs in a temp dir.

    Sets the variables in ``os.environ`` (call before importing rclpy) and
    returns the environment to give child processes (repository on the path).
    """
    home = tempfile.mkdtemp(prefix="quad2d-bench-ros-")
    domain = domain_id if domain_id is not None else DOMAIN_FIRST + os.getpid() % DOMAIN_COUNT
    env = ros_env(domain, Path(home), python_path=[REPO])
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # also when the caller set another
    env.setdefault("MPLBACKEND", "Agg")
    for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "ROS_HOME", "ROS_LOG_DIR"):
        os.environ[key] = env[key]
    os.environ.setdefault("MPLBACKEND", "Agg")
    return env


def exit_report(code: int) -> dict:
    """A child's exit for the results: its status, and whether it had to be killed."""
    return {"returncode": code, "killed": code == KILLED, "exited_cleanly": code == 0}


def spin_executor_until(executor, cond, timeout: float, step: float = 0.02) -> bool:
    """Spin ``executor`` until ``cond()`` holds or ``timeout`` s pass; returns ``cond()``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        executor.spin_once(timeout_sec=step)
    return cond()


class SpinningNode:
    """A node of ours on its own rclpy context and single-threaded executor.

    Import only after :func:`private_ros_env` (rclpy reads the environment
    at import).  ``make_node(context=...)`` builds the node.
    """

    def __init__(self, make_node, domain: int):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self._rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = make_node(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, cond, timeout: float) -> bool:
        """Spin until ``cond()`` holds or ``timeout`` s pass; returns ``cond()``."""
        return spin_executor_until(self.executor, cond, timeout)

    def shutdown(self) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


class TimedBackend(QPBackend):
    """Wraps a QP backend and accumulates the wall time and count of its solves."""

    def __init__(self, inner):
        self.inner = inner
        self.solver = getattr(inner, "solver", "?")
        self.time = 0.0
        self.calls = 0
        self.qp_iterations = 0

    def solve(self, *args, **kwargs):
        t0 = time.perf_counter()
        r = self.inner.solve(*args, **kwargs)
        self.time += time.perf_counter() - t0
        self.calls += 1
        self.qp_iterations += max(r.iterations, 0)
        return r

    def reset(self) -> None:
        if hasattr(self.inner, "reset"):
            self.inner.reset()
