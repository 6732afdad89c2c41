"""Checks of meaning: does a device's output agree with the run's truth and with its emulated twin?

``hil check NAME`` (``hil/bringup/form.py``) first checks the form of NAME's messages (decode, rate,
sequence, windows); the functions here then judge what the numbers *mean*, over decoded
messages, the same way on a live run and on a recording (``--recording``), on the messages'
header times. What each service must do is its contract (``docs/contracts/NAME.md``):

* **acquisition** (:mod:`hil.bringup.acq_meaning`): each buffer localised with the project's
  localizer core at the true depth and compared with the true relative position of the ship,
  in standard deviations of the Cramer-Rao bound at the buffers' SNR
  (:mod:`hil.bringup.physics`); a wrong wiring, a sign or a scale of the path differences is
  named; against the noise-free buffer of the signal model also the time offset, the level and
  the SNR;
* **localizer**: fixes against truth: bias and spread against the CRB at the fixes' SNR, and
  the spread against the fix's own covariance (mean NEES, 2 for a consistent 2-D estimate);
* **controller** (:mod:`hil.bringup.ctrl_meaning`): its contract (limits, timing, sign, the
  response to the fixes, braking without a valid fix); the distance from the project's law is
  information;
* **plant**, **modem**: outputs against the emulated service replayed offline
  (:func:`hil.bringup.twin.replay_service`) on the same inputs.

Everything here is pure: decoded messages and configs in, :class:`Check` lines out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.bringup.acq_meaning import check_acquisition
from hil.bringup.ctrl_meaning import check_controller
from hil.bringup.form import Check
from hil.bringup.observed import Observed, Truth, bearing_err_deg, observe, truth_of
from hil.bringup.physics import crb_covariance, normalise, path_difference_variance
from hil.bringup.twin import diff_line, field_diffs, lockstep_ticks, twin_outputs
from shared.protocol import AuvState, Fix, LinkStatus

__all__ = [
    "Observed",
    "check_acquisition",
    "check_controller",
    "check_localizer",
    "check_modem",
    "check_plant",
    "meaning_checks",
    "observe",
]


# ---------------------------------------------------------------------------------------------
# Localizer


@dataclass(frozen=True)
class LocTolerances:
    """What the localizer check accepts.

    ``min_valid``: smallest fraction of valid fixes. ``bias_sigma``, ``spread_sigma``: largest
    mean and standard deviation of the errors along and across the true direction, in
    standard deviations of the CRB at the fix's SNR (:mod:`hil.bringup.physics`; a smoother
    brings the spread below 1). ``nees_min``, ``nees_max``: the mean NEES of the errors against
    the fix's own covariance (2 when it is right).
    """

    min_valid: float = 0.7
    bias_sigma: float = 1.0
    spread_sigma: float = 1.5
    min_fixes: int = 5
    nees_max: float = 20.0
    nees_min: float = 0.05


def check_localizer(obs: Observed, tol: LocTolerances | None = None) -> list[Check]:
    """Fixes against the truth at their times: bias and spread against the CRB, and the
    spread against their own covariance."""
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
    out += _crb_lines(obs, truth, good, e, e_true, tol)
    out.append(_nees_line(good, e - e_true, tol))
    return out


def _crb_of_fixes(
    obs: Observed, truth: Truth, good: list[Fix], e_true: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(n, 2, 2) CRB covariance at the true geometry, each fix's SNR on all four channels."""
    sc = obs.scenario
    ch, core = sc.acquisition.channel, sc.localizer.core
    freq = core.expected_freq_hz or sc.ship.beacon_freq_hz
    snr = 10.0 ** (np.array([max(f.snr_db, core.min_snr_db) for f in good]) / 10.0)
    var_dd = path_difference_variance(
        np.repeat(snr[:, None], 4, axis=1), ch.n_samples, core.sound_speed_mps / freq
    )
    return crb_covariance(e_true, truth.depth_m, np.asarray(ch.hydrophones_m), var_dd)


def _crb_lines(
    obs: Observed,
    truth: Truth,
    good: list[Fix],
    e: NDArray[np.float64],
    e_true: NDArray[np.float64],
    tol: LocTolerances,
) -> list[Check]:
    """Bias and spread of the fixes in standard deviations of the CRB."""
    norm = normalise(e, e_true, _crb_of_fixes(obs, truth, good, e_true))
    d = e - e_true
    bias = d.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    berr = float(np.median(bearing_err_deg(e, e_true)))
    text = (
        f"bias ({bias[0]:+.3f}, {bias[1]:+.3f}) m, RMS error {rms:.3f} m, median bearing error "
        f"{berr:.2f} deg"
    )
    if norm.n < tol.min_fixes:
        return [Check(None, "loc bias vs truth", f"{text}; too few fixes with a direction")]
    (b_r, b_c), (s_r, s_c) = norm.bias(), norm.spread()
    lim_r = norm.bias_allowed(tol.bias_sigma, tol.spread_sigma, 0)
    lim_c = norm.bias_allowed(tol.bias_sigma, tol.spread_sigma, 1)
    ok = abs(b_r) <= lim_r and abs(b_c) <= lim_c
    text += (
        f"; in CRB sigma at the fixes' SNR: in range {b_r:+.2f} (|.| <= {lim_r:.2f}), in "
        f"bearing {b_c:+.2f} (|.| <= {lim_c:.2f}; {tol.bias_sigma:g} + 3 standard errors of "
        "the mean)"
    )
    if not ok:
        text += "; likely cause: " + _loc_bias_cause(
            e, e_true, norm.relative_range_error(), b_r, b_c
        )
    spread_ok = s_r <= tol.spread_sigma and s_c <= tol.spread_sigma
    spread = (
        f"spread {s_r:.2f} in range, {s_c:.2f} in bearing, in CRB sigma at the fixes' "
        f"SNR (<= {tol.spread_sigma:g}; a smoother brings it below 1)"
    )
    if not spread_ok:
        spread += (
            "; likely cause: more scatter than the SNR allows: phases from another bin than "
            "the tone's, a window that loses SNR, or noise added upstream"
        )
    return [
        Check(ok, "loc bias vs truth", text),
        Check(spread_ok, "loc spread vs CRB", spread),
    ]


