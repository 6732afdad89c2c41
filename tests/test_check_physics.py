"""Checks whose tolerance follows from the physics (issue 22): devices written by an outsider
from the docs alone, each with one mistake, judged against what the SNR and the geometry allow.

The fake devices are small programs of the contract (docs/contracts/), as an outsider writes
them: an acquisition device that synthesises eq (2) from the truth tracks with its own sound
speed, delay sign, polarity, tone and baseline; a localizer that scales its fixes; a
proportional controller with its own gains. No processes: the messages are made here (seeded)
and judged by ``hil.bringup``; one test writes them to an MCAP recording and runs
``hil check acquisition --recording`` on it, the command an engineer runs.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from hil.bringup.ctrl_meaning import check_controller
from hil.bringup.form import Check, check_dones
from hil.bringup.meaning import Observed, check_acquisition, check_localizer
from hil.bringup.physics import (
    crb_covariance,
    fit_path_scale,
    normalise,
    path_difference_variance,
    path_differences,
)
from hil.bringup.twin import replay_service
from hil.harness.scenario import Scenario
from hil.observe.mcap import write_messages
from services.acquisition.core import DEFAULT_HYDROPHONES_M
from services.controller.service import ControllerService
from shared.geometry import rotation_2d, wrap_angle
from shared.protocol import (
    TOPICS,
    AcqBuffer,
    AuvState,
    BeaconParams,
    ClockTick,
    ControlMode,
    Done,
    Fix,
    Message,
    NavSensors,
    SampleType,
    ShipState,
    ShipTelemetry,
    ThrustCommand,
)
from shared.runtime import RuntimeConfig
from tests.bringup_util import run_hil

DT = 0.05
FS = 10_000.0
N = 500
DEPTH = 3.8
HYD = np.array(DEFAULT_HYDROPHONES_M)


def by_name(checks: list[Check]) -> dict[str, Check]:
    return {c.what: c for c in checks}


# ---------------------------------------------------------------------------------------------
# A run's truth: the AUV near the ship, as in the closed loop once it has reached the cone


def tracks(n: int, away_mps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Ship rows [t, x, y] and AUV rows [t, x, y, psi, u, v, r] every 5 ms over n periods.

    The ship sails along x at 0.4 m/s; the AUV follows 0.5-1.5 m behind and beside it,
    weaving and yawing (as under the PD law near the cone), or drifts away at ``away_mps``
    (what a sign error does to the closed loop)."""
    t = np.arange(0.0, (n + 1) * DT + 1e-9, 0.005)
    sx, sy = 0.4 * t, 0.3 * np.sin(0.2 * t)
    ax = sx - 0.9 - 0.5 * np.sin(0.7 * t) - away_mps * t
    ay = sy + 0.6 * np.cos(0.5 * t) + 0.5 * away_mps * t
    psi = 0.4 * np.sin(0.3 * t)
    z = np.zeros_like(t)
    return np.column_stack([t, sx, sy]), np.column_stack([t, ax, ay, psi, z, z, z])


def truth_messages(ship: np.ndarray, auv: np.ndarray, n: int) -> dict[str, list[Message]]:
    """ship/truth, auv/truth (with their 5 ms tracks), the beacon, and the lockstep ticks."""
    t = ship[:, 0]
    msgs: dict[str, list[Message]] = {"ship_truth": [], "auv_truth": [], "tick": []}
    msgs["beacon"] = [BeaconParams(seq=1, t_s=0.0, freq_hz=100.0, amplitude=1.0)]
    for k in range(n + 1):
        tk = k * DT
        sel = (t > tk - DT + 1e-9) & (t <= tk + 1e-9) if k else t <= 1e-9
        s, a = ship[sel], auv[sel]
        msgs["tick"].append(ClockTick(seq=k + 1, t_s=tk, tick=k))
        msgs["ship_truth"].append(
            ShipState(seq=k + 1, t_s=tk, x_m=s[-1, 1], y_m=s[-1, 2], n_track=len(s), track=s)
        )
        msgs["auv_truth"].append(
            AuvState(
                seq=k + 1, t_s=tk, x_m=a[-1, 1], y_m=a[-1, 2], psi_rad=a[-1, 3],
                depth_m=DEPTH, n_track=len(a), track=a,
            )
        )  # fmt: skip
    return msgs


