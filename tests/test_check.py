"""`hil check`: PASS on the emulated service and on the example device, FAIL with the right reason
on a device that sends the wrong shape, the wrong rate or a sequence gap; plus `hil record` and
`hil monitor` against a live run. Real processes, real Zenoh on 127.0.0.1.
"""

from __future__ import annotations

import json
import signal
import subprocess
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from hil.bringup.form import Expect, check_buffers, check_topic, clock_mode
from hil.observe.mcap import ENCODING
from shared.bus import BusConfig, session_locators, zenoh_config
from shared.protocol import TOPICS, AcqBuffer, ClockTick, ThrustCommand, decode
from tests.bringup_util import REPO, device, hil_cmd, start_hil, stop, wait_run_json, wait_text

multiproc = pytest.mark.multiproc


@pytest.fixture
def router() -> Iterator[str]:
    """A bare Zenoh router on a free loopback port (no run): devices and checks meet there."""
    cfg = BusConfig(mode="router", listen=("tcp/127.0.0.1:0",))
    session = zenoh.open(zenoh_config(cfg))
    try:
        yield next(loc for loc in session_locators(session) if "127.0.0.1" in loc)
    finally:
        session.close()


# Wall-clock rates on a loaded 2-core machine: a free-running 20 Hz device was measured at
# 23.98 Hz over 3 s (late timers catching up), outside the default +-10 %. What such a machine
# still meets is +-40 %; a device at half the rate (10 Hz, 50 % off) still fails it.
LOADED_TOLERANCE = ("--tolerance", "0.4")


def _lines(text: str, word: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.startswith(word)]


