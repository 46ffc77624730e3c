"""Tests for quad2d_mpc.report.figures (rendering to tmp_path, no display)."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

from quad2d_mpc.report import figures
from quad2d_sim.model import PX, PY, STATE_DIM, STATE_NAMES, THETA, QuadrotorParams

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
GIF_SIGNATURES = (b"GIF87a", b"GIF89a")
N_STEPS = 30


@pytest.fixture
def params() -> QuadrotorParams:
    return QuadrotorParams()


@pytest.fixture
def trajectory(params: QuadrotorParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t = params.dt * np.arange(N_STEPS)
    x = np.zeros((N_STEPS, STATE_DIM))
    x[:, PX] = np.linspace(0.0, 1.0, N_STEPS)
    x[:, PY] = 3.0 * np.sin(np.linspace(0.0, math.pi / 2, N_STEPS))
    x[:, THETA] = np.linspace(0.0, 2 * math.pi, N_STEPS)
    x_ref = np.zeros_like(x)
    x_ref[N_STEPS // 2 :, PX] = 1.0
    x_ref[N_STEPS // 2 :, PY] = 3.0
    u = np.full((N_STEPS - 1, 2), params.hover_thrust)
    u[:, 0] += 0.5
    return t, x, x_ref, u


def _is_png(path) -> bool:
    return path.is_file() and path.stat().st_size > 0 and path.read_bytes()[:8] == PNG_SIGNATURE


def _is_gif(path) -> bool:
    return path.is_file() and path.stat().st_size > 0 and path.read_bytes()[:6] in GIF_SIGNATURES


def test_backend_is_non_interactive() -> None:
    assert plt.get_backend().lower() == "agg"


def test_plot_states_writes_six_pngs(tmp_path, trajectory) -> None:
    t, x, x_ref, _ = trajectory
    paths = figures.plot_states(
        t, x, x_ref, tmp_path / "states", prefix="run", title="test", events=[0.2, 0.5]
    )
    expected = {f"run_{name}.png" for name in STATE_NAMES}
    assert len(paths) == 6
    assert {p.name for p in paths} == expected
    assert {p.name for p in (tmp_path / "states").iterdir()} == expected
    assert all(_is_png(p) for p in paths)


def test_plot_states_without_reference(tmp_path, trajectory) -> None:
    t, x, _, _ = trajectory
    paths = figures.plot_states(t, x, None, tmp_path)
    assert [p.name for p in paths] == [f"state_{name}.png" for name in STATE_NAMES]
    assert all(_is_png(p) for p in paths)


def test_plot_controls(tmp_path, trajectory, params) -> None:
    t, _, _, u = trajectory
    out = figures.plot_controls(
        t[:-1],
        u,
        params.thrust_min,
        params.thrust_max,
        tmp_path / "sub" / "controls.png",
        events=[0.3],
    )
    assert out == tmp_path / "sub" / "controls.png"
    assert _is_png(out)


def test_plot_convergence(tmp_path) -> None:
    history = {
        "alpha": np.array([1.0, 0.5, 1.0, 1.0]),
        "cost": np.array([10.0, 5.0, 4.0, 4.0]),
        "violation": np.array([1.0, 1e-3, 1e-9, 0.0]),
        "stationarity": np.array([2.0, 0.1, 0.0, 0.0]),
    }
    out = figures.plot_convergence(history, tmp_path / "conv.png", title="sqp")
    assert _is_png(out)


def test_plot_convergence_empty_history(tmp_path) -> None:
    empty = {key: np.array([]) for key in ("alpha", "cost", "violation", "stationarity")}
    assert _is_png(figures.plot_convergence(empty, tmp_path / "empty.png"))
    assert _is_png(figures.plot_convergence({}, tmp_path / "empty2.png"))


def test_plot_path(tmp_path, trajectory) -> None:
    _, x, x_ref, _ = trajectory
    assert _is_png(figures.plot_path(x, x_ref, tmp_path / "path.png"))
    assert _is_png(figures.plot_path(x, None, tmp_path / "path_noref.png"))


def test_reference_corners_are_unique_in_order(trajectory) -> None:
    _, _, x_ref, _ = trajectory
    np.testing.assert_allclose(figures.reference_corners(x_ref), [[0.0, 0.0], [1.0, 3.0]])


def test_rotor_geometry_level(params) -> None:
    x = np.zeros((1, STATE_DIM))
    x[0, PX], x[0, PY] = 2.0, 1.0
    r1, r2, d = figures.rotor_geometry(x, params)
    assert r1.shape == r2.shape == d.shape == (1, 2)
    np.testing.assert_allclose(r1[0], [2.0 + params.arm_length, 1.0])
    np.testing.assert_allclose(r2[0], [2.0 - params.arm_length, 1.0])
    np.testing.assert_allclose(d[0], [0.0, 1.0], atol=1e-12)


def test_rotor_geometry_quarter_turn(params) -> None:
    x = np.zeros((2, STATE_DIM))
    x[:, PX], x[:, PY] = 2.0, 1.0
    x[1, THETA] = math.pi / 2
    r1, r2, d = figures.rotor_geometry(x, params)
    np.testing.assert_allclose(r1[1], [2.0, 1.0 + params.arm_length], atol=1e-12)
    np.testing.assert_allclose(r2[1], [2.0, 1.0 - params.arm_length], atol=1e-12)
    np.testing.assert_allclose(d[1], [-1.0, 0.0], atol=1e-12)


def test_thrust_arrows_use_each_rotor_thrust(params, trajectory) -> None:
    _, x, _, u = trajectory
    u_full = np.vstack([u, u[-1:]])
    scale = 0.1
    arrows = figures.thrust_arrows(x, u_full, params, scale=scale)
    assert arrows.shape == (N_STEPS, 2, 2, 2)
    r1, r2, d = figures.rotor_geometry(x, params)
    np.testing.assert_allclose(arrows[:, 0, 0], r1)
    np.testing.assert_allclose(arrows[:, 1, 0], r2)
    np.testing.assert_allclose(arrows[:, 0, 1], r1 + scale * u_full[:, :1] * d)
    np.testing.assert_allclose(arrows[:, 1, 1], r2 + scale * u_full[:, 1:] * d)
    len1 = np.linalg.norm(arrows[:, 0, 1] - arrows[:, 0, 0], axis=1)
    len2 = np.linalg.norm(arrows[:, 1, 1] - arrows[:, 1, 0], axis=1)
    np.testing.assert_allclose(len1, scale * u_full[:, 0])
    np.testing.assert_allclose(len2, scale * u_full[:, 1])
    assert np.all(np.abs(len1 - len2) > 1e-6)


def test_thrust_arrows_rejects_length_mismatch(params, trajectory) -> None:
    _, x, _, u = trajectory
    with pytest.raises(ValueError):
        figures.thrust_arrows(x, u, params)


def test_animate_writes_gif(tmp_path, trajectory, params) -> None:
    _, x, x_ref, u = trajectory
    paths = figures.animate(x, u, params, tmp_path, stem="anim", x_ref=x_ref)
    gif = tmp_path / "anim.gif"
    assert paths[0] == gif
    assert _is_gif(gif)
    with Image.open(gif) as img:
        assert img.n_frames == N_STEPS
    for extra in paths[1:]:
        assert extra.suffix == ".mp4" and extra.stat().st_size > 0


def test_animate_caps_frames(tmp_path, trajectory, params) -> None:
    _, x, _, u = trajectory
    u_full = np.vstack([u, u[-1:]])
    figs_before = plt.get_fignums()
    paths = figures.animate(x, u_full, params, tmp_path, max_frames=7)
    assert paths[0].name == "animation.gif"
    with Image.open(paths[0]) as img:
        assert 1 < img.n_frames <= 7
    assert plt.get_fignums() == figs_before


def test_animate_rejects_bad_control_length(tmp_path, trajectory, params) -> None:
    _, x, _, u = trajectory
    with pytest.raises(ValueError):
        figures.animate(x, u[:-3], params, tmp_path)