# ---------------------------------------------------------------------------------------------
# The outsider's acquisition device, written from docs/contracts/acquisition.md


def outsider_daq(
    n: int = 60,
    *,
    sound_speed_mps: float = 1500.0,
    delay_sign: float = -1.0,
    invert_all: bool = False,
    freq_hz: float = 100.0,
    baseline_scale: tuple[float, float] = (1.0, 1.0),
    time_offset_s: float = 0.0,
    away_mps: float = 0.0,
    seed: int = 7,
) -> Observed:
    """The run's truth and the buffers of a device that synthesises eq (2),
    ``x_i = A(d_i) sin(2 pi f (t + delay_sign d_i / c)) + w_i``, with its own c, f and sign,
    its hydrophone pairs at ``baseline_scale`` times the contract's, at 30 dB SNR."""
    rng = np.random.default_rng(seed)
    ship, auv = tracks(n, away_mps)
    msgs = truth_messages(ship, auv, n)
    hyd = HYD.copy()
    hyd[:2] *= baseline_scale[0]
    hyd[2:] *= baseline_scale[1]
    bufs: list[Message] = []
    for k in range(1, n + 1):
        t0 = (k - 1) * DT
        ts = t0 - time_offset_s + np.arange(N) / FS  # the sound of t - offset, stamped t
        xs, ys = (np.interp(ts, ship[:, 0], ship[:, i]) for i in (1, 2))
        xa, ya, psi = (np.interp(ts, auv[:, 0], auv[:, i]) for i in (1, 2, 3))
        c, s = np.cos(psi), np.sin(psi)
        hx = xa + c * hyd[:, 0:1] - s * hyd[:, 1:2]  # eq (13)
        hy = ya + s * hyd[:, 0:1] + c * hyd[:, 1:2]
        d = np.sqrt((xs - hx) ** 2 + (ys - hy) ** 2 + DEPTH**2)
        amp = d ** (-1.5 / 2)  # kappa = 1.5; Thorp's absorption is 0.004 dB/km at 100 Hz
        x = amp * np.sin(2 * np.pi * freq_hz * (ts + delay_sign * d / sound_speed_mps))
        if invert_all:
            x = -x
        sigma = amp.mean(axis=1, keepdims=True) / math.sqrt(2 * 10**3.0)
        x = x + sigma * rng.standard_normal(x.shape)
        bufs.append(
            AcqBuffer(
                seq=k, t_s=t0 + DT, t0_s=t0, gain=1.0, sample_type=SampleType.FLOAT32,
                samples=x.astype(np.float32),
            )
        )  # fmt: skip
    msgs["buffer"] = bufs
    return Observed(msgs, Scenario())


def test_the_correct_outsider_device_passes_every_line() -> None:
    checks = check_acquisition(outsider_daq())
    assert all(c.ok for c in checks), [c.line() for c in checks]
    got = by_name(checks)
    assert "sigma of the CRB" in got["acq range vs truth"].reason
    assert "CRB" in got["acq bearing vs truth"].reason


def _factor(text: str) -> float:
    m = re.search(r"a scale error of the path differences: ([0-9.]+) x the truth's", text)
    assert m, text
    return float(m.group(1))


def test_sound_speed_five_percent_off_fails_as_a_scale_error_with_its_factor() -> None:
    """The issue's calibration error: 0.14 m of position error passed a fixed 1 m tolerance;
    against the CRB (about 1 cm at 30 dB) it is many standard deviations."""
    got = by_name(check_acquisition(outsider_daq(sound_speed_mps=1575.0)))
    line = got["acq range vs truth"]
    assert line.ok is False, line.line()
    assert abs(_factor(line.reason) - 1500.0 / 1575.0) < 0.005
    assert "the bearing is right, the range too short" in line.reason
    assert "sound speed" in line.reason and "baselines" in line.reason and "tone" in line.reason
    m = re.search(r"the device's is (\d+) m/s", line.reason)
    assert m and abs(float(m.group(1)) - 1575.0) < 10.0
    median_m = float(re.search(r"range error median ([0-9.]+) m", line.reason).group(1))  # type: ignore[union-attr]
    assert median_m < 0.5  # well within a fixed 1 m tolerance: only the CRB sees it
    assert got["acq bearing vs truth"].ok and got["acq wiring"].ok  # the bearing is right


