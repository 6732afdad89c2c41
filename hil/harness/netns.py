"""Separate network stacks on one machine: Linux network namespaces joined by veth pairs.

A :class:`NetnsLab` makes a hub namespace with a bridge (``10.213.0.1/24``) and N host
namespaces, each joined to the bridge by a veth pair whose ends are created directly inside
the namespaces (nothing is added to the machine's own network stack). Host i has
``10.213.0.(i+2)``. The 10.213.0.0/24 addresses exist only on those veths and the bridge, and
:meth:`NetnsLab.close` deletes the namespaces (and with them every veth) on every exit path.
Used by the separate-hosts test and by ``hil bench`` (``hop_netns_us_*``). Needs root and
``ip`` (iproute2); :func:`unavailable` says why a lab cannot be made.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence

SUBNET = "10.213.0"
"""The /24 used inside the lab's namespaces only."""


def unavailable() -> str | None:
    """None when namespaces can be made here, else the reason."""
    if shutil.which("ip") is None:
        return "`ip` (iproute2) is not installed"
    if os.geteuid() != 0:
        return "making network namespaces needs root"
    probe = f"hil-probe-{os.getpid()}"
    res = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True,
                         check=False)
    if res.returncode != 0:
        return f"`ip netns add` failed: {res.stderr.strip() or res.returncode}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, check=False)
    return None


def _ip(*args: str) -> None:
    res = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip()}")


class NetnsLab:
    """A hub and ``n_hosts`` hosts (see the module docstring); a context manager."""

    def __init__(self, tag: str, n_hosts: int) -> None:
        if not 1 <= n_hosts <= 20:
            raise ValueError("n_hosts must be in [1, 20]")
        base = f"hil-{tag}-{os.getpid()}"
        self.hub = f"{base}-hub"
        self.hosts = [f"{base}-h{i}" for i in range(n_hosts)]
        self._made: list[str] = []
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    @property
    def hub_addr(self) -> str:
        return f"{SUBNET}.1"

    def addr(self, i: int) -> str:
        """Address of host ``i``."""
        return f"{SUBNET}.{i + 2}"

    def _build(self) -> None:
        for ns in (self.hub, *self.hosts):
            _ip("netns", "add", ns)
            self._made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.hub, "addr", "add", f"{self.hub_addr}/24", "dev", "br0")
        _ip("-n", self.hub, "link", "set", "br0", "up")
        for i, ns in enumerate(self.hosts):
            port = f"v{i}"
            _ip("-n", self.hub, "link", "add", port, "type", "veth", "peer", "name", "eth0",
                "netns", ns)
            _ip("-n", self.hub, "link", "set", port, "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{self.addr(i)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def prefix(self, ns: str) -> list[str]:
        """Command prefix that runs a program inside namespace ``ns``."""
        return ["ip", "netns", "exec", ns]

    def close(self) -> None:
        """Delete every namespace made (their veths and addresses go with them)."""
        for ns in reversed(self._made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)
        self._made.clear()

    def __enter__(self) -> NetnsLab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_in(lab: NetnsLab, ns: str, cmd: Sequence[str]) -> list[str]:
    """``cmd`` prefixed to run inside ``ns`` of ``lab``."""
    return [*lab.prefix(ns), *cmd]
