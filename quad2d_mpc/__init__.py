"""Trajectory optimization and MPC for the planar quadrotor (pure numpy/scipy).

The public API; everything else is an implementation module::

    from quad2d_mpc import MPCConfig, MPCController, PlanConfig, plan_loop, run_closed_loop

- the MPC: :class:`MPCController`, :class:`MPCConfig` (:class:`MPCMode`,
  :class:`RecoveryStart`), :class:`MPCOutput`, :func:`trajectory_reference`;
- what it tracks: :class:`Reference` (:class:`LoopReference`, :class:`FileReference`,
  :class:`HoverReference`, :class:`TrajectoryReference` of a :class:`Trajectory`,
  :class:`ScheduledReference`), :func:`feed_forward_thrusts`;
- the offline plan: :func:`plan_loop`, :class:`PlanConfig`, :class:`PlanResult`;
- the closed loop offline: :func:`run_closed_loop`, :class:`ClosedLoopRun`,
  :func:`tracking_rmse`, :func:`loop_metrics`;
- the SQP: :func:`solve_sqp`, :class:`SQPSettings` (:class:`Hessian`,
  :class:`Indefinite`), :class:`SQPResult`, :class:`SQPStatus`;
- the problem: :class:`TrajectoryProblem`, :class:`CostWeights`,
  :class:`AltitudeConstraint`, :class:`AltitudeMode`, :func:`loop_reference`,
  :class:`ReferenceMode`;
- the QP backends: :func:`make_backend`, :func:`solver_choices`,
  :class:`QPBackend`, :class:`QPResult`;
- the errors: :class:`Quad2dError` (the root), :class:`InvalidParameterError`,
  :class:`InvalidInputError`.

Names load on first use, so importing a submodule (the report, say) does not
pay for the solver's compiled kernels.
"""

from __future__ import annotations

import importlib

# public name -> the module that defines it
_EXPORTS = {
    "MPCConfig": "quad2d_mpc.mpc",
    "MPCController": "quad2d_mpc.mpc",
    "MPCMode": "quad2d_mpc.mpc",
    "MPCOutput": "quad2d_mpc.mpc",
    "RecoveryStart": "quad2d_mpc.mpc",
    "trajectory_reference": "quad2d_mpc.mpc",
    "PlanConfig": "quad2d_mpc.planner",
    "PlanResult": "quad2d_mpc.planner",
    "plan_loop": "quad2d_mpc.planner",
    "ClosedLoopRun": "quad2d_mpc.closed_loop",
    "loop_metrics": "quad2d_mpc.closed_loop",
    "run_closed_loop": "quad2d_mpc.closed_loop",
    "tracking_rmse": "quad2d_mpc.closed_loop",
    "Hessian": "quad2d_mpc.sqp",
    "Indefinite": "quad2d_mpc.sqp",
    "SQPResult": "quad2d_mpc.sqp",
    "SQPSettings": "quad2d_mpc.sqp",
    "SQPStatus": "quad2d_mpc.sqp",
    "solve_sqp": "quad2d_mpc.sqp",
    "TrajectoryProblem": "quad2d_mpc.ocp",
    "AltitudeConstraint": "quad2d_mpc.ocp_config",
    "AltitudeMode": "quad2d_mpc.ocp_config",
    "CostWeights": "quad2d_mpc.ocp_config",
    "ReferenceMode": "quad2d_mpc.reference",
    "Reference": "quad2d_mpc.reference",
    "LoopReference": "quad2d_mpc.reference",
    "FileReference": "quad2d_mpc.reference",
    "HoverReference": "quad2d_mpc.reference",
    "TrajectoryReference": "quad2d_mpc.reference",
    "ScheduledReference": "quad2d_mpc.reference",
    "Trajectory": "quad2d_sim.trajectory",
    "feed_forward_thrusts": "quad2d_sim.trajectory",
    "loop_reference": "quad2d_mpc.reference",
    "QPBackend": "quad2d_mpc.qp",
    "QPResult": "quad2d_mpc.qp",
    "make_backend": "quad2d_mpc.qp",
    "solver_choices": "quad2d_mpc.qp",
    "InvalidInputError": "quad2d_sim.errors",
    "InvalidParameterError": "quad2d_sim.errors",
    "Quad2dError": "quad2d_sim.errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'quad2d_mpc' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
