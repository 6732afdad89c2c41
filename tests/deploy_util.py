"""Helpers of the deployment tests: processes started the way compose.yaml starts them.

Each piece (the router, the clock master, every service) is a real process with
compose.yaml's environment (``x-service``), pointed at an endpoint the test chose; every
process is stopped (SIGTERM, then SIGKILL) when the test ends.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml
import zenoh

from shared.bus import BusConfig, zenoh_config
from shared.names import SERVICES
from shared.protocol import TOPICS, DecodeError, LinkStatus, decode
from tests.bringup_util import REPO, stop

PIECES = ("router", "clock", *SERVICES)


def compose_environment(secure: bool = False) -> dict[str, str]:
    """The environment compose.yaml gives every emulator container; without ``secure``, less
    its key folder (``HIL_KEYS``): these tests put the router on a Unix socket of their own,
    which TLS cannot run on (tests/test_secure_multiproc.py covers the secure router)."""
    doc = yaml.safe_load((REPO / "compose.yaml").read_text(encoding="utf-8"))
    env = {k: str(v) for k, v in doc["x-service"]["environment"].items()}
    if not secure:
        env.pop("HIL_KEYS", None)
    return env


def piece_command(name: str, endpoint: str) -> list[str]:
    if name == "router":
        return [sys.executable, "-m", "tests.zenoh_router", endpoint]
    return [sys.executable, "-m", f"services.{name}"]


class Deployment:
    """Processes started one by one, their logs in ``log_dir``; :meth:`close` stops them."""

    def __init__(self, log_dir: Path, endpoint: str, env: dict[str, str],
                 prefix_cmd: Sequence[str] = ()) -> None:
        self.log_dir = log_dir
        self.endpoint = endpoint
        self.env = {**os.environ, **env, "PYTHONUNBUFFERED": "1"}
        self.prefix_cmd = list(prefix_cmd)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, prefix_cmd: Sequence[str] | None = None,
              cmd: Sequence[str] | None = None) -> subprocess.Popen[bytes]:
        pre = self.prefix_cmd if prefix_cmd is None else list(prefix_cmd)
        with open(self.log_dir / f"{name}.log", "wb") as f:
            proc = subprocess.Popen(
                [*pre, *(cmd or piece_command(name, self.endpoint))],
                cwd=REPO, env=self.env, stdout=f, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def wait_log(self, name: str, text: str, timeout_s: float = 60.0) -> None:
        """Wait until ``name``'s log says ``text`` (AssertionError, with every log, if a piece
        died or ``timeout_s`` passed first)."""
        deadline = time.monotonic() + timeout_s
        while text not in self.log(name):
            assert time.monotonic() < deadline and not self.dead(), self.logs_tail()
            time.sleep(0.05)

    def dead(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def logs_tail(self, lines: int = 15) -> str:
        return "\n".join(
            f"--- {n} ---\n" + "\n".join(self.log(n).splitlines()[-lines:]) for n in self.procs
        )

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            stop(p)


@contextmanager
def deployment(log_dir: Path, endpoint: str, env: dict[str, str],
               prefix_cmd: Sequence[str] = ()) -> Iterator[Deployment]:
    dep = Deployment(log_dir, endpoint, env, prefix_cmd)
    try:
        yield dep
    finally:
        dep.close()


class LinkWatch:
    """A client of the router that watches ``modem/link`` and ``loc/fix``: the loop is closed
    when a link message says link_up (the AUV reached the cone on the localizer's fixes)."""

    def __init__(self, endpoint: str, prefix: str = "hil", vehicle: str = "auv1") -> None:
        cfg = BusConfig(prefix=prefix, vehicle=vehicle, mode="client", connect=(endpoint,))
        self.session = zenoh.open(zenoh_config(cfg))
        self.lock = threading.Lock()
        self.first_up_t_s: float | None = None
        self.links = 0
        self.valid_fixes = 0
        self._subs = [
            self.session.declare_subscriber(TOPICS["link"].key(prefix, vehicle), self._on_link),
            self.session.declare_subscriber(TOPICS["fix"].key(prefix, vehicle), self._on_fix),
        ]

    def _on_link(self, sample: zenoh.Sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), LinkStatus)
        except DecodeError:
            return
        with self.lock:
            self.links += 1
            if m.link_up and self.first_up_t_s is None:
                self.first_up_t_s = m.t_s

    def _on_fix(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            m: Any = decode(payload, TOPICS["fix"].message)
        except DecodeError:
            return
        if m.valid:
            with self.lock:
                self.valid_fixes += 1

    def wait_closed(self, timeout_s: float, dep: Deployment) -> float:
        """The run's time of the first link_up; AssertionError (with every log) otherwise."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.first_up_t_s is not None:
                    return self.first_up_t_s
            dead = dep.dead()
            if dead:
                raise AssertionError(f"exited: {dead}\n{dep.logs_tail()}")
            time.sleep(0.1)
        raise AssertionError(
            f"no link_up within {timeout_s:g} s ({self.links} link messages, "
            f"{self.valid_fixes} valid fixes)\n{dep.logs_tail()}"
        )

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()
