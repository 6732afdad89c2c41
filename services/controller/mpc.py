"""Adaptive (successively re-linearised) model predictive controller, eqs (15)-(17).

Formulation
-----------
The paper writes the error dynamics in ``zeta = [eta_err; d/dt eta_err]`` (eq 16) with the
world-frame inertia ``M(eta) = R^-T M R^-1`` of eq (15), linearises them at the current
operating point and minimises eq (17) with an Euler discretisation. We keep the paper's cost
and its operating-point linearisation but predict with the state

    s = [eta_err (3), nu (3)],   eta_err = eta_ship - eta_auv (world-aligned), nu = [u, v, r]

and the *exact* Jacobian of the nonlinear model (eqs 11-13) around ``(s0, tau = 0)``::

    d/dt eta_err = w - R(psi) nu,           psi = psi_ref - eta_err[2]     # eqs (12), (13)
    d/dt nu      = M^-1 (tau - C(nu) nu - D(nu) nu)                       # eq (11)
    s_dot ~= J s + B tau + c,    c = f(s0, 0) - J s0                      # affine term kept

``w`` is the ship's world velocity (and yaw rate), taken constant over the horizon: zero by
default (the paper's ``eta_RX_dot = 0`` of Section III-B) or, when ``rel_vel_world`` (the
Kalman estimate of ``d/dt eta_err``) is given, ``w = rel_vel_world + R(psi) nu`` (feed-forward).
Why not eq (16) literally: as printed, its lower-right block ``+M(eta)^-1 [C + D]`` has the
sign of an unstable system (eq 15 gives ``-M(eta)^-1 [C + D]`` for ``zeta_2 = -eta_dot``), and
it freezes ``C(nu)`` and ``D(nu)`` at the operating point (a quasi-LPV model, not a
linearisation: the ``2 d_quad |u|`` slope of the quadratic damping and the Coriolis
cross-terms are missing). With ``[eta_err, nu]`` the input enters only the ``nu`` rows through
the constant ``M^-1``, the rotation appears only in the kinematic rows, where its dependence
on ``psi`` (through ``e_psi``) is part of the Jacobian, and the model is exact at the operating
point, affine term included (checked against finite differences of ``shared.vehicle`` in the
tests). The remaining model errors are the intended ones: nominal parameters, the
linearisation over the 1 s horizon, and the ship's velocity and heading held over it.

The cost is still eq (17) on ``zeta``: the velocity part of ``zeta`` is the linearised
``d/dt eta_err = J[:3] s + c[:3]``, so ``zeta = C_z s + d_z`` and the stage cost
``zeta^T Q zeta`` becomes a quadratic in ``s`` whose matrix depends on the operating point (it
is re-written every step together with the dynamics). The ``i = 0`` term of eq (17) is a
constant (``zeta_0`` is measured) and is left out.

Discretisation: ``"euler"`` (the paper: ``s+ = s + Ts (J s + B u + c)``) or ``"zoh"`` (exact
for the linearised model with the input held over ``Ts``, as the plant holds it: ``expm`` of
the augmented matrix ``[[J, B, c], [0, 0, 0]]``). ``tests/test_mpc.py`` compares both against
the nonlinear RK4 plant from 200 random operating points: ZOH's one-step (50 ms) prediction
error is about 25 times smaller than Euler's, every time; over the whole 1 s horizon the
linearisation error dominates and the two are on par. Euler stays the default: it is the
paper's, it needs no ``expm`` and its blocks are sparser (605 instead of 1245 non-zeros in the
constraint matrix at Np = 20, so a cheaper refactorisation).

QP
--
Sparse (non-condensed) formulation with decision vector
``z = [s_0 .. s_Np, u_0 .. u_{Nc-1}]`` (``6 (Np + 1) + 3 Nc`` variables), built ONCE with a
fixed CSC sparsity pattern; each step only the data arrays change, through index maps
computed at construction, and OSQP is updated with ``update(q, l, u, Px, Ax)``. Why sparse:
the dynamics enter as ``Np`` copies of the same ``(A_d, B_d, c_d)`` blocks, so a step writes
one ``A_d`` block, one ``B_d`` block and one 6-vector into precomputed positions with a single
vectorised assignment each (no matrix powers, no dense ``Np x Nc`` products, no Python loop
over the horizon), the pattern size grows linearly in ``Np`` and its conditioning does not
degrade with the horizon as a condensed Hessian (powers of ``A_d``) does. The block pattern is
the structural one of the chosen discretisation (Euler: that of ``I + Ts J``, 19 + 3 entries;
ZOH: dense 6x6 and 6x3) and every structurally possible entry is kept as an explicit zero
when its value happens to be zero (e.g. the ``sin psi`` terms at ``psi = 0`` or the Coriolis
terms at rest), so an update never changes the pattern. Inputs are normalised internally
(``u = tau / u_max``) so that the QP variables are all O(1), which is what OSQP's tolerances
and its Ruiz scaling expect.
The pattern, its data arrays and index maps are :class:`services.controller.qp.SparseQP`.

Move blocking: ``u_{Nc-1}`` is held from step ``Nc - 1`` to ``Np - 1`` (its input weight counts
``Np - Nc + 1`` times). Constraints: ``s_0 = s(t)``, the ``Np`` dynamics equalities,
``|u_j| <= u_max``, ``|u_0 - u_prev| <= du_max`` (folded into ``u_0``'s box) and
``|u_j - u_{j-1}| <= du_max``. There are no state constraints, so the QP is always feasible
(``u_prev`` is always inside the box).

Warm start: the previous primal/dual solution, inputs either kept at their horizon index
(``"hold"``, default) or shifted by one step (``"shift"``), with the predicted states
re-simulated through the new model so that the start satisfies all equalities (see
``MPCConfig.warm_start_mode`` for why hold wins: 3.7 mean iterations against 26). After a
failed solve the warm start is reset (zero inputs), and non-finite inputs never reach OSQP.

Failure path: if the inputs are not finite or OSQP's status is not ``solved`` (nor
``solved inaccurate`` when ``accept_inaccurate``), :meth:`AdaptiveMPC.step` returns
``ok=False`` with a safe command: the PD law of eq (14) with the paper's gains on the
(sanitised) inputs, clipped to the thrust box and to ``du_max`` around the previous command.
Every returned command, successful or not, is finally clipped to
``[max(-u_max, tau_prev - du_max), min(u_max, tau_prev + du_max)]``: OSQP satisfies constraints
only to ``eps_abs``, and this clip makes the bounds hold exactly.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from services.controller.pd import PDGains, pd_control
from services.controller.qp import NU, NX, SparseQP
from shared.config import require
from shared.geometry import FloatArray
from shared.vehicle import VehicleParams

if TYPE_CHECKING:
    import osqp

# osqp (with scipy.sparse) and scipy.linalg are imported where the MPC first uses them, not
# here: the harness and a PD controller import this module for its config only, and the two
# cost ~0.4 s of every such process's start-up.

_EYE = np.eye(NX)
_EYE.setflags(write=False)


@dataclass(frozen=True)
class MPCConfig:
    """Configuration of :class:`AdaptiveMPC` (eq 17's horizons, weights and bounds).

    Attributes
    ----------
    horizon_np : int
        Prediction horizon ``N_p`` (steps), >= 1. 20 x 50 ms = 1 s: longer than the vehicle's
        stopping time from its top speed at full reverse thrust (sway, the slowest axis: at
        500 N it tops out at 1.35 m/s, and braking with 500 N plus the drag stops it in under
        0.8 s), so the plan always contains the braking it needs and does not overshoot,
        while keeping the QP small (141 variables) for a sub-millisecond step.
    horizon_nc : int
        Control horizon ``N_c`` (free moves), 1 <= Nc <= Np; the last move is held to ``N_p``.
        5 moves (0.25 s) are as long as the thrust slew from zero to full (see ``du_max``),
        which is all the input shaping the rate bound allows anyway; more moves only add
        variables.
    ts_s : float
        Prediction step = control period (s), > 0. 0.05 s: one 500-sample buffer at 10 kHz.
    q_diag : tuple of 6 float
        ``diag(Q)`` on ``zeta = [e_x m, e_y m, e_psi rad, de_x m/s, de_y m/s, de_psi rad/s]``,
        each >= 0. The position weights make the first moves saturate from far away (fast
        arrival); the rate weights, a quarter of them (``(0.5 s)^2``: the rate error counts
        like the position error it would cause in 0.5 s), are the damping that brakes in time.
        Measured (truth feedback): with ratio 1/4 the approach from the paper's start and the
        one with model error (mass x1.2, damping x0.8) have no overshoot (the distance never
        grows again), t_a = 3.5 s (PD: 4.35 s), and the lag behind a 0.5 m/s ship without
        feed-forward is 0.31 m (0.72 m with ratio 1, t_a 3.6 s); ratio 1/10 gains little
        (0.23 m) for about 10 % more yaw command chatter under 10 cm fix noise. The yaw weights
        are 20 times smaller: the cone does not depend on yaw, the heading only follows the
        ship's.
    p_diag : tuple of 3 float
        ``diag(P)`` on ``tau`` (1/N^2, 1/N^2, 1/(N m)^2), each >= 0, eq (17). Small: a larger
        input weight would bias the steady command towards zero, i.e. a lag behind a moving
        ship (the damping at 0.5 m/s needs about 60 N of steady thrust).
    qf_diag : tuple of 6 float or None
        Terminal weight on ``zeta_{N_p}``; ``None`` uses ``Q`` as eq (17) does.
    u_max : tuple of 3 float
        Thrust bounds ``|tau_i| <= u_max_i`` (N, N, N m), each > 0. (300, 500) N are what the
        PD of eq (14) with ``Kp = diag(60, 100, 50)`` commands at the paper's start (AUV at
        ``[5, -5]``, ship at the origin: ``60 * 5`` and ``100 * 5``), so the MPC has the same
        peak authority as the PD it is compared with; 150 N m is about the PD's largest yaw
        command for a wrapped heading error (``50 * pi = 157``).
    du_max : tuple of 3 float
        Rate bounds ``|tau_k - tau_{k-1}| <= du_max_i`` per control step, each > 0.
        ``u_max / 5``: a thruster slews from zero to full thrust in 0.25 s (5 periods), a
        typical figure for brushless ROV thrusters with their ESC ramp.
    discretisation : {"euler", "zoh"}
        ``"euler"`` as in the paper (default) or exact zero-order hold of the linear model.
    eps_abs, eps_rel : float
        OSQP tolerances, > 0, on the normalised problem (``tau / u_max``): 1e-3 of full thrust
        is well below what the thrusters resolve and keeps iterations low.
    max_iter : int
        OSQP iteration cap, >= 1. 4000 (OSQP's default) is far above the typical count; a
        cap that is an iteration count (not a time) keeps lockstep runs bit-for-bit
        reproducible.
    check_termination : int
        Check OSQP's termination every this many iterations, >= 1. 1 instead of OSQP's 25:
        with the ``"hold"`` warm start the median solve converges in 1 iteration (p99 about
        25), so checking every iteration (about the cost of one) stops as soon as possible;
        at 25 every solve would run at least 25 iterations.
    polish : bool
        OSQP solution polishing; off (costs a second factorisation and buys nothing for a
        receding-horizon first move).
    warm_start : bool
        Warm start OSQP from the previous solution (on); see ``warm_start_mode``.
    warm_start_mode : {"hold", "shift"}
        How the previous solution seeds the next QP. In both, the predicted states are
        re-simulated with the new linear model from the new initial state, so the start
        satisfies every equality exactly. ``"shift"`` (the textbook choice) moves inputs and
        duals one step earlier (last repeated); ``"hold"`` (default) keeps them at the same
        horizon index. Measured on the 100 s Bezier run of ``scripts/bench_mpc.py`` (termination
        checked every iteration): hold needs 3.7 OSQP iterations on average (median 2), shift
        25.8 and OSQP's own cold start 26.5, all with the same tracking RMSE as a solve at
        1e-7 tolerances (0.271 m). Why: with a 1 s horizon whose terminal
        weight is ``Q`` (not a cost-to-go), the optimal plan and its multipliers depend on
        the position in the horizon (steps to go), which a receding horizon keeps, and the
        move blocking (free moves, then one held block) is not shift-invariant; in 50 ms the
        initial state moves little, so the plan at the same index is the closer guess.
    time_limit_s : float
        OSQP run-time limit in seconds, >= 0; 0 disables it (default) so that results do
        not depend on the CPU. Set e.g. 0.02 in realtime mode: a timed-out solve takes the
        failure path.
    accept_inaccurate : bool
        Accept OSQP's ``solved inaccurate`` as a success. OSQP reports it only when it stops
        at the iteration cap or the time limit with residuals within 10x the tolerances, i.e.
        when the solve ran out of budget. Off (default): such a step takes the counted PD
        fallback, which keeps "ok" meaning "converged"; turn it on to prefer the nearly
        converged first move (it is clipped to the bounds either way).
    """

    horizon_np: int = 20
    horizon_nc: int = 5
    ts_s: float = 0.05
    q_diag: tuple[float, float, float, float, float, float] = (
        400.0,
        400.0,
        20.0,
        100.0,
        100.0,
        5.0,
    )
    p_diag: tuple[float, float, float] = (1e-6, 1e-6, 1e-6)
    qf_diag: tuple[float, float, float, float, float, float] | None = None
    u_max: tuple[float, float, float] = (300.0, 500.0, 150.0)
    du_max: tuple[float, float, float] = (60.0, 100.0, 30.0)
    discretisation: Literal["euler", "zoh"] = "euler"
    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    max_iter: int = 4000
    check_termination: int = 1
    polish: bool = False
    warm_start: bool = True
    warm_start_mode: Literal["hold", "shift"] = "hold"
    time_limit_s: float = 0.0
    accept_inaccurate: bool = False

    def __post_init__(self) -> None:
        require(
            isinstance(self.horizon_np, int) and self.horizon_np >= 1,
            "horizon_np",
            f"must be an integer >= 1, got {self.horizon_np!r}",
        )
        require(
            isinstance(self.horizon_nc, int) and 1 <= self.horizon_nc <= self.horizon_np,
            "horizon_nc",
            f"must be an integer in [1, horizon_np={self.horizon_np}], got {self.horizon_nc!r}",
        )
        require(
            math.isfinite(self.ts_s) and self.ts_s > 0.0, "ts_s", f"must be > 0, got {self.ts_s}"
        )
        _require_vec(self.q_diag, 6, "q_diag", positive=False)
        _require_vec(self.p_diag, 3, "p_diag", positive=False)
        if self.qf_diag is not None:
            _require_vec(self.qf_diag, 6, "qf_diag", positive=False)
        _require_vec(self.u_max, 3, "u_max", positive=True)
        _require_vec(self.du_max, 3, "du_max", positive=True)
        require(
            self.warm_start_mode in ("hold", "shift"),
            "warm_start_mode",
            f"must be 'hold' or 'shift', got {self.warm_start_mode!r}",
        )
        require(
            self.discretisation in ("euler", "zoh"),
            "discretisation",
            f"must be 'euler' or 'zoh', got {self.discretisation!r}",
        )
        for name in ("eps_abs", "eps_rel"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0.0, name, f"must be > 0, got {value!r}")
        for name in ("max_iter", "check_termination"):
            value = getattr(self, name)
            require(
                isinstance(value, int) and not isinstance(value, bool) and value >= 1,
                name,
                f"must be an integer >= 1, got {value!r}",
            )
        require(
            math.isfinite(self.time_limit_s) and self.time_limit_s >= 0.0,
            "time_limit_s",
            f"must be >= 0 (0 disables), got {self.time_limit_s!r}",
        )


def _require_vec(values: tuple[float, ...], n: int, name: str, positive: bool) -> None:
    require(len(values) == n, name, f"must have {n} items, got {len(values)}")
    if positive:
        ok = all(math.isfinite(v) and v > 0.0 for v in values)
        require(ok, name, f"each item must be finite and > 0, got {values!r}")
    else:
        ok = all(math.isfinite(v) and v >= 0.0 for v in values)
        require(ok, name, f"each item must be finite and >= 0, got {values!r}")


@dataclass(frozen=True)
class MPCResult:
    """Outcome of one :meth:`AdaptiveMPC.step`.

    Attributes
    ----------
    tau : numpy.ndarray, shape (3,)
        Command to apply now ``[surge N, sway N, yaw N m]``, always within the thrust and
        rate bounds.
    ok : bool
        True if it is the MPC's first move, False if it is the safe fallback.
    status : str
        OSQP's status string, or ``"non-finite input"`` when OSQP was not called.
    iterations : int
        OSQP iterations (0 if not called).
    solve_time_s : float
        OSQP's own solve time (s; 0 if not called).
    step_time_s : float
        Wall time of the whole step: linearise, update, solve, fallback (s).
    """

    tau: FloatArray
    ok: bool
    status: str
    iterations: int
    solve_time_s: float
    step_time_s: float


@dataclass(frozen=True)
class SolverInfo:
    """The last OSQP ``info`` that matters for monitoring (times in seconds)."""

    status: str
    status_val: int
    iterations: int
    solve_time_s: float
    run_time_s: float
    update_time_s: float
    obj_val: float
    prim_res: float
    dual_res: float


@dataclass(frozen=True)
class LinearModel:
    """Discrete affine model ``s+ = A_d s + B_d tau + c_d`` in ``s = [eta_err, nu]``.

    Attributes
    ----------
    a_d : numpy.ndarray, shape (6, 6)
    b_d : numpy.ndarray, shape (6, 3)
        Per newton / newton-metre (physical ``tau``, not normalised).
    c_d : numpy.ndarray, shape (6,)
    """

    a_d: FloatArray
    b_d: FloatArray
    c_d: FloatArray


def _continuous(
    params: VehicleParams,
    eta_err: FloatArray,
    nu: FloatArray,
    psi_rad: float,
    rel_vel_world: FloatArray | None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Jacobian ``J`` (6, 6; 1/s), input matrix ``B`` (6, 3; per N, N m) and affine term
    ``c`` (6,) of the error model: ``s_dot ~= J s + B tau + c`` around ``(s0, tau = 0)`` with
    ``s0 = [eta_err, nu]``, exact at the operating point (see the module docstring).

    Parameters
    ----------
    params : VehicleParams
        Nominal vehicle parameters.
    eta_err, nu, psi_rad, rel_vel_world
        As :meth:`AdaptiveMPC.linearise` (arrays of shape (3,), already checked).
    """
    p = params
    u, v, r = float(nu[0]), float(nu[1]), float(nu[2])
    cps = math.cos(psi_rad)
    sps = math.sin(psi_rad)
    if rel_vel_world is None:
        wx = wy = wr = 0.0
    else:
        # w = d/dt eta_ship = d/dt eta_err + R(psi) nu (eq 12)
        wx = float(rel_vel_world[0]) + cps * u - sps * v
        wy = float(rel_vel_world[1]) + sps * u + cps * v
        wr = float(rel_vel_world[2]) + r
    m11, m22, m33 = p.m11_kg, p.m22_kg, p.m33_kgm2
    jac = np.zeros((NX, NX))
    # kinematics, eqs (12)-(13): d/dt e_xy = w_xy - R(psi) [u, v], psi = psi_ref - e_psi
    jac[0, 2] = -sps * u - cps * v
    jac[0, 3] = -cps
    jac[0, 4] = sps
    jac[1, 2] = cps * u - sps * v
    jac[1, 3] = -sps
    jac[1, 4] = -cps
    jac[2, 5] = -1.0
    # dynamics, eq (11): C(nu) nu = [-m22 v r, m11 u r, (m22 - m11) u v],
    # D(nu) nu = [(d11 + d11q |u|) u, ...]; d(|u| u)/du = 2 |u|.
    jac[3, 3] = -(p.d11_lin + 2.0 * p.d11_quad * abs(u)) / m11
    jac[3, 4] = m22 * r / m11
    jac[3, 5] = m22 * v / m11
    jac[4, 3] = -m11 * r / m22
    jac[4, 4] = -(p.d22_lin + 2.0 * p.d22_quad * abs(v)) / m22
    jac[4, 5] = -m11 * u / m22
    jac[5, 3] = -(m22 - m11) * v / m33
    jac[5, 4] = -(m22 - m11) * u / m33
    jac[5, 5] = -(p.d33_lin + 2.0 * p.d33_quad * abs(r)) / m33
    bmat = np.zeros((NX, NU))
    bmat[3, 0] = 1.0 / m11
    bmat[4, 1] = 1.0 / m22
    bmat[5, 2] = 1.0 / m33
    f0 = np.array(
        [
            wx - (cps * u - sps * v),
            wy - (sps * u + cps * v),
            wr - r,
            (m22 * v * r - (p.d11_lin + p.d11_quad * abs(u)) * u) / m11,
            (-m11 * u * r - (p.d22_lin + p.d22_quad * abs(v)) * v) / m22,
            (-(m22 - m11) * u * v - (p.d33_lin + p.d33_quad * abs(r)) * r) / m33,
        ]
    )
    s0 = np.concatenate([eta_err, nu])
    c = f0 - jac @ s0
    return jac, bmat, c


def _discretise(
    jac: FloatArray, bmat: FloatArray, c: FloatArray, ts_s: float, discretisation: str
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Discrete ``(A_d, B_d, c_d)`` of the continuous model over ``ts_s`` (s), Euler or ZOH.

    Shapes (6, 6), (6, 3), (6,), as ``jac``, ``bmat``, ``c``.
    """
    if discretisation == "euler":
        # eq (17)'s constraint: zeta+ = zeta + (A zeta + B u) Ts
        return _EYE + ts_s * jac, ts_s * bmat, ts_s * c
    aug = np.zeros((NX + NU + 1, NX + NU + 1))
    aug[:NX, :NX] = jac
    aug[:NX, NX : NX + NU] = bmat
    aug[:NX, -1] = c
    import scipy.linalg

    e = scipy.linalg.expm(aug * ts_s)
    return e[:NX, :NX], e[:NX, NX : NX + NU], e[:NX, -1]


def _solver_info(info: Any) -> SolverInfo:
    """The monitoring part of an OSQP ``info``."""
    return SolverInfo(
        status=str(info.status),
        status_val=int(info.status_val),
        iterations=int(info.iter),
        solve_time_s=float(info.solve_time),
        run_time_s=float(info.run_time),
        update_time_s=float(info.update_time),
        obj_val=float(info.obj_val),
        prim_res=float(info.prim_res),
        dual_res=float(info.dual_res),
    )


def _safe_command(
    eta_err: FloatArray,
    nu: FloatArray,
    psi_rad: float,
    rel_vel_world: FloatArray | None,
    gains: PDGains,
) -> FloatArray:
    """The PD command of eq (14) on sanitised inputs (non-finite entries read as zero): the
    safe command after a failed step, before the rate clip. Arguments as
    :meth:`AdaptiveMPC.step` (arrays of shape (3,)); returns ``tau``, shape (3,), N, N, N m."""
    e = np.where(np.isfinite(eta_err), eta_err, 0.0)
    n = np.where(np.isfinite(nu), nu, 0.0)
    if math.isfinite(psi_rad):
        c, s = math.cos(psi_rad), math.sin(psi_rad)
        # body frame: e_b = R_2d(psi)^T e_world
        e_b = np.array([c * e[0] + s * e[1], -s * e[0] + c * e[1], e[2]])
    else:
        # without a heading the world error cannot be rotated: damp only
        e_b = np.array([0.0, 0.0, e[2]])
        c, s = 1.0, 0.0
    nu_err = -n
    if rel_vel_world is not None and bool(np.all(np.isfinite(rel_vel_world))):
        # rel_vel_world = v_ship - R(psi) nu, so R^T rel_vel_world = nu_ship_b - nu
        rv = rel_vel_world
        nu_err = np.array([c * rv[0] + s * rv[1], -s * rv[0] + c * rv[1], rv[2]])
    tau = pd_control(e_b, nu_err, gains)
    return np.where(np.isfinite(tau), tau, 0.0)


class AdaptiveMPC:
    """Adaptive MPC of eqs (15)-(17) over a fixed-pattern OSQP problem.

    Parameters
    ----------
    cfg : MPCConfig
    params : VehicleParams
        NOMINAL vehicle parameters used for the internal model (the plant may differ).

    Attributes
    ----------
    setup_count : int
        Number of OSQP ``setup`` calls; stays 1 (only values are updated afterwards).
    failure_count : int
        Steps that returned the fallback command.
    step_count : int
        Steps taken since construction.
    last_info : SolverInfo or None
        OSQP information of the last solve.
    """

    def __init__(self, cfg: MPCConfig, params: VehicleParams) -> None:
        self.cfg = cfg
        self.params = params
        self.setup_count = 0
        self.failure_count = 0
        self.step_count = 0
        self.last_info: SolverInfo | None = None
        self._pd_gains = PDGains()

        self._umax = np.asarray(cfg.u_max, dtype=np.float64)
        self._dumax = np.asarray(cfg.du_max, dtype=np.float64)
        self._du_n = self._dumax / self._umax
        p_n = np.asarray(cfg.p_diag, dtype=np.float64) * self._umax**2
        self._qp = SparseQP(cfg.horizon_np, cfg.horizon_nc, cfg.discretisation, p_n, self._du_n)
        self._tau_prev = np.zeros(NU)
        self._x_prev: FloatArray | None = None
        self._y_prev: FloatArray | None = None

        # What _fill writes each step: 2 Q and 2 Q_f of eq (17) (OSQP minimises
        # 1/2 z^T P z + q^T z), zeta = C_z s + d_z, the measured state.
        qf = cfg.q_diag if cfg.qf_diag is None else cfg.qf_diag
        self._q2 = 2.0 * np.diag(np.asarray(cfg.q_diag, dtype=np.float64))
        self._qf2 = 2.0 * np.diag(np.asarray(qf, dtype=np.float64))
        self._cz = np.zeros((NX, NX))
        self._cz[:3, :3] = np.eye(3)
        self._dz = np.zeros(NX)
        self._s0 = np.zeros(NX)

        # Fill values at a representative operating point (rest, psi = 0) before setup: OSQP
        # computes its scaling from the setup data and re-uses it for every update.
        self._fill(np.zeros(3), np.zeros(3), 0.0, None)
        self._solver = self._setup_solver()
        self.setup_count += 1

    def _setup_solver(self) -> osqp.OSQP:
        """OSQP set up once on the QP's pattern and current values."""
        cfg = self.cfg
        p_mat, a_mat = self._qp.matrices()
        settings: dict[str, object] = {
            "verbose": False,
            "eps_abs": cfg.eps_abs,
            "eps_rel": cfg.eps_rel,
            "max_iter": cfg.max_iter,
            "check_termination": cfg.check_termination,
            "polishing": cfg.polish,
            "warm_starting": cfg.warm_start,
        }
        if cfg.time_limit_s > 0.0:
            settings["time_limit"] = cfg.time_limit_s
        qp = self._qp
        import osqp

        self._ok_statuses = (osqp.SolverStatus.OSQP_SOLVED.value,)
        self._inaccurate_status = osqp.SolverStatus.OSQP_SOLVED_INACCURATE.value
        solver = osqp.OSQP()
        solver.setup(p_mat, qp.q_vec, a_mat, qp.lower, qp.upper, **settings)
        return solver

    # ------------------------------------------------------------------ model
    def linearise(
        self,
        eta_err: npt.ArrayLike,
        nu: npt.ArrayLike,
        psi_rad: float,
        rel_vel_world: npt.ArrayLike | None = None,
    ) -> LinearModel:
        """Discrete affine prediction model at the operating point (what :meth:`step` uses).

        Parameters
        ----------
        eta_err : array_like, shape (3,)
            World-aligned error ``[R_2d(psi) e_b, wrap(psi_ref - psi)]`` (m, m, rad).
        nu : array_like, shape (3,)
            Body velocity ``[u, v, r]``.
        psi_rad : float
            AUV heading.
        rel_vel_world : array_like, shape (3,), optional
            Estimate of ``d/dt eta_err``; ``None`` assumes a stationary ship.

        Returns
        -------
        LinearModel
            ``s+ = a_d s + b_d tau + c_d`` with ``s = [eta_err, nu]`` and physical ``tau``.
        """
        e = _vec3(eta_err, "eta_err")
        n = _vec3(nu, "nu")
        w = None if rel_vel_world is None else _vec3(rel_vel_world, "rel_vel_world")
        jac, bmat, c = _continuous(self.params, e, n, float(psi_rad), w)
        a_d, b_d, c_d = _discretise(jac, bmat, c, self.cfg.ts_s, self.cfg.discretisation)
        return LinearModel(a_d=a_d, b_d=b_d, c_d=c_d)

    def _fill(
        self,
        eta_err: FloatArray,
        nu: FloatArray,
        psi_rad: float,
        rel_vel_world: FloatArray | None,
    ) -> None:
        """Write the operating point's values into the QP's fixed-pattern data arrays."""
        jac, bmat, c = _continuous(self.params, eta_err, nu, psi_rad, rel_vel_world)
        a_d, b_d, c_d = _discretise(jac, bmat, c, self.cfg.ts_s, self.cfg.discretisation)
        b_n = b_d * self._umax  # normalised input u = tau / u_max
        self._model = (a_d, b_n, c_d)
        qp = self._qp
        qp.write_model(a_d, b_n, c_d)
        # zeta = C_z s + d_z: position error, and its linearised rate J[:3] s + c[:3].
        cz = self._cz
        cz[3:, :] = jac[:3, :]
        dz = self._dz
        dz[3:] = c[:3]
        czq = cz.T @ self._q2  # 2 C_z^T Q: OSQP minimises 1/2 z^T P z + q^T z
        czqf = cz.T @ self._qf2
        qp.write_cost(czq @ cz, czqf @ cz, czq @ dz, czqf @ dz)
        s0 = self._s0
        s0[:3] = eta_err
        s0[3:] = nu
        qp.write_initial_state(s0)
        qp.write_first_move_box(self._tau_prev / self._umax, self._du_n)

    # ------------------------------------------------------------------ control
    def reset(self) -> None:
        """Forget the previous command (back to zero thrust) and the warm start."""
        self._tau_prev = np.zeros(NU)
        self._x_prev = None
        self._y_prev = None

    def set_limits(self, max_iter: int | None = None, time_limit_s: float | None = None) -> None:
        """Change OSQP's iteration cap and/or run-time limit without a new setup.

        For a realtime adapter that adapts the budget to the deadline (or a test that forces
        failures and then recovers). ``cfg`` keeps its construction values.

        Parameters
        ----------
        max_iter : int, optional
            New iteration cap, >= 1.
        time_limit_s : float, optional
            New run-time limit in seconds, >= 0; 0 disables it.
        """
        settings: dict[str, object] = {}
        if max_iter is not None:
            require(
                isinstance(max_iter, int) and max_iter >= 1,
                "max_iter",
                f"must be an integer >= 1, got {max_iter!r}",
            )
            settings["max_iter"] = int(max_iter)
        if time_limit_s is not None:
            require(
                math.isfinite(time_limit_s) and time_limit_s >= 0.0,
                "time_limit_s",
                f"must be >= 0, got {time_limit_s!r}",
            )
            settings["time_limit"] = float(time_limit_s) if time_limit_s > 0.0 else 1e10
        if settings:
            self._solver.update_settings(**settings)

    def last_plan(self) -> tuple[FloatArray, FloatArray] | None:
        """The last successful solve's plan, or None (after a failure or :meth:`reset`).

        Returns
        -------
        states : numpy.ndarray, shape (Np + 1, 6)
            Predicted ``[eta_err, nu]`` from the measured state (row 0) on.
        taus : numpy.ndarray, shape (Np, 3)
            The planned commands with the move blocking expanded (N, N, N m). Row 0 is the
            unclipped first move.
        """
        if self._x_prev is None:
            return None
        states, u_n = self._qp.plan(self._x_prev)
        return states, u_n * self._umax

    @property
    def tau_prev(self) -> FloatArray:
        """The last returned command (a copy), zeros after construction or :meth:`reset`."""
        return self._tau_prev.copy()

    def _bounds_now(self) -> tuple[FloatArray, FloatArray]:
        lo = np.maximum(-self._umax, self._tau_prev - self._dumax)
        hi = np.minimum(self._umax, self._tau_prev + self._dumax)
        return lo, hi

    def _finish(
        self,
        tau: FloatArray,
        ok: bool,
        status: str,
        iterations: int,
        solve_time_s: float,
        t_start: float,
    ) -> MPCResult:
        lo, hi = self._bounds_now()
        tau = np.clip(tau, lo, hi)
        self._tau_prev = tau.copy()
        self.step_count += 1
        if not ok:
            self.failure_count += 1
        return MPCResult(
            tau=tau,
            ok=ok,
            status=status,
            iterations=iterations,
            solve_time_s=solve_time_s,
            step_time_s=time.perf_counter() - t_start,
        )

    def _solve(self) -> Any:
        """Update OSQP with the values :meth:`_fill` wrote, warm-start it and solve; the
        result is OSQP's (``x``, ``y``, ``info``), ``last_info`` records its info."""
        qp = self._qp
        solver = self._solver
        solver.update(q=qp.q_vec, l=qp.lower, u=qp.upper, Px=qp.px, Ax=qp.ax)
        if self.cfg.warm_start:
            shift = self.cfg.warm_start_mode == "shift"
            x_ws, y_ws = qp.warm_start(self._x_prev, self._y_prev, shift)
            # States re-simulated with the new model: the start satisfies every equality.
            a_d, b_n, c_d = self._model
            qp.rollout(x_ws, a_d, b_n, c_d, self._s0)
            solver.warm_start(x=x_ws, y=y_ws)
        res = solver.solve(raise_error=False)
        self.last_info = _solver_info(res.info)
        return res

    def step(
        self,
        eta_err: npt.ArrayLike,
        nu: npt.ArrayLike,
        psi_rad: float,
        rel_vel_world: npt.ArrayLike | None = None,
    ) -> MPCResult:
        """One control step: re-linearise, update the QP values, solve, return the first move.

        Parameters
        ----------
        eta_err : array_like, shape (3,)
            World-aligned error ``[R_2d(psi) e_b, wrap(psi_ref - psi)]`` (m, m, rad): the
            ship's position relative to the AUV and the heading error. Not modified.
        nu : array_like, shape (3,)
            AUV body velocity ``[u m/s, v m/s, r rad/s]``. Not modified.
        psi_rad : float
            AUV heading (compass), rad.
        rel_vel_world : array_like, shape (3,), optional
            Estimate of ``d/dt eta_err`` in the world-aligned frame (m/s, m/s, rad/s), used
            as the ship-velocity feed-forward; ``None`` assumes a stationary ship over the
            horizon (Section III-B). Not modified.

        Returns
        -------
        MPCResult
            Never raises for bad values: non-finite inputs or a failed solve give
            ``ok=False`` and the clipped PD command.
        """
        t_start = time.perf_counter()
        e = _vec3(eta_err, "eta_err")
        n = _vec3(nu, "nu")
        psi = float(psi_rad)
        w = None if rel_vel_world is None else _vec3(rel_vel_world, "rel_vel_world")
        finite = (
            bool(np.all(np.isfinite(e)))
            and bool(np.all(np.isfinite(n)))
            and math.isfinite(psi)
            and (w is None or bool(np.all(np.isfinite(w))))
        )
        if not finite:
            tau = _safe_command(e, n, psi, w, self._pd_gains)
            return self._finish(tau, False, "non-finite input", 0, 0.0, t_start)

        self._fill(e, n, psi, w)
        res = self._solve()
        info = res.info
        accepted = info.status_val in self._ok_statuses or (
            self.cfg.accept_inaccurate and info.status_val == self._inaccurate_status
        )
        x = res.x
        if accepted and x is not None and bool(np.all(np.isfinite(x))):
            self._x_prev = np.array(x, dtype=np.float64)
            self._y_prev = np.array(res.y, dtype=np.float64)
            tau = self._qp.first_input(self._x_prev) * self._umax
            return self._finish(
                tau, True, str(info.status), int(info.iter), float(info.solve_time), t_start
            )
        # A failed iterate is no basis for the next warm start: restart from zero.
        self._x_prev = None
        self._y_prev = None
        tau = _safe_command(e, n, psi, w, self._pd_gains)
        return self._finish(
            tau, False, str(info.status), int(info.iter), float(info.solve_time), t_start
        )


def _vec3(a: npt.ArrayLike, name: str) -> FloatArray:
    arr = np.array(a, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,), got {arr.shape}")
    return arr


__all__ = ["AdaptiveMPC", "LinearModel", "MPCConfig", "MPCResult", "SolverInfo"]
