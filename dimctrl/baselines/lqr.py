r"""Discrete-time LQR on the error model, through python-control.

For :math:`e_{k+1} = A e_k + B u_k` and cost :math:`\sum_k e_k^T Q e_k + u_k^T R u_k`, the
optimal law is :math:`u_k = -K e_k` with :math:`K = (R + B^T S B)^{-1} B^T S A`, where
:math:`S` solves the discrete algebraic Riccati equation; the optimal cost from
:math:`e_0` is :math:`e_0^T S e_0`. Conventions follow python-control: ``dlqr`` returns
``K, S, E`` with ``u = -K e`` and ``E`` the closed-loop eigenvalues.

Before solving, (A, B) is checked for stabilisability (PBH test), so a configuration that
cannot work fails with a message that says why, rather than with a numerical error from
the Riccati solver.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import control
import numpy as np

from dimctrl.errors import ControllerError
from dimctrl.small_linalg import solve


def check_weights(Q: np.ndarray, R: np.ndarray, n: int, m: int) -> None:
    """Q must be symmetric positive semidefinite ``(n, n)``, R symmetric positive definite ``(m, m)``."""
    for name, W, size, strict in (("Q", Q, n, False), ("R", R, m, True)):
        if W.shape != (size, size):
            raise ControllerError(f"weight {name} must be ({size}, {size}), got {W.shape}")
        if not np.all(np.isfinite(W)):
            raise ControllerError(f"weight {name} has NaN or inf entries")
        if not np.allclose(W, W.T, atol=1e-10):
            raise ControllerError(f"weight {name} must be symmetric")
        low = float(np.linalg.eigvalsh(W).min())
        if (strict and low <= 0) or (not strict and low < -1e-10):
            kind = "positive definite" if strict else "positive semidefinite"
            raise ControllerError(f"weight {name} must be {kind}; its smallest eigenvalue is {low:.3g}")


def unreachable_modes(A: np.ndarray, B: np.ndarray, tol: float = 1e-8) -> list[complex]:
    """Eigenvalues of A on or outside the unit circle that B cannot reach (PBH test)."""
    n = A.shape[0]
    bad = []
    for lam in np.linalg.eigvals(A):
        if abs(lam) >= 1.0 - 1e-9:
            M = np.hstack([A - lam * np.eye(n), B])
            if np.linalg.matrix_rank(M, tol=tol * max(1.0, np.abs(M).max())) < n:
                bad.append(complex(lam))
    return bad


def check_stabilisable(A: np.ndarray, B: np.ndarray, hint: str = "") -> None:
    """Raise :class:`ControllerError` if (A, B) is not stabilisable, saying why."""
    bad = unreachable_modes(A, B)
    if bad:
        n, m = B.shape
        shown = ", ".join(f"{abs(z):.3f}" for z in bad[:4])
        raise ControllerError(
            f"(A, B) is not stabilisable: {len(bad)} mode(s) of A with |lambda| >= 1 (|lambda| = {shown}) "
            f"cannot be reached by the {m} input(s) for {n} error coordinate(s)." + (f" {hint}" if hint else "")
        )


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, hint: str = "") -> tuple[np.ndarray, ...]:
    """Discrete LQR gain: ``K, S, E = dlqr(A, B, Q, R)`` with ``u = -K e``.

    Parameters
    ----------
    A : ndarray
        ``(n, n)`` error dynamics.
    B : ndarray
        ``(n, m)`` input matrix.
    Q, R : ndarray
        Weights (checked: symmetric, Q PSD, R PD).
    hint : str
        Appended to the error when (A, B) is not stabilisable (what to change).

    Returns
    -------
    K : ndarray
        ``(m, n)`` gain.
    S : ndarray
        ``(n, n)`` Riccati solution; the optimal cost from ``e0`` is ``e0' S e0``.
    E : ndarray
        Closed-loop eigenvalues.
    """
    A, B = np.asarray(A, float), np.asarray(B, float)
    n, m = B.shape
    if A.shape != (n, n):
        raise ControllerError(f"A must be ({n}, {n}) to match B {B.shape}, got {A.shape}")
    check_weights(np.asarray(Q, float), np.asarray(R, float), n, m)
    check_stabilisable(A, B, hint)
    try:
        K, S, E = control.dlqr(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ControllerError(f"the Riccati equation has no stabilising solution here ({exc}). {hint}") from exc
    return np.asarray(K), np.asarray(S), np.asarray(E)


def riccati_step(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray) -> np.ndarray:
    r"""One step of the Riccati recursion, :math:`S^+ = Q + A^T S A - A^T S B (R + B^T S B)^{-1} B^T S A`."""
    SB = S @ B
    SA = S @ A
    return Q + A.T @ SA - SA.T @ B @ solve(R + B.T @ SB, SB.T @ A)


def gain_from(A: np.ndarray, B: np.ndarray, R: np.ndarray, S: np.ndarray) -> np.ndarray:
    """The LQR gain ``K = (R + B' S B)^{-1} B' S A`` for a given cost-to-go ``S``."""
    SB = S @ B
    return solve(R + B.T @ SB, SB.T @ A)


@dataclass
class GainCache:
    """Keep the LQR gain current as the linearisation moves, at a chosen cost.

    ``mode``:

    * ``"exact"``: ``dlqr`` on every call;
    * ``"cached"``: ``dlqr`` only when ``||A - A_0|| + ||B - B_0||`` relative to
      ``||A_0|| + ||B_0||`` exceeds ``tolerance`` (A_0, B_0: the matrices of the cached
      gain) or after ``max_age`` calls; in between the cached gain is used as it is;
    * ``"riccati"``: one step of the Riccati recursion per call from the previous
      solution, for the current (A, B) (the recursion converges to the new Riccati
      solution while the linearisation moves slowly); ``dlqr`` at the start, every
      ``max_age`` calls, and whenever the step does not stay finite and symmetric PSD.
    """

    Q: np.ndarray
    R: np.ndarray
    tolerance: float = 0.05
    max_age: int = 50
    hint: str = ""
    mode: str = "cached"
    recomputes: int = 0
    """dlqr calls so far."""
    fresh: bool = False
    """Whether the last :meth:`gain` call ran dlqr."""
    _A: np.ndarray | None = field(default=None, repr=False)
    _B: np.ndarray | None = field(default=None, repr=False)
    _K: np.ndarray | None = field(default=None, repr=False)
    _S: np.ndarray | None = field(default=None, repr=False)
    _age: int = 0

    def __post_init__(self) -> None:
        if self.mode not in ("exact", "cached", "riccati"):
            raise ControllerError(f"gain update mode must be exact, cached or riccati, got {self.mode!r}")

    def gain(self, A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(K, S)`` for the current linearisation."""
        self.fresh = self._K is None or self._age >= self.max_age or self.mode == "exact"
        if not self.fresh and self.mode == "cached":
            self.fresh = self._moved(A, B)
        if not self.fresh and self.mode == "riccati":
            assert self._S is not None
            S = riccati_step(A, B, self.Q, self.R, self._S)
            S = 0.5 * (S + S.T)
            if np.all(np.isfinite(S)):
                self._K, self._S, self._A, self._B = gain_from(A, B, self.R, S), S, A.copy(), B.copy()
            else:
                self.fresh = True
        if self.fresh:
            self._K, self._S, _ = dlqr(A, B, self.Q, self.R, self.hint)
            self._A, self._B, self._age = A.copy(), B.copy(), 0
            self.recomputes += 1
        self._age += 1
        assert self._K is not None and self._S is not None
        return self._K, self._S

    @property
    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)`` the current gain was computed for."""
        if self._A is None or self._B is None:
            raise ControllerError("no gain computed yet")
        return self._A, self._B

    def _moved(self, A: np.ndarray, B: np.ndarray) -> bool:
        if self.tolerance <= 0 or self._A is None or self._B is None:
            return True
        return moved(A, B, self._A, self._B, self.tolerance)

    def reset(self) -> None:
        """Forget the cached gain."""
        self._K = self._S = self._A = self._B = None
        self._age = 0


def moved(A: np.ndarray, B: np.ndarray, A0: np.ndarray, B0: np.ndarray, tolerance: float) -> bool:
    """Whether (A, B) differs from (A0, B0) by more than ``tolerance`` relative to (A0, B0)."""
    change = np.linalg.norm(A - A0) + np.linalg.norm(B - B0)
    return bool(change > tolerance * (np.linalg.norm(A0) + np.linalg.norm(B0)))


def saturate(
    du: np.ndarray,
    base: np.ndarray,
    du_bounds: tuple[np.ndarray, np.ndarray],
    u_bounds: tuple[np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """Clip an increment to its bounds and the resulting action ``base + du`` to the actuator range.

    Returns the clipped increment and a boolean mask of the inputs that were clipped.
    Non-finite entries become 0 before clipping (and count as clipped), so the result is
    always finite; ``base + du`` is inside ``u_bounds`` up to rounding (clip the final
    action once more to be exact).
    """
    finite = np.isfinite(du)
    raw = np.where(finite, du, 0.0)
    out = np.clip(np.clip(raw, du_bounds[0], du_bounds[1]), u_bounds[0] - base, u_bounds[1] - base)
    return out, ~finite | (out != raw)
