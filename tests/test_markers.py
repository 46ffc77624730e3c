import math

import numpy as np
import pytest
from visualization_msgs.msg import Marker

from quad2d_msgs_util import quadrotor_markers
from quad2d_msgs_util.markers import BODY_ID, ROTOR1_ID, THRUST1_ID, THRUST2_ID
from quad2d_sim.geometry import THRUST_ARROW_SCALE
from quad2d_sim.model import QuadrotorParams


def by_id(array):
    return {m.id: m for m in array.markers}


def test_markers_place_rotors_and_both_thrusts():
    params = QuadrotorParams()
    x = np.array([1.0, 0.0, 2.0, 0.0, math.pi / 2, 0.0])  # body x axis points up
    u = np.array([4.0, 1.0])
    m = by_id(quadrotor_markers(x, u, params, 1.24))
    assert {m[i].header.frame_id for i in m} == {"world"}
    assert m[BODY_ID].type == Marker.LINE_LIST
    r1 = m[ROTOR1_ID].pose.position
    assert (r1.x, r1.y) == pytest.approx((1.0, 2.0 + params.arm_length))
    for marker_id, thrust in ((THRUST1_ID, 4.0), (THRUST2_ID, 1.0)):
        start, end = m[marker_id].points
        # body-up is -x at theta = pi/2; the length is this rotor's own thrust
        assert end.x - start.x == pytest.approx(-THRUST_ARROW_SCALE * thrust)
        assert end.y - start.y == pytest.approx(0.0, abs=1e-12)
    assert m[THRUST1_ID].header.stamp.sec == 1 and m[THRUST1_ID].header.stamp.nanosec == 240000000
