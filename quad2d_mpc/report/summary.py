"""The report of a bag: figures and a summary of a recorded quad2d run (``quad2d-report``).

Reads any rosbag2 recording (MCAP or sqlite3, written by ``ros2 bag record``
or by rosbags) that holds ``quad2d/state`` and whatever else of the graph's
topics were recorded, and writes a report folder:

* ``state_<name>.png`` -- each state against the loop reference, with the
  disturbance instants; ``controls.png`` -- the commands with the bounds;
  ``path.png``; ``solve_time.png`` (per tick, against the budget),
  ``solve_time_hist.png`` and ``sqp_iterations.png`` when the MPC's
  diagnostics were recorded; ``animation.gif`` (and ``.mp4`` with ffmpeg);
* ``cost.png`` -- the MPC's horizon cost per tick with the push instants;
* ``summary.json`` and ``summary.md`` -- tracking errors, thrust range, solve
  times, counters (the ground's touchdowns and crashes among them, from the
  simulator's last diagnostics), message counts, and whether the run is complete
  (:mod:`quad2d_mpc.report.completeness`: every state, command and push the nodes
  sent is in the bag; ``--require-complete`` exits 1 when not).

The bag is read by :mod:`quad2d_mpc.report.bag`, the figures drawn by
:mod:`quad2d_mpc.report.figures`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from quad2d_mpc.closed_loop import loop_metrics
from quad2d_mpc.reference import N_WAVE, ReferenceMode, loop_reference, parse_reference_mode
from quad2d_mpc.report import figures  # selects the non-interactive Agg backend
from quad2d_mpc.report.bag import DiagnosticRecord, Run, mpc_ticks, read_run
from quad2d_mpc.report.completeness import check_run, step_ranges
from quad2d_msgs_util import unwrap_to_hint
from quad2d_sim.model import THETA, QuadrotorParams

__all__ = ["RunSummary", "build_report", "ground_summary", "summary_markdown"]

DEFAULT_THRUST_BOUNDS = (0.0, 10.0)  # N, the course's rotor limits


@dataclass
class RunSummary:
    """What the report found in one bag; ``summary.json`` holds exactly these fields.

    Times in s, thrusts in N, lengths in m, angles in rad, solve times in ms.
    A field is None where the bag does not hold what it is computed from (e.g.
    the MPC's counters without its diagnostics).
    """

    bag: str
    storage: str  # "mcap", "sqlite3" or "" when unknown
    namespace: str
    topics: dict[str, str]  # role ("state", "thrust", ...) -> topic name found
    topic_counts: dict[str, int]  # every topic of the bag -> messages
    topic_types: dict[str, str]
    states: int  # distinct states (re-sent copies once)
    duplicate_states: int
    rejected_messages: dict[str, int]  # role -> unreadable messages
    dt_s: float
    dt_source: str
    model: dict[str, float]  # the QuadrotorParams the figures use
    model_source: str
    first_step: int
    last_step: int
    missing_steps: int
    sim_time_start_s: float
    sim_time_end_s: float
    sim_time_span_s: float
    reference_mode: str
    reference_source: str  # what the figures and the RMSE compare with (recorded or the loop)
    theta_shift_turns: int  # whole turns the recorded theta was shifted by
    rmse_m: float  # position RMSE against the reference flown
    rmse_per_loop_m: list[float]
    loop_first_steps: list[int]
    max_abs_theta_error_rad: float
    final_theta_rad: float
    min_py_m: float
    commands: int
    thrust_bounds_N: list[float]  # [thrust_min, thrust_max]
    thrust_min_N: float | None
    thrust_max_N: float | None
    thrust_bound_violations: int
    pushes: int
    push_times_s: list[float]
    duplicate_pushes: int
    pushes_after_last_state: int  # stamped at or after the last state: not in the states
    pushes_applied: int | None  # by the simulator's count
    mpc_ticks: int
    solve_time_ms: dict[str, float | None]  # median, p99, max, mean
    sqp_iterations: dict[str, float | None]
    budget_ms: float | None
    deadline_misses: int | None
    fallbacks: int | None
    not_converged: int | None
    mpc_status_levels: dict[str, int]  # OK / WARN / ERROR / STALE -> statuses
    simulator_mode: str | None
    simulator_last_diagnostics: dict[str, str] | None
    stale_ticks: int | None
    simulator_last_message: str | None
    ground_enabled: bool | None
    touchdowns: int | None
    crashes: int | None
    crashed: bool | None
    crash_step: int | None
    crash_reason: str | None
    stopped_by_crash: bool | None
    max_touchdown_speed_mps: float | None
    completeness: dict  # quad2d_mpc.report.completeness.RunCheck as a dict
    complete: bool
    out_dir: str
    files: list[str] = field(default_factory=list)  # what the report wrote, by name
    # late messages (docs/two_hosts.md); None where the bag does not say
    late_states: int | None = None  # the MPC's count: older than the newest, not answered
    late_commands: int | None = None  # recorded after the state following theirs
    # state -> command at the recorder (an outside subscriber), ms
    response_ms_median: float | None = None
    response_ms_p99: float | None = None
    superseded_commands: int | None = None  # the simulator's: replaced before a step held them
    # the solve ahead (prepare_next): ticks answered with it, and the solves ahead that
    # the ticks started from (median, p99, max, mean, ms); None / {} in older summaries
    prepared_answers: int | None = None
    prepare_time_ms: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The summary as ``summary.json`` holds it."""
        return asdict(self)

    @classmethod
    def read(cls, path: str | Path) -> RunSummary:
        """A ``summary.json`` read back."""
        return cls(**json.loads(Path(path).read_text()))


def answered_commands(run: Run, dt: float) -> list[tuple[int, float, bool]] | None:
    """Each recorded command with the step it answers: (step, bag time, repeat).

    The thrust message has no stamp (design §6); the MPC's tick status names the
    step it answered and carries the command (``u1``, ``u2``, exact: floats are
    written with ``repr``) and the count of commands it sent again for re-sent
    states (``repeated_answers``; a status without it comes from an MPC that never
    repeats).  So the MPC's publishing order is known: tick k's command, then as
    many repeats of it as the next status's count rose.  Recorded commands are
    matched to that sequence in order, by value (equal values, e.g. at a thrust
    bound, pair in order), with no use of arrival times: the recorder may get a
    command before the state it answers.  A command equal to the last one after
    the last status is a repeat; commands whose tick status was not recorded are
    left out; None without any tick status.
    """
    ticks: list[tuple[int, tuple[float, float], float]] = []
    for record in run.mpc_diagnostics():
        u = (record.number("u1"), record.number("u2"))
        step = record.number("step")
        if math.isfinite(step) and all(math.isfinite(v) for v in u):
            repeats = record.number("repeated_answers")
            ticks.append((int(step), u, repeats if math.isfinite(repeats) else 0.0))
    if not ticks:
        return None
    sent: list[tuple[int, tuple[float, float], bool]] = []  # (step, u, repeat), in order
    for i, (step, u, repeats) in enumerate(ticks):
        sent.append((step, u, False))
        if i + 1 < len(ticks):
            sent.extend([(step, u, True)] * max(0, int(ticks[i + 1][2] - repeats)))

    out: list[tuple[int, float, bool]] = []
    position = 0
    for u, received in zip(run.commands.tolist(), run.command_receive_times.tolist()):
        u = (u[0], u[1])
        found = next((i for i in range(position, len(sent)) if sent[i][1] == u), None)
        if found is not None:
            position = found + 1
            out.append((sent[found][0], received, sent[found][2]))
        elif position == len(sent) and sent[-1][1] == u:
            out.append((sent[-1][0], received, True))  # repeated after the last status
    return out


def late_commands(run: Run, dt: float) -> int | None:
    """Commands recorded after the state that follows the one they answer.

    A command answering state k recorded after state k + 1 was is *late*: a
    realtime simulator holds it for a later state than its own.  Meaningful with
    the recorder on the simulator's host.  Pairing: :func:`answered_commands`.
    """
    answered = answered_commands(run, dt)
    if answered is None:
        return None
    arrival = dict(zip(run.steps(dt).tolist(), run.state_receive_times.tolist()))
    late = 0
    for step, received, _ in answered:
        following = arrival.get(step + 1)
        late += int(following is not None and received > following)
    return late


def response_times_ms(run: Run, dt: float) -> np.ndarray | None:
    """State → command time at the recorder, ms, one per answered state (T',).

    The bag time of each command less that of the first copy of the state it
    answers, both taken by the recorder (the middleware's receive times), so
    it is what an outside subscriber sees: the MPC's tick plus both messages'
    delivery.  Repeats for re-sent states are left out; None without tick
    statuses.
    """
    answered = answered_commands(run, dt)
    if answered is None:
        return None
    arrival = dict(zip(run.steps(dt).tolist(), run.state_receive_times.tolist()))
    times = [
        1e3 * (received - arrival[step])
        for step, received, repeat in answered
        if not repeat and step in arrival
    ]
    return np.asarray(times, dtype=float)


def _held_commands(run: Run, hover: float) -> np.ndarray:
    """Command in force at each state (zero-order hold of the answers), shape (T, 2)."""
    valid = np.isfinite(run.command_stamps)
    stamps, commands = run.command_stamps[valid], run.commands[valid]
    order = np.argsort(stamps, kind="stable")
    stamps, commands = stamps[order], commands[order]
    held = np.full((run.stamps.size, 2), hover)
    if stamps.size:
        # The last command answering a state at or before each state's stamp.
        idx = np.searchsorted(stamps, run.stamps, side="right") - 1
        held[idx >= 0] = commands[idx[idx >= 0]]
    return held


def _stats(values: np.ndarray) -> dict[str, float | None]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"median": None, "p99": None, "max": None, "mean": None}
    return {
        "median": float(np.median(v)),
        "p99": float(np.percentile(v, 99)),
        "max": float(np.max(v)),
        "mean": float(np.mean(v)),
    }