@multiproc
def test_check_example_device_and_faulty_ones(tmp_path: Path, router: str) -> None:
    cases = {
        "good": [],
        "shape": ["--bad-shape"],
        "rate": ["--rate", "10"],
        "gap": ["--skip-seq", "20"],
    }
    with ExitStack() as stack:
        for name, extra in cases.items():
            stack.enter_context(
                device(
                    "--connect",
                    router,
                    "--vehicle",
                    name,
                    "--free-run",
                    *extra,
                    log=tmp_path / f"dev-{name}.log",
                )
            )
        checks = {}
        for name in [*cases, "nobody"]:
            log = open(tmp_path / f"check-{name}.log", "wb")  # noqa: SIM115 - closed below
            stack.callback(log.close)
            checks[name] = subprocess.Popen(
                hil_cmd(
                    "check",
                    "acquisition",
                    "--connect",
                    router,
                    "--vehicle",
                    name,
                    "--for",
                    "3",
                    *LOADED_TOLERANCE,
                ),
                cwd=REPO,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        codes = {name: p.wait(timeout=90) for name, p in checks.items()}
    out = {name: (tmp_path / f"check-{name}.log").read_text() for name in checks}

    assert codes["good"] == 0, out["good"]
    assert not _lines(out["good"], "FAIL")
    assert "PASS  acq/buffer shape" in out["good"]

    assert codes["shape"] == 1
    fails = _lines(out["shape"], "FAIL")
    assert any("acq/buffer shape" in f and "are 4 x 400, expected 4 x 500" in f for f in fails)
    assert "PASS  acq/buffer rate" in out["shape"] and "PASS  acq/buffer seq" in out["shape"]

    assert codes["rate"] == 1
    fails = _lines(out["rate"], "FAIL")
    assert len(fails) == 1 and "acq/buffer rate" in fails[0] and "nominal 20 Hz" in fails[0]
    assert float(fails[0].split("rate")[1].split()[0]) < 15.0  # it measured about 10 Hz

    assert codes["gap"] == 1
    fails = _lines(out["gap"], "FAIL")
    assert len(fails) == 1 and "acq/buffer seq" in fails[0] and "gap" in fails[0], out["gap"]
    assert "PASS  acq/buffer windows" in out["gap"]  # the lost block's window is skipped too

    assert codes["nobody"] == 1
    assert "FAIL  alive" in out["nobody"] and "no message in" in out["nobody"]


@multiproc
def test_check_emulated_services_record_and_monitor(tmp_path: Path, no_orphans: None) -> None:
    out = tmp_path / "run"
    log = tmp_path / "hil.log"
    launcher = start_hil(
        "run", "nominal", "--clock", "realtime", "--duration", "120", "--out", str(out), log=log
    )
    try:
        wait_run_json(out, launcher)
        wait_text(log, "(realtime)", 60.0, launcher)
        mcap_file = tmp_path / "live.mcap"
        procs = {}
        with ExitStack() as stack:
            for name, args in {
                "acquisition": [
                    "check",
                    "acquisition",
                    "--run",
                    str(out),
                    "--for",
                    "3",
                    *LOADED_TOLERANCE,
                ],
                "localizer": [
                    "check",
                    "localizer",
                    "--run",
                    str(out),
                    "--for",
                    "3",
                    *LOADED_TOLERANCE,
                ],
                "record": ["record", str(mcap_file), "--run", str(out), "--for", "2"],
            }.items():
                f = open(tmp_path / f"{name}.log", "wb")  # noqa: SIM115 - closed below
                stack.callback(f.close)
                procs[name] = subprocess.Popen(
                    hil_cmd(*args), cwd=REPO, stdout=f, stderr=subprocess.STDOUT
                )
            codes = {n: p.wait(timeout=90) for n, p in procs.items()}
        assert launcher.poll() is None, log.read_text()  # the run went on all along
        launcher.send_signal(signal.SIGINT)  # Ctrl-C: the launcher stops every service
        assert launcher.wait(timeout=60) == 130, log.read_text()
    finally:
        stop(launcher)
    text = {n: (tmp_path / f"{n}.log").read_text() for n in procs}
    assert codes["acquisition"] == 0, text["acquisition"]
    for what in (
        "alive",
        "status",
        "acq/buffer decode",
        "acq/buffer rate",
        "acq/buffer seq",
        "acq/buffer time",
        "acq/buffer shape",
        "acq/buffer sample rate",
        "acq/buffer windows",
        "acq/buffer clock",
    ):
        assert f"PASS  {what}" in text["acquisition"], text["acquisition"]
    assert codes["localizer"] == 0, text["localizer"]  # generic: its declared output loc/fix
    assert "PASS  loc/fix rate" in text["localizer"] and "PASS  loc/fix seq" in text["localizer"]

    assert codes["record"] == 0, text["record"]
    with open(mcap_file, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        buf_ch = topics["hil/auv1/acq/buffer"]
        assert buf_ch.message_encoding == ENCODING
        schema = summary.schemas[buf_ch.schema_id]
        assert schema.name == "hil.AcqBuffer" and schema.encoding == ENCODING
        assert b"n_channels" in schema.data
        seqs = []
        for _schema, channel, msg in reader.iter_messages(topics=["hil/auv1/acq/buffer"]):
            b = decode(msg.data, AcqBuffer)  # the recorded bytes are the wire bytes
            assert msg.publish_time == round(b.t_s * 1e9)
            assert msg.log_time > 1.6e18  # Unix ns
            assert channel.topic.endswith("acq/buffer")
            seqs.append(b.seq)
        # 2 s of a 20 Hz stream: how many depends on the machine's load (no wall-clock
        # assertion); that they are consecutive does not.
        assert len(seqs) >= 5 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def _items(times: list[float], msgs: list[bytes]) -> list[tuple[float, bytes]]:
    return list(zip(times, msgs, strict=True))


def test_check_functions_on_synthetic_streams() -> None:
    topic = TOPICS["buffer"]
    samples = np.zeros((4, 500), np.float32)
    bufs = [
        AcqBuffer(seq=i + 1, t_s=(i + 1) * 0.05, t0_s=i * 0.05, samples=samples) for i in range(40)
    ]
    wall = [10.0 + 0.05 * i for i in range(40)]
    checks, good = check_topic(topic, _items(wall, [b.encode() for b in bufs]), "realtime", 2, 0.1)
    assert all(c.ok for c in checks), [c.line() for c in checks]
    assert all(c.ok for c in check_buffers(good, Expect()))
    # The same stream in lockstep, arriving in a burst: the rate is taken from simulated time.
    burst = [1.0 + 1e-4 * i for i in range(40)]
    checks, _ = check_topic(topic, _items(burst, [b.encode() for b in bufs]), "lockstep", 2, 0.1)
    rate = next(c for c in checks if c.what.endswith("rate"))
    assert rate.ok and "simulated time" in rate.reason
    # A corrupted message is a decode failure with its reason.
    bad = bytearray(bufs[3].encode())
    bad[0:2] = b"XX"
    msgs = [b.encode() for b in bufs]
    msgs[3] = bytes(bad)
    checks, _ = check_topic(topic, _items(wall, msgs), "realtime", 2, 0.1)
    dec = next(c for c in checks if c.what.endswith("decode"))
    assert dec.ok is False and "bad magic" in dec.reason
    # Lockstep ticks are told from realtime beacons by their spacing in simulated time.
    lock = [(0.01 * k, ClockTick(seq=k, t_s=0.05 * k, tick=k).encode()) for k in range(5)]
    assert clock_mode(lock)[0] == "lockstep"
    beacons = [(5.0 + k, ClockTick(seq=k, t_s=1.0 * k, tick=k).encode()) for k in range(3)]
    mode, epoch = clock_mode(beacons)
    assert mode == "realtime" and epoch == pytest.approx(5.0)
    assert json.dumps([c.line() for c in checks])  # every line is printable text


def test_thrust_rate_is_an_upper_bound() -> None:
    """A controller commands on each valid fix (docs/contracts/controller.md): fewer commands
    than periods pass the rate check, more than one a period fail it."""
    topic = TOPICS["thrust"]

    def rate(period_s: float) -> tuple[bool | None, str]:
        cmds = [ThrustCommand(seq=i + 1, t_s=period_s * (i + 1)) for i in range(40)]
        items = _items([c.t_s for c in cmds], [c.encode() for c in cmds])
        checks, _ = check_topic(topic, items, "lockstep", 2, 0.1)
        line = next(c for c in checks if c.what.endswith("rate"))
        return line.ok, line.reason

    assert rate(0.2)[0] is True and "at most 20 Hz" in rate(0.2)[1]  # every fourth period
    assert rate(0.05)[0] is True
    assert rate(0.02)[0] is False  # 50 Hz: more than one command a period
