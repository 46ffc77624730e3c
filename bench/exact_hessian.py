"""SQP iterations per tick with each Hessian, the exact one condensed (an experiment).

The MPC's default is the exact Lagrangian Hessian, made convex on the stage structure by
a Riccati sweep and solved by the active set's block path (docs/exact_hessian.md).  This
script is the experiment that preceded it: beside Gauss-Newton (design §2) and
``theta-curvature`` (the dynamics' curvature on the attitude diagonal), it condenses each
QP with the exact Hessian's curvature (the states eliminated through the dynamics),
makes the dense reduced Hessian positive definite by clipping its eigenvalues at
``--clip``, and hands it to PIQP's dense solver.  It shows how far the iteration counts
fall with the missing curvature when the reduced Hessian is convexified as a whole, not
how fast a tick is (the condensing and eigen-decompositions are dense and slow).

    python -m bench.exact_hessian [--steps 300] [--seed 3] [--clip 1e-3]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from bench.common import fmt, header_lines, output_dir, table, write_outputs
from quad2d_mpc.closed_loop import run_closed_loop, tracking_rmse
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.qp import QPBackend, QPResult
from quad2d_mpc.qp_data import Multipliers, QPData
from quad2d_sim.model import CONTROL_DIM, PY, STATE_DIM, THETA, VX, VY, QuadrotorParams
from quad2d_sim.simulation import disturbance_schedule


def exact_curvature(qp: QPData) -> tuple[np.ndarray, np.ndarray]:
    """``∂²(λᵀc)/∂θ_k²`` (N,) and ``∂²(λᵀc)/∂θ_k∂u_k`` (N,), the same for both rotors."""
    p = qp.layout
    x, u = p.split(qp.point)
    lam = qp.curvature_multipliers.eq.reshape(-1, STATE_DIM)[1:]  # of c(k+1)
    theta, total = x[:-1, THETA], u.sum(axis=1)
    s, c = np.sin(theta), np.cos(theta)
    dt_m = p.params.dt / p.params.mass
    theta_theta = -dt_m * total * (lam[:, VX] * s - lam[:, VY] * c)
    theta_thrust = dt_m * (lam[:, VX] * c + lam[:, VY] * s)
    return theta_theta, theta_thrust


class CondensedExactBackend(QPBackend):
    """Condensed QPs with the exact Lagrangian Hessian, eigenvalues clipped, PIQP dense.

    Takes the QPs of an SQP run with ``hessian="theta-curvature"`` (so that
    each QP carries its point and multiplier estimate) and builds its own
    Hessian from the cost's and the exact curvature.
    """

    solver = "condensed-exact"

    def __init__(self, clip: float):
        self.clip = clip
        self.qps = 0
        self.clipped = 0

    def reset(self) -> None:
        pass

    def solve(self, qp: QPData, warm_step=None, warm_multipliers=None, time_limit=None):
        import piqp

        start = time.perf_counter()
        p = qp.layout
        n_steps, n_u = p.horizon, CONTROL_DIM * p.horizon
        ad, bd = qp.stage_jacobians
        h_x = p.hessian_diag[p.state_index].copy()  # (N+1, 6), the cost's
        theta_theta, theta_thrust = np.zeros(n_steps), np.zeros(n_steps)
        if qp.curvature_multipliers is not None:
            theta_theta, theta_thrust = exact_curvature(qp)
        h_x[:-1, THETA] += theta_theta
        # dx = Γ du + w: the states as functions of the control steps
        c = -qp.b.reshape(n_steps + 1, STATE_DIM)
        w = np.zeros((n_steps + 1, STATE_DIM))
        w[0] = -c[0]
        gamma = np.zeros((n_steps + 1, STATE_DIM, n_u))
        for k in range(n_steps):
            w[k + 1] = ad[k] @ w[k] - c[k + 1]
            gamma[k + 1] = ad[k] @ gamma[k]
            gamma[k + 1][:, CONTROL_DIM * k : CONTROL_DIM * (k + 1)] += bd[k]
        g_flat = gamma.reshape(-1, n_u)
        cross = np.zeros((n_steps, n_u))  # rows θ_k, columns u_k
        rows = np.arange(n_steps)
        cross[rows, 2 * rows] = cross[rows, 2 * rows + 1] = theta_thrust
        g_theta = gamma[:-1, THETA, :]
        h_u = p.hessian_diag[p.control_index].ravel()
        hessian = (
            g_flat.T @ (h_x.reshape(-1, 1) * g_flat)
            + g_theta.T @ cross
            + cross.T @ g_theta
            + np.diag(h_u)
        )
        hessian = 0.5 * (hessian + hessian.T)
        try:
            np.linalg.cholesky(hessian)
        except np.linalg.LinAlgError:
            values, vectors = np.linalg.eigh(hessian)
            hessian = (vectors * np.maximum(values, self.clip)) @ vectors.T
            self.clipped += 1
        g_x = qp.g[p.state_index]
        grad_u = (
            g_flat.T @ (h_x * w + g_x).ravel()
            + cross.T @ w[:-1, THETA]
            + qp.g[p.control_index].ravel()
        )
        slack = p.slack_index
        n_s = slack.size
        big_p = np.zeros((n_u + n_s, n_u + n_s))
        big_p[:n_u, :n_u] = hessian
        big_p[n_u:, n_u:] = np.diag(p.hessian_diag[slack])
        lower = np.r_[qp.lb[p.control_index].ravel(), qp.lb[slack]]
        upper = np.r_[qp.ub[p.control_index].ravel(), qp.ub[slack]]
        # py_k + s_k >= py_min after the step, in du and ds
        g_rows = np.hstack([-gamma[p.altitude_steps, PY, :], -np.eye(n_s)])
        h_rows = qp.h + w[p.altitude_steps, PY]
        solver = piqp.DenseSolver()
        solver.settings.verbose = False
        solver.settings.eps_abs, solver.settings.eps_rel = 1e-9, 1e-10
        solver.setup(
            np.asfortranarray(big_p),
            np.r_[grad_u, qp.g[slack]],
            None,
            None,
            np.asfortranarray(g_rows),
            np.full(n_s, -np.inf),
            h_rows,
            lower,
            upper,
        )
        status = solver.solve()
        self.qps += 1
        r = solver.result
        if status != piqp.PIQP_SOLVED:
            return QPResult(False, None, None, str(status), time.perf_counter() - start, 0)
        du = r.x[:n_u]
        dx = (g_flat @ du).reshape(n_steps + 1, STATE_DIM) + w
        step = np.zeros(p.n_z)
        step[p.state_index] = dx
        step[p.control_index] = du.reshape(n_steps, CONTROL_DIM)
        step[slack] = r.x[n_u:]
        mu = np.asarray(r.z_u - r.z_l)
        box = np.zeros(p.n_z)
        bound = np.asarray(r.z_bu - r.z_bl)
        box[p.control_index] = bound[:n_u].reshape(n_steps, CONTROL_DIM)
        box[slack] = bound[n_u:]
        # the dynamics multipliers from stationarity in x, backwards along the horizon
        residual = h_x * dx + g_x
        residual[:-1, THETA] += theta_thrust * du.reshape(n_steps, CONTROL_DIM).sum(axis=1)
        residual[p.altitude_steps, PY] -= mu
        lam = np.zeros((n_steps + 1, STATE_DIM))
        lam[-1] = -residual[-1]
        for k in range(n_steps - 1, -1, -1):
            lam[k] = -residual[k] + ad[k].T @ lam[k + 1]
        multipliers = Multipliers(lam.ravel(), mu, box)
        return QPResult(True, step, multipliers, "solved", time.perf_counter() - start, 1)


def run(hessian: str, seed: int | None, steps: int, clip: float) -> dict:
    params = QuadrotorParams()
    config = MPCConfig()
    sqp_hessian = "theta-curvature" if hessian == "exact" else hessian
    config = replace(config, sqp=replace(config.sqp, hessian=sqp_hessian))
    controller = MPCController(params, config)
    backend = None
    if hessian == "exact":
        backend = controller.backend = CondensedExactBackend(clip)
    pushes = disturbance_schedule(steps, seed) if seed is not None else None
    loop = run_closed_loop(controller, np.zeros(6), steps, pushes)
    it = loop.sqp_iterations
    return {
        "hessian": hessian,
        "pushes": "none" if seed is None else f"seed {seed}",
        "iterations_median": float(np.median(it)),
        "iterations_p99": float(np.percentile(it, 99)),
        "iterations_max": int(it.max()),
        "iterations_total": int(it.sum()),
        "converged_fraction": float(loop.converged.mean()),
        "rmse_m": tracking_rmse(loop.x, loop.x_ref),
        "fallbacks": loop.fallbacks,
        "clipped_qps": None if backend is None else f"{backend.clipped} / {backend.qps}",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--clip", type=float, default=1e-3, help="smallest eigenvalue kept")
    parser.add_argument("--out")
    args = parser.parse_args()
    head = header_lines("exact_hessian", "python -m bench.exact_hessian")
    rows = [
        run(h, s, args.steps, args.clip)
        for s in (None, args.seed)
        for h in ("gauss-newton", "theta-curvature", "exact")
    ]
    md = table(
        [
            "Hessian",
            "pushes",
            "SQP iterations median / p99 / max",
            "total",
            "converged",
            "RMSE m",
            "QPs with the reduced Hessian clipped",
        ],
        [
            [
                r["hessian"],
                r["pushes"],
                f"{r['iterations_median']:g} / {r['iterations_p99']:g} / {r['iterations_max']}",
                r["iterations_total"],
                f"{100 * r['converged_fraction']:.1f} %",
                fmt(r["rmse_m"], 3),
                r["clipped_qps"] or "—",
            ]
            for r in rows
        ],
    )
    out = output_dir(args.out, "exact_hessian")
    write_outputs(
        out, "exact_hessian", {"rows": rows, "clip": args.clip}, "\n".join(head) + "\n\n" + md
    )


if __name__ == "__main__":
    main()
