"""hil/bringup/meaning.py: the checks of meaning on synthetic runs, each fault diagnosed by name.

Unit level, no processes: truth, buffers, fixes and commands are made here (seeded), the faulty
devices are the correct output changed the way a real fault would change it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hil.bringup.form import Check
from hil.bringup.meaning import (
    Observed,
    check_acquisition,
    check_controller,
    check_localizer,
    check_modem,
    check_plant,
    meaning_checks,
)
from hil.bringup.observed import truth_of
from hil.bringup.twin import replay_service
from hil.bringup.wiring import Wiring, candidate_wirings, permutation_effect, permutation_matrix
from hil.harness.scenario import Scenario
from services.acquisition.core import (
    DEFAULT_HYDROPHONES_M,
    AcousticChannelConfig,
    synthesize_buffer,
)
from services.acquisition.core import BeaconParams as Tone
from services.controller.service import ControllerService
from services.localizer.core import LocalizerConfig, localize
from services.modem.service import ModemService
from services.plant.service import PlantService
from shared.protocol import (
    AcqBuffer,
    AuvState,
    BeaconParams,
    ClockTick,
    Fix,
    LinkStatus,
    Message,
    NavSensors,
    SampleType,
    ShipState,
    ThrustCommand,
)
from shared.runtime import RuntimeConfig

HYD_XY = np.array(DEFAULT_HYDROPHONES_M)[:, :2]
DT = 0.05


def by_name(checks: list[Check]) -> dict[str, Check]:
    return {c.what: c for c in checks}


# ---------------------------------------------------------------------------------------------
# Wirings


def test_wiring_names_follow_the_issue() -> None:
    assert Wiring((1, 0, 2, 3)).describe(HYD_XY) == (
        "channels 1 and 2 swapped: bearings mirrored in x (fore/aft)"
    )
    assert "bearings mirrored in y" in Wiring((0, 1, 3, 2)).describe(HYD_XY)
    assert "half turn" in Wiring((1, 0, 3, 2)).describe(HYD_XY)
    assert "x and y exchanged" in Wiring((2, 3, 0, 1)).describe(HYD_XY)
    assert "quarter turn" in Wiring((2, 3, 1, 0)).describe(HYD_XY)
    assert Wiring((0, 1, 2, 3), frozenset({2})).describe(HYD_XY) == (
        "channel 3 inverted (polarity)"
    )
    assert permutation_effect((2, 1, 0, 3), HYD_XY) == ""  # 1<->3 alone: no rigid map
    assert Wiring((1, 0, 2, 3)).complexity == 1
    assert Wiring((1, 0, 3, 2)).complexity == 2  # = swap 1/2 and swap 3/4 (a half turn)
    assert Wiring((2, 3, 1, 0)).complexity == 3
    assert len(candidate_wirings()) == 24 * 9


@pytest.mark.parametrize(
    "perm", [(1, 0, 2, 3), (0, 1, 3, 2), (1, 0, 3, 2), (2, 3, 0, 1), (2, 3, 1, 0), (3, 2, 0, 1)]
)
def test_permutation_matrix_is_what_the_localizer_sees(perm: tuple[int, ...]) -> None:
    """A buffer wired with ``perm`` localises at M e_true (plane-wave far field, 20 m away)."""
    m = permutation_matrix(perm, HYD_XY)
    assert m is not None
    ch = replace(AcousticChannelConfig(), add_noise=False)
    e_true = np.array([12.0, 7.0])
    ship = np.array([[0.0, *e_true], [1.0, *e_true]])
    auv = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    buf = synthesize_buffer(0.0, ship, auv, 3.8, Tone(), ch, np.random.default_rng(0))
    x = np.asarray(buf.samples, dtype=np.float64)
    wired = x[list(perm)]  # channel j carries hydrophone perm[j]
    fix = localize(wired, 3.8, LocalizerConfig())
    assert fix.valid
    np.testing.assert_allclose(fix.e_b_m, m @ e_true, atol=0.05)
    undone = Wiring(perm).correct(wired)
    np.testing.assert_array_equal(undone, x)


# ---------------------------------------------------------------------------------------------
# Acquisition


def acq_run(
    *,
    wiring: Wiring | None = None,
    time_offset_s: float = 0.0,
    gain_error: float = 1.0,
    n_buffers: int = 40,
    int16: bool = False,
) -> Observed:
    """A stationary ship 8 m ahead and 3 m to starboard of an AUV turning at 0.4 rad/s."""
    rng = np.random.default_rng(11)
    ch = AcousticChannelConfig()
    tone = Tone(100.0, 1.0, 0.3)
    r = 0.4
    t = np.arange(0.0, (n_buffers + 1) * DT + 1e-9, 0.005)
    ship_rows = np.column_stack([t, np.full_like(t, 8.0), np.full_like(t, 3.0)])
    auv_rows = np.column_stack(
        [
            t,
            np.zeros_like(t),
            np.zeros_like(t),
            r * t,
            np.zeros_like(t),
            np.zeros_like(t),
            np.full_like(t, r),
        ]
    )
    msgs: dict[str, list[Message]] = {"ship_truth": [], "auv_truth": [], "buffer": [], "beacon": []}
    msgs["beacon"].append(
        BeaconParams(seq=1, t_s=0.0, freq_hz=100.0, amplitude=1.0, phase0_rad=0.3)
    )
    for k in range(n_buffers + 1):
        tk = k * DT
        sel = (t > tk - DT + 1e-9) & (t <= tk + 1e-9) if k else t <= 1e-9
        st, at = ship_rows[sel], auv_rows[sel]
        msgs["ship_truth"].append(
            ShipState(seq=k + 1, t_s=tk, x_m=8.0, y_m=3.0, n_track=len(st), track=st)
        )
        msgs["auv_truth"].append(
            AuvState(
                seq=k + 1, t_s=tk, psi_rad=r * tk, r_rps=r, depth_m=3.8, n_track=len(at), track=at
            )
        )
    w = wiring or Wiring()
    for k in range(1, n_buffers + 1):
        t0 = (k - 1) * DT
        buf = synthesize_buffer(t0 - time_offset_s, ship_rows, auv_rows[:, :4], 3.8, tone, ch, rng)
        x = np.asarray(buf.samples, dtype=np.float64)
        out = np.empty_like(x)
        for j, h in enumerate(w.perm):  # channel j carries hydrophone perm[j]
            out[j] = -x[h] if j in w.inverted else x[h]
        out *= gain_error
        if int16:
            samples = np.clip(np.rint(out * 32767.0), -32768, 32767).astype(np.int16)
            gain, stype = 32767.0, SampleType.INT16
        else:
            samples, gain, stype = out.astype(np.float32), 1.0, SampleType.FLOAT32
        msgs["buffer"].append(
            AcqBuffer(seq=k, t_s=t0 + DT, t0_s=t0, gain=gain, sample_type=stype, samples=samples)
        )
    return Observed(msgs, Scenario())


def test_correct_acquisition_passes_every_check() -> None:
    checks = check_acquisition(acq_run(int16=True))
    assert all(c.ok for c in checks), [c.line() for c in checks]
    got = by_name(checks)
    assert "as the contract" in got["acq wiring"].reason
    assert "int16 peak" in got["acq level"].reason


@pytest.mark.parametrize(
    "wiring,expect",
    [
        (Wiring((1, 0, 2, 3)), "channels 1 and 2 swapped: bearings mirrored in x"),
        (Wiring((0, 1, 3, 2)), "channels 3 and 4 swapped: bearings mirrored in y"),
        (
            Wiring((2, 3, 0, 1)),
            "channels 1 and 3 swapped and channels 2 and 4 swapped: x and y exchanged",
        ),
        (Wiring((0, 1, 2, 3), frozenset({0})), "channel 1 inverted (polarity)"),
        (Wiring((0, 1, 2, 3), frozenset({3})), "channel 4 inverted (polarity)"),
    ],
)
def test_wiring_faults_are_named(wiring: Wiring, expect: str) -> None:
    got = by_name(check_acquisition(acq_run(wiring=wiring)))
    assert got["acq bearing vs truth"].ok is False
    assert got["acq wiring"].ok is False
    assert expect in got["acq wiring"].reason, got["acq wiring"].reason
    assert got["acq time offset"].ok and got["acq level"].ok  # judged with the wiring undone


def test_time_offset_is_measured() -> None:
    got = by_name(check_acquisition(acq_run(time_offset_s=0.003)))
    assert got["acq bearing vs truth"].ok
    c = got["acq time offset"]
    assert c.ok is False and "+3.00" in c.reason and "clock" in c.reason


def test_wrong_gain_is_measured() -> None:
    got = by_name(check_acquisition(acq_run(gain_error=0.25)))
    c = got["acq level"]
    assert c.ok is False and "-12.0" in c.reason and "0.25 x what `gain` declares" in c.reason
    assert got["acq bearing vs truth"].ok


def test_no_tone_fails_the_snr_check() -> None:
    obs = acq_run()  # then every buffer replaced by noise alone: no tone at all
    bufs = obs.msgs["buffer"]
    rng = np.random.default_rng(2)
    obs.msgs["buffer"] = [
        b.replace(samples=rng.standard_normal((4, 500)).astype(np.float32)) for b in bufs
    ]
    got = by_name(check_acquisition(obs))
    assert got["acq SNR"].ok is False and "below the gate" in got["acq SNR"].reason


# ---------------------------------------------------------------------------------------------
# Localizer


def loc_run(cov_scale: float = 1.0, mirror: bool = False) -> Observed:
    obs = acq_run(n_buffers=60)
    truth = truth_of(obs)
    assert truth is not None
    rng = np.random.default_rng(5)
    fixes: list[Message] = []
    sd = 0.1
    for k in range(1, 61):
        t = k * DT - 0.025
        e = truth.relative_body(np.array([t]))[0] + rng.normal(0, sd, 2)
        if mirror:
            e = -e
        c = sd * sd * cov_scale
        fixes.append(
            Fix(seq=k, t_s=t, buffer_seq=k, valid=1, e_x_m=e[0], e_y_m=e[1], cov_xx=c, cov_yy=c)
        )
    obs.msgs["fix"] = fixes
    return obs


def test_localizer_consistent_passes_and_faults_are_named() -> None:
    assert all(c.ok for c in check_localizer(loc_run())), check_localizer(loc_run())
    got = by_name(check_localizer(loc_run(cov_scale=1e-3)))
    assert (
        got["loc spread vs cov"].ok is False and "overconfident" in got["loc spread vs cov"].reason
    )
    assert got["loc bias vs truth"].ok
    got = by_name(check_localizer(loc_run(mirror=True)))
    assert got["loc bias vs truth"].ok is False and "point away" in got["loc bias vs truth"].reason


# ---------------------------------------------------------------------------------------------
# Controller, plant, modem: against the emulated twin


def loop_inputs(n: int = 60) -> dict[str, list[Message]]:
    """Fixes, nav and truth of an AUV 6 m behind and 2 m to port of the ship, ticks 0..n."""
    msgs: dict[str, list[Message]] = {
        "tick": [],
        "fix": [],
        "nav": [],
        "ship_truth": [],
        "auv_truth": [],
    }
    for k in range(n + 1):
        t = k * DT
        msgs["tick"].append(ClockTick(seq=k + 1, t_s=t, tick=k))
        msgs["nav"].append(NavSensors(seq=k + 1, t_s=t, heading_rad=0.1, u_mps=0.2, depth_m=3.8))
        x_s = 1.0 + 0.5 * t
        msgs["ship_truth"].append(
            ShipState(
                seq=k + 1,
                t_s=t,
                x_m=x_s,
                y_m=2.0,
                vx_mps=0.5,
                n_track=1,
                track=np.array([[t, x_s, 2.0]]),
            )
        )
        msgs["auv_truth"].append(
            AuvState(
                seq=k + 1,
                t_s=t,
                x_m=-5.0 + 0.1 * t,
                depth_m=3.8,
                n_track=1,
                track=np.array([[t, -5.0 + 0.1 * t, 0, 0, 0, 0, 0]]),
            )
        )
        if k:
            msgs["fix"].append(
                Fix(
                    seq=k,
                    t_s=t - 0.025,
                    buffer_seq=k,
                    valid=1,
                    e_x_m=6.0 - 0.02 * k,
                    e_y_m=-2.0 + 0.01 * k,
                    cov_xx=0.01,
                    cov_yy=0.01,
                )
            )
    return msgs


def rt() -> RuntimeConfig:
    return RuntimeConfig(clock="lockstep", dt_s=DT, seed=1)


def test_controller_twin_and_sign_test() -> None:
    msgs = loop_inputs()
    sc = Scenario()
    times = [m.t_s for m in msgs["tick"]]
    good = [m for _, m in replay_service(ControllerService, sc.controller, msgs, times, rt())]
    assert len(good) >= 50
    ok = by_name(check_controller(Observed({**msgs, "thrust": good}, sc)))
    law = ok["ctrl vs project's law"]
    assert law.info and law.ok is None and "max 0 " in law.reason
    assert ok["ctrl sign test"].ok and ok["ctrl limits"].ok and ok["ctrl timing"].ok
    assert not [c for c in ok.values() if c.ok is False], [c.line() for c in ok.values()]
    flipped: list[Message] = [
        m.replace(tau_surge_n=-m.tau_surge_n, tau_sway_n=-m.tau_sway_n)
        for m in good
        if isinstance(m, ThrustCommand)
    ]
    bad = by_name(check_controller(Observed({**msgs, "thrust": flipped}, sc)))
    law = bad["ctrl vs project's law"]
    assert law.info and "parts first at" in law.reason  # information, not the verdict
    assert bad["ctrl sign test"].ok is False and "sign error" in bad["ctrl sign test"].reason


def test_plant_twin_catches_a_heavier_vehicle() -> None:
    sc = Scenario()
    times = [k * DT for k in range(81)]
    thrust = [
        ThrustCommand(seq=k + 1, t_s=t, tau_surge_n=300.0, tau_sway_n=-100.0, tau_yaw_nm=40.0)
        for k, t in enumerate(times)
    ]
    msgs: dict[str, list[Message]] = {
        "thrust": list(thrust),
        "tick": [ClockTick(seq=k + 1, t_s=t, tick=k) for k, t in enumerate(times)],
    }
    good = [
        m for n, m in replay_service(PlantService, sc.plant, msgs, times, rt()) if n == "auv_truth"
    ]
    ok = by_name(check_plant(Observed({**msgs, "auv_truth": good}, sc)))
    assert ok["plant vs emulated twin"].ok, ok
    heavy = replace(sc.plant, mass_factor=2.0)
    bad_out = [
        m for n, m in replay_service(PlantService, heavy, msgs, times, rt()) if n == "auv_truth"
    ]
    bad = by_name(check_plant(Observed({**msgs, "auv_truth": bad_out}, sc)))
    c = bad["plant vs emulated twin"]
    assert c.ok is False and "parts first at t =" in c.reason


def test_modem_flags_against_the_cone() -> None:
    msgs = loop_inputs()
    sc = Scenario()
    times = [m.t_s for m in msgs["tick"]]
    good = [m for n, m in replay_service(ModemService, sc.modem, msgs, times, rt()) if n == "link"]
    assert good
    ok = by_name(check_modem(Observed({**msgs, "link": good}, sc)))
    assert ok["modem link flags"].ok and ok["modem vs cone geometry"].ok
    always_up: list[Message] = [
        m.replace(link_up=1, in_cone=1) for m in good if isinstance(m, LinkStatus)
    ]
    if all(m.link_up for m in good if isinstance(m, LinkStatus)):
        always_up = [m.replace(link_up=0, in_cone=0) for m in good if isinstance(m, LinkStatus)]
    bad = by_name(check_modem(Observed({**msgs, "link": always_up}, sc)))
    assert (
        bad["modem link flags"].ok is False
        and "likely cause: link reported" in bad["modem link flags"].reason
    )


def test_ship_has_no_meaning_check_and_missing_truth_skips() -> None:
    assert meaning_checks("ship", Observed({}, Scenario()))[0].ok is None
    assert check_acquisition(Observed({}, Scenario()))[0].ok is None
    assert check_controller(Observed({}, Scenario()))[0].ok is None


def test_realtime_run_is_replayed_in_arrival_order() -> None:
    """Without lockstep ticks the twin takes inputs in arrival order and steps where the
    device published; the emulated controller's own commands then pass, a negated one fails."""
    msgs = loop_inputs()
    sc = Scenario()
    times = [m.t_s for m in msgs.pop("tick")]
    good = [
        m
        for _, m in replay_service(ControllerService, sc.controller, msgs, times, rt())
        if isinstance(m, ThrustCommand)
    ]
    by_t = {round(m.t_s, 6): m for m in good}
    order: list[tuple[str, int]] = []
    n = {"nav": 0, "fix": 0, "ship_truth": 0, "auv_truth": 0, "thrust": 0}
    for k, t in enumerate(times):  # per period: nav, then the fix, then the command
        order.append(("nav", k))
        if k:
            order.append(("fix", k - 1))
        if round(t, 6) in by_t:
            order.append(("thrust", n["thrust"]))
            n["thrust"] += 1
    ok = by_name(check_controller(Observed({**msgs, "thrust": list(good)}, sc, order=order)))
    line = ok["ctrl vs project's law"]
    assert line.info and "(the same commands)" in line.reason, line
    flipped: list[Message] = [m.replace(tau_surge_n=-m.tau_surge_n) for m in good]
    bad = by_name(check_controller(Observed({**msgs, "thrust": flipped}, sc, order=order)))
    assert "parts first at" in bad["ctrl vs project's law"].reason
    resp = bad["ctrl response to fixes"]
    assert resp.ok is False and "surge" in resp.reason


def test_plant_twin_joins_mid_run_from_the_devices_first_state() -> None:
    """A live check (or a recording) that starts at t = 2 s: the twin starts from the state
    the device had then, not from the scenario's start pose."""
    sc = Scenario()
    times = [k * DT for k in range(81)]
    thrust = [
        ThrustCommand(seq=k + 1, t_s=t, tau_surge_n=300.0, tau_yaw_nm=40.0)
        for k, t in enumerate(times)
    ]
    ticks = [ClockTick(seq=k + 1, t_s=t, tick=k) for k, t in enumerate(times)]
    full = [
        m
        for n, m in replay_service(PlantService, sc.plant, {"thrust": thrust}, times, rt())
        if n == "auv_truth"
    ]
    late = [m for m in full if m.t_s >= 2.0 - 1e-9]
    msgs: dict[str, list[Message]] = {
        "thrust": [m for m in thrust if m.t_s >= 2.0 - DT - 1e-9],
        "tick": [m for m in ticks if m.t_s >= 2.0 - 1e-9],
        "auv_truth": list(late),
    }
    got = by_name(check_plant(Observed(msgs, sc)))["plant vs emulated twin"]
    assert got.ok and f"{len(late) - 1} paired" in got.reason, got
