"""Builders for ``/diagnostics`` (``diagnostic_msgs/msg/DiagnosticArray``).

``DiagnosticStatus.level`` is a ``byte`` field: its constants (``OK``,
``WARN``, ``ERROR``, ``STALE``) are ``bytes`` of length 1 in Python, while
callers naturally think of levels as ints 0..3.  These helpers accept either
and always store the canonical ``bytes`` form; :func:`diagnostic_level` reads
a level back as an int whatever form it was stored in.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from numbers import Integral, Real

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from quad2d_msgs_util.stamps import seconds_to_time
from quad2d_sim.errors import InvalidInputError

DiagnosticValue = float | int | str | bool

__all__ = [
    "LEVEL_ERROR",
    "LEVEL_OK",
    "LEVEL_STALE",
    "LEVEL_WARN",
    "DiagnosticValue",
    "diagnostic_array",
    "diagnostic_level",
    "diagnostic_status",
    "diagnostic_values",
    "format_value",
]


def _level_int(level: object) -> int:
    if isinstance(level, (bytes, bytearray)):
        if len(level) != 1:
            raise InvalidInputError(f"diagnostic level: expected 1 byte, got {level!r}")
        return level[0]
    if isinstance(level, (bool, np.bool_)) or not isinstance(level, (Integral, np.integer)):
        raise InvalidInputError(f"diagnostic level: expected an int or 1 byte, got {level!r}")
    return int(level)


LEVEL_OK = _level_int(DiagnosticStatus.OK)  # 0
LEVEL_WARN = _level_int(DiagnosticStatus.WARN)  # 1
LEVEL_ERROR = _level_int(DiagnosticStatus.ERROR)  # 2
LEVEL_STALE = _level_int(DiagnosticStatus.STALE)  # 3
_LEVELS = (LEVEL_OK, LEVEL_WARN, LEVEL_ERROR, LEVEL_STALE)


def format_value(value: DiagnosticValue) -> str:
    """String form of a diagnostic value.

    bool -> ``"True"``/``"False"``; int (incl. numpy ints) -> decimal;
    float (incl. numpy floats) -> ``repr(float(value))``, which round-trips
    exactly through ``float()``; str -> unchanged.

    Raises:
        InvalidInputError: any other type.
    """
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (Integral, np.integer)):
        return str(int(value))
    if isinstance(value, (Real, np.floating)):
        return repr(float(value))
    if isinstance(value, str):
        return value
    raise InvalidInputError(
        f"diagnostic value: expected float, int, str or bool, got {type(value).__name__}"
    )


def diagnostic_status(
    name: str,
    level: int | bytes,
    message: str,
    values: Mapping[str, DiagnosticValue],
    hardware_id: str = "",
) -> DiagnosticStatus:
    """One ``DiagnosticStatus``.

    Args:
        name: status name, e.g. ``"quad2d_sim: integrator"``.
        level: 0..3 as an int or as ``DiagnosticStatus.OK`` / ``WARN`` /
            ``ERROR`` / ``STALE`` (bytes).
        message: human-readable summary.
        values: key -> value, kept in the mapping's order, formatted by
            :func:`format_value`.
        hardware_id: hardware identifier, may be empty.

    Raises:
        InvalidInputError: unknown level, a non-str key or an unsupported value.
    """
    lvl = _level_int(level)
    if lvl not in _LEVELS:
        raise InvalidInputError(f"diagnostic level: expected one of {_LEVELS}, got {lvl}")
    pairs = []
    for key, value in values.items():
        if not isinstance(key, str):
            raise InvalidInputError(f"diagnostic key: expected str, got {key!r}")
        pairs.append(KeyValue(key=key, value=format_value(value)))
    return DiagnosticStatus(
        level=bytes([lvl]),
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=pairs,
    )


def diagnostic_array(statuses: Iterable[DiagnosticStatus], stamp_s: float) -> DiagnosticArray:
    """``DiagnosticArray`` of ``statuses`` stamped ``stamp_s`` (s, >= 0), empty frame id."""
    msg = DiagnosticArray()
    msg.header.stamp = seconds_to_time(stamp_s)
    msg.status = list(statuses)
    return msg


def diagnostic_level(status: DiagnosticStatus) -> int:
    """Level of a status as an int 0..3 (whether stored as bytes or int)."""
    return _level_int(status.level)


def diagnostic_values(status: DiagnosticStatus) -> dict[str, str]:
    """Key -> value strings of a status (a repeated key keeps its last value)."""
    return {kv.key: kv.value for kv in status.values}
