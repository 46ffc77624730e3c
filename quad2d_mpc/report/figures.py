"""Offline figures and animations for the planar quadrotor (matplotlib, no display).

Everything here renders to files with the non-interactive ``Agg`` backend and
never needs a display or ROS.  Every public plotting function returns the
:class:`pathlib.Path` objects it wrote and closes its figures.

State ``x = [px, vx, py, vy, theta, omega]`` in (m, m/s, m, m/s, rad, rad/s),
control ``u = [u1, u2]`` rotor thrusts in N.  Body frame: the body x axis in
world coordinates is ``(cos θ, sin θ)`` and the thrust (body up) direction is
``(-sin θ, cos θ)``; rotor 1 (``u1``) sits at ``+arm_length`` along body x and
rotor 2 (``u2``) at ``-arm_length``.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import animation

from quad2d_sim.geometry import rotor_geometry, thrust_arrows
from quad2d_sim.model import (
    PX,
    PY,
    STATE_DIM,
    STATE_NAMES,
    STATE_UNITS,
    THETA,
    QuadrotorParams,
)

__all__ = [
    "BODY_SCALE",
    "animate",
    "plot_controls",
    "plot_convergence",
    "plot_costs",
    "plot_path",
    "plot_solve_histogram",
    "plot_solve_times",
    "plot_sqp_iterations",
    "plot_states",
    "reference_corners",
    "rotor_geometry",
    "thrust_arrows",
]

#: Factor by which the body (and rotor offsets) are enlarged in the animation
#: so that the vehicle stays visible on a metre-scale plot.
BODY_SCALE = 2.0
#: Smallest positive value shown on logarithmic axes.
LOG_FLOOR = 1e-16
#: Resolution of the animation frames, dots per inch.
ANIMATION_DPI = 80

_STATE_LABELS = {
    "px": "horizontal position $p_x$",
    "vx": "horizontal velocity $v_x$",
    "py": "vertical position $p_y$",
    "vy": "vertical velocity $v_y$",
    "theta": r"angle $\theta$",
    "omega": r"angular rate $\omega$",
}


# --------------------------------------------------------------------------- helpers


def _as_states(x: np.ndarray, name: str = "x") -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 1 and arr.shape[0] == STATE_DIM:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != STATE_DIM:
        raise ValueError(f"{name} must have shape (T, {STATE_DIM}), got {arr.shape}")
    return arr


def _as_controls(u: np.ndarray, name: str = "u") -> np.ndarray:
    arr = np.asarray(u, dtype=float)
    if arr.ndim == 1 and arr.shape[0] == 2:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (T, 2), got {arr.shape}")
    return arr


def _prepare_path(path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def draw_events(ax: plt.Axes, events: Sequence[float] | None) -> None:
    """Thin vertical lines at the disturbance instants, one legend entry."""
    if events is None:
        return
    for i, t_event in enumerate(np.asarray(events, dtype=float).ravel()):
        ax.axvline(
            t_event,
            color="tab:red",
            linewidth=0.8,
            alpha=0.7,
            label="disturbance" if i == 0 else None,
        )


def save_figure(fig: plt.Figure, out: Path, **kwargs) -> Path:
    """Write ``fig`` to ``out`` and close it, even if writing fails."""
    try:
        fig.savefig(out, **kwargs)
    finally:
        plt.close(fig)
    return out


def reference_corners(x_ref: np.ndarray) -> np.ndarray:
    """Unique (px, py) points of a reference, in order of first appearance.

    Args:
        x_ref: reference states, shape (T, 6).

    Returns:
        Array of shape (K, 2), m.
    """
    ref = _as_states(x_ref, "x_ref")
    pts = np.round(ref[:, [PX, PY]], 9)
    _, first = np.unique(pts, axis=0, return_index=True)
    return ref[np.sort(first)][:, [PX, PY]]


# --------------------------------------------------------------------------- geometry


# --------------------------------------------------------------------------- static plots


def plot_states(
    t: np.ndarray,
    x: np.ndarray,
    x_ref: np.ndarray | None,
    out_dir: str | Path,
    prefix: str = "state",
    title: str = "",
    events: Sequence[float] | None = None,
) -> list[Path]:
    """One PNG per state component, actual vs reference.

    Args:
        t: times, shape (T,), s.
        x: actual states, shape (T, 6), units per ``STATE_UNITS``.
        x_ref: reference states, shape (T, 6), drawn dashed, or None.
        out_dir: output directory (created if missing).
        prefix: file names are ``f"{prefix}_{name}.png"`` for ``name`` in ``STATE_NAMES``.
        title: optional title prefix.
        events: optional times (s) of disturbances, drawn as thin vertical lines.

    Returns:
        The six PNG paths, in ``STATE_NAMES`` order.
    """
    t = np.asarray(t, dtype=float).ravel()
    states = _as_states(x)
    if states.shape[0] != t.shape[0]:
        raise ValueError(f"t has {t.shape[0]} samples but x has {states.shape[0]}")
    ref = None
    if x_ref is not None:
        ref = _as_states(x_ref, "x_ref")
        if ref.shape[0] != t.shape[0]:
            raise ValueError(f"t has {t.shape[0]} samples but x_ref has {ref.shape[0]}")
    directory = Path(out_dir)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, (name, unit) in enumerate(zip(STATE_NAMES, STATE_UNITS)):
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.plot(t, states[:, k], color="tab:blue", label="actual")
        if ref is not None:
            ax.plot(t, ref[:, k], "--", color="tab:orange", label="reference")
        draw_events(ax, events)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{name} [{unit}]")
        label = _STATE_LABELS.get(name, name)
        ax.set_title(f"{title}: {label}" if title else label)
        ax.grid(True, alpha=0.4)
        ax.legend(loc="best", fontsize="small")
        fig.tight_layout()
        paths.append(save_figure(fig, directory / f"{prefix}_{name}.png", dpi=100))
    return paths


def plot_controls(
    t: np.ndarray,
    u: np.ndarray,
    thrust_min: float,
    thrust_max: float,
    out_path: str | Path,
    title: str = "",
    events: Sequence[float] | None = None,
) -> Path:
    """Step plot of both rotor thrusts with the bounds.

    Args:
        t: times at which each control is applied, shape (T,), s (T = number of controls).
        u: thrusts, shape (T, 2), N.
        thrust_min: lower bound, N (dashed line).
        thrust_max: upper bound, N (dashed line).
        out_path: PNG file to write.
        title: optional title.
        events: optional disturbance times, s.

    Returns:
        ``out_path`` as a Path.
    """
    t = np.asarray(t, dtype=float).ravel()
    thrust = _as_controls(u)
    if thrust.shape[0] != t.shape[0]:
        raise ValueError(f"t has {t.shape[0]} samples but u has {thrust.shape[0]}")
    out = _prepare_path(out_path)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.step(t, thrust[:, 0], where="post", color="tab:blue", label="$u_1$")
    ax.step(t, thrust[:, 1], where="post", color="tab:green", label="$u_2$")
    ax.axhline(thrust_min, linestyle="--", color="gray", linewidth=1.0, label="bounds")
    ax.axhline(thrust_max, linestyle="--", color="gray", linewidth=1.0)
    draw_events(ax, events)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("thrust [N]")
    ax.set_title(title or "rotor thrusts")
    ax.grid(True, alpha=0.4)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    return save_figure(fig, out, dpi=100)


def plot_convergence(
    history: Mapping[str, Sequence[float]], out_path: str | Path, title: str = ""
) -> Path:
    """SQP convergence: step length, cost, constraint violation, stationarity.

    Args:
        history: dict of 1-D arrays (one entry per SQP iteration, plotted against
            iteration 1..n) with keys ``"alpha"`` (step length, -), ``"cost"``,
            ``"violation"`` (total constraint violation) and ``"stationarity"``
            (KKT stationarity residual).  Missing keys are treated as empty.
            Non-positive values are clipped to ``LOG_FLOOR`` on the log axes.
        out_path: PNG file to write.
        title: optional title.

    Returns:
        ``out_path`` as a Path.  An empty history gives a figure saying "no iterations".
    """
    out = _prepare_path(out_path)
    panels = (
        ("alpha", r"step length $\alpha$", True),
        ("cost", "cost", False),
        ("violation", "constraint violation", True),
        ("stationarity", "KKT stationarity", True),
    )
    series = {key: np.asarray(history.get(key, ()), dtype=float).ravel() for key, _, _ in panels}
    n_iter = max(len(v) for v in series.values())
    if n_iter == 0:
        fig, ax = plt.subplots(figsize=(6, 3))
        ax.text(
            0.5, 0.5, "no iterations", ha="center", va="center", fontsize=14, transform=ax.transAxes
        )
        ax.set_axis_off()
        if title:
            ax.set_title(title)
        return save_figure(fig, out, dpi=100)

    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 8), sharex=True)
    for ax, (key, label, log) in zip(axes, panels):
        values = series[key]
        iters = np.arange(1, len(values) + 1)
        if len(values) == 0:
            ax.text(0.5, 0.5, "not recorded", ha="center", va="center", transform=ax.transAxes)
        elif log:
            shown = np.where(np.isfinite(values), np.maximum(values, LOG_FLOOR), np.nan)
            ax.semilogy(iters, shown, "o-", markersize=3)
        else:
            ax.plot(iters, values, "o-", markersize=3)
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.4)
    axes[-1].set_xlabel("SQP iteration")
    axes[-1].set_xlim(0.5, n_iter + 0.5)
    axes[0].set_title(title or "SQP convergence")
    fig.tight_layout()
    return save_figure(fig, out, dpi=100)


def _ground_and_limits(points: np.ndarray, margin: float) -> tuple[tuple, tuple]:
    """Square (equal-span) x and y limits covering ``points`` (N, 2), the ground and a margin."""
    pts = points[np.all(np.isfinite(points), axis=1)]
    if pts.size == 0:
        pts = np.zeros((1, 2))
    lo = np.minimum(pts.min(axis=0), [np.inf, 0.0]) - margin
    hi = pts.max(axis=0) + margin
    centre = 0.5 * (lo + hi)
    half = 0.5 * float(np.max(hi - lo))
    return (centre[0] - half, centre[0] + half), (centre[1] - half, centre[1] + half)


def _draw_corners(ax, corners: np.ndarray) -> None:
    """The reference's corners (K, 2) as open orange squares."""
    ax.plot(
        corners[:, 0],
        corners[:, 1],
        "s",
        color="tab:orange",
        markersize=8,
        fillstyle="none",
        markeredgewidth=2,
        label="reference corners",
    )


