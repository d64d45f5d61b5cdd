r"""Constrained MPC of the incremental error model, solved by OSQP.

At every control step, with the measured error :math:`e_0`, a disturbance estimate
:math:`d` (held over the horizon) and the current linearisation :math:`(A, B)`:

.. math::

    \min_{\Delta u, e} \; \tfrac12 \Big( \sum_{k=1}^{H-1} e_k^T Q e_k + e_H^T P e_H
        + \sum_{k=0}^{H-1} \Delta u_k^T R \Delta u_k \Big) + \text{slack penalty}

    \text{s.t.}\quad e_{k+1} = A e_k + B \Delta u_k + d, \qquad
    \Delta u_{\min} \le \Delta u_k \le \Delta u_{\max}, \qquad
    u_{\min} \le b + \textstyle\sum_{j \le k} \Delta u_j \le u_{\max},

and optionally soft bounds :math:`|C e_k| \le e_{\max} + s_k`, :math:`s_k \ge 0`. Here
:math:`b` is the action the step would apply without a residual (previous applied action
plus the pretrained increment; later pretrained increments are taken as zero), so the
absolute actuator limits hold for every accumulated action. :math:`P` is the Riccati
solution of the same (A, B, Q, R) where it exists, else Q.

The sparse problem is built once; each step only the values of A, B and P are replaced
(``update(Ax=, Px=)``, same sparsity) together with the bounds, and OSQP warm-starts from
the previous solution. A time limit bounds each solve; a status other than solved is
reported, never hidden: the caller falls back (see :class:`MPCResult`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from dimctrl.baselines.lqr import check_weights
from dimctrl.config import check_types
from dimctrl.errors import ControllerError

_SOLVED = ("solved",)


@dataclass(frozen=True)
class MPCConfig:
    """Settings of the incremental MPC."""

    horizon: int = 10
    """Prediction horizon H."""
    soft_coords: tuple[int, ...] = ()
    """State coordinates with soft bounds |e_i| <= e_max (empty: none). In the OneStepController
    the states are normalised errors: positions in the paper model's coords, or error
    coordinates of the linearized model with resync_every > 1."""
    e_max: float = 1.0
    """Bound of the soft state constraints."""
    slack_weight: float = 1e3
    """Quadratic and linear penalty on the slack of the soft constraints."""
    time_limit: float = 0.005
    """Seconds per solve (OSQP time_limit)."""
    eps: float = 1e-4
    """OSQP absolute and relative tolerance (normalised units: 1e-4 of the actuator half-range)."""
    max_iter: int = 4000
    """OSQP iteration limit."""
    check_termination: int = 5
    """Check the stopping criteria every this many iterations (OSQP's default is 25)."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.horizon < 1:
            raise ValueError("config field 'horizon' must be >= 1")
        if self.time_limit <= 0 or self.eps <= 0 or self.max_iter <= 0:
            raise ValueError("time_limit, eps and max_iter must be positive")


@dataclass(frozen=True)
class MPCResult:
    """One solve: the first increment and what the solver said."""

    du: np.ndarray
    """First residual increment (m,); zeros when not solved."""
    status: str
    """OSQP status text ("solved", "maximum iterations reached", ...)."""
    solved: bool
    """Whether ``du`` is a solution (status solved)."""
    iterations: int
    solve_time: float
    """Seconds spent in OSQP's solve."""
    predicted: np.ndarray
    """Predicted errors e_1..e_H (H, n); NaN when not solved."""


class IncrementalMPC:
    """The sparse OSQP problem for one size (n error coordinates, m inputs).

    Parameters
    ----------
    n, m : int
        Error coordinates and inputs.
    Q, R : ndarray
        Stage weights (checked).
    du_bounds : (ndarray, ndarray)
        Lower and upper bounds of each increment ``(m,)``.
    u_bounds : (ndarray, ndarray)
        Absolute actuator limits ``(m,)`` (the MuJoCo ctrlrange).
    config : MPCConfig
        Horizon, soft constraints, solver settings.
    """

    def __init__(
        self,
        n: int,
        m: int,
        Q: np.ndarray,
        R: np.ndarray,
        du_bounds: tuple[np.ndarray, np.ndarray],
        u_bounds: tuple[np.ndarray, np.ndarray],
        config: MPCConfig,
    ) -> None:
        Q, R = np.asarray(Q, float), np.asarray(R, float)
        check_weights(Q, R, n, m)
        self.n, self.m, self.config, self.Q, self.R = n, m, config, Q, R
        self.du_lo, self.du_hi = (np.broadcast_to(np.asarray(b, float), (m,)).copy() for b in du_bounds)
        self.u_lo, self.u_hi = (np.broadcast_to(np.asarray(b, float), (m,)).copy() for b in u_bounds)
        if np.any(self.du_lo > self.du_hi) or np.any(self.u_lo > self.u_hi):
            raise ControllerError("MPC bounds must have low <= high")
        soft = tuple(config.soft_coords)
        if any(not 0 <= i < n for i in soft):
            raise ControllerError(f"soft_coords must index the {n} error coordinates, got {soft}")
        self.soft = soft
        H = config.horizon
        self.H, self.c = H, len(soft)
        self.n_du, self.n_e, self.n_u, self.n_s = H * m, H * n, H * m, H * len(soft)
        self._build()

    # -- layout -------------------------------------------------------------------------------

    def _du(self, k: int) -> int:
        return k * self.m

    def _e(self, k: int) -> int:  # e_k for k = 1..H
        return self.n_du + (k - 1) * self.n

    def _u(self, k: int) -> int:  # accumulated action u_k = base + du_0 + ... + du_k, k = 0..H-1
        return self.n_du + self.n_e + k * self.m

    def _s(self, k: int) -> int:  # slack for e_k
        return self.n_du + self.n_e + self.n_u + (k - 1) * self.c

    def _build(self) -> None:
        n, m, H, c = self.n, self.m, self.H, self.c
        nz = self.n_du + self.n_e + self.n_u + self.n_s
        # Constraint entries as (row, col, kind, i, j, value): kind 0 constant, 1 = -A[i, j], 2 = -B[i, j].
        rows: list[int] = []
        cols: list[int] = []
        kinds: list[int] = []
        ii: list[int] = []
        jj: list[int] = []
        const: list[float] = []

        def put(r: int, col: int, kind: int, i: int = 0, j: int = 0, value: float = 0.0) -> None:
            rows.append(r)
            cols.append(col)
            kinds.append(kind)
            ii.append(i)
            jj.append(j)
            const.append(value)

        r = 0
        for k in range(H):  # dynamics: e_{k+1} - A e_k - B du_k = d (+ A e_0 for k = 0)
            for i in range(n):
                put(r + i, self._e(k + 1) + i, 0, value=1.0)
                for j in range(m):
                    put(r + i, self._du(k) + j, 2, i, j)
                if k > 0:
                    for j in range(n):
                        put(r + i, self._e(k) + j, 1, i, j)
            r += n
        self._dyn_rows = (0, r)
        for k in range(H):  # increment bounds
            for j in range(m):
                put(r + j, self._du(k) + j, 0, value=1.0)
            r += m
        self._du_rows = (self._dyn_rows[1], r)
        for k in range(H):  # accumulated action, kept sparse: u_k - u_{k-1} - du_k = 0 (u_{-1} = base)
            for j in range(m):
                put(r + j, self._u(k) + j, 0, value=1.0)
                put(r + j, self._du(k) + j, 0, value=-1.0)
                if k > 0:
                    put(r + j, self._u(k - 1) + j, 0, value=-1.0)
            r += m
        self._acc_rows = (self._du_rows[1], r)
        for k in range(H):  # actuator limits on the accumulated action
            for j in range(m):
                put(r + j, self._u(k) + j, 0, value=1.0)
            r += m
        self._u_rows = (self._acc_rows[1], r)
        for k in range(1, H + 1):  # soft state bounds: C e_k - s_k <= e_max, C e_k + s_k >= -e_max, s_k >= 0
            for idx, coord in enumerate(self.soft):
                put(r, self._e(k) + coord, 0, value=1.0)
                put(r, self._s(k) + idx, 0, value=-1.0)
                put(r + 1, self._e(k) + coord, 0, value=1.0)
                put(r + 1, self._s(k) + idx, 0, value=1.0)
                put(r + 2, self._s(k) + idx, 0, value=1.0)
                r += 3
        self.n_con = r
        tag = np.arange(1, len(rows) + 1, dtype=float)  # never zero: keeps every entry structural
        A_con = sp.csc_matrix((tag, (rows, cols)), shape=(r, nz))
        order = A_con.data.astype(np.int64) - 1
        self._a_kind = np.asarray(kinds)[order]
        self._a_i, self._a_j = np.asarray(ii)[order], np.asarray(jj)[order]
        self._a_const = np.asarray(const)[order]

        # Cost: upper triangle of blockdiag(R..., Q..., P, slack); the P block is updated.
        p_rows: list[int] = []
        p_cols: list[int] = []
        p_kind: list[int] = []  # 0 constant, 1 terminal P[i, j]
        p_i: list[int] = []
        p_j: list[int] = []
        p_const: list[float] = []

        def cost_block(offset: int, W: np.ndarray | None, size: int, kind: int = 0) -> None:
            for i in range(size):
                for j in range(i, size):
                    p_rows.append(offset + i)
                    p_cols.append(offset + j)
                    p_kind.append(kind)
                    p_i.append(i)
                    p_j.append(j)
                    p_const.append(0.0 if W is None else float(W[i, j]))

        for k in range(H):
            cost_block(self._du(k), self.R, m)
        for k in range(1, H):
            cost_block(self._e(k), self.Q, n)
        cost_block(self._e(H), None, n, kind=1)
        for k in range(1, H + 1):
            for idx in range(c):
                cost_block(self._s(k) + idx, np.array([[2 * self.config.slack_weight]]), 1)
        tag = np.arange(1, len(p_rows) + 1, dtype=float)
        P = sp.csc_matrix((tag, (p_rows, p_cols)), shape=(nz, nz))
        order = P.data.astype(np.int64) - 1
        self._p_kind = np.asarray(p_kind)[order]
        self._p_i, self._p_j = np.asarray(p_i)[order], np.asarray(p_j)[order]
        self._p_const = np.asarray(p_const)[order]

        q = np.zeros(nz)
        q[self.n_du + self.n_e + self.n_u :] = self.config.slack_weight
        self._q = q
        self._P_pattern, self._A_pattern = P, A_con
        self._solver: osqp.OSQP | None = None
        self.last_problem: tuple[np.ndarray, ...] | None = None
        """Inputs of the last solve ``(A, B, e0, d, base, P_term)``, to replay it elsewhere."""

    # -- per step -------------------------------------------------------------------------------

    def _a_values(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        vals = self._a_const.copy()
        ka, kb = self._a_kind == 1, self._a_kind == 2
        vals[ka] = -A[self._a_i[ka], self._a_j[ka]]
        vals[kb] = -B[self._a_i[kb], self._a_j[kb]]
        return vals

    def _p_values(self, P_term: np.ndarray) -> np.ndarray:
        vals = self._p_const.copy()
        kp = self._p_kind == 1
        vals[kp] = P_term[self._p_i[kp], self._p_j[kp]]
        return vals

    def bounds(self, A: np.ndarray, e0: np.ndarray, d: np.ndarray, base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Constraint bounds ``(l, u)`` for the current step."""
        n, H = self.n, self.H
        lo, hi = np.empty(self.n_con), np.empty(self.n_con)
        dyn = np.tile(d, H)
        dyn[:n] += A @ e0
        a, b = self._dyn_rows
        lo[a:b] = hi[a:b] = dyn
        a, b = self._du_rows
        lo[a:b], hi[a:b] = np.tile(self.du_lo, H), np.tile(self.du_hi, H)
        a, b = self._acc_rows
        lo[a:b] = hi[a:b] = 0.0
        lo[a : a + self.m] = hi[a : a + self.m] = base
        a, b = self._u_rows
        lo[a:b], hi[a:b] = np.tile(self.u_lo, H), np.tile(self.u_hi, H)
        if self.c:  # per (k, coordinate): C e - s <= e_max, C e + s >= -e_max, s >= 0
            e_max = self.config.e_max
            lo[b:] = np.tile([-np.inf, -e_max, 0.0], H * self.c)
            hi[b:] = np.tile([e_max, np.inf, np.inf], H * self.c)
        return lo, hi

    def solve(
        self,
        A: np.ndarray,
        B: np.ndarray,
        e0: np.ndarray,
        d: np.ndarray,
        base: np.ndarray,
        P_term: np.ndarray,
        update_matrices: bool = True,
    ) -> MPCResult:
        """Solve for the current linearisation, error, disturbance and base action.

        With ``update_matrices=False`` the matrices of the previous solve are kept (only the
        bounds change; no KKT refactorisation): pass the same ``A`` as then, e.g. from a
        :class:`~dimctrl.baselines.lqr.GainCache` that did not recompute.
        """
        A, B = np.asarray(A, float), np.asarray(B, float)
        self.last_problem = (A, B, np.asarray(e0, float), np.asarray(d, float), np.asarray(base, float), P_term)
        lo, hi = self.bounds(A, np.asarray(e0, float), np.asarray(d, float), np.asarray(base, float))
        start = time.perf_counter()
        if self._solver is not None and not update_matrices:
            self._solver.update(l=lo, u=hi)
            return self._finish(start)
        ax, px = self._a_values(A, B), self._p_values(np.asarray(P_term, float))
        start = time.perf_counter()
        if self._solver is None:
            self._solver = osqp.OSQP()
            P = sp.csc_matrix((px, self._P_pattern.indices, self._P_pattern.indptr), shape=self._P_pattern.shape)
            Acon = sp.csc_matrix((ax, self._A_pattern.indices, self._A_pattern.indptr), shape=self._A_pattern.shape)
            cfg = self.config
            self._solver.setup(
                P=P, q=self._q, A=Acon, l=lo, u=hi, verbose=False, warm_starting=True, polishing=False,
                eps_abs=cfg.eps, eps_rel=cfg.eps, max_iter=cfg.max_iter, time_limit=cfg.time_limit,
                check_termination=cfg.check_termination,
            )  # fmt: skip
        else:
            self._solver.update(Px=px, Ax=ax, l=lo, u=hi)
        return self._finish(start)

    def _finish(self, start: float) -> MPCResult:
        assert self._solver is not None
        res = self._solver.solve(raise_error=False)
        elapsed = time.perf_counter() - start
        status = str(res.info.status)
        x = res.x
        ok = status in _SOLVED and x is not None and bool(np.all(np.isfinite(x)))
        if ok:
            du = np.asarray(x[: self.m], float).copy()
            predicted = np.asarray(x[self.n_du : self.n_du + self.n_e], float).reshape(self.H, self.n).copy()
        else:
            du, predicted = np.zeros(self.m), np.full((self.H, self.n), np.nan)
        return MPCResult(du, status, ok, int(res.info.iter), elapsed, predicted)

    def reset(self) -> None:
        """Drop the solver (the next solve sets it up afresh, without warm start)."""
        self._solver = None
