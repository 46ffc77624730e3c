"""One primal-dual active-set correction on the exact Hessian's block QP, compiled.

The same step as :meth:`ActiveSetBackend._solve_active_set` takes for a QP with
full (x_k, u_k) stage blocks, in one numba call: the fixed values and the
slacks' curvature for the current states, the equality-constrained solve
(:func:`~quad2d_mpc.newton.block_kkt_solve`), the multipliers, and both
corrections of the states (every one at once, and the single worst one for
when the all-at-once updates cycle).  The Python around it only keeps the
states seen and decides which correction to take.

Variables are in the padded block layout of ``block_kkt_solve``: ``(N+1, 8)``
with x_N's control entries as dummies.  Bounded variables and altitude pairs
are given by flat indices into that layout.
"""

from __future__ import annotations

import numpy as np

from quad2d_mpc.newton import NX, NZ, _apply_a, block_kkt_solve, new_stage_cache, njit
from quad2d_mpc.newton import warm_up as newton_warm_up

# States of a bound and of a soft-altitude pair (active_set.py takes them from here)
FREE, AT_LOWER, AT_UPPER = 0, -1, 1
ABOVE, BELOW, AT = 0, 1, 2

# Return codes of block_correction
FAILED, SETTLED, CHANGED = -1, 0, 1

# Primal scores must exceed this (a floor crossed by less is a round-off)
PRIMAL_MARGIN = 1e-12


@njit(cache=True)
def _best(score, threshold, scalar_threshold, use_scalar, best_score):
    """Index of the largest score if it beats its threshold and ``best_score``, else -1."""
    n = score.shape[0]
    if n == 0:
        return -1
    k = 0
    for i in range(1, n):
        if score[i] > score[k]:
            k = i
    limit = scalar_threshold if use_scalar else threshold[k]
    if score[k] - limit > 0.0 and score[k] > best_score:
        return k
    return -1


@njit(cache=True)
def _consider(score, threshold, scalar_threshold, use_scalar, kind, target, best, single):
    """``single`` = (kind, index, target) if ``score``'s largest beats ``best``; the new best."""
    k = _best(score, threshold, scalar_threshold, use_scalar, best)
    if k < 0:
        return best
    single[0], single[1], single[2] = kind, k, target
    return score[k]


@njit(cache=True)
def deepest_of_runs(score, margin):
    """Keep, of each run of consecutive entries above ``margin``, only the largest.

    The others are set to -inf, in place.  For the altitude pairs (in step
    order): py crossing the floor over a run of steps usually touches it at
    one of them at the optimum, so pinning every crossed step at once
    over-constrains the step, and PDAS then pins and frees pairs for many
    corrections (design.md, the active-set solver).
    """
    n = score.shape[0]
    i = 0
    while i < n:
        if not score[i] > margin:
            i += 1
            continue
        best = i
        j = i + 1
        while j < n and score[j] > margin:
            if score[j] > score[best]:
                best = j
            j += 1
        for q in range(i, j):
            if q != best:
                score[q] = -np.inf
        i = j


