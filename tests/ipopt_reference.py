"""An independent NLP solve of the same problem with CasADi + Ipopt (optional dependency).

Written from the NLP's definition (SPEC §2), not from quad2d's QP assembly:
only the problem's data (weights, reference, bounds, x_init) is read.
"""

import casadi as ca
import numpy as np

from quad2d_mpc.ocp import AltitudeMode


def solve_with_ipopt(problem, z0, tol=1e-10):
    """Return (cost, z) of Ipopt's local optimum from ``z0`` (hard or no altitude bound)."""
    p, N = problem.params, problem.horizon
    assert problem.altitude.mode is not AltitudeMode.SOFT
    w = problem.weights
    Q, R, QN = ca.diag(w.state), ca.diag(w.control), ca.diag(w.terminal)
    y = ca.SX.sym("y", problem.n_y)
    X = [y[8 * k : 8 * k + 6] for k in range(N + 1)]
    U = [y[8 * k + 6 : 8 * k + 8] for k in range(N)]
    xr = problem.x_ref
    cost = 0
    g = [X[0] - problem.x_init]
    for k in range(N):
        e = X[k] - xr[k]
        cost += 0.5 * ca.dot(e, ca.mtimes(Q, e)) + 0.5 * ca.dot(U[k], ca.mtimes(R, U[k]))
        x, u = X[k], U[k]
        thrust = u[0] + u[1]
        f = ca.vertcat(
            x[1],
            -thrust * ca.sin(x[4]) / p.mass,
            x[3],
            thrust * ca.cos(x[4]) / p.mass - p.gravity,
            x[5],
            p.arm_length * (u[0] - u[1]) / p.inertia,
        )
        g.append(X[k + 1] - x - p.dt * f)
    e = X[N] - xr[N]
    cost += 0.5 * ca.dot(e, ca.mtimes(QN, e))
    lbx = np.full(problem.n_y, -np.inf)
    ubx = np.full(problem.n_y, np.inf)
    for k in range(N):
        lbx[8 * k + 6 : 8 * k + 8] = p.thrust_min
        ubx[8 * k + 6 : 8 * k + 8] = p.thrust_max
    if problem.altitude.mode is AltitudeMode.HARD:
        for k in range(N + 1):
            lbx[8 * k + 2] = problem.altitude.py_min
    solver = ca.nlpsol(
        "s",
        "ipopt",
        {"x": y, "f": cost, "g": ca.vertcat(*g)},
        {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": tol, "ipopt.sb": "yes"},
    )
    res = solver(x0=z0[: problem.n_y], lbx=lbx, ubx=ubx, lbg=0, ubg=0)
    if not solver.stats()["success"]:
        raise RuntimeError(f"Ipopt failed: {solver.stats()['return_status']}")
    return float(res["f"]), np.asarray(res["x"]).ravel()
