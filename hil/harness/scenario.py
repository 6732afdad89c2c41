"""Scenarios: one YAML file configures every service of a run, validated strictly on load.

A scenario's top-level keys are those of :class:`Scenario`; each service section takes exactly
the fields of that service's config dataclass (``services/<name>/service.py``). Unknown keys,
wrong types and out-of-range values stop the run with the file, the dotted key and the reason.
The built-in scenarios are the YAML files in ``hil/scenarios/`` (data, no code);
:func:`apply_cli` applies the command line's overrides.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from services.acquisition.service import AcquisitionConfig
from services.controller.service import ControllerConfig
from services.localizer.service import LocalizerServiceConfig
from services.modem.offload import OffloadConfig
from services.modem.service import ModemConfig
from services.modem.slots import MediumSlots
from services.plant.service import PlantConfig
from services.ship.service import ShipConfig
from services.ship_modem.service import ShipModemConfig
from shared.config import ConfigError, from_mapping, load_yaml, require
from shared.faults import FaultSpec
from shared.names import SERVICES, SHARED_SERVICES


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
        names = [n.strip() for n in g if n.strip()]
        if names == ["all"]:
            names = list(SERVICES)
        elif names == ["vehicle"]:  # one vehicle's own services; the shared ship apart
            names = [n for n in SERVICES if n not in SHARED_SERVICES]
        unknown = [n for n in names if n not in SERVICES]
        if unknown:
            raise ValueError(
                f"unknown service {', '.join(unknown)} in a group; one of {', '.join(SERVICES)}"
                " (or all, or vehicle)"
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


VEHICLE_SECTIONS = ("plant", "acquisition", "localizer", "controller", "modem", "offload", "faults")
"""The sections a fleet's vehicle entry may set (docs/fleet.md): merged key by key over the
scenario's top-level sections of the same name."""

