"""``mpc`` node: answers every ``quad2d/state`` with a ``quad2d/thrust`` command.

Thin adapter around :class:`quad2d_mpc.tick.MPCTicker`: parameters in,
messages converted by :mod:`quad2d_msgs_util`, one ``on_state`` per state,
command, plan, reference and diagnostics out.  The state callback solves at
once (its reader keeps only the newest state); a state that waits for the
thrust readers to match is retried by a timer.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry, Path
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from quad2d_mpc.mpc import (
    MPC_MODES,
    RECOVERY_STARTS,
    MPCConfig,
    MPCController,
    trajectory_reference,
)
from quad2d_mpc.ocp_config import AltitudeConstraint, CostWeights
from quad2d_mpc.qp import (
    OsqpBackend,
    PiqpBackend,
    QpsolversBackend,
    make_backend,
    solver_choices,
)
from quad2d_mpc.qp.active_set import ActiveSetBackend
from quad2d_mpc.sqp import HESSIANS, INDEFINITE
from quad2d_mpc.tick import MPCTicker, budget_from_fraction
from quad2d_msgs_util import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    diagnostic_array,
    diagnostic_status,
    odometry_to_state,
    states_to_path,
    thrust_to_msg,
    time_to_nanoseconds,
)
from quad2d_sim.errors import InvalidInputError, InvalidParameterError
from quad2d_sim.ros.common import (
    CONTROL_QOS,
    DEFAULT_QOS,
    DIAGNOSTICS_TOPIC,
    PLAN_TOPIC,
    REFERENCE_TOPIC,
    STATE_TOPIC,
    THRUST_TOPIC,
    ParameterSet,
    ParamSpec,
    enough_subscribers,
    has_readers,
    loop_reader_qos,
    loop_reliability_spec,
    model_param_specs,
    params_from,
    run_node,
    wait_for_subscribers_spec,
)

# The state reader keeps one sample: the MPC answers the newest state.  States
# queued while the node was busy or still connecting (a burst of the backlog
# arrives when a running simulator matches late) would otherwise be answered one
# by one, each command for a state long gone.  Its reliability: loop_reader_qos.


def mpc_param_specs() -> list[ParamSpec]:
    """The MPC node's parameters; defaults come from :class:`MPCConfig` (one source)."""
    d = MPCConfig()
    return model_param_specs() + [
        ParamSpec("horizon", d.horizon, "prediction horizon H, steps (structural)", 2, 500, True),
        ParamSpec("state_weights", list(d.weights.state), "diagonal of Q", 0.0, 1e6, length=6),
        ParamSpec("control_weights", list(d.weights.control), "diagonal of R", 0.0, 1e6, length=2),
        ParamSpec(
            "terminal_weights",
            list(d.weights.terminal),
            "diagonal of the terminal weight (default Q; the report had none)",
            0.0,
            1e6,
            length=6,
        ),
        ParamSpec(
            "altitude_constraint",
            d.altitude.mode.value,
            "py >= py_min: soft (exact penalty), hard, off",
            choices=("soft", "hard", "off"),
        ),
        ParamSpec(
            "py_min",
            d.altitude.py_min,
            "lowest allowed altitude of the plan, m (default 0: the ground; 0.05 keeps a "
            "margin above it, docs/ground.md)",
            -100.0,
            100.0,
        ),
        ParamSpec(
            "altitude_l1_penalty",
            d.altitude.l1_penalty,
            "exact (L1) penalty per m below py_min per step",
            0.0,
            1e7,
        ),
        ParamSpec(
            "altitude_l2_penalty",
            d.altitude.l2_penalty,
            "quadratic penalty on the altitude slack",
            0.0,
            1e7,
        ),
        ParamSpec(
            "reference_mode",
            d.reference_mode,
            "after the first loop: repeat or hold",
            choices=("repeat", "hold"),
        ),
        ParamSpec(
            "trajectory_file", "", "track this quad2d-plan trajectory.npz instead of the loop"
        ),
        ParamSpec(
            "max_sqp_iterations",
            d.sqp.max_iterations,
            "SQP iterations per tick (the lockstep budget)",
            1,
            1000,
        ),
        ParamSpec(
            "sqp_tolerance",
            d.sqp.tolerance,
            "violation / stationarity / scaled step tolerance",
            1e-12,
            1.0,
        ),
        ParamSpec(
            "hessian",
            d.sqp.hessian,
            "QP Hessian: exact (the Lagrangian's, reduced Hessian made positive definite: "
            "Newton steps, the default), gauss-newton (the cost's, design §2) or theta-curvature "
            "(plus the dynamics' curvature on the attitude diagonal)",
            choices=HESSIANS,
        ),
        ParamSpec(
            "indefinite",
            d.sqp.indefinite,
            "an exact-Hessian iteration whose reduced Hessian is not positive definite: shift "
            "(Ipopt's inertia correction, the default), gauss-newton (that iteration's "
            "Gauss-Newton QP) or lift",
            choices=INDEFINITE,
        ),
        ParamSpec(
            "second_order_correction",
            d.sqp.second_order_correction,
            "where the filter rejects a full step, try it corrected for the dynamics' curvature "
            "(one more QP) before backtracking",
        ),
        ParamSpec(
            "line_search_rho", d.sqp.rho, "step reduction factor of the line search", 1e-3, 0.999
        ),
        ParamSpec("line_search_alpha_min", d.sqp.alpha_min, "smallest step tried", 1e-12, 0.5),
        ParamSpec(
            "qp_max_iterations",
            0,
            "iteration limit of each QP solve (0: the solver's own); a QP that hits it "
            "fails and the fallback command answers; changed at run time, the warm start stays",
            0,
            10**6,
        ),
        ParamSpec(
            "mode",
            d.mode,
            "sqp (iterate to tolerance/budget) or rti (one QP per tick)",
            choices=MPC_MODES,
        ),
        ParamSpec(
            "recovery_start",
            d.recovery_start,
            "after a push (the state far from the shifted plan) also run the SQP from this "
            "guess and keep the better result: off, hover or righting (a level-and-stop-the-fall "
            "rollout); off, with py_min 0.0 and altitude penalties 300 / 30, is the plain "
            "formulation",
            choices=RECOVERY_STARTS,
        ),
        ParamSpec(
            "recovery_threshold",
            d.recovery_threshold,
            "a push: the largest difference in vx, vy (m/s) or omega (rad/s) between the "
            "measured state and the shifted plan's",
            1e-3,
            100.0,
        ),
        ParamSpec("lockstep", False, "budget in SQP iterations only (deterministic results)"),
        ParamSpec(
            "prepare_next",
            True,
            "realtime, mode sqp: once a command is out, solve the next step's tick at the state "
            "the model predicts; a state that matches it is answered at once, any other starts "
            "from that solution (lockstep: off)",
        ),
        ParamSpec(
            "events_executor",
            True,
            "spin on rclpy's EventsExecutor (rclpy.experimental; less CPU per tick than the "
            "SingleThreadedExecutor)",
            read_only=True,
        ),
        ParamSpec(
            "tick_budget_fraction",
            0.35,
            "realtime wall-clock budget per tick, fraction of dt (leaves room for the OS)",
            0.01,
            1.0,
        ),
        ParamSpec(
            "solver",
            d.solver,
            "QP solver: auto (active-set, both modes), a persistent workspace or a qpsolvers "
            "solver name",
            choices=("auto", *solver_choices()),
        ),
        wait_for_subscribers_spec(THRUST_TOPIC, "answer states"),
        loop_reliability_spec("state_reliability", STATE_TOPIC),
    ]


