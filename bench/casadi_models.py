"""CasADi + Ipopt models of quad2d's problems, written from design §1, §2 and §4.

They read only a problem's data (weights, reference, bounds, x_init, the
altitude constraint's numbers), never quad2d's QP assembly, so they are an
independent check of it (the offline plan in the tests, both problems in
``bench.bench_compare``).  CasADi is an optional dependency (the
``crosscheck`` extra).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from quad2d_mpc.mpc import MPCConfig
from quad2d_mpc.ocp import TrajectoryProblem
from quad2d_mpc.ocp_config import AltitudeMode
from quad2d_mpc.reference import loop_reference
from quad2d_sim.model import CONTROL_DIM, PY, STATE_DIM, QuadrotorParams, euler_step

IPOPT_BASE_OPTIONS = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": 0,
    "record_time": True,  # t_wall_total in stats()
}


def dynamics(x, u, p: QuadrotorParams):
    """Continuous vector field f(x, u) of design §1, written from the spec."""
    thrust = u[0] + u[1]
    return ca.vertcat(
        x[1],
        -thrust * ca.sin(x[4]) / p.mass,
        x[3],
        thrust * ca.cos(x[4]) / p.mass - p.gravity,
        x[5],
        p.arm_length * (u[0] - u[1]) / p.inertia,
    )


def quad(e, w):
    return 0.5 * ca.dot(e, ca.vertcat(*w) * e)


def build_ipopt_plan(problem: TrajectoryProblem, tol: float):
    """nlpsol for the offline NLP of ``problem`` (hard or no altitude), with its bounds."""
    p, N = problem.params, problem.horizon
    w = problem.weights
    y = ca.SX.sym("y", problem.n_y)
    X = [y[8 * k : 8 * k + 6] for k in range(N + 1)]
    U = [y[8 * k + 6 : 8 * k + 8] for k in range(N)]
    xr = problem.x_ref
    cost = 0
    g = [X[0] - problem.x_init]
    for k in range(N):
        cost += quad(X[k] - xr[k], w.state) + quad(U[k], w.control)
        g.append(X[k + 1] - X[k] - p.dt * dynamics(X[k], U[k], p))
    cost += quad(X[N] - xr[N], w.terminal)
    lbx = np.full(problem.n_y, -np.inf)
    ubx = np.full(problem.n_y, np.inf)
    lbx[problem.control_index] = p.thrust_min
    ubx[problem.control_index] = p.thrust_max
    if problem.altitude.mode is AltitudeMode.HARD:
        lbx[problem.state_index[:, PY]] = problem.altitude.py_min
    opts = {**IPOPT_BASE_OPTIONS, "ipopt.tol": tol}
    solver = ca.nlpsol("plan", "ipopt", {"x": y, "f": cost, "g": ca.vertcat(*g)}, opts)
    return solver, lbx, ubx


class IpoptNMPC:
    """CasADi + Ipopt NMPC on the MPC's horizon problem, one nlpsol for every tick.

    Decision vector ``[x0, u0, ..., x(H-1), u(H-1), xH, s_2 .. s_H]``;
    parameters ``[x_init; x_ref (H+1, 6) row-major]``.  Cost: the tuned
    stage cost, terminal weight, ``l1 Σ s + ½ l2 Σ s²``; constraints: Euler
    dynamics, ``py_k + s_k >= py_min`` (k = 2..H), ``s >= 0``, thrust bounds.
    Warm start: the previous solution shifted by one step (last control
    repeated, last state its Euler step), its x0 replaced by the measurement;
    with ``warm_duals`` also the shifted multipliers and Ipopt's
    ``warm_start_init_point``.
    """

    def __init__(self, mpc: MPCConfig, params: QuadrotorParams, tol: float, warm_duals: bool):
        H, p, w, alt = mpc.horizon, params, mpc.weights, mpc.altitude
        self.H, self.params, self.warm_duals = H, params, warm_duals
        self.n_y = 8 * H + 6
        self.n_s = H - 1
        v = ca.SX.sym("v", self.n_y + self.n_s)
        par = ca.SX.sym("p", STATE_DIM * (H + 2))
        x_init = par[:STATE_DIM]
        X = [v[8 * k : 8 * k + 6] for k in range(H + 1)]
        U = [v[8 * k + 6 : 8 * k + 8] for k in range(H)]
        S = v[self.n_y :]
        xr = [par[STATE_DIM * (k + 1) : STATE_DIM * (k + 2)] for k in range(H + 1)]
        cost = alt.l1_penalty * ca.sum1(S) + 0.5 * alt.l2_penalty * ca.dot(S, S)
        g = [X[0] - x_init]
        for k in range(H):
            cost += quad(X[k] - xr[k], w.state) + quad(U[k], w.control)
            g.append(X[k + 1] - X[k] - p.dt * dynamics(X[k], U[k], p))
        cost += quad(X[H] - xr[H], w.terminal)
        g += [X[k][2] + S[k - 2] for k in range(2, H + 1)]
        self.n_eq = STATE_DIM * (H + 1)
        self.lbg = np.r_[np.zeros(self.n_eq), np.full(self.n_s, alt.py_min)]
        self.ubg = np.r_[np.zeros(self.n_eq), np.full(self.n_s, np.inf)]
        self.lbx = np.full(self.n_y + self.n_s, -np.inf)
        self.ubx = np.full(self.n_y + self.n_s, np.inf)
        for k in range(H):
            self.lbx[8 * k + 6 : 8 * k + 8] = p.thrust_min
            self.ubx[8 * k + 6 : 8 * k + 8] = p.thrust_max
        self.lbx[self.n_y :] = 0.0
        opts = {**IPOPT_BASE_OPTIONS, "ipopt.tol": tol}
        if warm_duals:
            opts.update(
                {
                    "ipopt.warm_start_init_point": "yes",
                    "ipopt.warm_start_bound_push": 1e-6,
                    "ipopt.warm_start_mult_bound_push": 1e-6,
                    "ipopt.mu_init": 1e-4,
                }
            )
        nlp = {"x": v, "p": par, "f": cost, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        self.reference_mode = mpc.reference_mode
        self.reset()

    def reset(self) -> None:
        self._v = None
        self._lam_x = None
        self._lam_g = None

    def _warm_start(self, x: np.ndarray) -> np.ndarray:
        H, p = self.H, self.params
        if self._v is None:
            xs = np.repeat(x[None, :], H + 1, axis=0)
            us = np.full((H, CONTROL_DIM), p.hover_thrust)
            s = np.zeros(self.n_s)
        else:
            y = self._v[: self.n_y]
            xs = np.vstack([y[8 * k : 8 * k + 6] for k in range(H + 1)])
            us = np.vstack([y[8 * k + 6 : 8 * k + 8] for k in range(H)])
            last = euler_step(xs[-1], us[-1], p)
            xs = np.vstack([xs[1:], last[None, :]])
            us = np.vstack([us[1:], us[-1:]])
            s_old = self._v[self.n_y :]
            s = np.r_[s_old[1:], s_old[-1:]]
        xs[0] = x
        v = np.empty(self.n_y + self.n_s)
        for k in range(H):
            v[8 * k : 8 * k + 6] = xs[k]
            v[8 * k + 6 : 8 * k + 8] = us[k]
        v[8 * H : 8 * H + 6] = xs[H]
        v[self.n_y :] = s
        return v

    def _shifted_duals(self):
        lx, lg = self._lam_x, self._lam_g
        lx_new = np.zeros_like(lx)
        lx_new[: self.n_y - 8] = lx[8 : self.n_y]
        lx_new[self.n_y - 8 : self.n_y] = lx[self.n_y - 8 : self.n_y]
        sx = lx[self.n_y :]
        lx_new[self.n_y :] = np.r_[sx[1:], sx[-1:]]
        eq = lg[: self.n_eq].reshape(self.H + 1, STATE_DIM)
        eq = np.vstack([eq[1:], eq[-1:]]).ravel()
        ineq = lg[self.n_eq :]
        return lx_new, np.r_[eq, ineq[1:], ineq[-1:]]

    def step(self, x: np.ndarray, k: int) -> dict:
        """One tick: warm start, solve (timed on its own), first control."""
        t0 = time.perf_counter()
        ref = loop_reference(k, self.H + 1, self.reference_mode)
        par = np.r_[x, ref.ravel()]
        v0 = self._warm_start(x)
        kwargs = {}
        if self.warm_duals and self._lam_x is not None:
            kwargs["lam_x0"], kwargs["lam_g0"] = self._shifted_duals()
        t1 = time.perf_counter()
        res = self.solver(
            x0=v0, p=par, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg, **kwargs
        )
        t2 = time.perf_counter()
        st = self.solver.stats()
        v = np.asarray(res["x"]).ravel()
        if np.all(np.isfinite(v)):
            self._v = v
            self._lam_x = np.asarray(res["lam_x"]).ravel()
            self._lam_g = np.asarray(res["lam_g"]).ravel()
            u = v[6:8].copy()
        else:
            u = np.full(CONTROL_DIM, self.params.hover_thrust)
        u = np.clip(u, self.params.thrust_min, self.params.thrust_max)
        t3 = time.perf_counter()
        return {
            "command": u,
            "tick_time": t3 - t0,
            "solve_call_time": t2 - t1,
            "ipopt_wall": float(st.get("t_wall_total", np.nan)),
            "function_eval": float(sum(v for k, v in st.items() if k.startswith("t_wall_nlp_"))),
            "iterations": int(st["iter_count"]),
            "success": bool(st["success"]),
            "status": st["return_status"],
            "cost": float(res["f"]),
            "finite": bool(np.all(np.isfinite(v))),
        }


def solve_plan_with_ipopt(problem: TrajectoryProblem, z0: np.ndarray, tol: float = 1e-10):
    """(cost, y) of Ipopt's local optimum of the offline NLP from ``z0``; raises if it fails."""
    assert problem.altitude.mode is not AltitudeMode.SOFT
    solver, lbx, ubx = build_ipopt_plan(problem, tol)
    res = solver(x0=z0[: problem.n_y], lbx=lbx, ubx=ubx, lbg=0, ubg=0)
    if not solver.stats()["success"]:
        raise RuntimeError(f"Ipopt failed: {solver.stats()['return_status']}")
    return float(res["f"]), np.asarray(res["x"]).ravel()