_ID_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-")


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle of a fleet: its id (a key chunk) and its own sections, complete (the
    loader merges each entry over the scenario's top-level sections)."""

    id: str = "auv1"
    plant: PlantConfig = field(default_factory=PlantConfig)
    acquisition: AcquisitionConfig = field(default_factory=AcquisitionConfig)
    localizer: LocalizerServiceConfig = field(default_factory=LocalizerServiceConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    modem: ModemConfig = field(default_factory=ModemConfig)
    offload: OffloadConfig = field(default_factory=OffloadConfig)
    faults: FaultSpec = field(default_factory=FaultSpec)

    def __post_init__(self) -> None:
        require(
            bool(self.id) and set(self.id) <= _ID_CHARS,
            "id",
            f"{self.id!r}: letters, digits, _ and - only (it is a key chunk and a file name)",
        )


@dataclass(frozen=True)
class FleetConfig:
    """How a fleet shares the ship (docs/fleet.md): the shared id of the ship's and the
    clock's keys, the optical receiver's time slots and the separation the metrics judge by."""

    shared_id: str = "fleet"
    optical_slot_s: float = 0.5
    separation_limit_m: float = 1.0

    def __post_init__(self) -> None:
        require(
            bool(self.shared_id) and set(self.shared_id) <= _ID_CHARS,
            "shared_id",
            "letters, digits, _ and - only",
        )
        require(self.optical_slot_s > 0, "optical_slot_s", "must be > 0 s")
        require(self.separation_limit_m >= 0, "separation_limit_m", "must be >= 0 m")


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
    # A fleet (docs/fleet.md): two or more vehicles around the one ship; empty: one vehicle,
    # configured by the sections above. One entry: a one-vehicle run under that entry's id.
    vehicles: tuple[VehicleSpec, ...] = ()
    fleet: FleetConfig = field(default_factory=FleetConfig)

    def __post_init__(self) -> None:
        self._check_fleet()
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

    def _check_fleet(self) -> None:
        ids = [v.id for v in self.vehicles]
        twice = sorted({i for i in ids if ids.count(i) > 1})
        require(not twice, "vehicles", f"vehicle id {', '.join(twice)} given more than once")
        if len(ids) < 2:
            return
        require(
            self.fleet.shared_id not in ids,
            "fleet.shared_id",
            f"{self.fleet.shared_id!r} is also a vehicle id: the ship's keys need their own",
        )
        require(
            not self.faults.services,
            "faults.services",
            "service faults (kill/restart) are not supported in a fleet yet (docs/fleet.md)",
        )
        require(
            not self.processes.groups,
            "processes.groups",
            "a fleet's process layout is given on the command line (hil run --group vehicle"
            " or --group all)",
        )
        for v in self.vehicles:
            require(
                not v.faults.services,
                f"vehicles.{v.id}.faults.services",
                "service faults (kill/restart) are not supported in a fleet yet (docs/fleet.md)",
            )
            ch = v.acquisition.channel
            require(
                abs(ch.n_samples / ch.fs_hz - self.dt_s) < 1e-9,
                f"vehicles.{v.id}.acquisition.channel",
                "one buffer (n_samples / fs_hz) must last one control period (dt_s)",
            )
            require(
                v.modem.offload == OffloadConfig(),
                f"vehicles.{v.id}.modem.offload",
                "set the offload in the vehicle's `offload` section",
            )

    @property
    def is_fleet(self) -> bool:
        """Two or more vehicles (docs/fleet.md)."""
        return len(self.vehicles) >= 2

    @property
    def vehicle_ids(self) -> tuple[str, ...]:
        """The fleet's vehicle ids, in the scenario's order (empty for one vehicle)."""
        return tuple(v.id for v in self.vehicles) if self.is_fleet else ()

    def for_vehicle(self, vehicle: str) -> Scenario:
        """The one-vehicle scenario of fleet member ``vehicle``: its own sections, the
        scenario's faults with the vehicle's on top (a vehicle's entry wins per topic),
        the rest shared."""
        spec = next((v for v in self.vehicles if v.id == vehicle), None)
        if spec is None:
            raise KeyError(f"no vehicle {vehicle!r} in scenario {self.name!r}")
        faults = replace(
            self.faults,
            topics={**self.faults.topics, **spec.faults.topics},
            rules=(*self.faults.rules, *spec.faults.rules),
        )
        return replace(
            self,
            plant=spec.plant,
            acquisition=spec.acquisition,
            localizer=spec.localizer,
            controller=spec.controller,
            modem=spec.modem,
            offload=spec.offload,
            faults=faults,
            vehicles=(),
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


def member_config(sc: Scenario, service: str, vehicle: str, journal_dir: Path | None) -> Any:
    """The config of ``service`` of fleet member ``vehicle`` (the ship's for the shared ship):
    the vehicle's sections, its own offload journal folder ``journal_dir/VEHICLE``, and for
    the two modems its place in the shared media's slots (docs/fleet.md). In a one-vehicle
    scenario, :func:`service_config`."""
    if not sc.is_fleet:
        return service_config(sc, service, journal_dir)
    if service in SHARED_SERVICES:
        return getattr(sc, service)
    cfg = service_config(
        sc.for_vehicle(vehicle), service, None if journal_dir is None else journal_dir / vehicle
    )
    if service in ("modem", "ship_modem"):
        ids = sc.vehicle_ids
        slots = MediumSlots(
            count=len(ids), index=ids.index(vehicle), optical_slot_s=sc.fleet.optical_slot_s
        )
        cfg = replace(cfg, slots=slots)
    return cfg


BUILTIN = (
    "nominal",
    "fleet4",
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
    data = merge_vehicles(load_yaml(path), str(path))
    return from_mapping(Scenario, data, where=str(path))


def _merged(base: Any, over: Any) -> Any:
    """``over`` merged key by key over ``base`` (mappings recursively, anything else replaced)."""
    if isinstance(base, Mapping) and isinstance(over, Mapping):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merged(base[k], v) if k in base else v
        return out
    return over


def merge_vehicles(data: Mapping[str, Any], where: str) -> Mapping[str, Any]:
    """A scenario mapping with each ``vehicles`` entry completed from the top-level sections
    (:data:`VEHICLE_SECTIONS`, the entry's keys winning); a one-entry list is folded into
    the top level (a one-vehicle run under that id). Entries must be mappings with an ``id``.

    Raises
    ------
    ConfigError
        Naming the file, the entry and the reason.
    """
    entries = data.get("vehicles")
    if entries is None or (isinstance(entries, list | tuple) and not entries):
        return data  # none (an empty list is what a one-vehicle scenario.json holds)
    if not isinstance(entries, list | tuple):
        raise ConfigError(where, "vehicles", "must be a list of vehicle entries")
    merged = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, Mapping) or not isinstance(entry.get("id"), str):
            raise ConfigError(where, f"vehicles[{i}]", "must be a mapping with an `id`")
        unknown = sorted(set(entry) - {"id", *VEHICLE_SECTIONS})
        if unknown:
            raise ConfigError(
                where,
                f"vehicles[{i}].{unknown[0]}",
                f"not a vehicle section; one of id, {', '.join(VEHICLE_SECTIONS)}",
            )
        # Top-level faults stay the scenario's (they apply to every vehicle and the ship):
        # an entry's faults are its own only (Scenario.for_vehicle adds them up).
        full = {"id": entry["id"]}
        for sec in VEHICLE_SECTIONS:
            base = {} if sec == "faults" else (data.get(sec) or {})
            full[sec] = _merged(base, entry.get(sec) or {})
        merged.append(full)
    out = dict(data)
    if len(merged) == 1:
        only = merged[0]
        for sec in VEHICLE_SECTIONS:
            if sec == "faults":
                out[sec] = _merged(data.get("faults") or {}, only["faults"])
            else:
                out[sec] = only[sec]
        out["vehicles"] = [only]
        return out
    out["vehicles"] = merged
    return out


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
        changes["vehicles"] = tuple(
            replace(v, controller=replace(v.controller, law=controller)) for v in sc.vehicles
        )
    if clock is not None:
        changes["clock"] = clock
    if seed is not None:
        changes["seed"] = seed
    if duration is not None:
        changes["duration_s"] = duration
    return replace(sc, **changes) if changes else sc
