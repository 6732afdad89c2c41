"""The controller against its contract (docs/contracts/controller.md), not against the project's
own law.

A controller may use any law (PD as eq 14, the adaptive MPC of eqs 15-17, a P law, its own
gains): what the contract asks, and what this checks, is

* ``ctrl limits``: every component of tau within the vehicle's thrust limits
  (``ControllerConfig.tau_max``);
* ``ctrl timing``: a command names the fix it was computed from (``fix_seq``), comes no earlier
  than that fix and within two control periods of it, and answers every valid fix;
* ``ctrl sign test``: the horizontal force points towards the ship the fix shows;
* ``ctrl response to fixes``: the force grows with the fix (the stiffness ``d tau / d e``
  fitted per axis on the commands within the limits is positive), reported with the
  damping and the yaw gain next to the project's Kp and Kv;
* ``ctrl without a valid fix``: once no valid fix has come for the watchdog time
  (``ControllerConfig.watchdog_s``), the command in force brakes (opposes the velocity, or is
  zero) instead of pushing on towards a position no longer known.

INFO lines: ``ctrl choices`` (a command at tick 0 or not, one per fix or one every tick, the
header time) and ``ctrl vs project's law`` (the distance from the emulated controller
replayed on the same inputs: information, never a failure).
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hil.bringup.form import Check, info
from hil.bringup.observed import Observed
from hil.bringup.twin import field_diffs, lockstep_ticks, twin_outputs
from shared.geometry import rotation_2d, wrap_angle
from shared.protocol import ControlMode, Fix, NavSensors, ShipTelemetry, ThrustCommand

CONTROLLER_FIELDS = {"tau_surge_n": 1.0, "tau_sway_n": 1.0, "tau_yaw_nm": 1.0}
"""Fields of a command compared with the twin's, and how far they may differ (N, N, N m)."""

# Commands a law computed from a fix (not the watchdog's brake); EXTERNAL is a ROS 2 node's,
# through the bridge (docs/ros2.md), judged against the scenario's law like a device's.
_LAWS = (ControlMode.PD, ControlMode.MPC, ControlMode.MPC_FALLBACK, ControlMode.EXTERNAL)


@dataclass(frozen=True)
class CtrlTolerances:
    """What the controller check accepts.

    ``min_answered``: fraction of the valid fixes a command must name (a few may be lost on
    the wire). ``max_latency_periods``: largest median time from a fix (its header time, the
    window's middle) to the command computed from it, in control periods. ``min_stiffness_t``:
    the fitted stiffness must be this many standard errors above zero. ``min_fitted``: fewest
    commands within the limits for the fit. ``brake_force_n``: a command this small counts as
    braking whatever its direction.
    """

    min_answered: float = 0.9
    max_latency_periods: float = 2.0
    min_stiffness_t: float = 3.0
    min_fitted: int = 10
    brake_force_n: float = 1.0


@dataclass(frozen=True)
class _Paired:
    """Each PD/MPC command with the valid fix it names and the nav in force at its time."""

    cmd: list[ThrustCommand]
    fix: list[Fix]
    nav: list[NavSensors]


def _pair(
    cmds: Sequence[ThrustCommand], fixes: Sequence[Fix], navs: Sequence[NavSensors]
) -> _Paired:
    """Each PD/MPC command with the valid fix it names and the last nav dated at or before it."""
    by_seq = {f.buffer_seq: f for f in fixes if f.valid}
    navs = sorted(navs, key=lambda n: n.t_s)
    nav_t = [n.t_s for n in navs]
    out = _Paired([], [], [])
    for c in cmds:
        f = by_seq.get(c.fix_seq)
        j = bisect.bisect_right(nav_t, c.t_s + 1e-9)
        if c.mode in _LAWS and f is not None and j:
            out.cmd.append(c)
            out.fix.append(f)
            out.nav.append(navs[j - 1])
    return out


