"""The horizon MPC's matrices held from one solve to the next."""

from __future__ import annotations

import numpy as np

from dimctrl.controllers.solvers import HorizonMPC


def _problem(seed, n=4, m=2, H=6):
    rng = np.random.default_rng(seed)
    A = [np.eye(n) + 0.1 * rng.normal(size=(n, n))] * H  # held over the horizon, as the controller's
    B = [rng.normal(size=(n, m))] * H
    F = [0.3 * rng.normal(size=(m, n))] * H
    return A, B, F, np.diag(rng.uniform(0.5, 2.0, n)), 0.1 * np.eye(m)


def _solver(H, m):
    return HorizonMPC(H, m, -np.ones(m), np.ones(m), slew=np.full(m, 0.5), eps=1e-9, max_iter=100000, time_limit=10.0)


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
