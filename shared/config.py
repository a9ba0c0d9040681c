"""Frozen configuration dataclasses with checked ranges, loaded from and written to TOML.

Declare fields with :func:`setting`; call :func:`validate` from ``__post_init__``. Loading a
mapping with :func:`from_mapping` rejects unknown keys and wrong types, naming the full key path
(``model.k_att``) and the offending value.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import tomli_w

from shared.errors import ConfigError

T = TypeVar("T")


def setting(
    default: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    choices: tuple[Any, ...] | None = None,
    doc: str = "",
) -> Any:
    """A dataclass field with an allowed range (``lo``..``hi``, open or closed) or choice set."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open, "choices": choices, "doc": doc}
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable defaults are not allowed in frozen settings")
    return dataclasses.field(default=default, metadata=meta)


def _check_value(name: str, value: Any, meta: Mapping[str, Any]) -> None:
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{name} = {value!r}: must be one of {', '.join(map(repr, choices))}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{name} = {value!r}: must be a finite number")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        op = ">" if meta.get("lo_open") else ">="
        raise ConfigError(f"{name} = {value!r}: must be {op} {lo}")
    if hi is not None and (value > hi or (meta.get("hi_open") and value == hi)):
        op = "<" if meta.get("hi_open") else "<="
        raise ConfigError(f"{name} = {value!r}: must be {op} {hi}")


def validate(obj: Any, prefix: str = "") -> None:
    """Check every field of a settings dataclass against its declared range; raise ConfigError."""
    for f in dataclasses.fields(obj):
        _check_value(prefix + f.name, getattr(obj, f.name), f.metadata)


def _resolved_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(name: str, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{name}: expected a table, got {value!r}")
        return from_mapping(hint, value, prefix=name + ".")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(name, value, arg)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{name}: invalid value {value!r}")
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name} = {value!r}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{name}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{name} = {value!r}: expected {len(args)} items")
        return tuple(_coerce(f"{name}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args)))
    if origin is typing.Literal:
        if value not in typing.get_args(hint):
            raise ConfigError(f"{name} = {value!r}: must be one of {typing.get_args(hint)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name} = {value!r}: expected a number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} = {value!r}: expected an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name} = {value!r}: expected true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} = {value!r}: expected a string")
        return value
    return value


def from_mapping(cls: type[T], data: Mapping[str, Any], prefix: str = "", base: T | None = None) -> T:
    """Build ``cls`` from a mapping (a parsed TOML table); unknown keys raise ConfigError.

    With ``base`` the table changes that instance instead of the class's defaults. A nested
    table always changes its field's default: ``[loop.model] k_att = 0.1`` keeps the loop's
    robot model (no simulated delay or noise), not the simulator's defaults.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{prefix.rstrip('.') or 'configuration'}: expected a table, got {data!r}")
    hints = _resolved_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown key {prefix}{unknown[0]!s} (known: {', '.join(sorted(fields))})")
    kwargs = {}
    for k, v in data.items():
        nested = None
        if isinstance(v, Mapping):
            nested = _dataclass_default(fields[k]) if base is None else getattr(base, k)
        if nested is not None and dataclasses.is_dataclass(nested) and not isinstance(nested, type):
            kwargs[k] = from_mapping(type(nested), v, prefix=prefix + k + ".", base=nested)
        else:
            kwargs[k] = _coerce(prefix + k, v, hints[k])
    try:
        return cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)
    except ConfigError as exc:
        if prefix:
            raise ConfigError(_with_path(prefix, str(exc))) from None
        raise


def _dataclass_default(f: dataclasses.Field) -> Any:
    """The field's default when it is a dataclass instance (else ``None``)."""
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        try:
            value = f.default_factory()
        except ConfigError:  # a default that is only a placeholder (filled in by the table)
            return None
    else:
        return None
    return value if dataclasses.is_dataclass(value) and not isinstance(value, type) else None


def _with_path(prefix: str, message: str) -> str:
    """``message`` naming its key by the full ``prefix`` path, once.

    A settings class may already name its own table (``validate(self, "vision.")``); when it
    is loaded as ``admin.vision`` the message must read ``admin.vision.x``, not
    ``admin.vision.vision.x``.
    """
    parts = prefix.rstrip(".").split(".")
    for i in range(len(parts)):
        tail = ".".join(parts[i:]) + "."
        if message.startswith(tail):
            return prefix + message[len(tail) :]
    return prefix + message


def to_mapping(obj: Any) -> dict[str, Any]:
    """The dataclass as plain TOML-writable data (None values are left out, tuples become lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if value is None:
            continue
        if dataclasses.is_dataclass(value):
            value = to_mapping(value)
        elif isinstance(value, tuple):
            value = [to_mapping(v) if dataclasses.is_dataclass(v) else v for v in value]
        out[f.name] = value
    return out


def read_toml(path: str | Path, what: str = "configuration file") -> dict[str, Any]:
    """The TOML file ``path`` as a dict; a missing file or bad TOML raises :class:`ConfigError`
    naming the file (``what`` it is meant to be) and, for bad TOML, where."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: a folder, not a {what}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not text (a {what} is TOML)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def load_toml(path: str | Path, cls: type[T], table: str | None = None) -> T:
    """Read ``path`` (TOML) into ``cls``; ``table`` selects a sub-table such as ``"model"``."""
    data = read_toml(path)
    if table is not None:
        data = data.get(table, {})
        return from_mapping(cls, data, prefix=table + ".")
    return from_mapping(cls, data)


def dump_toml(mapping: Mapping[str, Any]) -> str:
    """TOML text for a mapping of plain data."""
    return tomli_w.dumps(dict(mapping))
