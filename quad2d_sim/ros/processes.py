"""Nodes as OS processes: one ROS environment builder and one process runner.

Used by ``quad2d-demo``, the process tests and the benchmarks (no rclpy
here: the children import it).  Every
child gets its own DDS domain, localhost discovery unless the caller's
environment says otherwise, and its ROS home and log folder under the run's
folder; its output goes to ``<name>.log`` there (``/`` in a name, e.g.
``robot1/mpc``, becomes ``_``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

KILLED = -999  # the exit status reported for a child that had to be killed


def ros_env(
    domain_id: int,
    home: Path,
    base: Mapping[str, str] | None = None,
    python_path: Iterable[str | Path] = (),
) -> dict[str, str]:
    """The environment of a child node: its domain, LOCALHOST discovery (unless
    ``base`` sets a range), ROS home and logs under ``home``, unbuffered output, and
    ``python_path`` in front of ``PYTHONPATH``."""
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["ROS_HOME"] = str(home)
    env["ROS_LOG_DIR"] = str(Path(home) / "log")
    env["PYTHONUNBUFFERED"] = "1"
    paths = [str(p) for p in python_path] + [p for p in [env.get("PYTHONPATH", "")] if p]
    if paths:
        env["PYTHONPATH"] = os.pathsep.join(paths)
    return env


def log_file(log_dir: Path, name: str) -> Path:
    """Where the child ``name`` writes its output (``robot1/mpc`` -> ``robot1_mpc.log``)."""
    return Path(log_dir) / f"{name.strip('/').replace('/', '_')}.log"


class NodeProcess:
    """One child process running ``python -m <module> <args>``, its output in a log file.

    ``prefix`` goes in front of the command, e.g. ``ip netns exec NS`` to run the
    node on a test host (tests/netns.py)."""

    def __init__(
        self,
        name: str,
        module: str,
        args: Iterable[str],
        env: Mapping[str, str],
        log_dir: Path,
        cwd: Path | None = None,
        prefix: Iterable[str] = (),
    ):
        self.name = name
        self.log_path = log_file(log_dir, name)
        with open(self.log_path, "w") as log:  # the child keeps its own descriptor
            self.proc = subprocess.Popen(
                [*prefix, sys.executable, "-m", module, *args],
                env=dict(env),
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=cwd,
            )

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def log(self, tail: int | None = None) -> str:
        text = self.log_path.read_text()
        return text if tail is None else text[-tail:]

    def wait_for_output(self, text: str, timeout: float, poll: float = 0.05) -> bool:
        """Until ``text`` is in the child's output (e.g. its "ready" line), it exits, or
        ``timeout`` s pass; True if the text came."""
        deadline = time.monotonic() + timeout
        while text not in self.log():
            if not self.running or time.monotonic() > deadline:
                return text in self.log()
            time.sleep(poll)
        return True

    def send(self, sig: int = signal.SIGINT) -> None:
        """Send ``sig`` if the child still runs."""
        if self.running:
            self.proc.send_signal(sig)

    def kill(self, timeout: float = 10.0) -> int:
        self.proc.kill()
        return self.proc.wait(timeout=timeout)

    def wait(self, timeout: float) -> int:
        """The exit status, or KILLED after killing a child that does not exit in time."""
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return KILLED

    def stop(self, timeout: float = 15.0, sig: int = signal.SIGINT) -> int:
        """``sig`` (SIGINT: the nodes' clean stop), then the exit status (KILLED if hung)."""
        self.send(sig)
        return self.wait(timeout)


class ProcessGroup:
    """The children of one run, by name, sharing an environment and a log folder."""

    def __init__(self, env: Mapping[str, str], log_dir: Path, cwd: Path | None = None):
        self.env = dict(env)
        self.log_dir = Path(log_dir)
        self.cwd = cwd
        self.children: dict[str, NodeProcess] = {}

    def start(
        self,
        name: str,
        module: str,
        *args: str,
        prefix: Iterable[str] = (),
        env: Mapping[str, str] | None = None,
    ) -> NodeProcess:
        """Start ``python -m module args`` (behind ``prefix``; ``env`` instead of the group's)."""
        log = log_file(self.log_dir, name)
        if any(c.log_path == log for n, c in self.children.items() if n != name):
            raise ValueError(f"{name!r}: another child of this run writes {log}")
        child = NodeProcess(
            name, module, args, self.env if env is None else env, self.log_dir, self.cwd, prefix
        )
        self.children[name] = child
        return child

    def __getitem__(self, name: str) -> NodeProcess:
        return self.children[name]

    def __contains__(self, name: str) -> bool:
        return name in self.children

    def died(self, expected: Iterable[str] = ()) -> NodeProcess | None:
        """The first child that exited although it should run (not in ``expected``)."""
        allowed = set(expected)
        for name, child in self.children.items():
            if name not in allowed and not child.running:
                return child
        return None

    def stop_all(
        self, order: Iterable[str] | None = None, timeout: float = 15.0, together: bool = False
    ) -> dict:
        """Stop every child (in ``order`` first, then the rest); name -> exit status.

        One after the other by default (a recorder stopped last keeps what the
        others sent while they stopped); ``together``: SIGINT to all at once, then
        wait for each within the one ``timeout``.
        """
        names = list(order or ()) + [n for n in self.children if n not in set(order or ())]
        names = [n for n in names if n in self.children]
        if not together:
            return {n: self.children[n].stop(timeout) for n in names}
        for n in names:
            self.children[n].send()
        deadline = time.monotonic() + timeout
        return {n: self.children[n].wait(max(0.1, deadline - time.monotonic())) for n in names}