def check_controller(
    obs: Observed, fields: Mapping[str, float] | None = None, tol: CtrlTolerances | None = None
) -> list[Check]:
    """The controller's commands against its contract (see the module docstring)."""
    tol = tol or CtrlTolerances()
    dev = [m for m in obs.of("thrust") if isinstance(m, ThrustCommand)]
    if not dev:
        return [Check(None, "ctrl meaning", "no thrust command seen")]
    fixes = [f for f in obs.of("fix") if isinstance(f, Fix)]
    navs = [n for n in obs.of("nav") if isinstance(n, NavSensors)]
    paired = _pair(dev, fixes, navs)
    cfg = obs.scenario.controller
    dt = obs.scenario.dt_s
    return [
        limits_line(dev, cfg.tau_max),
        timing_line(dev, fixes, dt, tol),
        sign_test(dev, fixes),
        response_line(paired, cfg.tau_max, cfg.pd.kp, cfg.pd.kv, obs, tol),
        no_fix_line(dev, fixes, navs, cfg.watchdog_s, dt, tol),
        choices_line(dev, fixes, obs),
        law_distance_line(obs, dev, fields),
    ]


# ---------------------------------------------------------------------------------------------
# The contract


def limits_line(cmds: Sequence[ThrustCommand], tau_max: Sequence[float]) -> Check:
    """Every component of tau within ``tau_max`` (N, N, N m)."""
    tau = np.array([c.tau for c in cmds])  # (n, 3)
    lim = np.asarray(tau_max, dtype=np.float64)
    peak = np.max(np.abs(tau), axis=0)
    over = np.abs(tau) > lim * (1 + 1e-9)
    at = np.mean(np.abs(tau) >= lim * (1 - 1e-6), axis=0)
    names = ("surge", "sway", "yaw")
    text = (
        f"largest |tau| {peak[0]:.0f} N, {peak[1]:.0f} N, {peak[2]:.0f} N m of the limits "
        f"{lim[0]:g} N, {lim[1]:g} N, {lim[2]:g} N m; at the limit "
        + ", ".join(f"{100 * a:.0f} %" for a in at)
    )
    if not over.any():
        return Check(True, "ctrl limits", text)
    worst = int(np.argmax(peak / lim))
    text += (
        f"; {int(over.any(axis=1).sum())} of {len(cmds)} commands beyond, the {names[worst]} "
        f"up to {peak[worst] / lim[worst]:.2f} x its limit; likely cause: no saturation, or the "
        "limits of another vehicle (the plant applies whatever it is sent)"
    )
    return Check(False, "ctrl limits", text)


def timing_line(
    cmds: Sequence[ThrustCommand], fixes: Sequence[Fix], dt_s: float, tol: CtrlTolerances
) -> Check:
    """Each command names a fix it can have had, soon enough; every valid fix is answered."""
    by_seq = {f.buffer_seq: f for f in fixes}
    lawful = [c for c in cmds if c.mode in _LAWS]
    unknown = [c for c in lawful if c.fix_seq not in by_seq]
    early = [c for c in lawful if c.fix_seq in by_seq and c.t_s < by_seq[c.fix_seq].t_s - 1e-9]
    first: dict[int, float] = {}  # the first command from each fix: its response time
    for c in lawful:
        if c.fix_seq in by_seq and c.fix_seq not in first:
            first[c.fix_seq] = c.t_s - by_seq[c.fix_seq].t_s
    lat = np.array(list(first.values()))
    t_lo = min((c.t_s for c in cmds), default=math.inf)
    t_hi = max((c.t_s for c in cmds), default=-math.inf)
    valid = [f for f in fixes if f.valid and t_lo - dt_s <= f.t_s <= t_hi - dt_s]
    named = {c.fix_seq for c in cmds}
    answered = float(np.mean([f.buffer_seq in named for f in valid])) if valid else math.nan
    med = float(np.median(lat)) if lat.size else math.nan
    worst = float(np.max(lat, initial=0.0))
    limit_ms = 1000 * tol.max_latency_periods * dt_s
    text = (
        f"{len(lawful)} commands from fixes: latency of the first command from each fix (from "
        f"its header time, the window's middle) median {1000 * med:.0f} ms, largest "
        f"{1000 * worst:.0f} ms (<= {tol.max_latency_periods:g} periods, {limit_ms:.0f} ms); "
        f"{100 * answered:.0f} % of {len(valid)} valid fixes answered (>= "
        f"{100 * tol.min_answered:g} %)"
    )
    problems = []
    if unknown:
        problems.append(f"{len(unknown)} name a fix_seq no fix had (first {unknown[0].fix_seq})")
    if early:
        problems.append(f"{len(early)} are dated before the fix they name")
    if lat.size and med > tol.max_latency_periods * dt_s:
        problems.append("the commands come late")
    if valid and answered < tol.min_answered:
        problems.append("fixes left unanswered: the plant holds the last command meanwhile")
    if not lawful:
        return Check(None, "ctrl timing", "no PD/MPC command: nothing to time")
    if problems:
        cause = (
            "; likely cause: fix_seq not copied from the fix's buffer_seq, a header time from "
            "another clock, or a controller slower than the fixes"
        )
        return Check(False, "ctrl timing", f"{text}; " + "; ".join(problems) + cause)
    return Check(True, "ctrl timing", text)