def _finish_plot(fig, ax, out_path: Path, ylabel: str, title: str, legend: bool = True) -> Path:
    """Label, grid and legend of a plot, saved at 100 dpi."""
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.4)
    if legend:
        ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    return save_figure(fig, out_path, dpi=100)


def plot_path(
    x: np.ndarray, x_ref: np.ndarray | None, out_path: str | Path, title: str = ""
) -> Path:
    """The travelled path in the (px, py) plane with the reference corners.

    Args:
        x: states, shape (T, 6); only px, py (m) are used.
        x_ref: reference states, shape (T', 6), or None; its unique (px, py)
            points are drawn as markers.
        out_path: PNG file to write.
        title: optional title.

    Returns:
        ``out_path`` as a Path.
    """
    states = _as_states(x)
    out = _prepare_path(out_path)
    path_xy = states[:, [PX, PY]]
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(path_xy[:, 0], path_xy[:, 1], color="tab:blue", label="path")
    ax.plot(path_xy[0, 0], path_xy[0, 1], "o", color="tab:blue", markersize=5, label="start")
    all_pts = [path_xy]
    if x_ref is not None:
        corners = reference_corners(x_ref)
        _draw_corners(ax, corners)
        all_pts.append(corners)
    xlim, ylim = _ground_and_limits(np.vstack(all_pts), margin=0.3)
    ax.axhline(0.0, color="saddlebrown", linewidth=2, label="ground")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("$p_x$ [m]")
    return _finish_plot(fig, ax, out, "$p_y$ [m]", title or "path")


