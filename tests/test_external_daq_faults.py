"""examples/external_daq.py's fault switches, each diagnosed by name by the acquisition check.

The device's own publishing code runs (``Device.publish``, with its Zenoh publisher replaced by
a list), in its ``fixed`` geometry: the ship at a fixed place in the AUV's body frame, the AUV
still at the origin. The payloads are decoded as the wire format and judged by
``hil.bringup.meaning.check_acquisition`` against that truth.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from hil.bringup.meaning import Observed, check_acquisition
from hil.harness.scenario import Scenario
from shared.protocol import AcqBuffer, AuvState, BeaconParams, Message, ShipState, decode

DEVICE = Path(__file__).resolve().parent.parent / "examples" / "external_daq.py"
REL_X, REL_Y, DEPTH = 6.0, -2.5, 3.8
N_BUF = 30


def load_device() -> ModuleType:
    spec = importlib.util.spec_from_file_location("external_daq", DEVICE)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Pub:
    def __init__(self) -> None:
        self.payloads: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.payloads.append(payload)


def device_buffers(*switches: str, int16: bool = False) -> list[AcqBuffer]:
    mod = load_device()
    argv = ["--geometry", "fixed", "--rel-x", str(REL_X), "--rel-y", str(REL_Y)]
    argv += ["--depth", str(DEPTH), *switches] + (["--int16"] if int16 else [])
    args = mod.parse_args(argv)
    dev: Any = object.__new__(mod.Device)  # its state without a Zenoh session
    dev.args, dev.geom, dev.rng = args, mod.Geometry(args), np.random.default_rng(args.seed)
    dev.n, dev.window_s, dev.seq, dev.put_count = args.samples, args.samples / args.fs, 0, 0
    dev.counts = {"published": 0, "skipped": 0, "lost": 0}
    dev.pub = _Pub()
    for k in range(N_BUF):
        assert dev.publish(k * dev.window_s)
    return [decode(p, AcqBuffer) for p in dev.pub.payloads]


def observed(bufs: list[AcqBuffer]) -> Observed:
    t = np.arange(0.0, (N_BUF + 1) * 0.05 + 1e-9, 0.005)
    ship = np.column_stack([t, np.full_like(t, REL_X), np.full_like(t, REL_Y)])
    auv = np.column_stack([t, *([np.zeros_like(t)] * 6)])
    msgs: dict[str, list[Message]] = {
        "ship_truth": [
            ShipState(seq=1, t_s=t[-1], x_m=REL_X, y_m=REL_Y, n_track=len(t), track=ship)
        ],
        "auv_truth": [AuvState(seq=1, t_s=t[-1], depth_m=DEPTH, n_track=len(t), track=auv)],
        "beacon": [BeaconParams(seq=1, t_s=0.0, freq_hz=100.0, amplitude=1.0, phase0_rad=0.0)],
        "buffer": list(bufs),
    }
    return Observed(msgs, Scenario())


def lines(*switches: str, int16: bool = False) -> dict[str, str]:
    checks = check_acquisition(observed(device_buffers(*switches, int16=int16)))
    return {c.what: c.line() for c in checks}


@pytest.mark.parametrize("int16", [False, True])
def test_the_correct_device_passes(int16: bool) -> None:
    got = lines(int16=int16)
    assert all(v.startswith("PASS") for v in got.values()), got
    assert (
        "time stamps +0.000 ms" in got["acq time offset"] or "-0.000 ms" in got["acq time offset"]
    )


@pytest.mark.parametrize(
    "switches,what,words",
    [
        (("--swap", "1,2"), "acq wiring", "channels 1 and 2 swapped: bearings mirrored in x"),
        (("--swap", "3,4"), "acq wiring", "channels 3 and 4 swapped: bearings mirrored in y"),
        (("--invert", "3"), "acq wiring", "channel 3 inverted (polarity)"),
        (("--invert", "2"), "acq wiring", "channel 2 inverted (polarity)"),
        (("--time-offset", "0.002"), "acq time offset", "time stamps +2.00"),
        (("--time-offset", "-0.0015"), "acq time offset", "time stamps -1.50"),
        (("--gain-error", "0.5"), "acq level", "0.5 x what `gain` declares"),
    ],
)
def test_each_fault_switch_is_diagnosed_by_name(
    switches: tuple[str, ...], what: str, words: str
) -> None:
    got = lines(*switches)
    assert got[what].startswith("FAIL"), got
    assert words in got[what], got[what]
    others = {k: v for k, v in got.items() if k not in (what, "acq bearing vs truth")}
    assert all(v.startswith("PASS") for v in others.values()), others


def test_the_device_follows_the_contracts_amplitude() -> None:
    """Its level matches the signal model (d^(-kappa/2)), not just its own idea of it."""
    got = lines()
    levels = got["acq level"].split("model ")[1].split(" dB")[0]
    assert all(abs(float(v)) < 0.2 for v in levels.split(", ")), levels
