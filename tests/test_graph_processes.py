"""The three executables as separate OS processes over DDS, realtime mode.

Isolated domain, localhost discovery only; the test's own node observes.
"""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")

from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from quad2d_sim.ros.common import (  # noqa: E402
    STATE_TOPIC,
)
from quad2d_sim.ros.processes import ProcessGroup, ros_env  # noqa: E402
from tests.ros_helpers import (  # noqa: E402
    Observer,
    arrival_rate_hz,
    fresh_domain_id,
    ros_context,
    spin_until,
)

STEPS = 260  # 10.4 s of sim time at dt = 0.04
DT = 0.04


@pytest.mark.parametrize("events_executor", [True, False], ids=["events", "single-threaded"])
def test_realtime_graph_over_dds(tmp_path, events_executor):
    """Both executors the nodes can spin on (the ``events_executor`` parameter)."""
    executor_param = f"events_executor:={str(events_executor).lower()}"
    domain = fresh_domain_id()
    procs = ProcessGroup(ros_env(domain, tmp_path), tmp_path)
    with ros_context(domain) as ctx:
        observer = Observer(context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(observer)
        try:
            procs.start("mpc", "quad2d_mpc.ros.mpc_node", "--ros-args", "-p", executor_param)
            procs.start("disturbance", "quad2d_sim.ros.disturbance_node")
            assert spin_until(
                executor, lambda: observer.count_subscribers(STATE_TOPIC) >= 3, 60.0
            ), "mpc and disturbance did not come up"
            # the simulator starts stepping once mpc, disturbance and observer listen
            procs.start(
                "simulator",
                "quad2d_sim.ros.simulator_node",
                "--ros-args",
                "-p",
                f"steps:={STEPS}",
                "-p",
                "wait_for_subscribers:=3",
                "-p",
                executor_param,
            )
            finished = spin_until(
                executor,
                lambda: any(d.values.get("finished") == "True" for d in observer.sim_diag),
                timeout=STEPS * DT + 60.0,
            )
            # the last state and its answer, each over its own path
            spin_until(
                executor,
                lambda: observer.last_step() == STEPS and STEPS in observer.answered(),
                10.0,
            )
            died = procs.died()
            assert died is None, f"{died.name} died:\n{died.log()}"
        finally:
            codes = procs.stop_all()
            executor.shutdown()
            observer.destroy_node()
    assert finished, "the simulator never reported finishing"
    for name, code in codes.items():
        log = procs[name].log()
        assert code == 0, f"{name} did not shut down cleanly on SIGINT ({code}):\n{log}"

    # The simulator stepped at 1/dt, and the states arrived here at that rate: the
    # median gap within 2 %, as a burst of late-repaired samples (a reliable reader
    # delivers in order, so a sample lost once holds back the ones after it) shortens
    # the first-to-last span.  Its real-time factor, start to finish, within 5 %: rcl's
    # timer skips the periods a stall of this VM makes it late for (20-90 ms pauses a
    # few times in 10 s, bench/jitter.py; 0.974 seen once in a fresh clone).
    times, steps = zip(*observer.states)
    assert list(steps) == list(range(STEPS + 1))
    sim_last = observer.sim_diag[-1].values
    assert sim_last["finished"] == "True"
    assert abs(float(sim_last["real_time_factor"]) - 1.0) <= 0.05, sim_last
    rate = arrival_rate_hz(times)
    assert abs(rate - 1.0 / DT) <= 0.02 / DT, f"state rate {rate:.3f} Hz"

    # Every state answered once, in order, within its deadline -- up to the
    # stalls of this VM: a CPU-only loop here sees pauses of 20-90 ms a few
    # times in 10 s (bench/jitter.py), and a state that arrives while the MPC
    # is paused is superseded by the next one.  Allow 5 % for that (with other
    # load on the 2 cores, 2 % was exceeded in about half the runs).
    answered = observer.answered()
    ticks = [d.values for d in observer.mpc_diag if "step" in d.values]
    solve_ms = sorted(float(d["solve_time_ms"]) for d in ticks)
    print("MPC solve time ms: median", solve_ms[len(solve_ms) // 2], "max", solve_ms[-1])
    assert answered[0] <= 2, "the MPC took too long to start answering"
    assert answered == sorted(set(answered)), "a state was answered twice or out of order"
    assert answered[-1] == STEPS
    allowance = int(0.05 * (STEPS + 1))
    assert len(answered) >= STEPS + 1 - allowance
    last = observer.mpc_diag[-1].values
    assert int(last["deadline_misses"]) <= allowance
    assert int(last["fallbacks"]) == 0
    # ticks without a fresh command: the answers that came late or were superseded,
    # counted on the simulator's side, where its own timer also stalls
    assert int(sim_last["stale_ticks"]) <= 2 * allowance
    assert int(sim_last["rejected_commands"]) == 0


# --------------------------------------------------------------- started by hand
HAND_STEPS = 40
MPC_ARGS = ("--ros-args", "-p", "wait_for_subscribers:=2")  # the README's: simulator, recorder


def _hand_run(procs: ProcessGroup, tmp_path, name: str, state_readers: int = 3):
    """A recorder first, then the simulator (the README's order and parameters: it starts
    once ``state_readers`` have matched its state topic); the report of the bag once the
    simulator has finished."""
    from quad2d_mpc.report.summary import build_report

    bag = tmp_path / name
    recorder = procs.start(f"record_{name}", "quad2d_sim.ros.record_node", "-o", str(bag))
    assert recorder.wait_for_output("recording /quad2d/state", 60.0), recorder.log()
    sim = procs.start(
        f"sim_{name}",
        "quad2d_sim.ros.simulator_node",
        *("--ros-args", "-p", f"steps:={HAND_STEPS}"),
        *("-p", f"wait_for_subscribers:={state_readers}"),
    )
    assert sim.wait_for_output("finished:", HAND_STEPS * DT + 60.0), sim.log()
    assert sim.stop() == 0 and recorder.stop() == 0, sim.log() + recorder.log()
    return build_report(bag, tmp_path / f"{name}_report", animation=False), sim.log()


def test_hand_started_runs_with_a_kept_mpc_are_complete_and_a_second_mpc_is_named(tmp_path):
    """One process at a time, each once the previous says it is ready (recorder, MPC,
    disturbance, simulator); the MPC and the disturbance node are kept for a second
    run; a third run with a second MPC left on the graph is not complete, and says why."""
    procs = ProcessGroup(ros_env(fresh_domain_id(), tmp_path), tmp_path)
    try:
        mpc = procs.start("mpc", "quad2d_mpc.ros.mpc_node", *MPC_ARGS)
        assert mpc.wait_for_output("mpc ready", 90.0), mpc.log()
        disturbance = procs.start(
            "disturbance",
            "quad2d_sim.ros.disturbance_node",
            *("--ros-args", "-p", "seed:=3", "-p", "wait_for_subscribers:=2"),
        )
        assert disturbance.wait_for_output("disturbance ready", 60.0), disturbance.log()
        reports = []
        for name in ("first", "kept"):
            summary, sim_log = _hand_run(procs, tmp_path, name)
            c = summary.completeness
            assert summary.complete, (name, c["problems"])
            assert (summary.first_step, summary.last_step, summary.states) == (0, 40, 41)
            assert c["commands_recorded"] == c["commands_published"]
            assert summary.pushes_applied == 2  # stamped 0 and 25, none late
            # nothing to act on from the start to the finish (no late push, no timeout)
            running = sim_log.split("finished:")[0]
            assert "[WARN]" not in running and "[ERROR]" not in running, sim_log
            reports.append(summary)
        # the kept MPC's counters include the first run; the second report counts its own
        assert reports[1].completeness["mpc_ticks_before_run"] >= 41
        second = procs.start("mpc_left_running", "quad2d_mpc.ros.mpc_node", *MPC_ARGS)
        assert second.wait_for_output("mpc ready", 90.0), second.log()
        # both MPCs matched before state 0 (a second MPC that matches late sends little)
        summary, sim_log = _hand_run(procs, tmp_path, "second_mpc", state_readers=4)
        assert not summary.complete
        problems = "; ".join(summary.completeness["problems"])
        assert "/quad2d/thrust: 2 publishers: two controllers on one graph" in problems
        assert "two controllers" in sim_log  # the simulator's warning
    finally:
        codes = procs.stop_all()
    assert all(code == 0 for code in codes.values()), codes