@njit(cache=True)
def block_correction(
    hb,
    g_qp,
    ad,
    bd,
    b,
    lb,
    ub,
    bounded,
    bstate,
    alt_py,
    floor,
    s_lb,
    p_s,
    g_s,
    astate,
    tol,
    step,
    lam,
    resid,
    nu_b,
    mu,
    d_s,
    nu_s,
    new_bstate,
    new_astate,
    single,
    cache,
):
    """Solve for the current states, then propose their corrections.

    Inputs: ``hb`` (N+1, 8, 8) the QP's blocks, ``g_qp`` (N+1, 8) its gradient,
    ``ad``/``bd`` the stage Jacobians, ``b`` (N+1, 6) the equalities' right side,
    ``lb``/``ub`` (N+1, 8) the step's bounds, ``bounded`` the flat indices of
    bounded variables and ``bstate`` their states, ``alt_py`` the flat indices of
    the altitude rows' py with ``floor`` (d_py + d_s >= floor), ``s_lb`` (d_s >=
    s_lb), ``p_s``/``g_s`` the slacks' curvature and gradient, and ``astate``
    their states; ``tol`` the dual threshold.

    Outputs: ``step`` (N+1, 8), ``lam`` (N+1, 6), ``resid`` (the stationarity
    ``H d + g + Aᵀλ`` before the bounds' and rows' multipliers), ``nu_b`` the
    bounds' multipliers, ``mu``/``d_s``/``nu_s`` each altitude pair's row
    multiplier, slack step and slack-bound multiplier; ``new_bstate`` and
    ``new_astate`` every correction at once, and ``single`` = (kind, index,
    state) of the single worst one (kind 0 a bound, 1 an altitude pair, -1
    none).  ``cache``: :func:`~quad2d_mpc.newton.new_stage_cache` for this
    QP, carried from one correction to the next.  Returns FAILED (a block or S
    not positive definite), SETTLED (the all-at-once correction changes
    nothing) or CHANGED.
    """
    nb = hb.shape[0]
    extra = np.zeros((nb, NZ))
    free = np.ones((nb, NZ), dtype=np.bool_)
    free[nb - 1, NX:] = False  # x_N has no controls
    fixed = np.zeros((nb, NZ))
    g = g_qp.copy()
    fe, ff, ge = extra.reshape(-1), free.reshape(-1), g.reshape(-1)
    fx = fixed.reshape(-1)
    lbf, ubf = lb.reshape(-1), ub.reshape(-1)
    for i in range(bounded.shape[0]):
        j = bounded[i]
        if bstate[i] == AT_LOWER:
            ff[j] = False
            fx[j] = lbf[j]
        elif bstate[i] == AT_UPPER:
            ff[j] = False
            fx[j] = ubf[j]
    for i in range(alt_py.shape[0]):
        j = alt_py[i]
        if astate[i] == BELOW:  # d_s = floor - d_py: the slack's cost acts on py
            fe[j] += p_s[i]
            ge[j] += -p_s[i] * floor[i] - g_s[i]
        elif astate[i] == AT:
            ff[j] = False
            fx[j] = floor[i] - s_lb[i]
    if not block_kkt_solve(hb, extra, free, fixed, g, g_qp, ad, bd, b, step, lam, resid, cache):
        return FAILED
    sf, rf = step.reshape(-1), resid.reshape(-1)

    nbd = bounded.shape[0]
    crossed_lb = np.empty(nbd)
    crossed_ub = np.empty(nbd)
    wrong_sign = np.empty(nbd)
    eps = np.empty(nbd)
    for i in range(nbd):
        j = bounded[i]
        d = sf[j]
        nu = -rf[j]
        new_bstate[i] = bstate[i]
        if bstate[i] == FREE:
            nu_b[i] = 0.0
            crossed_lb[i] = lbf[j] - d
            crossed_ub[i] = d - ubf[j]
            wrong_sign[i] = -np.inf
            eps[i] = 1e-12 * (1.0 + abs(d))
        else:
            nu_b[i] = nu
            crossed_lb[i] = -np.inf
            crossed_ub[i] = -np.inf
            wrong_sign[i] = nu if bstate[i] == AT_LOWER else -nu
            eps[i] = 1e-12
    na = alt_py.shape[0]
    floor_crossed = np.empty(na)
    slack_negative = np.empty(na)
    mu_negative = np.empty(na)
    nu_positive = np.empty(na)
    for i in range(na):
        j = alt_py[i]
        state = astate[i]
        new_astate[i] = state
        d_s[i] = floor[i] - sf[j] if state == BELOW else s_lb[i]
        mu[i] = 0.0 if state == ABOVE else rf[j]
        nu_s[i] = 0.0 if state == BELOW else mu[i] - (p_s[i] * d_s[i] + g_s[i])
        # ABOVE: py must stay above the floor; BELOW: the slack must stay >= 0;
        # AT: 0 <= μ (else the row is inactive), ν_s <= 0 (else the slack leaves 0)
        floor_crossed[i] = floor[i] - s_lb[i] - sf[j] if state == ABOVE else -np.inf
        slack_negative[i] = s_lb[i] - d_s[i] if state == BELOW else -np.inf
        mu_negative[i] = -mu[i] if state == AT else -np.inf
        nu_positive[i] = nu_s[i] if state == AT else -np.inf

    # a floor pin whose multiplier has the wrong sign distorts the whole step (py is a
    # pure state constraint): release those alone first (design.md, the active set)
    release_first = False
    for i in range(na):
        if mu_negative[i] > tol or nu_positive[i] > tol:
            release_first = True
    for i in range(nbd):
        if release_first:
            break
        if crossed_lb[i] > eps[i]:
            new_bstate[i] = AT_LOWER
        if crossed_ub[i] > eps[i]:
            new_bstate[i] = AT_UPPER
    deepest_of_runs(floor_crossed, PRIMAL_MARGIN)
    for i in range(na):
        if release_first:
            break
        if floor_crossed[i] > PRIMAL_MARGIN or slack_negative[i] > PRIMAL_MARGIN:
            new_astate[i] = AT
    for i in range(nbd):
        if release_first:
            break
        if wrong_sign[i] > tol:
            new_bstate[i] = FREE
    for i in range(na):
        if mu_negative[i] > tol:
            new_astate[i] = ABOVE
        if nu_positive[i] > tol:
            new_astate[i] = BELOW

    # the single worst correction: a crossed bound or floor first, else a multiplier sign
    single[0] = -1
    best = -np.inf
    best = _consider(crossed_lb, eps, 0.0, False, 0, AT_LOWER, best, single)
    best = _consider(crossed_ub, eps, 0.0, False, 0, AT_UPPER, best, single)
    best = _consider(floor_crossed, eps, PRIMAL_MARGIN, True, 1, AT, best, single)
    best = _consider(slack_negative, eps, PRIMAL_MARGIN, True, 1, AT, best, single)
    if single[0] < 0:
        best = _consider(wrong_sign, eps, tol, True, 0, FREE, best, single)
        best = _consider(mu_negative, eps, tol, True, 1, ABOVE, best, single)
        best = _consider(nu_positive, eps, tol, True, 1, BELOW, best, single)

    for i in range(nbd):
        if new_bstate[i] != bstate[i]:
            return CHANGED
    for i in range(na):
        if new_astate[i] != astate[i]:
            return CHANGED
    return SETTLED