# --------------------------------------------------------------------------- animation


def animate(
    x: np.ndarray,
    u: np.ndarray,
    params: QuadrotorParams,
    out_dir: str | Path,
    stem: str = "animation",
    x_ref: np.ndarray | None = None,
    fps: float | None = None,
    max_frames: int = 150,
) -> list[Path]:
    """Animate the flight to ``f"{stem}.gif"`` (and ``f"{stem}.mp4"`` if ffmpeg exists).

    Each frame shows the body as a bar through (px, py) rotated by θ, drawn
    ``BODY_SCALE`` (= 2) times its true length ``2 * arm_length`` for visibility,
    the two rotors as markers at its ends, one thrust arrow per rotor along the
    body-up direction with length ``THRUST_ARROW_SCALE * u_i`` (m, ``u_i`` in N;
    rotor 1 uses ``u[:, 0]``, rotor 2 ``u[:, 1]``), the path travelled so far,
    the reference corners (if ``x_ref`` is given), the ground py = 0 and the time.

    Args:
        x: states, shape (T, 6).
        u: thrusts, shape (T - 1, 2) (the last state reuses the last control) or (T, 2), N.
        params: model parameters (``arm_length``, ``dt``).
        out_dir: output directory (created if missing).
        stem: file name stem.
        x_ref: reference states, shape (T', 6), or None.
        fps: frames per second; default is real time for the subsampled frames,
            ``1 / (dt * stride)``.
        max_frames: frames are subsampled with a constant stride to at most this many.

    Returns:
        Paths written: the GIF, then the MP4 if ffmpeg was found.
    """
    states = _as_states(x)
    thrust = _as_controls(u)
    n_steps = states.shape[0]
    if thrust.shape[0] == n_steps - 1:
        thrust = np.vstack([thrust, thrust[-1:]]) if n_steps > 1 else thrust
    if thrust.shape[0] != n_steps:
        raise ValueError(f"u must have {n_steps - 1} or {n_steps} rows, got {thrust.shape[0]}")
    if max_frames < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    stride = max(1, int(np.ceil(n_steps / max_frames)))
    frames = np.arange(0, n_steps, stride)
    if fps is None:
        fps = 1.0 / (params.dt * stride)
    directory = Path(out_dir)
    directory.mkdir(parents=True, exist_ok=True)

    rotor1, rotor2, _ = rotor_geometry(states, params, scale=BODY_SCALE)
    arrows = thrust_arrows(states, thrust, params, body_scale=BODY_SCALE)
    path_xy = states[:, [PX, PY]]
    corners = reference_corners(x_ref) if x_ref is not None else None

    extent = [path_xy, rotor1, rotor2, arrows[:, 0, 1], arrows[:, 1, 1]]
    if corners is not None:
        extent.append(corners)
    xlim, ylim = _ground_and_limits(np.vstack(extent), margin=0.3)

    fig, ax = plt.subplots(figsize=(5, 5), dpi=ANIMATION_DPI)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("$p_x$ [m]")
    ax.set_ylabel("$p_y$ [m]")
    ax.grid(True, alpha=0.3)
    ax.axhline(0.0, color="saddlebrown", linewidth=2)
    if corners is not None:
        _draw_corners(ax, corners)
    (trail,) = ax.plot([], [], color="tab:blue", linewidth=1, alpha=0.7, label="path")
    (body,) = ax.plot([], [], color="black", linewidth=3)
    (rotors,) = ax.plot([], [], "o", color="tab:red", markersize=6)
    arrow_lines = [
        ax.plot([], [], color=color, linewidth=2, label=label)[0]
        for color, label in (("tab:green", "$u_1$"), ("tab:purple", "$u_2$"))
    ]
    arrow_heads = [
        ax.plot([], [], marker="^", color=line.get_color(), markersize=6, linestyle="none")[0]
        for line in arrow_lines
    ]
    time_label = ax.text(0.02, 0.96, "", transform=ax.transAxes, va="top", fontsize=11)
    ax.legend(loc="upper right", fontsize="small")
    fig.tight_layout()

    def draw(k: int) -> None:
        trail.set_data(path_xy[: k + 1, 0], path_xy[: k + 1, 1])
        body.set_data([rotor2[k, 0], rotor1[k, 0]], [rotor2[k, 1], rotor1[k, 1]])
        rotors.set_data([rotor1[k, 0], rotor2[k, 0]], [rotor1[k, 1], rotor2[k, 1]])
        for i in range(2):
            start, end = arrows[k, i]
            arrow_lines[i].set_data([start[0], end[0]], [start[1], end[1]])
            arrow_heads[i].set_data([end[0]], [end[1]])
            angle = np.degrees(states[k, THETA])
            arrow_heads[i].set_marker((3, 0, angle))
        time_label.set_text(f"t = {k * params.dt:.2f} s")

    # Frames are grabbed directly from the writers (one render per frame) instead of
    # through FuncAnimation, which would render every frame twice.
    written = []
    try:
        writers = [(directory / f"{stem}.gif", animation.PillowWriter(fps=fps))]
        if shutil.which("ffmpeg"):
            writers.append((directory / f"{stem}.mp4", animation.FFMpegWriter(fps=fps)))
        for path, writer in writers:
            with writer.saving(fig, str(path), dpi=ANIMATION_DPI):
                for k in frames:
                    draw(int(k))
                    writer.grab_frame()
            written.append(path)
    finally:
        plt.close(fig)
    return written