def test_sound_speed_too_low_reads_the_range_too_long() -> None:
    line = by_name(check_acquisition(outsider_daq(sound_speed_mps=1425.0)))["acq range vs truth"]
    assert line.ok is False and "range too long" in line.reason
    assert abs(_factor(line.reason) - 1500.0 / 1425.0) < 0.005


def test_a_tone_off_frequency_is_named_as_the_tone() -> None:
    got = by_name(check_acquisition(outsider_daq(freq_hz=95.0)))
    line = got["acq range vs truth"]
    assert line.ok is False and abs(_factor(line.reason) - 0.95) < 0.01
    assert re.search(r"the tone is at 9[45]\.\d\d Hz, not the beacon's 100 Hz", line.reason)
    assert "drifts from buffer to buffer" in got["acq time offset"].reason


def test_one_pair_with_a_wrong_baseline_names_the_baselines() -> None:
    line = by_name(check_acquisition(outsider_daq(baseline_scale=(1.06, 1.0))))[
        "acq range vs truth"
    ]
    assert line.ok is False and "the pairs differ" in line.reason, line.reason
    assert "1-2 2.1" in line.reason  # 1.06 x 2 m


def test_a_time_reversed_delay_is_named_as_a_sign_not_a_wiring() -> None:
    """t + d / c: every path difference negated. In the closed loop the AUV then runs from the
    ship, the range grows, and the tone's common phase follows + d / c: a sign, not a swap."""
    got = by_name(check_acquisition(outsider_daq(n=80, delay_sign=+1.0, away_mps=1.0)))
    bearing, wiring = got["acq bearing vs truth"], got["acq wiring"]
    assert bearing.ok is False
    assert "sign error" in bearing.reason and "t + d / c" in bearing.reason, bearing.reason
    assert "not a wiring fault" in bearing.reason
    assert wiring.ok is None and "not a wiring fault" in wiring.reason
    assert "no channel order" not in wiring.reason
    assert got["acq range vs truth"].ok, got["acq range vs truth"].line()  # sign undone
    assert got["acq time offset"].ok, got["acq time offset"].line()  # against t + d / c


def test_a_reversed_delay_at_a_constant_range_names_both_readings() -> None:
    got = by_name(check_acquisition(outsider_daq(delay_sign=+1.0)))
    bearing = got["acq bearing vs truth"]
    assert bearing.ok is False and "sign error" in bearing.reason
    assert "channels 1 and 2 swapped and channels 3 and 4 swapped" in bearing.reason


def test_all_four_channels_inverted_is_named_as_polarity() -> None:
    got = by_name(check_acquisition(outsider_daq(invert_all=True)))
    line = got["acq time offset"]
    assert line.ok is False
    assert "+5.000 ms" in line.reason or "-5.000 ms" in line.reason
    assert "all four channels inverted" in line.reason
    assert "known modulo 10 ms" in line.reason
    others = {k: c for k, c in got.items() if k != "acq time offset"}
    assert all(c.ok for c in others.values()), [c.line() for c in others.values()]


def test_the_ten_millisecond_ambiguity_is_stated() -> None:
    late = by_name(check_acquisition(outsider_daq(time_offset_s=0.003)))["acq time offset"]
    assert late.ok is False and "+3.00" in late.reason and "-7.00" in late.reason
    assert "whole number of 10 ms periods" in late.reason
    whole = by_name(check_acquisition(outsider_daq(time_offset_s=0.010)))["acq time offset"]
    assert whole.ok  # a whole period is not seen, and the line says so
    assert "a clock off by whole periods is not seen here" in whole.reason


def test_hil_check_acquisition_on_a_recording_fails_the_five_percent_device(
    tmp_path: Path,
) -> None:
    """The same device through the command an engineer runs: `hil check acquisition
    --recording` (exit 1, the failing line naming the scale and its factor)."""
    obs = outsider_daq(sound_speed_mps=1575.0)
    key = {t.name: t.key("hil", "auv1") for t in TOPICS.values()}
    items = [(key[name], m.encode(), i) for name, ms in obs.msgs.items() for i, m in enumerate(ms)]
    items.sort(key=lambda it: (0.0 if it[0].endswith("beacon") else 1.0, it[2]))
    path = tmp_path / "outsider.mcap"
    write_messages(path, items, {"clock": "lockstep"})
    res = run_hil("check", "acquisition", "--recording", str(path))
    assert res.returncode == 1, res.stdout + res.stderr
    fails = [ln for ln in res.stdout.splitlines() if ln.startswith("FAIL")]
    assert len(fails) == 1 and "acq range vs truth" in fails[0], res.stdout
    assert abs(_factor(fails[0]) - 1500.0 / 1575.0) < 0.005