# Outcomes of block_pdas_solve
SOLVED, FACTOR_FAILED, EQUALITY_FAILED, FLOOR_FLUX, BOUND_FLUX, NOT_SETTLED = range(6)


@njit(cache=True)
def _seen(hist_b, hist_a, n_seen, new_b, new_a):
    """Whether (new_b, new_a) is one of the first ``n_seen`` rows of the history."""
    for r in range(n_seen):
        same = True
        for i in range(new_b.shape[0]):
            if hist_b[r, i] != new_b[i]:
                same = False
                break
        if same:
            for i in range(new_a.shape[0]):
                if hist_a[r, i] != new_a[i]:
                    same = False
                    break
        if same:
            return True
    return False


@njit(cache=True)
def _equalities_hold(step, ad, bd, b, tol):
    """``max |A d - b| <= tol (1 + max |b|)`` for the padded block step."""
    r = np.empty(b.shape)
    _apply_a(step, ad, bd, r)
    worst = 0.0
    scale = 0.0
    for j in range(b.shape[0]):
        for i in range(NX):
            worst = max(worst, abs(r[j, i] - b[j, i]))
            scale = max(scale, abs(b[j, i]))
    return worst <= tol * (1.0 + scale)


@njit(cache=True)
def block_pdas_solve(
    hb, g_qp, ad, bd, b, lb, ub, bounded, bstate, alt_py, floor, s_lb, p_s, g_s, astate, tol,
    step, lam, resid, nu_b, mu, d_s, nu_s, new_bstate, new_astate, single, cache,
    max_corrections, floor_limit, bound_limit, equality_tol, hist_b, hist_a, info,
):  # fmt: skip
    """The whole active-set solve of one block QP: :func:`block_correction` until the
    states settle, in one call.

    The corrections are taken all at once until they come back to states seen
    in this solve (``hist_b``/``hist_a``, at least ``max_corrections + 1``
    rows), then one at a time.  A factorization that fails with floor pins
    turns them into BELOW (pinning py at many steps can make S singular) and
    goes on.  ``bstate``/``astate`` are updated in place.  ``floor_limit`` /
    ``bound_limit``: a first correction that moves at least this many altitude
    pairs / bounds ends the solve (-1: no limit).  Writes ``info`` = (corrections,
    pairs or bounds moved by the first, 1 if it went one at a time) and returns
    one of SOLVED (the outputs hold the settled solution), FACTOR_FAILED,
    EQUALITY_FAILED (settled but ``A d = b`` missed), FLOOR_FLUX, BOUND_FLUX or
    NOT_SETTLED.
    """
    nbd, na = bstate.shape[0], astate.shape[0]
    first_b, first_a = bstate.copy(), astate.copy()
    for i in range(nbd):
        hist_b[0, i] = bstate[i]
    for i in range(na):
        hist_a[0, i] = astate[i]
    n_seen = 1
    one_at_a_time = False
    info[0], info[1], info[2] = 0, 0, 0
    for iteration in range(1, max_corrections + 1):
        info[0] = iteration
        code = block_correction(
            hb, g_qp, ad, bd, b, lb, ub, bounded, bstate, alt_py, floor, s_lb, p_s, g_s,
            astate, tol, step, lam, resid, nu_b, mu, d_s, nu_s, new_bstate, new_astate,
            single, cache,
        )  # fmt: skip
        if code == FAILED:
            pinned = False
            for i in range(na):
                if astate[i] == AT:
                    astate[i] = BELOW
                    pinned = True
            if pinned:
                continue
            return FACTOR_FAILED
        changed = False
        if not one_at_a_time and code != SETTLED:
            if not _seen(hist_b, hist_a, n_seen, new_bstate, new_astate):
                for i in range(nbd):
                    bstate[i] = hist_b[n_seen, i] = new_bstate[i]
                for i in range(na):
                    astate[i] = hist_a[n_seen, i] = new_astate[i]
                n_seen += 1
                changed = True
            else:
                one_at_a_time = True
                info[2] = 1
        if one_at_a_time and not changed and single[0] >= 0:
            if single[0] == 0:
                bstate[single[1]] = single[2]
            else:
                astate[single[1]] = single[2]
            changed = True
        if not changed and not _equalities_hold(step, ad, bd, b, equality_tol):
            return EQUALITY_FAILED
        if iteration == 1:
            moved_a = 0
            for i in range(na):
                if astate[i] != first_a[i]:
                    moved_a += 1
            moved_b = 0
            for i in range(nbd):
                if bstate[i] != first_b[i]:
                    moved_b += 1
            if floor_limit >= 0 and moved_a >= floor_limit:
                info[1] = moved_a
                return FLOOR_FLUX
            if bound_limit >= 0 and moved_b >= bound_limit:
                info[1] = moved_b
                return BOUND_FLUX
        if not changed:
            return SOLVED
    return NOT_SETTLED


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel of the exact-Hessian path."""
    newton_warm_up()
    deepest_of_runs(np.zeros(2), PRIMAL_MARGIN)  # (the diagonal path calls it from Python)
    nb = 3
    hb = np.tile(np.eye(NZ), (nb, 1, 1))
    ad = np.tile(np.eye(NX), (nb - 1, 1, 1))
    bd = np.zeros((nb - 1, NX, NZ - NX))
    vec, idx = np.zeros(1), np.zeros(1, dtype=np.int64)
    block_pdas_solve(
        hb, np.ones((nb, NZ)), ad, bd, np.zeros((nb, NX)), -np.ones((nb, NZ)), np.ones((nb, NZ)),
        idx, idx.copy(), idx + 2, vec, vec, vec, vec, idx.copy(), 1e-10,
        np.zeros((nb, NZ)), np.zeros((nb, NX)), np.zeros((nb, NZ)), vec.copy(), vec.copy(),
        vec.copy(), vec.copy(), idx.copy(), idx.copy(), np.zeros(3, dtype=np.int64),
        new_stage_cache(nb), 3, -1, -1, 1e-8, np.zeros((4, 1), dtype=np.int64),
        np.zeros((4, 1), dtype=np.int64), np.zeros(3, dtype=np.int64),
    )  # fmt: skip