def sign_test(
    cmds: Sequence[ThrustCommand], fixes: Sequence[Fix], min_range_m: float = 1.0
) -> Check:
    """Does each PD/MPC command's horizontal force push towards the ship its fix shows?"""
    by_seq = {f.buffer_seq: f for f in fixes if f.valid}
    dots = []
    for c in cmds:
        f = by_seq.get(c.fix_seq)
        if f is None or c.mode not in _LAWS:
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


def _regressors(p: _Paired) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(n, 2) fix position and (n, 2) relative velocity in the body frame, as eq 14 reads
    them: the smoother's world-aligned velocity rotated by the compass, else minus the DVL's
    own velocity (the ship taken as still over a period)."""
    e = np.array([[f.e_x_m, f.e_y_m] for f in p.fix]).reshape(-1, 2)
    v = []
    for f, n in zip(p.fix, p.nav, strict=True):
        if f.smoothed:
            v.append(rotation_2d(n.heading_rad).T @ np.array([f.vx_w_mps, f.vy_w_mps]))
        else:
            v.append(-np.array([n.u_mps, n.v_mps]))
    return e, np.array(v).reshape(-1, 2)


def _fit(
    y: NDArray[np.float64], cols: Sequence[NDArray[np.float64]]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Least squares ``y ~ cols + 1``: coefficients and standard errors (nan for a column
    that did not vary, which is left out)."""
    keep = [i for i, c in enumerate(cols) if np.std(c) > 1e-9]
    a = np.column_stack([*(cols[i] for i in keep), np.ones_like(y)])
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    resid = y - a @ coef
    dof = max(len(y) - a.shape[1], 1)
    s2 = float(resid @ resid) / dof
    cov = s2 * np.linalg.pinv(a.T @ a)
    se_all = np.sqrt(np.maximum(np.diag(cov), 0.0))
    out, se = np.full(len(cols), np.nan), np.full(len(cols), np.nan)
    for j, i in enumerate(keep):
        out[i], se[i] = coef[j], se_all[j]
    return out, se


