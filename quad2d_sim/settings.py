"""Settings declared once: a dataclass field that carries its own node parameter.

A field made with :func:`setting` holds its description, range, choices and
node-parameter name in its metadata.  From that one declaration
:func:`check_settings` validates an instance, :func:`param_specs` gives the
node's parameters (nested settings dataclasses included) and
:func:`settings_from_values` builds the dataclass back from a node's values,
so a new field reaches ``ros2 param`` with no second edit.  No rclpy here.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import MISSING, dataclass
from enum import Enum
from typing import Any

from quad2d_sim.errors import InvalidParameterError

__all__ = [
    "ParamSpec",
    "add_setting_options",
    "given_settings",
    "SettingInfo",
    "check_settings",
    "leaf_settings",
    "param_specs",
    "setting",
    "settings_from_values",
]

_METADATA_KEY = "quad2d"


@dataclass(frozen=True)
class ParamSpec:
    """One ROS parameter: default (its Python type is the parameter type), range, doc.

    ``low`` and ``high`` are inclusive; use float literals for double
    parameters (an int default makes an integer parameter).
    """

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    read_only: bool = False
    choices: tuple[str, ...] | None = None
    length: int | None = None  # exact length of an array parameter
    low_open: bool = False  # the value must be > low (the descriptor's range stays [low, high])

    def check(self, value: Any) -> Any:
        """The value as a plain Python object, or InvalidParameterError naming the field."""
        return _check_value(self.name, self.default, value, self)


@dataclass(frozen=True)
class SettingInfo:
    """What a settings field says about itself (the metadata :func:`setting` stores).

    Attributes:
        description: one line for the parameter descriptor and the docs (units).
        param: the node parameter's name (None: the field's name).
        low, high: inclusive range of a number, or of every entry of a tuple.
        positive: the number must be > ``low`` (an open lower bound).
        read_only: the node refuses a change at run time (structural settings).
        choices: an Enum class (its values are the choices) or a tuple of strings.
        optional: None is a valid value (no node parameter can hold it).
    """

    description: str
    param: str | None = None
    low: float | None = None
    high: float | None = None
    positive: bool = False
    read_only: bool = False
    choices: type[Enum] | tuple[str, ...] | None = None
    optional: bool = False

    def choice_values(self) -> tuple[str, ...] | None:
        if self.choices is None:
            return None
        if isinstance(self.choices, type) and issubclass(self.choices, Enum):
            return tuple(str(m.value) for m in self.choices)
        return tuple(self.choices)


def setting(
    default: Any = MISSING,
    *,
    description: str,
    factory: Callable[[], Any] | None = None,
    param: str | None = None,
    low: float | None = None,
    high: float | None = None,
    positive: bool = False,
    read_only: bool = False,
    choices: type[Enum] | tuple[str, ...] | None = None,
    optional: bool = False,
) -> Any:
    """A dataclass field with its :class:`SettingInfo` (``factory``: a default factory)."""
    info = SettingInfo(description, param, low, high, positive, read_only, choices, optional)
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata={_METADATA_KEY: info})
    return dataclasses.field(default=default, metadata={_METADATA_KEY: info})


def _info(f: dataclasses.Field) -> SettingInfo | None:
    return f.metadata.get(_METADATA_KEY)


def check_settings(obj: Any) -> None:
    """Validate and normalize every :func:`setting` field of the frozen dataclass ``obj``.

    Choices become their Enum members, tuples of numbers tuples of floats;
    a value of the wrong type, non-finite, out of range or not among the
    choices raises InvalidParameterError naming the field.
    """
    for f in dataclasses.fields(obj):
        info = _info(f)
        if info is None:
            continue
        value = getattr(obj, f.name)
        if value is None and info.optional:
            continue
        checked = _check_field(f.name, info, value, f.default)
        if checked is not value:
            object.__setattr__(obj, f.name, checked)


def _check_field(name: str, info: SettingInfo, value: Any, default: Any) -> Any:
    """``value`` checked against the field's choices, type (its default's) and range."""
    choices = info.choices
    if isinstance(choices, type) and issubclass(choices, Enum):
        try:
            return choices(value)
        except ValueError:
            allowed = ", ".join(info.choice_values())
            raise InvalidParameterError(name, f"{value!r} is not one of {allowed}") from None
    if choices is not None:
        if value not in choices:
            raise InvalidParameterError(name, f"{value!r} is not one of {', '.join(choices)}")
    elif isinstance(default, bool):
        if not isinstance(value, bool):
            raise InvalidParameterError(name, f"must be True or False, got {value!r}")
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise InvalidParameterError(name, f"must be an integer, got {value!r}")
        _check_number(name, value, info.low, info.high, info.positive)
    elif isinstance(default, float) or default is None:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InvalidParameterError(name, f"expected a number, got {value!r}")
        _check_number(name, value, info.low, info.high, info.positive)
    elif isinstance(default, str) and not isinstance(value, str):
        raise InvalidParameterError(name, f"expected a string, got {value!r}")
    elif isinstance(default, tuple):
        try:
            entries = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise InvalidParameterError(name, f"expected numbers, got {value!r}") from None
        if len(entries) != len(default):
            raise InvalidParameterError(
                name, f"expected {len(default)} values, got {len(entries)}"
            )
        for v in entries:
            _check_number(name, v, info.low, info.high, info.positive)
        return entries
    return value


def _check_number(
    name: str, v: float, low: float | None, high: float | None, positive: bool = False
) -> None:
    if not math.isfinite(v):
        raise InvalidParameterError(name, f"must be finite, got {v!r}")
    if low is not None and (v <= low if positive else v < low):
        raise InvalidParameterError(name, f"must be {'>' if positive else '>='} {low}, got {v!r}")
    if high is not None and v > high:
        raise InvalidParameterError(name, f"must be <= {high}, got {v!r}")


def _check_value(name: str, default: Any, value: Any, spec: ParamSpec) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise InvalidParameterError(name, f"expected a bool, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise InvalidParameterError(name, f"expected a string, got {value!r}")
        if spec.choices and value not in spec.choices:
            raise InvalidParameterError(name, f"{value!r} is not one of {', '.join(spec.choices)}")
        return value
    if isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InvalidParameterError(name, f"expected a number, got {value!r}")
        if isinstance(default, int) and not isinstance(value, int):
            raise InvalidParameterError(name, f"expected an integer, got {value!r}")
        _check_number(name, float(value), spec.low, spec.high, spec.low_open)
        return value
    values = [float(v) for v in value]  # double arrays
    if spec.length is not None and len(values) != spec.length:
        raise InvalidParameterError(name, f"expected {spec.length} values, got {len(values)}")
    for v in values:
        _check_number(name, v, spec.low, spec.high, spec.low_open)
    return values


def leaf_settings(obj: Any, prefix: str = "") -> Iterator[tuple[str, dataclasses.Field, Any]]:
    """Every non-dataclass field of ``obj`` and its nested settings dataclasses:
    (dotted path, field, value), in declaration order."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            yield from leaf_settings(value, f"{path}.")
        else:
            yield path, f, value


