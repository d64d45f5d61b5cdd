"""The horizon MPC: its matrices held from one solve to the next, its exact paths (the
unconstrained optimum, the active-set method) and OSQP behind them."""

from __future__ import annotations

import numpy as np

from dimctrl.controllers import solvers
from dimctrl.controllers.solvers import HorizonMPC, condense


def _problem(seed, n=4, m=2, H=6):
    rng = np.random.default_rng(seed)
    A = [np.eye(n) + 0.1 * rng.normal(size=(n, n))] * H  # held over the horizon, as the controller's
    B = [rng.normal(size=(n, m))] * H
    F = [0.3 * rng.normal(size=(m, n))] * H
    return A, B, F, np.diag(rng.uniform(0.5, 2.0, n)), 0.1 * np.eye(m)


def _solver(H, m, active_set=False):
    """OSQP at a tight tolerance (behind the exact paths where ``active_set``)."""
    return HorizonMPC(
        H,
        m,
        -np.ones(m),
        np.ones(m),
        slew=np.full(m, 0.5),
        eps=1e-9,
        max_iter=100000,
        time_limit=10.0,
        active_set=active_set,
    )


def test_a_held_linearisation_solves_as_a_new_solver_would():
    A, B, F, Q, R = _problem(0)
    H, n, m = len(A), A[0].shape[0], B[0].shape[1]
    rng = np.random.default_rng(1)
    held = _solver(H, m)
    for _ in range(4):  # the same matrices, new deviations and actions: only the vectors move
        d = [3.0 * rng.normal(size=n) for _ in range(H)]
        actions, previous = rng.uniform(-0.5, 0.5, (H, m)), rng.uniform(-0.5, 0.5, m)
        got = held.solve(A, B, d, Q, R, F, actions, previous)
        want = _solver(H, m).solve(A, B, d, Q, R, F, actions, previous)
        assert got.solved and want.solved
        np.testing.assert_allclose(got.u, want.u, atol=1e-6)
    # New matrices (other objects, other values) are taken up at once, not the held ones.
    A2, B2, F2, _, _ = _problem(2)
    got = held.solve(A2, B2, d, Q, R, F2, actions, previous)
    want = _solver(H, m).solve(A2, B2, d, Q, R, F2, actions, previous)
    np.testing.assert_allclose(got.u, want.u, atol=1e-6)
    assert not np.allclose(got.u, held.solve(A, B, d, Q, R, F, actions, previous).u, atol=1e-3)


def test_where_no_bound_binds_the_unconstrained_optimum_is_returned_without_osqp():
    A, B, F, Q, R = _problem(3)
    H, n, m = len(A), A[0].shape[0], B[0].shape[1]
    rng = np.random.default_rng(3)
    d = [0.01 * rng.normal(size=n) for _ in range(H)]  # small deviations: small residuals
    actions, previous = np.zeros((H, m)), np.zeros(m)
    mpc = _solver(H, m)
    got = mpc.solve(A, B, d, Q, R, F, actions, previous)
    assert got.solved and got.status == "unconstrained" and got.iterations == 0
    # The least-squares optimum of the condensed cost, straight from its normal equations.
    G = condense(A, B)
    w = np.tile(np.diag(Q), H)
    want = np.linalg.solve(G.T @ (w[:, None] * G) + np.kron(np.eye(H), R), -G.T @ (w * np.concatenate(d)))
    np.testing.assert_allclose(got.u.reshape(-1), want, atol=1e-10)


def test_a_bound_that_binds_goes_to_osqp_with_the_matrices_of_its_own_problem():
    # A solve that skipped OSQP must not leave it holding the matrices of an older problem.
    A, B, F, Q, R = _problem(4)
    A2, B2, F2, _, _ = _problem(5)
    H, n, m = len(A), A[0].shape[0], B[0].shape[1]
    rng = np.random.default_rng(4)
    large = [5.0 * rng.normal(size=n) for _ in range(H)]
    small = [0.01 * x for x in large]
    actions, previous = np.zeros((H, m)), np.zeros(m)
    mpc = _solver(H, m)
    first = mpc.solve(A, B, large, Q, R, F, actions, previous)  # OSQP, given A, B, F
    middle = mpc.solve(A2, B2, small, Q, R, F2, actions, previous)  # new matrices, no OSQP
    last = mpc.solve(A2, B2, large, Q, R, F2, actions, previous)  # the new matrices, binding
    assert first.status == "solved" and middle.status == "unconstrained" and last.status == "solved"
    want = _solver(H, m).solve(A2, B2, large, Q, R, F2, actions, previous)
    np.testing.assert_allclose(last.u, want.u, atol=1e-6)
    dx = (condense(A2, B2) @ last.u.reshape(-1)).reshape(H, n)  # delta x_1 .. delta x_H
    applied = actions + last.u + np.vstack([np.zeros((1, m)), dx[:-1] @ F2[0].T])  # the policy's feedback too
    assert np.abs(applied).max() > 1 - 1e-4 and np.abs(applied).max() < 1 + 1e-4  # at the range, within it


