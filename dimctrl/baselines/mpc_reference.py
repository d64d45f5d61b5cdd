"""The incremental MPC problem written in cvxpy: the reference for tests and benchmarks.

Same variables, cost and constraints as :class:`~dimctrl.baselines.mpc.IncrementalMPC`,
expressed as a parametrised (DPP) cvxpy problem so that re-solves reuse the compiled
problem. Too slow for the control loop (milliseconds per solve), exact enough to check it.
"""

from __future__ import annotations

from typing import Any

import cvxpy as cp
import numpy as np

from dimctrl.baselines.mpc import IncrementalMPC


def _sqrt_psd(W: np.ndarray) -> np.ndarray:
    vals, vecs = np.linalg.eigh((W + W.T) / 2)
    return (vecs * np.sqrt(np.clip(vals, 0, None))) @ vecs.T


class ReferenceMPC:
    """cvxpy twin of an :class:`IncrementalMPC` (same sizes, weights, bounds and settings)."""

    def __init__(self, mpc: IncrementalMPC) -> None:
        n, m, H, c = mpc.n, mpc.m, mpc.H, mpc.c
        self.mpc = mpc
        self.A = cp.Parameter((n, n))
        self.B = cp.Parameter((n, m))
        self.P_half = cp.Parameter((n, n))
        self.e0 = cp.Parameter(n)
        self.d = cp.Parameter(n)
        self.base = cp.Parameter(m)
        self.du = cp.Variable((H, m))
        self.e = cp.Variable((H + 1, n))
        Qh, Rh = _sqrt_psd(mpc.Q), _sqrt_psd(mpc.R)
        cost = sum(cp.sum_squares(Rh @ self.du[k]) for k in range(H))
        cost += sum(cp.sum_squares(Qh @ self.e[k]) for k in range(1, H))
        cost += cp.sum_squares(self.P_half @ self.e[H])
        cons = [self.e[0] == self.e0]
        for k in range(H):
            cons.append(self.e[k + 1] == self.A @ self.e[k] + self.B @ self.du[k] + self.d)
            cons += [self.du[k] >= mpc.du_lo, self.du[k] <= mpc.du_hi]
            acc = self.base + cp.sum(self.du[: k + 1], axis=0)
            cons += [acc >= mpc.u_lo, acc <= mpc.u_hi]
        objective = 0.5 * cost
        if c:  # the slack is penalised by w s^2 + w s, as in IncrementalMPC
            self.s = cp.Variable((H, c), nonneg=True)
            w = mpc.config.slack_weight
            objective += w * cp.sum_squares(self.s) + w * cp.sum(self.s)
            cons += [cp.abs(self.e[1:, list(mpc.soft)]) <= mpc.config.e_max + self.s]
        self.problem = cp.Problem(cp.Minimize(objective), cons)

    def solve(
        self,
        A: np.ndarray,
        B: np.ndarray,
        e0: np.ndarray,
        d: np.ndarray,
        base: np.ndarray,
        P_term: np.ndarray,
        **solver: Any,
    ) -> np.ndarray:
        """The first increment of the reference solution (``solver`` goes to ``Problem.solve``)."""
        self.A.value, self.B.value, self.e0.value, self.d.value = A, B, e0, d
        self.base.value, self.P_half.value = base, _sqrt_psd(P_term)
        self.problem.solve(**solver)
        if self.problem.status not in ("optimal", "optimal_inaccurate"):
            raise RuntimeError(f"reference MPC: cvxpy status {self.problem.status}")
        value = self.du.value
        assert value is not None
        return np.asarray(value[0])
