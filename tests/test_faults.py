"""Faults where the fault is a process: nodes killed, restarted, or never started.

The executables run as OS processes over DDS in realtime (isolated domain,
localhost discovery only); the test's own node observes states, thrusts and
``/diagnostics``.  Each test asserts that the surviving nodes stayed up (and
shut down cleanly on SIGINT, with no traceback in their logs), what they
published, and their counters.
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")

from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from quad2d_msgs_util import (  # noqa: E402
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    odometry_to_state,
    path_to_states,
    state_to_odometry,
)
from quad2d_msgs_util.markers import THRUST1_ID, THRUST2_ID  # noqa: E402
from quad2d_sim.geometry import THRUST_ARROW_SCALE  # noqa: E402
from quad2d_sim.model import (  # noqa: E402
    OMEGA,
    PX,
    PY,
    STATE_DIM,
    THETA,
    VX,
    VY,
    QuadrotorParams,
    euler_step,
)
from quad2d_sim.ros.common import (  # noqa: E402
    CONTROL_QOS,
    DISTURBANCE_TOPIC,
    FLUSH_TIMEOUT,
    STATE_TOPIC,
    flush_publishers,
)
from quad2d_sim.ros.processes import NodeProcess, ProcessGroup, ros_env  # noqa: E402
from quad2d_sim.simulation import PushSequence  # noqa: E402
from tests.ros_helpers import (  # noqa: E402
    Diag,
    Observer,
    arrival_rate_hz,
    fresh_domain_id,
    ros_context,
    spin_until,
)
from tests.scenarios import offline_run  # noqa: E402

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


class Graph:
    """The observer on a private context plus the processes of one test."""

    def __init__(self, ctx, tmp_path, domain: int):
        self.env = ros_env(domain, tmp_path)
        self.tmp_path = tmp_path
        self.obs = Observer(
            "fault_observer", thrusts=False, pushes=True, markers=True, plans=True, context=ctx
        )
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.obs)
        self.procs = ProcessGroup(self.env, tmp_path)
        self._clients: dict[str, AsyncParameterClient] = {}

    def start(self, name: str, module: str, *params: str) -> NodeProcess:
        ros_args = [arg for p in params for arg in ("-p", p)]
        return self.procs.start(name, module, "--ros-args", *ros_args)

    def log(self, name: str) -> str:
        return self.procs[name].log()

    def until(self, condition, what: str, timeout: float) -> None:
        if not spin_until(self.executor, condition, timeout, step=0.01):
            last = [
                f"{label} {d[-1].level} {d[-1].message!r} {d[-1].values}"
                for label, d in (("sim", self.obs.sim_diag), ("mpc", self.obs.mpc_diag))
                if d
            ]
            raise AssertionError(
                f"timed out waiting for {what}; {self.alive_report()}; last state step "
                f"{self.obs.last_step()}; last diagnostics: {'; '.join(last)}"
            )

    def alive_report(self) -> str:
        return "; ".join(
            f"{n}: {'running' if p.running else f'exit {p.returncode}'}"
            for n, p in self.procs.children.items()
        )

    def assert_alive(self, *names: str) -> None:
        for name in names:
            assert self.procs[name].running, f"{name} died:\n{self.log(name)}"

    def kill(self, name: str) -> None:
        self.procs[name].kill()

    def stop(self, name: str, timeout: float = 15.0) -> int:
        """SIGINT, then the exit status (KILLED if it had to be killed)."""
        return self.procs[name].stop(timeout)

    def close(self) -> None:
        self.procs.stop_all()
        self.executor.shutdown()
        self.obs.destroy_node()

    def start_mpc(self, name: str, *params: str) -> NodeProcess:
        """Start an MPC and wait until it listens to the states (with the observer: 2)."""
        proc = self.start(name, "quad2d_mpc.ros.mpc_node", *params)
        self.until(
            lambda: self.state_subscribers() >= 2, "the MPC's state subscription", START_TIMEOUT
        )
        return proc

    def state_subscribers(self) -> int:
        return self.obs.count_subscribers(STATE_TOPIC)

    def parameter_client(self, node: str) -> AsyncParameterClient:
        """The node's parameter client, its services discovered (ahead of a timed change)."""
        client = self._clients.get(node)
        if client is None:
            client = self._clients[node] = AsyncParameterClient(self.obs, node)
        self.until(client.services_are_ready, f"{node}'s parameter services", START_TIMEOUT)
        return client

    def set_parameters(self, node: str, *params: Parameter, atomically: bool = False) -> None:
        """Set parameters of a node over its parameter services; asserts they were accepted."""
        client = self.parameter_client(node)
        call = client.set_parameters_atomically if atomically else client.set_parameters
        future = call(list(params))
        self.until(future.done, f"{node} to take {[p.name for p in params]}", 15.0)
        response = future.result()
        results = [response.result] if atomically else response.results
        for p, result in zip(params, results):
            assert result.successful, f"{node} refused {p.name}: {result.reason}"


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
    return arrival_rate_hz([t for t, _ in states])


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
    g.start_mpc("mpc1")
    # observer + MPC listening: the simulator starts at once (it stops itself at 600 steps)
    g.start("sim", "quad2d_sim.ros.simulator_node", *simulator_params(600, 2))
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
    g.start("mpc2", "quad2d_mpc.ros.mpc_node")
    n_err = len(obs.sim_diag)
    g.until(
        lambda: any(d.level == LEVEL_OK for d in obs.sim_diag[n_err:]),
        "the simulator's level back to OK",
        START_TIMEOUT,
    )
    ok = next(d for d in obs.sim_diag[n_err:] if d.level == LEVEL_OK)
    g.until(
        lambda: len(obs.answered(n_mpc)) >= 25 and obs.has_state(obs.answered(n_mpc)[-1]),
        "a second of the new MPC (and the state of its last answer)",
        15.0,
    )
    g.assert_alive("sim", "mpc2")
    assert_clean_exit(g, "mpc2")
    assert_clean_exit(g, "sim")
    assert g.procs["mpc1"].returncode == -signal.SIGKILL

    # The simulator kept stepping through the outage: every state, at its rate.
    steps = obs.state_steps()
    assert steps == list(range(steps[-1] + 1)), "the state stream has gaps or repeats"
    # (a starting MPC process loads both cores for a few seconds; rcl's wall
    # timer skips periods it is late for, so the rate may dip: 91 % was seen
    # with one core kept busy besides; the simulator reports it as real_time_factor)
    outage = [(t, k) for t, k in obs.states if t_kill <= t <= ok.wall]
    assert len(outage) >= 0.85 * (ok.wall - t_kill) / DT
    rate = rate_hz(outage)
    assert abs(rate - 1.0 / DT) <= 1.5 * RATE_TOLERANCE / DT, f"outage rate {rate:.2f} Hz"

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

    # Stale ticks: one per step without a command.  Fresh ones in (k_kill, k_ok]: the
    # states the simulator sent before the kill that this observer had not seen yet
    # (up to 2 steps behind it) and mpc1 answered, and the 1-2 around the takeover.
    k_ok = int(ok.values["step"])
    stale_grown = int(ok.values["stale_ticks"]) - int(before_kill.values["stale_ticks"])
    assert k_ok - k_kill - 4 <= stale_grown <= k_ok - int(before_kill.values["step"])
    assert int(error.values["stale_ticks"]) > int(before_kill.values["stale_ticks"])
    assert ok.values["rejected_commands"] == "0"

    # The new MPC answers its states at their rate, each soon after it arrives.
    # Counted by the MPC itself (its tick counter against the steps it answered):
    # this observer discovers the new MPC late, and right after that match its
    # diagnostics may come late (once in a full run the first one came 348 ms after
    # its state; the MPC's median answer took 17 ms).  A stale state from a backlog
    # would be answered long after it was sent.
    new_diag = obs.mpc_diag[n_mpc:]
    new = [d.values for d in new_diag]
    answered = [int(v["step"]) for v in new]
    assert answered == sorted(set(answered))
    span = answered[-1] - answered[0] + 1
    ticks_spanned = int(new[-1]["ticks"]) - int(new[0]["ticks"]) + 1
    skipped = span - ticks_spanned
    assert skipped <= max(2, MISS_FRACTION * span), (
        f"the new MPC skipped {skipped} of states {answered[0]}..{answered[-1]} "
        f"(its ticks {new[0]['ticks']}..{new[-1]['ticks']}); received {answered}, "
        f"solve times {[round(float(v['solve_time_ms'])) for v in new]} ms"
    )
    state_wall = {k: t for t, k in reversed(obs.states)}
    lags = [d.wall - state_wall[int(d.values["step"])] for d in new_diag]
    first_state = answered[0] - (int(new[0]["ticks"]) - 1)  # from its tick counter
    print(
        f"new MPC: first state {first_state} (seen from tick {new[0]['ticks']}), answered "
        f"{lags[0] * 1e3:.0f} ms after it; median lag {sorted(lags)[len(lags) // 2] * 1e3:.0f} ms"
    )
    prompt = sum(lag < 2 * DT for lag in lags)
    assert prompt >= 0.9 * len(lags), (
        f"{len(lags) - prompt} of {len(lags)} answers came 2 ticks or more after their "
        f"state: {[round(lag * 1e3) for lag in lags]} ms"
    )
    assert sorted(lags)[len(lags) // 2] < DT, "the new MPC's answers lag by a tick or more"

    # The simulator took the command over: the last tick without one is just before
    # that answer -- or later by the time DDS takes to match the new MPC's command
    # writer at the simulator, which can trail the opposite direction (measured
    # here: no tick later in 11 of 12 restarts, 10 ticks in one).
    # (first_state comes from the tick counter, so it is an upper bound on the new MPC's
    # first answer: a state it skipped while it was starting is not in the count.)
    last_stale = int(ok.values["last_stale_step"])
    assert k_kill <= last_stale <= first_state + DDS_MATCH_SKEW_STEPS, (
        f"the simulator had no command until after state {last_stale}, "
        f"the new MPC's first state was {first_state} (killed at {k_kill})"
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
    g.start_mpc("mpc")
    g.start("sim1", "quad2d_sim.ros.simulator_node", *simulator_params(600, 2))
    # the first run goes further than the whole second one: every new stamp is earlier
    steps = 40
    g.until(lambda: len(obs.answered()) >= steps + 20, "the first run", START_TIMEOUT)
    g.kill("sim1")
    n_mpc_diag, n_states = len(obs.mpc_diag), len(obs.states)
    assert obs.mpc_diag[-1].values["time_jumps"] == "0"

    g.start("sim2", "quad2d_sim.ros.simulator_node", *simulator_params(steps, 2))
    g.until(
        lambda: any(d.values.get("finished") == "True" for d in obs.sim_diag),
        "the second run to finish",
        START_TIMEOUT + steps * DT,
    )

    def second_run() -> list[Diag]:
        # what the MPC said after the jump (answers to sim1's last states may trail in)
        return [d for d in obs.mpc_diag[n_mpc_diag:] if d.values["time_jumps"] != "0"]

    def second_states() -> list[int]:
        states = [k for _, k in obs.states[n_states:]]
        return states[states.index(0) :] if 0 in states else []

    # (the state and the answer come over different paths: wait for both)
    g.until(
        lambda: (
            any(d.values["step"] == str(steps) for d in second_run()) and steps in second_states()
        ),
        "the last state and its answer",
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
    # The second run went from state 0 to the end (state 0 re-sent until its answer came:
    # the start hand-shake, wait_for_controller).
    folded = obs.state_steps()
    second = folded[len(folded) - 1 - folded[::-1].index(0) :]  # from the last state 0 on
    assert second == list(range(steps + 1))

    # The MPC noticed time going backwards once, started cold, and answered on.
    new = second_run()
    answered = [int(d.values["step"]) for d in new]
    assert answered[0] <= 2 and steps < last_old
    assert all(d.values["time_jumps"] == "1" for d in new)
    assert answered == sorted(set(answered)) and answered[-1] == steps
    # Few skipped, or one stall: the MPC was seen to stop answering for ~0.35 s
    # once, 1-2 s into the new run, in 4 of ~32 runs here, solve times <= 15 ms
    # (cause not found; the suspect is Fast DDS matching the new simulator).
    gaps = [b - a - 1 for a, b in zip(answered, answered[1:]) if b - a > 1]
    few = sum(gaps) <= max(2, MISS_FRACTION * (steps + 1))
    assert few or (len(gaps) == 1 and gaps[0] <= 10), (
        f"answered {answered}; solve ms {[round(float(d.values['solve_time_ms'])) for d in new]}"
    )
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
    g.start_mpc("mpc")
    steps = 75
    g.start("sim", "quad2d_sim.ros.simulator_node", *simulator_params(steps, 2))
    g.until(
        lambda: any(d.values.get("finished") == "True" for d in obs.sim_diag),
        "the run to finish",
        START_TIMEOUT + steps * DT,
    )
    g.until(lambda: obs.has_last(steps), "the last state and its answer", 5.0)
    assert obs.count_publishers(DISTURBANCE_TOPIC) == 0  # really absent
    g.assert_alive("mpc", "sim")
    assert_clean_exit(g, "mpc")
    assert_clean_exit(g, "sim")

    assert obs.state_steps() == list(range(steps + 1))
    rate = rate_hz(obs.states)
    assert abs(rate - 1.0 / DT) <= RATE_TOLERANCE / DT, f"state rate {rate:.2f} Hz"
    answered = obs.answered()
    # The first answer waits for the MPC's thrust writer to match the simulator
    # (discovery, not the disturbance node): 10 ticks once in the restart test above.
    start = answered[0]
    assert start <= 12 and answered == sorted(set(answered))
    assert len(answered) >= steps + 1 - start - max(2, MISS_FRACTION * (steps + 1))
    final = next(d for d in reversed(obs.sim_diag) if d.values.get("finished") == "True")
    assert final.level == LEVEL_OK
    assert abs(float(final.values["real_time_factor"]) - 1.0) <= RATE_TOLERANCE, final.values
    assert final.values["disturbances_applied"] == "0"
    assert final.values["rejected_disturbances"] == "0"
    assert int(final.values["stale_ticks"]) <= start + 0.1 * steps + 2  # the MPC kept up
    assert int(obs.mpc_diag[-1].values["fallbacks"]) <= 2


# ------------------------------------------------------- solver failure, late pushes
PARAMS = QuadrotorParams()  # the nodes' defaults
HORIZON = 50  # the MPC's default
PERIOD = 25  # the disturbance node's default period_steps


def states_by_step(obs: Observer) -> dict[int, np.ndarray]:
    """Every state received (the last copy of a re-sent one), theta unwrapped along the steps."""
    out, hint = {}, 0.0
    for k in sorted(obs.state_msgs):
        out[k] = odometry_to_state(obs.state_msgs[k], theta_hint=hint)
        hint = out[k][THETA]
    return out


def command_of(d: Diag) -> np.ndarray:
    """The command of an MPC tick, from its diagnostics (floats are written exactly)."""
    return np.array([float(d.values["u1"]), float(d.values["u2"])])


def applied_thrust(markers: MarkerArray) -> np.ndarray:
    """The thrusts the simulator stepped with, from the arrows it publishes with the new state."""
    arrows = {m.id: m for m in markers.markers}
    u = []
    for marker_id in (THRUST1_ID, THRUST2_ID):
        start, end = arrows[marker_id].points
        u.append(np.hypot(end.x - start.x, end.y - start.y) / THRUST_ARROW_SCALE)
    return np.array(u)


def finished(obs: Observer) -> Diag | None:
    return next((d for d in reversed(obs.sim_diag) if d.values.get("finished") == "True"), None)


def test_solver_failure_falls_back_to_the_shifted_plan_and_recovers(graph):
    """Every QP fails (an iteration limit no QP can meet, set at run time), then works again.

    Lockstep, so the fallback's commands are the only ones the simulator steps
    with: the states it publishes meanwhile are the last plan's, shifted.
    """
    g, obs = graph, graph.obs
    steps = 200
    # PIQP needs about a dozen interior-point iterations on every QP, so a limit
    # of 1 fails them all (the active-set default often settles in one).
    g.start_mpc("mpc", "lockstep:=true", "solver:=piqp-persistent")
    g.parameter_client("mpc")  # discovered before the run: both changes land within it
    g.start(
        "sim",
        "quad2d_sim.ros.simulator_node",
        "mode:=lockstep",
        f"steps:={steps}",
        "wait_for_subscribers:=2",
    )
    g.until(lambda: obs.last_step() >= 30, "30 steps of closed loop", START_TIMEOUT)
    g.set_parameters("mpc", Parameter("qp_max_iterations", value=1))
    g.until(
        lambda: sum(d.level == LEVEL_ERROR for d in obs.mpc_diag) >= 8,
        "fallback commands",
        30.0,
    )
    g.set_parameters("mpc", Parameter("qp_max_iterations", value=0))
    g.until(lambda: finished(obs) is not None, "the run to finish", 120.0)
    g.until(lambda: obs.has_last(steps), "the last state and its answer", 10.0)
    g.assert_alive("mpc", "sim")
    assert_clean_exit(g, "mpc")
    assert_clean_exit(g, "sim")

    diag = [d for d in obs.mpc_diag if "step" in d.values]
    errors = [d for d in diag if d.level == LEVEL_ERROR]
    first, last = int(errors[0].values["step"]), int(errors[-1].values["step"])
    assert 30 <= first and last - first + 1 >= 8
    # One window of fallbacks, every tick in it counted; ERROR exactly there.
    final = diag[-1].values
    assert int(final["ticks"]) == steps + 1
    assert errors[0].values["fallbacks"] == "1"
    assert int(final["fallbacks"]) == last - first + 1
    for d in diag:
        inside = first <= int(d.values["step"]) <= last
        assert (d.level == LEVEL_ERROR) == inside, (d.values["step"], d.message)
    # ... with the reason: the QP solver stopped at its iteration limit.
    for d in errors:
        assert d.message.startswith("fallback command: SQP qp_failed"), d.message
        assert "MAX_ITER" in d.message and "MAX_ITER" in d.values["qp_status"]
        assert d.values["sqp_status"] == "qp_failed" and d.values["sqp_iterations"] == "0"
    # Commands finite and in the bounds throughout (the simulator clamped none).
    u = np.array([command_of(d) for d in diag])
    assert np.all(np.isfinite(u))
    assert u.min() >= PARAMS.thrust_min and u.max() <= PARAMS.thrust_max
    sim_final = finished(obs).values
    assert sim_final["step"] == str(steps)
    assert sim_final["clamped_commands"] == "0" and sim_final["rejected_commands"] == "0"
    assert sim_final["unexpected_commands"] == "0"
    assert sorted({k for _, k in obs.states}) == list(range(steps + 1))

    # The fallback flew the plan of the last good tick, shifted by the steps since.
    assert first - 1 in obs.plans, "the last plan before the failure did not arrive"
    assert not [k for k in obs.plans if first <= k <= last]  # no plan from a fallback
    x = states_by_step(obs)
    _, px, py, theta = path_to_states(obs.plans[first - 1], theta_hint=x[first - 1][THETA])
    for k in range(first, min(last + 1, first - 1 + HORIZON) + 1):
        j = k - (first - 1)
        np.testing.assert_allclose(
            x[k][[PX, PY, THETA]], [px[j], py[j], theta[j]], rtol=0, atol=1e-6, err_msg=f"{k}"
        )
    assert np.abs(u[[int(d.values["step"]) for d in errors]] - PARAMS.hover_thrust).max() > 0.1

    # Recovered once the limit was lifted: the next tick solved, converged solves followed.
    after = [d for d in diag if int(d.values["step"]) > last]
    assert int(after[0].values["sqp_iterations"]) > 0
    converged = [d for d in after if d.values["sqp_status"] == "converged"]
    assert converged and all(d.level == LEVEL_OK and d.message == "converged" for d in converged)
    assert len(converged) >= 0.5 * len(after)
    assert final["time_jumps"] == "0" and final["rejected_states"] == "0"


def test_unreachable_altitude_bound_falls_back_to_hover_and_recovers(graph):
    """py >= 1 m as a hard bound, from the ground: no control meets it two steps on, so
    every QP is infeasible from the start (no plan yet: hover); realtime."""
    g, obs = graph, graph.obs
    g.start_mpc("mpc", "altitude_constraint:=hard", "py_min:=1.0")
    g.start("sim", "quad2d_sim.ros.simulator_node", *simulator_params(0, 2))
    g.until(
        lambda: sum(d.level == LEVEL_ERROR for d in obs.mpc_diag) >= 25,
        "a second of fallback commands",
        START_TIMEOUT,
    )
    failing = list(obs.mpc_diag)  # all before the bound is lifted
    k_fail = int(failing[-1].values["step"])
    g.set_parameters(
        "mpc",
        Parameter("altitude_constraint", value="soft"),
        Parameter("py_min", value=0.0),
        atomically=True,
    )
    n_set = len(obs.mpc_diag)
    g.until(
        lambda: any(d.level == LEVEL_OK for d in obs.mpc_diag[n_set:]),
        "a converged solve",
        30.0,
    )
    k_ok = next(int(d.values["step"]) for d in obs.mpc_diag[n_set:] if d.level == LEVEL_OK)
    # Fly on until the reference has been up at 3 m for a while (loop steps 45-79).
    target = next(k for k in range(k_ok + 25, k_ok + 200) if 45 <= k % 100 < 80)
    g.until(
        lambda: (
            max(obs.answered()) >= target
            and set(range(k_ok, target + 1)) <= {k for _, k in obs.states}
        ),
        "the climb to the loop's top (answers and states)",
        20.0,
    )
    g.assert_alive("mpc", "sim")
    assert_clean_exit(g, "mpc")
    assert_clean_exit(g, "sim")

    # Every tick fell back, said why at ERROR, and was counted.
    for d in failing:
        assert d.level == LEVEL_ERROR, d.message
        # (a QP that failed after a stall past the tick budget is reported as the
        # budget's: sqp.py names the status by the clock first; the QP's own is kept)
        assert d.values["sqp_status"] in ("qp_failed", "budget_exhausted"), d.message
        assert d.message.startswith("fallback command: SQP"), d.message
        assert "INFEASIBLE" in d.message and "INFEASIBLE" in d.values["qp_status"], d.message
        assert d.values["fallbacks"] == d.values["ticks"]
        # no plan to shift: hover, finite and within the bounds
        np.testing.assert_array_equal(command_of(d), [PARAMS.hover_thrust] * 2)
    # Hover held the quadrotor at rest, exactly.
    x = states_by_step(obs)
    resting = np.array([x[k] for k in sorted(x) if k <= k_fail])
    assert len(resting) >= 25 and np.abs(resting).max() < 1e-9
    # Commands kept coming: once they flow, the simulator never went ERROR.  (Before
    # the first one it may: that waits for the MPC's thrust writer to match.)
    flowing = next(
        i
        for i, d in enumerate(obs.sim_diag)
        if int(d.values["step"]) > 0 and float(d.values["seconds_since_command"]) < WARN_TIMEOUT
    )
    assert not [d for d in obs.sim_diag[flowing:] if d.level == LEVEL_ERROR]

    # Recovered: after the first tick that solved, no fallback again; converged solves.
    # (counted from the parameter service's answer: until then the bound was on)
    later = obs.mpc_diag[n_set:]
    solved = next(i for i, d in enumerate(later) if d.level != LEVEL_ERROR)
    assert solved <= 2, "more than a stall's worth of fallbacks after the bound was lifted"
    assert all(d.level != LEVEL_ERROR for d in later[solved:])
    assert later[-1].values["fallbacks"] == later[solved].values["fallbacks"]
    assert any(d.values["sqp_status"] == "converged" for d in later[solved:])
    assert later[-1].values["rejected_states"] == "0" and later[-1].values["time_jumps"] == "0"
    assert max(x[k][PY] for k in range(k_ok, target + 1)) > 1.0  # it took off


def test_disturbance_node_started_late_realtime(graph):
    """Realtime: nothing waits; pushes begin with the first period step the node sees, each
    the draw of its period (as if it had run from the start), applied once, after its stamp."""
    g, obs = graph, graph.obs
    seed = 5
    g.start_mpc("mpc")
    g.start("sim", "quad2d_sim.ros.simulator_node", *simulator_params(0, 2))
    g.until(lambda: obs.last_step() >= 40, "40 steps without a disturbance node", START_TIMEOUT)
    k_launch = obs.last_step()
    # the closed loop did not wait for it (answers come over their own path)
    g.until(lambda: len(obs.answered()) >= 30, "30 answers without a disturbance node", 5.0)
    g.start("dist", "quad2d_sim.ros.disturbance_node", f"seed:={seed}")
    g.until(lambda: len(obs.pushes) >= 3, "three pushes", START_TIMEOUT + 4 * PERIOD * DT)
    # Stop stepping 12 steps after a period step, so every push sent has time to land.
    g.parameter_client("simulator")  # discovered before `end` is chosen
    end = (obs.last_step() // PERIOD + 2) * PERIOD + 12
    g.set_parameters("simulator", Parameter("steps", value=end))
    g.until(lambda: finished(obs) is not None, "the run to finish", 30.0)
    assert finished(obs).values["step"] == str(end), "the new step count came too late"
    # (markers 1..end: the one of state 0 may go out before this reader matched)
    g.until(lambda: all(k in obs.markers for k in range(1, end + 1)), "every marker", 5.0)
    g.until(lambda: obs.has_state(end), "the last state", 5.0)
    g.assert_alive("mpc", "sim", "dist")
    for name in ("dist", "mpc", "sim"):
        assert_clean_exit(g, name)

    assert obs.state_steps() == list(range(end + 1))
    answered = obs.answered()
    assert len(answered) >= end + 1 - max(2, MISS_FRACTION * (end + 1))
    # What the simulator applied: each state minus the Euler step from the one before
    # under the thrusts it stepped with (shown by its markers) leaves only the pushes.
    x = states_by_step(obs)
    residual = np.array(
        [
            x[k + 1] - euler_step(x[k], applied_thrust(obs.markers[k + 1]), PARAMS)
            for k in range(end)
        ]
    )
    assert np.abs(residual[:, [PX, PY, THETA]]).max() < 1e-9  # pushes change velocities only
    velocity = residual[:, [VX, VY, OMEGA]]
    pushed = [k for k in range(end) if np.abs(velocity[k]).max() > 1e-6]
    # The node's pushes: every period step from the first one it saw after its launch,
    # each the draw of its period (as if it had run from the start).  This observer
    # may discover the node later than the simulator does, so it can miss the first.
    sequence = PushSequence(seed, 1.0)
    first = pushed[0] // PERIOD * PERIOD
    assert first > k_launch
    expected = list(range(first, end, PERIOD))
    assert len(pushed) == len(expected), (pushed, expected)
    for k, j in zip(pushed, expected):
        # on the first tick after it arrived: never before its stamp, before the next push
        assert j <= k < j + PERIOD, (k, j)
        np.testing.assert_allclose(velocity[k], sequence.push(j // PERIOD), rtol=0, atol=1e-8)
    # (the node publishes once any reader matched: this observer may also see a
    # push that came before the simulator's reader matched, so stamps[0] < first)
    stamps = [j for j, _ in obs.pushes]
    assert stamps and stamps == list(range(stamps[0], end + 1, PERIOD)) and stamps[0] > k_launch
    for j, push in obs.pushes:
        np.testing.assert_array_equal(push, sequence.push(j // PERIOD))
    sim_final = finished(obs).values
    assert sim_final["disturbances_applied"] == str(len(expected))
    assert sim_final["rejected_disturbances"] == "0"


def test_disturbance_node_started_late_lockstep_hand_shake(graph):
    """Lockstep with lockstep_disturbance_period: the simulator waits at state 0 for push 0
    (WARN, naming it; state 0 re-sent), and the late run equals the offline one."""
    g, obs = graph, graph.obs
    steps, seed = 60, 4
    g.start_mpc("mpc", "lockstep:=true")
    g.start(
        "sim",
        "quad2d_sim.ros.simulator_node",
        "mode:=lockstep",
        f"steps:={steps}",
        "wait_for_subscribers:=2",
        f"lockstep_disturbance_period:={PERIOD}",
        "lockstep_resend_period:=0.4",
        f"command_warn_timeout:={WARN_TIMEOUT}",
        f"command_error_timeout:={ERROR_TIMEOUT}",
    )
    g.until(lambda: 0 in obs.answered(), "the answer to state 0", START_TIMEOUT)
    # Waiting past the error timeout, and the state re-sent (for the node that is not up).
    g.until(lambda: sum(k == 0 for _, k in obs.states) >= 3, "state 0 re-sent twice", 10.0)
    g.until(
        lambda: (
            any(d.values.get("awaited_push_step") == "0" for d in obs.sim_diag[-1:])
            and float(obs.sim_diag[-1].values["seconds_since_command"]) > ERROR_TIMEOUT
        ),
        "the simulator's diagnostics while it waits",
        10.0,
    )
    assert obs.last_step() == 0  # it waited
    waiting = [d for d in obs.sim_diag if d.values.get("awaited_push_step") == "0"]
    assert waiting[-1].level == LEVEL_WARN and "waiting" in waiting[-1].message
    assert "push stamped 0.000 s" in waiting[-1].message
    # the command is in (ERROR before it, while the MPC's writer matched, is discovery)
    waiting_since = next(
        i for i, d in enumerate(obs.sim_diag) if d.values.get("awaited_push_step") == "0"
    )
    assert not [d for d in obs.sim_diag[waiting_since:] if d.level == LEVEL_ERROR]

    g.start("dist", "quad2d_sim.ros.disturbance_node", f"seed:={seed}")
    g.until(lambda: finished(obs) is not None, "the run to finish", START_TIMEOUT + 60.0)
    g.until(lambda: obs.has_last(steps), "the last state and its answer", 10.0)
    g.assert_alive("mpc", "sim", "dist")
    for name in ("dist", "mpc", "sim"):
        assert_clean_exit(g, name)

    # The late start changed nothing: the run is the offline one with the same draws.
    x_off, u_off = offline_run(seed, steps)
    x = states_by_step(obs)
    assert sorted(x) == list(range(steps + 1))
    np.testing.assert_allclose(np.array([x[k] for k in range(steps + 1)]), x_off, atol=1e-9, rtol=0)
    for d in obs.mpc_diag:
        np.testing.assert_allclose(command_of(d), u_off[int(d.values["step"])], atol=1e-9, rtol=0)
    # What this observer saw of the pushes: it may discover the node after its
    # first pushes, or (the run takes about a second once push 0 is in) after
    # all of them: a suffix, possibly empty; the states above are the real check.
    sequence = PushSequence(seed, 1.0)
    # (a push re-sent for a re-sent state appears twice; the simulator took it once)
    stamps = sorted({j for j, _ in obs.pushes})
    period_steps = list(range(0, steps + 1, PERIOD))
    assert stamps == period_steps[len(period_steps) - len(stamps) :]
    for j, push in obs.pushes:
        np.testing.assert_array_equal(push, sequence.push(j // PERIOD))
    sim_final = finished(obs).values
    assert sim_final["disturbances_applied"] == str(len(range(0, steps, PERIOD)))
    assert sim_final["unexpected_commands"] == "0"
    mpc_final = obs.mpc_diag[-1].values
    assert mpc_final["ticks"] == str(steps + 1) and int(mpc_final["duplicate_states"]) >= 2


def test_a_stopping_node_waits_for_its_readers_to_acknowledge_but_not_forever(graph):
    """flush_publishers, run at every node's stop: [] once acknowledged, bounded if never.

    A reader process stopped with SIGSTOP takes no data and acknowledges none,
    like one that hangs; the wait gives up after the timeout instead of hanging too.
    """
    g, obs = graph, graph.obs
    # a reliable reader of the states (realtime's default reader is best effort)
    g.start_mpc("mpc", "state_reliability:=reliable")
    mpc = g.procs["mpc"]
    probe = Node("flush_probe", context=obs.context)
    try:
        g.executor.add_node(probe)
        pub = probe.create_publisher(Odometry, STATE_TOPIC, CONTROL_QOS)
        g.until(lambda: pub.get_subscription_count() >= 2, "the MPC and the observer", 15.0)
        pub.publish(state_to_odometry(np.zeros(STATE_DIM), 0.0))
        assert flush_publishers(probe, timeout=10.0) == []

        mpc.send(signal.SIGSTOP)
        try:
            pub.publish(state_to_odometry(np.zeros(STATE_DIM), DT))
            t0 = time.monotonic()
            assert flush_publishers(probe, timeout=0.5) == [pub.topic_name]
            assert 0.45 <= time.monotonic() - t0 < 3.0
        finally:
            mpc.send(signal.SIGCONT)
        assert flush_publishers(probe, timeout=10.0) == []  # running again, it acknowledges
    finally:
        g.executor.remove_node(probe)
        probe.destroy_node()

    # The same at a real stop: a simulator whose state reader hangs still exits,
    # cleanly, after FLUSH_TIMEOUT, and says which topic was not acknowledged.
    g.start("sim", "quad2d_sim.ros.simulator_node", *simulator_params(0, 2))
    g.until(lambda: obs.last_step() >= 5, "five states", START_TIMEOUT)
    mpc.send(signal.SIGSTOP)
    try:
        k = obs.last_step()
        g.until(lambda: obs.last_step() >= k + 3, "states the frozen MPC does not take", 5.0)
        t0 = time.monotonic()
        code = g.stop("sim")
        took = time.monotonic() - t0
    finally:
        mpc.send(signal.SIGCONT)
    log = g.log("sim")
    assert code == 0 and "Traceback" not in log, log
    assert FLUSH_TIMEOUT <= took < FLUSH_TIMEOUT + 5.0, took
    assert "not acknowledged" in log and STATE_TOPIC in log, log
    g.assert_alive("mpc")
    assert_clean_exit(g, "mpc")
