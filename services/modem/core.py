"""Optical link model: line-of-sight IM/DD channel, OOK bit rate and the connectivity cone.

Implements the paper's directed line-of-sight optical channel (Section II-B, eqs 5-10,
Table I), the bit-rate model the paper does not state (DESIGN.md: OOK with a photon-counting
receiver and signal-independent noise), the calibration of the one parameter that model needs
and the paper does not give (the solar background radiance ``L_bg``), and the connectivity cone
of Section II-C.

Geometry. The ship's transceiver is at the surface and points straight down; the AUV's points
straight up (the paper's ``phi = psi``). For an AUV at horizontal offset ``r`` from the ship and
depth ``h`` below it, the link length is ``d = sqrt(r**2 + h**2)`` and the pointing error, the
angle between the vertical and the link, is ``psi = atan2(r, h)``.

Everything here is pure: no I/O, inputs are never modified, every function accepts numpy arrays
and broadcasts.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from shared.config import require

#: Elementary charge, C.
Q_E_C = 1.602176634e-19
#: Boltzmann constant, J/K.
K_B_J_PER_K = 1.380649e-23

ArrayLike = npt.ArrayLike
FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class OpticalLinkConfig:
    """Parameters of the optical link (Table I) and of the receiver noise model (DESIGN.md).

    Attributes
    ----------
    p_tx_w : float
        Average transmitted optical power ``P_TX``, W (Table I: 0.25).
    k_a_per_m : float
        Diffuse attenuation coefficient ``K_a``, 1/m (Table I: 0.15).
    phi_half_deg : float
        Transmitter half-angle at half power ``Phi_1/2``, degrees (Table I: 20).
    dlambda_nm : float
        Optical filter bandwidth ``dlambda``, nm (Table I: 30).
    a_r_m2 : float
        Receiver active area ``A_r``, m^2 (Table I: 1 cm^2).
    psi_c_deg : float
        Receiver half-angle field of view ``Psi_C``, degrees (Table I: 30).
    n_refr : float
        Refractive index ``n`` of the concentrator / sea water (Table I: 1.52).
    responsivity_a_per_w : float
        Photodiode responsivity ``R``, A/W (Table I: 0.7).
    ber : float
        Target bit error rate of the OOK link (Section II-C: 1e-4).
    i_dark_a : float
        Photodiode dark current, A.
    temperature_k : float
        Receiver noise temperature, K.
    r_load_ohm : float
        Load (transimpedance) resistance, ohm.
    background_radiance : float or None
        Solar background radiance ``L_bg``, W m^-2 sr^-1 nm^-1. ``None`` means "use the value
        calibrated for this configuration" (:func:`calibrate_background_radiance`), which by
        construction puts ``B = target_bitrate_bps`` at ``d_c_target_m`` on axis. Pin it to a
        number to study how the other parameters move the cone.
    target_bitrate_bps : float
        Guaranteed bit rate that defines the cone and "link up", bit/s (10 Mbps).
    d_c_target_m : float
        Slant height the paper reports (7.9680 m); used only to calibrate ``L_bg``.
    """

    p_tx_w: float = 0.25
    k_a_per_m: float = 0.15
    phi_half_deg: float = 20.0
    dlambda_nm: float = 30.0
    a_r_m2: float = 1e-4
    psi_c_deg: float = 30.0
    n_refr: float = 1.52
    responsivity_a_per_w: float = 0.7
    ber: float = 1e-4
    i_dark_a: float = 1e-9
    temperature_k: float = 290.0
    r_load_ohm: float = 100.0
    background_radiance: float | None = None
    target_bitrate_bps: float = 1e7
    d_c_target_m: float = 7.9680

    def __post_init__(self) -> None:
        require(self.p_tx_w > 0.0, "p_tx_w", f"must be > 0 W, got {self.p_tx_w}")
        require(self.k_a_per_m >= 0.0, "k_a_per_m", f"must be >= 0 1/m, got {self.k_a_per_m}")
        require(
            0.0 < self.phi_half_deg < 90.0,
            "phi_half_deg",
            f"must be in (0, 90) degrees, got {self.phi_half_deg}",
        )
        require(self.dlambda_nm > 0.0, "dlambda_nm", f"must be > 0 nm, got {self.dlambda_nm}")
        require(self.a_r_m2 > 0.0, "a_r_m2", f"must be > 0 m^2, got {self.a_r_m2}")
        require(
            0.0 < self.psi_c_deg < 90.0,
            "psi_c_deg",
            f"must be in (0, 90) degrees, got {self.psi_c_deg}",
        )
        require(self.n_refr >= 1.0, "n_refr", f"must be >= 1, got {self.n_refr}")
        require(
            self.responsivity_a_per_w > 0.0,
            "responsivity_a_per_w",
            f"must be > 0 A/W, got {self.responsivity_a_per_w}",
        )
        require(0.0 < self.ber < 0.5, "ber", f"must be in (0, 0.5), got {self.ber}")
        require(self.i_dark_a >= 0.0, "i_dark_a", f"must be >= 0 A, got {self.i_dark_a}")
        require(
            self.temperature_k >= 0.0,
            "temperature_k",
            f"must be >= 0 K, got {self.temperature_k}",
        )
        require(self.r_load_ohm > 0.0, "r_load_ohm", f"must be > 0 ohm, got {self.r_load_ohm}")
        require(
            self.background_radiance is None or self.background_radiance >= 0.0,
            "background_radiance",
            f"must be >= 0 W m^-2 sr^-1 nm^-1 or null, got {self.background_radiance}",
        )
        require(
            self.target_bitrate_bps > 0.0,
            "target_bitrate_bps",
            f"must be > 0 bit/s, got {self.target_bitrate_bps}",
        )
        require(
            self.d_c_target_m > 0.0,
            "d_c_target_m",
            f"must be > 0 m, got {self.d_c_target_m}",
        )

    @property
    def phi_half_rad(self) -> float:
        """Transmitter half-power half-angle ``Phi_1/2``, rad."""
        return math.radians(self.phi_half_deg)

    @property
    def psi_c_rad(self) -> float:
        """Receiver half-angle field of view ``Psi_C``, rad."""
        return math.radians(self.psi_c_deg)


# --------------------------------------------------------------------------------------------
# Channel, eqs (5)-(10)
# --------------------------------------------------------------------------------------------


def lambert_order(phi_half_rad: float) -> float:
    """Lambert mode number of the source, eq (6).

    Parameters
    ----------
    phi_half_rad : float
        Half-angle at half power ``Phi_1/2``, rad, in (0, pi/2).

    Returns
    -------
    float
        ``m = -ln 2 / ln cos Phi_1/2`` (11.14 for 20 degrees).
    """
    require(0.0 < phi_half_rad < math.pi / 2, "phi_half_rad", "must be in (0, pi/2)")
    return -math.log(2.0) / math.log(math.cos(phi_half_rad))  # eq (6)


def concentrator_gain(n: float, psi_c_rad: float) -> float:
    """In-FOV gain of the optical concentrator, eq (8).

    Parameters
    ----------
    n : float
        Refractive index.
    psi_c_rad : float
        Half-angle field of view ``Psi_C``, rad, in (0, pi/2).

    Returns
    -------
    float
        ``n**2 / sin(Psi_C)**2`` (9.2416 for n = 1.52, 30 degrees). Outside the FOV the gain is
        0; :func:`effective_area` applies that case.
    """
    require(0.0 < psi_c_rad < math.pi / 2, "psi_c_rad", "must be in (0, pi/2)")
    return n**2 / math.sin(psi_c_rad) ** 2  # eq (8), |psi| <= Psi_C


def _check_distance(d: FloatArray) -> None:
    if np.any(d <= 0.0):
        raise ValueError("d_m: link length must be > 0 m")


def radiant_intensity(d_m: ArrayLike, phi_rad: ArrayLike, cfg: OpticalLinkConfig) -> FloatArray:
    """Radiant intensity of the Lambertian transmitter at range ``d``, eq (5).

    Parameters
    ----------
    d_m : array_like, shape (...)
        Link length, m, > 0.
    phi_rad : array_like, shape (...)
        Angle between the transmitter's heading and the link, rad (broadcast with ``d_m``).
    cfg : OpticalLinkConfig

    Returns
    -------
    ndarray, shape broadcast(d_m, phi_rad)
        ``I_s = P_TX (m + 1) / (2 pi d**2) cos(phi)**m``, W/m^2 (the ``1/d**2`` of the
        spreading is folded in, as in the paper).
    """
    d = np.asarray(d_m, dtype=float)
    phi = np.asarray(phi_rad, dtype=float)
    _check_distance(d)
    m = lambert_order(cfg.phi_half_rad)
    # Behind the source (|phi| > 90 deg) nothing is emitted; clip so cos**m stays real.
    cos_phi = np.clip(np.cos(phi), 0.0, None)
    return cfg.p_tx_w * (m + 1.0) / (2.0 * np.pi * d**2) * cos_phi**m  # eq (5)


def effective_area(psi_rad: ArrayLike, cfg: OpticalLinkConfig) -> FloatArray:
    """Effective collecting area of the receiver, eqs (7)-(8).

    Parameters
    ----------
    psi_rad : array_like, shape (...)
        Incidence angle (pointing error), rad.
    cfg : OpticalLinkConfig

    Returns
    -------
    ndarray, shape (...)
        ``A_eff = f(psi) A_r cos(psi)``, m^2; 0 where ``|psi| > Psi_C``.
    """
    psi = np.asarray(psi_rad, dtype=float)
    gain = concentrator_gain(cfg.n_refr, cfg.psi_c_rad)
    inside = np.abs(psi) <= cfg.psi_c_rad
    return np.where(inside, gain * cfg.a_r_m2 * np.cos(psi), 0.0)  # eqs (7), (8)


def channel_loss(d_m: ArrayLike, cfg: OpticalLinkConfig) -> FloatArray:
    """Exponential attenuation of clear ocean water, eq (9).

    Parameters
    ----------
    d_m : array_like, shape (...)
        Link length, m.
    cfg : OpticalLinkConfig

    Returns
    -------
    ndarray, shape (...)
        ``L_ch = exp(-K_a d)``, dimensionless.
    """
    d = np.asarray(d_m, dtype=float)
    return np.exp(-cfg.k_a_per_m * d)  # eq (9)


def received_power_w(d_m: ArrayLike, psi_rad: ArrayLike, cfg: OpticalLinkConfig) -> FloatArray:
    """Received optical signal power ``P_r = I_s A_eff L_ch`` with ``phi = psi``, eqs (5)-(9).

    Parameters
    ----------
    d_m : array_like, shape (...)
        Link length, m, > 0.
    psi_rad : array_like, shape (...)
        Pointing error, rad; both transceivers point vertically, so the emission angle equals
        the incidence angle (Section II-B).
    cfg : OpticalLinkConfig

    Returns
    -------
    ndarray, shape broadcast(d_m, psi_rad)
        Received power, W; 0 outside the receiver FOV.
    """
    return (
        radiant_intensity(d_m, psi_rad, cfg) * effective_area(psi_rad, cfg) * channel_loss(d_m, cfg)
    )


def received_power_dbw(
    d_m: ArrayLike, psi_rad: ArrayLike, cfg: OpticalLinkConfig, xi_db: ArrayLike = 0.0
) -> FloatArray:
    """Optical signal strength at the detector in dB, eq (10).

    Parameters
    ----------
    d_m, psi_rad : array_like, shape (...)
        As in :func:`received_power_w`.
    cfg : OpticalLinkConfig
    xi_db : array_like, default 0.0
        Mean of the natural-light noise ``xi``, dB (the paper gives no value).

    Returns
    -------
    ndarray, shape (...)
        ``P_OW = 10 log10(I_s A_eff L_ch) + xi``, dBW; ``-inf`` outside the FOV.
    """
    p = received_power_w(d_m, psi_rad, cfg)
    with np.errstate(divide="ignore"):
        return 10.0 * np.log10(p) + np.asarray(xi_db, dtype=float)  # eq (10)


def _brentq(f: Callable[[float], float], a: float, b: float, **kw: Any) -> float:
    """:func:`scipy.optimize.brentq`, imported at first use: scipy.optimize costs ~0.4 s of
    start-up, and the harness imports this module for the config and the link model's closed
    forms without solving anything. (``scipy.special`` likewise, where it is used.)"""
    from scipy.optimize import brentq

    return float(brentq(f, a, b, **kw))


# --------------------------------------------------------------------------------------------
# Bit-rate model (DESIGN.md; not given in the paper)
# --------------------------------------------------------------------------------------------


def q_factor(ber: float) -> float:
    """OOK Q factor for a bit error rate: ``Q = sqrt(2) erfcinv(2 BER)`` (3.719 for 1e-4)."""
    require(0.0 < ber < 0.5, "ber", "must be in (0, 0.5)")
    from scipy.special import erfcinv  # at first use (see _brentq)

    return math.sqrt(2.0) * float(erfcinv(2.0 * ber))


def fov_solid_angle_sr(psi_c_rad: float) -> float:
    """Solid angle of a cone of half-angle ``psi_c_rad``: ``2 pi (1 - cos Psi_C)``, sr."""
    return 2.0 * math.pi * (1.0 - math.cos(psi_c_rad))


def background_current_a(background_radiance: float, cfg: OpticalLinkConfig) -> float:
    """Photocurrent from the solar background, A.

    ``I_bg = R L_bg dlambda (f A_r) Omega_FOV``: the background fills the whole FOV, so it is
    collected with the in-FOV concentrator gain ``f`` of eq (8) over ``Omega_FOV``.

    Parameters
    ----------
    background_radiance : float
        ``L_bg``, W m^-2 sr^-1 nm^-1.
    cfg : OpticalLinkConfig
    """
    gain = concentrator_gain(cfg.n_refr, cfg.psi_c_rad)
    return (
        cfg.responsivity_a_per_w
        * background_radiance
        * cfg.dlambda_nm
        * gain
        * cfg.a_r_m2
        * fov_solid_angle_sr(cfg.psi_c_rad)
    )


def noise_count_rate_per_s(background_radiance: float, cfg: OpticalLinkConfig) -> float:
    """Signal-independent noise count rate ``n_n``, 1/s.

    ``n_n = (I_bg + I_dark) / q + 2 k T / (q**2 R_L)``: background and dark shot noise plus the
    load resistor's thermal noise expressed as an equivalent count rate.
    """
    i_bg = background_current_a(background_radiance, cfg)
    thermal = 2.0 * K_B_J_PER_K * cfg.temperature_k / (Q_E_C**2 * cfg.r_load_ohm)
    return (i_bg + cfg.i_dark_a) / Q_E_C + thermal


def _bitrate_with_background(
    p_r_w: FloatArray, background_radiance: float, cfg: OpticalLinkConfig
) -> FloatArray:
    n_s = cfg.responsivity_a_per_w * np.clip(p_r_w, 0.0, None) / Q_E_C
    n_n = noise_count_rate_per_s(background_radiance, cfg)
    # sqrt(n_s + n_n) - sqrt(n_n), rewritten to avoid cancellation when n_s << n_n.
    root_gap = n_s / (np.sqrt(n_s + n_n) + math.sqrt(n_n)) if n_n > 0.0 else np.sqrt(n_s)
    return root_gap**2 / q_factor(cfg.ber) ** 2


def resolved_background_radiance(cfg: OpticalLinkConfig) -> float:
    """``cfg.background_radiance`` or, when it is ``None``, the calibrated value.

    Returns
    -------
    float
        ``L_bg``, W m^-2 sr^-1 nm^-1.
    """
    if cfg.background_radiance is not None:
        return cfg.background_radiance
    return calibrate_background_radiance(cfg)


def bitrate_bps(
    p_r_w: ArrayLike, cfg: OpticalLinkConfig, psi_rad: ArrayLike | None = None
) -> FloatArray:
    """Achievable OOK bit rate for a received power (DESIGN.md bit-rate model).

    ``B = (sqrt(n_s + n_n) - sqrt(n_n))**2 / Q**2`` with ``n_s = R P_r / q``, ``n_n`` from
    :func:`noise_count_rate_per_s` and ``Q = sqrt(2) erfcinv(2 BER)``: the rate at which a
    photon-counting OOK receiver with signal-independent noise reaches the target BER. When
    ``n_s << n_n`` (the case here), ``B ~ n_s**2 / (4 n_n Q**2)``, i.e. ``B ~ P_r**2``.

    Parameters
    ----------
    p_r_w : array_like, shape (...)
        Received optical power, W (``P_r`` from :func:`received_power_w`; 0 outside the FOV).
    cfg : OpticalLinkConfig
    psi_rad : array_like, optional
        Pointing error, rad; where given and ``|psi| > Psi_C`` the rate is forced to 0 (it is 0
        anyway when ``p_r_w`` came from :func:`received_power_w`).

    Returns
    -------
    ndarray, shape (...)
        Bit rate, bit/s; 0 for zero received power.
    """
    p = np.asarray(p_r_w, dtype=float)
    b = _bitrate_with_background(p, resolved_background_radiance(cfg), cfg)
    if psi_rad is not None:
        b = np.where(np.abs(np.asarray(psi_rad, dtype=float)) <= cfg.psi_c_rad, b, 0.0)
    return b


def bitrate_at(d_m: ArrayLike, psi_rad: ArrayLike, cfg: OpticalLinkConfig) -> FloatArray:
    """Bit rate at link length ``d_m`` and pointing error ``psi_rad``, bit/s (shape broadcast)."""
    return bitrate_bps(received_power_w(d_m, psi_rad, cfg), cfg, psi_rad)


@functools.lru_cache(maxsize=64)
def _calibrate_cached(cfg: OpticalLinkConfig) -> float:
    p_r = received_power_w(cfg.d_c_target_m, 0.0, cfg)

    def excess(l_bg: float) -> float:
        return float(_bitrate_with_background(p_r, l_bg, cfg)) / cfg.target_bitrate_bps - 1.0

    if excess(0.0) <= 0.0:
        raise ValueError(
            "target_bitrate_bps: not reachable at d_c_target_m even with no background light "
            f"({float(_bitrate_with_background(p_r, 0.0, cfg)):.4g} bit/s)"
        )
    hi = 1.0
    while excess(hi) > 0.0:
        hi *= 4.0
    return _brentq(excess, 0.0, hi, xtol=1e-14, rtol=1e-13, maxiter=200)


def calibrate_background_radiance(cfg: OpticalLinkConfig) -> float:
    """Calibrate the solar background radiance ``L_bg`` the paper does not give.

    Solves (Brent's method) for ``L_bg`` such that the on-axis bit rate at the paper's slant
    height equals the target: ``B(d = d_c_target_m, psi = 0; L_bg) = target_bitrate_bps``.
    ``B`` falls monotonically with ``L_bg``, so the root is unique. With the Table I defaults,
    ``I_dark = 1 nA``, ``T = 290 K`` and ``R_L = 100 ohm`` it is about 1.50 W m^-2 sr^-1 nm^-1.

    Parameters
    ----------
    cfg : OpticalLinkConfig
        Its ``background_radiance`` field is ignored (it is what is solved for). Results are
        cached per configuration.

    Returns
    -------
    float
        ``L_bg``, W m^-2 sr^-1 nm^-1.

    Raises
    ------
    ValueError
        If the target rate is not reachable at ``d_c_target_m`` even in darkness.
    """
    return _calibrate_cached(replace(cfg, background_radiance=None))


# --------------------------------------------------------------------------------------------
# Connectivity cone (Section II-C)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cone:
    """Connectivity cone: apex at the ship's transceiver, axis straight down (Section II-C).

    A point at depth ``h`` below the apex and horizontal offset ``r`` is inside when its
    pointing error is within the FOV, ``r <= h tan(half_angle)``, and its link length is within
    the slant height, ``sqrt(r**2 + h**2) <= d_c``. Down to ``h_c = d_c cos(half_angle)`` the
    first condition binds (a true cone); between ``h_c`` and ``d_c`` the second does (a spherical
    cap), so the region is the spherical sector the bit-rate criterion implies.

    Attributes
    ----------
    d_c_m : float
        Slant height ``d_C``, m.
    half_angle_rad : float
        Half aperture ``Psi_C``, rad.
    """

    d_c_m: float
    half_angle_rad: float

    def __post_init__(self) -> None:
        require(self.d_c_m > 0.0, "d_c_m", f"must be > 0 m, got {self.d_c_m}")
        require(
            0.0 < self.half_angle_rad < math.pi / 2,
            "half_angle_rad",
            f"must be in (0, pi/2), got {self.half_angle_rad}",
        )

    @property
    def h_c_m(self) -> float:
        """Height of the cone ``h_C = d_C cos Psi_C``, m (6.9005 m for the paper's link)."""
        return self.d_c_m * math.cos(self.half_angle_rad)

    def radius_at_depth(self, depth_m: ArrayLike) -> FloatArray:
        """Largest horizontal offset still inside the cone at a given depth.

        Parameters
        ----------
        depth_m : array_like, shape (...)
            Depth below the apex, m.

        Returns
        -------
        ndarray, shape (...)
            ``depth tan Psi_C`` for ``0 <= depth <= h_C`` (2.194 m at 3.8 m);
            ``sqrt(d_C**2 - depth**2)`` for ``h_C < depth <= d_C``; 0 above the apex or
            below ``d_C``.
        """
        h = np.asarray(depth_m, dtype=float)
        valid = (h >= 0.0) & (h <= self.d_c_m)
        h_ok = np.where(valid, h, 0.0)
        lateral = h_ok * math.tan(self.half_angle_rad)
        cap = np.sqrt(np.clip(self.d_c_m**2 - h_ok**2, 0.0, None))
        return np.where(valid, np.minimum(lateral, cap), 0.0)

    def contains(
        self, dx_m: ArrayLike, dy_m: ArrayLike, depth_m: ArrayLike
    ) -> npt.NDArray[np.bool_]:
        """Whether points are inside the cone (boundary included).

        Parameters
        ----------
        dx_m, dy_m : array_like, shape (...)
            Horizontal offset of the point from the apex, m.
        depth_m : array_like, shape (...)
            Depth of the point below the apex, m; points at or above the apex are outside.

        Returns
        -------
        ndarray of bool, shape broadcast(dx_m, dy_m, depth_m)
        """
        r = np.hypot(np.asarray(dx_m, dtype=float), np.asarray(dy_m, dtype=float))
        h = np.asarray(depth_m, dtype=float)
        in_fov = r <= h * math.tan(self.half_angle_rad)
        in_range = np.hypot(r, h) <= self.d_c_m
        return np.asarray((h > 0.0) & in_fov & in_range)


@functools.lru_cache(maxsize=64)
def solve_cone(cfg: OpticalLinkConfig) -> Cone:
    """Connectivity cone of a link (Section II-C, Fig. 5b).

    ``d_C`` is the on-axis range at which the bit rate falls to the target,
    ``B(d_C, psi = 0) = target_bitrate_bps``, found with Brent's method (``B`` is transcendental
    and strictly decreasing in ``d``). With the calibrated ``L_bg`` it returns 7.968 m.

    Parameters
    ----------
    cfg : OpticalLinkConfig

    Returns
    -------
    Cone
        Slant height ``d_C`` and half-angle ``Psi_C``.
    """
    l_bg = resolved_background_radiance(cfg)

    def excess(d: float) -> float:
        p_r = received_power_w(d, 0.0, cfg)
        return float(np.log(_bitrate_with_background(p_r, l_bg, cfg) / cfg.target_bitrate_bps))

    lo, hi = 1e-3, 1.0
    if excess(lo) <= 0.0:
        raise ValueError("target_bitrate_bps: not reachable even at 1 mm on axis")
    while excess(hi) > 0.0:
        hi *= 2.0
    d_c = _brentq(excess, lo, hi, xtol=1e-12, rtol=1e-13, maxiter=200)
    return Cone(d_c_m=d_c, half_angle_rad=cfg.psi_c_rad)


# --------------------------------------------------------------------------------------------
# Link budget for ship / AUV positions
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkState:
    """Optical link state for one ship / AUV geometry.

    Attributes
    ----------
    d_m : float
        Link length (slant range), m.
    psi_rad : float
        Pointing error: angle between the vertical and the link, rad, in [0, pi/2].
    p_r_w : float
        Received optical power, W.
    bitrate_bps : float
        Achievable bit rate, bit/s.
    in_cone : bool
        Whether the AUV is inside the connectivity cone.
    link_up : bool
        Whether ``bitrate_bps >= target_bitrate_bps``.
    """

    d_m: float
    psi_rad: float
    p_r_w: float
    bitrate_bps: float
    in_cone: bool
    link_up: bool


@dataclass(frozen=True)
class LinkArrays:
    """Optical link state over a time series; every field has shape (n,). See :class:`LinkState`."""

    d_m: FloatArray
    psi_rad: FloatArray
    p_r_w: FloatArray
    bitrate_bps: FloatArray
    in_cone: npt.NDArray[np.bool_]
    link_up: npt.NDArray[np.bool_]


def link_budget_arrays(
    ship_xy: ArrayLike, auv_xy: ArrayLike, depth_m: ArrayLike, cfg: OpticalLinkConfig
) -> LinkArrays:
    """Optical link state for many ship / AUV positions (vectorised :func:`link_budget`).

    Parameters
    ----------
    ship_xy : array_like, shape (n, 2) or (2,)
        Ship transceiver position in the horizontal plane (x, y), m; at the surface.
    auv_xy : array_like, shape (n, 2) or (2,)
        AUV transceiver position (x, y), m.
    depth_m : array_like, shape (n,) or scalar
        AUV depth below the ship's transceiver, m, > 0.
    cfg : OpticalLinkConfig

    Returns
    -------
    LinkArrays
        Fields of shape (n,) (broadcast of the inputs' leading dimensions).

    Notes
    -----
    ``psi = atan2(r, h)`` with ``r`` the horizontal offset and ``h`` the depth: both
    transceivers point vertically, so the pointing error of each is the link's angle from the
    vertical (``phi = psi``, Section II-B).
    """
    ship = np.asarray(ship_xy, dtype=float)
    auv = np.asarray(auv_xy, dtype=float)
    if ship.shape[-1:] != (2,) or auv.shape[-1:] != (2,):
        raise ValueError("ship_xy, auv_xy: last dimension must be 2 (x, y)")
    h = np.asarray(depth_m, dtype=float)
    if np.any(h <= 0.0):
        raise ValueError("depth_m: must be > 0 m")
    delta = auv - ship
    dx, dy = delta[..., 0], delta[..., 1]
    r = np.hypot(dx, dy)
    d = np.hypot(r, h)
    psi = np.arctan2(r, h)
    p_r = received_power_w(d, psi, cfg)
    b = bitrate_bps(p_r, cfg, psi)
    cone = solve_cone(cfg)
    in_cone = cone.contains(dx, dy, h)
    shape = np.broadcast_shapes(d.shape, in_cone.shape)
    return LinkArrays(
        d_m=np.broadcast_to(d, shape).copy(),
        psi_rad=np.broadcast_to(psi, shape).copy(),
        p_r_w=np.broadcast_to(p_r, shape).copy(),
        bitrate_bps=np.broadcast_to(b, shape).copy(),
        in_cone=np.broadcast_to(in_cone, shape).copy(),
        link_up=np.broadcast_to(b >= cfg.target_bitrate_bps, shape).copy(),
    )


def link_budget(
    ship_xy: ArrayLike, auv_xy: ArrayLike, depth_m: float, cfg: OpticalLinkConfig
) -> LinkState:
    """Optical link state for one ship / AUV geometry.

    Parameters
    ----------
    ship_xy : array_like, shape (2,)
        Ship transceiver position (x, y), m, at the surface.
    auv_xy : array_like, shape (2,)
        AUV transceiver position (x, y), m.
    depth_m : float
        AUV depth below the ship's transceiver, m, > 0.
    cfg : OpticalLinkConfig

    Returns
    -------
    LinkState
    """
    ship = np.asarray(ship_xy, dtype=float)
    auv = np.asarray(auv_xy, dtype=float)
    if ship.shape != (2,) or auv.shape != (2,):
        raise ValueError("ship_xy, auv_xy: must have shape (2,)")
    h = float(depth_m)
    if h <= 0.0:
        raise ValueError("depth_m: must be > 0 m")
    # The same operations as link_budget_arrays on 0-d values (so the same bits), without its
    # broadcasting copies: this runs every control period in the modem.
    delta = auv - ship
    dx, dy = delta[0], delta[1]
    r = np.hypot(dx, dy)
    d = np.hypot(r, h)
    psi = np.arctan2(r, h)
    p_r = received_power_w(d, psi, cfg)
    b = bitrate_bps(p_r, cfg, psi)
    b_f = float(b)
    return LinkState(
        d_m=float(d),
        psi_rad=float(psi),
        p_r_w=float(p_r),
        bitrate_bps=b_f,
        in_cone=bool(solve_cone(cfg).contains(dx, dy, h)),
        link_up=bool(b_f >= cfg.target_bitrate_bps),
    )


# --------------------------------------------------------------------------------------------
# Packet-level channel: frame errors from the same budget (DESIGN.md, last bullets)
# --------------------------------------------------------------------------------------------

#: Line rates a modem can pick from (bit/s), as real optical modems offer a ladder of rates.
DEFAULT_LINE_RATES_BPS: tuple[float, ...] = (
    1e6, 2e6, 5e6, 1e7, 2e7, 5e7, 1e8, 2e8, 5e8, 1e9,
)


def root_gap_per_s(p_r_w: ArrayLike, cfg: OpticalLinkConfig) -> FloatArray:
    """``sqrt(n_s + n_n) - sqrt(n_n)`` of the photon-counting receiver, sqrt(1/s).

    Parameters
    ----------
    p_r_w : array_like, shape (...)
        Received optical power, W.
    cfg : OpticalLinkConfig
        With ``background_radiance`` resolved or None (then calibrated).

    Returns
    -------
    ndarray, shape (...)
        Computed as ``n_s / (sqrt(n_s + n_n) + sqrt(n_n))`` (no cancellation when
        ``n_s << n_n``); the bit rate at the target BER is ``root_gap**2 / Q**2``.
    """
    n_s = cfg.responsivity_a_per_w * np.clip(np.asarray(p_r_w, dtype=float), 0.0, None) / Q_E_C
    n_n = noise_count_rate_per_s(resolved_background_radiance(cfg), cfg)
    if n_n <= 0.0:
        return np.asarray(np.sqrt(n_s), dtype=float)
    return np.asarray(n_s / (np.sqrt(n_s + n_n) + math.sqrt(n_n)), dtype=float)


def line_ber(root_gap: ArrayLike, line_rate_bps: ArrayLike) -> FloatArray:
    """Bit error rate of OOK at a line rate ``B`` (DESIGN.md).

    At ``B`` bit/s the counts per bit are ``n_s / B`` and ``n_n / B``, so
    ``Q(B) = (sqrt(n_s + n_n) - sqrt(n_n)) / sqrt(B)`` and ``BER(B) = erfc(Q / sqrt(2)) / 2``.

    Parameters
    ----------
    root_gap : array_like, shape (...)
        ``sqrt(n_s + n_n) - sqrt(n_n)`` from :func:`root_gap_per_s`, sqrt(1/s).
    line_rate_bps : array_like, shape (...)
        Line rate ``B`` > 0, bit/s (broadcast with ``root_gap``).

    Returns
    -------
    ndarray, shape broadcast(...)
        BER in (0, 0.5]; 0.5 without signal. At ``B`` = :func:`bitrate_bps` it is ``cfg.ber``.
    """
    q = np.asarray(root_gap, dtype=float) / np.sqrt(np.asarray(line_rate_bps, dtype=float))
    from scipy.special import erfc  # at first use (see _brentq)

    return np.asarray(0.5 * erfc(q / math.sqrt(2.0)), dtype=float)


def frame_error_prob(ber: ArrayLike, frame_bits: int) -> FloatArray:
    """Probability that a frame of ``frame_bits`` bits has at least one bit error.

    ``1 - (1 - BER)**L`` (independent bit errors, no FEC), computed as
    ``-expm1(L log1p(-BER))`` so that it stays exact for tiny BER.

    Parameters
    ----------
    ber : array_like, shape (...)
        Bit error rate in [0, 1).
    frame_bits : int
        Frame length ``L`` on the line (payload and header), bits, > 0.
    """
    require(frame_bits > 0, "frame_bits", "must be > 0")
    b = np.clip(np.asarray(ber, dtype=float), 0.0, 1.0 - 1e-16)
    return np.asarray(-np.expm1(frame_bits * np.log1p(-b)), dtype=float)


@dataclass(frozen=True)
class LineChoice:
    """The line rate a modem picks for one period and what it implies.

    Attributes
    ----------
    line_rate_bps : float
        Chosen rung of the ladder, bit/s (0: nothing is worth sending).
    ber : float
        Bit error rate at that rate.
    frame_error_prob : float
        Loss probability of one frame at that rate.
    """

    line_rate_bps: float
    ber: float
    frame_error_prob: float


def choose_line_rate(
    root_gap: float,
    frame_bits: int,
    ladder_bps: ArrayLike = DEFAULT_LINE_RATES_BPS,
    demand_bps: float | None = None,
    max_losses_per_s: float | None = None,
) -> LineChoice:
    """Rung of the rate ladder with the largest expected frame goodput ``B (1 - FER(B))``;
    with ``demand_bps``, the slowest rung (so the fewest frame errors) whose expected goodput
    still covers the demand, if one does.

    Parameters
    ----------
    root_gap : float
        ``sqrt(n_s + n_n) - sqrt(n_n)`` at the receiver, sqrt(1/s).
    frame_bits : int
        Frame length on the line, bits.
    ladder_bps : tuple of float
        Available line rates, bit/s.
    demand_bps : float, optional
        What the sender has to send, bit/s (its queue over one period).
    max_losses_per_s : float, optional
        Most frame losses per second the acknowledgements can name (ranges per ack over the
        ack interval): faster rates lose more frames than the return channel can report,
        and the holes it cannot name are repaired only by timeouts. Rates beyond it are left
        out (the slowest rate stays, whatever its losses).

    Returns
    -------
    LineChoice
        Rate 0 (and frame loss 1) when no rung delivers a frame with probability above 1e-6:
        the modem then keeps quiet rather than send into a dead link (outside the cone).
    """
    rates = np.asarray(ladder_bps, dtype=float)
    ber = line_ber(root_gap, rates)
    fer = frame_error_prob(ber, frame_bits)
    good = rates * (1.0 - fer)
    if max_losses_per_s is not None:
        over = fer * rates / frame_bits > max_losses_per_s
        over[int(np.argmin(rates))] = False
        good = np.where(over, -1.0, good)
    i = int(np.argmax(good))
    if demand_bps is not None:
        enough = np.flatnonzero(good >= demand_bps)
        if enough.size:
            i = int(enough[np.argmin(rates[enough])])
    if 1.0 - fer[i] < 1e-6:
        return LineChoice(0.0, 0.5, 1.0)
    return LineChoice(float(rates[i]), float(ber[i]), float(fer[i]))


#: Frame lengths a modem may choose (payload bytes; the header comes on top).
FRAME_BYTES_MIN, FRAME_BYTES_MAX = 256, 65536
#: Neighbouring rates of a modem's continuous rate setting differ by this factor (1 %).
RATE_STEP = 1.01


def line_rate_grid(lo_bps: float, hi_bps: float) -> FloatArray:
    """The rates of a continuous rate setting from ``lo_bps`` to ``hi_bps``, 1 % apart.

    Returns
    -------
    ndarray, shape (n,)
        Increasing, both ends included (``n`` = 1 when they are equal).
    """
    require(0 < lo_bps <= hi_bps, "line_rate_range_bps", "must be 0 < low <= high")
    n = math.ceil(math.log(hi_bps / lo_bps) / math.log(RATE_STEP)) + 1
    return np.geomspace(lo_bps, hi_bps, max(n, 1))


def best_payload_bytes(
    ber: ArrayLike,
    header_bytes: int,
    lo_bytes: int = FRAME_BYTES_MIN,
    hi_bytes: int = FRAME_BYTES_MAX,
) -> FloatArray:
    """Payload length ``L`` that maximises ``(1 - BER)^(8 (L + H)) L / (L + H)``.

    The log of it is concave in ``L``; its stationary point solves
    ``1/L - 1/(L + H) = -8 log(1 - BER)``, i.e. ``L = (sqrt(H^2 + 4 H / a) - H) / 2`` with
    ``a = -8 log1p(-BER)``; clipped to ``[lo_bytes, hi_bytes]`` it is the best length there.

    Parameters
    ----------
    ber : array_like, shape (...)
        Bit error rate in [0, 0.5].
    header_bytes : int
        Per-frame overhead ``H`` on the line, bytes.

    Returns
    -------
    ndarray, shape (...)
        Payload bytes (not rounded).
    """
    h = float(header_bytes)
    a = -8.0 * np.log1p(-np.clip(np.asarray(ber, dtype=float), 0.0, 0.5))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        length = np.where(a > 0, (np.sqrt(h * h + 4.0 * h / a) - h) / 2.0, float(hi_bytes))
    if h == 0.0:
        length = np.full_like(a, float(lo_bytes))  # no overhead: shorter is always better
    return np.asarray(np.clip(length, lo_bytes, hi_bytes), dtype=float)


def expected_goodput_bps(
    root_gap: ArrayLike, rate_bps: ArrayLike, payload_bytes: ArrayLike, header_bytes: int
) -> FloatArray:
    """Expected payload goodput ``B (1 - FER(B, L)) L / (L + H)`` of a modem at line rate
    ``B`` sending frames of ``L`` payload bytes and ``H`` header bytes (arguments broadcast).
    """
    b = np.asarray(rate_bps, dtype=float)
    length = np.asarray(payload_bytes, dtype=float)
    ber = np.clip(line_ber(root_gap, b), 0.0, 1.0 - 1e-16)
    ok = np.exp(8.0 * (length + header_bytes) * np.log1p(-ber))
    return np.asarray(b * ok * length / (length + header_bytes), dtype=float)


def goodput_bound_bps(
    root_gap: ArrayLike,
    rates_bps: ArrayLike,
    header_bytes: int,
    lo_bytes: int = FRAME_BYTES_MIN,
    hi_bytes: int = FRAME_BYTES_MAX,
) -> FloatArray:
    """The most expected goodput any rate of ``rates_bps`` and any frame length in
    ``[lo_bytes, hi_bytes]`` gives under the link model (the best length exactly, per rate).

    Parameters
    ----------
    root_gap : array_like, shape (n,)
        ``sqrt(n_s + n_n) - sqrt(n_n)`` per sample, sqrt(1/s).
    rates_bps : array_like, shape (m,)
        The rates the modem can use (:func:`line_rate_grid` or a ladder).

    Returns
    -------
    ndarray, shape (n,)
        bit/s of payload.
    """
    g = np.atleast_1d(np.asarray(root_gap, dtype=float))[:, None]
    rates = np.asarray(rates_bps, dtype=float)[None, :]
    ber = line_ber(g, rates)
    length = best_payload_bytes(ber, header_bytes, lo_bytes, hi_bytes)
    good = expected_goodput_bps(g, rates, length, header_bytes)
    return np.asarray(good.max(axis=1), dtype=float)


@functools.lru_cache(maxsize=16)
def best_frame_bytes(
    header_bytes: int, lo_bytes: int = FRAME_BYTES_MIN, hi_bytes: int = FRAME_BYTES_MAX
) -> int:
    """The frame length (payload bytes) a modem uses when the scenario leaves it open.

    With ``x = B / root_gap^2`` the BER depends on ``x`` alone, so the expected goodput is
    ``root_gap^2 f(x, L)``: the best length does not depend on where the vehicle is, as long as
    its best rate lies inside the rate range. It is found once, over ``x`` 1 % apart, with the
    best length per ``x`` from :func:`best_payload_bytes`, and rounded to whole bytes.
    """
    x = np.geomspace(1e-3, 10.0, 1000)
    ber = line_ber(1.0, x)
    length = best_payload_bytes(ber, header_bytes, lo_bytes, hi_bytes)
    good = expected_goodput_bps(1.0, x, length, header_bytes)
    return round(float(length[int(np.argmax(good))]))


__all__ = [
    "DEFAULT_LINE_RATES_BPS",
    "FRAME_BYTES_MAX",
    "FRAME_BYTES_MIN",
    "K_B_J_PER_K",
    "Q_E_C",
    "RATE_STEP",
    "Cone",
    "LineChoice",
    "LinkArrays",
    "LinkState",
    "OpticalLinkConfig",
    "background_current_a",
    "best_frame_bytes",
    "best_payload_bytes",
    "bitrate_at",
    "bitrate_bps",
    "calibrate_background_radiance",
    "channel_loss",
    "choose_line_rate",
    "concentrator_gain",
    "effective_area",
    "expected_goodput_bps",
    "fov_solid_angle_sr",
    "frame_error_prob",
    "goodput_bound_bps",
    "lambert_order",
    "line_ber",
    "line_rate_grid",
    "link_budget",
    "link_budget_arrays",
    "noise_count_rate_per_s",
    "q_factor",
    "radiant_intensity",
    "received_power_dbw",
    "received_power_w",
    "resolved_background_radiance",
    "root_gap_per_s",
    "solve_cone",
]
