"""Three-degree-of-freedom horizontal-plane AUV model, eqs (11)-(13) and Table III.

The vehicle moves at constant depth with state ``x = [x_m, y_m, psi_rad, u, v, r]``: the
earth-fixed pose ``eta = [x, y, psi]`` (m, m, rad) followed by the body-frame velocity
``nu = [u, v, r]`` (m/s, m/s, rad/s). Inputs are the body-frame generalised force
``tau = [surge N, sway N, yaw N m]`` and an optional disturbance ``tau_w`` of the same shape.

Dynamics (g(eta) = 0, the paper's horizontal-plane case)::

    M nu_dot + C(nu) nu + D(nu) nu = tau + tau_w      # eq (11)
    eta_dot = R(psi) nu                                # eq (12), R from eq (13)

Yaw is integrated as a continuous (unwrapped) angle; wrap it only when reporting it.
Everything here is pure: inputs are never modified and every result is a new array.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.config import require
from shared.geometry import FloatArray

STATE_DIM = 6
"""Length of the state vector ``[x_m, y_m, psi_rad, u, v, r]``."""

INPUT_DIM = 3
"""Length of ``tau`` and ``tau_w``: ``[surge N, sway N, yaw N m]``."""

_Vec = tuple[float, ...]


@dataclass(frozen=True)
class VehicleParams:
    """Rigid-body-plus-added-mass and damping coefficients of the AUV, Table III.

    Damping is linear plus quadratic in each axis (the paper's ``d11 = 70 + 100 u`` is read as
    ``-X_u - X_{u|u|} |u|``, see DESIGN.md)::

        d11 = d11_lin + d11_quad |u|    (kg/s)
        d22 = d22_lin + d22_quad |v|    (kg/s)
        d33 = d33_lin + d33_quad |r|    (kg m^2/s)

    Attributes
    ----------
    m11_kg, m22_kg : float
        Surge and sway mass including added mass, ``m - X_udot``, ``m - Y_vdot`` (kg), > 0.
    m33_kgm2 : float
        Yaw inertia including added inertia, ``I_z - N_rdot`` (kg m^2), > 0.
    d11_lin, d22_lin : float
        Linear surge and sway damping (kg/s), >= 0.
    d33_lin : float
        Linear yaw damping (kg m^2/s), >= 0.
    d11_quad, d22_quad : float
        Quadratic surge and sway damping (kg/m), >= 0.
    d33_quad : float
        Quadratic yaw damping (kg m^2), >= 0.
    """

    m11_kg: float = 120.0
    m22_kg: float = 300.0
    m33_kgm2: float = 96.0
    d11_lin: float = 70.0
    d11_quad: float = 100.0
    d22_lin: float = 100.0
    d22_quad: float = 200.0
    d33_lin: float = 50.0
    d33_quad: float = 100.0

    def __post_init__(self) -> None:
        for name in ("m11_kg", "m22_kg", "m33_kgm2"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0.0, name, f"must be > 0, got {value!r}")
        for name in (
            "d11_lin",
            "d11_quad",
            "d22_lin",
            "d22_quad",
            "d33_lin",
            "d33_quad",
        ):
            value = getattr(self, name)
            require(math.isfinite(value) and value >= 0.0, name, f"must be >= 0, got {value!r}")

    def scaled(self, mass_factor: float, damping_factor: float) -> VehicleParams:
        """Return a copy with every mass and every damping coefficient scaled.

        Used for model-error scenarios: the plant runs with scaled parameters while the
        controller's model keeps the nominal ones.

        Parameters
        ----------
        mass_factor : float
            Multiplies ``m11_kg``, ``m22_kg`` and ``m33_kgm2``; must be > 0.
        damping_factor : float
            Multiplies all six damping coefficients; must be >= 0.

        Returns
        -------
        VehicleParams
            A new, validated instance (``self`` is unchanged).
        """
        require(
            math.isfinite(mass_factor) and mass_factor > 0.0,
            "mass_factor",
            f"must be > 0, got {mass_factor!r}",
        )
        require(
            math.isfinite(damping_factor) and damping_factor >= 0.0,
            "damping_factor",
            f"must be >= 0, got {damping_factor!r}",
        )
        return dataclasses.replace(
            self,
            m11_kg=self.m11_kg * mass_factor,
            m22_kg=self.m22_kg * mass_factor,
            m33_kgm2=self.m33_kgm2 * mass_factor,
            d11_lin=self.d11_lin * damping_factor,
            d11_quad=self.d11_quad * damping_factor,
            d22_lin=self.d22_lin * damping_factor,
            d22_quad=self.d22_quad * damping_factor,
            d33_lin=self.d33_lin * damping_factor,
            d33_quad=self.d33_quad * damping_factor,
        )


def _vec(a: npt.ArrayLike, n: int, name: str) -> FloatArray:
    """Return ``a`` as a new float64 vector of length ``n`` or raise ValueError."""
    arr = np.array(a, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    return arr


def mass_matrix(p: VehicleParams) -> FloatArray:
    """Inertia matrix ``M = diag(m11, m22, m33)`` of eq (11).

    Parameters
    ----------
    p : VehicleParams

    Returns
    -------
    numpy.ndarray, shape (3, 3)
        kg, kg, kg m^2 on the diagonal.
    """
    return np.diag([p.m11_kg, p.m22_kg, p.m33_kgm2])


def coriolis_matrix(nu: npt.ArrayLike, p: VehicleParams) -> FloatArray:
    """Coriolis-centripetal matrix ``C(nu)`` exactly as given under eq (11).

    ::

        C(nu) = [[0,        0,         -m22 v],
                 [0,        0,          m11 u],
                 [m22 v,   -m11 u,      0    ]]

    It is skew-symmetric, so ``nu.T C(nu) nu = 0``: it exchanges energy between axes but does
    no work.

    Parameters
    ----------
    nu : array_like, shape (3,)
        Body velocity ``[u m/s, v m/s, r rad/s]``.
    p : VehicleParams

    Returns
    -------
    numpy.ndarray, shape (3, 3)
    """
    u, v, _ = _vec(nu, INPUT_DIM, "nu")
    return np.array(
        [
            [0.0, 0.0, -p.m22_kg * v],
            [0.0, 0.0, p.m11_kg * u],
            [p.m22_kg * v, -p.m11_kg * u, 0.0],
        ]
    )


def damping_matrix(nu: npt.ArrayLike, p: VehicleParams) -> FloatArray:
    """Linear-plus-quadratic damping matrix ``D(nu)`` of eq (11), Table III.

    Parameters
    ----------
    nu : array_like, shape (3,)
        Body velocity ``[u m/s, v m/s, r rad/s]``.
    p : VehicleParams

    Returns
    -------
    numpy.ndarray, shape (3, 3)
        ``diag(d11_lin + d11_quad |u|, d22_lin + d22_quad |v|, d33_lin + d33_quad |r|)``.
    """
    u, v, r = _vec(nu, INPUT_DIM, "nu")
    return np.diag(
        [
            p.d11_lin + p.d11_quad * abs(u),
            p.d22_lin + p.d22_quad * abs(v),
            p.d33_lin + p.d33_quad * abs(r),
        ]
    )


def _nu_dot_scalar(
    u: float,
    v: float,
    r: float,
    t1: float,
    t2: float,
    t3: float,
    p: VehicleParams,
) -> tuple[float, float, float]:
    # eq (11) with M, C, D written out; M is diagonal so M^-1 is a per-axis division. Scalar
    # arithmetic keeps the 5 ms integrator cheap enough for lockstep runs faster than real time.
    # C(nu) nu = [-m22 v r, m11 u r, m22 v u - m11 u v].
    cn1 = -p.m22_kg * v * r
    cn2 = p.m11_kg * u * r
    cn3 = (p.m22_kg - p.m11_kg) * u * v
    dn1 = (p.d11_lin + p.d11_quad * abs(u)) * u
    dn2 = (p.d22_lin + p.d22_quad * abs(v)) * v
    dn3 = (p.d33_lin + p.d33_quad * abs(r)) * r
    return (
        (t1 - cn1 - dn1) / p.m11_kg,
        (t2 - cn2 - dn2) / p.m22_kg,
        (t3 - cn3 - dn3) / p.m33_kgm2,
    )


def _total_input(tau: npt.ArrayLike, tau_w: npt.ArrayLike | None) -> FloatArray:
    total = _vec(tau, INPUT_DIM, "tau")
    if tau_w is not None:
        total = total + _vec(tau_w, INPUT_DIM, "tau_w")
    return total


def nu_dot(
    nu: npt.ArrayLike,
    tau: npt.ArrayLike,
    p: VehicleParams,
    tau_w: npt.ArrayLike | None = None,
) -> FloatArray:
    """Body-frame acceleration from eq (11) with ``g(eta) = 0``.

    ``nu_dot = M^-1 (tau + tau_w - C(nu) nu - D(nu) nu)``.

    Parameters
    ----------
    nu : array_like, shape (3,)
        Body velocity ``[u m/s, v m/s, r rad/s]``.
    tau : array_like, shape (3,)
        Control force ``[surge N, sway N, yaw N m]``.
    p : VehicleParams
    tau_w : array_like, shape (3,), optional
        External disturbance, same units as ``tau``; ``None`` means zero.

    Returns
    -------
    numpy.ndarray, shape (3,)
        ``[u_dot m/s^2, v_dot m/s^2, r_dot rad/s^2]``.
    """
    u, v, r = _vec(nu, INPUT_DIM, "nu").tolist()
    t1, t2, t3 = _total_input(tau, tau_w).tolist()
    return np.array(_nu_dot_scalar(u, v, r, t1, t2, t3, p))


def _derivative_tuple(
    x: _Vec,
    t1: float,
    t2: float,
    t3: float,
    p: VehicleParams,
) -> _Vec:
    psi, u, v, r = x[2], x[3], x[4], x[5]
    c = math.cos(psi)
    s = math.sin(psi)
    du, dv, dr = _nu_dot_scalar(u, v, r, t1, t2, t3, p)
    # eq (12) with R(psi) from eq (13).
    return (c * u - s * v, s * u + c * v, r, du, dv, dr)


def state_derivative(
    x: npt.ArrayLike,
    tau: npt.ArrayLike,
    p: VehicleParams,
    tau_w: npt.ArrayLike | None = None,
) -> FloatArray:
    """Time derivative of the full state, eqs (11)-(13).

    Parameters
    ----------
    x : array_like, shape (6,)
        ``[x_m, y_m, psi_rad, u m/s, v m/s, r rad/s]``; ``psi`` need not be wrapped.
    tau : array_like, shape (3,)
        Control force ``[surge N, sway N, yaw N m]``.
    p : VehicleParams
    tau_w : array_like, shape (3,), optional
        External disturbance; ``None`` means zero.

    Returns
    -------
    numpy.ndarray, shape (6,)
        ``[x_dot, y_dot, psi_dot, u_dot, v_dot, r_dot]`` with ``eta_dot = R(psi) nu`` (eq 12).
    """
    xs = _vec(x, STATE_DIM, "x")
    t1, t2, t3 = _total_input(tau, tau_w).tolist()
    return np.array(_derivative_tuple(tuple(xs.tolist()), t1, t2, t3, p))


def _rk4_tuple(
    x: _Vec,
    t1: float,
    t2: float,
    t3: float,
    h: float,
    p: VehicleParams,
) -> _Vec:
    k1 = _derivative_tuple(x, t1, t2, t3, p)
    xa = tuple(xi + 0.5 * h * ki for xi, ki in zip(x, k1, strict=True))
    k2 = _derivative_tuple(xa, t1, t2, t3, p)
    xb = tuple(xi + 0.5 * h * ki for xi, ki in zip(x, k2, strict=True))
    k3 = _derivative_tuple(xb, t1, t2, t3, p)
    xc = tuple(xi + h * ki for xi, ki in zip(x, k3, strict=True))
    k4 = _derivative_tuple(xc, t1, t2, t3, p)
    return tuple(
        xi + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d)
        for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)
    )


def rk4_stepper(p: VehicleParams) -> Callable[[_Vec, float, float, float, float], _Vec]:
    """:func:`rk4_step` on plain floats for inner loops: ``step(x, t1, t2, t3, h) -> x``.

    ``x`` is the 6-tuple state, ``t1, t2, t3`` the total input (tau + tau_w) and ``h`` the
    step. The same operations in the same order as :func:`rk4_step` (so the same bits), with
    the parameters bound once instead of looked up on every derivative, and no array
    conversion or checks: the plant runs ten of these every control period.
    """
    m11, m22, m33 = p.m11_kg, p.m22_kg, p.m33_kgm2
    m22_neg, m22_m11 = -p.m22_kg, p.m22_kg - p.m11_kg
    d11l, d11q, d22l, d22q = p.d11_lin, p.d11_quad, p.d22_lin, p.d22_quad
    d33l, d33q = p.d33_lin, p.d33_quad
    cos, sin = math.cos, math.sin

    def deriv(psi: float, u: float, v: float, r: float, t1: float, t2: float, t3: float) -> _Vec:
        c = cos(psi)
        s = sin(psi)
        # eq (11) as in _nu_dot_scalar, eq (12) with R(psi) from eq (13).
        du = (t1 - m22_neg * v * r - (d11l + d11q * abs(u)) * u) / m11
        dv = (t2 - m11 * u * r - (d22l + d22q * abs(v)) * v) / m22
        dr = (t3 - m22_m11 * u * v - (d33l + d33q * abs(r)) * r) / m33
        return (c * u - s * v, s * u + c * v, r, du, dv, dr)

    def step(x: _Vec, t1: float, t2: float, t3: float, h: float) -> _Vec:
        x0, x1, x2, x3, x4, x5 = x
        hh = 0.5 * h
        a0, a1, a2, a3, a4, a5 = deriv(x2, x3, x4, x5, t1, t2, t3)
        b0, b1, b2, b3, b4, b5 = deriv(
            x2 + hh * a2, x3 + hh * a3, x4 + hh * a4, x5 + hh * a5, t1, t2, t3
        )
        c0, c1, c2, c3, c4, c5 = deriv(
            x2 + hh * b2, x3 + hh * b3, x4 + hh * b4, x5 + hh * b5, t1, t2, t3
        )
        d0, d1, d2, d3, d4, d5 = deriv(
            x2 + h * c2, x3 + h * c3, x4 + h * c4, x5 + h * c5, t1, t2, t3
        )
        h6 = h / 6.0
        return (
            x0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0),
            x1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
            x2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
            x3 + h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3),
            x4 + h6 * (a4 + 2.0 * b4 + 2.0 * c4 + d4),
            x5 + h6 * (a5 + 2.0 * b5 + 2.0 * c5 + d5),
        )

    return step


def _check_dt(dt_s: float) -> float:
    dt = float(dt_s)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt_s: must be finite and > 0, got {dt_s!r}")
    return dt


def rk4_step(
    x: npt.ArrayLike,
    tau: npt.ArrayLike,
    dt_s: float,
    p: VehicleParams,
    tau_w: npt.ArrayLike | None = None,
) -> FloatArray:
    """Advance the state by one classical fourth-order Runge-Kutta step.

    ``tau`` and ``tau_w`` are held constant over the step (zero-order hold).

    Why RK4: the right-hand side of eqs (11)-(12) is smooth (the ``|u| u`` damping terms are
    C^1) and non-stiff at the Table III parameters (the fastest open-loop time constant,
    ``m11 / d11`` ~ 1.7 s at rest and still ~0.4 s at 2 m/s, is far longer than 5 ms, and
    the PD loop's poles are near 1 rad/s). A fixed step is required anyway:
    in lockstep the plant must produce the same bits for the same inputs regardless of the
    machine, and the command changes only at control-period boundaries (a ZOH over 10 x 5 ms
    sub-steps), which an adaptive solver would have to be stopped and restarted at. At 5 ms
    RK4's local error is O(h^5), several orders of magnitude below any sensor noise (the
    tests check it against ``scipy.integrate.solve_ivp`` at rtol 1e-10).

    Parameters
    ----------
    x : array_like, shape (6,)
        ``[x_m, y_m, psi_rad, u m/s, v m/s, r rad/s]``. Not modified.
    tau : array_like, shape (3,)
        Control force ``[surge N, sway N, yaw N m]``, held over the step.
    dt_s : float
        Step length in seconds, > 0 (the paper's 0.005 s).
    p : VehicleParams
    tau_w : array_like, shape (3,), optional
        Disturbance, held over the step; ``None`` means zero.

    Returns
    -------
    numpy.ndarray, shape (6,)
        The state after ``dt_s``. Yaw is not wrapped.
    """
    xs = _vec(x, STATE_DIM, "x")
    h = _check_dt(dt_s)
    t1, t2, t3 = _total_input(tau, tau_w).tolist()
    return np.array(_rk4_tuple(tuple(xs.tolist()), t1, t2, t3, h, p))


def integrate(
    x0: npt.ArrayLike,
    tau: npt.ArrayLike,
    dt_s: float,
    n_steps: int,
    p: VehicleParams,
    tau_w: npt.ArrayLike | None = None,
) -> FloatArray:
    """Integrate ``n_steps`` RK4 steps with the inputs held over the whole call (ZOH).

    This is one control period of the plant: ten 5 ms sub-steps with the last command.

    Parameters
    ----------
    x0 : array_like, shape (6,)
        Initial state ``[x_m, y_m, psi_rad, u, v, r]``. Not modified.
    tau : array_like, shape (3,)
        Control force ``[surge N, sway N, yaw N m]``, constant over the call.
    dt_s : float
        Sub-step length in seconds, > 0.
    n_steps : int
        Number of sub-steps, >= 0.
    p : VehicleParams
    tau_w : array_like, shape (3,), optional
        Disturbance, constant over the call; ``None`` means zero.

    Returns
    -------
    numpy.ndarray, shape (n_steps + 1, 6)
        Row ``k`` is the state at ``k * dt_s`` after the start; row 0 equals ``x0``. Yaw is
        not wrapped.
    """
    xs = _vec(x0, STATE_DIM, "x0")
    h = _check_dt(dt_s)
    if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 0:
        raise ValueError(f"n_steps: must be an integer >= 0, got {n_steps!r}")
    t1, t2, t3 = _total_input(tau, tau_w).tolist()
    out = np.empty((int(n_steps) + 1, STATE_DIM))
    out[0] = xs
    cur: _Vec = tuple(xs.tolist())
    for k in range(1, int(n_steps) + 1):
        cur = _rk4_tuple(cur, t1, t2, t3, h, p)
        out[k] = cur
    return out


__all__ = [
    "INPUT_DIM",
    "STATE_DIM",
    "VehicleParams",
    "coriolis_matrix",
    "damping_matrix",
    "integrate",
    "mass_matrix",
    "nu_dot",
    "rk4_step",
    "rk4_stepper",
    "state_derivative",
]
