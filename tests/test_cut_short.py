"""A run cut short (signal, stall, a missing device, a truncated series) says so: metrics.json
with "complete": false and the reason, run.json marked finished, a non-zero exit (issue 12)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hil.results.document import completeness
from hil.results.series import Series
from tests.conftest import scenario

REPO = Path(__file__).resolve().parent.parent


def test_a_truncated_series_is_incomplete() -> None:
    sc = scenario("nominal", duration_s=45.0)
    short = Series({"t_s": np.arange(0.0, 14.9, 0.05)})
    ok, why = completeness(sc, short)
    assert not ok and "14.85" in why and "45" in why
    full = Series({"t_s": np.arange(0.0, 45.0 + 1e-9, 0.05)})
    assert completeness(sc, full) == (True, "")


def _read(path: Path) -> dict[str, object]:
    data = json.loads(path.read_text())
    assert isinstance(data, dict)
    return data


@pytest.mark.multiproc
def test_sigterm_leaves_metrics_marked_incomplete(tmp_path: Path, no_orphans: None) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", "nominal", "--duration", "60", "--out", str(out)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 90
        # Wait until the clock runs: the services have written their configs and logs.
        while time.monotonic() < deadline and not (out / "logs" / "modem.log").exists():
            time.sleep(0.1)
        time.sleep(2.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, err
    assert "Traceback" not in err
    m = _read(out / "metrics.json")
    assert m["complete"] is False and "SIGTERM" in str(m["reason"])
    info = _read(out / "run.json")
    assert info["finished"] is True and info["complete"] is False and info["pid"] is None


@pytest.mark.multiproc
def test_a_device_that_never_comes_leaves_metrics_marked_incomplete(
    tmp_path: Path, no_orphans: None
) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "run", "nominal", "--external", "localizer",
         "--clock", "lockstep", "--wait", "1", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 1 and "gave up" in proc.stderr
    m = _read(out / "metrics.json")
    assert m["complete"] is False and "localizer" in str(m["reason"])
    assert _read(out / "run.json")["finished"] is True


@pytest.mark.multiproc
def test_a_run_cut_short_keeps_its_untrusted_counts(tmp_path: Path, no_orphans: None) -> None:
    """Forged dones refused during a run that SIGTERM then cuts short: metrics.json says
    ``complete: false`` and still counts them, with each service's rejects (issue 21)."""
    import zenoh

    from shared.bus import BusConfig, zenoh_config
    from shared.protocol import TOPICS, Done, done_key

    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", "nominal", "--duration", "60", "--out", str(out)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    forged = Done(
        seq=3, t_s=0.15, tick=3, n_topics=1,
        topic_ids=np.array([TOPICS["auv_truth"].id], np.uint32),
        put_counts=np.array([4], np.uint32),
    ).encode()  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not (out / "run.json").exists():
            time.sleep(0.1)
        locator = str(_read(out / "run.json")["locator"])
        cfg = BusConfig(mode="client", connect=(locator,))
        s = zenoh.open(zenoh_config(cfg))
        ticking = threading.Event()
        sub = s.declare_subscriber(TOPICS["tick"].key("hil", "auv1"), lambda _s: ticking.set())
        try:
            assert ticking.wait(90), "the clock never started"
            sub.undeclare()
            for _ in range(3):
                s.put(done_key("hil", "auv1", "plant"), forged)
            time.sleep(0.5)
        finally:
            s.close()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, err
    m = _read(out / "metrics.json")
    assert m["complete"] is False and "SIGTERM" in str(m["reason"])
    u = m["untrusted"]
    assert isinstance(u, dict)
    # The plant's four readers and the harness refused each of the three.
    assert u.get("done/plant", 0) == 3 * 5, u
    assert m["untrusted_total"] == sum(u.values())
    services = m["services"]
    assert isinstance(services, list) and len(services) == 7
    plant_readers = [s for s in services if s["name"] in ("acquisition", "localizer")]
    assert all(s["reject_reasons"].get("unattributed", 0) == 3 for s in plant_readers), services
    assert "faults" in m


def test_only_the_first_stop_signal_raises() -> None:
    from hil.commands.run import Terminated, _StopOnce

    stop = _StopOnce()
    with pytest.raises(Terminated):
        stop(signal.SIGTERM, None)
    stop(signal.SIGINT, None)  # the clean-up is on its way: not cut short
    stop(signal.SIGTERM, None)
    with pytest.raises(KeyboardInterrupt) as exc:
        _StopOnce()(signal.SIGINT, None)
    assert not isinstance(exc.value, Terminated)


def test_a_bus_closes_its_session_when_an_undeclare_is_cut_short() -> None:
    from shared.bus import Bus, BusConfig

    bus = Bus(BusConfig(mode="peer", listen=("tcp/127.0.0.1:0",)), "cut")
    bus.subscribe_direct(bus.key("test/cut"), "cut", lambda tag, payload: None)

    class Interrupted:
        def undeclare(self) -> None:
            raise KeyboardInterrupt

    bus._subs.insert(0, Interrupted())
    with pytest.raises(KeyboardInterrupt):
        bus.close()
    assert bus.session.is_closed()


@pytest.mark.multiproc
@pytest.mark.parametrize("delay_s", [0.0, 0.6, 1.2, 1.6, 2.0, 2.6])
def test_ctrl_c_then_sigterm_at_any_moment_ends_the_run(
    tmp_path: Path, no_orphans: None, delay_s: float
) -> None:
    """A cluster sweep interrupted sends its runs SIGINT and, as the worker dies, SIGTERM. A
    second signal in the middle of the clean-up used to skip the router's close, and its
    callback thread then held `hil run` at exit for ever (found with the runs of a cluster
    sweep still alive an hour later). The delays, from the run's first line, span start-up,
    the run (0.5 s) and its end."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", "nominal", "--duration", "5", "--group", "all",
         "--quiet", "--out", str(out)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert proc.stderr is not None
        first = proc.stderr.readline()  # printed once the command's handlers are in place
        assert first.startswith("hil run: nominal"), first
        time.sleep(delay_s)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)  # liveness only: it exits, or it hangs
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
            pytest.fail(f"hil run did not exit after SIGINT and SIGTERM at {delay_s} s")
    assert "Traceback" not in err, err
    # 130 / 143: stopped by the signal; 0, or killed by it: the run had ended and the process
    # was already exiting (Python's handlers gone) when it came.
    assert proc.returncode in (0, 130, 143, -signal.SIGINT, -signal.SIGTERM), (
        proc.returncode, err)
