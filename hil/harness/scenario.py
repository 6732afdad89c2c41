"""Scenarios: one YAML file configures every service of a run, validated strictly on load.

A scenario's top-level keys are those of :class:`Scenario`; each service section takes exactly
the fields of that service's config dataclass (``services/<name>/service.py``). Unknown keys,
wrong types and out-of-range values stop the run with the file, the dotted key and the reason.
The built-in scenarios are the YAML files in ``hil/scenarios/`` (data, no code);
:func:`apply_cli` applies the command line's overrides.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from services.acquisition.service import AcquisitionConfig
from services.controller.service import ControllerConfig
from services.localizer.service import LocalizerServiceConfig
from services.modem.offload import OffloadConfig
from services.modem.service import ModemConfig
from services.plant.service import PlantConfig
from services.ship.service import ShipConfig
from services.ship_modem.service import ShipModemConfig
from shared.config import ConfigError, from_mapping, load_yaml, require
from shared.faults import FaultSpec
from shared.names import SERVICES


@dataclass(frozen=True)
class MetricsConfig:
    """Which part of the run the RMSE is taken over (Section IV: "a given interval")."""

    rmse_from_s: float = 0.0
    rmse_to_s: float | None = None


def normalize_groups(groups: Sequence[Sequence[str]]) -> tuple[tuple[str, ...], ...]:
    """Process groups as given (``[["acquisition", "localizer", "controller"]]``, ``[["all"]]``)
    -> validated tuples of service names in :data:`SERVICES` order; one-member groups dropped
    (a service alone is its own process anyway).

    Raises
    ------
    ValueError
        On an unknown name or a service in two groups.
    """
    out: list[tuple[str, ...]] = []
    seen: set[str] = set()
    for g in groups:
        names = list(SERVICES) if list(g) == ["all"] else [n.strip() for n in g if n.strip()]
        unknown = [n for n in names if n not in SERVICES]
        if unknown:
            raise ValueError(
                f"unknown service {', '.join(unknown)} in a group; one of {', '.join(SERVICES)}"
                " (or all)"
            )
        twice = sorted(seen.intersection(names)) + sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"{', '.join(dict.fromkeys(twice))} in more than one group")
        seen.update(names)
        if len(names) > 1:
            out.append(tuple(n for n in SERVICES if n in names))
    return tuple(out)


@dataclass(frozen=True)
class ProcessesConfig:
    """How the services map onto processes (``docs/architecture.md``, process groups).

    ``groups``: each list of services runs in one process, linked in memory
    (``shared/group.py``); ``[all]`` puts all of them in one. Every other service runs in its own
    process (the default: one process per service).
    """

    groups: tuple[tuple[str, ...], ...] = ()

    def __post_init__(self) -> None:
        try:
            normalize_groups(self.groups)
        except ValueError as exc:
            require(False, "groups", str(exc))


@dataclass(frozen=True)
class Scenario:
    """Everything one run needs; see ``hil/scenarios/*.yaml`` for annotated examples."""

    name: str = "custom"
    description: str = ""
    duration_s: float = 100.0
    seed: int = 1
    dt_s: float = 0.05
    clock: Literal["lockstep", "realtime"] = "lockstep"
    # Lockstep: an alive service that sends no done for this long stops the run (a slow one
    # is waited for, a dead one stops it at once; docs/architecture.md).
    stall_timeout_s: float = 60.0
    ship: ShipConfig = field(default_factory=ShipConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    acquisition: AcquisitionConfig = field(default_factory=AcquisitionConfig)
    localizer: LocalizerServiceConfig = field(default_factory=LocalizerServiceConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    modem: ModemConfig = field(default_factory=ModemConfig)
    offload: OffloadConfig = field(default_factory=OffloadConfig)  # both modems' (issue 14)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    faults: FaultSpec = field(default_factory=FaultSpec)  # docs/faults.md
    processes: ProcessesConfig = field(default_factory=ProcessesConfig)

    def __post_init__(self) -> None:
        require(0 < self.duration_s <= 86400, "duration_s", "must be in (0, 86400] s")
        require(self.seed >= 0, "seed", "must be >= 0")
        require(abs(self.dt_s - 0.05) < 1e-12 or self.dt_s > 0, "dt_s", "must be > 0")
        ch = self.acquisition.channel
        window = ch.n_samples / ch.fs_hz
        require(
            abs(window - self.dt_s) < 1e-9,
            "dt_s",
            f"the control period must equal one buffer (n_samples / fs_hz = {window} s)",
        )
        require(self.stall_timeout_s > 0, "stall_timeout_s", "must be > 0")
        require(
            self.duration_s >= self.dt_s,
            "duration_s",
            f"must be at least one period ({self.dt_s} s)",
        )
        require(
            self.modem.offload == OffloadConfig(),
            "modem.offload",
            "set the offload in the scenario's top-level `offload` section",
        )

    @property
    def disturbance_t_s(self) -> float | None:
        """Start of the first disturbance impulse, for the restore-time metric."""
        ds = self.plant.disturbances
        return min(d.t_s for d in ds) if ds else None

    def with_overrides(self, **changes: Any) -> Scenario:
        return replace(self, **changes)


def service_config(sc: Scenario, name: str, journal_dir: Path | None = None) -> Any:
    """The config of service ``name`` in ``sc``: its section, and for the two modems the
    top-level ``offload`` section (with ``journal_dir`` filled in when it is empty)."""
    if name not in ("modem", "ship_modem"):
        return getattr(sc, name)
    off = sc.offload
    if journal_dir is not None and not off.journal_dir and off.enabled:
        off = replace(off, journal_dir=str(journal_dir))
    if name == "modem":
        return replace(sc.modem, offload=off)
    return ShipModemConfig(offload=off)


BUILTIN = (
    "nominal",
    "disturbance",
    "offload",
    "faults_drop",
    "faults_latency",
    "faults_bursts",
    "faults_restart",
    "faults_mixed",
)


def builtin_path(name: str) -> Path:
    """Path of a built-in scenario file shipped in ``hil/scenarios``."""
    return Path(str(resources.files("hil") / "scenarios" / f"{name}.yaml"))


def load_scenario(ref: str) -> Scenario:
    """Load a scenario from a YAML path or the name of a built-in one.

    Raises
    ------
    ConfigError
        Naming the file, the dotted key and the reason.
    """
    path = Path(ref)
    if not path.suffix and not path.is_file():
        if ref not in BUILTIN:
            raise ConfigError(
                ref, "", f"no such file, and not a built-in scenario ({', '.join(BUILTIN)})"
            )
        path = builtin_path(ref)
    data = load_yaml(path)
    return from_mapping(Scenario, data, where=str(path))


def apply_cli(
    sc: Scenario,
    controller: Literal["pd", "mpc"] | None,
    clock: Literal["lockstep", "realtime"] | None,
    seed: int | None,
    duration: float | None,
) -> Scenario:
    """Scenario with the command-line overrides applied (validated again)."""
    changes: dict[str, Any] = {}
    if controller is not None:
        changes["controller"] = replace(sc.controller, law=controller)
    if clock is not None:
        changes["clock"] = clock
    if seed is not None:
        changes["seed"] = seed
    if duration is not None:
        changes["duration_s"] = duration
    return replace(sc, **changes) if changes else sc
