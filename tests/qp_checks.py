"""Oracles for QP answers that hold at the accuracy a solver promises.

``QPData`` is ``min ½ dᵀ P d + gᵀ d  s.t.  A d = b, G d <= h, lb <= d <= ub`` with
the multiplier convention of ``quad2d_mpc.qp_data.Multipliers``: stationarity is
``P d + g + Aᵀ eq + Gᵀ ineq + box = 0``, ``ineq >= 0``, ``box < 0`` only at a
lower bound and ``box > 0`` only at an upper one.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse.linalg as spla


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


def violations(qp, d: np.ndarray) -> dict[str, np.ndarray]:
    """How far ``d`` is outside each constraint (>= 0; equalities: |A d - b|)."""
    out = {
        "eq": np.abs(qp.A @ d - qp.b),
        "lower": np.maximum(0.0, qp.lb - d),
        "upper": np.maximum(0.0, d - qp.ub),
    }
    out["ineq"] = np.maximum(0.0, qp.G @ d - qp.h) if qp.G is not None else np.zeros(0)
    return out


def _weighted_violation(qp, d: np.ndarray, m) -> float:
    """``Σ |m_i| · (how far d is on the wrong side of constraint i)``."""
    v = violations(qp, d)
    slack = float(np.abs(m.eq) @ v["eq"])
    slack += float(np.maximum(m.box, 0.0) @ v["upper"])
    slack += float(np.maximum(-m.box, 0.0) @ v["lower"])
    if qp.G is not None:
        slack += float(m.ineq @ v["ineq"])
    return slack


def _complementarity_terms(qp, d: np.ndarray, m) -> float:
    """``|L(d, m) - f(d)|`` at the exact point: its roundoff in the equalities times the
    multipliers, and the multipliers of its active constraints times their gaps."""
    terms = float(np.abs(m.eq) @ np.abs(qp.A @ d - qp.b))
    if qp.G is not None:
        terms += float(m.ineq @ np.abs(qp.G @ d - qp.h))
    bound = np.where(m.box > 0.0, qp.ub, np.where(m.box < 0.0, qp.lb, 0.0))
    active = m.box != 0.0
    terms += float(np.abs(m.box[active]) @ np.abs(d - bound)[active])
    return terms


def objective_upper_bound(qp, exact_step: np.ndarray, exact_m, other_step: np.ndarray) -> float:
    """What an exact KKT point's objective may be, given another solver's answer.

    For a convex QP and a KKT point ``a`` with multipliers ``m``, ``L(·, m)`` is convex
    and stationary at ``a``, so ``f(a) + [L(a) - f(a)] = L(a) <= L(o)``, and
    ``L(o) - f(o)`` is at most what ``o`` violates weighted by ``|m|``.  So an
    interior-point answer may have a lower objective than the optimum only by what it
    violates, weighted by the multipliers (the accuracy it promises); ``L(a) - f(a)``
    (roundoff in the equalities times large multipliers, complementarity gaps) counts
    on our side.  Stationarity is not assumed here but checked by :func:`kkt_residuals`:
    a point that is not stationary can exceed this bound.
    """
    return (
        objective(qp, other_step)
        + _weighted_violation(qp, other_step, exact_m)
        + _complementarity_terms(qp, exact_step, exact_m)
    )


def assert_objective_not_above(qp, exact, other_step: np.ndarray, rtol: float = 1e-9) -> None:
    """``exact`` (a QPResult at a KKT point) is no worse than ``other_step``, up to what
    ``other_step`` violates (see :func:`objective_upper_bound`) and roundoff."""
    f = objective(qp, exact.step)
    bound = objective_upper_bound(qp, exact.step, exact.multipliers, other_step)
    scale = 1.0 + abs(f) + float(np.abs(qp.g).max()) * float(np.abs(exact.step).max())
    assert f <= bound + rtol * scale, (f, bound, objective(qp, other_step))


def stationarity_and_feasibility(qp, d: np.ndarray, m) -> tuple[float, float]:
    """The largest stationarity residual and the largest constraint violation at (d, m)."""
    r = qp.P @ d + qp.g + qp.A.T @ m.eq + m.box
    if qp.G is not None:
        r += qp.G.T @ m.ineq
    prim = max(
        float(np.abs(qp.A @ d - qp.b).max()),
        float(np.max(qp.lb - d)),
        float(np.max(d - qp.ub)),
        float(np.max(qp.G @ d - qp.h)) if qp.G is not None else 0.0,
    )
    return float(np.abs(r).max()), max(prim, 0.0)


def dual_value(qp, m) -> float:
    """The dual function at the multipliers: a lower bound on the convex QP's optimum
    (weak duality) when they are dual feasible (``ineq >= 0``, box signs as above)."""
    rhs = qp.g + qp.A.T @ m.eq + m.box
    if qp.G is not None:
        rhs = rhs + qp.G.T @ m.ineq
    x = -spla.spsolve(qp.P.tocsc(), rhs)
    upper, lower = np.maximum(m.box, 0.0), np.maximum(-m.box, 0.0)
    value = 0.5 * x @ (qp.P @ x) + qp.g @ x + m.eq @ (qp.A @ x - qp.b)
    if qp.G is not None:
        value += m.ineq @ (qp.G @ x - qp.h)
    value += upper[upper > 0] @ (x - qp.ub)[upper > 0] + lower[lower > 0] @ (qp.lb - x)[lower > 0]
    return float(value)
