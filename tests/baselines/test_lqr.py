import control
import numpy as np
import pytest

from dimctrl.baselines.lqr import GainCache, dlqr, saturate, unreachable_modes
from dimctrl.errors import ControllerError


def _system(n=4, m=2, seed=0):
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    return A, B, np.diag(rng.uniform(0.5, 2, n)), np.diag(rng.uniform(0.1, 1, m))


def test_gain_equals_python_control_and_cost_equals_riccati_value():
    A, B, Q, R = _system()
    K, S, E = dlqr(A, B, Q, R)
    K_ref, S_ref, _ = control.dlqr(A, B, Q, R)
    np.testing.assert_allclose(S, S_ref)
    np.testing.assert_allclose(K, K_ref)
    assert np.all(np.abs(E) < 1)
    e = np.array([1.0, -0.5, 0.3, 0.2])
    expected = e @ S @ e
    cost = 0.0
    for _ in range(2000):
        u = -K @ e
        cost += e @ Q @ e + u @ R @ u
        e = A @ e + B @ u
    assert cost == pytest.approx(expected, rel=1e-9)


def test_identity_error_model_with_more_coordinates_than_inputs_is_refused():
    n, m = 10, 3
    B = np.random.default_rng(0).normal(size=(n, m))
    assert len(unreachable_modes(np.eye(n), B)) == n
    with pytest.raises(
        ControllerError, match=r"not stabilisable.*3 input\(s\) for 10 error coordinate\(s\).*at most 3"
    ):
        dlqr(np.eye(n), B, np.eye(n), np.eye(m), hint="Control at most 3 coordinates.")
    K, _, _ = dlqr(np.eye(m), B[:m], np.eye(m), np.eye(m))  # square and full rank: fine
    assert K.shape == (m, m)


@pytest.mark.parametrize(
    ("Q", "R", "message"),
    [
        (np.eye(4), -np.eye(2), "R must be positive definite"),
        (np.eye(4), np.zeros((2, 2)), "R must be positive definite"),
        (-np.eye(4), np.eye(2), "Q must be positive semidefinite"),
        (np.triu(np.ones((4, 4))), np.eye(2), "Q must be symmetric"),
        (np.eye(3), np.eye(2), r"Q must be \(4, 4\)"),
        (np.full((4, 4), np.nan), np.eye(2), "NaN"),
    ],
)
def test_bad_weights_are_refused(Q, R, message):
    A, B, _, _ = _system()
    with pytest.raises(ControllerError, match=message):
        dlqr(A, B, Q, R)


def test_gain_cache_recomputes_only_when_the_linearisation_moves():
    A, B, Q, R = _system()
    cache = GainCache(Q, R, tolerance=0.05, max_age=1000)
    K0, _ = cache.gain(A, B)
    K1, _ = cache.gain(A * 1.001, B)
    assert cache.recomputes == 1 and K1 is K0
    cache.gain(A, B * 1.5)
    assert cache.recomputes == 2
    always = GainCache(Q, R, tolerance=0.0)
    always.gain(A, B)
    always.gain(A, B)
    assert always.recomputes == 2


def test_saturation_keeps_the_action_inside_the_range():
    du, hit = saturate(np.array([0.5, np.nan, -0.05]), np.array([0.9, 0.0, 0.0]), (-0.2, 0.2), (-1.0, 1.0))
    np.testing.assert_allclose(du, [0.1, 0.0, -0.05])
    assert hit.tolist() == [True, True, False]
