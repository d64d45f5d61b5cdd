r"""Solvers of the horizon residual's tracking problem: time-varying LQR and constrained MPC.

Along the predicted real closed loop :math:`\bar x_0, \dots, \bar x_H` (no residual) the
deviation :math:`\delta x` caused by a residual sequence :math:`u_0, \dots, u_{H-1}` obeys

.. math::

    \delta x_{j+1} = A_j\,\delta x_j + B_j\,u_j, \qquad \delta x_0 = 0,

with :math:`A_j` the closed-loop Jacobian (the policy's feedback included) and :math:`B_j`
the input matrix. With :math:`d_l = \bar x_l - r_l` the predicted deviation from the
reference, the residual minimises

.. math::

    J = \sum_{l=1}^{H} (\delta x_l + d_l)^T Q_l (\delta x_l + d_l) + \sum_{j=0}^{H-1} u_j^T R\,u_j,

:math:`Q_l = Q` for :math:`l < H` and :math:`Q_H = Q + P_T` (an optional terminal weight),
plus an optional linear terminal term :math:`g^T \delta x_H` (a terminal value's negative
gradient, :class:`~dimctrl.models.value.ValueFunction`).

* :func:`plan_lqr`: the finite-horizon LQ tracking solution by the backward Riccati
  recursion :math:`S_j = R + B_j^T P_{j+1} B_j`, :math:`K_j = S_j^{-1} B_j^T P_{j+1} A_j`,
  :math:`k_j = S_j^{-1} B_j^T p_{j+1}`, :math:`P_j = Q + A_j^T P_{j+1} (A_j - B_j K_j)`,
  :math:`p_j = Q d_j + (A_j - B_j K_j)^T p_{j+1}`; :math:`u_j = -K_j \delta x_j - k_j`
  (python-control's sign convention, ``u = -K x``).
* :func:`plan_clamped_lqr`: the same recursion with the applied actions kept inside the
  actuator range (control-limited DDP's clamping, iterated).
* :class:`HorizonMPC`: the same cost over the condensed variables :math:`U` (the
  deviations are :math:`\delta X = G U`), with the applied action
  :math:`\bar a_j + F_j \delta x_j + u_j` (:math:`F_j` the policy's Jacobian) kept inside
  the actuator range and, optionally, within a slew limit of the previous one. Unconstrained,
  it equals :func:`plan_lqr`. Where the unconstrained minimiser already keeps every
  constraint it is the problem's optimum (the problem is convex): one Cholesky factorisation.
  Elsewhere DAQP's dual active-set method (Arnström, Bemporad and Axehill 2022), made for the
  small dense QPs of MPC, finds the optimum exactly in a few iterations. Where it does not
  within its iteration limit (the worst-conditioned linearisations) the problem is left to the
  caller's fallback, the clamped LQR plan, which is the box-constrained optimum where it
  converges; with a slew limit, which that plan does not know, OSQP (warm-started, with a time
  limit) comes first. With ``active_set=False``, OSQP alone, then the fallback.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cache
from typing import Any

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

from dimctrl.small_linalg import cholesky_solve, cholesky_upper, solve

_SOLVED = ("solved",)

ACTIVE_SET_ITERATIONS = 300
"""Most iterations of DAQP's active-set method per solve. On Hopper's constrained solves (the
default controller, 280 of them, three scenarios) it needed 10 at the median, 90 at the 99th
percentile; the two it did not finish within 10000 OSQP did not finish within 4000 either
(condensed Hessians of condition 5e11 and 2e13), while the clamped LQR plan (a Riccati
recursion, which never forms that Hessian) reached OSQP's best cost on them to 1e-9."""