# ---------------------------------------------------------------------------------------------
# The physics helpers themselves


def test_crb_covariance_predicts_the_scatter_of_the_path_differences() -> None:
    """Monte Carlo: path differences with the CRB's noise, solved linearly for e, scatter as
    crb_covariance says (the Jacobian of the exact spherical path differences)."""
    rng = np.random.default_rng(4)
    e_true = np.array([[2.0, -1.0]])
    snr = np.full((1, 4), 1000.0)
    var_dd = path_difference_variance(snr, N, 15.0)
    cov = crb_covariance(e_true, DEPTH, HYD, var_dd)[0]
    h = 1e-6
    dd0 = path_differences(e_true, DEPTH, HYD)[0]
    jac = np.column_stack(
        [(path_differences(e_true + h * np.eye(2)[j], DEPTH, HYD)[0] - dd0) / h for j in range(2)]
    )
    noise = rng.standard_normal((20000, 2)) * np.sqrt(var_dd[0])
    e = e_true[0] + np.linalg.solve(jac, noise.T).T
    np.testing.assert_allclose(np.cov(e.T), cov, rtol=0.05, atol=1e-8)
    norm = normalise(e, np.repeat(e_true, len(e), axis=0), np.repeat(cov[None], len(e), axis=0))
    assert abs(norm.bias()[0]) < 0.05 and abs(norm.spread()[0] - 1.0) < 0.05
    assert abs(norm.bias()[1]) < 0.05 and abs(norm.spread()[1] - 1.0) < 0.05


def test_path_scale_fit_recovers_the_factor() -> None:
    rng = np.random.default_rng(5)
    e = rng.uniform(-3, 3, (50, 2))
    dd = path_differences(e, DEPTH, HYD)
    var = np.full_like(dd, 1e-5)
    fit = fit_path_scale(0.95 * dd + rng.normal(0, 3e-3, dd.shape), dd, var)
    assert abs(fit.common - 0.95) < 3 * fit.common_se + 1e-3 and fit.deviates()
    assert not fit.pairs_differ() and not fit.negated()
    assert fit_path_scale(-dd, dd, var).negated()


# ---------------------------------------------------------------------------------------------
# Localizer against the CRB


def loc_obs(scale: float = 1.0, noise_x: float = 1.0, n: int = 60) -> Observed:
    """Fixes at the truth plus the CRB's noise (times ``noise_x``), their range scaled."""
    rng = np.random.default_rng(9)
    ship, auv = tracks(n)
    msgs = truth_messages(ship, auv, n)
    obs = Observed(msgs, Scenario())
    from hil.bringup.observed import truth_of

    truth = truth_of(obs)
    assert truth is not None
    t = np.array([k * DT - 0.025 for k in range(1, n + 1)])
    e_true = truth.relative_body(t)
    snr_db = 30.0
    var_dd = path_difference_variance(np.full((n, 4), 10 ** (snr_db / 10)), N, 15.0)
    cov = crb_covariance(e_true, DEPTH, HYD, var_dd)
    fixes: list[Message] = []
    for k in range(n):
        e = scale * e_true[k] + noise_x * rng.multivariate_normal(np.zeros(2), cov[k])
        c = cov[k]
        fixes.append(
            Fix(
                seq=k + 1, t_s=t[k], buffer_seq=k + 1, valid=1, snr_db=snr_db,
                e_x_m=e[0], e_y_m=e[1], cov_xx=c[0, 0], cov_xy=c[0, 1], cov_yy=c[1, 1],
            )
        )  # fmt: skip
    msgs["fix"] = fixes
    return obs


