"""The residual controller in closed loop on known linear plants."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dimctrl.baselines.identification import IdentificationConfig
from dimctrl.baselines.mpc import MPCConfig
from dimctrl.baselines.one_step import OneStepConfig
from dimctrl.baselines.testbed import BOUND, START, controller, make_plant, nominal, policy, run
from dimctrl.errors import ControllerError, ObservationError

SETTINGS = [("lqr", "linearized"), ("mpc", "linearized"), ("lqr", "paper"), ("mpc", "paper")]


@pytest.mark.parametrize(("mode", "error_model"), SETTINGS)
def test_nominal_robot_gets_exactly_the_pretrained_action(mode, error_model):
    plant = make_plant()
    exact = OneStepConfig(mode=mode, error_model=error_model, identification=IdentificationConfig(initial_gain=1.0))
    states, actions = run(plant, controller(plant, exact), 100)
    prev = [START, *states[:-1]]
    atol = 1e-9 if mode == "lqr" else 10 * MPCConfig().eps * BOUND  # OSQP: exact to its tolerance
    for s, a in zip(prev, actions, strict=True):
        np.testing.assert_allclose(a, policy(s), atol=atol)
    # With the default cautious start (gain assumed 1.5 before any data) the first action is
    # a_d / 1.5; the residual then removes the error it caused and the pretrained action returns.
    states, actions = run(plant, controller(plant, OneStepConfig(mode=mode, error_model=error_model)), 100)
    prev = [START, *states[:-1]]
    np.testing.assert_allclose(actions[0], policy(START) / 1.5, atol=atol)
    for s, a in zip(prev[60:], actions[60:], strict=True):
        np.testing.assert_allclose(a, policy(s), atol=max(atol, 1e-3))


@pytest.mark.parametrize("gain", [(0.5, 0.5), (2.0, 2.0), (0.5, 2.0)])
@pytest.mark.parametrize(("mode", "error_model"), SETTINGS[:3])
def test_gain_is_identified_and_the_loop_then_matches_the_nominal_one(gain, mode, error_model):
    plant = make_plant(gain)
    ctrl = controller(plant, OneStepConfig(mode=mode, error_model=error_model))
    states, _ = run(plant, ctrl, 300)
    assert ctrl.diagnostics is not None and ctrl.diagnostics.gain is not None
    np.testing.assert_allclose(ctrl.diagnostics.gain, gain, rtol=0.05)
    # From here on, the real robot with the controller follows the nominal robot with the policy.
    s = states[-1]
    real, _ = run(plant, ctrl, 200, s=s)
    ideal = nominal(plant, s, 200)
    deviation = np.abs(real[:, :4] - ideal[:, :4]).max()
    assert deviation < 0.02 * np.abs(ideal[:, :4]).max()
    # Without it the pretrained policy alone deviates several times more (the test can fail).
    alone = controller(plant, OneStepConfig(mode="none", identification=IdentificationConfig(mode="off")))
    alone.reset(s)
    off, _ = run(plant, alone, 200, s=s)
    assert np.abs(off[:, :4] - ideal[:, :4]).max() > 5 * deviation


@pytest.mark.parametrize(("mode", "error_model"), SETTINGS)
@pytest.mark.parametrize("disturbance", [False, True])
def test_error_feedback_rejects_a_drift_the_gain_cannot_explain(mode, error_model, disturbance):
    plant = make_plant((0.5, 0.5), drift=0.01)
    ideal = nominal(plant, START, 600)

    def deviation(config):
        states, _ = run(plant, controller(plant, config), 600)
        return np.abs(states[-200:, :4] - ideal[-200:, :4]).mean()

    # The test bed's drift is within the inputs' reach: ask the linearized model to cancel it.
    config = OneStepConfig(mode=mode, error_model=error_model, disturbance=disturbance, cancel_drift=True)
    with_residual = deviation(config)
    gain_only = deviation(OneStepConfig(mode="none"))
    assert with_residual < gain_only / 5
    if error_model == "linearized" and not disturbance:  # the default leaves the drift to the policy
        assert deviation(OneStepConfig(mode=mode)) > 10 * with_residual


def test_full_rls_correction_also_converges():
    plant = make_plant((0.5, 2.0))
    ctrl = controller(plant, OneStepConfig(identification=IdentificationConfig(mode="rls")))
    states, _ = run(plant, ctrl, 400)
    ideal = nominal(plant, states[-1], 100)
    real, _ = run(plant, ctrl, 100, s=states[-1])
    assert np.abs(real[:, :4] - ideal[:, :4]).max() < 0.02 * np.abs(ideal[:, :4]).max()


@pytest.mark.parametrize(("mode", "error_model"), SETTINGS[:3])
def test_wrong_signed_robot_is_caught_and_stays_bounded(mode, error_model):
    # A robot that stays stable under the flipped policy, so "bounded" is a fair demand.
    plant = make_plant((-1.0, -1.0), spring=6.0, damping=4.0)
    ctrl = controller(plant, OneStepConfig(mode=mode, error_model=error_model))
    states, actions = run(plant, ctrl, 600)
    alone = controller(plant, OneStepConfig(mode="none", identification=IdentificationConfig(mode="off")))
    reference, _ = run(plant, alone, 600)
    d = ctrl.diagnostics
    assert d is not None and d.gain is not None
    assert np.all(np.isfinite(states)) and np.all(np.abs(actions) <= BOUND)
    assert np.abs(states).max() < 2.0 * np.abs(reference).max()
    assert d.identification_resets > 0 or d.counts["supervisor_trips"] > 0
    assert np.all((d.gain >= 0.2 - 1e-12) & (d.gain <= 5.0 + 1e-12))


def test_mpc_that_does_not_solve_falls_back_to_saturated_lqr():
    plant = make_plant((0.5, 0.5), drift=0.01)
    cfg = OneStepConfig(mode="mpc", mpc=MPCConfig(horizon=10, max_iter=1))
    ctrl = controller(plant, cfg)
    _, actions = run(plant, ctrl, 50)
    d = ctrl.diagnostics
    assert d is not None and d.fallback and d.status != "solved" and d.counts["fallbacks"] > 0
    assert np.all(np.isfinite(actions)) and np.all(np.abs(actions) <= BOUND)


def test_soft_state_bounds_in_the_controller():
    plant = make_plant((0.5, 0.5), drift=0.01)
    soft = MPCConfig(horizon=10, soft_coords=(0,), e_max=0.05, time_limit=1.0)  # not a timing test: no timeouts
    with pytest.raises(ControllerError, match="soft state bounds"):
        controller(plant, OneStepConfig(mode="mpc", mpc=soft)).reset(START)
    ctrl = controller(plant, OneStepConfig(mode="mpc", error_model="paper", mpc=soft))
    states, actions = run(plant, ctrl, 100)
    assert ctrl.diagnostics is not None and ctrl.diagnostics.counts["fallbacks"] == 0
    assert np.all(np.isfinite(states)) and np.all(np.abs(actions) <= BOUND)


def test_unstabilisable_configuration_is_rejected_with_the_reason():
    plant = make_plant()
    ctrl = controller(plant, OneStepConfig(error_model="paper", coords=(0, 1, 2)))
    with pytest.raises(ControllerError, match=r"not stabilisable.*at most m = 2"):
        ctrl.reset(START)
    # Re-syncing less often makes A matter: the oscillator's modes cannot be reached.
    ctrl = controller(plant, OneStepConfig(error_model="linearized", resync_every=5))
    with pytest.raises(ControllerError, match="not stabilisable"):
        ctrl.reset(START)


@pytest.mark.parametrize(
    ("obs", "message"),
    [
        (np.zeros(5), "shape"),
        (np.full(6, np.nan), "non-finite"),
        (np.zeros((2, 6)), "one observation"),
        ("hello", "expects a numeric array, got str"),
        (np.zeros(6, dtype=complex) + 1j, "expects real numbers, got a complex array"),
        (np.full(6, 1e300), "beyond float32 range"),
    ],
    ids=["shape", "nan", "batch", "text", "complex", "huge"],
)
def test_bad_observations_are_refused(obs, message):
    ctrl = controller(make_plant(), OneStepConfig())
    ctrl.reset(START)
    with pytest.raises((ObservationError, ControllerError), match=message):
        ctrl.compute(obs)


def test_bad_configuration_is_refused():
    plant = make_plant()
    with pytest.raises(ControllerError, match="reset"):
        controller(plant, OneStepConfig()).compute(START)
    with pytest.raises(ControllerError, match="error_weight"):
        controller(plant, OneStepConfig(error_weight=(1.0, -1.0, 1.0, 1.0, 1.0, 1.0))).reset(START)
    with pytest.raises(ValueError, match="input_weight"):
        OneStepConfig(input_weight=0.0)
    with pytest.raises(ValueError, match="mode"):
        OneStepConfig(mode="pid")


@settings(max_examples=40, deadline=None)
@given(
    state=st.lists(st.floats(-50, 50), min_size=6, max_size=6),
    gain=st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
    mode=st.sampled_from(SETTINGS),
)
def test_output_is_always_finite_and_inside_the_actuator_range(state, gain, mode):
    plant = make_plant(gain, drift=0.05)
    ctrl = controller(plant, OneStepConfig(mode=mode[0], error_model=mode[1]))
    s = np.asarray(state)
    ctrl.reset(s)
    for _ in range(15):
        a = ctrl.compute(s)
        assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= BOUND)
        s = np.clip(plant.step(s, a), -1e6, 1e6)


@pytest.mark.parametrize("mode", ["lqr", "mpc"])
def test_ten_thousand_steps_do_not_grow_memory(mode):
    plant = make_plant((0.5, 2.0), drift=0.01)
    ctrl = controller(plant, OneStepConfig(mode=mode, mpc=MPCConfig(horizon=10)))
    s = START.copy()
    ctrl.reset(s)

    def loop(steps, s):
        for _ in range(steps):
            s = plant.step(s, ctrl.compute(s))
        return s

    s = loop(1000, s)  # warm: solver set up, caches filled
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    s = loop(9000, s)
    growth = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert ctrl.diagnostics is not None and ctrl.diagnostics.counts["steps"] == 10_000
    assert growth < 64 * 1024, f"memory grew by {growth} bytes over 9000 steps"


def test_reduced_error_model_has_the_same_optimum_as_the_augmented_one():
    # With a one-step reference, x = [e; z] with e+ = B (z + du) (+ what B cannot reach) and
    # z+ = z + du; the reduced model x = W z, W'W = B'QB + q I, must give the same LQR action.
    from dimctrl.baselines.lqr import dlqr

    rng = np.random.default_rng(0)
    n, m, q_rho = 6, 2, 0.1
    B = rng.normal(size=(n, m))
    Qe, R = np.diag(rng.uniform(0.5, 2.0, n)), np.eye(m)
    A_aug = np.block([[np.zeros((n, n)), B], [np.zeros((m, n)), np.eye(m)]])
    B_aug = np.vstack([B, np.eye(m)])
    K_aug, _, _ = dlqr(A_aug, B_aug, np.block([[Qe, np.zeros((n, m))], [np.zeros((m, n)), q_rho * np.eye(m)]]), R)
    W = np.linalg.cholesky(B.T @ Qe @ B + q_rho * np.eye(m)).T
    K_red, _, _ = dlqr(np.eye(m), W, np.eye(m), R)
    z = rng.normal(size=m)
    np.testing.assert_allclose(-K_red @ (W @ z), -K_aug @ np.concatenate([B @ z, z]), rtol=1e-6)


@pytest.mark.parametrize("mode", ["lqr", "mpc"])
def test_the_artifact_controller_stays_finite_and_in_range_near_the_float32_limit(mode):
    import copy
    import pickle

    from dimctrl.baselines.one_step import OneStepController
    from dimctrl.envs import make_env

    ctrl = OneStepController.from_artifact("dim-sac-InvertedPendulum-v5", mode=mode)
    env = make_env("InvertedPendulum-v5", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    for seen in (obs, np.full(4, 3e38), np.full(4, -3e38), obs):
        a = ctrl.compute(seen)
        assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 3.0), (seen, a)
    for attempt in (pickle.dumps, copy.deepcopy):
        with pytest.raises(TypeError, match="cannot be pickled or copied"):
            attempt(ctrl)