def plan_lqr(
    A: list[np.ndarray], B: list[np.ndarray], d: list[np.ndarray], Q: np.ndarray, R: np.ndarray,
    P_terminal: np.ndarray | None = None, terminal_gradient: np.ndarray | None = None,
) -> np.ndarray:  # fmt: skip
    """The LQ-optimal residual sequence ``(H, m)`` for the problem in the module docstring.

    Parameters
    ----------
    A, B : list of ndarray
        ``H`` closed-loop Jacobians ``(n, n)`` and input matrices ``(n, m)``.
    d : list of ndarray
        ``H`` predicted deviations ``d_1 .. d_H`` ``(n,)``.
    Q, R : ndarray
        State ``(n, n)`` and residual ``(m, m)`` weights.
    P_terminal : ndarray, optional
        Extra weight on the last deviation.
    terminal_gradient : ndarray, optional
        ``(n,)`` a linear term ``g' delta x_H`` added to the cost (a terminal value's negative
        gradient at the predicted last state).
    """
    plan = _riccati(A, B, Q, R, P_terminal, d, terminal_gradient)
    u = np.empty((len(A), B[0].shape[1]))
    dx = np.zeros(A[0].shape[0])
    for j, (K, ff) in enumerate(plan):
        u[j] = ff - K @ dx
        dx = A[j] @ dx + B[j] @ u[j]
    return u


def feedback_gains(
    A: list[np.ndarray], B: list[np.ndarray], Q: np.ndarray, R: np.ndarray, P_terminal: np.ndarray | None = None
) -> list[np.ndarray]:
    """The time-varying LQR gains ``K_j`` ``(m, n)`` of the problem in the module docstring:
    the optimal residual at stage ``j`` moves by ``-K_j e`` for a deviation ``e`` of the state
    from the plan's (the gains do not depend on the predicted deviations ``d``)."""
    return [K for K, _ in _riccati(A, B, Q, R, P_terminal)]


