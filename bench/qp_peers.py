"""The MPC's QPs alone: our active-set solver against PIQP and HPIPM (``casadi.conic``).

The QPs are recorded from one closed loop of the default MPC (exact Hessian,
convexified; pushes seed 3), in the order the SQP met them, then replayed:
ours in that order with one backend (its warm active set carries over, as in
the MPC), PIQP with one persistent workspace, HPIPM through casadi's conic
interface (a Riccati interior-point solver; the interface needs the OCP
ordering, so each QP is permuted into it: stage k's controls are the thrusts
and, from k = 1, the slack of py_(k+1), whose row is rewritten through the
dynamics into a stage-k constraint).  Each solve is timed alone; the answers
are compared by their KKT residuals in the recorded QP's own terms.

    python -m bench.qp_peers [--ticks 100] [--seed 3]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import casadi as ca
import numpy as np
import scipy.sparse as sp

from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.qp import PiqpBackend
from quad2d_mpc.qp.active_set import ActiveSetBackend
from quad2d_sim.model import PY, QuadrotorParams
from quad2d_sim.simulation import SimulatorCore, disturbance_schedule


def record_qps(ticks: int, seed: int) -> list:
    params = QuadrotorParams()
    controller = MPCController(params, MPCConfig())
    qps = []
    solve = controller.backend.solve

    def keep(qp, *args, **kwargs):
        qps.append(replace(qp, A=qp.A.copy()))
        return solve(qp, *args, **kwargs)

    controller.backend.solve = keep
    pushes = disturbance_schedule(ticks, seed)
    sim = SimulatorCore(params, np.zeros(6))
    for k in range(ticks):
        out = controller.step(sim.state, k)
        sim.step(out.command)
        if k in pushes:
            sim.apply_disturbance(pushes[k])
    return qps


def _dm(m) -> ca.DM:
    """A casadi DM with the CSC pattern as stored (explicit zeros kept)."""
    m = sp.csc_matrix(m)
    sparsity = ca.Sparsity(m.shape[0], m.shape[1], m.indptr.tolist(), m.indices.tolist())
    return ca.DM(sparsity, m.data)


class HpipmOnOcp:
    """One casadi ``conic(..., "hpipm")`` for the horizon QP, in the OCP ordering it needs."""

    def __init__(self, qp):
        p = qp.layout
        N = p.horizon
        self.N = N
        # permutation: new order [x0 u0 | x1 u1 s2 | ... | x_(N-1) u_(N-1) s_N | x_N]
        order = []
        for k in range(N):
            order += list(p.state_index[k]) + list(p.control_index[k])
            if k >= 1:
                order.append(int(p.slack_index[k - 1]))  # s_(k+1): slack of step k+1
        order += list(p.state_index[N])
        self.order = np.array(order)
        self.n = self.order.size
        inv = np.empty(self.n, dtype=int)
        inv[self.order] = np.arange(self.n)
        self.inv = inv
        self.nx = [6] * (N + 1)
        self.nu = [2] + [3] * (N - 1) + [0]
        self.ng = [6] + [1] * (N - 1) + [0]
        h_sp, a_sp = self._matrices(qp)
        opts = {
            "N": N,
            "nx": self.nx,
            "nu": self.nu,
            "ng": self.ng,
            "print_time": False,
            "error_on_fail": False,
            "hpipm": {
                "iter_max": 100,
                "res_g_max": 1e-8,
                "res_b_max": 1e-8,
                "res_d_max": 1e-8,
                "res_m_max": 1e-8,
            },
        }  # fmt: skip
        self.solver = ca.conic("hpipm", "hpipm", {"h": h_sp.sparsity(), "a": a_sp.sparsity()}, opts)

    def _matrices(self, qp):
        N = self.N
        o = self.order
        P = sp.csc_matrix(qp.P)
        P.sort_indices()
        H = P[o][:, o]
        ad, bd = qp.stage_jacobians
        rows, cols, vals = [], [], []
        lba, uba = [], []
        row = 0
        b = qp.b.reshape(N + 1, 6)
        floor = -qp.h  # d_py + d_s >= floor, steps 2..N
        off = [0]
        for k in range(N):
            off.append(off[-1] + 6 + self.nu[k])
        for k in range(N + 1):
            xk = off[k]
            if k < N:
                uk = xk + 6
                xn = off[k + 1]
                # gap_k: A_k x_k + B_k u_k - x_(k+1) = -b_(k+1)
                # dense blocks: the pattern must not depend on the values
                for i in range(6):
                    for j in range(6):
                        rows.append(row + i), cols.append(xk + j), vals.append(ad[k, i, j])
                    for j in range(2):
                        rows.append(row + i), cols.append(uk + j), vals.append(bd[k, i, j])
                    rows.append(row + i), cols.append(xn + i), vals.append(-1.0)
                lba += list(-b[k + 1])
                uba += list(-b[k + 1])
                row += 6
            if k == 0:
                for i in range(6):  # x_0 = b_0
                    rows.append(row + i), cols.append(xk + i), vals.append(1.0)
                lba += list(b[0])
                uba += list(b[0])
                row += 6
            elif k < N:
                # py_(k+1) + s_(k+1) >= floor, py_(k+1) = (A_k x_k + B_k u_k)[py] + b_(k+1)[py]
                uk = xk + 6
                for j in range(6):
                    rows.append(row), cols.append(xk + j), vals.append(ad[k, PY, j])
                for j in range(2):
                    rows.append(row), cols.append(uk + j), vals.append(bd[k, PY, j])
                rows.append(row), cols.append(uk + 2), vals.append(1.0)
                lba.append(floor[k - 1] - b[k + 1, PY])
                uba.append(np.inf)
                row += 1
        A = sp.csc_matrix((vals, (rows, cols)), shape=(row, self.n))
        self._lba, self._uba = np.array(lba), np.array(uba)
        return _dm(H), _dm(A)

    def solve(self, qp):
        h, a = self._matrices(qp)
        o = self.order
        lbx, ubx = qp.lb[o], qp.ub[o]
        t0 = time.perf_counter()
        r = self.solver(h=h, g=qp.g[o], a=a, lba=self._lba, uba=self._uba, lbx=lbx, ubx=ubx)
        elapsed = time.perf_counter() - t0
        ok = bool(self.solver.stats().get("success", False))
        return ok, np.asarray(r["x"]).ravel()[self.inv], elapsed


def objective(qp, step) -> float:
    return float(0.5 * step @ (qp.P @ step) + qp.g @ step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=100)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    qps = [q for q in record_qps(args.ticks, args.seed) if q.stage_hessians is not None]
    print(f"{len(qps)} recorded exact-Hessian QPs ({args.ticks} ticks, seed {args.seed})")
    hp = HpipmOnOcp(qps[0])
    times = {"active-set": [], "piqp": [], "hpipm": []}
    diffs = {"piqp": [], "hpipm": []}
    fails = {"active-set": 0, "piqp": 0, "hpipm": 0}
    eq_res = {"hpipm": []}
    for rep in range(args.repeats):
        ours, piqp = ActiveSetBackend(), PiqpBackend()
        t_rep = {k: [] for k in times}
        for qp in qps:
            t0 = time.perf_counter()
            a = ours.solve(qp)
            t_rep["active-set"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            b = piqp.solve(qp)
            t_rep["piqp"].append(time.perf_counter() - t0)
            ok, x_h, t_h = hp.solve(qp)
            t_rep["hpipm"].append(t_h)
            if rep == 0:
                fails["active-set"] += int(not a.found)
                fails["piqp"] += int(not b.found)
                fails["hpipm"] += int(not ok)
                f_a = objective(qp, a.step) if a.found else None
                if f_a is not None and b.found:
                    diffs["piqp"].append(objective(qp, b.step) - f_a)
                if f_a is not None and ok:
                    diffs["hpipm"].append(objective(qp, x_h) - f_a)
                    eq_res["hpipm"].append(float(np.abs(qp.A @ x_h - qp.b).max()))
        for k in times:
            times[k].append(t_rep[k])
    print("| solver | per QP median ms | p99 ms | failed | objective - ours, max |")
    print("|---|---|---|---|---|")
    for k in times:
        t = np.min(np.array(times[k]), axis=0) * 1e3  # per QP, min over repeats
        d = diffs.get(k)
        dcell = "—" if d is None else f"{max(d):.2g}"
        print(f"| {k} | {np.median(t):.3f} | {np.percentile(t, 99):.3f} | {fails[k]} | {dcell} |")
    if eq_res["hpipm"]:
        print(f"HPIPM's largest |A d - b|: {max(eq_res['hpipm']):.2g}")


if __name__ == "__main__":
    main()