def response_line(
    p: _Paired,
    tau_max: Sequence[float],
    kp: Sequence[float],
    kv: Sequence[float],
    obs: Observed,
    tol: CtrlTolerances,
) -> Check:
    """The force's slope against the fix, per axis, on the commands within the limits."""
    if not p.cmd:
        return Check(None, "ctrl response to fixes", "no PD/MPC command from a valid fix")
    tau = np.array([c.tau for c in p.cmd])
    e, v = _regressors(p)
    lim = np.asarray(tau_max, dtype=np.float64)
    parts, bad = [], []
    for i, axis in ((0, "surge"), (1, "sway")):
        inside = np.abs(tau[:, i]) < 0.98 * lim[i]
        if int(inside.sum()) < tol.min_fitted or np.std(e[inside, i]) < 1e-6:
            parts.append(f"{axis}: {int(inside.sum())} commands within the limit, not fitted")
            continue
        (k, c), (se_k, _) = _fit(tau[inside, i], [e[inside, i], v[inside, i]])
        damping = "" if math.isnan(c) else f", damping {c:.1f} N s/m (Kv {kv[i]:g})"
        parts.append(f"{axis}: stiffness {k:.1f} +- {se_k:.1f} N/m (Kp {kp[i]:g}){damping}")
        if not (k > 0 and k > tol.min_stiffness_t * se_k):
            bad.append(f"the {axis} force does not grow with the fix's {'xy'[i]} ({k:+.1f} N/m)")
    yaw = _yaw_gain(p, obs, tau, lim)
    text = "; ".join(parts) + (f"; {yaw}" if yaw else "")
    if len(bad) == 0 and all("not fitted" in s for s in parts):
        return Check(None, "ctrl response to fixes", text)
    if bad:
        text += (
            "; likely cause: " + ", ".join(bad) + " (a gain of the wrong sign or zero, "
            "the fix's axes exchanged, or commands not computed from the fixes)"
        )
    return Check(not bad, "ctrl response to fixes", text)


def _yaw_gain(p: _Paired, obs: Observed, tau: NDArray[np.float64], lim: NDArray[np.float64]) -> str:
    """The yaw moment's slope on the heading error against the ship's telemetry (the
    project's yaw reference, eq 14's third row): information, the yaw is the device's."""
    tel = sorted(
        (m for m in obs.of("telemetry") if isinstance(m, ShipTelemetry)), key=lambda m: m.t_s
    )
    err, rate, y = [], [], []
    for c, n, t in zip(p.cmd, p.nav, tau, strict=True):
        ref = [m.heading_rad for m in tel if m.t_s <= c.t_s + 1e-9]
        if ref and abs(t[2]) < 0.98 * lim[2]:
            err.append(float(wrap_angle(ref[-1] - n.heading_rad)))
            rate.append(-n.yaw_rate_rps)
            y.append(t[2])
    if len(y) < 10 or np.std(err) < 1e-6:
        return ""
    (k, _), (se, _) = _fit(np.array(y), [np.array(err), np.array(rate)])
    kp = obs.scenario.controller.pd.kp[2]
    return f"yaw: {k:.1f} +- {se:.1f} N m/rad on the telemetry heading's error (Kp {kp:g})"


def no_fix_line(
    cmds: Sequence[ThrustCommand],
    fixes: Sequence[Fix],
    navs: Sequence[NavSensors],
    watchdog_s: float,
    dt_s: float,
    tol: CtrlTolerances,
) -> Check:
    """After ``watchdog_s`` without a valid fix the command in force must brake."""
    valid_t = sorted(f.t_s for f in fixes if f.valid)
    cmds = sorted(cmds, key=lambda c: c.t_s)
    if not valid_t or not cmds:
        return Check(None, "ctrl without a valid fix", "no valid fix in the run")
    end = cmds[-1].t_s
    # A fix is taken at the end of its window, half a period after its header time.
    gaps = [
        (a + dt_s / 2, b)
        for a, b in zip(valid_t, [*valid_t[1:], end + dt_s], strict=True)
        if b - a > watchdog_s + 2 * dt_s
    ]
    if not gaps:
        return Check(
            None,
            "ctrl without a valid fix",
            f"no gap of {watchdog_s:g} s without a valid fix in the run: not exercised",
        )
    navs = sorted(navs, key=lambda n: n.t_s)
    cmd_t = [c.t_s for c in cmds]
    nav_t = [n.t_s for n in navs]
    pushing, checked = [], 0
    for t_last, t_next in gaps:
        t_trip = t_last + watchdog_s + dt_s  # one period to see the watchdog through
        times = [t for t in cmd_t if t_trip <= t < t_next - 1e-9] or [t_trip]
        for t in times:
            i = bisect.bisect_right(cmd_t, t + 1e-9)  # the command in force at t
            j = bisect.bisect_right(nav_t, t + 1e-9)
            if not i or not j:
                continue
            checked += 1
            c, n = cmds[i - 1], navs[j - 1]
            tau_h = np.array([c.tau_surge_n, c.tau_sway_n])
            if np.hypot(*tau_h) > tol.brake_force_n and tau_h @ np.array([n.u_mps, n.v_mps]) > 0:
                pushing.append((t, c))
    text = (
        f"{len(gaps)} gap(s) of more than {watchdog_s:g} s without a valid fix; {checked} "
        f"command(s) in force after the watchdog time looked at"
    )
    if not pushing:
        return Check(True, "ctrl without a valid fix", text + ": each brakes (or is zero)")
    t, c = pushing[0]
    return Check(
        False,
        "ctrl without a valid fix",
        f"{text}: {len(pushing)} push along the vehicle's motion, first at t = {t:.2f} s "
        f"(the command of t = {c.t_s:.2f} s, mode {ControlMode(c.mode).name}); likely cause: "
        "no watchdog: the last command held (the plant keeps it) or computed from the last "
        "fix, pushing on towards a position no longer known; the contract asks for a braking "
        "command (SAFE) once no valid fix came for the watchdog time",
    )