def _counter(record: DiagnosticRecord | None, key: str) -> int | None:
    if record is None or key not in record.values:
        return None
    value = record.number(key)
    return int(value) if math.isfinite(value) else None


def _flag(record: DiagnosticRecord | None, key: str) -> bool | None:
    if record is None or key not in record.values:
        return None
    return record.values[key] == "True"


def ground_summary(sim_last: DiagnosticRecord | None) -> dict:
    """Touchdowns and crashes from the simulator's last status (None where not recorded:
    no simulator diagnostics, or a simulator from before the ground model)."""
    crashed = _flag(sim_last, "crashed")
    speed = sim_last.number("max_touchdown_speed") if sim_last is not None else math.nan
    return {
        "ground_enabled": _flag(sim_last, "ground.enabled"),
        "touchdowns": _counter(sim_last, "touchdowns"),
        "crashes": _counter(sim_last, "crashes"),
        "crashed": crashed,
        "crash_step": _counter(sim_last, "crash_step") if crashed else None,
        "crash_reason": sim_last.values.get("crash_reason") if crashed else None,
        "stopped_by_crash": _flag(sim_last, "stopped_by_crash"),
        "max_touchdown_speed_mps": speed if math.isfinite(speed) else None,
    }


def build_report(
    bag_path: str | Path,
    out_dir: str | Path | None = None,
    *,
    namespace: str | None = None,
    thrust_bounds: tuple[float, float] | None = None,
    dt: float | None = None,
    reference_mode: str | ReferenceMode = ReferenceMode.REPEAT,
    animation: bool = True,
    max_frames: int = 150,
) -> RunSummary:
    """Write the report of a bag into ``out_dir`` (default ``<bag>/report``); return the summary.

    Args:
        bag_path: the rosbag2 bag.
        out_dir: output folder, created if missing.
        namespace: robot namespace (see :func:`read_run`).
        thrust_bounds: (thrust_min, thrust_max) in N, drawn and checked;
            default: the simulator's, recorded in its diagnostics (``model.*``),
            else (0, 10).
        dt: step, s; default: the simulator's recorded one, else inferred from
            the state stamps (0.04 with one state).
        reference_mode: the loop reference's ``repeat`` or ``hold`` mode.
        animation: write the GIF (and MP4 with ffmpeg).
        max_frames: most frames of the animation.

    Raises:
        ReportError: see :func:`read_run`.
        InvalidParameterError: bad bounds, dt or reference mode.
    """
    run = read_run(bag_path, namespace)
    recorded = run.recorded_model()
    model_source = "simulator diagnostics" if recorded else "defaults (none recorded)"
    dt_source = "option"
    if dt is None and "dt" in recorded:
        dt, dt_source = recorded["dt"], "simulator diagnostics"
    if dt is None:
        dt = run.infer_dt()
        dt_source = "state stamps"
        if dt is None:
            dt, dt_source = QuadrotorParams().dt, "default (one state only)"
    if thrust_bounds is None:
        thrust_bounds = (
            recorded.get("thrust_min", DEFAULT_THRUST_BOUNDS[0]),
            recorded.get("thrust_max", DEFAULT_THRUST_BOUNDS[1]),
        )
    lo, hi = (float(b) for b in thrust_bounds)
    params = QuadrotorParams(**{**recorded, "dt": float(dt), "thrust_min": lo, "thrust_max": hi})
    mode = parse_reference_mode(reference_mode)

    bag = Path(bag_path)
    out = (
        Path(out_dir)
        if out_dir is not None
        else (bag / "report" if bag.is_dir() else bag.with_name(bag.stem + "_report"))
    )
    out.mkdir(parents=True, exist_ok=True)

    steps = run.steps(dt)
    first, last = int(steps[0]), int(steps[-1])
    x_ref = loop_reference(first, last - first + 1, mode)[steps - first]
    reference_source = f"the loop ({mode.value})"
    covered, recorded_ref = run.recorded_reference(dt)
    if covered.any():
        # the reference the MPC flew (its quad2d/reference windows), the loop elsewhere
        x_ref[covered] = recorded_ref[covered]
        for i in range(1, x_ref.shape[0]):
            x_ref[i, THETA] = unwrap_to_hint(x_ref[i, THETA], x_ref[i - 1, THETA])
        reference_source = f"the MPC's quad2d/reference ({int(covered.sum())} of {covered.size}"
        reference_source += " states)" if covered.all() else " states; the loop at the rest)"
    x = run.states.copy()
    # The whole sequence by whole turns, its first angle nearest the reference.
    turns = round((unwrap_to_hint(x[0, THETA], x_ref[0, THETA]) - x[0, THETA]) / math.tau)
    x[:, THETA] += math.tau * turns
    t = run.stamps
    events = run.push_stamps if run.push_stamps.size else None

    written: list[Path] = []
    written += figures.plot_states(t, x, x_ref, out, prefix="state", title="run", events=events)
    commands = run.commands
    plotted = np.isfinite(run.command_stamps)
    if np.any(plotted):
        written.append(
            figures.plot_controls(
                run.command_stamps[plotted],
                commands[plotted],
                lo,
                hi,
                out / "controls.png",
                title="rotor thrusts (commands)",
                events=events,
            )
        )
    written.append(figures.plot_path(x, x_ref, out / "path.png", title="path"))

    ticks = mpc_ticks(run, dt)
    check = check_run(run, dt)
    sim_records = run.simulator_diagnostics()
    sim_last = sim_records[-1] if sim_records else None
    sim_mode = sim_last.values.get("mode") if sim_last else None
    lockstep = sim_mode == "lockstep"
    solve = ticks.solve_time_ms
    budget_last = None
    if solve.size:
        finite_budget = ticks.budget_ms[np.isfinite(ticks.budget_ms)]
        budget_last = float(finite_budget[-1]) if finite_budget.size else None
        # A lockstep MPC reports the realtime budget but does not enforce it.
        label = "budget (realtime; not enforced in lockstep)" if lockstep else "budget"
        written.append(
            figures.plot_solve_times(
                ticks.time_s, solve, ticks.budget_ms, out / "solve_time.png", label
            )
        )
        written.append(
            figures.plot_solve_histogram(solve, budget_last or 0.0, out / "solve_time_hist.png")
        )
        written.append(
            figures.plot_sqp_iterations(
                ticks.time_s, ticks.sqp_iterations, out / "sqp_iterations.png"
            )
        )
        written.append(figures.plot_costs(ticks.time_s, ticks.cost, out / "cost.png", events))
    if animation:
        written += figures.animate(
            x,
            _held_commands(run, params.hover_thrust),
            params,
            out,
            stem="animation",
            x_ref=x_ref,
            max_frames=max_frames,
        )

    # loop_metrics needs at least one command; without any, the thrust figures are None.
    metrics = loop_metrics(
        x, commands if commands.size else np.full((1, 2), lo), x_ref, (lo, hi), N_WAVE
    )
    if not commands.size:
        metrics.update(thrust_min_N=None, thrust_max_N=None, thrust_bound_violations=0)
    mpc_last = ticks.last
    response_ms = response_times_ms(run, dt)
    response = _stats(response_ms if response_ms is not None else np.zeros(0))
    summary = RunSummary(
        bag=str(bag),
        storage=run.storage,
        namespace=run.namespace,
        topics=run.topics,
        topic_counts=run.topic_counts,
        topic_types=run.topic_types,
        states=int(x.shape[0]),
        duplicate_states=run.duplicate_states,
        rejected_messages=run.rejected,
        dt_s=float(dt),
        dt_source=dt_source,
        model=asdict(params),
        model_source=model_source,
        first_step=first,
        last_step=last,
        missing_steps=int(last - first + 1 - np.unique(steps).size),
        sim_time_start_s=float(t[0]),
        sim_time_end_s=float(t[-1]),
        sim_time_span_s=float(t[-1] - t[0]),
        reference_mode=mode.value,
        reference_source=reference_source,
        theta_shift_turns=int(turns),
        rmse_m=metrics["rmse_m"],
        rmse_per_loop_m=metrics["rmse_per_loop_m"],
        loop_first_steps=[int(s) for s in steps[0 : x.shape[0] - 1 : N_WAVE]],
        max_abs_theta_error_rad=metrics["max_abs_theta_error_rad"],
        final_theta_rad=metrics["final_theta_rad"],
        min_py_m=metrics["min_py_m"],
        commands=int(commands.shape[0]),
        thrust_bounds_N=[lo, hi],
        thrust_min_N=metrics["thrust_min_N"],
        thrust_max_N=metrics["thrust_max_N"],
        thrust_bound_violations=metrics["thrust_bound_violations"],
        pushes=int(run.pushes.shape[0]),
        push_times_s=[float(s) for s in run.push_stamps],
        duplicate_pushes=run.duplicate_pushes,
        # a push stamped k dt lands after the step k -> k+1: one stamped at or
        # after the last state is not in this run's states
        pushes_after_last_state=int(np.sum(run.push_stamps >= t[-1] - 0.5 * dt)),
        pushes_applied=_counter(sim_last, "disturbances_applied"),
        mpc_ticks=int(solve.size),
        solve_time_ms=_stats(solve),
        sqp_iterations=_stats(ticks.sqp_iterations),
        prepared_answers=_counter(mpc_last, "prepared_answers"),
        prepare_time_ms=_stats(ticks.prepare_time_ms[ticks.prepare_time_ms > 0.0]),
        budget_ms=budget_last,
        deadline_misses=_counter(mpc_last, "deadline_misses"),
        fallbacks=_counter(mpc_last, "fallbacks"),
        not_converged=_counter(mpc_last, "not_converged"),
        mpc_status_levels=_level_counts(run.mpc_diagnostics()),
        simulator_mode=sim_mode,
        simulator_last_diagnostics=sim_last.values if sim_last else None,
        stale_ticks=_counter(sim_last, "stale_ticks"),
        simulator_last_message=sim_last.message if sim_last else None,
        **ground_summary(sim_last),
        completeness=asdict(check),
        complete=check.complete,
        out_dir=str(out),
        late_states=_counter(mpc_last, "late_states"),
        late_commands=late_commands(run, dt),
        response_ms_median=response["median"],
        response_ms_p99=response["p99"],
        superseded_commands=_counter(sim_last, "superseded_commands"),
    )
    json_path, md_path = out / "summary.json", out / "summary.md"
    written += [json_path, md_path]
    summary.files = sorted(p.name for p in written)
    json_path.write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
    md_path.write_text(summary_markdown(summary))
    return summary


