"""The graph on two hosts: MPC in one network namespace, the rest in another.

Host A (simulator, disturbance node, recorder, an observer) and host B (the
MPC) are network namespaces made by ``tests/netns.py``, joined by a veth pair
and nothing else, so default (SUBNET) discovery is safe in them; they are
removed in ``finally``.  The runs are ``bench.two_hosts``'s (the benchmark
prints the timings; nothing here is timed).
"""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from tests.netns import NetnsLab, loss_unavailable, netns_unavailable

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")

_REASON = netns_unavailable()
needs_netns = pytest.mark.skipif(_REASON is not None, reason=f"no test hosts: {_REASON}")

STEPS = 300  # three loops
LOCKSTEP_STEPS = 150  # enough to compare (the one-host lockstep test flies 300)


def our_namespaces() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {line.split()[0] for line in out.splitlines() if line.startswith("q2d")}


@needs_netns
def test_lab_hosts_reach_each_other_only_and_are_removed():
    before = our_namespaces()
    with NetnsLab() as lab:
        assert set(lab.names) <= our_namespaces()
        # host A has its loopback and its veth, nothing else
        links = subprocess.run(
            [*lab.prefix(0), "ip", "-o", "link", "show"], capture_output=True, text=True
        ).stdout
        assert [line.split(":")[1].strip().split("@")[0] for line in links.splitlines()] == [
            "lo",
            lab.device(0),
        ]
        # UDP from A reaches B's address over the veth
        probe = (
            "import socket,sys; s=socket.socket(socket.AF_INET,socket.SOCK_DGRAM);"
            "s.bind((sys.argv[1],7399)); s.settimeout(5); print(s.recv(64).decode())"
        )
        rx = subprocess.Popen(
            [*lab.prefix(1), "python3", "-c", probe, lab.address(1)],
            stdout=subprocess.PIPE,
            text=True,
        )
        send = (
            "import socket,sys,time\n"
            "s = socket.socket(socket.AF_INET,socket.SOCK_DGRAM)\n"
            "for _ in range(50):\n"
            "    s.sendto(b'hello',(sys.argv[1],7399))\n"
            "    time.sleep(0.05)\n"
        )
        subprocess.Popen([*lab.prefix(0), "python3", "-c", send, lab.address(1)])
        assert rx.communicate(timeout=10)[0].strip() == "hello"
    assert our_namespaces() == before  # removed, even the veths with them


@needs_netns
def test_a_killed_labs_fillers_stop_by_themselves():
    """A lab process that dies before close() (here: os._exit) leaves its queue
    fillers orphaned; they stop within a few seconds instead of running on."""
    import os
    import signal
    import sys
    import time

    child = (
        "import os, sys, time\n"
        "from tests.netns import NetnsLab\n"
        "lab = NetnsLab(tag=sys.argv[1]).__enter__()\n"
        "lab.delay(0, 10.0, 10.0)\n"
        "print(lab.fillers[0].pid, flush=True)\n"
        "time.sleep(0.5)\n"
        "os._exit(0)\n"
    )
    tag = f"k{os.getpid() % 100000}"
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        out = subprocess.run(  # the filler inherits stderr: not a pipe to wait on
            [sys.executable, "-c", child, tag], stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL, text=True, cwd=repo, timeout=60,
        )  # fmt: skip
        filler = int(out.stdout.split()[0])
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and os.path.exists(f"/proc/{filler}"):
            time.sleep(0.05)
        stopped = not os.path.exists(f"/proc/{filler}")
        if not stopped:
            os.kill(filler, signal.SIGKILL)
        assert stopped, "the orphaned filler kept running"
    finally:
        for name in (f"q2d{tag}h0", f"q2d{tag}h1"):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)


def _assert_clean_exits(run):
    assert run["ok"], run.get("error")
    bad = {name: code for name, code in (run["exits"] or {}).items() if code != 0}
    assert not bad, f"unclean exits {bad}; logs in {run['out']}"


def _assert_over_the_link(run, steps):
    # every command crossed the veth: at least one packet into host A per answer
    link = run["link"]
    assert link["host_a"]["rx_packets"] > steps and link["host_b"]["rx_packets"] > steps


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    if _REASON is not None:
        pytest.skip(f"no test hosts: {_REASON}")
    from bench.two_hosts import run_scenario
    from tests.ros_helpers import fresh_domain_id

    out = tmp_path_factory.mktemp("lockstep_two_hosts")
    return run_scenario("two-hosts", out, "lockstep", LOCKSTEP_STEPS, domain=fresh_domain_id())


