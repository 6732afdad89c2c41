"""The adaptive MPC's QP, built once with a fixed sparsity pattern (eq 17; ``mpc.py``, "QP").

Decision vector ``z = [s_0 .. s_Np, u_0 .. u_{Nc-1}]`` (``NX (Np + 1) + NU Nc`` variables,
``u = tau / u_max`` normalised), constraint rows in this order: ``s_0 = s(t)``, the ``Np``
dynamics equalities ``s_{k+1} - A_d s_k - B_n u_j = c_d`` (``j = min(k, Nc - 1)``: move
blocking), the input boxes ``|u_j| <= 1`` (``u_0``'s also holding the rate bound against the
previous command) and the rates ``|u_j - u_{j-1}| <= du_n``. :class:`SparseQP` owns the
pattern, the data arrays OSQP is updated with and the index maps into them; the controller
(:class:`~services.controller.mpc.AdaptiveMPC`) computes the values of each step and writes
them through :meth:`SparseQP.write_model`, :meth:`SparseQP.write_cost`,
:meth:`SparseQP.write_initial_state` and :meth:`SparseQP.write_first_move_box`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from shared.geometry import FloatArray

if TYPE_CHECKING:
    import scipy.sparse as sp

NX = 6
"""State size: ``s = [eta_err (3), nu (3)]``."""
NU = 3
"""Input size: ``tau = [surge N, sway N, yaw N m]``."""

IntArray = npt.NDArray[np.int64]


def _block_patterns(discretisation: str) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """Structural non-zeros of the ``A_d`` (6x6) and ``B_d`` (6x3) blocks.

    Euler keeps the structure of ``I + Ts J``: the kinematic rows depend on ``e_psi`` (the
    ``dR/dpsi nu`` term) and on ``u, v`` (or ``r``), the dynamic rows on ``nu`` only, and the
    input enters the ``nu`` rows through the diagonal ``M^-1``. Entries such as ``sin psi``
    or ``m22 v / m11`` are in the pattern even where their value is 0. ZOH's ``expm`` fills the
    blocks, so they are dense.
    """
    if discretisation == "zoh":
        return np.ones((NX, NX), dtype=bool), np.ones((NX, NU), dtype=bool)
    a_mask = np.eye(NX, dtype=bool)
    a_mask[0:2, 2:5] = True
    a_mask[2, 5] = True
    a_mask[3:6, 3:6] = True
    b_mask = np.zeros((NX, NU), dtype=bool)
    b_mask[3, 0] = b_mask[4, 1] = b_mask[5, 2] = True
    return a_mask, b_mask


def _csc_with_map(
    rows: IntArray, cols: IntArray, shape: tuple[int, int]
) -> tuple[sp.csc_matrix, IntArray]:
    """CSC pattern of the given (unique) entries and, per entry, its index in ``data``."""
    n = rows.size
    marker = np.arange(1, n + 1, dtype=np.float64)
    import scipy.sparse as sp  # with the solver, not at import (services/controller/mpc.py)

    mat = sp.coo_matrix((marker, (rows, cols)), shape=shape).tocsc()
    mat.sort_indices()
    if mat.nnz != n:
        raise RuntimeError("duplicate entries in the QP pattern")
    pos = np.empty(n, dtype=np.int64)
    pos[mat.data.astype(np.int64) - 1] = np.arange(n, dtype=np.int64)
    return mat, pos


@dataclass(frozen=True)
class QPLayout:
    """Where the variables and the constraint rows of the QP sit (see the module docstring).

    Attributes
    ----------
    n_p, n_c : int
        Prediction and control horizons (steps), ``1 <= n_c <= n_p``.
    """

    n_p: int
    n_c: int

    @property
    def nxs(self) -> int:
        """Number of state variables (they come first in ``z``)."""
        return NX * (self.n_p + 1)

    @property
    def n_var(self) -> int:
        return self.nxs + NU * self.n_c

    @property
    def row_box(self) -> int:
        """First row of the input boxes (after ``s_0`` and the dynamics)."""
        return self.nxs

    @property
    def row_rate(self) -> int:
        """First row of the input rates."""
        return self.row_box + NU * self.n_c

    @property
    def n_con(self) -> int:
        return self.row_rate + NU * (self.n_c - 1)

    def xcol(self, k: int) -> int:
        """Column of ``s_k``'s first entry."""
        return NX * k

    def ucol(self, j: int) -> int:
        """Column of ``u_j``'s first entry."""
        return self.nxs + NU * j


