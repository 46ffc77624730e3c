"""The exact Lagrangian Hessian and its convexification for the stage-structured QP.

Curvature of ``L = J + λᵀc`` (the sign of :meth:`TrajectoryProblem.stationarity`)
beyond the cost's diagonal sits only in each stage's (θ_k, u1_k, u2_k) block:
``c(k+1) = x(k+1) - x(k) - dt f(x(k), u(k))`` with the thrust tilt
``-T sin θ / m`` (vx row) and ``T cos θ / m`` (vy row), ``T = u1 + u2``.

The stage blocks are often indefinite, but the QP needs its Hessian positive
definite only on the null space of the dynamics and of the bounds that are
active.  At the MPC's solutions the indefiniteness lies almost only along
thrusts at a bound (where no step goes), so one backward Riccati sweep does it
without a dense matrix:

- ``Z_k = H_k + M_kᵀ P'_{k+1} M_k`` (``M_k = [A_k B_k]``) and
  ``P'_k = Z_xx - Z_xu Z_uu⁻¹ Z_ux - W_k`` with a small margin
  ``W_k = w diag(Q_k)``: the Riccati recursion of the Hessian with ``W_k`` taken
  off each stage's state block, whose reduced Hessian is positive definite iff
  every pivot ``Z_uu`` is.  A thrust expected at its bound (at it, or with a
  bound multiplier) gets curvature far above the pivot's (``ACTIVE_PIN``): the
  QP's solution does not change while it stays there, and the recursion becomes
  the one with that thrust fixed.  A pivot eigenvalue still below ``floor`` is
  lifted (to ``max(floor, |l|)``) by a 2 x 2 term on that stage's control block
  (acados' PROJECT_REDUC_HESS idea).  Where the reduced Hessian on the free
  thrusts is positive definite (with the margin W), nothing else changes.
- A sparsity-preserving convexification (the idea of Verschueren et al. 2017):
  adding ``½ Σ_k [w_kᵀ P'_{k+1} w_k - x_{k+1}ᵀ P'_{k+1} x_{k+1}]`` with
  ``w_k = M_k z_k + b_{k+1}``, and ``-½ (x_0 - b_0)ᵀ P'_0 (x_0 - b_0)``, all
  zero wherever the QP's equalities hold, changes no feasible point's
  objective, so the QP's solution is unchanged; with these ``P'_k`` every new
  stage block is ``[[Kᵀ Z_uu K + W_k, Z_xu], [Z_ux, Z_uu]]`` (K the gain),
  positive definite, which is what the active-set solver's range-space system
  ``A H⁻¹ Aᵀ`` and PIQP need.  Only the dynamics' multipliers differ:
  ``λ_(k) = λ'_(k) - P'_k dx_k`` for k >= 1.
"""

from __future__ import annotations

import numpy as np

from quad2d_sim.model import CONTROL_DIM, STATE_DIM, THETA, VX, VY

try:  # compiled when numba is there; the same code runs (slowly) without it
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency

    def njit(*args, **kwargs):
        if args and callable(args[0]):
            return args[0]
        return lambda f: f


NX, NU = STATE_DIM, CONTROL_DIM
NZ = NX + NU

# W_k = w diag(Q_k): the margin that keeps the new stage blocks' state part away from singular.
CONVEXIFY_SHIFT = 1e-1
# The margin tried where CONVEXIFY_SHIFT alone makes a pivot low: a reduced Hessian that
# is positive definite but not by w diag(Q) still gets its Newton step, not a δ I shift.
LOW_CONVEXIFY_SHIFT = 1e-3

# Curvature added to a thrust expected at its bound, times the pivot's size: large
# enough that the recursion is (nearly) the one with that thrust fixed.
ACTIVE_PIN = 30


