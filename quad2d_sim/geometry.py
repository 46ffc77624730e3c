"""Where the rotors and thrusts of a state are, for drawings and RViz markers.

Pure numpy; the body is a bar of half-length ``arm_length`` through
(px, py), rotated by theta; rotor 1 (u1) is on the body's +x side.
"""

from __future__ import annotations

import numpy as np

from quad2d_sim.model import CONTROL_DIM, PX, PY, STATE_DIM, THETA, QuadrotorParams

#: Default arrow length per newton of thrust, m/N.
THRUST_ARROW_SCALE = 0.05


def _rows(a: np.ndarray, width: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    a = a[None, :] if a.ndim == 1 else a
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name} must have shape (T, {width}), got {a.shape}")
    return a


def rotor_geometry(
    x: np.ndarray, params: QuadrotorParams, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotor positions and thrust direction in world coordinates.

    Args:
        x: states, shape (T, 6) (or (6,), treated as T = 1).
        params: model parameters; ``arm_length`` (m) is the centre-to-rotor distance.
        scale: visual enlargement of the arm (1.0 = true geometry).

    Returns:
        ``(rotor1_xy, rotor2_xy, thrust_dir)``, each of shape (T, 2):
        rotor 1 at ``p + scale * arm_length * (cos θ, sin θ)`` (m), rotor 2 at
        ``p - scale * arm_length * (cos θ, sin θ)`` (m), and the unit body-up
        thrust direction ``(-sin θ, cos θ)``.
    """
    states = _rows(x, STATE_DIM, "x")
    centre = states[:, [PX, PY]]
    theta = states[:, THETA]
    body_x = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    thrust_dir = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    offset = scale * params.arm_length * body_x
    return centre + offset, centre - offset, thrust_dir


def thrust_arrows(
    x: np.ndarray,
    u: np.ndarray,
    params: QuadrotorParams,
    scale: float = THRUST_ARROW_SCALE,
    body_scale: float = 1.0,
) -> np.ndarray:
    """Start and end points of the two thrust arrows.

    Arrow ``i`` starts at rotor ``i`` and points along the body-up direction
    with length ``scale * u[:, i]`` (so arrow 0 uses ``u1`` and arrow 1 ``u2``).

    Args:
        x: states, shape (T, 6).
        u: thrusts, shape (T, 2), N.
        params: model parameters.
        scale: arrow length per unit thrust, m/N.
        body_scale: visual enlargement of the arm, as in :func:`rotor_geometry`.

    Returns:
        Array of shape (T, 2, 2, 2) indexed ``[step, rotor, start/end, xy]``, m.
    """
    states = _rows(x, STATE_DIM, "x")
    thrust = _rows(u, CONTROL_DIM, "u")
    if thrust.shape[0] != states.shape[0]:
        raise ValueError(
            f"x and u must have the same length, got {states.shape[0]} and {thrust.shape[0]}"
        )
    rotor1, rotor2, direction = rotor_geometry(states, params, scale=body_scale)
    arrows = np.empty((states.shape[0], 2, 2, 2))
    for i, rotor in enumerate((rotor1, rotor2)):
        arrows[:, i, 0] = rotor
        arrows[:, i, 1] = rotor + scale * thrust[:, i : i + 1] * direction
    return arrows
