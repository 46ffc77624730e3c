"""Is a recorded run complete?  States, commands and pushes checked against the nodes' counts.

Pure: works on what :func:`quad2d_mpc.report.bag.read_run` read from a bag (no
rclpy, no ROS graph).  What "complete" means:

* **States**: every step from 0 to the simulator's last step is in the bag
  (the simulator always starts at step 0; its last diagnostics say where it
  stopped), each stamp with one state (a re-sent state must equal the first
  copy).
* **Commands**: the bag holds as many thrust commands as the MPC published in
  this run, and one MPC status per tick of it.  The MPC's counters (``ticks``,
  ``repeated_answers``) count over its lifetime, and an MPC kept running across
  several simulator runs has counted the earlier runs too, so the run's share
  is the difference between its last and its first tick status in the bag.
  Fewer commands than that are missing; more were sent by someone else.
* **One controller**: the simulator (``second_controller``: a second thrust
  writer while more commands than states arrive) and the recorder
  (``publishers <thrust topic>``) say whether the thrust topic had more than one
  publisher; that, or the tick statuses of two MPCs (their ``ticks`` counters
  interleave), is a second controller on the graph: the run is not the MPC's alone.
* **One run**: the simulator's statuses carry its ``run_id``; a bag that holds
  several simulator runs cannot be checked as one.
* **Answers**: in lockstep every state is answered (from the first recorded
  answer on: before it, a missing status may be the recorder's gap, which the
  counts above name); in realtime a state the MPC did not answer (it was busy
  and a newer one superseded it) is a *skipped tick*: counted and shown, not
  an error, unless the MPC answered none of ``MAX_SKIPPED_RUN`` states in a row
  (an outage, e.g. a dead MPC, or one that missed the start), counted from the
  first recorded state.
* **Pushes**: the pushes recorded before the last state (those stamped at
  or after it never land) are the ones the simulator applied or refused.

A missing recorded message is a problem in both modes; the problems name the
topic and the gap.  A bag without the MPC's or the simulator's statuses
cannot be checked, and says so (a problem too: "complete" means checked).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from quad2d_msgs_util.topics import DIAGNOSTICS_TOPIC, DISTURBANCE_TOPIC, STATE_TOPIC, THRUST_TOPIC

if TYPE_CHECKING:
    from quad2d_mpc.report.bag import Run

# Realtime: this many states in a row without an answer is an outage, not jitter
# (1 s at the default dt, the simulator's default command_error_timeout).
MAX_SKIPPED_RUN = 25


@dataclass
class Completeness:
    """What a run's bag holds against what the nodes say they sent."""

    lockstep: bool
    last_step: int  # the simulator's last step (states 0..last_step expected)
    missing_state_steps: list[int]
    conflicting_states: int  # stamps recorded twice with different states
    resent_states: int  # extra identical copies of a state (re-sends)
    commands_recorded: int
    # the thrust messages the MPC sent in this run: its ticks plus the commands it sent
    # again for re-sent states (repeated_answers); None without its diagnostics or with
    # two MPCs' statuses
    commands_published: int | None
    tick_statuses_recorded: int
    skipped_ticks: list[int]  # steps the MPC did not answer
    pushes_recorded: int  # distinct pushes stamped before the last state
    pushes_applied: int | None  # the simulator's applied + refused; None without its diagnostics
    repeated_answers: int = 0  # of commands_published: repeats for re-sent states
    mpc_ticks_before_run: int = 0  # the MPC's ticks before this run's first (a kept MPC)
    thrust_publishers: int | None = None  # most seen by the simulator or the recorder
    mpc_statuses_interleaved: bool = False  # tick counters of two MPCs in one stream
    simulator_runs: list[str] = field(default_factory=list)  # the run_ids in the bag
    problems: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return not self.problems


def consecutive_runs(steps: list[int]) -> list[tuple[int, int]]:
    """``[3, 4, 5, 9]`` -> ``[(3, 5), (9, 9)]``."""
    runs: list[list[int]] = []
    for s in sorted(steps):
        if runs and s == runs[-1][1] + 1:
            runs[-1][1] = s
        else:
            runs.append([s, s])
    return [(a, b) for a, b in runs]


def step_ranges(steps: list[int]) -> str:
    """``[3, 4, 5, 9]`` -> ``"3-5, 9"``."""
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in consecutive_runs(steps))


def _count(record, key: str) -> int | None:
    if record is None:
        return None
    value = record.number(key)
    return int(value) if np.isfinite(value) else None


def _flag(record, key: str) -> bool:
    return record.values.get(key) == "True"


def _most(records, key: str) -> int | None:
    counts = [c for c in (_count(r, key) for r in records) if c is not None]
    return max(counts, default=None)