@njit(cache=True)
def stage_hessian_blocks(z, lam_eq, stage_cost, terminal_cost, dt_m, delta, hs, ht):
    """``∇²_yy L`` at z (+ ``delta`` on every diagonal entry) as stage blocks, compiled.

    ``z`` the decision vector (stages of (x_k, u_k), then x_N), ``lam_eq``
    (6 (N+1),) the dynamics' multipliers, ``stage_cost`` (N, 8) and
    ``terminal_cost`` (6,) the cost's diagonal, ``dt_m`` = dt / mass.  Writes
    ``hs`` (N, 8, 8) and ``ht`` (6, 6): the cost's diagonal plus, on each
    stage's (θ_k, u1_k, u2_k), ``∂²(λᵀc)/∂θ_k² = -dt_m T_k (λ_vx sin θ_k -
    λ_vy cos θ_k)`` and ``∂²(λᵀc)/∂θ_k ∂u_k = dt_m (λ_vx cos θ_k + λ_vy sin
    θ_k)`` (both rotors), with λ the multipliers of c(k+1), T_k = u1 + u2.
    """
    n = hs.shape[0]
    hs[:] = 0.0
    ht[:] = 0.0
    for k in range(n):
        o = NZ * k
        for i in range(NZ):
            hs[k, i, i] = stage_cost[k, i] + delta
        theta = z[o + THETA]
        total = z[o + NX] + z[o + NX + 1]
        l_vx, l_vy = lam_eq[NX * (k + 1) + VX], lam_eq[NX * (k + 1) + VY]
        s, c = np.sin(theta), np.cos(theta)
        hs[k, THETA, THETA] += -dt_m * total * (l_vx * s - l_vy * c)
        cross = dt_m * (l_vx * c + l_vy * s)
        for i in range(NU):
            hs[k, THETA, NX + i] = cross
            hs[k, NX + i, THETA] = cross
    for i in range(NX):
        ht[i, i] = terminal_cost[i] + delta