class FatropNMPC:
    """CasADi + Fatrop NMPC on the same horizon problem (``casadi.Opti``), one solver for all ticks.

    Fatrop needs the OCP's stage structure (``structure_detection: manual``):
    variables stage by stage ``x_k`` then ``u_k`` (the thrusts and, from
    step 2 on, that step's altitude slack ``s_k``; the last stage has x_H and
    s_H), constraints stage by stage the dynamics ``x_(k+1) = F(x_k, u_k)``
    first, then that stage's path constraints (``x_0 = x_init``, the thrust
    bounds, ``s_k >= 0``, ``py_k + s_k >= py_min``).  Cost and warm start as
    :class:`IpoptNMPC` (the previous solution shifted by one step).
    """

    def __init__(self, mpc: MPCConfig, params: QuadrotorParams, tol: float):
        H, p, w, alt = mpc.horizon, params, mpc.weights, mpc.altitude
        self.H, self.params = H, params
        opti = ca.Opti()
        X, U, S = [], [], {}
        for k in range(H + 1):
            X.append(opti.variable(STATE_DIM))
            if k < H:
                U.append(opti.variable(CONTROL_DIM))
            if k >= 2:
                S[k] = opti.variable()
        self.p_x = opti.parameter(STATE_DIM)
        self.p_ref = opti.parameter(STATE_DIM, H + 1)
        cost = 0
        for k in range(H):
            cost += quad(X[k] - self.p_ref[:, k], w.state) + quad(U[k], w.control)
        cost += quad(X[H] - self.p_ref[:, H], w.terminal)
        for s in S.values():
            cost += alt.l1_penalty * s + 0.5 * alt.l2_penalty * s * s
        opti.minimize(cost)
        nx, nu, ng = [], [], []
        for k in range(H + 1):
            n_g = 0
            if k < H:
                opti.subject_to(X[k + 1] == X[k] + p.dt * dynamics(X[k], U[k], p))
            if k == 0:
                opti.subject_to(X[0] == self.p_x)
                n_g += STATE_DIM
            if k < H:
                opti.subject_to(opti.bounded(p.thrust_min, U[k], p.thrust_max))
                n_g += CONTROL_DIM
            if k in S:
                opti.subject_to(S[k] >= 0)
                opti.subject_to(X[k][PY] + S[k] >= alt.py_min)
                n_g += 2
            nx.append(STATE_DIM)
            nu.append((CONTROL_DIM if k < H else 0) + (1 if k in S else 0))
            ng.append(n_g)
        opts = {
            "structure_detection": "manual",
            "nx": nx,
            "nu": nu,
            "ng": ng,
            "N": H,
            "expand": True,
            "print_time": 0,
            "fatrop.print_level": 0,
            "fatrop.tol": tol,
        }
        opti.solver("fatrop", opts)
        self.opti, self.X, self.U, self.S = opti, X, U, S
        self.reference_mode = mpc.reference_mode
        # one Function for every tick: parameters and the initial guess are its inputs
        self._guess = [*X, *U, *S.values()]
        self.solver = opti.to_function(
            "fatrop_nmpc",
            [self.p_x, self.p_ref, *self._guess],
            [*X, *U, *S.values()],
        )
        self.reset()

    def reset(self) -> None:
        self._xs = None

    def _warm_start(self, x: np.ndarray):
        H, p = self.H, self.params
        if self._xs is None:
            xs = np.repeat(x[None, :], H + 1, axis=0)
            us = np.full((H, CONTROL_DIM), p.hover_thrust)
            ss = np.zeros(H - 1)
        else:
            last = euler_step(self._xs[-1], self._us[-1], p)
            xs = np.vstack([self._xs[1:], last[None, :]])
            us = np.vstack([self._us[1:], self._us[-1:]])
            ss = np.r_[self._ss[1:], self._ss[-1:]]
        xs[0] = x
        return xs, us, ss

    def step(self, x: np.ndarray, k: int) -> dict:
        t0 = time.perf_counter()
        ref = loop_reference(k, self.H + 1, self.reference_mode)
        xs, us, ss = self._warm_start(x)
        t1 = time.perf_counter()
        out = self.solver(x, ref.T, *xs, *us, *ss)
        t2 = time.perf_counter()
        H = self.H
        xs = np.array([np.asarray(o).ravel() for o in out[: H + 1]])
        us = np.array([np.asarray(o).ravel() for o in out[H + 1 : 2 * H + 1]])
        ss = np.array([float(o) for o in out[2 * H + 1 :]])
        st = self.solver.stats()
        ok = bool(st.get("success", False)) and np.all(np.isfinite(us))
        if np.all(np.isfinite(xs)) and np.all(np.isfinite(us)):
            self._xs, self._us, self._ss = xs, us, ss
            u = us[0].copy()
        else:
            u = np.full(CONTROL_DIM, self.params.hover_thrust)
        u = np.clip(u, self.params.thrust_min, self.params.thrust_max)
        t3 = time.perf_counter()
        return {
            "command": u,
            "tick_time": t3 - t0,
            "solve_call_time": t2 - t1,
            "ipopt_wall": float(st.get("t_wall_total", np.nan)),
            "function_eval": float("nan"),
            "iterations": int(st.get("iter_count", -1)),
            "success": ok,
            "status": str(st.get("return_status", "")),
            "cost": float("nan"),
        }


