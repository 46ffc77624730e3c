"""Time conversions between float seconds and ``builtin_interfaces/msg/Time``.

All conversions go through integer nanoseconds so they are exact to the
nanosecond: ``seconds_to_time(t)`` stores the nanosecond count nearest to the
float ``t`` (ties to even), and ``time_to_seconds`` returns the float nearest
to the stored count.  Stamps are sim times, so they must be finite and
non-negative, and fit the message's int32 ``sec`` field.
"""

from __future__ import annotations

from builtin_interfaces.msg import Time
from rosgraph_msgs.msg import Clock

from quad2d_msgs_util._validate import finite_scalar
from quad2d_sim.errors import InvalidInputError

NS_PER_S = 1_000_000_000
_SEC_MAX = 2**31 - 1  # builtin_interfaces/Time.sec is an int32

__all__ = [
    "NS_PER_S",
    "clock_msg",
    "nanoseconds_to_time",
    "seconds_to_nanoseconds",
    "seconds_to_time",
    "time_to_nanoseconds",
    "time_to_seconds",
]


def seconds_to_nanoseconds(t: float) -> int:
    """Nearest integer nanosecond count to ``t`` seconds (exact, ties to even).

    Raises:
        InvalidInputError: ``t`` is not a finite real number or is negative.
    """
    t = finite_scalar(t, "time stamp (s)")
    if t < 0.0:
        raise InvalidInputError(f"time stamp (s): must be >= 0, got {t!r}")
    # t is exactly num / den (den a power of two): round num * 1e9 / den in integers.
    num, den = t.as_integer_ratio()
    ns, rest = divmod(num * NS_PER_S, den)
    if 2 * rest > den or (2 * rest == den and ns % 2):
        ns += 1
    return ns


def nanoseconds_to_time(ns: int) -> Time:
    """``builtin_interfaces/msg/Time`` holding ``ns`` integer nanoseconds (>= 0)."""
    if isinstance(ns, bool) or not isinstance(ns, int):
        raise InvalidInputError(f"nanoseconds: expected an int, got {ns!r}")
    if ns < 0:
        raise InvalidInputError(f"nanoseconds: must be >= 0, got {ns}")
    sec, nanosec = divmod(ns, NS_PER_S)
    if sec > _SEC_MAX:
        raise InvalidInputError(f"time stamp: {sec} s does not fit the int32 'sec' field")
    return Time(sec=sec, nanosec=nanosec)


def seconds_to_time(t: float) -> Time:
    """``builtin_interfaces/msg/Time`` for ``t`` seconds, rounded to the nearest ns.

    Example: ``seconds_to_time(k * 0.04)`` holds ``round(k * 0.04 * 1e9)`` ns.
    """
    return nanoseconds_to_time(seconds_to_nanoseconds(t))


def time_to_nanoseconds(msg: Time) -> int:
    """Integer nanoseconds ``sec * 1e9 + nanosec`` of a ``Time`` message (exact)."""
    return int(msg.sec) * NS_PER_S + int(msg.nanosec)


def time_to_seconds(msg: Time) -> float:
    """Seconds of a ``Time`` message, as the float nearest to its nanosecond count."""
    return time_to_nanoseconds(msg) / NS_PER_S  # int / int is correctly rounded


def clock_msg(stamp_s: float) -> Clock:
    """``rosgraph_msgs/msg/Clock`` for the ``/clock`` topic at sim time ``stamp_s`` (s)."""
    return Clock(clock=seconds_to_time(stamp_s))
