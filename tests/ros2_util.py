"""ROS 2 isolation for the bridge's tests: a ROS_DOMAIN_ID of their own, on this host only.

Each test takes a domain that no other test of this machine holds (a lock file per domain,
held for the test) and in which no other ROS 2 participant answers (probed), and its
processes run with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: parallel tests and other ROS
users never meet them.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

PROBE = """
import time, rclpy
from rclpy.node import Node
rclpy.init()
n = Node("hil_domain_probe")
end = time.monotonic() + 1.0
while time.monotonic() < end:
    rclpy.spin_once(n, timeout_sec=0.1)
print(len([x for x in n.get_node_names() if x != "hil_domain_probe"]))
rclpy.try_shutdown()
"""


def ros_env(domain: int) -> dict[str, str]:
    """This process's environment with ``domain`` and the localhost discovery range."""
    return {
        **os.environ,
        "ROS_DOMAIN_ID": str(domain),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "PYTHONUNBUFFERED": "1",
    }


def _others_in(domain: int) -> int:
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env=ros_env(domain), capture_output=True, text=True,
        timeout=60, check=True,
    )  # fmt: skip
    return int(out.stdout.strip().splitlines()[-1])


@contextlib.contextmanager
def own_domain() -> Iterator[int]:
    """A ROS domain id in 1..100 held by this test (see the module docstring)."""
    start = (os.getpid() * 7) % 100
    for i in range(100):
        domain = (start + i) % 100 + 1
        lock = Path(tempfile.gettempdir()) / f"hil-test-ros-domain-{domain}.lock"
        f = open(lock, "w")  # noqa: SIM115 - held until the test ends
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        try:
            if _others_in(domain) == 0:
                yield domain
                return
        finally:
            f.close()  # releases the lock
    raise RuntimeError("no free ROS_DOMAIN_ID in 1..100 on this machine")
