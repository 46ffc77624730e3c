"""The looping reference of design §3.

One loop lasts ``N_WAVE = 100`` steps.  Positions follow five plateaus; the
desired angle grows linearly, ``theta_des = 2 pi k / N_WAVE``, so one loop is
one full flip.  Desired velocities and angular rate are zero.
"""

from __future__ import annotations

import math
from enum import StrEnum

import numpy as np

from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import PX, PY, STATE_DIM, THETA

N_WAVE = 100

# (first step of the plateau within a loop, px, py); each lasts until the next.
# The report wrote the last segment as 80 < k < 100; design §3 fixes it to 80 <= k.
LOOP_CORNERS = (
    (0, 0.0, 0.0),
    (20, 1.0, 3.0),
    (40, 0.0, 3.0),
    (60, -1.0, 3.0),
    (80, 0.0, 0.0),
)


class ReferenceMode(StrEnum):
    """What the reference does after the first loop."""

    REPEAT = "repeat"  # positions repeat every N_WAVE steps, theta keeps growing
    HOLD = "hold"  # stays at the end of the first loop: (0, 0), theta = 2 pi


def parse_reference_mode(mode: str | ReferenceMode) -> ReferenceMode:
    try:
        return ReferenceMode(mode)
    except ValueError:
        choices = ", ".join(m.value for m in ReferenceMode)
        raise InvalidParameterError("reference_mode", f"{mode!r} is not one of {choices}") from None


def loop_reference(
    start: int, count: int, mode: str | ReferenceMode = ReferenceMode.REPEAT
) -> np.ndarray:
    """Desired states for steps ``start .. start + count - 1``, shape (count, 6).

    Args:
        start: first step index (>= 0); step k is at time ``k dt``.
        count: number of steps.
        mode: ``repeat`` or ``hold`` (see :class:`ReferenceMode`).
    """
    mode = parse_reference_mode(mode)
    if start < 0 or count < 0:
        raise InvalidParameterError("start", f"start and count must be >= 0, got {start}, {count}")
    k = np.arange(start, start + count)
    if mode is ReferenceMode.HOLD:
        k = np.minimum(k, N_WAVE)
    phase = k % N_WAVE
    starts = np.array([c[0] for c in LOOP_CORNERS])
    segment = np.searchsorted(starts, phase, side="right") - 1
    ref = np.zeros((count, STATE_DIM))
    ref[:, PX] = np.array([c[1] for c in LOOP_CORNERS])[segment]
    ref[:, PY] = np.array([c[2] for c in LOOP_CORNERS])[segment]
    ref[:, THETA] = 2.0 * math.pi * k / N_WAVE
    return ref
