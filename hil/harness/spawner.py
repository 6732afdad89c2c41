"""The run's processes: one config file and one process per service, or one per process group.

Each service is started as ``python -m services.NAME --config OUT/config/NAME.json`` (a group
as ``python -m services.group NAME=CONFIG ...``, ``shared/group.py``) in its own session group,
so a terminal's Ctrl-C reaches only the launcher, which then stops them in order; each child
asks the kernel for SIGTERM if the launcher dies (``HIL_PARENT_PID``, ``PR_SET_PDEATHSIG``).
Logs go to ``OUT/logs/NAME.log``. Services are Zenoh peers that connect to the run's router.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from hil.harness.options import ROS2_OBSERVER, RunError, RunOptions
from hil.harness.roster import Roster
from hil.harness.run_dir import log_tail
from hil.harness.scenario import Scenario, member_config, normalize_groups
from shared.bus import BusConfig
from shared.config import to_mapping
from shared.names import SERVICES, SHARED_SERVICES
from shared.protocol import AuvState
from shared.runtime import RuntimeConfig, write_service_config

SINGLE_THREADED_MATH = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Set to 1 in every service process unless the user's environment sets them: the services'
matrices are a few rows (Kalman, MPC, the plant's 6 DOF), where BLAS threads never pay, and a
run has a dozen processes on a couple of cores, each with a BLAS pool of one thread per core
(docs/performance.md, "Settings tried")."""


def child_env(extra: dict[str, str]) -> dict[str, str]:
    """The environment of a service process: ours, ``extra``, the launcher's pid, and
    :data:`SINGLE_THREADED_MATH` unless set."""
    env = dict(os.environ)
    env.update(extra)
    env["HIL_PARENT_PID"] = str(os.getpid())
    env.setdefault("PYTHONUNBUFFERED", "1")
    for name in SINGLE_THREADED_MATH:
        env.setdefault(name, "1")
    return env


def check_groups(
    sc: Scenario, opts: RunOptions, supervised: Callable[[str], bool]
) -> tuple[tuple[str, ...], ...]:
    """The run's process groups (options, else scenario), checked against the rest of the
    launch: no external service and no service with service faults in a group, and no groups
    under --secure. Raises :class:`RunError` naming the conflict."""
    given = opts.groups if opts.groups is not None else sc.processes.groups
    try:
        groups = normalize_groups(given)
    except ValueError as exc:
        raise RunError(f"process groups: {exc}") from None
    if groups and opts.secure:
        # One session per group would need one certificate with the union of its members'
        # rights (shared.group.member_keys); until such group identities exist, refuse.
        raise RunError(
            "process groups cannot be used with --secure yet: each identity's certificate "
            "grants one service's rights (docs/security.md)"
        )
    if opts.ros2 and opts.secure:
        raise RunError(
            "--ros2 cannot be used with --secure yet: the bridge would need an identity of "
            "its own in the run's access policy (docs/ros2.md)"
        )
    for name in opts.ros2_front:
        if supervised(name):
            raise RunError(
                f"{name} has service faults (kill/restart), but with --ros2 it is the ROS 2 "
                "bridge, which the fault layer cannot restart as the project's service"
            )
    for g in groups:
        ext = [n for n in g if n in opts.external or n in opts.ros2_front]
        if ext:
            raise RunError(
                f"{', '.join(ext)} cannot be both external and in a group (the ROS 2 bridge in "
                "front of a node counts as external)"
            )
        faulted = [n for n in g if supervised(n)]
        if faulted:  # killing one member would kill the whole group's process
            raise RunError(
                f"{', '.join(faulted)} has service faults (kill/restart): it needs a "
                "process of its own, not a group"
            )
    return groups


def member_groups(
    groups: tuple[tuple[str, ...], ...], roster: Roster
) -> tuple[tuple[str, ...], ...]:
    """The process groups of a run as member names (hil/harness/roster.py). One vehicle: the
    service names themselves. A fleet: a group of every service is the whole fleet in one
    process; any other group is made once for each vehicle, with the shared ship (when it is
    in the group) in the first vehicle's."""
    if not roster.is_fleet:
        return groups
    out: list[tuple[str, ...]] = []
    for g in groups:
        if set(g) == set(SERVICES):
            out.append(roster.names)
            continue
        for i, v in enumerate(roster.vehicles):
            names = [roster.name_of(v, s) for s in g if s not in SHARED_SERVICES]
            if i == 0:
                names = [s for s in g if s in SHARED_SERVICES] + names
            if len(names) > 1:
                out.append(tuple(names))
    return tuple(out)


