"""The horizon's Euler dynamics, compiled: residuals, Jacobians and ``∇cᵀ λ``.

The same functions as :mod:`quad2d_sim.model` (the reference, which the tests
compare these with), written as loops over the stages of one decision vector
``z = [x0, u0, x1, u1, ..., x(N-1), u(N-1), xN, slacks]`` so that an SQP
iteration evaluates them without numpy's per-call overhead on (N, 6) arrays
(docs/exact_hessian.md, "Compiled kernels").

Model constants are passed as one array ``consts = [dt, mass, gravity,
arm_length / inertia]`` (:func:`model_constants`).
"""

from __future__ import annotations

import math

import numpy as np

from quad2d_mpc.newton import njit
from quad2d_sim.model import CONTROL_DIM, OMEGA, PX, PY, STATE_DIM, THETA, VX, VY, QuadrotorParams

NX, NU = STATE_DIM, CONTROL_DIM
NZ = NX + NU


def model_constants(params: QuadrotorParams) -> np.ndarray:
    """``[dt, mass, gravity, arm_length / inertia]``, the kernels' model argument."""
    return np.array([params.dt, params.mass, params.gravity, params.arm_length / params.inertia])


@njit(cache=True)
def same_values(a, b):
    """Whether the 1-D arrays ``a`` and ``b`` hold the same values (``np.array_equal``
    without its per-call overhead, for the caches keyed by a point)."""
    if a.shape[0] != b.shape[0]:
        return False
    for i in range(a.shape[0]):
        if a[i] != b[i]:
            return False
    return True


@njit(cache=True)
def euler_residuals(z, x_init, n_steps, consts, out):
    """``c(z)`` into ``out`` (N+1, 6): ``x0 - x_init``, then ``x(k+1) - x(k) - dt f(x(k), u(k))``.

    ``consts`` from :func:`model_constants`.
    """
    dt, mass, gravity, arm_inertia = consts[0], consts[1], consts[2], consts[3]
    for j in range(NX):
        out[0, j] = z[j] - x_init[j]
    for k in range(n_steps):
        o = NZ * k
        n = o + NZ
        u1, u2 = z[o + NX], z[o + NX + 1]
        total = u1 + u2
        theta = z[o + THETA]
        out[k + 1, PX] = z[n + PX] - (z[o + PX] + dt * z[o + VX])
        out[k + 1, VX] = z[n + VX] - (z[o + VX] + dt * (-total * math.sin(theta) / mass))
        out[k + 1, PY] = z[n + PY] - (z[o + PY] + dt * z[o + VY])
        out[k + 1, VY] = z[n + VY] - (z[o + VY] + dt * (total * math.cos(theta) / mass - gravity))
        out[k + 1, THETA] = z[n + THETA] - (z[o + THETA] + dt * z[o + OMEGA])
        out[k + 1, OMEGA] = z[n + OMEGA] - (z[o + OMEGA] + dt * (arm_inertia * (u1 - u2)))


@njit(cache=True)
def euler_step_into(z, state_start, control_start, consts, out):
    """``out = x + dt f(x, u)`` for x at ``z[state_start:+6]`` and u at ``z[control_start:+2]``."""
    dt, mass, gravity, arm_inertia = consts[0], consts[1], consts[2], consts[3]
    x, u1, u2 = z[state_start : state_start + NX], z[control_start], z[control_start + 1]
    total = u1 + u2
    out[PX] = x[PX] + dt * x[VX]
    out[VX] = x[VX] + dt * (-total * math.sin(x[THETA]) / mass)
    out[PY] = x[PY] + dt * x[VY]
    out[VY] = x[VY] + dt * (total * math.cos(x[THETA]) / mass - gravity)
    out[THETA] = x[THETA] + dt * x[OMEGA]
    out[OMEGA] = x[OMEGA] + dt * (arm_inertia * (u1 - u2))


@njit(cache=True)
def euler_jacobians(z, n_steps, consts, ad, bd):
    """The Euler step's Jacobians ``I + dt df/dx`` (N, 6, 6) and ``dt df/du`` (N, 6, 2)."""
    dt, mass, arm_inertia = consts[0], consts[1], consts[3]
    ad[:] = 0.0
    bd[:] = 0.0
    for k in range(n_steps):
        o = NZ * k
        total = z[o + NX] + z[o + NX + 1]
        s, c = math.sin(z[o + THETA]), math.cos(z[o + THETA])
        for j in range(NX):
            ad[k, j, j] = 1.0
        ad[k, PX, VX] = dt
        ad[k, VX, THETA] = dt * (-total * c / mass)
        ad[k, PY, VY] = dt
        ad[k, VY, THETA] = dt * (-total * s / mass)
        ad[k, THETA, OMEGA] = dt
        bd[k, VX, 0] = bd[k, VX, 1] = dt * (-s / mass)
        bd[k, VY, 0] = bd[k, VY, 1] = dt * (c / mass)
        bd[k, OMEGA, 0] = dt * arm_inertia
        bd[k, OMEGA, 1] = dt * -arm_inertia