@dataclass
class IpoptTickResult:
    """What the closed loop reads of an Ipopt tick: iterations and convergence."""

    iterations: int
    converged: bool
    status: str


@dataclass
class IpoptTick:
    """One Ipopt tick in :class:`quad2d_mpc.mpc.MPCOutput`'s terms (the fields the loop reads).

    Attributes:
        command: thrusts [u1, u2], N, clipped into the bounds.
        solve_time: wall time of the tick, s.
        result: Ipopt's iteration count and success.
        fallback: True when Ipopt returned a non-finite point (hover sent).
    """

    command: np.ndarray
    solve_time: float
    result: IpoptTickResult
    fallback: bool


class IpoptController:
    """:class:`IpoptNMPC` behind the MPC controller's interface, for the offline closed loop.

    ``step(x, k)`` returns an :class:`IpoptTick`; ``reference`` and ``params``
    are those of the MPC it stands in for.  Primal warm start (the previous
    solution shifted by one step), as ``bench_compare``'s NMPC.
    """

    def __init__(self, mpc: MPCConfig, params: QuadrotorParams, tol: float):
        self.params = params
        self.config = mpc
        self.nmpc = IpoptNMPC(mpc, params, tol, warm_duals=False)
        mode = mpc.reference_mode
        self.reference = lambda start, count: loop_reference(start, count, mode)

    def reset(self) -> None:
        self.nmpc.reset()

    def step(self, x: np.ndarray, k: int) -> IpoptTick:
        r = self.nmpc.step(np.asarray(x, dtype=float), k)
        return IpoptTick(
            command=r["command"],
            solve_time=r["tick_time"],
            result=IpoptTickResult(r["iterations"], r["success"], r["status"]),
            fallback=not r["finite"],
        )