# Parameters applied to the running controller instead of rebuilding it: the
# warm start, the plan a fallback shifts and the angle unwrapping carry on.
LIVE_PARAMETERS = frozenset({"qp_max_iterations", "prepare_next"})


def qp_backend(solver: str, max_iterations: int = 0):
    """The QP backend ``solver`` with an iteration limit per QP (0: the solver's default)."""
    if max_iterations == 0:
        return make_backend(solver)
    limit = {"max_iter": max_iterations}  # the name OSQP and PIQP both use
    if solver == "active-set":
        # an iteration = one banded factorization; PIQP, which takes the QPs
        # that do not settle, gets the same limit
        return ActiveSetBackend(max_iterations, fallback=PiqpBackend(limit))
    if solver == "piqp-persistent":
        return PiqpBackend(limit)
    if solver == "osqp-persistent":
        return OsqpBackend(limit)
    if solver in ("osqp", "piqp"):
        return QpsolversBackend(solver, limit)
    raise InvalidParameterError(
        "qp_max_iterations", f"no iteration limit for solver {solver!r}: must be 0"
    )


def build_ticker(values: dict[str, Any]) -> MPCTicker:
    """A ticker from the node's parameter values; InvalidParameterError names the bad one."""
    params = params_from(values)
    weights = CostWeights(
        values["state_weights"], values["control_weights"], values["terminal_weights"]
    )
    altitude = AltitudeConstraint(
        values["altitude_constraint"],
        values["py_min"],
        values["altitude_l1_penalty"],
        values["altitude_l2_penalty"],
    )
    tol = values["sqp_tolerance"]
    sqp = replace(
        MPCConfig().sqp,  # what the node has no parameter for stays the MPC's default
        max_iterations=values["max_sqp_iterations"],
        tolerance=tol,
        step_tolerance=tol,
        rho=values["line_search_rho"],
        alpha_min=values["line_search_alpha_min"],
        hessian=values["hessian"],
        indefinite=values["indefinite"],
        second_order_correction=values["second_order_correction"],
    )
    config = MPCConfig(
        values["horizon"],
        weights,
        altitude,
        values["reference_mode"],
        sqp,
        values["solver"],
        values["mode"],
        values["recovery_start"],
        values["recovery_threshold"],
    )
    reference = None
    if values["trajectory_file"]:
        try:
            reference = trajectory_reference(values["trajectory_file"], values["reference_mode"])
        except OSError as exc:
            raise InvalidParameterError("trajectory_file", str(exc)) from None
    try:
        budget = budget_from_fraction(params.dt, values["tick_budget_fraction"])
    except ValueError as exc:
        raise InvalidParameterError("tick_budget_fraction", str(exc)) from None
    backend = None
    if values["qp_max_iterations"]:
        backend = qp_backend(config.qp_solver, values["qp_max_iterations"])
    controller = MPCController(params, config, reference, backend)
    return MPCTicker(controller, lockstep=values["lockstep"], tick_budget=budget)


