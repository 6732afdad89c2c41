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
import math
import reprlib
import types
from collections.abc import Mapping
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range.

    One error may stand for several (``errors``, each a ConfigError of its own): loading
    reports every problem it finds in a file, not only the first.
    """

    def __init__(
        self, where: str, key: str, reason: str, errors: list[ConfigError] | None = None
    ) -> None:
        self.where = where
        self.key = key
        self.reason = reason
        self.errors: list[ConfigError] = errors if errors and len(errors) > 1 else [self]
        loc = f"{where}: " if where else ""
        if len(self.errors) > 1:
            lines = "\n".join(f"  {e.key + ': ' if e.key else ''}{e.reason}" for e in self.errors)
            super().__init__(f"{loc}{len(self.errors)} errors:\n{lines}")
        else:
            super().__init__(f"{loc}{key + ': ' if key else ''}{reason}")

    @classmethod
    def combine(cls, errors: list[ConfigError]) -> ConfigError:
        """One error standing for all of ``errors`` (flattened; at least one)."""
        flat = [e for err in errors for e in err.errors]
        if len(flat) == 1:
            return flat[0]
        first = flat[0]
        return cls(first.where, first.key, first.reason, flat)


_SHOW = reprlib.Repr()
_SHOW.maxstring = 60
_SHOW.maxother = 60
_SHOW.maxlevel = 2


def _show(value: Any) -> str:
    """A short repr for error messages: a huge or deeply nested value must not be printed
    whole (a YAML alias bomb expands to billions of items)."""
    return _SHOW.repr(value)


# While :func:`from_mapping` builds a dataclass, ``require`` collects its failures here
# instead of raising at the first, so that one message lists every range error of a section.
_COLLECTING: ContextVar[list[str] | None] = ContextVar("_COLLECTING", default=None)


def _convert(tp: Any, value: Any, where: str, key: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(where, key, f"must be one of {list(allowed)}, got {_show(value)}")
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
        raise ConfigError(where, key, "; ".join(errors) or f"unexpected value {_show(value)}")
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
            raise ConfigError(where, key, f"must be true or false, got {_show(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(where, key, f"must be an integer, got {_show(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(where, key, f"must be a number, got {_show(value)}")
        if not math.isfinite(value):
            raise ConfigError(where, key, f"must be finite, got {_show(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(where, key, f"must be a string, got {_show(value)}")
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
    errors: list[ConfigError] = []
    unknown = [k for k in data if k not in fields]
    if unknown:
        shown = [_show(k) if not isinstance(k, str) else k for k in unknown]
        dotted = ", ".join(f"{prefix}.{k}" if prefix else k for k in sorted(shown))
        errors.append(
            ConfigError(where, dotted, f"unknown key (known: {', '.join(sorted(fields))})")
        )
    kwargs = {}
    for name, value in data.items():
        if name not in fields:
            continue
        key = f"{prefix}.{name}" if prefix else name
        try:
            kwargs[name] = _convert(hints[name], value, where, key)
        except ConfigError as exc:
            errors.append(exc)
    if errors:
        # The range checks of the fields that did convert (the others at their defaults):
        # one message then lists every problem of the file.
        try:
            _construct(cls, kwargs, where, prefix)
        except ConfigError as exc:
            errors.append(exc)
        raise ConfigError.combine(errors)
    return _construct(cls, kwargs, where, prefix)


def _construct(cls: type[T], kwargs: dict[str, Any], where: str, prefix: str) -> T:
    """``cls(**kwargs)``, reporting every failed ``require`` of its ``__post_init__``."""
    token = _COLLECTING.set([])
    failure: Exception | None = None
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except Exception as exc:  # reported below; a later check may trip over an earlier one
        failure = exc
    finally:
        collected = _COLLECTING.get() or []
        _COLLECTING.reset(token)
    if collected:
        raise ConfigError.combine([ConfigError(where, prefix, r) for r in collected])
    if failure is not None:
        if not isinstance(failure, ValueError | TypeError):
            raise failure
        raise ConfigError(where, prefix, str(failure)) from failure
    return obj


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
    """Read a YAML (or, for ``.json``, JSON) mapping from ``path`` with errors that name the
    file, within the limits of :mod:`shared.safe_yaml` (size, aliases, depth, string keys;
    numbers as YAML 1.2 reads them)."""
    from shared.safe_yaml import ConfigTextError, parse_config_text, read_config_file

    p = Path(path)
    try:
        text = read_config_file(p)
        data = parse_config_text(text, json_syntax=p.suffix == ".json")
    except FileNotFoundError:
        raise ConfigError(str(p), "", "file not found") from None
    except IsADirectoryError:
        raise ConfigError(str(p), "", "is a directory, not a file") from None
    except OSError as exc:
        raise ConfigError(str(p), "", f"cannot read: {exc.strerror}") from exc
    except ConfigTextError as exc:
        raise ConfigError(str(p), "", str(exc)) from None
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(str(p), "", f"top level must be a mapping, got {type(data).__name__}")
    return data


def require(cond: bool, field: str, reason: str) -> None:
    """Raise :class:`ValueError` naming ``field`` unless ``cond`` (for ``__post_init__``)."""
    if not cond:
        collecting = _COLLECTING.get()
        if collecting is None:
            raise ValueError(f"{field}: {reason}")
        collecting.append(f"{field}: {reason}")


__all__ = ["ConfigError", "from_mapping", "load_yaml", "require", "to_mapping"]