def _param_value(value: Any) -> Any:
    """A setting's value as a ROS parameter value (Enum: its value; tuple: a list)."""
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, tuple):
        return [float(v) for v in value]
    return value


def param_name(path: str, f: dataclasses.Field) -> str:
    """The node parameter name of the field at dotted ``path``."""
    info = _info(f)
    return info.param if info is not None and info.param else path.rsplit(".", 1)[-1]


def param_specs(obj: Any, exclude: Sequence[str] = ()) -> list[ParamSpec]:
    """The node parameters of the settings dataclass instance ``obj`` (its values are
    the defaults), nested settings included; ``exclude``: dotted paths that are not
    parameters.  A field without :func:`setting` metadata raises TypeError."""
    specs = []
    for path, f, value in leaf_settings(obj):
        if path in exclude:
            continue
        info = _info(f)
        if info is None:
            raise TypeError(f"settings field {path!r} has no setting() metadata")
        if value is None:
            raise TypeError(f"settings field {path!r} is None: no node parameter can hold it")
        default = _param_value(value)
        length = len(default) if isinstance(default, list) else None
        specs.append(
            ParamSpec(
                param_name(path, f),
                default,
                info.description,
                info.low,
                info.high,
                info.read_only,
                info.choice_values(),
                length,
                info.positive,
            )
        )
    return specs


def settings_from_values(obj: Any, values: Mapping[str, Any], exclude: Sequence[str] = ()) -> Any:
    """``obj`` with every parameter field taken from ``values`` (by parameter name);
    excluded paths keep ``obj``'s value.  Validation is the dataclasses' own."""
    return _rebuild(obj, values, set(exclude), "")


def _rebuild(obj: Any, values: Mapping[str, Any], exclude: set[str], prefix: str) -> Any:
    changes = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            changes[f.name] = _rebuild(value, values, exclude, f"{path}.")
        elif path not in exclude:
            new = values[param_name(path, f)]
            changes[f.name] = tuple(new) if isinstance(value, tuple) else new
    try:
        return dataclasses.replace(obj, **changes)
    except InvalidParameterError as exc:
        # name the node parameter, not the field, in what the node reports
        by_field = {f.name: f for f in dataclasses.fields(obj)}
        f = by_field.get(exc.field)
        if f is None or param_name(f.name, f) == exc.field:
            raise
        reason = str(exc).split(": ", 1)[-1]
        raise InvalidParameterError(param_name(f.name, f), reason) from None


def add_setting_options(
    parser: argparse.ArgumentParser,
    specs: Sequence[ParamSpec],
    aliases: Mapping[str, str] | None = None,
) -> None:
    """One command-line option per spec: ``--name-with-dashes`` (``aliases``: a short
    form per name, e.g. ``{"horizon": "-N"}``), typed by the spec's default, with its
    choices and description; a bool gets ``--name`` / ``--no-name``.  Every option
    defaults to None ("not given": :func:`given_settings` leaves it out)."""
    aliases = aliases or {}
    for spec in specs:
        flags = [f"--{spec.name.replace('_', '-')}"]
        if spec.name in aliases:
            flags.insert(0, aliases[spec.name])
        default = spec.default
        shown = default if not isinstance(default, list) else " ".join(map(str, default))
        kwargs: dict[str, Any] = {"default": None, "help": f"{spec.description} (default {shown})"}
        if isinstance(default, bool):
            kwargs["action"] = argparse.BooleanOptionalAction
        elif isinstance(default, (int, float, str)):
            kwargs["type"] = type(default)
            if spec.choices:
                kwargs["choices"] = list(spec.choices)
        else:
            kwargs.update(type=float, nargs=spec.length or "+", metavar="X")
        parser.add_argument(*flags, dest=spec.name, **kwargs)


def given_settings(args: argparse.Namespace, specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """The options of :func:`add_setting_options` that were given, by parameter name."""
    return {s.name: getattr(args, s.name) for s in specs if getattr(args, s.name) is not None}
