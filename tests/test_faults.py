"""Faults where the fault is a process: nodes killed, restarted, or never started.

The executables run as OS processes over DDS in realtime (isolated domain,
localhost discovery only); the test's own node observes states, thrusts and
``/diagnostics``.  Each test asserts that the surviving nodes stayed up (and
shut down cleanly on SIGINT, with no traceback in their logs), what they
published, and their counters.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

import pytest

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from quad2d_msgs_util import (  # noqa: E402
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    diagnostic_level,
    diagnostic_values,
    time_to_nanoseconds,
)
from quad2d_sim.base_node import (  # noqa: E402
    CONTROL_QOS,
    DEFAULT_QOS,
    DIAGNOSTICS_TOPIC,
    DISTURBANCE_TOPIC,
    STATE_TOPIC,
)
from tests.ros_helpers import fresh_domain_id, ros_context, spin_until  # noqa: E402

DT = 0.04
# This VM stalls for 20-90 ms a few times in 10 s, and other work may share its two
# cores: a state superseded while the MPC was stalled, a late answer or a skipped
# timer tick is not the fault under test (a node that stops answering, answers
# stale states or dies misses far more).  The 2 % bounds of a clean run are
# test_graph_processes' job.
MISS_FRACTION = 0.10  # of the states, left unanswered
RATE_TOLERANCE = 0.10  # of 1/dt, over a few seconds
DDS_MATCH_SKEW_STEPS = 50  # see test_mpc_killed_and_restarted_mid_run
START_TIMEOUT = 60.0  # a process importing rclpy and building the MPC, on a loaded machine
WARN_TIMEOUT, ERROR_TIMEOUT = 0.2, 0.6


@dataclass
class Diag:
    wall: float
    level: int
    values: dict[str, str]


class Observer(Node):
    def __init__(self, **kwargs):
        super().__init__("fault_observer", **kwargs)
        self.states: list[tuple[float, int]] = []  # (wall time, step)
        self.sim_diag: list[Diag] = []
        self.mpc_diag: list[Diag] = []
        self.create_subscription(Odometry, STATE_TOPIC, self._state, CONTROL_QOS)
        # No thrust subscription here: the MPC holds a state until its thrust
        # publisher has matched a subscriber, meant to be the simulator.
        self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._diag, DEFAULT_QOS)

    def _state(self, msg: Odometry) -> None:
        self.states.append((time.monotonic(), round(time_to_nanoseconds(msg.header.stamp) / 4e7)))

    def _diag(self, msg: DiagnosticArray) -> None:
        now = time.monotonic()
        for status in msg.status:
            target = self.mpc_diag if status.name == "mpc" else self.sim_diag
            target.append(Diag(now, diagnostic_level(status), diagnostic_values(status)))

    def last_step(self) -> int:
        return self.states[-1][1] if self.states else -1

    def answered(self, since: int = 0) -> list[int]:
        """Steps the MPC answered, from its diagnostics (index ``since`` on)."""
        return [int(d.values["step"]) for d in self.mpc_diag[since:] if "step" in d.values]


class Graph:
    """The observer on a private context plus the processes of one test."""

    def __init__(self, ctx, tmp_path, domain: int):
        self.env = {
            **os.environ,
            "ROS_DOMAIN_ID": str(domain),
            "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
            "ROS_HOME": str(tmp_path),
            "ROS_LOG_DIR": str(tmp_path / "log"),
            "PYTHONUNBUFFERED": "1",
        }
        self.tmp_path = tmp_path
        self.obs = Observer(context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.obs)
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, str] = {}

    def start(self, name: str, module: str, *params: str) -> subprocess.Popen:
        ros_args = [arg for p in params for arg in ("-p", p)]
        with open(self.tmp_path / f"{name}.log", "w") as log:  # the child keeps its own fd
            proc = subprocess.Popen(
                [sys.executable, "-m", module, "--ros-args", *ros_args],
                env=self.env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.tmp_path / f"{name}.log").read_text()

    def until(self, condition, what: str, timeout: float) -> None:
        if not spin_until(self.executor, condition, timeout, step=0.01):
            raise AssertionError(f"timed out waiting for {what}; {self.alive_report()}")

    def alive_report(self) -> str:
        return "; ".join(
            f"{n}: {'running' if p.poll() is None else f'exit {p.returncode}'}"
            for n, p in self.procs.items()
        )

    def assert_alive(self, *names: str) -> None:
        for name in names:
            assert self.procs[name].poll() is None, f"{name} died:\n{self.log(name)}"

    def kill(self, name: str) -> None:
        proc = self.procs[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10.0)

    def stop(self, name: str, timeout: float = 15.0) -> int:
        """SIGINT, then the exit status (-999 if it had to be killed)."""
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return -999

    def close(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is None:
                self.stop(name)
        self.executor.shutdown()
        self.obs.destroy_node()

    def state_subscribers(self) -> int:
        return self.obs.count_subscribers(STATE_TOPIC)


@pytest.fixture
def graph(tmp_path):
    domain = fresh_domain_id()
    with ros_context(domain) as ctx:
        g = Graph(ctx, tmp_path, domain)
        try:
            yield g
        finally:
            g.close()


def assert_clean_exit(g: Graph, name: str) -> None:
    code = g.stop(name)
    log = g.log(name)
    assert code == 0, f"{name} did not shut down cleanly on SIGINT ({code}):\n{log}"
    assert "Traceback" not in log, f"{name} raised:\n{log}"


def rate_hz(states: list[tuple[float, int]]) -> float:
    return (len(states) - 1) / (states[-1][0] - states[0][0])


def simulator_params(steps: int, subscribers: int) -> tuple[str, ...]:
    return (
        f"steps:={steps}",
        f"wait_for_subscribers:={subscribers}",
        f"command_warn_timeout:={WARN_TIMEOUT}",
        f"command_error_timeout:={ERROR_TIMEOUT}",
    )


# --------------------------------------------------------------------------- tests
def test_mpc_killed_and_restarted_mid_run(graph):
    g, obs = graph, graph.obs
    g.start("mpc1", "quad2d_mpc.mpc_node")
    g.until(lambda: g.state_subscribers() >= 2, "the MPC's state subscription", START_TIMEOUT)
    # observer + MPC listening: the simulator starts at once (it stops itself at 600 steps)
    g.start("sim", "quad2d_sim.simulator_node", *simulator_params(600, 2))
    g.until(lambda: len(obs.answered()) >= 25, "a second of closed loop", START_TIMEOUT)
    assert obs.sim_diag and obs.sim_diag[-1].level == LEVEL_OK

    # SIGKILL the MPC in the middle of the run.
    before_kill = obs.sim_diag[-1]
    g.kill("mpc1")
    t_kill, k_kill, n_sim = time.monotonic(), obs.last_step(), len(obs.sim_diag)
    g.until(
        lambda: any(d.level == LEVEL_ERROR for d in obs.sim_diag[n_sim:]),
        "the simulator's ERROR",
        ERROR_TIMEOUT + 3.0,
    )
    g.assert_alive("sim")

    # A new MPC comes up and takes over: the simulator's level goes back to OK
    # (published on the tick after the first valid command).  The takeover is
    # timed at the simulator: this observer may discover the new MPC later.
    n_mpc = len(obs.mpc_diag)
    g.start("mpc2", "quad2d_mpc.mpc_node")
    n_err = len(obs.sim_diag)
    g.until(
        lambda: any(d.level == LEVEL_OK for d in obs.sim_diag[n_err:]),
        "the simulator's level back to OK",
        START_TIMEOUT,
    )
    ok = next(d for d in obs.sim_diag[n_err:] if d.level == LEVEL_OK)
    g.until(lambda: len(obs.answered(n_mpc)) >= 25, "a second of the new MPC", 15.0)
    g.assert_alive("sim", "mpc2")
    assert_clean_exit(g, "mpc2")
    assert_clean_exit(g, "sim")
    assert g.procs["mpc1"].returncode == -signal.SIGKILL

    # The simulator kept stepping through the outage: every state, at its rate.
    steps = [k for _, k in obs.states]
    assert steps == list(range(steps[-1] + 1)), "the state stream has gaps or repeats"
    outage = [(t, k) for t, k in obs.states if t_kill <= t <= ok.wall]
    assert len(outage) >= 0.95 * (ok.wall - t_kill) / DT
    rate = rate_hz(outage)
    assert abs(rate - 1.0 / DT) <= RATE_TOLERANCE / DT, f"outage rate {rate:.2f} Hz"

    # Its diagnostics: OK, then WARN, then ERROR, by the seconds since the last command.
    outage_diag = [d for d in obs.sim_diag[n_sim:] if d.wall < ok.wall]
    levels = [d.level for d in outage_diag]
    assert LEVEL_WARN in levels and LEVEL_ERROR in levels, levels
    first_warn, first_error = levels.index(LEVEL_WARN), levels.index(LEVEL_ERROR)
    assert first_warn < first_error and LEVEL_OK not in levels[first_warn:], levels
    assert set(levels[first_error:]) == {LEVEL_ERROR}
    warn, error = outage_diag[first_warn], outage_diag[first_error]
    assert WARN_TIMEOUT < float(warn.values["seconds_since_command"]) <= ERROR_TIMEOUT + DT
    assert float(error.values["seconds_since_command"]) > ERROR_TIMEOUT
    # each published on the tick the level changed, not a second later
    assert float(warn.values["seconds_since_command"]) < WARN_TIMEOUT + 2 * DT + 0.1
    assert float(error.values["seconds_since_command"]) < ERROR_TIMEOUT + 2 * DT + 0.1
    assert error.wall - t_kill < ERROR_TIMEOUT + 0.3, "the ERROR came late"

    # Stale ticks: one per step without a command.
    k_ok = int(ok.values["step"])
    stale_grown = int(ok.values["stale_ticks"]) - int(before_kill.values["stale_ticks"])
    assert k_ok - k_kill - 3 <= stale_grown <= k_ok - int(before_kill.values["step"])
    assert int(error.values["stale_ticks"]) > int(before_kill.values["stale_ticks"])
    assert ok.values["rejected_commands"] == "0"

    # The new MPC answers its first state within two ticks.  Timed here: each
    # answer's diagnostics against the arrival of the state it answers (this
    # observer may discover the new MPC late and miss its first messages, but
    # what it receives arrives as sent).  A stale state from a backlog would be
    # answered long after it was sent.
    new_diag = obs.mpc_diag[n_mpc:]
    new = [d.values for d in new_diag]
    answered = [int(v["step"]) for v in new]
    assert answered == sorted(set(answered))
    span = answered[-1] - answered[0] + 1
    assert len(answered) >= span - max(2, MISS_FRACTION * span), "the new MPC skipped states"
    state_wall = {k: t for t, k in reversed(obs.states)}
    lags = [d.wall - state_wall[int(d.values["step"])] for d in new_diag]
    first_state = answered[0] - (int(new[0]["ticks"]) - 1)  # from its tick counter
    print(
        f"new MPC: first state {first_state} (seen from tick {new[0]['ticks']}), answered "
        f"{lags[0] * 1e3:.0f} ms after it; median lag {sorted(lags)[len(lags) // 2] * 1e3:.0f} ms"
    )
    assert lags[0] < 2 * DT, f"the new MPC answered {lags[0] * 1e3:.0f} ms after the state"
    assert sum(lag < 2 * DT for lag in lags) >= 0.9 * len(lags)

    # The simulator took the command over: the last tick without one is just before
    # that answer -- or later by the time DDS takes to match the new MPC's command
    # writer at the simulator, which can trail the opposite direction (measured
    # here: no tick later in 11 of 12 restarts, 10 ticks in one).
    last_stale = int(ok.values["last_stale_step"])
    assert first_state - 2 <= last_stale <= first_state + DDS_MATCH_SKEW_STEPS, (
        f"the simulator had no command until after state {last_stale}, "
        f"the new MPC's first state was {first_state}"
    )
    last = new[-1]
    assert last["time_jumps"] == "0" and last["rejected_states"] == "0"
    assert int(last["fallbacks"]) <= 2  # a stall before the first iterate falls back
    # From then on few stale ticks (late answers on a loaded machine), not one per step.
    final = obs.sim_diag[-1].values
    stale_since = int(final["stale_ticks"]) - int(ok.values["stale_ticks"])
    assert stale_since <= 0.25 * (int(final["step"]) - k_ok), "the new MPC left stale ticks"


def test_simulator_restarted_while_the_mpc_runs(graph):
    g, obs = graph, graph.obs
    g.start("mpc", "quad2d_mpc.mpc_node")
    g.until(lambda: g.state_subscribers() >= 2, "the MPC's state subscription", START_TIMEOUT)
    g.start("sim1", "quad2d_sim.simulator_node", *simulator_params(600, 2))
    # the first run goes further than the whole second one: every new stamp is earlier
    steps = 40
    g.until(lambda: len(obs.answered()) >= steps + 20, "the first run", START_TIMEOUT)
    g.kill("sim1")
    n_mpc_diag, n_states = len(obs.mpc_diag), len(obs.states)
    assert obs.mpc_diag[-1].values["time_jumps"] == "0"

    g.start("sim2", "quad2d_sim.simulator_node", *simulator_params(steps, 2))
    g.until(
        lambda: any(d.values.get("finished") == "True" for d in obs.sim_diag),
        "the second run to finish",
        START_TIMEOUT + steps * DT,
    )

    def second_run() -> list[Diag]:
        # what the MPC said after the jump (answers to sim1's last states may trail in)
        return [d for d in obs.mpc_diag[n_mpc_diag:] if d.values["time_jumps"] != "0"]

    g.until(
        lambda: any(d.values["step"] == str(steps) for d in second_run()),
        "the answer to the last state",
        5.0,
    )
    g.assert_alive("mpc")
    assert_clean_exit(g, "mpc")
    assert_clean_exit(g, "sim2")

    # Anything after the kill from the first run came first and continued it.
    trailing = obs.mpc_diag[n_mpc_diag:]
    n_old = len(trailing) - len(second_run())
    assert all(d.values["time_jumps"] == "0" for d in trailing[:n_old])
    old = obs.mpc_diag[: n_mpc_diag + n_old]
    last_old = int(old[-1].values["step"])
    states = [k for _, k in obs.states[n_states:]]
    restart = states.index(0)
    assert all(k > 2 for k in states[:restart])
    # The second run went from state 0 to the end.
    assert states[restart:] == list(range(steps + 1))

    # The MPC noticed time going backwards once, started cold, and answered on.
    new = second_run()
    answered = [int(d.values["step"]) for d in new]
    assert answered[0] <= 2 and steps < last_old
    assert all(d.values["time_jumps"] == "1" for d in new)
    assert answered == sorted(set(answered)) and answered[-1] == steps
    assert len(answered) >= steps + 1 - max(2, MISS_FRACTION * (steps + 1)), answered
    # ERROR only with a fallback command (a stall before the first iterate), rarely
    errors = [d for d in new if d.level == LEVEL_ERROR]
    assert len(errors) == int(new[-1].values["fallbacks"]) - int(old[-1].values["fallbacks"])
    assert int(new[-1].values["fallbacks"]) <= 2, [d.values for d in errors]
    assert new[-1].values["rejected_states"] == "0"
    assert int(new[-1].values["ticks"]) == int(old[-1].values["ticks"]) + len(new)
    sim2_final = next(d for d in reversed(obs.sim_diag) if d.values.get("finished") == "True")
    assert sim2_final.values["step"] == str(steps)
    assert sim2_final.values["rejected_commands"] == "0"


def test_disturbance_node_absent_nothing_waits(graph):
    g, obs = graph, graph.obs
    g.start("mpc", "quad2d_mpc.mpc_node")
    g.until(lambda: g.state_subscribers() >= 2, "the MPC's state subscription", START_TIMEOUT)
    steps = 75
    g.start("sim", "quad2d_sim.simulator_node", *simulator_params(steps, 2))
    g.until(
        lambda: any(d.values.get("finished") == "True" for d in obs.sim_diag),
        "the run to finish",
        START_TIMEOUT + steps * DT,
    )
    g.until(lambda: steps in obs.answered(), "the answer to the last state", 5.0)
    assert obs.count_publishers(DISTURBANCE_TOPIC) == 0  # really absent
    g.assert_alive("mpc", "sim")
    assert_clean_exit(g, "mpc")
    assert_clean_exit(g, "sim")

    assert [k for _, k in obs.states] == list(range(steps + 1))
    rate = rate_hz(obs.states)
    assert abs(rate - 1.0 / DT) <= RATE_TOLERANCE / DT, f"state rate {rate:.2f} Hz"
    answered = obs.answered()
    assert answered[0] <= 2 and answered == sorted(set(answered))
    assert len(answered) >= steps + 1 - max(2, MISS_FRACTION * (steps + 1))
    final = next(d for d in reversed(obs.sim_diag) if d.values.get("finished") == "True")
    assert final.level == LEVEL_OK
    assert final.values["disturbances_applied"] == "0"
    assert final.values["rejected_disturbances"] == "0"
    assert int(final.values["stale_ticks"]) <= 0.1 * steps + 2  # the MPC kept up
    assert int(obs.mpc_diag[-1].values["fallbacks"]) <= 2