class AltitudeReserve:
    """The highest floor any thrust sequence keeps the quadrotor above, from a state.

    ``max t`` over thrusts ``u_0 .. u_{H-1}`` in their bounds, subject to the
    Euler dynamics of design §1 from ``x0`` and ``py_k >= t`` for k = 1..H:
    the altitude the fall can be stopped at, whatever the controller.  It is
    nonconvex, so :meth:`floor` runs Ipopt from several thrust sequences and
    keeps the best, each re-simulated with its thrusts clipped into their
    bounds (the floor reported is one a real sequence reaches).  A floor
    below ``-d`` from every start says no controller keeps py >= -d over
    those H steps (up to Ipopt finding a local, not the global, maximum).
    """

    def __init__(self, params: QuadrotorParams, horizon: int, tol: float = 1e-6):
        self.params, self.horizon = params, horizon
        opti = ca.Opti()
        self.X = opti.variable(STATE_DIM, horizon + 1)
        self.U = opti.variable(CONTROL_DIM, horizon)
        self.t = opti.variable()
        self.x0 = opti.parameter(STATE_DIM)
        opti.subject_to(self.X[:, 0] == self.x0)
        for k in range(horizon):
            step = self.X[:, k] + params.dt * dynamics(self.X[:, k], self.U[:, k], params)
            opti.subject_to(self.X[:, k + 1] == step)
            opti.subject_to(opti.bounded(params.thrust_min, self.U[:, k], params.thrust_max))
            opti.subject_to(self.X[PY, k + 1] >= self.t)
        opti.minimize(-self.t)
        opti.solver("ipopt", {**IPOPT_BASE_OPTIONS, "ipopt.tol": tol, "ipopt.max_iter": 500})
        self.opti = opti

    def rollout(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States (H+1, 6) from ``x0`` under thrusts ``u`` (H, 2), clipped into the bounds."""
        p = self.params
        xs = np.empty((self.horizon + 1, STATE_DIM))
        xs[0] = x0
        for k in range(self.horizon):
            xs[k + 1] = euler_step(xs[k], np.clip(u[k], p.thrust_min, p.thrust_max), p)
        return xs

    def floor(self, x0: np.ndarray, starts: list[np.ndarray]) -> tuple[float, np.ndarray]:
        """(best floor in m, its thrusts (H, 2)) over Ipopt runs from each of ``starts``."""
        best, best_u = -np.inf, None
        for u0 in starts:
            xs = self.rollout(x0, u0)
            self.opti.set_value(self.x0, x0)
            self.opti.set_initial(self.U, u0.T)
            self.opti.set_initial(self.X, xs.T)
            self.opti.set_initial(self.t, float(xs[1:, PY].min()))
            try:
                u = np.array(self.opti.solve().value(self.U)).T.reshape(self.horizon, CONTROL_DIM)
            except RuntimeError:  # Ipopt did not converge from this start: its guess still counts
                u = u0
            reached = float(self.rollout(x0, u)[1:, PY].min())
            if reached > best:
                best, best_u = reached, u
        return best, best_u