@njit(cache=True)
def jacobian_csc_values(ad, bd, a_rows, a_cols, a_position, b_rows, b_cols, b_position, data):
    """``-A_k`` and ``-B_k``'s structural entries into ∇c's CSC ``data``.

    Entry m of stage k (row ``a_rows[m]``, column ``a_cols[m]``) goes to
    ``data[a_position[k, m]]``, likewise for B; the identity entries are not
    written.
    """
    for k in range(ad.shape[0]):
        for m in range(a_rows.shape[0]):
            data[a_position[k, m]] = -ad[k, a_rows[m], a_cols[m]]
        for m in range(b_rows.shape[0]):
            data[b_position[k, m]] = -bd[k, b_rows[m], b_cols[m]]


@njit(cache=True)
def add_jacobian_transpose_product(ad, bd, lam, out):
    """``out[:8N+6] += ∇cᵀ λ`` for ``λ`` (6 (N+1),), from the stage Jacobians.

    Column x_k gets ``λ_k - A_kᵀ λ_(k+1)`` (``λ_k`` from ``c_k``'s ``+I``),
    column u_k ``-B_kᵀ λ_(k+1)``, column x_N ``λ_N``.
    """
    n_steps = ad.shape[0]
    for k in range(n_steps):
        o = NZ * k
        nxt = NX * (k + 1)
        for j in range(NX):
            s = lam[NX * k + j]
            for i in range(NX):
                s -= ad[k, i, j] * lam[nxt + i]
            out[o + j] += s
        for j in range(NU):
            s = 0.0
            for i in range(NX):
                s -= bd[k, i, j] * lam[nxt + i]
            out[o + NX + j] += s
    for j in range(NX):
        out[NZ * n_steps + j] += lam[NX * n_steps + j]


@njit(cache=True)
def jacobian_product(d, ad, bd, out):
    """``out = ∇c d`` (6 (N+1),) from the stage Jacobians, for ``d`` in z's layout.

    Row block 0 is ``d_x0``, row block k+1 ``d_x(k+1) - A_k d_xk - B_k d_uk``.
    """
    n_steps = ad.shape[0]
    for i in range(NX):
        out[i] = d[i]
    for k in range(n_steps):
        o = NZ * k
        for i in range(NX):
            s = d[o + NZ + i]
            for q in range(NX):
                s -= ad[k, i, q] * d[o + q]
            for q in range(NU):
                s -= bd[k, i, q] * d[o + NX + q]
            out[NX * (k + 1) + i] = s


@njit(cache=True)
def bound_and_row_violation(z, c, lb, ub, py_cols, slack_cols, py_min):
    """``||c||_1 + Σ max(0, lb - z) + Σ max(0, z - ub) + Σ max(0, py_min - py - s)``.

    A NaN anywhere gives NaN (``not d <= 0`` keeps it), as numpy's sums do.
    """
    v = 0.0
    for i in range(c.shape[0]):
        for j in range(c.shape[1]):
            v += abs(c[i, j])
    for i in range(z.shape[0]):
        d = lb[i] - z[i]
        if not d <= 0.0:
            v += d
        d = z[i] - ub[i]
        if not d <= 0.0:
            v += d
    for j in range(py_cols.shape[0]):
        d = py_min - (z[py_cols[j]] + z[slack_cols[j]])
        if not d <= 0.0:
            v += d
    return v


def warm_up() -> None:
    """Compile the kernels (numba) on a two-step horizon."""
    n = 2
    z = np.zeros(NZ * n + NX + 1)
    consts = model_constants(QuadrotorParams())
    c = np.empty((n + 1, NX))
    euler_residuals(z, np.zeros(NX), n, consts, c)
    euler_step_into(z, NZ * n, NZ * (n - 1) + NX, consts, np.empty(NX))
    ad, bd = np.empty((n, NX, NX)), np.empty((n, NX, NU))
    euler_jacobians(z, n, consts, ad, bd)
    rows = np.zeros(1, dtype=np.int64)
    position = np.zeros((n, 1), dtype=np.int64)
    jacobian_csc_values(ad, bd, rows, rows, position, rows, rows, position, np.zeros(1))
    add_jacobian_transpose_product(ad, bd, np.zeros(NX * (n + 1)), np.zeros(z.size))
    jacobian_product(z, ad, bd, np.empty(NX * (n + 1)))
    cols = np.array([NZ * n + PY], dtype=np.int64)
    c.flags.writeable = False  # as TrajectoryProblem.constraints returns it
    same_values(z, z.copy())
    bound_and_row_violation(z, c, z - 1.0, z + 1.0, cols, cols + 1, 0.0)
