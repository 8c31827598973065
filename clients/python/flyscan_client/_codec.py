"""JSON <-> model conversion for the generated dataclasses in :mod:`flyscan_client.models`.

The models are plain dataclasses (no runtime dependency such as pydantic): this module reads
their type hints once per class and converts recursively. Decoding is lenient where a newer
server may legitimately say more than this client knows (unknown fields are ignored, an
unknown enum value is kept as its string); encoding leaves out fields that are ``None`` so the
server applies its own defaults.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import re
import sys
import typing
from typing import Any, Dict, Tuple, Type, TypeVar

T = TypeVar("T")

_HINTS: Dict[type, Dict[str, Any]] = {}

_RFC3339 = re.compile(
    r"^(\d{4})-(\d{2})-(\d{2})[Tt ](\d{2}):(\d{2}):(\d{2})(?:\.(\d+))?"
    r"(?:([Zz])|([+-])(\d{2}):?(\d{2}))$"
)


def parse_datetime(text: str) -> _dt.datetime:
    """An RFC 3339 timestamp as an aware datetime.

    Written out because ``datetime.fromisoformat`` on Python 3.9/3.10 accepts neither ``Z``
    nor the nanoseconds the server sends; digits past microseconds are dropped.
    """
    match = _RFC3339.match(text)
    if not match:
        raise ValueError(f"not an RFC 3339 timestamp: {text!r}")
    year, month, day, hour, minute, second, fraction, zulu, sign, off_h, off_m = match.groups()
    micros = int((fraction or "0")[:6].ljust(6, "0"))
    if zulu or not sign:
        tz = _dt.timezone.utc
    else:
        offset = _dt.timedelta(hours=int(off_h), minutes=int(off_m))
        tz = _dt.timezone(offset if sign == "+" else -offset)
    return _dt.datetime(
        int(year), int(month), int(day), int(hour), int(minute), int(second), micros, tz
    )


def format_datetime(value: _dt.datetime) -> str:
    """An aware datetime in RFC 3339 (naive ones are taken as UTC)."""
    if value.tzinfo is None:
        value = value.replace(tzinfo=_dt.timezone.utc)
    text = value.astimezone(_dt.timezone.utc).isoformat()
    return text.replace("+00:00", "Z")


def _hints(cls: type) -> Dict[str, Any]:
    hints = _HINTS.get(cls)
    if hints is None:
        module = sys.modules[cls.__module__]
        hints = typing.get_type_hints(cls, vars(module))
        _HINTS[cls] = hints
    return hints


def wire_name(field: dataclasses.Field) -> str:  # type: ignore[type-arg]
    """The JSON property name of a field (differs where the name is a Python keyword)."""
    return field.metadata.get("wire", field.name)


def _split_optional(tp: Any) -> Tuple[Any, bool]:
    if typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def decode(tp: Any, value: Any) -> Any:
    """Converts parsed JSON ``value`` into type ``tp`` (a model, enum, list, dict, scalar)."""
    tp, optional = _split_optional(tp)
    if value is None:
        if optional or tp is Any:
            return None
        raise ValueError(f"null where {tp} is required")
    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    if origin in (list, typing.List):
        (item,) = typing.get_args(tp) or (Any,)
        if not isinstance(value, list):
            raise ValueError(f"expected a list, got {type(value).__name__}")
        return [decode(item, v) for v in value]
    if origin in (dict, typing.Dict):
        _, item = typing.get_args(tp) or (str, Any)
        if not isinstance(value, dict):
            raise ValueError(f"expected an object, got {type(value).__name__}")
        return {k: decode(item, v) for k, v in value.items()}
    if isinstance(tp, type):
        if dataclasses.is_dataclass(tp):
            return from_json(tp, value)
        if issubclass(tp, enum.Enum):
            try:
                return tp(value)
            except ValueError:
                return value  # a value a newer server added: keep it readable
        if tp is _dt.datetime:
            return parse_datetime(value)
        if tp is float and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        if tp is bool and not isinstance(value, bool):
            raise ValueError(f"expected a boolean, got {value!r}")
        if tp is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise ValueError(f"expected an integer, got {value!r}")
        if tp in (str, float) and not isinstance(value, tp):
            raise ValueError(f"expected {tp.__name__}, got {value!r}")
    return value


def from_json(cls: Type[T], data: Any) -> T:
    """A model instance from a parsed JSON object; unknown properties are ignored."""
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected an object, got {type(data).__name__}")
    hints = _hints(cls)
    kwargs: Dict[str, Any] = {}
    for field in dataclasses.fields(cls):  # type: ignore[arg-type]
        name = wire_name(field)
        if name in data:
            try:
                kwargs[field.name] = decode(hints[field.name], data[name])
            except ValueError as error:
                raise ValueError(f"{cls.__name__}.{name}: {error}") from None
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise ValueError(f"{cls.__name__}: missing required property {name!r}")
    return cls(**kwargs)


def to_json(value: Any) -> Any:
    """Plain JSON data for a model (``None`` fields left out), enum, datetime or container."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out: Dict[str, Any] = {}
        for field in dataclasses.fields(value):
            item = getattr(value, field.name)
            if item is None:
                continue
            out[wire_name(field)] = to_json(item)
        return out
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, _dt.datetime):
        return format_datetime(value)
    if isinstance(value, (list, tuple)):
        return [to_json(v) for v in value]
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    return value