class MpcNode(Node):
    """Subscribes ``quad2d/state``; publishes thrust, plan, reference and diagnostics."""

    def __init__(self, **kwargs):
        super().__init__("mpc", **kwargs)
        self._params = ParameterSet(self, mpc_param_specs(), build_ticker, self._reconfigure)
        self.ticker: MPCTicker = self._params.config
        self._applied_values = dict(self._params.values)
        self._pending: Odometry | None = None
        self.thrust_pub = self.create_publisher(Float64MultiArray, THRUST_TOPIC, CONTROL_QOS)
        self.plan_pub = self.create_publisher(Path, PLAN_TOPIC, DEFAULT_QOS)
        self.reference_pub = self.create_publisher(Path, REFERENCE_TOPIC, DEFAULT_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DEFAULT_QOS)
        self._last_command = None  # realtime: sent again for a re-sent state
        # Overwritten every tick (building a Path's PoseStamped messages costs more
        # than publishing them: docs/benchmarks.md).
        self._plan_msg, self._reference_msg = Path(), Path()
        values = self._params.values
        state_qos = loop_reader_qos(values["state_reliability"], values["lockstep"], 1)
        self.create_subscription(Odometry, STATE_TOPIC, self._on_state, state_qos)
        # A command published before the simulator's subscription has matched
        # would be lost and stall a lockstep run: hold the state until then.  The
        # retry timer runs only while a state waits (a 50 Hz wake-up costs CPU).
        self._retry_timer = self.create_timer(0.02, self._retry_unmatched)
        self._retry_timer.cancel()
        self.get_logger().info(
            f"mpc ready: horizon {self.ticker.controller.config.horizon}, "
            f"{'lockstep' if self.ticker.lockstep else 'realtime'}, "
            f"solver {self.ticker.controller.config.qp_solver}"
        )

    def _reconfigure(self, ticker: MPCTicker) -> None:
        values = self._params.values
        changed = {k for k, v in values.items() if v != self._applied_values.get(k)}
        self._applied_values = dict(values)
        if changed <= LIVE_PARAMETERS:  # (nothing changed: nothing to rebuild)
            if "qp_max_iterations" in changed:
                self.ticker.controller.backend = ticker.controller.backend
                self.get_logger().info(
                    f"qp_max_iterations {values['qp_max_iterations']}: QP solver replaced, "
                    "warm start kept"
                )
            if "prepare_next" in changed:
                self.get_logger().info(f"prepare_next {values['prepare_next']}")
            return
        old = self.ticker
        ticker.counters = old.counters
        # What the ticker knows of the states so far carries on: the step (for
        # duplicates and time jumps) and the last angle and rate, which unwrap
        # the next angle.  A fresh ticker would unwrap it against the reference,
        # and the quadrotor can lag that by more than pi: the wrong turn.
        ticker._last_step, ticker._last_theta = old._last_step, old._last_theta
        ticker._last_omega = old._last_omega
        self.ticker = ticker
        self.get_logger().info("parameters changed: controller rebuilt, warm start reset")

    def _on_state(self, msg: Odometry) -> None:
        # Solved here, not through a guard condition: the reader keeps only the
        # newest state (depth 1), and a second executor wake per tick cost 0.25 ms.
        self._pending = msg
        self._solve_pending()

    def _retry_unmatched(self) -> None:
        self._retry_timer.cancel()  # _solve_pending starts it again if still unmatched
        self._solve_pending()

    def _solve_pending(self) -> None:
        wanted = self._params.values["wait_for_subscribers"]
        if self._pending is None:
            return
        if not enough_subscribers(self.thrust_pub, wanted, self.ticker.counters.ticks > 0):
            self._retry_timer.reset()
            return
        msg, self._pending = self._pending, None
        ticker = self.ticker
        stamp_ns = time_to_nanoseconds(msg.header.stamp)
        if ticker.is_duplicate(stamp_ns):
            ticker.counters.duplicates += 1
            # Realtime: a re-sent state (state 0, until the simulator has its first
            # command) gets the same command again; with a best-effort thrust reader
            # the first one may have been lost, and the simulator would wait forever.
            # Lockstep answers a stamp once (its reliable hand-shake counts extras).
            if not self._params.values["lockstep"] and self._last_command is not None:
                ticker.counters.repeated_answers += 1
                self.thrust_pub.publish(thrust_to_msg(self._last_command))
            return
        if ticker.is_late(stamp_ns):  # not answered: a newer state's command is out already
            ticker.counters.late_states += 1
            self._publish_diagnostics(
                stamp_ns,
                LEVEL_WARN,
                f"late state (step {ticker.step_of(stamp_ns)}, newest answered "
                f"{ticker.last_step}): not answered",
                self._counter_values(),
            )
            return
        try:
            if stamp_ns < 0:  # no reference step before sim time 0
                raise InvalidInputError(f"state stamp is negative ({stamp_ns} ns)")
            x = odometry_to_state(msg, theta_hint=ticker.theta_hint(ticker.step_of(stamp_ns)))
        except InvalidInputError as exc:
            ticker.counters.rejected_states += 1
            self.get_logger().error(f"state rejected, not solving: {exc}")
            self._publish_diagnostics(
                stamp_ns, LEVEL_ERROR, f"state rejected: {exc}", self._counter_values()
            )
            return
        tick = ticker.on_state(stamp_ns, x)
        if tick is None:
            return
        out = tick.output
        self._last_command = out.command
        self.thrust_pub.publish(thrust_to_msg(out.command))
        t0 = stamp_ns * 1e-9
        dt = ticker.controller.params.dt
        if not out.fallback and has_readers(self.plan_pub):
            self.plan_pub.publish(states_to_path(out.plan, t0, dt, into=self._plan_msg))
        if has_readers(self.reference_pub):
            self.reference_pub.publish(
                states_to_path(out.reference, t0, dt, into=self._reference_msg)
            )
        self._report(tick)
        if self._params.values["prepare_next"]:
            ticker.prepare_next()

    def _counter_values(self) -> dict:
        c = self.ticker.counters
        return {
            "deadline_misses": c.deadline_misses,
            "fallbacks": c.fallbacks,
            "not_converged": c.not_converged,
            "time_jumps": c.time_jumps,
            "rejected_states": c.rejected_states,
            "duplicate_states": c.duplicates,
            "late_states": c.late_states,
            "repeated_answers": c.repeated_answers,
            "recovery_starts": c.recovery_starts,
            "recovery_wins": c.recovery_wins,
            "prepared_answers": c.prepared_answers,
            "ticks": c.ticks,
        }

    def _report(self, tick) -> None:
        out, r = tick.output, tick.output.result
        if out.fallback:
            level, message = LEVEL_ERROR, f"fallback command: {out.reason}"
        elif tick.deadline_missed:
            level, message = LEVEL_WARN, "deadline missed"
        elif not r.converged and self.ticker.controller.config.mode == "sqp":
            level, message = LEVEL_WARN, f"SQP {r.status.value}, best iterate used"
        elif tick.time_jump:
            level, message = LEVEL_WARN, "time jumped backwards: warm start reset"
        else:
            level, message = LEVEL_OK, "converged"
        values = {
            "step": tick.step,
            "state_stamp_ns": tick.stamp_ns,
            "solve_time_ms": out.solve_time * 1e3,
            "sqp_iterations": r.iterations,
            "recovery_start": out.recovery_start,
            "prepared": out.prepared,
            "prepare_time_ms": out.prepare_time * 1e3,
            "prepare_iterations": out.prepare_iterations,
            "sqp_status": r.status.value,
            "qp_status": r.qp_status,
            "cost": r.cost,
            "violation": r.violation,
            "stationarity": r.stationarity,
            "u1": float(out.command[0]),
            "u2": float(out.command[1]),
            "budget_ms": (self.ticker.tick_budget or 0.0) * 1e3,
            "solver": self.ticker.controller.config.qp_solver,
            **self._counter_values(),
        }
        backend = self.ticker.controller.backend
        if hasattr(backend, "fallbacks"):  # the active-set solver: QPs it left to PIQP
            values["qp_solver_fallbacks"] = backend.fallbacks
        self._publish_diagnostics(tick.stamp_ns, level, message, values)

    def _publish_diagnostics(self, stamp_ns: int, level: int, message: str, values: dict) -> None:
        name = f"{self.get_namespace().rstrip('/')}/{self.get_name()}".lstrip("/")
        status = diagnostic_status(name, level, message, values, hardware_id="quad2d")
        self.diag_pub.publish(diagnostic_array([status], max(stamp_ns, 0) * 1e-9))


def main(args: list[str] | None = None) -> int:
    return run_node(
        MpcNode, args, events_executor=lambda node: node.get_parameter("events_executor").value
    )


if __name__ == "__main__":
    sys.exit(main())