class _Entries:
    """``(row, col, value)`` entries of a sparse pattern, numbered in the order added."""

    def __init__(self) -> None:
        self.rows: list[IntArray] = []
        self.cols: list[IntArray] = []
        self.vals: list[FloatArray] = []
        self.count = 0

    def add(self, r: IntArray, c: IntArray, v: float) -> int:
        """Append the entries ``(r[i], c[i], v)``; returns the number of the first."""
        self.rows.append(r.ravel().astype(np.int64))
        self.cols.append(c.ravel().astype(np.int64))
        self.vals.append(np.full(r.size, v))
        start = self.count
        self.count += r.size
        return start


def _constraint_matrix(
    layout: QPLayout, a_mask: npt.NDArray[np.bool_], b_mask: npt.NDArray[np.bool_]
) -> tuple[sp.csc_matrix, FloatArray, IntArray, IntArray]:
    """The constraint matrix A: its pattern, its data (the constant entries set, the model
    blocks' zero) and, per stage, the data positions of its ``-A_d`` and ``-B_d`` entries
    (shapes (Np, nnz of the A_d block), (Np, nnz of the B_d block); blocks of the masks'
    structural pattern, entries in row-major order)."""
    xcol, ucol = layout.xcol, layout.ucol
    entries = _Entries()
    add = entries.add
    eye6 = np.arange(NX, dtype=np.int64)
    eye3 = np.arange(NU, dtype=np.int64)
    bi, bj = np.nonzero(a_mask)  # row-major, the order of a_d[a_mask]
    ci, cj = np.nonzero(b_mask)
    a_blk_entries: list[IntArray] = []
    b_blk_entries: list[IntArray] = []
    # s_0 = s(t)
    add(eye6, eye6, 1.0)
    for k in range(layout.n_p):
        row0 = NX * (k + 1)
        add(row0 + eye6, xcol(k + 1) + eye6, 1.0)
        start = add(row0 + bi, xcol(k) + bj, 0.0)  # -A_d
        a_blk_entries.append(np.arange(start, start + bi.size))
        j = min(k, layout.n_c - 1)
        start = add(row0 + ci, ucol(j) + cj, 0.0)  # -B_d
        b_blk_entries.append(np.arange(start, start + ci.size))
    for j in range(layout.n_c):
        add(layout.row_box + NU * j + eye3, ucol(j) + eye3, 1.0)
    for j in range(1, layout.n_c):
        r = layout.row_rate + NU * (j - 1) + eye3
        add(r, ucol(j) + eye3, 1.0)
        add(r, ucol(j - 1) + eye3, -1.0)
    a_mat, a_pos = _csc_with_map(
        np.concatenate(entries.rows),
        np.concatenate(entries.cols),
        (layout.n_con, layout.n_var),
    )
    ax = np.zeros(a_mat.nnz)
    ax[a_pos] = np.concatenate(entries.vals)
    return a_mat, ax, a_pos[np.stack(a_blk_entries)], a_pos[np.stack(b_blk_entries)]


def _cost_matrix(
    layout: QPLayout, p_n: FloatArray
) -> tuple[sp.csc_matrix, FloatArray, IntArray, IntArray]:
    """The cost matrix P (upper triangle): its pattern, its data (the input weights set, the
    state blocks' zero) and the data positions of the state blocks' upper triangles, of the
    stages 1 .. Np-1 (shape (Np - 1, 21)) and of stage Np (shape (21,))."""
    n_p, n_c = layout.n_p, layout.n_c
    eye3 = np.arange(NU, dtype=np.int64)
    iu, ju = np.triu_indices(NX)
    p_rows: list[IntArray] = []
    p_cols: list[IntArray] = []
    for k in range(1, n_p + 1):
        p_rows.append(layout.xcol(k) + iu)
        p_cols.append(layout.xcol(k) + ju)
    n_stage = iu.size
    for j in range(n_c):
        p_rows.append(layout.ucol(j) + eye3)
        p_cols.append(layout.ucol(j) + eye3)
    p_mat, p_pos = _csc_with_map(
        np.concatenate(p_rows), np.concatenate(p_cols), (layout.n_var, layout.n_var)
    )
    px = np.zeros(p_mat.nnz)
    stage_pos = p_pos[: n_stage * n_p].reshape(n_p, n_stage)
    u_pos = p_pos[n_stage * n_p :].reshape(n_c, NU)
    mult = np.ones(n_c)
    mult[-1] = n_p - n_c + 1  # blocked moves: u_{Nc-1} is applied Np - Nc + 1 times
    # OSQP minimises 1/2 z^T P z + q^T z, hence the 2.
    px[u_pos] = 2.0 * mult[:, None] * p_n[None, :]
    return p_mat, px, stage_pos[: n_p - 1], stage_pos[n_p - 1]


