"""Oracles for QP answers that hold at the accuracy a solver promises.

``QPData`` is ``min ½ dᵀ P d + gᵀ d  s.t.  A d = b, G d <= h, lb <= d <= ub`` with
the multiplier convention of ``quad2d_mpc.ocp.Multipliers``: stationarity is
``P d + g + Aᵀ eq + Gᵀ ineq + box = 0``, ``ineq >= 0``, ``box < 0`` only at a
lower bound and ``box > 0`` only at an upper one.
"""

from __future__ import annotations

import numpy as np


def objective(qp, d: np.ndarray) -> float:
    """The QP's objective ``½ dᵀ P d + gᵀ d`` at ``d``."""
    return float(0.5 * d @ (qp.P @ d) + qp.g @ d)


def kkt_residuals(qp, d: np.ndarray, m) -> dict[str, float]:
    """Largest violation of each KKT condition of ``qp`` at (d, m), from QPData alone."""
    r = qp.P @ d + qp.g + qp.A.T @ m.eq + m.box
    g_viol = 0.0
    comp = 0.0
    if qp.G is not None:
        r += qp.G.T @ m.ineq
        gd = qp.G @ d - qp.h
        g_viol = max(0.0, float(gd.max()))
        comp = float(np.max(np.abs(m.ineq * gd)))
        assert np.all(m.ineq >= 0.0)
    lower, upper = m.box < 0.0, m.box > 0.0
    comp = max(comp, float(np.max(np.abs(m.box[lower] * (d - qp.lb)[lower]), initial=0.0)))
    comp = max(comp, float(np.max(np.abs(m.box[upper] * (qp.ub - d)[upper]), initial=0.0)))
    return {
        "stationarity": float(np.abs(r).max()),
        "equality": float(np.abs(qp.A @ d - qp.b).max()),
        "bounds": max(0.0, float(np.max(qp.lb - d)), float(np.max(d - qp.ub))),
        "inequality": g_viol,
        "complementarity": comp,
    }


def _lagrangian_terms(qp, d: np.ndarray, m) -> float:
    """``L(d, m) - f(d)``: the constraint terms of the Lagrangian at ``d``."""
    terms = float(m.eq @ (qp.A @ d - qp.b))
    if qp.G is not None:
        terms += float(m.ineq @ (qp.G @ d - qp.h))
    bound = np.where(m.box > 0.0, qp.ub, np.where(m.box < 0.0, qp.lb, 0.0))
    active = m.box != 0.0
    terms += float(m.box[active] @ (d - bound)[active])
    return terms


def objective_upper_bound(qp, exact_step: np.ndarray, exact_m, other_step: np.ndarray) -> float:
    """What convexity allows the objective at ``exact_step`` to be, given ``other_step``.

    For a convex QP, ``L(·, m)`` is convex, so with ``r = ∇L(exact_step, m)``
    ``f(exact) + t(exact) + rᵀ(other − exact) <= f(other) + t(other)``, where
    ``t = L − f``.  So an exact KKT point can exceed another solver's objective only
    by what that solver's answer violates (weighted by our multipliers) plus our own
    residuals — an inexact (interior-point) answer may have a *lower* objective by
    exactly its infeasibility.  Returns the right-hand bound on ``f(exact_step)``.
    """
    r = qp.P @ exact_step + qp.g + qp.A.T @ exact_m.eq + exact_m.box
    if qp.G is not None:
        r += qp.G.T @ exact_m.ineq
    return (
        objective(qp, other_step)
        + _lagrangian_terms(qp, other_step, exact_m)
        - _lagrangian_terms(qp, exact_step, exact_m)
        - float(r @ (other_step - exact_step))
    )


def assert_objective_not_above(qp, exact, other_step: np.ndarray, rtol: float = 1e-12) -> None:
    """``exact`` (a QPResult at a KKT point) is no worse than ``other_step`` beyond roundoff."""
    f = objective(qp, exact.step)
    bound = objective_upper_bound(qp, exact.step, exact.multipliers, other_step)
    scale = 1.0 + abs(f) + float(np.abs(qp.g).max()) * float(np.abs(exact.step).max())
    assert f <= bound + rtol * scale, (f, bound, objective(qp, other_step))
