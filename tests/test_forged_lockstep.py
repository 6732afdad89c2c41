"""One plausible forged Done or Tick cannot derail a plain lockstep run (issue 21).

Without ``--secure`` every Done, Tick and control query of the run carries a MAC keyed by the
run's secret (docs/protocol.md, "Message authentication"). A forger, an outside Zenoh client of
the run's router, puts the forgeries that stalled every plain run before: a controller Done for
k+1 with its thrust count 5 ahead, right after the plant's Done(k), and a ClockTick k+1 right
after the ship's Done(k). Each run must complete with the clean run's series.csv byte for byte,
and metrics.json must count every forgery, at every receiver that refused it.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pytest
import zenoh

from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.results.document import write_results
from hil.trust.guard import count_lies
from shared.bus import BusConfig, zenoh_config
from shared.protocol import TOPICS, ClockTick, Done, decode, done_key
from shared.security import RunAuth, SecurityConfig, sender_key
from tests.conftest import CleanRun, scenario
from tests.test_untrusted import done as _done

REPO = Path(__file__).resolve().parent.parent
PREFIX, VEHICLE = "hil", "auv1"
DT = 0.05
FORGE_AT = (8, 16, 24)
"""The ticks after which the forger strikes (three forgeries per run)."""


@dataclass
class Forger:
    """An outside session that watches ``done/WATCH`` and, right after WATCH's Done(k) for
    each k in :data:`FORGE_AT`, puts ``forge(k)`` (key, payload)."""

    watch: str
    forge: Callable[[int], tuple[str, bytes]]
    security: SecurityConfig | None = None
    session: zenoh.Session | None = None
    sent: list[int] = field(default_factory=list)
    thrust_count: list[int] = field(default_factory=lambda: [0])
    lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self, locator: str) -> None:
        cfg = BusConfig(
            prefix=PREFIX, vehicle=VEHICLE, mode="client", connect=(locator,),
            security=self.security,
        )  # fmt: skip
        self.session = s = zenoh.open(zenoh_config(cfg))
        self._subs = [
            s.declare_subscriber(done_key(PREFIX, VEHICLE, self.watch), self._on_watched),
            s.declare_subscriber(done_key(PREFIX, VEHICLE, "controller"), self._on_controller),
        ]

    def _on_controller(self, sample: zenoh.Sample) -> None:
        d = decode(sample.payload.to_bytes(), Done)
        with self.lock:
            n = d.counts().get(TOPICS["thrust"].id, 0)
            self.thrust_count[0] = max(self.thrust_count[0], n)

    def _on_watched(self, sample: zenoh.Sample) -> None:
        k = decode(sample.payload.to_bytes(), Done).tick
        if k not in FORGE_AT or k in self.sent:
            return
        key, payload = self.forge(k)
        assert self.session is not None
        if payload:  # empty: ``forge`` has put it itself
            self.session.put(key, payload)
        self.sent.append(k)

    def close(self) -> None:
        if self.session is not None:
            self.session.close()


def controller_done_forger(security: SecurityConfig | None = None) -> Forger:
    """Right after the plant's Done(k): a controller Done(k+1) whose thrust count is what the
    controller will have put by then (one a tick) plus 5 that never come."""
    forger: Forger

    def forge(k: int) -> tuple[str, bytes]:
        with forger.lock:
            n = forger.thrust_count[0] + 2 + 5
        return done_key(PREFIX, VEHICLE, "controller"), _done(k + 1, [TOPICS["thrust"].id], [n])

    forger = Forger("plant", forge, security)
    return forger


def _run(out: Path, forger: Forger | None) -> dict[str, Any]:
    """One short plain lockstep run; metrics.json as written, series.csv beside it."""
    sc = scenario("nominal", duration_s=2.0)
    opts = RunOptions(out_dir=out, progress=False)
    if forger is not None:
        opts = replace(opts, on_ready=forger.start)
    try:
        rec = run_scenario(sc, opts)
    finally:
        if forger is not None:
            forger.close()
    write_results(sc, rec, out)
    doc = json.loads((out / "metrics.json").read_text())
    assert isinstance(doc, dict)
    return doc


@pytest.fixture
def clean(clean_nominal_2s: CleanRun) -> tuple[bytes, dict[str, Any]]:
    """``_run(out, None)``, run once for the session (conftest.py, ``clean_nominal_2s``)."""
    return clean_nominal_2s.series_csv, clean_nominal_2s.doc


@pytest.mark.multiproc
def test_a_forged_controller_done_for_the_next_tick_changes_nothing(
    clean: tuple[bytes, dict[str, Any]], tmp_path: Path, no_orphans: None
) -> None:
    forger = controller_done_forger()
    doc = _run(tmp_path, forger)
    assert forger.sent == list(FORGE_AT)
    assert doc["complete"] is True
    assert (tmp_path / "series.csv").read_bytes() == clean[0]
    u = doc["untrusted"]
    # Each forgery is refused by the controller's two readers: the plant and the harness.
    assert u.get("done/controller", 0) == 2 * len(FORGE_AT), u
    assert doc["untrusted_total"] == sum(u.values()) and "unauthenticated" not in doc
    assert clean[1]["untrusted_total"] == 0


@pytest.mark.multiproc
def test_a_forged_tick_after_the_ships_done_changes_nothing(
    clean: tuple[bytes, dict[str, Any]], tmp_path: Path, no_orphans: None
) -> None:
    def forge(k: int) -> tuple[str, bytes]:
        tick = ClockTick(seq=k + 2, t_s=(k + 1) * DT, tick=k + 1, dt_s=DT)
        return TOPICS["tick"].key(PREFIX, VEHICLE), tick.encode()

    forger = Forger("ship", forge)
    doc = _run(tmp_path, forger)
    assert forger.sent == list(FORGE_AT)
    assert doc["complete"] is True
    assert (tmp_path / "series.csv").read_bytes() == clean[0]
    u = doc["untrusted"]
    assert u.get("tick", 0) == 2 * len(FORGE_AT), u  # ship and plant take the ticks
    assert doc["untrusted_total"] == sum(u.values())


def test_a_mac_covers_the_key_the_payload_and_the_sender() -> None:
    secret = bytes(range(32))
    auth = RunAuth(secret=secret, unsigned=frozenset({"acquisition"}))
    key = done_key(PREFIX, VEHICLE, "plant")
    suffix = "clock/done/plant"
    payload = _done(3, [TOPICS["auv_truth"].id], [3])
    att = auth.sign("plant", key, payload)
    assert att is not None and len(att) == 3 + len("plant") + 16
    assert auth.check(key, suffix, payload, att) == ("ok", "done/plant")
    # Another payload, another key, another sender, no MAC: refused, counted as the done's.
    assert auth.check(key, suffix, payload[:-1] + b"\x01", att)[0] == "refused"
    other = done_key(PREFIX, VEHICLE, "localizer")
    assert auth.check(other, "clock/done/localizer", payload, att)[0] == "refused"
    assert auth.check(key, suffix, payload, auth.sign("ship", key, payload))[0] == "refused"
    assert auth.check(key, suffix, payload, None) == ("refused", "done/plant")
    # The harness stands in for a dead service; an external device without a key may omit it.
    assert auth.check(key, suffix, payload, auth.sign("harness", key, payload))[0] == "ok"
    buf = "hil/auv1/acq/buffer"
    assert auth.check(buf, "acq/buffer", b"x", None) == ("unsigned", "buffer")
    # A device's own key (its key file) signs as the run's own; status answers stay open.
    device = RunAuth(own=("acquisition", sender_key(secret, "acquisition")))
    assert auth.check(buf, "acq/buffer", b"x", device.sign("acquisition", buf, b"x"))[0] == "ok"
    assert device.sign("plant", key, payload) is None
    assert auth.check("hil/auv1/status/plant", "status/plant", b"", None)[0] == "open"
    tool = RunAuth(own=("tool", sender_key(secret, "tool")))
    ctl = "hil/auv1/control/faults"
    assert auth.check(ctl, "control/faults", b"{}", tool.sign("tool", ctl, b"{}"))[0] == "ok"
    assert auth.check(ctl, "control/faults", b"{}", None) == ("refused", "control/faults")


def test_a_done_whose_counts_were_never_put_is_named() -> None:
    statuses: dict[str, dict[str, Any]] = {
        "plant": {"waiting_for": {"thrust": 45}, "received_by_topic": {"thrust": 40}},
        "controller": {"published_by_topic": {"thrust": 40}},
    }
    lies = count_lies(["plant"], statuses, {"thrust": 40})
    assert len(lies) == 1 and "controller" in lies[0] and "45" in lies[0], lies
    # Slow, not lying: the harness has seen them all, or the plant waits for nothing.
    assert count_lies(["plant"], statuses, {"thrust": 45}) == []
    assert count_lies(["plant"], {"plant": {}}, {}) == []


@pytest.mark.multiproc
def test_a_signed_done_that_lies_about_its_counts_is_named_not_waited_for(
    tmp_path: Path, no_orphans: None
) -> None:
    """The controller is an external device given its key (``HIL_RUN_KEY_FILE``, the file
    ``hil run`` writes, docs/bringup.md): the run counts it as its own. Whoever holds that
    key can also sign a lie: a Done(k+1) whose thrust count is 5 ahead. The plant waits for
    thrusts that were never put; the harness sees that no receiver has seen them and stops the
    run naming the controller, instead of waiting out the stall limit. The run is cut short:
    its refusals are kept (``partial_of``)."""
    import subprocess
    import sys

    from hil.harness.options import RunError
    from hil.harness.run_record import partial_of
    from shared.security import RUN_KEY_FILE_ENV, parse_key_file

    out = tmp_path / "run"
    sc = scenario("nominal", duration_s=2.0).with_overrides(stall_timeout_s=30.0)
    procs: list[subprocess.Popen[bytes]] = []
    stop = threading.Event()

    def start_device() -> None:
        # The device: the emulated controller, started by hand once the run has written its
        # configs, with the key file run.json names (and no run secret).
        while not stop.wait(0.05):
            cfg = out / "config" / "controller.json"
            if (out / "run.json").exists() and cfg.exists():
                info = json.loads((out / "run.json").read_text())
                key_file = info["run_keys"]["external"]["controller"]
                env = {**os.environ, RUN_KEY_FILE_ENV: key_file, "PYTHONUNBUFFERED": "1"}
                cmd = [sys.executable, "-m", "services.controller", "--config", str(cfg)]
                with open(tmp_path / "controller.log", "wb") as log:
                    proc = subprocess.Popen(
                        cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT
                    )
                procs.append(proc)
                return

    forger: Forger
    signer: list[RunAuth] = []

    def forge(k: int) -> tuple[str, bytes]:
        with forger.lock:
            n = forger.thrust_count[0] + 2 + 5
        return done_key(PREFIX, VEHICLE, "controller"), _done(k + 1, [TOPICS["thrust"].id], [n])

    def signed_forge(k: int) -> tuple[str, bytes]:
        key, payload = forge(k)
        assert forger.session is not None
        forger.session.put(key, payload, attachment=signer[0].sign("controller", key, payload))
        # The same without a MAC: the device signs, so an unsigned one is a stranger's.
        forger.session.put(key, payload)
        return key, b""

    forger = Forger("plant", signed_forge)

    def on_ready(locator: str) -> None:
        info = json.loads((out / "run.json").read_text())
        text = Path(info["run_keys"]["external"]["controller"]).read_text()
        signer.append(parse_key_file(text))
        forger.start(locator)

    threading.Thread(target=start_device, daemon=True).start()
    opts = RunOptions(out_dir=out, progress=False, external=("controller",), on_ready=on_ready)
    try:
        with pytest.raises(RunError, match="controller's done claims") as info:
            run_scenario(sc, opts)
    finally:
        stop.set()
        forger.close()
        for p in procs:
            p.terminate()
            p.wait(timeout=15)
    assert forger.sent == [FORGE_AT[0]]
    assert "counts that were never put" in str(info.value)
    partial = partial_of(info.value)
    assert partial is not None
    # The harness refused the bare copy (no MAC where the device signs) and, when it came
    # before tick k+1 was issued, the signed forged Done(k+1) too (a tick not issued yet); on
    # a busy machine it may come after, and is then the lie named above. It took none of the
    # device's signed messages as unauthenticated.
    assert partial.untrusted_by_harness.get("done/controller", 0) in (1, 2), partial
    assert not partial.unauthenticated_by_harness, partial.unauthenticated_by_harness