def _bounds(layout: QPLayout, du_n: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Lower and upper bounds, shape (n_con,) each: the constant input boxes and rate bounds
    set, the rows written each step zero."""
    row_box, row_rate, n_c = layout.row_box, layout.row_rate, layout.n_c
    lower = np.zeros(layout.n_con)
    upper = np.zeros(layout.n_con)
    lower[row_box : row_box + NU * n_c] = -1.0
    upper[row_box : row_box + NU * n_c] = 1.0
    lower[row_rate:] = -np.tile(du_n, n_c - 1)
    upper[row_rate:] = np.tile(du_n, n_c - 1)
    return lower, upper


def _shift_maps(layout: QPLayout) -> tuple[IntArray, IntArray]:
    """Index maps of the shifted warm start (stage k <- k + 1, the last repeated), of the
    primal (shape (n_var,)) and of the dual (shape (n_con,)) vector."""
    n_p, n_c = layout.n_p, layout.n_c
    eye6 = np.arange(NX, dtype=np.int64)
    eye3 = np.arange(NU, dtype=np.int64)
    stage_src = np.minimum(np.arange(n_p + 1) + 1, n_p)
    x_shift = (NX * stage_src[:, None] + eye6[None, :]).ravel()
    u_src = np.minimum(np.arange(n_c) + 1, n_c - 1)
    u_shift = (layout.nxs + NU * u_src[:, None] + eye3[None, :]).ravel()
    box_shift = (layout.row_box + NU * u_src[:, None] + eye3[None, :]).ravel()
    if n_c > 1:
        r_src = np.minimum(np.arange(n_c - 1) + 1, n_c - 2)
        rate_shift = (layout.row_rate + NU * r_src[:, None] + eye3[None, :]).ravel()
    else:
        rate_shift = np.zeros(0, dtype=np.int64)
    return np.concatenate([x_shift, u_shift]), np.concatenate([x_shift, box_shift, rate_shift])


class SparseQP:
    """Data arrays and index maps of the MPC's QP, on its fixed pattern (module docstring).

    Parameters
    ----------
    n_p, n_c : int
        Prediction and control horizons (steps), ``1 <= n_c <= n_p``.
    discretisation : str
        ``"euler"`` or ``"zoh"``: the structural pattern of the model blocks.
    p_n : numpy.ndarray, shape (3,)
        ``diag(P)`` of eq (17) on the normalised input ``u = tau / u_max``.
    du_n : numpy.ndarray, shape (3,)
        Bound on the normalised input's change per step.

    Attributes
    ----------
    layout : QPLayout
    ax, px : numpy.ndarray
        Current data of A and of P's upper triangle, in their fixed CSC order (what OSQP's
        ``update(Ax=..., Px=...)`` takes).
    q_vec, lower, upper : numpy.ndarray, shape (n_var,), (n_con,), (n_con,)
        Current linear cost and constraint bounds.
    """

    def __init__(
        self, n_p: int, n_c: int, discretisation: str, p_n: FloatArray, du_n: FloatArray
    ) -> None:
        self.layout = layout = QPLayout(n_p, n_c)
        self._u_of_stage = [min(k, n_c - 1) for k in range(n_p)]  # move blocking
        a_mask, b_mask = _block_patterns(discretisation)
        self._a_flat = np.flatnonzero(a_mask)
        self._b_flat = np.flatnonzero(b_mask)
        self._a_mat, self.ax, self._ax_a_idx, self._ax_b_idx = _constraint_matrix(
            layout, a_mask, b_mask
        )
        self._p_mat, self.px, self._px_stage_idx, self._px_term_idx = _cost_matrix(layout, p_n)
        self._triu = np.triu_indices(NX)
        self.q_vec = np.zeros(layout.n_var)
        self.lower, self.upper = _bounds(layout, du_n)
        self._x_shift, self._y_shift = _shift_maps(layout)
        # Views into the data vectors, written each step.
        nxs, row_box = layout.nxs, layout.row_box
        self._q_stage = self.q_vec[NX : NX * n_p].reshape(n_p - 1, NX)
        self._q_term = self.q_vec[NX * n_p : nxs]
        self._l_s0 = self.lower[:NX]
        self._u_s0 = self.upper[:NX]
        self._l_dyn = self.lower[NX:nxs].reshape(n_p, NX)
        self._u_dyn = self.upper[NX:nxs].reshape(n_p, NX)
        self._l_u0 = self.lower[row_box : row_box + NU]
        self._u_u0 = self.upper[row_box : row_box + NU]

    # ------------------------------------------------------------------ values of a step
    def write_model(self, a_d: FloatArray, b_n: FloatArray, c_d: FloatArray) -> None:
        """The model ``s+ = A_d s + B_n u + c_d`` into every stage's dynamics rows.

        Parameters
        ----------
        a_d : numpy.ndarray, shape (6, 6)
        b_n : numpy.ndarray, shape (6, 3)
            Per normalised input ``u = tau / u_max``.
        c_d : numpy.ndarray, shape (6,)
        """
        # Broadcast one block into all Np stages' positions at once.
        self.ax[self._ax_a_idx] = -a_d.ravel()[self._a_flat]
        self.ax[self._ax_b_idx] = -b_n.ravel()[self._b_flat]
        self._l_dyn[:] = c_d
        self._u_dyn[:] = c_d

    def write_cost(
        self, p_stage: FloatArray, p_term: FloatArray, q_stage: FloatArray, q_term: FloatArray
    ) -> None:
        """Each stage's state cost ``1/2 s^T P s + q^T s``: stages 1 .. Np-1, then stage Np.

        Parameters
        ----------
        p_stage, p_term : numpy.ndarray, shape (6, 6)
            Symmetric; only their upper triangles are used.
        q_stage, q_term : numpy.ndarray, shape (6,)
        """
        iu, ju = self._triu
        self.px[self._px_stage_idx] = p_stage[iu, ju]
        self.px[self._px_term_idx] = p_term[iu, ju]
        self._q_stage[:] = q_stage
        self._q_term[:] = q_term

    def write_initial_state(self, s0: FloatArray) -> None:
        """The equality ``s_0 = s(t)``, shape (6,)."""
        self._l_s0[:] = s0
        self._u_s0[:] = s0

    def write_first_move_box(self, u_prev: FloatArray, du_n: FloatArray) -> None:
        """``u_0``'s box: the thrust bound and the rate bound around the previous command.

        Parameters
        ----------
        u_prev : numpy.ndarray, shape (3,)
            Previous command, normalised.
        du_n : numpy.ndarray, shape (3,)
            Rate bound, normalised.
        """
        np.maximum(-1.0, u_prev - du_n, out=self._l_u0)
        np.minimum(1.0, u_prev + du_n, out=self._u_u0)

    def matrices(self) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """P (upper triangle) and A with the current data, for OSQP's ``setup``."""
        self._a_mat.data = self.ax.copy()
        self._p_mat.data = self.px.copy()
        return self._p_mat, self._a_mat

    # ------------------------------------------------------------------ solutions
    def states(self, z: FloatArray) -> FloatArray:
        """The predicted states of ``z``, shape (Np + 1, 6): a view."""
        return z[: self.layout.nxs].reshape(self.layout.n_p + 1, NX)

    def first_input(self, z: FloatArray) -> FloatArray:
        """``u_0`` of ``z``, shape (3,), normalised: a view."""
        return z[self.layout.nxs : self.layout.nxs + NU]

    def plan(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The states (a copy) and the normalised input of every stage (move blocking
        expanded), shapes (Np + 1, 6) and (Np, 3)."""
        states = self.states(z).copy()
        u_n = z[self.layout.nxs :].reshape(self.layout.n_c, NU)
        j = np.minimum(np.arange(self.layout.n_p), self.layout.n_c - 1)
        return states, u_n[j]

    def warm_start(
        self, x_prev: FloatArray | None, y_prev: FloatArray | None, shift: bool
    ) -> tuple[FloatArray, FloatArray]:
        """Primal and dual start: the previous solution, held or shifted by one stage, or
        zeros without one. The primal start is a new array (:meth:`rollout` writes it)."""
        if x_prev is not None and y_prev is not None:
            if shift:
                return x_prev[self._x_shift], y_prev[self._y_shift]
            return x_prev.copy(), y_prev
        return np.zeros(self.layout.n_var), np.zeros(self.layout.n_con)

    def rollout(
        self, z: FloatArray, a_d: FloatArray, b_n: FloatArray, c_d: FloatArray, s0: FloatArray
    ) -> None:
        """Overwrite the states in ``z`` by simulating the model from ``s0`` under ``z``'s
        inputs: the start then satisfies every equality."""
        bu = z[self.layout.nxs :].reshape(self.layout.n_c, NU) @ b_n.T + c_d  # (Nc, 6)
        states = self.states(z)  # a view into z
        states[0] = s0
        a_t = a_d.T
        for k, j in enumerate(self._u_of_stage):
            states[k + 1] = states[k] @ a_t + bu[j]


__all__ = ["NU", "NX", "QPLayout", "SparseQP"]