# ---------------------------------------------------------------------------------------------
# Information


def choices_line(cmds: Sequence[ThrustCommand], fixes: Sequence[Fix], obs: Observed) -> Check:
    """What the device chose where the contract leaves it free."""
    ticks = lockstep_ticks(obs)
    parts = []
    if ticks is not None:
        at0 = any(abs(c.t_s) < 1e-9 for c in cmds)
        parts.append("a command at tick 0" if at0 else "no command at tick 0 (no fix yet)")
        on_tick = all(
            abs(c.t_s / obs.scenario.dt_s - round(c.t_s / obs.scenario.dt_s)) < 1e-6 for c in cmds
        )
        parts.append("header t_s = the tick's time" if on_tick else "header t_s off the ticks")
    lawful = [c for c in cmds if c.mode in _LAWS]
    repeats = sum(1 for a, b in itertools.pairwise(lawful) if a.fix_seq == b.fix_seq)
    parts.append(
        "one command per valid fix"
        if repeats == 0
        else f"{repeats} of {len(lawful)} commands repeat the fix before (commands every tick)"
    )
    modes = sorted({ControlMode(c.mode).name for c in cmds})
    parts.append("modes " + ", ".join(modes))
    return info("ctrl choices", "; ".join(parts) + " (choices the contract leaves open)")


def law_distance_line(
    obs: Observed, dev: Sequence[ThrustCommand], fields: Mapping[str, float] | None
) -> Check:
    """How far the commands are from the emulated controller's on the same inputs (INFO)."""
    twin = twin_outputs(obs, "controller", "thrust", dev)
    judged = list(dev)
    tel = [m for m in obs.of("telemetry") if isinstance(m, ShipTelemetry)]
    if dev[0].t_s > 0.5 and tel:
        # Joined mid-run (a live check): the twin has the ship's heading reference only from
        # the first telemetry packet it sees, so the commands before it are not comparable.
        judged = [m for m in dev if m.t_s > tel[0].t_s + 1e-9]
    diffs = field_diffs(judged, twin, fields or CONTROLLER_FIELDS)
    cfg = obs.scenario.controller
    law = (
        f"the project's PD law (eq 14, Kp {cfg.pd.kp}, Kv {cfg.pd.kv})"
        if cfg.law == "pd"
        else "the project's adaptive MPC (eqs 15-17)"
    )
    if not diffs or diffs[0].n == 0:
        return info("ctrl vs project's law", f"no command pairs with {law} in time")
    parts = [f"{d.name} max {d.max_abs:.3g} rms {d.rms:.3g}" for d in diffs]
    parted = [d for d in diffs if d.first_part_s is not None]
    text = f"distance from {law} on the same inputs, {diffs[0].n} paired: " + ", ".join(parts)
    if parted:
        first = min(parted, key=lambda d: d.first_part_s or 0.0)
        text += f"; parts first at t = {first.first_part_s:.2f} s on {first.name}"
    else:
        text += " (the same commands)"
    return info("ctrl vs project's law", text + " (information: the contract asks for no law)")
