"""Checks of meaning: does a device's output agree with the run's truth and with its emulated twin?

``hil check NAME`` (``hil/bringup/form.py``) first checks the form of NAME's messages (decode, rate,
sequence, windows); the functions here then judge what the numbers *mean*, over decoded
messages, the same way on a live run and on a recording (``--recording``), on the messages'
header times:

* **acquisition**: each buffer is localised with the project's localizer core at the true
  depth and compared with the true relative position of the ship (bearing and position); when
  they disagree, every wiring of the four channels (24 orders x polarity) is tried and the
  simplest that fits is named (fewest swaps and inversions: "channels 1 and 2 swapped:
  bearings mirrored in x"). Against the noise-free buffer the emulated channel would give for
  the same window (``services/acquisition/core.py``) it also estimates the device's time
  offset (from the tone's phase), its signal level (gain) and its SNR against the localizer's
  gate;
* **localizer**: fixes against truth: bias, and the spread against the fix's own covariance
  (mean NEES, 2 for a consistent 2-D estimate);
* **controller**, **plant**, **modem**: outputs against the emulated service replayed offline
  (:func:`replay_service`) on the same inputs; for the controller also the sign test (does
  the command push towards the ship the fix shows?).

Everything here is pure: decoded messages and configs in, :class:`Check` lines out.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.bringup.form import Check
from hil.harness.scenario import Scenario, service_config
from services.acquisition.core import AcousticChannelConfig, synthesize_buffer
from services.acquisition.core import BeaconParams as Tone
from services.localizer.core import LocalizerConfig, localize, window_mid_time_s
from shared.geometry import wrap_angle
from shared.protocol import (
    TOPICS,
    AcqBuffer,
    AuvState,
    BeaconParams,
    ClockTick,
    ControlMode,
    DecodeError,
    Fix,
    LinkStatus,
    Message,
    ShipState,
    ShipTelemetry,
    ThrustCommand,
    decode,
)
from shared.runtime import Outputs, RuntimeConfig, Service

_BY_SUFFIX = {t.suffix: t for t in TOPICS.values()}


# ---------------------------------------------------------------------------------------------
# What a run shows


@dataclass
class Observed:
    """Decoded messages of a run by topic name, each topic in arrival order.

    ``scenario`` holds the configs the emulated twins and the truth model use (the run's, when
    known; else the defaults); ``undecodable`` counts payloads dropped per topic.
    """

    msgs: dict[str, list[Message]]
    scenario: Scenario
    undecodable: dict[str, int] = field(default_factory=dict)
    order: list[tuple[str, int]] = field(default_factory=list)
    """Arrival order over all topics: (topic, index into ``msgs[topic]``)."""

    def of(self, topic: str) -> list[Message]:
        return self.msgs.get(topic, [])


def observe(items: Iterable[tuple[str, bytes]], scenario: Scenario) -> Observed:
    """Decode ``(key suffix, payload)`` items (``acq/buffer``, ...) of the known data topics."""
    msgs: dict[str, list[Message]] = {}
    bad: dict[str, int] = {}
    order: list[tuple[str, int]] = []
    for suffix, payload in items:
        topic = _BY_SUFFIX.get(suffix)
        if topic is None:
            continue
        try:
            msg = decode(payload, topic.message)
        except DecodeError:
            bad[topic.name] = bad.get(topic.name, 0) + 1
            continue
        into = msgs.setdefault(topic.name, [])
        order.append((topic.name, len(into)))
        into.append(msg)
    return Observed(msgs, scenario, bad, order)


# ---------------------------------------------------------------------------------------------
# Truth


def _merge_track(tracks: Iterable[NDArray[np.float64]], n_cols: int) -> NDArray[np.float64]:
    rows = [t for t in tracks if t.ndim == 2 and t.shape[1] == n_cols and len(t)]
    if not rows:
        return np.zeros((0, n_cols))
    arr = np.concatenate(rows)
    _, first = np.unique(arr[:, 0], return_index=True)  # sorted by time, one row per time
    return arr[first]


@dataclass(frozen=True)
class Truth:
    """The run's truth as tracks: ship rows ``[t_s, x_m, y_m]`` and AUV rows ``[t_s, x_m, y_m,
    psi_rad, u_mps, v_mps, r_rps]`` (world frame; psi unwrapped), and the AUV's depth."""

    ship: NDArray[np.float64]
    auv: NDArray[np.float64]
    depth_m: float

    @property
    def span_s(self) -> tuple[float, float]:
        lo = max(self.ship[0, 0], self.auv[0, 0])
        hi = min(self.ship[-1, 0], self.auv[-1, 0])
        return float(lo), float(hi)

    def covers(self, t0_s: float, t1_s: float) -> bool:
        lo, hi = self.span_s
        return lo - 1e-9 <= t0_s and t1_s <= hi + 1e-9

    def relative_body(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Ship position relative to the AUV in the AUV's body frame at times ``t_s``, (n, 2) m."""
        t = np.asarray(t_s, dtype=np.float64)
        dx = np.interp(t, self.ship[:, 0], self.ship[:, 1]) - np.interp(
            t, self.auv[:, 0], self.auv[:, 1]
        )
        dy = np.interp(t, self.ship[:, 0], self.ship[:, 2]) - np.interp(
            t, self.auv[:, 0], self.auv[:, 2]
        )
        psi = np.interp(t, self.auv[:, 0], self.auv[:, 3])
        c, s = np.cos(psi), np.sin(psi)
        return np.column_stack([c * dx + s * dy, -s * dx + c * dy])  # R(psi)^T (eq 13)


def truth_of(obs: Observed) -> Truth | None:
    """The truth tracks of a run, or None when either truth topic is missing."""
    ships = [m for m in obs.of("ship_truth") if isinstance(m, ShipState)]
    auvs = [m for m in obs.of("auv_truth") if isinstance(m, AuvState)]
    if not ships or not auvs:
        return None
    ship = _merge_track(
        [m.track for m in ships] + [np.array([[m.t_s, m.x_m, m.y_m]]) for m in ships], 3
    )
    auv = _merge_track(
        [m.track for m in auvs]
        + [np.array([[m.t_s, m.x_m, m.y_m, m.psi_rad, m.u_mps, m.v_mps, m.r_rps]]) for m in auvs],
        7,
    )
    auv[:, 3] = np.unwrap(auv[:, 3])
    return Truth(ship=ship, auv=auv, depth_m=float(auvs[-1].depth_m))


def _bearing_err_deg(e: NDArray[np.float64], e_true: NDArray[np.float64]) -> NDArray[np.float64]:
    """|bearing(e) - bearing(e_true)| in degrees, rows of (n, 2) body-frame vectors."""
    d = np.arctan2(e[:, 1], e[:, 0]) - np.arctan2(e_true[:, 1], e_true[:, 0])
    return np.degrees(np.abs(wrap_angle(d)))


# ---------------------------------------------------------------------------------------------
# Acquisition: wiring of the four channels


@dataclass(frozen=True)
class Wiring:
    """How a device's channels map to the hydrophones of the contract.

    ``perm[j]`` is the hydrophone (0-based) whose signal the device puts in channel ``j + 1``;
    channels in ``inverted`` (0-based) carry it with the opposite polarity.
    """

    perm: tuple[int, ...] = (0, 1, 2, 3)
    inverted: frozenset[int] = frozenset()

    @property
    def identity(self) -> bool:
        return self.perm == tuple(range(len(self.perm))) and not self.inverted

    @property
    def complexity(self) -> int:
        """Swaps (transpositions) needed for ``perm``, plus one per inverted channel."""
        seen, cycles = set(), 0
        for i in range(len(self.perm)):
            if i not in seen:
                cycles += 1
                j = i
                while j not in seen:
                    seen.add(j)
                    j = self.perm[j]
        return len(self.perm) - cycles + len(self.inverted)

    def correct(self, x: NDArray[Any]) -> NDArray[Any]:
        """The channels in contract order (undo this wiring), a new array; rows of ``x``."""
        out = np.empty_like(x)
        for j, h in enumerate(self.perm):
            out[h] = -x[j] if j in self.inverted else x[j]
        return out

    def describe(self, hydrophones_xy: NDArray[np.float64]) -> str:
        """E.g. ``channels 1 and 2 swapped: bearings mirrored in x (fore/aft)``."""
        parts = []
        seen: set[int] = set()
        for i in range(len(self.perm)):
            if i in seen or self.perm[i] == i:
                continue
            cyc, j = [], i
            while j not in seen:
                seen.add(j)
                cyc.append(j)
                j = self.perm[j]
            if len(cyc) == 2:
                parts.append(f"channels {cyc[0] + 1} and {cyc[1] + 1} swapped")
            else:
                carry = ", ".join(f"{c + 1} has hydrophone {self.perm[c] + 1}" for c in cyc)
                parts.append(f"channels rotated ({carry})")
        perm_text = " and ".join(parts)
        effect = permutation_effect(self.perm, hydrophones_xy)
        if perm_text and effect:
            perm_text += f": {effect}"
        inv = [f"channel {j + 1} inverted (polarity)" for j in sorted(self.inverted)]
        return "; ".join([p for p in [perm_text, *inv] if p]) or "as the contract"


def permutation_matrix(
    perm: Sequence[int], hydrophones_xy: NDArray[np.float64]
) -> NDArray[np.float64] | None:
    """The 2 x 2 map M with ``e_measured = M e_true`` of a channel permutation, or None.

    If channel j carries hydrophone ``perm[j]`` and ``p[perm[j]] = G p[j]`` for an orthogonal G
    (a symmetry of the array, positions ``p`` (4, 2) in the body frame), a source in direction
    ``s`` shows in direction ``G^T s``: M = G^T. Otherwise None (no rigid map of the fixes).
    """
    p = np.asarray(hydrophones_xy, dtype=np.float64)
    gt, *_ = np.linalg.lstsq(p, p[list(perm)], rcond=None)  # p @ X = p[perm] gives X = G^T
    if not np.allclose(p @ gt, p[list(perm)], atol=1e-6) or not np.allclose(
        gt.T @ gt, np.eye(2), atol=1e-6
    ):
        return None
    return np.asarray(gt, dtype=np.float64)


def permutation_effect(perm: Sequence[int], hydrophones_xy: NDArray[np.float64]) -> str:
    """What a channel permutation does to every fix, in words ("" when not rigid or none)."""
    m = permutation_matrix(perm, hydrophones_xy)
    if m is None:
        return ""
    if np.linalg.det(m) > 0:
        ang = round(math.degrees(math.atan2(m[1, 0], m[0, 0])))
        if ang == 0:
            return ""
        if abs(ang) == 180:
            return "bearings turned by 180 degrees (half turn)"
        return f"bearings turned by {ang:+d} degrees (quarter turn)"
    axis = round(math.degrees(math.atan2(m[1, 0], m[0, 0])) / 2.0) % 180
    return {
        0: "bearings mirrored in y (port/starboard)",
        90: "bearings mirrored in x (fore/aft)",
        45: "x and y exchanged (bearings mirrored about the +45 degree line)",
        135: "x and y exchanged with signs flipped (mirrored about the -45 degree line)",
    }.get(axis, f"bearings mirrored about the {axis} degree line")


def candidate_wirings(n: int = 4) -> list[Wiring]:
    """Every channel order, each with no inverted channel or one per pair (1/2, 3/4).

    Inverting both channels of a pair changes no phase difference, so those are left out.
    """
    pair_flips = [(), (0,), (1,)]
    out = []
    for perm in itertools.permutations(range(n)):
        for a, b in itertools.product(pair_flips, pair_flips):
            inv = frozenset([*a, *(2 + i for i in b)])
            out.append(Wiring(tuple(perm), inv))
    return out


# ---------------------------------------------------------------------------------------------
# Acquisition check


@dataclass(frozen=True)
class AcqTolerances:
    """When an acquisition device's buffers mean what the contract says.

    ``bearing_deg``, ``position_m``: median error of the localised buffers against truth;
    ``min_valid``: fraction of buffers that must give a valid fix; ``time_offset_s``: largest
    clock offset (from the tone's phase; unambiguous within half a tone period); ``level_db``:
    largest level error of a channel against the contract's signal model.
    """

    bearing_deg: float = 10.0
    position_m: float = 1.0
    min_valid: float = 0.8
    time_offset_s: float = 0.001
    level_db: float = 3.0
    max_buffers: int = 200
    search_buffers: int = 24


@dataclass(frozen=True)
class _Localised:
    valid: NDArray[np.bool_]
    bearing_err_deg: NDArray[np.float64]
    position_err_m: NDArray[np.float64]
    min_snr_db: NDArray[np.float64]

    @property
    def valid_frac(self) -> float:
        return float(self.valid.mean()) if self.valid.size else 0.0

    def median_bearing(self) -> float:
        v = self.bearing_err_deg[self.valid]
        return float(np.median(v)) if v.size else math.inf

    def median_position(self) -> float:
        v = self.position_err_m[self.valid]
        return float(np.median(v)) if v.size else math.inf

    def fits(self, tol: AcqTolerances) -> bool:
        return (
            self.valid_frac >= tol.min_valid
            and self.median_bearing() <= tol.bearing_deg
            and self.median_position() <= tol.position_m
        )


def _localise_all(
    x: Sequence[NDArray[np.float64]],
    e_true: NDArray[np.float64],
    depth_m: float,
    cfg: LocalizerConfig,
    wiring: Wiring,
) -> _Localised:
    valid, berr, perr, snr = [], [], [], []
    for xi, ei in zip(x, e_true, strict=True):
        fix = localize(wiring.correct(xi), depth_m, cfg)
        valid.append(fix.valid)
        snr.append(float(np.min(fix.channel_snr_db)))
        if fix.valid:
            e = np.asarray(fix.e_b_m)[None, :]
            berr.append(float(_bearing_err_deg(e, ei[None, :])[0]))
            perr.append(float(np.hypot(*(fix.e_b_m - ei))))
        else:
            berr.append(math.inf)
            perr.append(math.inf)
    return _Localised(np.array(valid, bool), np.array(berr), np.array(perr), np.array(snr))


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


def check_acquisition(obs: Observed, tol: AcqTolerances | None = None) -> list[Check]:
    """Meaning of an acquisition device's buffers (see the module docstring)."""
    tol = tol or AcqTolerances()
    truth = truth_of(obs)
    if truth is None:
        return [Check(None, "acq meaning", "no ship/auv truth seen: nothing to compare with")]
    bufs, t_mid = _buffers_with_truth(obs, truth, tol.max_buffers)
    if not bufs:
        return [Check(None, "acq meaning", "no 4-channel buffer inside the truth's time span")]
    ch = obs.scenario.acquisition.channel
    tone = _tone(obs)
    loc_cfg = _localizer_cfg(ch, obs.scenario.localizer.core, tone.freq_hz)
    x = [np.asarray(b.samples, dtype=np.float64) / b.gain for b in bufs]
    e_true = truth.relative_body(t_mid)
    ident = _localise_all(x, e_true, truth.depth_m, loc_cfg, Wiring())
    hyd_xy = np.asarray(ch.hydrophones_m)[:, :2]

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
    xm, xr = _tone_bins(x, tone.freq_hz, fs), _tone_bins(ref, tone.freq_hz, fs)

    out = [_geometry_line(ident, tol, len(bufs))]
    wiring = Wiring()
    if ident.fits(tol):
        out.append(
            Check(
                True,
                "acq wiring",
                "channel order and polarity as the contract (1 aft, 2 fwd, 3 port, 4 stbd)",
            )
        )
    else:
        wiring, line = _search_wiring(x, e_true, truth.depth_m, loc_cfg, xm, xr, hyd_xy, tol)
        out.append(line)
    out.append(_time_offset_line(wiring, xm, xr, tone.freq_hz, tol))
    out.append(_level_line(wiring, xm, xr, bufs, tol))
    out.append(_snr_line(ident, loc_cfg.min_snr_db, ch.snr_db))
    return out


def _geometry_line(ident: _Localised, tol: AcqTolerances, n: int) -> Check:
    text = (
        f"{n} buffers localised: {100 * ident.valid_frac:.0f} % valid, median bearing error "
        f"{ident.median_bearing():.1f} deg (<= {tol.bearing_deg:g}), position error "
        f"{ident.median_position():.2f} m (<= {tol.position_m:g})"
    )
    if not ident.fits(tol):
        text += "; likely cause: see acq wiring"
    return Check(ident.fits(tol), "acq bearing vs truth", text)


def _search_wiring(
    x: Sequence[NDArray[np.float64]],
    e_true: NDArray[np.float64],
    depth_m: float,
    cfg: LocalizerConfig,
    xm: NDArray[np.complex128],
    xr: NDArray[np.complex128],
    hyd_xy: NDArray[np.float64],
    tol: AcqTolerances,
) -> tuple[Wiring, Check]:
    """The simplest wiring under which the buffers fit the truth, as a FAIL line naming it."""
    n = len(x)
    pick = np.linspace(0, n - 1, min(n, tol.search_buffers)).round().astype(int)
    xs, es = [x[i] for i in pick], e_true[pick]
    fitting = []
    cands = candidate_wirings(len(x[0]))
    for w in cands:
        if w.identity:
            continue
        res = _localise_all(xs, es, depth_m, cfg, w)
        if res.fits(tol):
            fitting.append((w.complexity, _reference_mismatch(w, xm, xr), res.median_bearing(), w))
    if not fitting:
        return Wiring(), Check(
            False,
            "acq wiring",
            f"no channel order or polarity of {len(cands)} tried makes the bearings fit: "
            "likely cause: a wrong array geometry, sound speed or tone, or no tone at all",
        )
    fitting.sort(key=lambda f: (f[0], f[1], f[2]))
    w = fitting[0][3]
    full = _localise_all(x, e_true, depth_m, cfg, w)
    return w, Check(
        False,
        "acq wiring",
        f"likely cause: {w.describe(hyd_xy)} (with that undone: median bearing error "
        f"{full.median_bearing():.1f} deg, {100 * full.valid_frac:.0f} % valid; "
        f"{len(fitting)} of {len(cands)} wirings fit, this is the simplest)",
    )


def _time_offset_line(
    w: Wiring,
    xm: NDArray[np.complex128],
    xr: NDArray[np.complex128],
    freq_hz: float,
    tol: AcqTolerances,
) -> Check:
    xc = w.correct(xm.T).T / xr
    per_buf = np.angle(np.sum(xc / np.abs(xc), axis=1))  # common phase of each buffer
    common = float(np.angle(np.mean(np.exp(1j * per_buf))))
    # Samples stamped t carry the sound of t - offset: their phase lags by 2 pi f offset.
    offset_s = -common / (2.0 * math.pi * freq_hz)
    spread_s = float(np.std(wrap_angle(per_buf - common))) / (2.0 * math.pi * freq_hz)
    half = 0.5 / freq_hz
    text = (
        f"time stamps {1000 * offset_s:+.3f} ms from the truth's (spread {1000 * spread_s:.3f} "
        f"ms; from the tone's phase, known modulo {1000 / freq_hz:g} ms; <= "
        f"{1000 * tol.time_offset_s:g} ms)"
    )
    ok = abs(offset_s) <= tol.time_offset_s
    if not ok:
        text += (
            f"; likely cause: the device's clock or t0_s is {1000 * offset_s:+.3f} ms off "
            f"(or {1000 * (offset_s - math.copysign(2 * half, offset_s)):+.3f} ms, ...), "
            "or its samples are delayed in its pipeline"
        )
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
    snr = ident.min_snr_db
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


# ---------------------------------------------------------------------------------------------
# Localizer


@dataclass(frozen=True)
class LocTolerances:
    """Largest bias (m) and mean NEES range of valid fixes; smallest valid fraction."""

    bias_m: float = 0.5
    nees_max: float = 20.0
    nees_min: float = 0.05
    min_valid: float = 0.7


def check_localizer(obs: Observed, tol: LocTolerances | None = None) -> list[Check]:
    """Fixes against the truth at their times: bias, and spread against their covariance."""
    tol = tol or LocTolerances()
    truth = truth_of(obs)
    fixes = [f for f in obs.of("fix") if isinstance(f, Fix)]
    if truth is None or not fixes:
        return [Check(None, "loc meaning", "no truth or no fix seen: nothing to compare")]
    lo, hi = truth.span_s
    inside = [f for f in fixes if lo <= f.t_s <= hi]
    good = [f for f in inside if f.valid]
    frac = len(good) / max(len(inside), 1)
    out = [
        Check(
            frac >= tol.min_valid,
            "loc valid fixes",
            f"{len(good)} of {len(inside)} valid ({100 * frac:.0f} %, >= {100 * tol.min_valid:g} %)"
            + ("" if frac >= tol.min_valid else "; likely cause: see the reasons in its fixes"),
        )
    ]
    if len(good) < 3:
        return out
    e = np.array([[f.e_x_m, f.e_y_m] for f in good])
    e_true = truth.relative_body(np.array([f.t_s for f in good]))
    d = e - e_true
    bias = d.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    berr = float(np.median(_bearing_err_deg(e, e_true)))
    ok = float(np.hypot(*bias)) <= tol.bias_m
    text = (
        f"bias ({bias[0]:+.2f}, {bias[1]:+.2f}) m (|.| <= {tol.bias_m:g}), RMS error {rms:.2f} "
        f"m, median bearing error {berr:.1f} deg"
    )
    if not ok:
        text += "; likely cause: " + _loc_bias_cause(e, e_true)
    out.append(Check(ok, "loc bias vs truth", text))
    nees = []
    for di, f in zip(d, good, strict=True):
        cov = np.array([[f.cov_xx, f.cov_xy], [f.cov_xy, f.cov_yy]])
        if np.linalg.det(cov) > 1e-18:
            nees.append(float(di @ np.linalg.solve(cov, di)))
    if not nees:
        out.append(Check(False, "loc spread vs cov", "every fix's covariance is singular"))
        return out
    mean_nees = float(np.mean(nees))
    ok = tol.nees_min <= mean_nees <= tol.nees_max
    text = (
        f"mean NEES {mean_nees:.2f} over {len(nees)} fixes (2 if the covariance is right; "
        f"accepted {tol.nees_min:g} .. {tol.nees_max:g})"
    )
    if not ok:
        text += "; likely cause: " + (
            f"covariance too small (overconfident by about {mean_nees / 2:.3g} x)"
            if mean_nees > tol.nees_max
            else f"covariance too large (pessimistic by about {2 / mean_nees:.3g} x)"
        )
    out.append(Check(ok, "loc spread vs cov", text))
    return out


def _loc_bias_cause(e: NDArray[np.float64], e_true: NDArray[np.float64]) -> str:
    flip_x = float(np.mean(e[:, 0] * e_true[:, 0] < 0)) > 0.7
    flip_y = float(np.mean(e[:, 1] * e_true[:, 1] < 0)) > 0.7
    upstream = "check the acquisition device first (hil check acquisition)"
    if flip_x and flip_y:
        return f"fixes point away from the ship (half turn: a sign error, or {upstream})"
    if flip_x:
        return f"fixes mirrored fore/aft (channels 1 and 2 swapped upstream? {upstream})"
    if flip_y:
        return f"fixes mirrored port/starboard (channels 3 and 4 swapped upstream? {upstream})"
    return f"a biased estimate (depth, sound speed or baseline wrong), or {upstream}"


# ---------------------------------------------------------------------------------------------
# Replaying an emulated service on recorded inputs


class _Capture(Outputs):
    """Outputs that keep what the service publishes instead of sending it."""

    def __init__(self) -> None:
        self.published: list[tuple[str, Message]] = []

    def publish(self, topic: str, msg: Message) -> Message:
        self.published.append((topic, msg))
        return msg


def replay_service(
    cls: type[Service[Any]],
    cfg: Any,
    inputs: Mapping[str, Sequence[Message]],
    step_times_s: Sequence[float],
    runtime: RuntimeConfig,
    prime: Callable[[Any], None] | None = None,
) -> list[tuple[str, Message]]:
    """Run the emulated ``cls`` offline on recorded inputs: its outputs, in order.

    Before the step at ``t`` the service takes in each input message whose header time is at
    most ``t`` (inputs from a ``PREV_TICK`` producer: at most ``t - dt_s``), in arrival order;
    this is the lockstep rule of ``docs/architecture.md`` expressed on header times.
    ``prime``, when given, sets the new service's state first (a replay joining mid-run).
    """
    out = _Capture()
    svc = cls(cfg, runtime, out)
    if prime is not None:
        prime(svc)
    prev = set(cls.PREV_TICK)
    queues = {n: list(inputs.get(n, ())) for n in cls.INPUTS}
    pos = dict.fromkeys(queues, 0)
    for t in sorted(step_times_s):
        for name, q in queues.items():
            cut = t - (runtime.dt_s if TOPICS[name].publisher in prev else 0.0) + 1e-9
            while pos[name] < len(q) and q[pos[name]].t_s <= cut:
                svc.on_message(name, q[pos[name]])
                pos[name] += 1
        svc.step(t, round(t / runtime.dt_s))
    return out.published


def _lockstep_ticks(obs: Observed) -> list[float] | None:
    """The lockstep clock's tick times, or None when the run was not lockstep."""
    ticks = [m.t_s for m in obs.of("tick") if isinstance(m, ClockTick)]
    if len(ticks) >= 3 and max(np.diff(ticks)) < 0.5:
        return ticks
    return None


def replay_in_arrival_order(
    cls: type[Service[Any]],
    cfg: Any,
    obs: Observed,
    out_topic: str,
    runtime: RuntimeConfig,
    prime: Callable[[Any], None] | None = None,
) -> list[tuple[str, Message]]:
    """Realtime: run the emulated ``cls`` on the run's messages in the order they arrived.

    A realtime service steps when its trigger arrives (or on its timer) with whatever inputs
    it has by then. Replayed here: inputs are taken in as they arrived at the recorder, and
    the twin steps where the device published ``out_topic`` (at that message's time); a
    timer-driven service (the plant) also steps up to each input's header time before taking
    it in, so a command holds from when it was sent. Exact only in lockstep
    (:func:`replay_service`); in realtime the arrival order is the recorder's, not the
    device's, so small differences remain.
    """
    out = _Capture()
    svc = cls(cfg, replace(runtime, clock="realtime"), out)
    if prime is not None:
        prime(svc)
    inputs, timer = set(cls.INPUTS), cls.REALTIME_TRIGGER is None
    for topic, i in obs.order:
        msg = obs.msgs[topic][i]
        if topic in inputs:
            if timer:
                svc.step(msg.t_s, -1)
            svc.on_message(topic, msg)
        elif topic == out_topic:
            svc.step(msg.t_s, -1)
    return out.published


def _runtime(obs: Observed) -> RuntimeConfig:
    sc = obs.scenario
    return RuntimeConfig(clock="lockstep", dt_s=sc.dt_s, seed=sc.seed)


@dataclass(frozen=True)
class FieldDiff:
    """Device minus twin for one output field over the messages both produced."""

    name: str
    n: int
    max_abs: float
    rms: float
    first_part_s: float | None  # first header time the difference exceeded ``tolerance``
    tolerance: float


def field_diffs(
    device: Sequence[Message], twin: Sequence[Message], fields: Mapping[str, float]
) -> list[FieldDiff]:
    """Per field (name -> tolerance): max and RMS difference over messages paired by time."""
    by_t = {round(m.t_s, 6): m for m in twin}
    pairs = [(m, by_t[round(m.t_s, 6)]) for m in device if round(m.t_s, 6) in by_t]
    out = []
    for name, tol_f in fields.items():
        if not pairs:
            out.append(FieldDiff(name, 0, math.nan, math.nan, None, tol_f))
            continue
        d = np.array([float(getattr(a, name)) - float(getattr(b, name)) for a, b in pairs])
        if name.endswith("_rad"):
            d = np.asarray(wrap_angle(d))
        over = np.flatnonzero(np.abs(d) > tol_f)
        first = float(pairs[int(over[0])][0].t_s) if over.size else None
        rms = float(np.sqrt(np.mean(d * d)))
        out.append(FieldDiff(name, len(pairs), float(np.max(np.abs(d))), rms, first, tol_f))
    return out


REALTIME_RMS_FACTOR = 20.0
"""Realtime: a twin replayed in the recorder's arrival order sees its inputs a little
differently from the device (which nav came before which fix), so the line is judged on the
RMS difference, against this many times each field's tolerance; lockstep is judged on every
message against the tolerance itself."""


def _diff_line(what: str, diffs: Sequence[FieldDiff], cause: str, realtime: bool = False) -> Check:
    if not diffs or diffs[0].n == 0:
        return Check(None, what, "no output of the device matches a twin output in time")
    parts = [f"{d.name} max {d.max_abs:.3g} rms {d.rms:.3g} (tol {d.tolerance:g})" for d in diffs]
    parted = [d for d in diffs if d.first_part_s is not None]
    bad = [d for d in diffs if d.rms > REALTIME_RMS_FACTOR * d.tolerance] if realtime else parted
    text = f"{diffs[0].n} paired: " + ", ".join(parts)
    if parted:
        first = min(parted, key=lambda d: d.first_part_s or 0.0)
        text += f"; parts first at t = {first.first_part_s:.2f} s on {first.name}"
    if realtime:
        text += f" (realtime: judged on RMS <= {REALTIME_RMS_FACTOR:g} x tol)"
    if bad:
        text += f"; {cause}"
    return Check(not bad, what, text)


def _twin_outputs(
    obs: Observed,
    name: str,
    topic: str,
    dev: Sequence[Message],
    prime: Callable[[Any], None] | None = None,
    from_s: float = -math.inf,
) -> list[Message]:
    from services.registry import service_class

    cls = service_class(name)
    cfg, rt = service_config(obs.scenario, name), _runtime(obs)
    ticks = _lockstep_ticks(obs)
    if ticks is None:
        pub = replay_in_arrival_order(cls, cfg, obs, topic, rt, prime)
    else:
        ticks = [t for t in ticks if t > from_s + 1e-9]
        pub = replay_service(cls, cfg, {n: obs.of(n) for n in cls.INPUTS}, ticks, rt, prime)
    return [m for t, m in pub if t == topic]


def _plant_primer(first: AuvState) -> Callable[[Any], None]:
    """Start a replayed plant from the device's first state (a live check or a recording
    that joined mid-run), not from the scenario's start pose."""

    def prime(svc: Any) -> None:
        x = [first.x_m, first.y_m, first.psi_rad, first.u_mps, first.v_mps, first.r_rps]
        svc.x = np.array(x)
        svc.n_steps = round(first.t_s / svc.cfg.dt_s)
        svc.t_s = svc.n_steps * svc.cfg.dt_s
        svc.track = [(svc.t_s, *x)]
        svc.next_publish_s = first.t_s + svc.cfg.publish_period_s

    return prime


CONTROLLER_FIELDS = {"tau_surge_n": 1.0, "tau_sway_n": 1.0, "tau_yaw_nm": 1.0}
PLANT_FIELDS = {
    "x_m": 0.05,
    "y_m": 0.05,
    "psi_rad": math.radians(1.0),
    "u_mps": 0.02,
    "v_mps": 0.02,
    "r_rps": 0.01,
}
MODEM_FIELDS = {"in_cone": 0.5, "link_up": 0.5, "bitrate_bps": 1e3, "d_m": 0.01}


def check_controller(obs: Observed, fields: Mapping[str, float] | None = None) -> list[Check]:
    """Commands against the emulated controller on the same inputs, and the sign test."""
    dev = [m for m in obs.of("thrust") if isinstance(m, ThrustCommand)]
    if not dev:
        return [Check(None, "ctrl meaning", "no thrust command seen")]
    twin = _twin_outputs(obs, "controller", "thrust", dev)
    judged = dev
    tel = [m for m in obs.of("telemetry") if isinstance(m, ShipTelemetry)]
    if dev[0].t_s > 0.5 and tel:
        # Joined mid-run (a live check): the twin has the ship's heading reference only from
        # the first telemetry packet it sees, so the commands before it are not comparable.
        judged = [m for m in dev if m.t_s > tel[0].t_s + 1e-9]
    out = [
        _diff_line(
            "ctrl vs emulated twin",
            field_diffs(judged, twin, fields or CONTROLLER_FIELDS),
            "likely cause: another control law or gains, a unit or frame error (see the sign test)",
            _lockstep_ticks(obs) is None,
        )
    ]
    out.append(sign_test(dev, [f for f in obs.of("fix") if isinstance(f, Fix)]))
    return out


def sign_test(
    cmds: Sequence[ThrustCommand], fixes: Sequence[Fix], min_range_m: float = 1.0
) -> Check:
    """Does each PD/MPC command's horizontal force push towards the ship its fix shows?"""
    by_seq = {f.buffer_seq: f for f in fixes if f.valid}
    dots = []
    for c in cmds:
        f = by_seq.get(c.fix_seq)
        if f is None or c.mode not in (ControlMode.PD, ControlMode.MPC, ControlMode.MPC_FALLBACK):
            continue
        e = np.array([f.e_x_m, f.e_y_m])
        tau = np.array([c.tau_surge_n, c.tau_sway_n])
        if np.hypot(*e) < min_range_m or np.hypot(*tau) < 1e-9:
            continue
        dots.append(float(e @ tau) / float(np.hypot(*e) * np.hypot(*tau)))
    if not dots:
        return Check(
            None, "ctrl sign test", f"no command from a valid fix beyond {min_range_m:g} m"
        )
    frac = float(np.mean(np.array(dots) > 0))
    ok = frac >= 0.5
    text = (
        f"the horizontal force points towards the ship in {100 * frac:.0f} % of {len(dots)} "
        f"commands with the ship beyond {min_range_m:g} m (>= 50 %)"
    )
    if not ok:
        text += (
            "; likely cause: a sign error (surge or sway negated, or the fix read in the "
            "wrong frame)"
        )
    return Check(ok, "ctrl sign test", text)


def check_plant(obs: Observed, fields: Mapping[str, float] | None = None) -> list[Check]:
    """States against the emulated plant integrated under the same commands."""
    dev = [m for m in obs.of("auv_truth") if isinstance(m, AuvState)]
    if not dev:
        return [Check(None, "plant meaning", "no auv/truth seen")]
    if dev[0].t_s > 1e-9:  # joined mid-run: the twin starts where the device was
        twin = _twin_outputs(obs, "plant", "auv_truth", dev, _plant_primer(dev[0]), dev[0].t_s)
    else:
        twin = _twin_outputs(obs, "plant", "auv_truth", dev)
    return [
        _diff_line(
            "plant vs emulated twin",
            field_diffs(dev, twin, fields or PLANT_FIELDS),
            "likely cause: different vehicle parameters or start pose, a thrust sign or "
            "frame error, or commands applied a tick late or early",
            _lockstep_ticks(obs) is None,
        )
    ]


def check_modem(obs: Observed, fields: Mapping[str, float] | None = None) -> list[Check]:
    """Link flags and rate against the cone geometry of the same truth (eqs 5-10)."""
    dev = [m for m in obs.of("link") if isinstance(m, LinkStatus)]
    if not dev:
        return [Check(None, "modem meaning", "no modem/link seen")]
    twin = [m for m in _twin_outputs(obs, "modem", "link", dev) if isinstance(m, LinkStatus)]
    by_t = {round(m.t_s, 6): m for m in twin}
    pairs = [(m, by_t[round(m.t_s, 6)]) for m in dev if round(m.t_s, 6) in by_t]
    # Rates and lengths where the flags agree (the flags are judged on their own below). In
    # realtime the rate is left out: it is steep in the geometry, and which truth pair the
    # device used at each step (this ship state or the last) is not in the recording.
    realtime = _lockstep_ticks(obs) is None
    same = {round(a.t_s, 6) for a, b in pairs if (a.in_cone, a.link_up) == (b.in_cone, b.link_up)}
    skip = ("in_cone", "link_up", "bitrate_bps") if realtime else ("in_cone", "link_up")
    out = [
        _diff_line(
            "modem vs cone geometry",
            field_diffs(
                [m for m in dev if round(m.t_s, 6) in same],
                twin,
                fields or {k: v for k, v in MODEM_FIELDS.items() if k not in skip},
            ),
            "likely cause: another cone half-angle or link budget, or flags from stale truth",
            realtime,
        )
    ]
    if pairs:
        flags = np.array([(a.in_cone == b.in_cone) and (a.link_up == b.link_up) for a, b in pairs])
        up_dev = sum(a.link_up for a, _ in pairs)
        up_twin = sum(b.link_up for _, b in pairs)
        ok = float(flags.mean()) >= 0.99
        text = (
            f"flags agree in {100 * flags.mean():.1f} % of {len(pairs)} periods (>= 99 %); "
            f"link up {up_dev} (device) vs {up_twin} (geometry)"
        )
        if not ok:
            text += "; likely cause: " + (
                "link reported up outside the cone"
                if up_dev > up_twin
                else "link reported down inside the cone"
            )
        out.append(Check(ok, "modem link flags", text))
    return out


CHECKS: dict[str, Callable[[Observed], list[Check]]] = {
    "acquisition": check_acquisition,
    "localizer": check_localizer,
    "controller": check_controller,
    "plant": check_plant,
    "modem": check_modem,
}


def meaning_checks(name: str, obs: Observed) -> list[Check]:
    """Every check of meaning for service ``name`` (ship: none; its truth is the reference)."""
    fn = CHECKS.get(name)
    if name == "ship":
        return [Check(None, "meaning", "ship is the truth itself: nothing to compare it with")]
    if fn is None:
        return [Check(None, "meaning", f"no check of meaning for {name} (hil/bringup/meaning.py)")]
    return fn(obs)
