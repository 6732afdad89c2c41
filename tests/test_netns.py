"""Separate hosts: router and harness in one network namespace, two services and an external
device in others, joined by veth pairs the test makes itself (hil/harness/netns.py), realtime and
``--secure`` (listening beyond loopback turns it on): every link is mutual TLS with a key set
the test enrols (`hil keys init --host` for each namespace's address), and each identity may
put only its own outputs.

The namespaces' 10.213.0.0/24 addresses exist only on those veths and are gone when the test
ends, even on failure (the lab is a context manager). `hil run` listens on the hub's address
as docs/bringup.md tells a lab to; the localizer and the controller run in host 0 (peers that
listen on their own address), the reference device (examples/external_daq.py, acquisition,
truth geometry) in host 1. The loop must close across the namespaces.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.harness.netns import NetnsLab, unavailable
from tests.bringup_util import DEVICE, hil_cmd, wait_run_json
from tests.deploy_util import deployment

pytestmark = pytest.mark.multiproc

REMOTE = ("localizer", "controller")


def test_loop_closes_across_network_namespaces(tmp_path: Path, no_orphans: None) -> None:
    why = unavailable()
    if why is not None:
        pytest.skip(f"cannot make network namespaces here: {why}")
    out = tmp_path / "run"
    keys = tmp_path / "keys"
    with NetnsLab("t13", 2) as lab:
        hosts = [lab.hub_addr, lab.addr(0), lab.addr(1)]
        made = subprocess.run(
            hil_cmd("keys", "init", str(keys), *(a for h in hosts for a in ("--host", h))),
            capture_output=True, text=True, timeout=120, check=False,
        )
        assert made.returncode == 0, made.stderr
        router = f"tls/{lab.hub_addr}:7447"  # a port of the test's own namespace
        with deployment(tmp_path / "logs", router, {}) as dep:
            launcher = dep.start(
                "hil",
                prefix_cmd=lab.prefix(lab.hub),
                cmd=hil_cmd("run", "nominal", "--external", "acquisition," + ",".join(REMOTE),
                            "--clock", "realtime", "--duration", "15", "--wait", "120",
                            "--listen", router, "--keys", str(keys), "--out", str(out)),
            )
            wait_run_json(out, launcher, timeout=120.0)
            for name in REMOTE:
                dep.start(
                    name,
                    prefix_cmd=lab.prefix(lab.hosts[0]),
                    cmd=[sys.executable, "-m", f"services.{name}", "--mode", "peer",
                         "--connect", router, "--listen", f"tls/{lab.addr(0)}:0",
                         "--clock", "realtime", "--keys", str(keys)],
                )
            dep.start(
                "device",
                prefix_cmd=lab.prefix(lab.hosts[1]),
                cmd=[sys.executable, str(DEVICE), "--connect", router, "--geometry", "truth",
                     "--keys", str(keys), "--name", "acquisition"],
            )
            deadline = time.monotonic() + 240.0
            while launcher.poll() is None:
                assert time.monotonic() < deadline, dep.logs_tail()
                time.sleep(0.2)
            assert launcher.returncode == 0, dep.logs_tail()
            for name in REMOTE:
                assert dep.procs[name].poll() is None, dep.logs_tail()  # they outlive the run
            # The reference device leaves when the harness withdraws its run token.
            assert dep.procs["device"].wait(timeout=60) == 0, dep.logs_tail()
    m = json.loads((out / "metrics.json").read_text())
    print(f"netns run: t_a_s={m['t_a_s']} t_b_s={m['t_b_s']} "
          f"time_in_cone_frac={m['time_in_cone_frac']:.3f} loc_rmse_m={m['loc_rmse_m']}")
    assert m["clock"] == "realtime"
    assert m["secure"] is True
    assert m["t_a_s"] is not None and m["t_a_s"] < 12.0, m  # the AUV reached the cone
    assert m["time_in_cone_frac"] > 0.15, m
    assert m["loc_rmse_m"] is not None and m["loc_rmse_m"] < 0.5, m
    by = {s["name"]: s for s in m["services"]}
    for name in (*REMOTE, "acquisition"):
        assert by[name]["external"] is True
        assert by[name]["received"] > 100 or name == "acquisition", by[name]
        assert by[name]["published"] > 100, by[name]  # answered status across namespaces