def test_localizer_at_the_crb_passes_and_a_range_scale_fails() -> None:
    good = by_name(check_localizer(loc_obs()))
    assert all(c.ok for c in good.values()), [c.line() for c in good.values()]
    bad = by_name(check_localizer(loc_obs(scale=0.95)))
    line = bad["loc bias vs truth"]
    assert line.ok is False and "range too short" in line.reason, line.reason
    rms = float(re.search(r"RMS error ([0-9.]+) m", line.reason).group(1))  # type: ignore[union-attr]
    assert rms < 0.5  # far inside the old fixed 0.5 m bias tolerance
    noisy = by_name(check_localizer(loc_obs(noise_x=3.0)))
    assert noisy["loc spread vs CRB"].ok is False and noisy["loc bias vs truth"].ok


# ---------------------------------------------------------------------------------------------
# The controller against its contract


def ctrl_inputs(n: int = 100, gap: tuple[float, float] = (2.0, 3.2)) -> dict[str, list[Message]]:
    """Ticks, nav, smoothed fixes and telemetry of an AUV weaving behind a ship; no valid fix
    in ``gap`` (s), during which the AUV still moves towards where the ship was."""
    msgs: dict[str, list[Message]] = {"tick": [], "nav": [], "fix": [], "telemetry": []}
    for k in range(n + 1):
        t = k * DT
        msgs["tick"].append(ClockTick(seq=k + 1, t_s=t, tick=k))
        hdg = 0.2 * math.sin(0.4 * t)
        u, v = 0.3 + 0.1 * math.sin(1.3 * t), 0.1 * math.cos(0.9 * t)
        msgs["nav"].append(
            NavSensors(seq=k + 1, t_s=t, heading_rad=hdg, yaw_rate_rps=0.08 * math.cos(0.4 * t),
                       u_mps=u, v_mps=v, depth_m=DEPTH)
        )  # fmt: skip
        if k % 20 == 5:
            msgs["telemetry"].append(
                ShipTelemetry(seq=len(msgs["telemetry"]) + 1, t_s=t, heading_rad=0.3 * math.sin(t),
                              speed_mps=0.5, t_sent_s=t - 0.25)
            )  # fmt: skip
        if k:
            tf = t - 0.025
            ok = not (gap[0] <= tf < gap[1])
            ex, ey = 3.0 + 2.0 * math.sin(0.8 * tf), 1.5 * math.cos(0.6 * tf)
            vw = rotation_2d(hdg) @ np.array([0.4 * math.cos(0.8 * tf), -0.3 * math.sin(0.6 * tf)])
            msgs["fix"].append(
                Fix(
                    seq=k, t_s=tf, buffer_seq=k, valid=int(ok), reason=0 if ok else 1,
                    smoothed=1, e_x_m=ex if ok else 0.0, e_y_m=ey if ok else 0.0,
                    cov_xx=1e-4, cov_yy=1e-4, vx_w_mps=vw[0], vy_w_mps=vw[1], heading_rad=hdg,
                )
            )  # fmt: skip
    return msgs


def p_controller(
    msgs: dict[str, list[Message]],
    kp: tuple[float, float, float] = (40.0, 70.0, 20.0),
    *,
    watchdog: bool = True,
    clip: bool = True,
    seq_offset: int = 0,
) -> list[Message]:
    """An outsider's controller from docs/contracts/controller.md: a P law with its own gains,
    a zero command at tick 0, a command every tick, braking once no valid fix came for 0.5 s."""
    lim = np.array([1000.0, 1000.0, 500.0])
    fixes = {round(f.t_s + 0.025, 6): f for f in msgs["fix"] if isinstance(f, Fix)}
    navs = [m for m in msgs["nav"] if isinstance(m, NavSensors)]
    tel = [m for m in msgs["telemetry"] if isinstance(m, ShipTelemetry)]
    out: list[Message] = []
    last: Fix | None = None
    last_t = -math.inf
    for k, nav in enumerate(navs):
        t = nav.t_s
        f = fixes.get(round(t, 6))
        if f is not None and f.valid:
            last, last_t = f, t
        ref = [m.heading_rad for m in tel if m.t_s <= t + 1e-9]
        mode = ControlMode.PD
        if last is None:
            tau, mode, fix_seq = np.zeros(3), ControlMode.SAFE, 0
        elif watchdog and t - last_t >= 0.5 - 1e-9:
            tau = -np.array([80.0, 120.0, 20.0]) * np.array(
                [nav.u_mps, nav.v_mps, nav.yaw_rate_rps]
            )
            mode, fix_seq = ControlMode.SAFE, last.buffer_seq
        else:
            yaw = float(wrap_angle(ref[-1] - nav.heading_rad)) if ref else 0.0
            tau = np.array(kp) * np.array([last.e_x_m, last.e_y_m, yaw])
            fix_seq = last.buffer_seq + seq_offset
        if clip:
            tau = np.clip(tau, -lim, lim)
        out.append(
            ThrustCommand(seq=k + 1, t_s=t, fix_seq=fix_seq, mode=int(mode),
                          tau_surge_n=tau[0], tau_sway_n=tau[1], tau_yaw_nm=tau[2])
        )  # fmt: skip
    return out