def _level_counts(records: list[DiagnosticRecord]) -> dict[str, int]:
    names = ("OK", "WARN", "ERROR", "STALE")
    counts = {n: 0 for n in names}
    for r in records:
        if 0 <= r.level < len(names):
            counts[names[r.level]] += 1
    return counts


def _fmt(value, spec: str = ".4f", unit: str = "") -> str:
    if value is None:
        return "n/a"
    return f"{value:{spec}}{' ' + unit if unit else ''}"


def _skipped_text(c: dict) -> str:
    skipped = c["skipped_ticks"]
    if not c["tick_statuses_recorded"]:
        return "n/a (no MPC diagnostics)"
    return f"{len(skipped)}" + (f" (steps {step_ranges(skipped)})" if skipped else "")


def _ground_text(s: RunSummary) -> str:
    if s.ground_enabled is None:
        return "n/a (not in the simulator's diagnostics)"
    if not s.ground_enabled:
        return "off (py may go below the ground: see min py)"
    text = (
        f"on: {s.touchdowns} touchdowns (fastest {_fmt(s.max_touchdown_speed_mps, '.3f')} "
        f"m/s), {s.crashes} crashes"
    )
    if s.crashed:
        text += f"; **crashed** at step {s.crash_step}: {s.crash_reason}"
        if s.stopped_by_crash:
            text += " (the simulator stopped there)"
    return text


