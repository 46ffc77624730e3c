"""``visualization_msgs/MarkerArray`` of the quadrotor for RViz and Foxglove.

In the ``world`` frame (vertical plane on x-y, y up): the body as a line
between the rotors (true size), each rotor as a sphere, and one arrow per
rotor along the body-up direction, ``THRUST_ARROW_SCALE`` m per N of its own
thrust (rotor 1 red with u1, rotor 2 blue with u2).
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from quad2d_msgs_util.stamps import seconds_to_time
from quad2d_msgs_util.state import WORLD_FRAME
from quad2d_sim.geometry import THRUST_ARROW_SCALE, rotor_geometry, thrust_arrows
from quad2d_sim.model import QuadrotorParams

BODY_ID, ROTOR1_ID, ROTOR2_ID, THRUST1_ID, THRUST2_ID = range(5)
_ROTOR_COLORS = ((0.85, 0.2, 0.2), (0.2, 0.35, 0.85))


def _point(xy: np.ndarray) -> Point:
    return Point(x=float(xy[0]), y=float(xy[1]), z=0.0)


def _marker(kind: int, marker_id: int, stamp_s: float, frame_id: str, ns: str, rgb) -> Marker:
    m = Marker()
    m.header.stamp = seconds_to_time(stamp_s)
    m.header.frame_id = frame_id
    m.ns, m.id, m.type, m.action = ns, marker_id, kind, Marker.ADD
    m.pose.orientation.w = 1.0
    m.color = ColorRGBA(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=1.0)
    return m


def quadrotor_markers(
    x: np.ndarray,
    u: np.ndarray,
    params: QuadrotorParams,
    stamp_s: float,
    frame_id: str = WORLD_FRAME,
    ns: str = "quad2d",
) -> MarkerArray:
    """Markers of state ``x`` (6,) with thrusts ``u`` (2,), N, stamped ``stamp_s``."""
    (r1,), (r2,), _ = rotor_geometry(x, params)
    arrows = thrust_arrows(np.atleast_2d(x), np.atleast_2d(u), params, THRUST_ARROW_SCALE)[0]
    body = _marker(Marker.LINE_LIST, BODY_ID, stamp_s, frame_id, ns, (0.2, 0.2, 0.2))
    body.scale.x = 0.03
    body.points = [_point(r1), _point(r2)]
    markers = [body]
    for i, (rotor, rgb) in enumerate(zip((r1, r2), _ROTOR_COLORS)):
        sphere = _marker(Marker.SPHERE, ROTOR1_ID + i, stamp_s, frame_id, ns, rgb)
        sphere.pose.position = _point(rotor)
        sphere.scale.x = sphere.scale.y = sphere.scale.z = 0.06
        arrow = _marker(Marker.ARROW, THRUST1_ID + i, stamp_s, frame_id, ns, rgb)
        arrow.points = [_point(arrows[i, 0]), _point(arrows[i, 1])]
        arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.02, 0.045, 0.05
        markers += [sphere, arrow]
    return MarkerArray(markers=markers)
