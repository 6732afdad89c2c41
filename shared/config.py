"""Strict loading of frozen, typed configuration dataclasses.

Every service and the harness describe their configuration as a frozen dataclass whose fields
are typed with plain types (``float``, ``int``, ``bool``, ``str``, ``tuple[float, ...]``,
``tuple[tuple[float, float], ...]``, ``Literal[...]``, ``X | None`` or another such dataclass).
:func:`from_mapping` builds one from a parsed YAML/JSON mapping and refuses, with a message that
names the file and the dotted key, anything it does not know or cannot convert. Range checks
live in each dataclass's ``__post_init__`` and raise :class:`ValueError`; they are reported the
same way.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range."""

    def __init__(self, where: str, key: str, reason: str) -> None:
        self.where = where
        self.key = key
        self.reason = reason
        loc = f"{where}: " if where else ""
        super().__init__(f"{loc}{key or '<root>'}: {reason}")


def _convert(tp: Any, value: Any, where: str, key: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(where, key, f"must be one of {list(allowed)}, got {value!r}")
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, where, key)
            except ConfigError as exc:
                errors.append(exc.reason)
        raise ConfigError(where, key, "; ".join(errors) or f"unexpected value {value!r}")
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, Mapping):
            raise ConfigError(where, key, f"must be a mapping, got {type(value).__name__}")
        return from_mapping(tp, value, where=where, prefix=key)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(where, key, f"must be a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, where, f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(where, key, f"must have {len(args)} items, got {len(value)}")
        return tuple(
            _convert(a, v, where, f"{key}[{i}]")
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin is dict:
        kt, vt = get_args(tp)
        if not isinstance(value, Mapping):
            raise ConfigError(where, key, f"must be a mapping, got {type(value).__name__}")
        return {
            _convert(kt, k, where, f"{key}.{k}"): _convert(vt, v, where, f"{key}.{k}")
            for k, v in value.items()
        }
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(where, key, f"must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(where, key, f"must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(where, key, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(where, key, f"must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(where, key, f"must be a string, got {value!r}")
        return value
    raise ConfigError(where, key, f"unsupported field type {tp!r}")


def from_mapping(cls: type[T], data: Mapping[str, Any], where: str = "", prefix: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``data``, refusing unknown keys.

    Parameters
    ----------
    cls : type
        A dataclass type; missing keys take the field defaults.
    data : Mapping
        Parsed configuration.
    where : str
        Where the data came from (a file path), used in error messages.
    prefix : str
        Dotted key of ``data`` inside the file, used in error messages.

    Raises
    ------
    ConfigError
        Naming ``where``, the dotted key and the reason.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(where, prefix, f"must be a mapping, got {type(data).__name__}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        dotted = ", ".join(f"{prefix}.{k}" if prefix else str(k) for k in unknown)
        raise ConfigError(where, dotted, f"unknown key (known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        kwargs[name] = _convert(hints[name], value, where, key)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(where, prefix, str(exc)) from exc


def to_mapping(obj: Any) -> Any:
    """Turn a config dataclass (nested) into plain JSON/YAML-able data."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_mapping(v) for k, v in obj.items()}
    return obj


def load_yaml(path: str | Path) -> Mapping[str, Any]:
    """Read a YAML mapping from ``path`` with errors that name the file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(str(p), "", "file not found") from None
    except OSError as exc:
        raise ConfigError(str(p), "", f"cannot read: {exc.strerror}") from exc
    if p.suffix == ".json":
        # YAML 1.1 would read JSON's 1e-06 as a string; JSON files get the JSON parser.
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise ConfigError(str(p), "", f"not valid JSON: {exc}") from exc
    else:
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(str(p), "", f"not valid YAML: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(str(p), "", f"top level must be a mapping, got {type(data).__name__}")
    return data


def require(cond: bool, field: str, reason: str) -> None:
    """Raise :class:`ValueError` naming ``field`` unless ``cond`` (for ``__post_init__``)."""
    if not cond:
        raise ValueError(f"{field}: {reason}")


__all__ = ["ConfigError", "from_mapping", "load_yaml", "require", "to_mapping"]
