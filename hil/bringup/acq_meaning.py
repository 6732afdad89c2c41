"""The acquisition device's buffers against the run's truth: do they mean what the contract says?

Each buffer is localised with the project's localizer core at the true depth and its fix is
compared with the true relative position of the ship, in standard deviations of the
Cramer-Rao bound of that geometry at the SNR the buffer carries (:mod:`hil.bringup.physics`):

* ``acq bearing vs truth``: valid fixes, and the error across the true direction (bias and
  spread against the CRB), the device as it is;
* ``acq wiring``: when the bearings are grossly wrong (by more than
  :attr:`AcqTolerances.wiring_bearing_deg`, or too few fixes valid), every channel order and
  polarity is tried and the simplest wiring that fits is named; path differences negated on
  both pairs, with a tone phase that follows ``+ d / c``, are named a sign error of the delay
  instead (a time-reversed delay is not a wiring fault);
* ``acq range vs truth``: the error along the true direction (bias and spread against the
  CRB), with the wiring found undone; a scale of the path differences is named with its
  factor and its likely causes (sound speed, baseline, tone);
* ``acq time offset``, ``acq level``, ``acq SNR``: against the noise-free buffer the
  contract's signal model gives for the same window (``services/acquisition/core.py``): the
  time offset from the tone's common phase (known only modulo one tone period), each
  channel's level (a wrong ``gain``), the weakest channel's SNR against the localizer's gate.

Pure: decoded messages and configs in, :class:`~hil.bringup.form.Check` lines out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from hil.bringup.form import Check
from hil.bringup.observed import Observed, Truth, bearing_err_deg, truth_of
from hil.bringup.physics import (
    Normalised,
    PathScale,
    circular_spread_rad,
    crb_covariance,
    describe_scale,
    fit_path_scale,
    hydrophone_ranges,
    normalise,
    path_difference_variance,
    path_differences,
    tone_frequency_hz,
)
from hil.bringup.wiring import HALF_TURN, Wiring, candidate_wirings
from services.acquisition.core import AcousticChannelConfig, synthesize_buffer
from services.acquisition.core import BeaconParams as Tone
from services.localizer.core import LocalizerConfig, localize, window_mid_time_s
from shared.geometry import wrap_angle
from shared.protocol import AcqBuffer, BeaconParams


@dataclass(frozen=True)
class AcqTolerances:
    """When an acquisition device's buffers mean what the contract says.

    ``min_valid``: fraction of buffers that must give a valid fix. ``bias_sigma``,
    ``spread_sigma``: largest mean and standard deviation of the fixes' errors along and
    across the true direction, in standard deviations of the CRB at the buffers' SNR
    (:mod:`hil.bringup.physics`). ``wiring_bearing_deg``: the wiring search's criterion, a
    median bearing error above which the channels are searched for a wrong order or
    polarity (a wiring fault turns bearings by tens of degrees or makes fixes invalid; a scale
    error leaves them right). ``time_offset_s``: largest clock offset (from the tone's phase;
    unambiguous within half a tone period). ``level_db``: largest level error of a channel.
    ``realtime_spread_sigma``: the spread accepted in a realtime run instead of
    ``spread_sigma``: there a buffer may be made from truth up to a period late (the emulated
    device extrapolates the states it has not yet received; a device's clock jitters), which
    adds to the errors a spread of the order of the bearing's change over a period that the
    CRB does not hold. Bias, range and the lockstep spread are judged as they are.
    """

    min_valid: float = 0.8
    bias_sigma: float = 1.0
    spread_sigma: float = 1.5
    realtime_spread_sigma: float = 4.0
    min_fixes: int = 5
    wiring_bearing_deg: float = 10.0
    time_offset_s: float = 0.001
    level_db: float = 3.0
    max_buffers: int = 200
    search_buffers: int = 24


@dataclass(frozen=True)
class _Localised:
    """The localizer core's fixes of every buffer under one wiring; rows per buffer."""

    valid: NDArray[np.bool_]
    e: NDArray[np.float64]  # (B, 2) body frame, m; zeros where invalid
    bearing_err_deg: NDArray[np.float64]  # inf where invalid
    snr_lin: NDArray[np.float64]  # (B, 4) per channel
    dphi: NDArray[np.float64]  # (B, 2) dphi_12, dphi_34, rad
    gate_db: float

    @property
    def valid_frac(self) -> float:
        return float(self.valid.mean()) if self.valid.size else 0.0

    @property
    def usable(self) -> NDArray[np.bool_]:
        """Buffers whose every channel's SNR passes the gate: their phases mean something."""
        return np.asarray(np.all(10.0 * np.log10(self.snr_lin) >= self.gate_db, axis=1))

    def median_bearing(self) -> float:
        v = self.bearing_err_deg[self.valid]
        return float(np.median(v)) if v.size else math.inf

    def coarse_fit(self, tol: AcqTolerances) -> bool:
        """The wiring search's criterion: enough valid fixes, bearings roughly right."""
        return self.valid_frac >= tol.min_valid and self.median_bearing() <= tol.wiring_bearing_deg


@dataclass(frozen=True)
class _Scene:
    """What the check knows of the run: the truth at each buffer's middle, the array, the
    tone and the localizer's settings; ``xm``, ``xr``: the device's and the signal model's
    complex tone bins (B, C)."""

    x: list[NDArray[np.float64]]
    e_true: NDArray[np.float64]
    depth_m: float
    hyd: NDArray[np.float64]
    tone: Tone
    cfg: LocalizerConfig
    n_samples: int
    xm: NDArray[np.complex128]
    xr: NDArray[np.complex128]

    @property
    def wavelength_m(self) -> float:
        return self.cfg.sound_speed_mps / self.tone.freq_hz

    @property
    def baselines_m(self) -> tuple[float, float]:
        return self.cfg.baseline_12_m, self.cfg.baseline_34_m

    def normalised(self, loc: _Localised) -> Normalised:
        """The valid fixes' errors in CRB standard deviations at their buffers' SNR."""
        v = loc.valid
        var_dd = path_difference_variance(loc.snr_lin[v], self.n_samples, self.wavelength_m)
        cov = crb_covariance(self.e_true[v], self.depth_m, self.hyd, var_dd)
        return normalise(loc.e[v], self.e_true[v], cov)

    def path_scale(self, loc: _Localised) -> PathScale:
        """The measured path differences (eq 18) against the true ones, on usable buffers."""
        u = loc.usable
        lam = self.wavelength_m
        dd_meas = loc.dphi[u] * lam / (2.0 * math.pi)
        dd_true = path_differences(self.e_true[u], self.depth_m, self.hyd)
        var_dd = path_difference_variance(loc.snr_lin[u], self.n_samples, lam)
        return fit_path_scale(dd_meas, dd_true, var_dd)


def _localise_all(scene: _Scene, wiring: Wiring, pick: Sequence[int] | None = None) -> _Localised:
    """Every buffer (or those in ``pick``) localised with ``wiring`` undone."""
    idx = range(len(scene.x)) if pick is None else pick
    valid, e, berr, snr, dphi = [], [], [], [], []
    for i in idx:
        fix = localize(wiring.correct(scene.x[i]), scene.depth_m, scene.cfg)
        valid.append(fix.valid)
        snr.append(10.0 ** (np.asarray(fix.channel_snr_db) / 10.0))
        dphi.append(np.asarray(fix.dphi_rad))
        e.append(np.asarray(fix.e_b_m))
        if fix.valid:
            berr.append(float(bearing_err_deg(fix.e_b_m[None, :], scene.e_true[i][None, :])[0]))
        else:
            berr.append(math.inf)
    return _Localised(
        np.array(valid, bool),
        np.array(e).reshape(-1, 2),
        np.array(berr),
        np.array(snr).reshape(-1, 4),
        np.array(dphi).reshape(-1, 2),
        scene.cfg.min_snr_db,
    )


def _tone_bins(
    x: Sequence[NDArray[np.float64]], freq_hz: float, fs_hz: float
) -> NDArray[np.complex128]:
    """(B, C) complex FFT value of each buffer's channels at the tone's bin."""
    out = []
    for xi in x:
        k = round(freq_hz * xi.shape[1] / fs_hz)
        out.append(np.fft.rfft(xi, axis=1)[:, k])
    return np.array(out)


def _reference_mismatch(w: Wiring, xm: NDArray[np.complex128], xr: NDArray[np.complex128]) -> float:
    """Mean per-channel phase misfit (rad) of the corrected tone bins against the reference,
    once the common phase (a time offset) is taken out."""
    xc = w.correct(xm.T).T / xr  # (B, C)
    common = np.angle(np.sum(xc / np.abs(xc), axis=1, keepdims=True))
    return float(np.mean(np.abs(np.angle(xc * np.exp(-1j * common)))))


def _buffers_with_truth(
    obs: Observed, truth: Truth, max_n: int
) -> tuple[list[AcqBuffer], NDArray[np.float64]]:
    bufs = [
        b
        for b in obs.of("buffer")
        if isinstance(b, AcqBuffer)
        and b.n_channels == 4
        and b.n_samples >= 8
        and truth.covers(b.t0_s, b.t0_s + b.n_samples / b.fs_hz)
    ]
    if len(bufs) > max_n:
        idx = np.linspace(0, len(bufs) - 1, max_n).round().astype(int)
        bufs = [bufs[i] for i in idx]
    t_mid = np.array([window_mid_time_s(b.t0_s, b.n_samples, b.fs_hz) for b in bufs])
    return bufs, t_mid


def _tone(obs: Observed) -> Tone:
    beacons = [m for m in obs.of("beacon") if isinstance(m, BeaconParams)]
    if beacons:
        b = beacons[-1]
        return Tone(b.freq_hz, b.amplitude, b.phase0_rad)
    sc = obs.scenario.ship
    return Tone(sc.beacon_freq_hz, sc.beacon_amplitude, math.radians(sc.beacon_phase0_deg))


def _localizer_cfg(
    ch: AcousticChannelConfig, core: LocalizerConfig, freq_hz: float
) -> LocalizerConfig:
    hyd = np.asarray(ch.hydrophones_m)
    return replace(
        core,
        fs_hz=ch.fs_hz,
        sound_speed_mps=ch.sound_speed_mps,
        baseline_12_m=float(np.linalg.norm(hyd[1] - hyd[0])),
        baseline_34_m=float(np.linalg.norm(hyd[3] - hyd[2])),
        expected_freq_hz=freq_hz,
    )


def _scene(
    obs: Observed, truth: Truth, bufs: list[AcqBuffer], t_mid: NDArray[np.float64]
) -> _Scene:
    ch = obs.scenario.acquisition.channel
    tone = _tone(obs)
    x = [np.asarray(b.samples, dtype=np.float64) / b.gain for b in bufs]
    # The noise-free buffers the contract's signal model gives for the same windows.
    ref_cfg = replace(ch, add_noise=False, quantize=False, phase_uncertainty_std_rad=0.0)
    rng = np.random.default_rng(0)
    ref = [
        synthesize_buffer(
            b.t0_s, truth.ship, truth.auv[:, :4], truth.depth_m, tone, ref_cfg, rng
        ).samples.astype(np.float64)
        for b in bufs
    ]
    fs = bufs[0].fs_hz
    return _Scene(
        x=x,
        e_true=truth.relative_body(t_mid),
        depth_m=truth.depth_m,
        hyd=np.asarray(ch.hydrophones_m, dtype=np.float64),
        tone=tone,
        cfg=_localizer_cfg(ch, obs.scenario.localizer.core, tone.freq_hz),
        n_samples=bufs[0].n_samples,
        xm=_tone_bins(x, tone.freq_hz, fs),
        xr=_tone_bins(ref, tone.freq_hz, fs),
    )


def check_acquisition(obs: Observed, tol: AcqTolerances | None = None) -> list[Check]:
    """Meaning of an acquisition device's buffers (see the module docstring)."""
    tol = tol or AcqTolerances()
    if obs.scenario.clock == "realtime":
        tol = replace(tol, spread_sigma=max(tol.spread_sigma, tol.realtime_spread_sigma))
    truth = truth_of(obs)
    if truth is None:
        return [Check(None, "acq meaning", "no ship/auv truth seen: nothing to compare with")]
    bufs, t_mid = _buffers_with_truth(obs, truth, tol.max_buffers)
    if not bufs:
        return [Check(None, "acq meaning", "no 4-channel buffer inside the truth's time span")]
    scene = _scene(obs, truth, bufs, t_mid)
    ident = _localise_all(scene, Wiring())
    diagnosis = _diagnose(scene, ident, tol)
    fixed = ident if diagnosis.wiring.identity else _localise_all(scene, diagnosis.wiring)
    return [
        _bearing_line(scene, ident, diagnosis, tol),
        diagnosis.line,
        _range_line(scene, fixed, diagnosis, tol),
        _time_offset_line(scene, diagnosis, tol),
        _level_line(diagnosis.wiring, scene.xm, scene.xr, bufs, tol),
        _snr_line(ident, scene.cfg.min_snr_db, obs.scenario.acquisition.channel.snr_db),
    ]


# ---------------------------------------------------------------------------------------------
# Wiring, or a sign


@dataclass(frozen=True)
class _Diagnosis:
    """What the channels' order and the delay's sign were found to be.

    ``wiring``: undone before the range, time-offset and level lines are judged (for a sign
    error, :data:`HALF_TURN`, which gives the same path differences); ``reversed``: the tone's
    phase follows ``t + d / c`` (judge the time offset against that); ``cause``: the likely
    cause the bearing line names ("" when the bearings are right); ``line``: ``acq wiring``.
    """

    wiring: Wiring
    reversed: bool
    cause: str
    line: Check


def _diagnose(scene: _Scene, ident: _Localised, tol: AcqTolerances) -> _Diagnosis:
    """The wiring line, after a sign error of the delay and a scale error (which loses the
    fixes near the horizon but leaves the bearings right) have been ruled in or out."""
    contract = "channel order and polarity as the contract (1 aft, 2 fwd, 3 port, 4 stbd)"
    if ident.coarse_fit(tol):
        return _Diagnosis(Wiring(), False, "", Check(True, "acq wiring", contract))
    scale = scene.path_scale(ident)
    if scale.negated():
        verdict = _sign_or_half_turn(scene, scale)
        if verdict is not None:
            return verdict
    if ident.median_bearing() <= tol.wiring_bearing_deg and scale.deviates() and scale.common > 0:
        cause = _scale_cause(scene, scale) + " (the fixes it lost are the invalid ones)"
        line = Check(True, "acq wiring", f"{contract}: the valid fixes' bearings are right")
        return _Diagnosis(Wiring(), False, cause, line)
    return _search_wiring(scene, tol)


def _sign_or_half_turn(scene: _Scene, scale: PathScale) -> _Diagnosis | None:
    """Both pairs' path differences negated: a delay of the wrong sign (``t + d / c``) or
    both pairs swapped. The two give the same phase differences, but not the same common
    phase: a reversed delay advances every channel by ``4 pi f d / c`` against the model,
    which follows the range; a swap leaves it where the clock puts it. None when the swap
    fits the common phase better (the wiring search then names it)."""
    f, c = scene.tone.freq_hz, scene.cfg.sound_speed_mps
    d_mid = hydrophone_ranges(scene.e_true, scene.depth_m, scene.hyd)  # (B, C)
    advance = 4.0 * math.pi * f * d_mid / c
    rev = scene.xm / (scene.xr * np.exp(1j * advance))
    swap = HALF_TURN.correct(scene.xm.T).T / scene.xr
    spread_rev = circular_spread_rad(np.angle(np.sum(rev / np.abs(rev), axis=1)))
    spread_swap = circular_spread_rad(np.angle(np.sum(swap / np.abs(swap), axis=1)))
    # How much the two hypotheses' common phases differ over the run: the range must change.
    tell = circular_spread_rad(np.mean(advance, axis=1))
    sign = (
        f"a sign error: the path differences are negated ({scale.per_pair[0]:+.2f} x and "
        f"{scale.per_pair[1]:+.2f} x the truth's on pairs 1-2 and 3-4), every bearing turned "
        "by 180 degrees; the delay's sign is reversed (t + d / c instead of t - d / c in "
        "eq 2, or the phase of the received tone negated)"
    )
    if tell < 0.3:
        both = (
            f"{sign}, or channels 1 and 2 swapped and channels 3 and 4 swapped (the array "
            "turned by 180 degrees): the range did not change enough in this run for the "
            "tone's common phase to tell them apart"
        )
        return _Diagnosis(
            HALF_TURN, False, both, Check(False, "acq wiring", "likely cause: " + both)
        )
    if spread_rev >= spread_swap:
        return None
    why = (
        f"the tone's common phase follows t + d / c (spread {spread_rev:.2f} rad over the "
        f"run, against {spread_swap:.2f} rad for channels 1/2 and 3/4 swapped)"
    )
    return _Diagnosis(
        HALF_TURN,
        True,
        f"{sign}; not a wiring fault: {why}",
        Check(
            None,
            "acq wiring",
            f"not judged: a sign error of the delay explains the fixes, not a wiring fault "
            f"({why}; see acq bearing vs truth)",
        ),
    )


def _search_wiring(scene: _Scene, tol: AcqTolerances) -> _Diagnosis:
    """The simplest wiring under which the bearings fit the truth, as a FAIL line naming it."""
    n = len(scene.x)
    pick = np.linspace(0, n - 1, min(n, tol.search_buffers)).round().astype(int)
    fitting = []
    cands = candidate_wirings(len(scene.x[0]))
    for w in cands:
        if w.identity:
            continue
        res = _localise_all(scene, w, pick.tolist())
        if res.coarse_fit(tol):
            mismatch = _reference_mismatch(w, scene.xm, scene.xr)
            fitting.append((w.complexity, mismatch, res.median_bearing(), w))
    if not fitting:
        text = (
            f"no channel order or polarity of {len(cands)} tried brings the bearings within "
            f"{tol.wiring_bearing_deg:g} deg: likely cause: a wrong array geometry, tone or "
            "timing between the channels, or no tone at all"
        )
        return _Diagnosis(Wiring(), False, "see acq wiring", Check(False, "acq wiring", text))
    fitting.sort(key=lambda f: (f[0], f[1], f[2]))
    w = fitting[0][3]
    full = _localise_all(scene, w)
    hyd_xy = scene.hyd[:, :2]
    text = (
        f"likely cause: {w.describe(hyd_xy)} (with that undone: median bearing error "
        f"{full.median_bearing():.1f} deg, {100 * full.valid_frac:.0f} % valid; "
        f"{len(fitting)} of {len(cands)} wirings fit, this is the simplest)"
    )
    if w == HALF_TURN:
        text += "; or a sign error of the delay (t + d / c), which the tone's phase did not fit"
    return _Diagnosis(w, False, "see acq wiring", Check(False, "acq wiring", text))


# ---------------------------------------------------------------------------------------------
# Bearing and range against the CRB


def _judge(norm: Normalised, which: int, tol: AcqTolerances) -> tuple[bool | None, str]:
    """(verdict, text) of the radial (0) or cross (1) normalised errors against the CRB."""
    if norm.n < tol.min_fixes:
        return None, f"{norm.n} valid fixes with a direction: too few to judge"
    bias, spread = norm.bias()[which], norm.spread()[which]
    allowed = norm.bias_allowed(tol.bias_sigma, tol.spread_sigma, which)
    ok = abs(bias) <= allowed and spread <= tol.spread_sigma
    text = (
        f"bias {bias:+.2f} sigma, spread {spread:.2f} sigma of the CRB over {norm.n} fixes "
        f"(accepted |bias| <= {allowed:.2f}: {tol.bias_sigma:g} + 3 standard errors of the "
        f"mean; spread <= {tol.spread_sigma:g})"
    )
    return ok, text


def _bearing_line(
    scene: _Scene, ident: _Localised, diagnosis: _Diagnosis, tol: AcqTolerances
) -> Check:
    norm = scene.normalised(ident)
    ok, judged = _judge(norm, 1, tol)
    crb_deg = norm.bearing_crb_deg()
    text = (
        f"{len(scene.x)} buffers localised: {100 * ident.valid_frac:.0f} % valid (>= "
        f"{100 * tol.min_valid:g} %), median bearing error {ident.median_bearing():.2f} deg "
        f"(CRB {crb_deg:.2f} deg at the buffers' SNR); in bearing: {judged}"
    )
    if diagnosis.cause:
        cause = diagnosis.cause
    elif ident.valid_frac < tol.min_valid:
        cause = "see acq SNR and the reasons of the fixes (too few valid)"
    elif ok is None or ok:
        return Check(ok, "acq bearing vs truth", text)
    else:
        cause = (
            f"the bearings are turned by {norm.mean_turn_deg():+.2f} deg on "
            "average: the array mounted turned against the body frame, or a delay between "
            "the channels"
        )
    return Check(False, "acq bearing vs truth", f"{text}; likely cause: {cause}")


def _scale_cause(scene: _Scene, scale: PathScale) -> str:
    """The scale of the path differences in words, the tone's frequency measured first."""
    f = scene.tone.freq_hz
    pick = np.linspace(0, len(scene.x) - 1, min(len(scene.x), 24)).round().astype(int)
    fs = scene.cfg.fs_hz
    measured = float(
        np.median([tone_frequency_hz(scene.x[i], fs, f, scene.cfg.freq_search_hz) for i in pick])
    )
    # The zoomed DFT of 50 ms resolves a tone to a few hundredths of a hertz at this SNR.
    tone = measured if abs(measured - f) > 0.1 else None
    return describe_scale(scale, scene.cfg.sound_speed_mps, scene.baselines_m, f, tone)


def _range_line(
    scene: _Scene, fixed: _Localised, diagnosis: _Diagnosis, tol: AcqTolerances
) -> Check:
    norm = scene.normalised(fixed)
    ok, judged = _judge(norm, 0, tol)
    undone = "" if diagnosis.wiring.identity else " (with the wiring or sign found undone)"
    rel = norm.relative_range_error()
    med_m = float(np.median(np.abs(norm.radial_m))) if norm.n else math.nan
    text = (
        f"horizontal range error median {med_m:.3f} m ({100 * rel:+.1f} % of the range){undone}; "
        f"{judged}"
    )
    if ok is False:
        scale = scene.path_scale(fixed)
        if scale.deviates():
            cause = _scale_cause(scene, scale)
        else:
            cause = (
                "a range bias that is not a scale of the path differences: the depth the "
                "device was placed at, or a fixed delay between the channels of a pair"
            )
        text += f"; likely cause: {cause}"
    return Check(ok, "acq range vs truth", text)


# ---------------------------------------------------------------------------------------------
# Time offset, level, SNR


def _time_offset_line(scene: _Scene, diagnosis: _Diagnosis, tol: AcqTolerances) -> Check:
    f = scene.tone.freq_hz
    if diagnosis.reversed:  # against the model with the delay reversed, as the device has it
        d_mid = hydrophone_ranges(scene.e_true, scene.depth_m, scene.hyd)
        adv = 4.0 * math.pi * f * d_mid / scene.cfg.sound_speed_mps
        xc = scene.xm / (scene.xr * np.exp(1j * adv))
    else:
        xc = diagnosis.wiring.correct(scene.xm.T).T / scene.xr
    per_buf = np.angle(np.sum(xc / np.abs(xc), axis=1))  # common phase of each buffer
    common = float(np.angle(np.mean(np.exp(1j * per_buf))))
    # Samples stamped t carry the sound of t - offset: their phase lags by 2 pi f offset.
    offset_s = -common / (2.0 * math.pi * f)
    spread_s = float(np.std(wrap_angle(per_buf - common))) / (2.0 * math.pi * f)
    period_ms = 1000.0 / f
    text = (
        f"time stamps {1000 * offset_s:+.3f} ms from the truth's (spread {1000 * spread_s:.3f} "
        f"ms; <= {1000 * tol.time_offset_s:g} ms); a pure tone repeats every {period_ms:g} ms, "
        f"so this is known modulo {period_ms:g} ms: a clock off by whole periods is not seen here"
    )
    ok = abs(offset_s) <= tol.time_offset_s
    if not ok:
        alias = offset_s - math.copysign(1.0 / f, offset_s)
        clock = (
            f"the device's clock or t0_s {1000 * offset_s:+.3f} ms off (or "
            f"{1000 * alias:+.3f} ms, or any whole number of {period_ms:g} ms periods more), "
            "or its samples delayed in its pipeline"
        )
        if spread_s > tol.time_offset_s:
            text += (
                f"; likely cause: the tone's phase drifts from buffer to buffer (spread "
                f"{1000 * spread_s:.3f} ms), not a fixed offset: a tone at another frequency "
                "than the beacon's (see acq range vs truth), or time stamps that jitter"
            )
        elif abs(abs(offset_s) - 0.5 / f) <= tol.time_offset_s:
            text += (
                f"; likely cause: all four channels inverted (one polarity for the whole "
                f"array): half a tone period, {period_ms / 2:g} ms, looks exactly like it; "
                f"else {clock}"
            )
        else:
            text += f"; likely cause: {clock}"
    return Check(ok, "acq time offset", text)


def _level_line(
    w: Wiring,
    xm: NDArray[np.complex128],
    xr: NDArray[np.complex128],
    bufs: Sequence[AcqBuffer],
    tol: AcqTolerances,
) -> Check:
    ratio = np.abs(w.correct(xm.T).T) / np.abs(xr)
    level_db = 20.0 * np.log10(np.median(ratio, axis=0))  # per channel (contract order)
    worst = int(np.argmax(np.abs(level_db)))
    per = ", ".join(f"{v:+.1f}" for v in level_db)
    text = f"level vs the signal model {per} dB by channel (|.| <= {tol.level_db:g} dB)"
    ints = [b for b in bufs if b.samples.dtype == np.int16]
    if ints:
        peak = max(float(np.max(np.abs(b.samples.astype(np.int32)))) for b in ints)
        clipped = sum(1 for b in ints if b.clipped)
        text += f"; int16 peak {peak:.0f} of 32767 counts, {clipped} clipped"
    ok = bool(np.all(np.abs(level_db) <= tol.level_db))
    if not ok:
        factor = 10 ** (level_db[worst] / 20.0)
        text += (
            f"; likely cause: samples are {factor:.3g} x what `gain` declares (wrong gain, "
            "counts per unit, or an amplifier not accounted for)"
        )
    return Check(ok, "acq level", text)


def _snr_line(ident: _Localised, gate_db: float, model_db: float) -> Check:
    snr = 10.0 * np.log10(np.min(ident.snr_lin, axis=1)) if ident.snr_lin.size else np.zeros(0)
    below = float(np.mean(snr < gate_db)) if snr.size else 1.0
    med = float(np.median(snr)) if snr.size else -math.inf
    text = (
        f"weakest channel's SNR median {med:.1f} dB (localizer's gate {gate_db:g} dB, "
        f"emulated channel {model_db:g} dB); {100 * below:.0f} % of buffers below the gate"
    )
    ok = below <= 0.1
    if not ok:
        text += "; likely cause: a weak or missing tone, a dead channel, or too much noise"
    return Check(ok, "acq SNR", text)