def summary_markdown(s: RunSummary) -> str:
    """The summary as a Markdown document (two tables: the run, the topics)."""
    ns = s.namespace or "/"
    rows = [
        (
            "states",
            f"{s.states} (steps {s.first_step}–{s.last_step}, "
            f"{s.missing_steps} missing, {s.duplicate_states} re-sent)",
        ),
        ("dt", f"{s.dt_s:g} s ({s.dt_source})"),
        (
            "sim time",
            f"{s.sim_time_start_s:.3f} – {s.sim_time_end_s:.3f} s (span {s.sim_time_span_s:.3f} s)",
        ),
        ("RMSE (px, py), overall", _fmt(s.rmse_m, unit="m")),
    ]
    for i, (rmse, step) in enumerate(zip(s.rmse_per_loop_m, s.loop_first_steps)):
        rows.append((f"RMSE (px, py), loop {i + 1} (from step {step})", _fmt(rmse, unit="m")))
    sol, its = s.solve_time_ms, s.sqp_iterations
    rows += [
        ("max \\|θ − θ_ref\\|", _fmt(s.max_abs_theta_error_rad, unit="rad")),
        ("final θ", _fmt(s.final_theta_rad, unit="rad")),
        ("min py", _fmt(s.min_py_m, unit="m")),
        ("ground: touchdowns, crashes", _ground_text(s)),
        ("commands", str(s.commands)),
        (
            "thrust range",
            f"[{_fmt(s.thrust_min_N)}, {_fmt(s.thrust_max_N)}] N "
            f"(bounds [{s.thrust_bounds_N[0]:g}, {s.thrust_bounds_N[1]:g}] N)",
        ),
        ("thrust bound violations", str(s.thrust_bound_violations)),
        (
            "pushes (applied by the simulator; stamped at/after the last state)",
            f"{s.pushes} ({_fmt(s.pushes_applied, 'd')}; {s.pushes_after_last_state})",
        ),
        ("MPC ticks", str(s.mpc_ticks)),
        (
            "solve time median / p99 / max",
            f"{_fmt(sol['median'], '.3f')} / "
            f"{_fmt(sol['p99'], '.3f')} / {_fmt(sol['max'], '.3f')} ms",
        ),
        (
            "ticks answered ahead (solved at the predicted state); the solves ahead the "
            "ticks started from, median / p99",
            f"{_fmt(s.prepared_answers, 'd')}; {_fmt(s.prepare_time_ms.get('median'), '.3f')} / "
            f"{_fmt(s.prepare_time_ms.get('p99'), '.3f')} ms",
        ),
        ("budget", _fmt(s.budget_ms, ".3f", "ms")),
        ("simulator mode", s.simulator_mode or "n/a"),
        (
            "simulator run (run_id); the MPC's ticks before it (kept from earlier runs)",
            f"{', '.join(s.completeness.get('simulator_runs') or ['n/a'])}; "
            f"{s.completeness.get('mpc_ticks_before_run', 0)}",
        ),
        ("SQP iterations median / max", f"{_fmt(its['median'], 'g')} / {_fmt(its['max'], 'g')}"),
        ("deadline misses", _fmt(s.deadline_misses, "d")),
        ("fallbacks", _fmt(s.fallbacks, "d")),
        ("not converged", _fmt(s.not_converged, "d")),
        ("stale ticks (simulator stepped without a fresh command)", _fmt(s.stale_ticks, "d")),
        ("late states (older than the newest; not answered)", _fmt(s.late_states, "d")),
        ("late commands (recorded after the next state)", _fmt(s.late_commands, "d")),
        (
            "state → command at the recorder, median / p99",
            f"{_fmt(s.response_ms_median, '.3f')} / {_fmt(s.response_ms_p99, '.3f')} ms",
        ),
        (
            "superseded commands (two in one realtime period, the older never held)",
            _fmt(s.superseded_commands, "d"),
        ),
        ("skipped ticks (states the MPC did not answer)", _skipped_text(s.completeness)),
        (
            "complete",
            "yes" if s.complete else "**NO**: " + "; ".join(s.completeness["problems"]),
        ),
    ]
    lines = [
        "# quad2d run report",
        "",
        f"Bag `{s.bag}` ({s.storage or 'unknown storage'}), namespace `{ns}`, "
        f"reference: {s.reference_source}.",
        "",
        "| quantity | value |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in rows),
        "",
        "| topic | type | messages |",
        "|---|---|---|",
        *(
            f"| `{topic}` | `{s.topic_types.get(topic, '')}` | {count} |"
            for topic, count in sorted(s.topic_counts.items())
        ),
        "",
    ]
    return "\n".join(lines)