@njit(cache=True)
def block_values(h_out, ht_out, slack_diag, perm, data, diag):
    """The convexified blocks as a CSC ``data`` (through ``perm``) and their diagonal.

    Values are ordered as h_out, ht_out, slack_diag, flattened; ``data[i] =
    values[perm[i]]``, ``diag`` (n_z,) the Hessian's diagonal.  False if a
    block holds a non-finite value.
    """
    n = h_out.shape[0]
    n_stage, n_term = n * NZ * NZ, NX * NX
    for i in range(perm.shape[0]):
        v = perm[i]
        if v < n_stage:
            k, r = v // (NZ * NZ), v % (NZ * NZ)
            data[i] = h_out[k, r // NZ, r % NZ]
        elif v < n_stage + n_term:
            r = v - n_stage
            data[i] = ht_out[r // NX, r % NX]
        else:
            data[i] = slack_diag[v - n_stage - n_term]
        if not np.isfinite(data[i]):
            return False
    for k in range(n):
        for i in range(NZ):
            diag[NZ * k + i] = h_out[k, i, i]
    for i in range(NX):
        diag[NZ * n + i] = ht_out[i, i]
    for i in range(slack_diag.shape[0]):
        diag[NZ * n + NX + i] = slack_diag[i]
    return True


@njit(cache=True)
def _pivot_lift(a, b, c, floor):
    """The symmetric 2 x 2 ``E`` lifting each eigenvalue l of [[a, b], [b, c]] below floor.

    l goes to max(floor, |l|): a pivot lifted to a tiny floor would make the
    next stages' P (and the gains) explode.
    """
    mean = 0.5 * (a + c)
    half = 0.5 * (a - c)
    rad = np.sqrt(half * half + b * b)
    lo, hi = mean - rad, mean + rad
    e00 = e01 = e11 = 0.0
    if lo < floor:
        # unit eigenvector of lo: (b, lo - a), or an axis when b == 0
        if abs(b) > 1e-300:
            v0, v1 = b, lo - a
            nv = np.sqrt(v0 * v0 + v1 * v1)
            v0, v1 = v0 / nv, v1 / nv
        elif a <= c:
            v0, v1 = 1.0, 0.0
        else:
            v0, v1 = 0.0, 1.0
        d = max(floor, -lo) - lo
        e00 += d * v0 * v0
        e01 += d * v0 * v1
        e11 += d * v1 * v1
        if hi < floor:  # both low: the other eigenvector is orthogonal
            d = max(floor, -hi) - hi
            e00 += d * v1 * v1
            e01 -= d * v0 * v1
            e11 += d * v0 * v0
    return e00, e01, e11


@njit(cache=True)
def _pivot_low(z, floor):
    """True when the pivot z_uu has an eigenvalue below floor."""
    a, b, c = z[NX, NX], z[NX, NX + 1], z[NX + 1, NX + 1]
    half = 0.5 * (a - c)
    return 0.5 * (a + c) - np.sqrt(half * half + b * b) < floor


@njit(cache=True)
def _project_psd(p):
    """``p`` (symmetric, in place) with its negative eigenvalues set to 0."""
    vals, vecs = np.linalg.eigh(p)
    if vals[0] >= 0.0:
        return
    for i in range(NX):
        for j in range(NX):
            acc = 0.0
            for q in range(NX):
                if vals[q] < 0.0:
                    acc -= vals[q] * vecs[i, q] * vecs[j, q]
            p[i, j] += acc


@njit(cache=True)
def _stage_z(h, p, ad, bd, z, m, pm):
    """``z = h + Mᵀ p M`` with ``M = [ad bd]`` (scratch ``m``, ``pm``)."""
    for i in range(NX):
        for j in range(NX):
            m[i, j] = ad[i, j]
        for j in range(NU):
            m[i, NX + j] = bd[i, j]
    for i in range(NX):
        for j in range(NZ):
            acc = 0.0
            for q in range(NX):
                acc += p[i, q] * m[q, j]
            pm[i, j] = acc
    for i in range(NZ):
        for j in range(i, NZ):
            acc = h[i, j]
            for q in range(NX):
                acc += m[q, i] * pm[q, j]
            z[i, j] = acc
            z[j, i] = acc


@njit(cache=True)
def _schur(z, p_out, k_gain):
    """``p_out = z_xx - z_xu z_uu⁻¹ z_ux`` and ``k_gain = z_uu⁻¹ z_ux``; False if z_uu is not PD."""
    a, b, c = z[NX, NX], z[NX, NX + 1], z[NX + 1, NX + 1]
    det = a * c - b * b
    if not (a > 0.0 and det > 1e-14 * (a * c + 1e-300)):
        return False
    i00, i01, i11 = c / det, -b / det, a / det
    for j in range(NX):
        k_gain[0, j] = i00 * z[NX, j] + i01 * z[NX + 1, j]
        k_gain[1, j] = i01 * z[NX, j] + i11 * z[NX + 1, j]
    for i in range(NX):
        for j in range(i, NX):
            v = z[i, j] - z[NX, i] * k_gain[0, j] - z[NX + 1, i] * k_gain[1, j]
            p_out[i, j] = v
            p_out[j, i] = v
    return True


@njit(cache=True)
def riccati_convexify(
    hs, ht, ad, bd, b, shift, floor, active, project, lift, h_out, ht_out, p_out, g_out
):
    """The lifted, convexified QP from the exact stage blocks in one backward sweep.

    ``hs`` (N, 8, 8) stage blocks of (x_k, u_k), ``ht`` (6, 6) the terminal block,
    ``shift`` (N+1, 6) W_k's diagonal, ``b`` (N+1, 6) the QP's equality right-hand
    sides, ``active`` (N, 2) the thrusts expected at a bound: their curvature is
    raised well above the pivot's (no effect on the QP's solution while they stay
    there), so the recursion is the one of the free thrusts, where the reduced
    Hessian matters.  ``project``: also project P'_{k+1} to PSD where a pivot is
    low (bounded, but a larger change than a lift).  Writes the lifts ``lift``
    (N, 2, 2) (added to the stages' control blocks: the regularized Hessian
    is ``hs + lift``), ``h_out`` (N, 8, 8), ``ht_out`` (6, 6) the equivalent
    QP's blocks, ``p_out``
    (N+1, 6, 6) the P'_k and ``g_out`` (N+1, 8) the gradient's change on
    (x_k, u_k), x_N in row N.  Returns how many stages were lifted, -1 when a
    pivot cannot be inverted even so (non-finite data).
    """
    n = hs.shape[0]
    z = np.empty((NZ, NZ))
    m = np.empty((NX, NZ))
    pm = np.empty((NX, NZ))
    kg = np.empty((NU, NX))
    schur = np.empty((NX, NX))
    for i in range(NX):
        for j in range(NX):
            ht_out[i, j] = 0.0
            p_out[n, i, j] = ht[i, j]
        ht_out[i, i] = shift[n, i]
        p_out[n, i, i] -= shift[n, i]
    g_out[n, :] = 0.0
    lifted = 0
    for k in range(n - 1, -1, -1):
        p_next = p_out[k + 1]
        _stage_z(hs[k], p_next, ad[k], bd[k], z, m, pm)
        pin0 = pin1 = 0.0
        if active[k, 0] or active[k, 1]:
            scale = 1.0 + abs(z[NX, NX]) + abs(z[NX + 1, NX + 1]) + 2.0 * abs(z[NX, NX + 1])
            pin0 = ACTIVE_PIN * scale if active[k, 0] else 0.0
            pin1 = ACTIVE_PIN * scale if active[k, 1] else 0.0
            z[NX, NX] += pin0
            z[NX + 1, NX + 1] += pin1
        if project and _pivot_low(z, floor):
            # Not positive definite here: the cost-to-go's negative curvature is what
            # lowers the pivot; projecting P'_{k+1} to PSD (adding F to x_{k+1}'s block)
            # keeps the modification bounded, where lifting the pivot alone lets P' explode.
            _project_psd(p_next)
            _stage_z(hs[k], p_next, ad[k], bd[k], z, m, pm)
            z[NX, NX] += pin0
            z[NX + 1, NX + 1] += pin1
            lifted += 1
        e00, e01, e11 = _pivot_lift(z[NX, NX], z[NX, NX + 1], z[NX + 1, NX + 1], floor)
        lift[k, 0, 0], lift[k, 0, 1], lift[k, 1, 0], lift[k, 1, 1] = (
            e00 + pin0,
            e01,
            e01,
            e11 + pin1,
        )
        if e00 != 0.0 or e01 != 0.0 or e11 != 0.0:
            lifted += 1
            z[NX, NX] += e00
            z[NX, NX + 1] += e01
            z[NX + 1, NX] += e01
            z[NX + 1, NX + 1] += e11
        if not _schur(z, schur, kg):
            return -1
        for i in range(NZ):
            for j in range(NZ):
                h_out[k, i, j] = z[i, j]
        for i in range(NX):
            for j in range(NX):
                h_out[k, i, j] = z[i, j] - schur[i, j]
                p_out[k, i, j] = schur[i, j]
            h_out[k, i, i] += shift[k, i]
            p_out[k, i, i] -= shift[k, i]
        # Mᵀ P'_{k+1} b_{k+1}: pm holds P'_{k+1} M
        for j in range(NZ):
            acc = 0.0
            for q in range(NX):
                acc += pm[q, j] * b[k + 1, q]
            g_out[k, j] = acc
    # -½ (x_0 - b_0)ᵀ P'_0 (x_0 - b_0): its linear term P'_0 b_0 on x_0
    for i in range(NX):
        acc = 0.0
        for q in range(NX):
            acc += p_out[0, i, q] * b[0, q]
        g_out[0, i] += acc
    return lifted


def warm_up() -> None:
    """Compile the sweeps (numba) on a tiny problem, so no tick pays for it."""
    n = 2
    hs = np.tile(np.eye(NZ), (n, 1, 1))
    ad = np.tile(np.eye(NX), (n, 1, 1))
    bd = np.zeros((n, NX, NU))
    ht = np.eye(NX)
    z, lam = np.zeros(NZ * n + NX), np.zeros(NX * (n + 1))
    stage_cost = np.ones((n, NZ))
    stage_cost.flags.writeable = False  # a view of the problem's read-only cost diagonal
    stage_hessian_blocks(z, lam, stage_cost, np.ones(NX), 0.1, 0.0, hs, ht)
    perm = np.arange(n * NZ * NZ + NX * NX + 1)
    block_values(hs, ht, np.ones(1), perm, np.empty(perm.size), np.empty(z.size + 1))
    riccati_convexify(
        hs,
        np.eye(NX),
        ad,
        bd,
        np.zeros((n + 1, NX)),
        np.ones((n + 1, NX)),
        1e-3,
        np.zeros((n, NU), dtype=np.bool_),
        True,
        np.zeros((n, NU, NU)),
        np.zeros((n, NZ, NZ)),
        np.zeros((NX, NX)),
        np.zeros((n + 1, NX, NX)),
        np.zeros((n + 1, NZ)),
    )
    hb = np.tile(np.eye(NZ), (n + 1, 1, 1))
    free = np.ones((n + 1, NZ), dtype=np.bool_)
    free[n, NX:] = False
    block_kkt_solve(
        hb,
        np.zeros((n + 1, NZ)),
        free,
        np.zeros((n + 1, NZ)),
        np.ones((n + 1, NZ)),
        np.ones((n + 1, NZ)),
        ad,
        bd,
        np.zeros((n + 1, NX)),
        np.zeros((n + 1, NZ)),
        np.zeros((n + 1, NX)),
        np.zeros((n + 1, NZ)),
        new_stage_cache(n + 1),
    )


@njit(cache=True)
def _chol(a, n):
    """In-place lower Cholesky of the leading n x n of ``a``; False if not PD."""
    for j in range(n):
        s = a[j, j]
        for q in range(j):
            s -= a[j, q] * a[j, q]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        a[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for q in range(j):
                s -= a[i, q] * a[j, q]
            a[i, j] = s / d
        for i in range(j):
            a[i, j] = 0.0
    return True


@njit(cache=True)
def _apply_a(v, ad, bd, out):
    """``out = A v`` (rows c0 = x0, c(k+1) = x(k+1) - A_k x(k) - B_k u(k)); v (N+1, 8)."""
    nb = v.shape[0]
    for i in range(NX):
        out[0, i] = v[0, i]
    for j in range(1, nb):
        for i in range(NX):
            s = v[j, i]
            for q in range(NX):
                s -= ad[j - 1, i, q] * v[j - 1, q]
            for q in range(NU):
                s -= bd[j - 1, i, q] * v[j - 1, NX + q]
            out[j, i] = s


@njit(cache=True)
def _apply_at(lam, ad, bd, out):
    """``out = Aᵀ λ`` as (N+1, 8) blocks (the last block's controls stay 0)."""
    nb = lam.shape[0]
    for j in range(nb):
        for i in range(NZ):
            out[j, i] = 0.0
        for i in range(NX):
            out[j, i] = lam[j, i]
        if j < nb - 1:
            for i in range(NX):
                s = 0.0
                for q in range(NX):
                    s += ad[j, q, i] * lam[j + 1, q]
                out[j, i] -= s
            for i in range(NU):
                s = 0.0
                for q in range(NX):
                    s += bd[j, q, i] * lam[j + 1, q]
                out[j, NX + i] = -s


@njit(cache=True)
def _s_solve(lf, lo, r):
    """``r`` <- S⁻¹ r with S = L Lᵀ block bidiagonal (diagonal ``lf``, below it ``lo``)."""
    nb = lf.shape[0]
    for j in range(nb):
        if j > 0:
            for i in range(NX):
                s = 0.0
                for q in range(NX):
                    s += lo[j - 1, i, q] * r[j - 1, q]
                r[j, i] -= s
        for i in range(NX):
            s = r[j, i]
            for q in range(i):
                s -= lf[j, i, q] * r[j, q]
            r[j, i] = s / lf[j, i, i]
    for j in range(nb - 1, -1, -1):
        if j < nb - 1:
            for i in range(NX):
                s = 0.0
                for q in range(NX):
                    s += lo[j, q, i] * r[j + 1, q]
                r[j, i] -= s
        for i in range(NX - 1, -1, -1):
            s = r[j, i]
            for q in range(i + 1, NX):
                s -= lf[j, q, i] * r[j, q]
            r[j, i] = s / lf[j, i, i]


@njit(cache=True)
def new_stage_cache(nb):
    """The per-stage factors :func:`block_kkt_solve` keeps between calls on one QP:
    ``(d, md, mdm, free, extra, valid)``; all stages invalid."""
    return (
        np.zeros((nb, NZ, NZ)),
        np.zeros((nb, NX, NZ)),
        np.zeros((nb, NX, NX)),
        np.zeros((nb, NZ), dtype=np.bool_),
        np.zeros((nb, NZ)),
        np.zeros(nb, dtype=np.bool_),
    )


@njit(cache=True)
def _stage_inverse(hb0, extra, free, ad, bd, j, d, md, mdm):
    """D_j (the inverse of stage j's free block, zero elsewhere), M_j D_j and the lower
    triangle of M_j D_j M_jᵀ (M_j = [A_j B_j]; the last stage has no M); False if not PD."""
    hl = np.empty((NZ, NZ))
    col = np.empty(NZ)
    idx = np.empty(NZ, dtype=np.int64)
    nf = 0
    for i in range(NZ):
        if free[j, i]:
            idx[nf] = i
            nf += 1
    for a in range(nf):
        for c in range(nf):
            hl[a, c] = hb0[j, idx[a], idx[c]]
        hl[a, a] += extra[j, idx[a]]
    if not _chol(hl, nf):
        return False
    for a in range(NZ):
        for c in range(NZ):
            d[j, a, c] = 0.0
    for c in range(nf):
        # column c of (L Lᵀ)⁻¹: L y = e_c is zero above row c
        for a in range(nf):
            col[a] = 0.0
        col[c] = 1.0 / hl[c, c]
        for a in range(c + 1, nf):
            s = 0.0
            for q in range(c, a):
                s -= hl[a, q] * col[q]
            col[a] = s / hl[a, a]
        for a in range(nf - 1, -1, -1):
            s = col[a]
            for q in range(a + 1, nf):
                s -= hl[q, a] * col[q]
            col[a] = s / hl[a, a]
        for a in range(nf):
            d[j, idx[a], idx[c]] = col[a]
    if j < ad.shape[0]:
        for a in range(NX):
            for c in range(NZ):
                s = 0.0
                for q in range(NX):
                    s += ad[j, a, q] * d[j, q, c]
                for q in range(NU):
                    s += bd[j, a, q] * d[j, NX + q, c]
                md[j, a, c] = s
        for a in range(NX):
            for c in range(a + 1):
                s = 0.0
                for q in range(NX):
                    s += md[j, a, q] * ad[j, c, q]
                for q in range(NU):
                    s += md[j, a, NX + q] * bd[j, c, q]
                mdm[j, a, c] = s
    return True


@njit(cache=True)
def block_kkt_solve(hb0, extra, free, fixed, g, g_qp, ad, bd, b, step, lam, resid, cache):
    """The equality-constrained QP with full (x_k, u_k) blocks, by the range-space method.

    ``hb0`` (N+1, 8, 8) the QP's blocks (the last one's controls are dummies,
    not free) and ``extra`` (N+1, 8) curvature added on their diagonal,
    ``free`` (N+1, 8) bool, ``fixed`` (N+1, 8) the fixed variables'
    values, ``g`` (N+1, 8), ``b`` (N+1, 6).  Solves ``H_ff d_f = -(g + H d_F +
    Aᵀλ)_f``, ``A d = b`` through ``S = A D Aᵀ`` (D the inverse of each block's
    free part: block tridiagonal S, block Cholesky), plus one step of iterative
    refinement.  Writes ``step`` (N+1, 8), ``lam`` (N+1, 6) and ``resid``
    ``hb0 step + g_qp + Aᵀλ`` (the QP's own stationarity, before the bounds'
    and inequalities' multipliers); False when a block or S is not positive
    definite.  ``cache`` (:func:`new_stage_cache`, for this QP's ``hb0``):
    a stage whose free set and extra curvature are those of its last call
    keeps its D_j (an active-set correction changes a few stages).
    """
    nb = hb0.shape[0]
    d, md, mdm, c_free, c_extra, c_valid = cache
    for j in range(nb):
        same = c_valid[j]
        for i in range(NZ):
            if c_free[j, i] != free[j, i] or c_extra[j, i] != extra[j, i]:
                same = False
        if same:
            continue
        c_valid[j] = False
        if not _stage_inverse(hb0, extra, free, ad, bd, j, d, md, mdm):
            return False
        for i in range(NZ):
            c_free[j, i] = free[j, i]
            c_extra[j, i] = extra[j, i]
        c_valid[j] = True
    # S's blocks, factored as they come: L_jj L_jjᵀ = S_jj - L_j,j-1 L_j,j-1ᵀ, with
    # S_jj = D_j[:6, :6] + M_(j-1) D_(j-1) M_(j-1)ᵀ and S_j+1,j = -M_j D_j[:, :6]
    lf = np.zeros((nb, NX, NX))
    lo = np.zeros((nb, NX, NX))  # lo[j] = L_{j+1, j}
    for j in range(nb):
        for a in range(NX):
            for c in range(NX):
                lf[j, a, c] = d[j, a, c]
        if j > 0:  # the lower triangle only: _chol reads no other
            for a in range(NX):
                for c in range(a + 1):
                    s = mdm[j - 1, a, c]
                    for q in range(NX):
                        s -= lo[j - 1, a, q] * lo[j - 1, c, q]
                    lf[j, a, c] += s
        if not _chol(lf[j], NX):
            return False
        if j < nb - 1:
            for a in range(NX):  # row a of lo[j] solves L_jj x = row, forward
                for c in range(NX):
                    s = -md[j, a, c]
                    for q in range(c):
                        s -= lo[j, a, q] * lf[j, c, q]
                    lo[j, a, c] = s / lf[j, c, c]
    g_eff = np.empty((nb, NZ))
    for j in range(nb):
        for a in range(NZ):
            s = g[j, a]
            for c in range(NZ):
                if not free[j, c]:
                    s += hb0[j, a, c] * fixed[j, c]
            if not free[j, a]:
                s += extra[j, a] * fixed[j, a]
            g_eff[j, a] = s
    v = np.empty((nb, NZ))
    r = np.empty((nb, NX))
    at = np.empty((nb, NZ))
    rd = np.empty((nb, NZ))
    rd_p = np.empty((nb, NX))
    for sweep in range(2):
        # sweep 0: the solve; sweep 1: refinement on the residuals
        for j in range(nb):
            for a in range(NZ):
                s = 0.0
                for c in range(NZ):
                    s += d[j, a, c] * (g_eff[j, c] if sweep == 0 else rd[j, c])
                v[j, a] = (fixed[j, a] if (sweep == 0 and not free[j, a]) else 0.0) - s
        _apply_a(v, ad, bd, r)
        for j in range(nb):
            for a in range(NX):
                if sweep == 0:
                    r[j, a] -= b[j, a]
                else:
                    r[j, a] += rd_p[j, a]
        _s_solve(lf, lo, r)
        _apply_at(r, ad, bd, at)
        for j in range(nb):
            for a in range(NZ):
                if free[j, a]:
                    s = 0.0
                    for c in range(NZ):
                        s += d[j, a, c] * ((g_eff[j, c] if sweep == 0 else rd[j, c]) + at[j, c])
                    if sweep == 0:
                        step[j, a] = -s
                    else:
                        step[j, a] -= s
                elif sweep == 0:
                    step[j, a] = fixed[j, a]
            for a in range(NX):
                if sweep == 0:
                    lam[j, a] = r[j, a]
                else:
                    lam[j, a] += r[j, a]
        if sweep == 0:
            _apply_at(lam, ad, bd, at)
            for j in range(nb):
                for a in range(NZ):
                    if free[j, a]:
                        s = g[j, a] + at[j, a] + extra[j, a] * step[j, a]
                        for c in range(NZ):
                            s += hb0[j, a, c] * step[j, c]
                        rd[j, a] = s
                    else:
                        rd[j, a] = 0.0
            _apply_a(step, ad, bd, rd_p)
            for j in range(nb):
                for a in range(NX):
                    rd_p[j, a] -= b[j, a]
    _apply_at(lam, ad, bd, at)
    for j in range(nb):
        for a in range(NZ):
            s = g_qp[j, a] + at[j, a]
            for c in range(NZ):
                s += hb0[j, a, c] * step[j, c]
            resid[j, a] = s
    return True