def check_run(run: Run, dt: float) -> Completeness:
    """The completeness of ``run`` (states stepped ``dt`` s apart)."""
    sim = run.simulator_diagnostics()
    sim_last = sim[-1] if sim else None
    lockstep = sim_last is not None and sim_last.values.get("mode") == "lockstep"
    steps = run.steps(dt)
    recorded = set(steps.tolist())
    last_step = _count(sim_last, "step")
    if last_step is None:
        last_step = int(steps.max())
    expected = range(0, last_step + 1)
    missing = [k for k in expected if k not in recorded]

    mpc = [r for r in run.mpc_diagnostics() if "solve_time_ms" in r.values]
    tick_counts = [_count(r, "ticks") for r in mpc]
    ticks = before = None
    if mpc and tick_counts[0] is not None and tick_counts[-1] is not None:
        # this run's ticks: a kept MPC has counted earlier runs too
        before = tick_counts[0] - 1
        ticks = tick_counts[-1] - before
    repeats = 0
    if mpc:
        repeats = (_count(mpc[-1], "repeated_answers") or 0) - (
            _count(mpc[0], "repeated_answers") or 0
        )
    known = [t for t in tick_counts if t is not None]
    interleaved = any(b <= a for a, b in zip(known, known[1:]))
    # two MPCs' interleaved counters count neither
    published = None if ticks is None or interleaved else ticks + repeats
    answered = {int(s) for s in (r.number("step") for r in mpc) if np.isfinite(s)}
    # lockstep from the first answer on: before it, a missing status may be the
    # recorder's gap; realtime outages from the first recorded state on
    first = min(answered, default=last_step + 1)
    if not lockstep and answered:
        first = min(first, int(steps.min()))
    skipped = [k for k in range(first, last_step + 1) if k not in answered]
    thrust_topic = run.topics.get("thrust", THRUST_TOPIC)
    writers = [
        n
        for n in (
            _most(run.recorder_diagnostics(), f"publishers {thrust_topic}"),
            # the simulator's count, where it saw the second writer send
            max(
                (
                    _count(r, "max_thrust_writers") or 2
                    for r in sim
                    if _flag(r, "second_controller")
                ),
                default=None,
            ),
        )
        if n is not None
    ]
    runs = list(dict.fromkeys(r.values["run_id"] for r in sim if "run_id" in r.values))

    landable = int(np.sum(run.push_stamps < (last_step - 0.5) * dt))
    applied = _count(sim_last, "disturbances_applied")
    if applied is not None:
        applied += _count(sim_last, "rejected_disturbances") or 0

    c = Completeness(
        lockstep=lockstep,
        last_step=last_step,
        missing_state_steps=missing,
        conflicting_states=run.conflicting_states,
        resent_states=run.duplicate_states,
        commands_recorded=int(run.commands.shape[0]),
        commands_published=published,
        repeated_answers=repeats,
        mpc_ticks_before_run=before or 0,
        thrust_publishers=max(writers, default=None),
        mpc_statuses_interleaved=interleaved,
        simulator_runs=runs,
        tick_statuses_recorded=len(mpc),
        skipped_ticks=skipped,
        pushes_recorded=landable,
        pushes_applied=applied,
    )
    total = last_step + 1
    state_topic = run.topics.get("state", STATE_TOPIC)
    push_topic = run.topics.get("disturbance", DISTURBANCE_TOPIC)
    if len(runs) > 1:
        c.problems.append(
            f"{DIAGNOSTICS_TOPIC}: {len(runs)} simulator runs in one bag (run_id "
            f"{', '.join(runs)}): record each run into its own bag"
        )
    if missing:
        late = missing[0] == 0 and int(steps.min()) > 0
        c.problems.append(
            f"{state_topic}: {len(missing)} of {total} states missing "
            f"(steps {step_ranges(missing)}"
            + ("; the recording began after the run: start the recorder first)" if late else ")")
        )
    if run.conflicting_states:
        c.problems.append(
            f"{state_topic}: {run.conflicting_states} stamps recorded with different states"
        )
    if not mpc:
        c.problems.append(
            f"{DIAGNOSTICS_TOPIC}: no MPC tick status recorded, so the commands cannot be checked"
        )
    if sim_last is None:
        c.problems.append(
            f"{DIAGNOSTICS_TOPIC}: no simulator status recorded, so the last step and the "
            "pushes cannot be checked"
        )
    if c.thrust_publishers is not None and c.thrust_publishers > 1:
        c.problems.append(
            f"{thrust_topic}: {c.thrust_publishers} publishers: two controllers on one graph "
            "(an MPC left running?); the commands are not one MPC's"
        )
    if interleaved:
        c.problems.append(
            f"{DIAGNOSTICS_TOPIC}: tick statuses of more than one MPC (their tick counters "
            "interleave)"
        )
    if published is not None:
        if c.commands_recorded < published:
            c.problems.append(
                f"{thrust_topic}: {c.commands_recorded} commands recorded, the MPC published "
                f"{published} in this run ({published - c.commands_recorded} missing)"
            )
        elif c.commands_recorded > published:
            c.problems.append(
                f"{thrust_topic}: {c.commands_recorded} commands recorded, the MPC published "
                f"{published} in this run ({c.commands_recorded - published} more: another "
                "publisher on the topic)"
            )
        if len(mpc) < ticks:
            c.problems.append(
                f"{DIAGNOSTICS_TOPIC}: {len(mpc)} of the MPC's {ticks} tick statuses of "
                "this run recorded"
            )
    if lockstep and skipped:
        c.problems.append(
            f"{thrust_topic}: lockstep states not answered by the MPC (steps "
            f"{step_ranges(skipped)})"
        )
    outages = [(a, b) for a, b in consecutive_runs(skipped) if b - a + 1 >= MAX_SKIPPED_RUN]
    if not lockstep and outages:
        gaps = ", ".join(f"{a}-{b}" for a, b in outages)
        c.problems.append(f"{thrust_topic}: the MPC answered none of steps {gaps}")
    if applied is not None and applied != landable:
        c.problems.append(
            f"{push_topic}: {landable} pushes recorded before the last state, "
            f"the simulator took {applied}"
        )
    return c