def _applied(A, B, F, actions, u):
    """The applied actions of a residual sequence (the policy's feedback on its deviation too)."""
    H, n, m = len(A), A[0].shape[0], B[0].shape[1]
    dx = (condense(A, B) @ u.reshape(-1)).reshape(H, n)  # delta x_1 .. delta x_H
    return actions + u + np.vstack([np.zeros((1, m)), dx[:-1] @ F[0].T])


def _binding(seed):
    """A problem of :func:`_problem` with drifts large enough that its bounds bind, and the
    generator that drew them (for the caller's further draws)."""
    A, B, F, Q, R = _problem(seed)
    rng = np.random.default_rng(seed)
    d = [5.0 * rng.normal(size=A[0].shape[0]) for _ in range(len(A))]
    return A, B, F, Q, R, d, rng


def test_the_active_set_method_finds_the_constrained_optimum_osqp_reaches():
    # Binding problems (range and slew), seeds apart: the exact optimum against OSQP at 1e-9.
    for seed in range(6, 12):
        A, B, F, Q, R, d, rng = _binding(seed)
        H, m = len(A), B[0].shape[1]
        actions, previous = rng.uniform(-0.5, 0.5, (H, m)), rng.uniform(-0.5, 0.5, m)
        got = _solver(H, m, active_set=True).solve(A, B, d, Q, R, F, actions, previous)
        want = _solver(H, m).solve(A, B, d, Q, R, F, actions, previous)
        assert got.status == "active set" and got.solved and want.status == "solved"
        np.testing.assert_allclose(got.u, want.u, atol=1e-6)
        applied = _applied(A, B, F, actions, got.u)
        assert np.abs(applied).max() <= 1 + 1e-7 and np.abs(applied).max() > 1 - 1e-4  # a bound binds, kept
        change = np.diff(np.vstack([previous, applied]), axis=0)
        assert np.abs(change).max() <= 0.5 + 1e-7


def test_where_the_active_set_method_does_not_finish_osqp_solves(monkeypatch):
    A, B, F, Q, R, d, _ = _binding(7)
    H, m = len(A), B[0].shape[1]
    actions, previous = np.zeros((H, m)), np.zeros(m)
    exact = _solver(H, m, active_set=True).solve(A, B, d, Q, R, F, actions, previous)
    assert exact.status == "active set" and exact.iterations > 1
    monkeypatch.setattr(solvers, "ACTIVE_SET_ITERATIONS", 1)
    got = _solver(H, m, active_set=True).solve(A, B, d, Q, R, F, actions, previous)
    assert got.status == "solved" and got.iterations > 0  # OSQP's
    np.testing.assert_allclose(got.u, exact.u, atol=1e-6)


def test_without_a_slew_limit_an_unfinished_active_set_solve_is_left_to_the_fallback(monkeypatch):
    # The box alone: the caller's clamped LQR plan solves what the active-set method did not finish.
    A, B, F, Q, R, d, _ = _binding(8)
    H, m = len(A), B[0].shape[1]
    actions, previous = np.zeros((H, m)), np.zeros(m)
    monkeypatch.setattr(solvers, "ACTIVE_SET_ITERATIONS", 1)
    box = HorizonMPC(H, m, -np.ones(m), np.ones(m), eps=1e-9, max_iter=100000, time_limit=10.0)
    got = box.solve(A, B, d, Q, R, F, actions, previous)
    assert not got.solved and got.status == "active set unfinished" and not np.any(got.u)
    assert box._solver is None  # OSQP never set up
