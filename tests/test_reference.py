import math

import numpy as np
import pytest

from quad2d_mpc.reference import N_WAVE, loop_reference
from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import OMEGA, PX, PY, THETA, VX, VY


@pytest.mark.parametrize(
    "k, corner",
    [
        (0, (0, 0)),
        (19, (0, 0)),
        (20, (1, 3)),
        (39, (1, 3)),
        (40, (0, 3)),
        (59, (0, 3)),
        (60, (-1, 3)),
        (79, (-1, 3)),
        (80, (0, 0)),
        (99, (0, 0)),
    ],
)
def test_loop_corners(k, corner):
    ref = loop_reference(k, 1)[0]
    assert (ref[PX], ref[PY]) == corner


def test_theta_grows_unwrapped_and_velocities_are_zero():
    ref = loop_reference(0, 301)
    np.testing.assert_allclose(ref[:, THETA], 2 * math.pi * np.arange(301) / N_WAVE)
    assert ref[300, THETA] == pytest.approx(6 * math.pi)
    assert np.all(ref[:, [VX, VY, OMEGA]] == 0.0)


def test_repeat_mode_repeats_positions_every_loop():
    ref = loop_reference(0, 300)
    np.testing.assert_array_equal(ref[:100, [PX, PY]], ref[100:200, [PX, PY]])
    np.testing.assert_array_equal(loop_reference(137, 5), ref[137:142])


def test_hold_mode_stays_at_the_end_of_the_first_loop():
    ref = loop_reference(90, 30, "hold")
    np.testing.assert_array_equal(ref[:10], loop_reference(90, 10))
    for row in ref[10:]:
        assert (row[PX], row[PY]) == (0.0, 0.0)
        assert row[THETA] == pytest.approx(2 * math.pi)


def test_bad_mode_and_range_refused():
    with pytest.raises(InvalidParameterError, match="reference_mode"):
        loop_reference(0, 5, "loop")
    with pytest.raises(InvalidParameterError):
        loop_reference(-1, 5)