def _ctrl(msgs: dict[str, list[Message]], thrust: list[Message]) -> dict[str, Check]:
    return by_name(check_controller(Observed({**msgs, "thrust": thrust}, Scenario())))


def test_the_projects_pd_passes_the_contract() -> None:
    msgs = ctrl_inputs()
    times = [m.t_s for m in msgs["tick"]]
    rt = RuntimeConfig(clock="lockstep", dt_s=DT, seed=1)
    cmds = [m for _, m in replay_service(ControllerService, Scenario().controller, msgs, times, rt)]
    got = _ctrl(msgs, cmds)
    assert not [c for c in got.values() if c.ok is False], [c.line() for c in got.values()]
    assert got["ctrl without a valid fix"].ok  # its watchdog brakes in the gap
    assert "stiffness 60.0" in got["ctrl response to fixes"].reason
    assert "(the same commands)" in got["ctrl vs project's law"].reason
    assert "no command at tick 0" in got["ctrl choices"].reason


def test_an_outsiders_p_controller_passes_with_its_distance_from_the_pd_law() -> None:
    msgs = ctrl_inputs()
    got = _ctrl(msgs, p_controller(msgs))
    judged = [c for c in got.values() if not c.info]
    assert all(c.ok is not False for c in judged), [c.line() for c in got.values()]
    for what in ("ctrl limits", "ctrl timing", "ctrl sign test", "ctrl response to fixes"):
        assert got[what].ok, got[what].line()
    assert got["ctrl without a valid fix"].ok, got["ctrl without a valid fix"].line()
    resp = got["ctrl response to fixes"].reason
    assert "surge: stiffness 40.0" in resp and "sway: stiffness 70.0" in resp, resp
    assert "(Kp 60)" in resp  # reported beside the project's gains
    law = got["ctrl vs project's law"]
    assert law.info and law.ok is None and law.line().startswith("INFO")
    assert "parts first at" in law.reason and "information" in law.reason
    choices = got["ctrl choices"]
    assert choices.info and "a command at tick 0" in choices.reason
    assert "commands every tick" in choices.reason


def test_controller_contract_failures_are_named() -> None:
    msgs = ctrl_inputs()
    held = _ctrl(msgs, p_controller(msgs, watchdog=False))["ctrl without a valid fix"]
    assert held.ok is False and "no watchdog" in held.reason and "SAFE" in held.reason
    loud = _ctrl(msgs, p_controller(msgs, kp=(400.0, 700.0, 20.0), clip=False))["ctrl limits"]
    assert loud.ok is False and "no saturation" in loud.reason
    wrong = _ctrl(msgs, p_controller(msgs, seq_offset=1000))["ctrl timing"]
    assert wrong.ok is False and "fix_seq" in wrong.reason
    away = _ctrl(msgs, p_controller(msgs, kp=(-40.0, -70.0, 20.0)))
    assert away["ctrl sign test"].ok is False
    assert away["ctrl response to fixes"].ok is False
    assert "does not grow with the fix" in away["ctrl response to fixes"].reason


# ---------------------------------------------------------------------------------------------
# Done numbering: the device's choice, reported


@pytest.mark.parametrize("base,words", [(0, "= tick (from 0"), (1, "= tick + 1 (from 1")])
def test_done_seq_numbering_is_reported_not_judged(base: int, words: str) -> None:
    ids = np.array([TOPICS["buffer"].id], np.uint32)
    dones = [
        (0.0, Done(seq=k + base, t_s=k * DT, tick=k, n_topics=1, topic_ids=ids,
                   put_counts=np.array([max(k, 0)], np.uint32)).encode())
        for k in range(5)
    ]  # fmt: skip
    line = check_dones(dones, "acquisition")
    assert line.ok and words in line.reason and "leaves the numbering" in line.reason
