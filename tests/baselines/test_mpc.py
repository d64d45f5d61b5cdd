import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dimctrl.baselines.lqr import dlqr, saturate
from dimctrl.baselines.mpc import IncrementalMPC, MPCConfig
from dimctrl.baselines.mpc_reference import ReferenceMPC

N, M = 5, 2
RNG = np.random.default_rng(0)
A = np.eye(N) + 0.05 * RNG.normal(size=(N, N))
A /= max(abs(np.linalg.eigvals(A)))
B = 0.4 * RNG.normal(size=(N, M))
Q, R = np.eye(N), 0.1 * np.eye(M)
K, S, _ = dlqr(A, B, Q, R)
U = (-np.ones(M), np.ones(M))


def _mpc(du=0.2, horizon=10, **kw):
    return IncrementalMPC(N, M, Q, R, (-du * np.ones(M), du * np.ones(M)), U, MPCConfig(horizon=horizon, **kw))


def test_without_active_constraints_mpc_equals_lqr():
    mpc = IncrementalMPC(N, M, Q, R, (-1e3 * np.ones(M), 1e3 * np.ones(M)), (-1e4 * np.ones(M), 1e4 * np.ones(M)),
                         MPCConfig(horizon=8, eps=1e-7))  # fmt: skip
    for e0 in RNG.normal(size=(5, N)):
        result = mpc.solve(A, B, e0, np.zeros(N), np.zeros(M), S)
        assert result.solved
        np.testing.assert_allclose(result.du, -K @ e0, atol=1e-4)


@pytest.mark.parametrize("soft", [(), (0, 2)])
def test_with_active_constraints_mpc_equals_cvxpy(soft):
    mpc = _mpc(du=0.1, horizon=12, soft_coords=soft, e_max=0.2, eps=1e-6, time_limit=0.2)
    ref = ReferenceMPC(mpc)
    active = 0
    for e0, base in zip(RNG.normal(size=(4, N)), RNG.uniform(-0.9, 0.9, size=(4, M)), strict=True):
        d = 0.02 * RNG.normal(size=N)
        result = mpc.solve(A, B, e0, d, base, S)
        expected = ref.solve(A, B, e0, d, base, S, solver="CLARABEL")
        assert result.solved
        np.testing.assert_allclose(result.du, expected, atol=2e-3)
        active += int(np.any(np.abs(np.abs(expected) - 0.1) < 1e-6))
    assert active > 0  # the increment bounds were really active in some cases


def test_infeasible_problem_is_reported_and_the_fallback_is_inside_the_bounds():
    mpc = _mpc(du=0.05)
    base = np.array([-1.5, 0.0])  # outside the range by more than one increment can repair
    result = mpc.solve(A, B, np.ones(N), np.zeros(N), base, S)
    assert not result.solved and "infeasible" in result.status
    assert np.all(result.du == 0) and np.all(np.isnan(result.predicted))
    du, _ = saturate(-K @ np.ones(N), np.clip(base, *U), (-0.05, 0.05), U)
    assert np.all(np.abs(du) <= 0.05) and np.all(np.abs(np.clip(base, *U) + du) <= 1 + 1e-12)


@settings(max_examples=60, deadline=None)
@given(
    e0=st.lists(st.floats(-50, 50), min_size=N, max_size=N),
    d=st.lists(st.floats(-1, 1), min_size=N, max_size=N),
    base=st.lists(st.floats(-1, 1), min_size=M, max_size=M),
    scale=st.floats(0.2, 5.0),
)
def test_mpc_and_lqr_actions_are_finite_and_inside_the_bounds(e0, d, base, scale):
    mpc = _mpc(du=0.3)
    e0, d, base = np.array(e0), np.array(d), np.array(base)
    result = mpc.solve(A * scale**0.1, B * scale, e0, d, base, S)
    for du_raw in (result.du, -K @ e0):
        du, _ = saturate(du_raw, base, (mpc.du_lo, mpc.du_hi), U)
        action = base + du
        assert np.all(np.isfinite(action))
        assert np.all(action >= U[0] - 1e-12) and np.all(action <= U[1] + 1e-12)
        assert np.all(np.abs(du) <= 0.3 + 1e-12)
    if result.solved:  # the solver's own answer respects the bounds to its (relative) tolerance
        slack = 10 * mpc.config.eps * max(1.0, float(np.abs(e0).max()))
        assert np.all(np.abs(result.du) <= 0.3 + slack)
        assert np.all(base + result.du <= 1 + slack) and np.all(base + result.du >= -1 - slack)