def _riccati(
    A: list[np.ndarray], B: list[np.ndarray], Q: np.ndarray, R: np.ndarray, P_terminal: np.ndarray | None = None,
    d: list[np.ndarray] | None = None, terminal_gradient: np.ndarray | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:  # fmt: skip
    """The backward Riccati recursion of :func:`plan_lqr`: per stage the gain ``K_j`` and the
    feed-forward ``k_j`` (zeros without ``d``)."""
    H, m = len(A), B[0].shape[1]
    P = Q + (P_terminal if P_terminal is not None else 0.0)
    p = None
    if d is not None:
        p = P @ d[H - 1] + (0.0 if terminal_gradient is None else 0.5 * terminal_gradient)
    plan: list[tuple[np.ndarray, np.ndarray]] = []
    for j in range(H - 1, -1, -1):
        Aj, Bj = A[j], B[j]
        PB = P @ Bj
        S = R + Bj.T @ PB
        K = np.linalg.solve(S, PB.T @ Aj)
        ff = np.zeros(m) if p is None else -np.linalg.solve(S, Bj.T @ p)
        plan.append((K, ff))
        if j > 0:
            closed = Aj - Bj @ K
            P = Q + closed.T @ P @ closed + K.T @ R @ K
            P = 0.5 * (P + P.T)
            if p is not None and d is not None:
                p = Q @ d[j - 1] + closed.T @ (PB @ ff + p) - K.T @ R @ ff
    plan.reverse()
    return plan


def plan_clamped_lqr(
    A: list[np.ndarray], B: list[np.ndarray], d: list[np.ndarray], Q: np.ndarray, R: np.ndarray,
    F: list[np.ndarray], actions: np.ndarray, low: np.ndarray, high: np.ndarray, iterations: int = 10,
    active: np.ndarray | None = None, terminal_gradient: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:  # fmt: skip
    r"""The LQ residual sequence with the applied actions kept inside the actuator range.

    The applied action at stage :math:`j` is :math:`\bar a_j + v_j` with
    :math:`v_j = F_j \delta x_j + u_j` (the policy's feedback plus the residual). In :math:`v`
    the deviation dynamics are open loop, :math:`\delta x_{j+1} = (A_j - B_j F_j)\,\delta x_j
    + B_j v_j`, the effort is :math:`(v_j - F_j \delta x_j)^T R\,(v_j - F_j \delta x_j)`, and the
    range is a box on :math:`v_j`. The box is handled as control-limited DDP does (Tassa,
    Mansard and Todorov 2014): the backward Riccati pass holds the actuators whose stage
    optimum (at the last forward pass's deviation) lies outside the box at the violated bound
    and solves for the others; the forward pass clips; the two repeat until the set of held
    actuators stops changing or ``iterations`` passes are done (the sets can cycle, and the
    passes' costs need not fall monotonically); the cheapest plan seen is returned. At convergence this is the
    box-constrained optimum, the MPC's solution without a slew limit; where no bound binds,
    it is :func:`plan_lqr`.

    Parameters
    ----------
    A, B, d, Q, R
        As in :func:`plan_lqr` (``A`` closed loop).
    F : list of ndarray
        ``H`` policy Jacobians ``(m, n)``.
    actions : ndarray
        ``(H, m)`` the predicted actions without residual.
    low, high : ndarray
        ``(m,)`` actuator range.
    iterations : int
        Most backward/forward passes.
    active : ndarray, optional
        ``(H, m)`` a guess of the held actuators for the first pass (-1 at the lower bound,
        +1 at the upper, 0 free). None (no actuator held) is what the controller uses: the last
        call's set, shifted by a step, made the passes cycle on Hopper.
    terminal_gradient : ndarray, optional
        As in :func:`plan_lqr`.

    Returns
    -------
    u : ndarray
        ``(H, m)`` residuals.
    active : ndarray
        ``(H, m)`` the held actuators of the last pass.
    passes : int
        Backward/forward passes used.
    """
    H, (n, m) = len(A), B[0].shape
    if all(a is A[0] and b is B[0] and f is F[0] for a, b, f in zip(A, B, F, strict=True)):  # held
        A_open, RF = [A[0] - B[0] @ F[0]] * H, [R @ F[0]] * H
        FRF = [F[0].T @ RF[0]] * H
    else:
        A_open = [A[j] - B[j] @ F[j] for j in range(H)]
        RF = [R @ Fj for Fj in F]
        FRF = [Fj.T @ RFj for Fj, RFj in zip(F, RF, strict=True)]
    lo, hi = low[None] - actions, high[None] - actions
    dx = np.zeros((H + 1, n))
    held = np.zeros((H, m), dtype=int) if active is None else np.asarray(active, int).copy()
    u = np.zeros((H, m))
    K_plan, k_plan = np.empty((H, m, n)), np.empty((H, m))
    stages: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = [None] * H  # type: ignore[list-item]
    passes, best_cost, best_u, best_held = 0, np.inf, u, held
    while passes < iterations:
        passes += 1
        # Backward: the Riccati recursion with the held actuators at their bounds. With the free
        # actuators optimal, the value update reduces to P = Qxx + Qvx' K, p = Qx + Qvx' k.
        P, p = Q, Q @ d[H - 1] + (0.0 if terminal_gradient is None else 0.5 * terminal_gradient)
        for j in range(H - 1, -1, -1):
            Aj, Bj = A_open[j], B[j]
            PA, PB = P @ Aj, P @ Bj
            Qvv = R + Bj.T @ PB
            Qvx = Bj.T @ PA - RF[j]
            Qv = Bj.T @ p
            gains = solve(Qvv, np.column_stack([Qvx, Qv]))
            K, k = -gains[:, :n], -gains[:, n]
            stages[j] = (Qvv, Qvx, Qv, K, k)
            hold = held[j]
            if hold.any():
                fixed, free = hold != 0, hold == 0
                value = np.where(hold > 0, hi[j], lo[j])
                K, k = np.zeros((m, n)), np.where(fixed, value, 0.0)
                if free.any():
                    rhs = np.column_stack([Qvx[free], Qv[free] + Qvv[np.ix_(free, fixed)] @ value[fixed]])
                    g = solve(Qvv[np.ix_(free, free)], rhs)
                    K[free], k[free] = -g[:, :n], -g[:, n]
            K_plan[j], k_plan[j] = K, k
            if j > 0:
                P = Aj.T @ PA + FRF[j] + Q + Qvx.T @ K
                P = 0.5 * (P + P.T)
                p = Aj.T @ p + Q @ d[j - 1] + Qvx.T @ k
        # Forward: clip, and decide at each stage which actuators its optimum holds.
        new_held = np.zeros((H, m), dtype=int)
        cost = 0.0
        for j in range(H):
            v = np.minimum(np.maximum(K_plan[j] @ dx[j] + k_plan[j], lo[j]), hi[j])
            u[j] = v - F[j] @ dx[j]
            dx[j + 1] = A_open[j] @ dx[j] + B[j] @ v
            e = dx[j + 1] + d[j]
            cost += float(u[j] @ R @ u[j] + e @ Q @ e)
            Qvv, Qvx, Qv, K, k = stages[j]
            best = K @ dx[j] + k
            if np.any(best < lo[j]) or np.any(best > hi[j]):
                new_held[j] = _box_stage(Qvv, Qvx @ dx[j] + Qv, lo[j], hi[j])
        if terminal_gradient is not None:
            cost += float(terminal_gradient @ dx[H])
        if cost < best_cost:
            best_cost, best_u, best_held = cost, u.copy(), held.copy()
        if np.array_equal(new_held, held):
            break  # the held set is its own answer
        held = new_held
    return best_u, best_held, passes


def _box_stage(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Which coordinates of ``argmin 0.5 v'H v + g'v, lo <= v <= hi`` sit on a bound (-1 lower,
    +1 upper, 0 free), for the few coordinates of one stage (``H`` positive definite): exact
    for one, by projected coordinate descent (in plain floats: a handful of coordinates) for
    more."""
    m = len(g)
    Hl, gl, lol, hil = H.tolist(), g.tolist(), lo.tolist(), hi.tolist()
    v = [min(max(-gl[i] / Hl[i][i], lol[i]), hil[i]) for i in range(m)]
    for _ in range(0 if m == 1 else 50):
        change = 0.0
        for i in range(m):
            row = Hl[i]
            rest = gl[i] + sum(row[k] * v[k] for k in range(m) if k != i)
            new = min(max(-rest / row[i], lol[i]), hil[i])
            change = max(change, abs(new - v[i]))
            v[i] = new
        if change < 1e-12:
            break
    return np.array([1 if v[i] >= hil[i] else -1 if v[i] <= lol[i] else 0 for i in range(m)], dtype=int)


@cache
def _toeplitz(H: int) -> np.ndarray:
    """``(H, H)`` block indices: ``l - j`` on and below the diagonal, ``H`` (the zero block) above."""
    lag = np.arange(H)[:, None] - np.arange(H)[None, :]
    return np.where(lag >= 0, lag, H)


def condense(A: list[np.ndarray], B: list[np.ndarray]) -> np.ndarray:
    """``G`` ``(H n, H m)`` with ``delta x_{l}`` (rows ``(l-1) n .. l n``) ``= G_l U``."""
    H, (n, m) = len(A), B[0].shape
    if all(a is A[0] for a in A) and all(b is B[0] for b in B):  # held: G is block Toeplitz
        powers = np.empty((H + 1, n, m))  # A^k B, and a block of zeros
        powers[0], powers[H] = B[0], 0.0
        for k in range(1, H):
            np.matmul(A[0], powers[k - 1], out=powers[k])
        return powers[_toeplitz(H)].transpose(0, 2, 1, 3).reshape(H * n, H * m)
    G = np.zeros((H * n, H * m))
    for j in range(H):
        M = B[j]
        for ell in range(j + 1, H + 1):  # delta x_ell depends on u_j for ell > j
            if ell > j + 1:
                M = A[ell - 1] @ M
            G[(ell - 1) * n : ell * n, j * m : (j + 1) * m] = M
    return G


@dataclass(frozen=True)
class HorizonMPCResult:
    """One MPC solve."""

    u: np.ndarray
    """``(H, m)`` residual sequence (zeros where not solved)."""
    status: str
    solved: bool
    iterations: int
    solve_s: float


class HorizonMPC:
    """The condensed, constrained horizon problem, solved by OSQP.

    Parameters
    ----------
    horizon, m : int
        Horizon and action width.
    low, high : ndarray
        Actuator range ``(m,)``.
    slew : ndarray, optional
        Largest change of the applied action per step ``(m,)`` (None: no slew limit).
    time_limit : float
        Seconds per OSQP solve.
    eps, max_iter
        OSQP's tolerances and most iterations per solve.
    active_set : bool
        Try DAQP's active-set method before OSQP (False: OSQP alone, as before it).
    """

    def __init__(
        self, horizon: int, m: int, low: np.ndarray, high: np.ndarray, slew: np.ndarray | None = None,
        time_limit: float = 0.005, eps: float = 1e-5, max_iter: int = 4000, active_set: bool = True,
    ) -> None:  # fmt: skip
        self.H, self.m = horizon, m
        self.active_set = active_set
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self.slew = None if slew is None else np.asarray(slew, float)
        self.time_limit, self.eps, self.max_iter = time_limit, eps, max_iter
        size = horizon * m
        rows = size * (2 if slew is not None else 1)
        self._P_pattern = sp.triu(np.ones((size, size)), format="csc")
        self._A_pattern = sp.csc_matrix(np.ones((rows, size)))
        self._range = (np.tile(self.low, horizon), np.tile(self.high, horizon))
        self._R: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._triu = np.tril_indices(size)[::-1]  # the upper triangle's entries in CSC order (column by column)
        self._solver: osqp.OSQP | None = None
        self._matrices: tuple[tuple[int, ...], tuple[Any, ...], tuple[np.ndarray, ...]] | None = None
        self._given: tuple[int, ...] | None = None  # the matrices OSQP holds now (their key)
        self._factor: tuple[tuple[int, ...], np.ndarray | None] | None = None  # the Hessian's Cholesky factor

    def solve(
        self, A: list[np.ndarray], B: list[np.ndarray], d: list[np.ndarray], Q: np.ndarray, R: np.ndarray,
        F: list[np.ndarray], actions: np.ndarray, previous: np.ndarray, P_terminal: np.ndarray | None = None,
        terminal_gradient: np.ndarray | None = None,
    ) -> HorizonMPCResult:  # fmt: skip
        """Solve for one linearisation. Given the same ``A``, ``B``, ``F``, ``Q`` and ``R`` objects
        as the last solve (a held linearisation), only the vectors are new: OSQP keeps its
        factorisation. Pass new objects for new values.

        Parameters
        ----------
        A, B, d, Q, R, P_terminal
            As in :func:`plan_lqr`.
        F : list of ndarray
            ``H`` policy Jacobians ``(m, n)`` along the predicted trajectory.
        actions : ndarray
            ``(H, m)`` the policy's actions along it (without residual).
        previous : ndarray
            ``(m,)`` the action applied last (for the slew limit).
        terminal_gradient : ndarray, optional
            ``(n,)`` a linear term ``g' delta x_H`` added to the cost (a terminal value's
            negative gradient at the predicted last state).
        """
        key = self._key(A, B, F, Q, R, P_terminal)
        px, q, C, lo, hi = self._data(A, B, d, Q, R, F, actions, previous, P_terminal, terminal_gradient)
        H, m = self.H, self.m
        start = time.perf_counter()
        free = self.unconstrained(q, C, lo, hi)
        if free is not None:  # no constraint binds: the optimum itself, OSQP warm-started from it
            self._hand_to_osqp(free, len(lo))
            return HorizonMPCResult(free.reshape(H, m), "unconstrained", True, 0, time.perf_counter() - start)
        if self.active_set:
            exact, iterations = self.active_set_optimum(q, C, lo, hi)
            if exact is not None:
                self._hand_to_osqp(exact, len(lo))
                elapsed = time.perf_counter() - start
                return HorizonMPCResult(exact.reshape(H, m), "active set", True, iterations, elapsed)
            if self.slew is None:  # the caller's clamped LQR solves this box-constrained problem
                elapsed = time.perf_counter() - start
                return HorizonMPCResult(np.zeros((H, m)), "active set unfinished", False, iterations, elapsed)
        held, ax = self._given == key, C.T.reshape(-1)
        self._given = key
        try:
            if self._solver is None:
                self._solver = osqp.OSQP()
                P = sp.csc_matrix((px, self._P_pattern.indices, self._P_pattern.indptr), shape=self._P_pattern.shape)
                Am = sp.csc_matrix((ax, self._A_pattern.indices, self._A_pattern.indptr), shape=self._A_pattern.shape)
                self._solver.setup(
                    P=P, q=q, A=Am, l=lo, u=hi, verbose=False, warm_starting=True, polishing=False,
                    eps_abs=self.eps, eps_rel=self.eps, max_iter=self.max_iter, time_limit=self.time_limit,
                )  # fmt: skip
            elif held:  # the same matrices as the last solve: no new factorisation
                self._solver.update(q=q, l=lo, u=hi)
            else:
                self._solver.update(Px=px, Ax=ax, q=q, l=lo, u=hi)
            res = self._solver.solve(raise_error=False)
        except (osqp.OSQPException, ValueError) as exc:
            # The factorisation of an ill-conditioned problem failed (OSQP calls it non-convex
            # when rounding leaves the Hessian indefinite): the caller falls back to LQR.
            self._solver, self._given = None, None
            return HorizonMPCResult(np.zeros((H, m)), f"setup failed ({exc})", False, 0, time.perf_counter() - start)
        elapsed = time.perf_counter() - start
        status = str(res.info.status)
        ok = status in _SOLVED and res.x is not None and bool(np.isfinite(res.x).all())
        u = np.asarray(res.x, float).reshape(H, m).copy() if ok else np.zeros((H, m))
        return HorizonMPCResult(u, status, ok, int(res.info.iter), elapsed)

    def problem(
        self, A: list[np.ndarray], B: list[np.ndarray], d: list[np.ndarray], Q: np.ndarray, R: np.ndarray,
        F: list[np.ndarray], actions: np.ndarray, previous: np.ndarray, P_terminal: np.ndarray | None = None,
        terminal_gradient: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """OSQP's data for :meth:`solve`'s arguments: the Hessian's upper triangle and the
        constraint matrix as the values of their dense CSC patterns, the linear term and the
        constraint bounds (the arrays built at once: in Python, block by block, this took
        longer than OSQP's solve on InvertedDoublePendulum)."""
        px, q, C, lo, hi = self._data(A, B, d, Q, R, F, actions, previous, P_terminal, terminal_gradient)
        return px, q, C.T.reshape(-1), lo, hi

    def _data(
        self, A: list[np.ndarray], B: list[np.ndarray], d: list[np.ndarray], Q: np.ndarray, R: np.ndarray,
        F: list[np.ndarray], actions: np.ndarray, previous: np.ndarray, P_terminal: np.ndarray | None = None,
        terminal_gradient: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """:meth:`problem` with the constraint matrix ``C`` as a dense array (rows: the applied
        actions, then their changes where a slew limit is set)."""
        H, m, n = self.H, self.m, A[0].shape[0]
        key = self._key(A, B, F, Q, R, P_terminal)
        if self._matrices is not None and self._matrices[0] == key:  # the linearisation held from the last step
            G, WG, px, C0, _ = self._matrices[2]
        else:
            G = condense(A, B)
            weights = self._repeated(np.diag(Q))
            if P_terminal is not None:  # the terminal weight is used through its diagonal here
                weights[-n:] += np.diag(P_terminal)
            WG = weights[:, None] * G
            hess = G.T @ WG
            hess += self._block_diagonal(R)
            hess *= 2.0
            px = hess[self._triu]
            # Applied action at step j: actions_j + F_j delta x_j + u_j = actions_j + C_j U.
            C0 = np.eye(H * m)
            rows = G.reshape(H, n, H * m)[:-1]  # delta x_1 .. delta x_{H-1}
            policy = F[0] if all(f is F[0] for f in F) else np.asarray(F[1:])  # held over the horizon, or each
            C0[m:] += np.matmul(policy, rows).reshape(-1, H * m)
            # The objects are kept with their ids, so that no other list can take those ids.
            self._matrices = (key, (A, B, F, Q, R, P_terminal), (G, WG, px, C0, hess))
        D = np.concatenate(d)
        q = 2.0 * (WG.T @ D)
        if terminal_gradient is not None:
            q += G[-n:].T @ terminal_gradient
        C = C0
        flat = actions.reshape(-1)
        lo, hi = self._range[0] - flat, self._range[1] - flat
        if self.slew is not None:
            change = C.copy()
            change[m:] -= C[:-m]
            step = np.concatenate([actions[:1] - previous[None], np.diff(actions, axis=0)]).reshape(-1)
            bound = self._repeated(self.slew)
            C = np.vstack([C, change])
            lo, hi = np.concatenate([lo, -bound - step]), np.concatenate([hi, bound - step])
        return px, q, C, lo, hi

    def unconstrained(self, q: np.ndarray, C: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
        """The minimiser ``U = -P^{-1} q`` of the last problem's cost (``P`` its Hessian, factorised
        once per linearisation) where it keeps every constraint ``lo <= C U <= hi``: then it is the
        constrained optimum too, exactly (OSQP stops at its tolerance). None where a constraint
        would bind, or where the factorisation fails or leaves a residual of ``P U + q`` above
        ``1e-9`` of ``q`` (a Hessian too ill-conditioned to trust it).

        On the bench's robots (the default controller, seeds 0-2) it served 99% of the solves
        on InvertedDoublePendulum under damping, 96% on Reacher and 99% on InvertedPendulum
        with weak motors, 17% on Hopper (whose policy drives its motors to their limits)."""
        assert self._matrices is not None
        key, hess = self._matrices[0], self._matrices[2][4]
        if self._factor is None or self._factor[0] != key:
            try:
                factor: np.ndarray | None = cholesky_upper(hess)
            except np.linalg.LinAlgError:
                factor = None
            self._factor = (key, factor)
        factor = self._factor[1]
        if factor is None:
            return None
        U = -cholesky_solve(factor, q)
        if not np.isfinite(U).all() or np.abs(hess @ U + q).max() > 1e-9 * max(1.0, float(np.abs(q).max())):
            return None
        z = C @ U
        return U if bool((z >= lo).all() and (z <= hi).all()) else None

    def active_set_optimum(
        self, q: np.ndarray, C: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> tuple[np.ndarray | None, int]:  # fmt: skip
        """The last problem's constrained optimum by DAQP's dual active-set method, and its
        iterations; None where it reports no optimum within :data:`ACTIVE_SET_ITERATIONS` or
        returns anything non-finite. The method adds and drops one constraint at a time,
        updating a factorisation of the active set: exact (to rounding) where it ends, and on
        these problems (30-60 constraints) far cheaper than OSQP's first-order iterations. On
        Hopper's constrained solves it returned the optimum OSQP reached at tolerance 1e-10
        to within 2e-9 of the available cost reduction, in 50 µs at the median against OSQP's
        1.4 ms."""
        assert self._matrices is not None
        hess = self._matrices[2][4]
        # DAQP reads the bounds as (upper, lower) and may write into its arrays: copies.
        x, _, flag, info = daqp.solve(hess, q, C, hi.copy(), lo.copy(), iter_limit=ACTIVE_SET_ITERATIONS)
        x = np.asarray(x, float)
        if flag != 1 or not np.isfinite(x).all():
            return None, int(info["iterations"])
        return x, int(info["iterations"])

    def _hand_to_osqp(self, U: np.ndarray, rows: int) -> None:
        """OSQP, where it holds a problem, warm-started from ``U`` for its next solve."""
        if self._solver is not None:
            self._solver.warm_start(x=U, y=np.zeros(rows))

    @staticmethod
    def _key(*matrices: Any) -> tuple[int, ...]:
        """Which matrices a solve was given: the same objects as the last solve's (the lists of a
        linearisation held from one step to the next) are taken to hold the same values."""
        return tuple(id(M) for M in matrices)

    def _repeated(self, v: np.ndarray) -> np.ndarray:
        """A new array of ``v`` repeated over the horizon (as ``np.tile``, a quarter of its time)."""
        return np.concatenate([v] * self.H)

    def _block_diagonal(self, R: np.ndarray) -> np.ndarray:
        """``R`` on the horizon's diagonal blocks (kept while the caller passes the same ``R``)."""
        if self._R is None or self._R[0] is not R or not np.array_equal(self._R[1], R):
            self._R = (R, R.copy(), np.kron(np.eye(self.H), R))
        return self._R[2]

    def reset(self) -> None:
        """Drop the solver (no warm start at the next solve) and the matrices it was given."""
        self._solver, self._matrices, self._given, self._factor = None, None, None, None
