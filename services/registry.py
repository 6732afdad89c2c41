"""The Service class of each name in :data:`shared.names.SERVICES`, found in
``services/<name>/service.py``: one registry for the launcher, process groups and the checks,
so a new service joins all of them by being named in ``SERVICES``."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from shared.names import SERVICES

if TYPE_CHECKING:
    from shared.runtime import Service


def service_class(name: str) -> type[Service[Any]]:
    """The Service subclass of ``services/<name>/service.py`` (KeyError for an unknown name)."""
    from shared.runtime import Service  # the runtime only for who runs or inspects a class

    if name not in SERVICES:
        raise KeyError(f"unknown service {name!r}; one of {', '.join(SERVICES)}")
    mod = importlib.import_module(f"services.{name}.service")
    for obj in vars(mod).values():
        if isinstance(obj, type) and issubclass(obj, Service) and name == obj.NAME:
            return obj
    raise KeyError(f"services/{name}/service.py declares no Service named {name!r}")


def service_classes() -> dict[str, type[Service[Any]]]:
    """Every service's class, in the order of :data:`shared.names.SERVICES`."""
    return {name: service_class(name) for name in SERVICES}


WIRING_FIELDS = ("INPUTS", "OUTPUTS", "SAME_TICK", "PREV_TICK")
"""The class attributes that say how a service is wired (topics in and out, whose dones it
waits for)."""


def service_wiring(name: str) -> dict[str, tuple[str, ...]]:
    """``INPUTS``, ``OUTPUTS``, ``SAME_TICK`` and ``PREV_TICK`` of ``name``'s Service class,
    read from its source without importing it (so that the security policy, ``hil keys``, does
    not load the numerics every service core imports). The attributes are literal tuples; one
    that is not (or a class not found) is taken from the imported class instead."""
    import ast
    from pathlib import Path

    if name not in SERVICES:
        raise KeyError(f"unknown service {name!r}; one of {', '.join(SERVICES)}")
    path = Path(__file__).resolve().parent / name / "service.py"
    out: dict[str, tuple[str, ...]] = {}
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if not isinstance(node, ast.ClassDef):
            continue
        attrs: dict[str, ast.expr] = {}
        for stmt in node.body:
            if isinstance(stmt, ast.Assign) and len(stmt.targets) == 1:
                target = stmt.targets[0]
                if isinstance(target, ast.Name):
                    attrs[target.id] = stmt.value
        named = attrs.get("NAME")
        if not (isinstance(named, ast.Constant) and named.value == name):
            continue
        try:
            for f in WIRING_FIELDS:
                value = ast.literal_eval(attrs[f]) if f in attrs else ()
                if not (isinstance(value, tuple) and all(isinstance(v, str) for v in value)):
                    raise ValueError(f)
                out[f] = value
        except ValueError:
            break  # not literal: ask the class itself
        return out
    cls = service_class(name)
    return {f: tuple(getattr(cls, f)) for f in WIRING_FIELDS}