def _nees_line(good: list[Fix], d: NDArray[np.float64], tol: LocTolerances) -> Check:
    nees = []
    for di, f in zip(d, good, strict=True):
        cov = np.array([[f.cov_xx, f.cov_xy], [f.cov_xy, f.cov_yy]])
        if np.linalg.det(cov) > 1e-18:
            nees.append(float(di @ np.linalg.solve(cov, di)))
    if not nees:
        return Check(False, "loc spread vs cov", "every fix's covariance is singular")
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
    return Check(ok, "loc spread vs cov", text)


def _loc_bias_cause(
    e: NDArray[np.float64], e_true: NDArray[np.float64], rel_range: float, b_r: float, b_c: float
) -> str:
    flip_x = float(np.mean(e[:, 0] * e_true[:, 0] < 0)) > 0.7
    flip_y = float(np.mean(e[:, 1] * e_true[:, 1] < 0)) > 0.7
    upstream = "check the acquisition device first (hil check acquisition)"
    if flip_x and flip_y:
        return f"fixes point away from the ship (half turn: a sign error, or {upstream})"
    if flip_x:
        return f"fixes mirrored fore/aft (channels 1 and 2 swapped upstream? {upstream})"
    if flip_y:
        return f"fixes mirrored port/starboard (channels 3 and 4 swapped upstream? {upstream})"
    if abs(b_r) > abs(b_c):
        return (
            f"the range too {'short' if rel_range < 0 else 'long'} by {100 * abs(rel_range):.1f} "
            f"% with the bearing right: a scale of the path differences (the localizer's sound "
            f"speed, baseline or tone frequency), a wrong depth, or {upstream}"
        )
    return f"the bearings turned (a frame or heading error), or {upstream}"


# ---------------------------------------------------------------------------------------------
# Plant and modem: against the emulated twin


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


PLANT_FIELDS = {
    "x_m": 0.05,
    "y_m": 0.05,
    "psi_rad": math.radians(1.0),
    "u_mps": 0.02,
    "v_mps": 0.02,
    "r_rps": 0.01,
}
MODEM_FIELDS = {"in_cone": 0.5, "link_up": 0.5, "bitrate_bps": 1e3, "d_m": 0.01}


def check_plant(obs: Observed, fields: Mapping[str, float] | None = None) -> list[Check]:
    """States against the emulated plant integrated under the same commands."""
    dev = [m for m in obs.of("auv_truth") if isinstance(m, AuvState)]
    if not dev:
        return [Check(None, "plant meaning", "no auv/truth seen")]
    if dev[0].t_s > 1e-9:  # joined mid-run: the twin starts where the device was
        twin = twin_outputs(obs, "plant", "auv_truth", dev, _plant_primer(dev[0]), dev[0].t_s)
    else:
        twin = twin_outputs(obs, "plant", "auv_truth", dev)
    return [
        diff_line(
            "plant vs emulated twin",
            field_diffs(dev, twin, fields or PLANT_FIELDS),
            "likely cause: different vehicle parameters or start pose, a thrust sign or "
            "frame error, or commands applied a tick late or early",
            lockstep_ticks(obs) is None,
        )
    ]


def check_modem(obs: Observed, fields: Mapping[str, float] | None = None) -> list[Check]:
    """Link flags and rate against the cone geometry of the same truth (eqs 5-10)."""
    dev = [m for m in obs.of("link") if isinstance(m, LinkStatus)]
    if not dev:
        return [Check(None, "modem meaning", "no modem/link seen")]
    twin = [m for m in twin_outputs(obs, "modem", "link", dev) if isinstance(m, LinkStatus)]
    by_t = {round(m.t_s, 6): m for m in twin}
    pairs = [(m, by_t[round(m.t_s, 6)]) for m in dev if round(m.t_s, 6) in by_t]
    # Rates and lengths where the flags agree (the flags are judged on their own below). In
    # realtime the rate is left out: it is steep in the geometry, and which truth pair the
    # device used at each step (this ship state or the last) is not in the recording.
    realtime = lockstep_ticks(obs) is None
    same = {round(a.t_s, 6) for a, b in pairs if (a.in_cone, a.link_up) == (b.in_cone, b.link_up)}
    skip = ("in_cone", "link_up", "bitrate_bps") if realtime else ("in_cone", "link_up")
    out = [
        diff_line(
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
