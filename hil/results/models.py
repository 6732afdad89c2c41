"""``hil models``: print the constants the models derive from the paper's parameters.

Every number the paper quotes that follows from its parameters (Lambert order, concentrator
gain, cone slant height and height, cone radius at the working depth, acoustic far field,
Thorp absorption at the beacon frequency) is recomputed here from the code that the emulator
runs, together with the calibrated background radiance and the on-axis bit rate at a few
ranges, so a reader can check them against the paper and DESIGN.md in one command.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from services.acquisition.core import thorp_absorption_db_per_km
from services.modem.core import (
    OpticalLinkConfig,
    bitrate_at,
    calibrate_background_radiance,
    concentrator_gain,
    lambert_order,
    solve_cone,
)

#: AUV working depth, m (Section IV-B: sqrt(50 + h**2) = 8.03 m gives h = 3.8 m).
DEPTH_M = 3.8
#: Hydrophone pair baseline l, m.
BASELINE_M = 2.0
#: Speed of sound v_a, m/s (Section II-A).
SOUND_SPEED_M_S = 1500.0
#: Beacon frequency f_Ac, Hz.
BEACON_FREQ_HZ = 100.0
#: Ranges, m, at which the on-axis bit rate is tabulated (DESIGN.md).
BITRATE_RANGES_M = (3.0, 3.8, 5.0, 8.0, 10.0)


def _range_key(d_m: float) -> str:
    return f"{d_m:g}"


def derived_constants(cfg: OpticalLinkConfig | None = None) -> dict[str, Any]:
    """Constants derived from the paper's parameters.

    Parameters
    ----------
    cfg : OpticalLinkConfig, optional
        Optical link; default Table I with the calibrated background radiance.

    Returns
    -------
    dict
        ``lambert_m`` (eq 6), ``concentrator_gain`` (eq 8), ``d_c_m`` and ``h_c_m`` (m,
        Section II-C), ``cone_radius_m`` (m, at ``depth_m``), ``depth_m`` (3.8 m),
        ``far_field_m`` (``l**2 / (v_a / f)``, m), ``thorp_db_per_km`` (eq 4 at f_Ac,
        dB/km), ``background_radiance`` (W m^-2 sr^-1 nm^-1) and ``log10_bitrate_on_axis``
        (mapping from range in metres as a string, e.g. ``"3.8"``, to log10 of bit/s).
    """
    link = OpticalLinkConfig() if cfg is None else cfg
    cone = solve_cone(link)
    ranges = np.asarray(BITRATE_RANGES_M)
    log10_b = np.log10(bitrate_at(ranges, 0.0, link))
    wavelength_m = SOUND_SPEED_M_S / BEACON_FREQ_HZ
    return {
        "lambert_m": lambert_order(link.phi_half_rad),
        "concentrator_gain": concentrator_gain(link.n_refr, link.psi_c_rad),
        "d_c_m": cone.d_c_m,
        "h_c_m": cone.h_c_m,
        "cone_radius_m": float(cone.radius_at_depth(DEPTH_M)),
        "depth_m": DEPTH_M,
        "far_field_m": BASELINE_M**2 / wavelength_m,
        "thorp_db_per_km": float(thorp_absorption_db_per_km(BEACON_FREQ_HZ / 1000.0)),
        "background_radiance": (
            link.background_radiance
            if link.background_radiance is not None
            else calibrate_background_radiance(link)
        ),
        "log10_bitrate_on_axis": {
            _range_key(float(d)): float(v) for d, v in zip(ranges, log10_b, strict=True)
        },
    }


_ROWS: tuple[tuple[str, str, str], ...] = (
    ("lambert_m", "", "Lambert mode number m, eq (6)"),
    ("concentrator_gain", "", "concentrator gain n^2/sin^2(Psi_C), eq (8)"),
    ("d_c_m", "m", "cone slant height d_C (B = target on axis)"),
    ("h_c_m", "m", "cone height h_C = d_C cos(Psi_C)"),
    ("cone_radius_m", "m", "cone radius at the working depth"),
    ("depth_m", "m", "AUV working depth"),
    ("far_field_m", "m", "acoustic far field l^2 / (v_a / f)"),
    ("thorp_db_per_km", "dB/km", "Thorp absorption at f_Ac, eq (4)"),
    ("background_radiance", "W/(m^2 sr nm)", "background radiance L_bg (calibrated)"),
)


def format_table(constants: dict[str, Any]) -> str:
    """Render :func:`derived_constants` as an aligned, human-readable table."""
    lines: list[tuple[str, str, str, str]] = [
        (key, f"{constants[key]:.6g}", unit, what) for key, unit, what in _ROWS
    ]
    for d, v in constants["log10_bitrate_on_axis"].items():
        lines.append(
            (f"log10_bitrate_on_axis[{d}]", f"{v:.4f}", "log10(bit/s)", f"on-axis B at {d} m")
        )
    widths = [max(len(row[i]) for row in lines) for i in range(3)]
    return "\n".join(
        f"{k:<{widths[0]}}  {v:>{widths[1]}}  {u:<{widths[2]}}  {w}".rstrip()
        for k, v, u, w in lines
    )






__all__ = ["derived_constants", "format_table"]