def group_label(group: tuple[str, ...], roster: Roster) -> str:
    """A group's name in its log file: ``a+b`` of its members, ``all`` for a whole fleet,
    the vehicle's id for all of one vehicle's services."""
    if roster.is_fleet and set(group) == set(roster.names):
        return "all"
    vehicles = {roster.member(n).vehicle for n in group}
    if roster.is_fleet and len(vehicles) == 1 and len(group) > 3:
        return vehicles.pop()
    return "+".join(group)


def lease_s(sc: Scenario) -> float:
    """The Zenoh link lease of the run's sessions: as long as the lockstep stall limit, so
    that a service that is only slow keeps its links (and what is queued for it)."""
    return min(max(sc.stall_timeout_s, 0.5), 3600.0)


class Spawner:
    """Writes the services' configs and starts, watches and stops their processes.

    Parameters
    ----------
    sc, opts : Scenario, RunOptions
        The run.
    groups : tuple of tuple of str
        Process groups (:func:`check_groups`).
    identity : callable, optional
        ``identity(bus, name)``: ``bus`` as identity ``name`` (a secure run's certificate and
        policy, :func:`hil.trust.secure.identity_bus`); by default ``bus`` unchanged.
    """

    def __init__(
        self,
        sc: Scenario,
        opts: RunOptions,
        groups: tuple[tuple[str, ...], ...],
        identity: Callable[[BusConfig, str], BusConfig] | None = None,
        roster: Roster | None = None,
    ) -> None:
        self.sc = sc
        self.opts = opts
        self.roster = roster or Roster.single(opts.vehicle)
        self.groups = member_groups(groups, self.roster)
        self.identity = identity or (lambda bus, _name: bus)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.locator = ""
        # The run's keys for every child (hil/trust/run_keys.py), set by the launcher: in the
        # environment, never in the config files that tools read.
        self.extra_env: dict[str, str] = {}

    # -- configs ------------------------------------------------------------------------------
    def service_bus(self, name: str) -> BusConfig:
        """Services are Zenoh peers: they reach the router, learn of each other from it and
        connect to each other directly, so data goes one hop. (As clients every message went
        through the router: twice the latency, and ~130 us of the launcher's CPU per message
        forwarded; docs/performance.md.) Each listens on a free loopback port."""
        roster = self.roster
        member = roster.member(name) if name in roster.names else None
        bus = BusConfig(
            prefix=self.opts.prefix,
            vehicle=self.opts.vehicle if member is None else member.vehicle,
            mode="peer",
            connect=(self.locator,),
            listen=("tcp/127.0.0.1:0",),
            lease_s=lease_s(self.sc),
            fleet=roster.shared_id if roster.is_fleet else "",
        )
        return self.identity(bus, name)

    def service_config(self, name: str) -> Any:
        m = self.roster.member(name)
        journal = (self.opts.out_dir / "offload").resolve()
        return member_config(self.sc, m.service, m.vehicle, journal)

    def faults_of(self, name: str) -> Any:
        """The fault section ``name`` applies: a fleet vehicle's own on top of the
        scenario's (docs/fleet.md), the scenario's for the shared ship and one vehicle."""
        if not self.roster.is_fleet or name not in self.roster.names:
            return self.sc.faults
        m = self.roster.member(name)
        if m.service in SHARED_SERVICES:
            return self.sc.faults
        return self.sc.for_vehicle(m.vehicle).faults

    def restart_config(self, name: str, last_pose: AuvState | None) -> Any:
        """The config of a restarted service: the plant resumes from ``last_pose``, the last
        pose recorded (the vehicle does not jump back to its start; it restarts at rest)."""
        cfg = self.service_config(name)
        if name != "plant" or last_pose is None:
            return cfg
        yaw_deg = math.degrees(math.atan2(math.sin(last_pose.psi_rad), math.cos(last_pose.psi_rad)))
        return replace(cfg, start_x_m=last_pose.x_m, start_y_m=last_pose.y_m, start_yaw_deg=yaw_deg)

    def _write_config(self, path: Path, name: str, service: Any, runtime: RuntimeConfig) -> None:
        bus = self.service_bus(name)
        write_service_config(path, service, bus, runtime, to_mapping(self.faults_of(name)))

    # -- processes ----------------------------------------------------------------------------
    def _popen(self, args: Sequence[str], log_path: Path, mode: str) -> subprocess.Popen[bytes]:
        logf = open(log_path, mode)  # noqa: SIM115 - owned by the child
        proc = subprocess.Popen(
            [self.opts.python, "-m", *args],
            stdout=logf,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=child_env({**self.opts.service_env, **self.extra_env}),
            start_new_session=True,  # Ctrl-C reaches the launcher, which stops them in order
        )
        logf.close()
        return proc

    def spawn_all(self, locator: str, epoch: float) -> None:
        """Write every service's config and start each one that is neither external nor in a
        group, then each group."""
        self.locator = locator
        cfg_dir = self.opts.out_dir / "config"
        log_dir = self.opts.out_dir / "logs"
        cfg_dir.mkdir(parents=True, exist_ok=True)
        log_dir.mkdir(parents=True, exist_ok=True)
        runtime = RuntimeConfig(
            clock=self.sc.clock, dt_s=self.sc.dt_s, epoch_monotonic=epoch, seed=self.sc.seed
        )
        for m in self.roster.members:
            name = m.name
            path = cfg_dir / f"{name}.json"
            self._write_config(path, name, self.service_config(name), runtime)
            if name in self.opts.external or any(name in g for g in self.groups):
                continue
            if name in self.opts.ros2_front:
                self._spawn_ros2(name, ["--front", name], cfg_dir, log_dir, runtime)
                continue
            self.procs[name] = self._popen(
                [f"services.{m.service}", "--config", str(path)], log_dir / f"{name}.log", "wb"
            )
        for group in self.groups:
            self._spawn_group(group, cfg_dir, log_dir)
        if self.opts.ros2_observer:
            self._spawn_ros2(ROS2_OBSERVER, [], cfg_dir, log_dir, runtime)

    def _spawn_ros2(
        self, name: str, front: list[str], cfg_dir: Path, log_dir: Path, runtime: RuntimeConfig
    ) -> None:
        """The ROS 2 bridge (services/ros2) as ``name``, with its own config file
        (``config/ros2-NAME.json``; ``config/NAME.json`` keeps the project's service config,
        as for an external device)."""
        from services.ros2.config import Ros2Config

        path = cfg_dir / f"ros2-{name}.json"
        self._write_config(path, name, Ros2Config(), runtime)
        self.procs[name] = self._popen(
            ["services.ros2", *front, "--config", str(path)], log_dir / f"{name}.log", "wb"
        )

    def _spawn_group(self, group: tuple[str, ...], cfg_dir: Path, log_dir: Path) -> None:
        """One process for the services of ``group`` (shared/group.py), from the config files
        written for each; its log is logs/group-A+B.log, linked from each member's log name.
        (Not under --secure: :func:`check_groups` refuses that combination.)"""
        label = group_label(group, self.roster)
        log_path = log_dir / f"group-{label}.log"
        for name in group:
            link = log_dir / f"{name}.log"
            link.unlink(missing_ok=True)
            link.symlink_to(log_path.name)
        members = [f"{n}={cfg_dir / f'{n}.json'}" for n in group]
        proc = self._popen(["services.group", *members], log_path, "wb")
        for name in group:
            self.procs[name] = proc

    def respawn(
        self, name: str, service: Any, runtime: RuntimeConfig, n_restart: int
    ) -> subprocess.Popen[bytes]:
        """Start ``name`` again with its own restart config (``config/NAME.restartN.json``);
        its log goes on in ``logs/NAME.log``."""
        path = self.opts.out_dir / "config" / f"{name}.restart{n_restart}.json"
        self._write_config(path, name, service, runtime)
        self.procs[name] = proc = self._popen(
            [f"services.{name}", "--config", str(path)],
            self.opts.out_dir / "logs" / f"{name}.log",
            "ab",
        )
        return proc

    def dead(self, down: Collection[str] = ()) -> list[str]:
        """``"NAME (exit code N)"`` of each process that has exited, but those in ``down``
        (taken down on purpose)."""
        return [
            f"{name} (exit code {p.returncode})"
            for name, p in self.procs.items()
            if p.poll() is not None and name not in down
        ]

    def raise_if_dead(self, when: str, down: Collection[str] = ()) -> None:
        """Name a process that has exited ``when`` (e.g. "while starting"), with its last log
        lines."""
        dead = self.dead(down)
        if dead:
            name = dead[0].split(" ")[0]
            raise RunError(f"service {dead[0]} died {when}:\n{log_tail(self.opts.out_dir, name)}")

    def is_running(self, name: str) -> bool:
        p = self.procs.get(name)
        return p is not None and p.poll() is None

    def kill(self, name: str) -> None:
        """SIGKILL ``name``'s process and reap it (see :meth:`is_running` first)."""
        p = self.procs[name]
        p.kill()
        p.wait(timeout=5.0)

    def stop_all(self) -> None:
        """SIGTERM to every process, SIGKILL to those still running 5 s later."""
        for p in self.procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for p in self.procs.values():
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5.0)
