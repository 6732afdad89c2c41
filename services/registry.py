"""The Service class of each name in :data:`shared.names.SERVICES`, found in
``services/<name>/service.py``: one registry for the launcher, process groups and the checks,
so a new service joins all of them by being named in ``SERVICES``."""

from __future__ import annotations

import importlib
from typing import Any

from shared.names import SERVICES
from shared.runtime import Service


def service_class(name: str) -> type[Service[Any]]:
    """The Service subclass of ``services/<name>/service.py`` (KeyError for an unknown name)."""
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