@needs_netns
def test_lockstep_on_two_hosts_equals_the_one_host_run(lockstep_run):
    """The one-host lockstep run equals the offline simulation to 1e-9
    (tests/test_graph_lockstep.py, with tests/scenarios.py): the two-host run must too."""
    from quad2d_mpc.report.bag import read_run
    from tests.scenarios import offline_run

    run = lockstep_run
    _assert_clean_exits(run)
    _assert_over_the_link(run, LOCKSTEP_STEPS)
    recorded = read_run(f"{run['out']}/bag")
    assert recorded.steps(0.04).tolist() == list(range(LOCKSTEP_STEPS + 1))
    x_off, u_off = offline_run(steps=LOCKSTEP_STEPS)
    np.testing.assert_allclose(recorded.states, x_off, atol=1e-9, rtol=0)
    np.testing.assert_allclose(recorded.commands, u_off, atol=1e-9, rtol=0)
    assert run["answered"] == LOCKSTEP_STEPS + 1 and not run["never"]
    assert run["late_states"] == 0


@needs_netns
def test_realtime_on_two_hosts_answers_the_states(tmp_path):
    from bench.two_hosts import run_scenario
    from quad2d_mpc.report.summary import build_report
    from tests.ros_helpers import fresh_domain_id

    run = run_scenario("two-hosts", tmp_path, "realtime", STEPS, domain=fresh_domain_id())
    _assert_clean_exits(run)
    _assert_over_the_link(run, STEPS)
    assert run["sim_finished"] and run["recorded_steps_ok"]
    # Every state answered, up to this VM's stalls (the same 5 % allowance as the
    # one-host realtime test, tests/test_graph_processes.py: a state arriving while
    # the MPC is paused is superseded by the next).  The benchmark shows the count.
    assert len(run["never"]) <= int(0.05 * (STEPS + 1)), run["never"]
    assert 0 not in run["never"] and STEPS not in run["never"]
    # one simulator, one writer: DDS delivers its states in order, none is late
    assert run["late_states"] == 0
    summary = build_report(f"{run['out']}/bag", tmp_path / "report", animation=False)
    assert summary.late_states == 0 and summary.complete, summary.completeness
    assert abs(run["flips"] - 3.0) < 0.5  # three full flips


@needs_netns
@pytest.mark.skipif(loss_unavailable() is not None, reason=f"{loss_unavailable()}")
def test_delay_and_loss_keep_the_loop_flying_and_are_counted(tmp_path):
    from bench.two_hosts import run_scenario
    from quad2d_mpc.report.bag import read_run
    from quad2d_mpc.report.summary import build_report
    from tests.ros_helpers import fresh_domain_id

    run = run_scenario(
        "delay+loss", tmp_path, "realtime", STEPS, latency_ms=10.0, loss=0.05,
        domain=fresh_domain_id(),
    )  # fmt: skip
    _assert_clean_exits(run)
    link = run["link"]
    assert link["dropped_at_a"] > 0 and link["dropped_at_b"] > 0  # the loss happened
    # the delay happened: the transport (round trip minus the MPC's solve) took at
    # least one of the two 10 ms tbf queues at the median (clean link: 3-5 ms)
    assert run["transport_ms"]["median"] >= 10.0
    assert run["sim_finished"] and run["recorded_steps_ok"]
    recorded = read_run(f"{run['out']}/bag")
    assert np.all(np.isfinite(recorded.states))
    # The loop keeps flying. Whether it flies all three flips through this link's
    # ~40 % lost or late commands is a rate, not a property of one run
    # (docs/two_hosts.md: some runs stray metres); the reliable readers' stall,
    # which the best-effort loop readers are there to avoid, ends 170-330 m off.
    assert run["rmse_m"] < 50.0
    assert run["stale_ticks"] < STEPS // 2  # reliable readers: 229-278 of 300
    summary = build_report(f"{run['out']}/bag", tmp_path / "report", animation=False)
    # What went wrong is counted: in /diagnostics (the recorded statuses carry the
    # counters the observer saw) and in the report.
    assert summary.stale_ticks == run["stale_ticks"] > 0  # lost or late commands held
    assert summary.superseded_commands == run["superseded_commands"] >= 0
    assert summary.late_states == run["late_states"] == 0  # one writer: none reordered
    # late commands, as the recorder (reliable, on host A) saw them: some, and no
    # more than were recorded
    assert 0 < summary.late_commands <= summary.commands