# ------------------------------------------------------- the MPC's ticks (bag reports)


def plot_solve_times(
    t: np.ndarray,
    solve_ms: np.ndarray,
    budget_ms: np.ndarray,
    out_path: Path,
    budget_label: str = "budget",
) -> Path:
    """Solve time per tick against the wall-clock budget (not drawn where it is 0)."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, solve_ms, ".", markersize=3, color="tab:blue", label="solve time")
    budget = np.where(budget_ms > 0, budget_ms, np.nan)
    if np.any(np.isfinite(budget)):
        ax.step(t, budget, where="post", color="tab:red", linewidth=1.0, label=budget_label)
        over = solve_ms > budget
        if np.any(over):
            ax.plot(t[over], solve_ms[over], "x", color="tab:red", label="over budget")
    ax.set_xlabel("time [s]")
    ax.set_ylim(bottom=0.0)
    return _finish_plot(fig, ax, out_path, "solve time [ms]", "MPC solve time per tick")


def plot_solve_histogram(solve_ms: np.ndarray, budget_ms: float, out_path: Path) -> Path:
    """Histogram of the solve times, with the median, p99 and budget (if > 0)."""
    values = solve_ms[np.isfinite(solve_ms)]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.hist(values, bins=min(50, max(5, values.size // 5)), color="tab:blue", alpha=0.8)
    if values.size:
        ax.axvline(np.median(values), color="black", linestyle="--", label="median")
        ax.axvline(np.percentile(values, 99), color="tab:orange", linestyle="--", label="p99")
    if budget_ms > 0:
        ax.axvline(budget_ms, color="tab:red", label="budget")
    ax.set_xlabel("solve time [ms]")
    return _finish_plot(fig, ax, out_path, "ticks", "MPC solve times")


def plot_sqp_iterations(t: np.ndarray, iterations: np.ndarray, out_path: Path) -> Path:
    """SQP iterations per tick."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.step(t, iterations, where="post", color="tab:blue")
    ax.set_xlabel("time [s]")
    ax.set_ylim(bottom=0.0)
    return _finish_plot(
        fig, ax, out_path, "SQP iterations", "SQP iterations per tick", legend=False
    )


def plot_costs(
    t: np.ndarray, cost: np.ndarray, out_path: Path, events: np.ndarray | None = None
) -> Path:
    """The MPC's horizon cost per tick (log scale when all positive), with the push instants."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, cost, color="tab:blue", linewidth=1.0, label="horizon cost")
    finite = cost[np.isfinite(cost)]
    if finite.size and np.all(finite > 0.0):
        ax.set_yscale("log")
    draw_events(ax, events)
    ax.set_xlabel("time [s]")
    title = "MPC cost per tick (the SQP's objective over the horizon)"
    return _finish_plot(fig, ax, out_path, "cost", title)
