"""The recursive identification's normal equations and prior (:mod:`dimctrl.estimators.physics_id`)."""

import numpy as np
import pytest

from dimctrl.estimators.physics_id import PhysicsConfig, PhysicsIdentifier
from dimctrl.robot.physics import Parameter


def _identifier(p: int, **config) -> PhysicsIdentifier:
    params = [Parameter(f"actuator_gear[{i}]", "actuator_gear", (i,)) for i in range(p)]
    return PhysicsIdentifier(params, PhysicsConfig(**config))


@pytest.mark.parametrize("forgetting", [0.999, 0.98, 1.0])
@pytest.mark.parametrize("k", [1, 5, 200])
def test_the_prior_weighs_one_steps_information_at_any_age(forgetting, k):
    # k identical steps that read the log-scale as 0.5: with a prior of one step's information
    # the estimate is k_eff / (k_eff + 1) of the reading, k_eff the forgetting's effective steps.
    ident = _identifier(1, forgetting=forgetting, prior_weight=1.0, gate=1e9)
    jacobian = np.array([[2.0], [1.0]])
    for _ in range(k):
        residual = jacobian @ (np.array([0.5]) - ident.theta)  # the error of the estimate, linear
        ident.update(residual, jacobian, jacobian @ np.array([0.5]))
    k_eff = k if forgetting == 1.0 else (1 - forgetting**k) / (1 - forgetting)
    np.testing.assert_allclose(ident.theta, [0.5 * k_eff / (k_eff + 1)], rtol=1e-9)


def test_the_prior_holds_a_direction_the_data_cannot_tell_from_the_first_step():
    # Two parameters the data see only as their sum (a gear and a mass on one cart): the data
    # place the sum; the prior splits it evenly instead of leaving the split to rounding.
    ident = _identifier(2, prior_weight=1.0, gate=1e9)
    jacobian = np.array([[1.0, 1.0]])
    for _ in range(3):
        ident.update(jacobian @ (np.array([0.3, 0.3]) - ident.theta), jacobian, jacobian @ np.array([0.3, 0.3]))
    assert abs(ident.theta[0] - ident.theta[1]) < 1e-9
    assert 0.2 < ident.theta.sum() < 0.6  # the sum near the reading 0.6, pulled a little towards 0


def test_the_effective_steps_survive_a_saved_state():
    ident = _identifier(1, gate=1e9)
    jacobian = np.array([[1.0]])
    for _ in range(4):
        ident.update(jacobian @ (np.array([0.2]) - ident.theta), jacobian, jacobian @ np.array([0.2]))
    copy = _identifier(1, gate=1e9)
    copy.load_state_dict(ident.state_dict())
    old = {k: v for k, v in ident.state_dict().items() if k != "steps"}  # saved before the count was kept
    older = _identifier(1, gate=1e9)
    older.load_state_dict(old)
    for other in (copy, older):
        other.update(jacobian @ (np.array([0.2]) - other.theta), jacobian, jacobian @ np.array([0.2]))
    ident.update(jacobian @ (np.array([0.2]) - ident.theta), jacobian, jacobian @ np.array([0.2]))
    np.testing.assert_allclose(copy.theta, ident.theta, rtol=1e-12)
    np.testing.assert_allclose(older.theta, ident.theta, rtol=1e-9)


def test_a_bad_effective_step_count_is_refused():
    ident = _identifier(1)
    state = ident.state_dict()
    with pytest.raises(ValueError, match="'steps' must be finite"):
        ident.load_state_dict({**state, "steps": -1.0})


def _linear(**config) -> PhysicsIdentifier:
    params = [Parameter("actuator_gear[0]", "actuator_gear", (0,))]
    return PhysicsIdentifier(params, PhysicsConfig(**config), linear=True)


def test_a_gear_trusted_after_its_first_step_stays_trusted_on_a_consistent_second():
    # Gear 2 read from one step; the second step's input is a tenth of the first's, so its own
    # nominal error is small beside the first's. Judged with the first step at its error before
    # the fit (the nominal one), the window would distrust the estimate on step two.
    ident = _linear(gate=1e9, prior_weight=0.01)
    for push in (1.0, 0.1):
        jacobian = np.array([[push], [0.5 * push]])  # a step is affine in a gear
        truth = jacobian @ np.array([2.0])
        ident.update(truth - jacobian @ ident.theta, jacobian, truth - jacobian @ np.ones(1))
        assert ident.trusted, push
    np.testing.assert_allclose(ident.theta, [2.0], rtol=0.01)


@pytest.mark.parametrize("judged", [False, True])
def test_with_noisy_sensors_trust_is_judged_against_the_raw_measurement(judged):
    # A nominal robot (each step's prediction 0 with the nominal parameters, J @ theta at the
    # estimate) seen through a filter that leans on an estimate: the filtered states read a
    # log-scale of 0.4 and the estimate explains them; the raw measurements, the nominal
    # steps plus noise, it explains worse than the nominal parameters do.
    rng = np.random.default_rng(0)
    ident = _identifier(1, gate=1e9, window=10, trust_cap=3.0)
    jacobian = np.array([[1.0], [0.5]])
    trusted = []
    for _ in range(30):
        filtered = jacobian @ np.array([0.4])
        raw = 0.3 * rng.standard_normal(2)
        pair = (raw - jacobian @ ident.theta, raw) if judged else None
        ident.update(filtered - jacobian @ ident.theta, jacobian, filtered, judged=pair)
        trusted.append(ident.trusted)
    assert ident.theta[0] > 0.3  # it learns from the filtered states either way
    # Judged by the raw measurements: untrusted once the window is full (before, a step or two
    # of noise can favour either side).
    assert (sum(trusted[10:]) == 0) if judged else all(trusted[1:])


@pytest.mark.parametrize("revert", [True, False])
def test_a_change_within_an_episode_is_undone_at_the_next_start_only_where_asked(revert):
    # 40 steps that read the log-scale 0.3, then a change to -1.2 (detected at once); at the next
    # episode's start the estimate is the one from before the change (revert), or the new one.
    ident = _identifier(1, gate=1e9, change_ratio=10.0, revert_changes=revert)
    jacobian = np.array([[1.0]])

    def step(truth: float) -> None:
        ident.update(jacobian @ (np.array([truth]) - ident.theta), jacobian, jacobian @ np.array([truth]))

    for _ in range(40):
        step(0.3)
    before = ident.theta.copy()
    for _ in range(40):
        step(-1.2)
    assert ident.changes >= 1 and ident.theta[0] < -1.0
    assert ident.begin_episode() is revert
    np.testing.assert_allclose(ident.theta, before if revert else [-1.2], atol=0.05)
    assert ident.begin_episode() is False  # once: no change since


@pytest.mark.parametrize("history", [3, 25, 100])
def test_a_change_in_a_fresh_robots_first_steps_is_detected_before_the_window_fills(history):
    # Five steps of a nominal robot (both errors a little noise, the estimate nominal), then a
    # change to the log-scale 1.5. With a short history the test runs at the sixth step and
    # sees it; with the full window (25, or more, which counts as the window) nothing is
    # detected for the next 20 steps, and the estimate is fitted to both robots at once.
    rng = np.random.default_rng(0)
    ident = _identifier(1, gate=1e9, change_ratio=10.0, change_history=history, window=25)
    jacobian = np.array([[1.0]])
    for k in range(25):
        truth = 0.0 if k < 5 else 1.5
        noise = 1e-3 * rng.standard_normal(1)
        ident.update(
            jacobian @ (np.array([truth]) - ident.theta) + noise, jacobian, jacobian @ np.array([truth]) + noise
        )
        if k == 5:
            assert ident.changes == (1 if history == 3 else 0)
    assert ident.changes == (1 if history == 3 else 0)


def test_a_change_history_of_zero_is_refused():
    with pytest.raises(ValueError, match="change_history >= 1"):
        PhysicsConfig(change_history=0)


@pytest.mark.parametrize("back", [True, False])
def test_an_estimate_kept_from_an_earlier_episode_earns_trust_again_on_the_new_ones_steps(back):
    # 40 steps of a robot at log-scale 0.5 earn the estimate trust. With retrust the next
    # episode starts from it untrusted (the nominal parameters predict); its first step trusts
    # it again where the robot is as it was, not where it is nominal again (back).
    jacobian = np.array([[1.0]])
    kept, retrusted = _identifier(1, gate=1e9), _identifier(1, gate=1e9, retrust=True)
    for ident in (kept, retrusted):
        for _ in range(40):
            ident.update(jacobian @ (np.array([0.5]) - ident.theta), jacobian, jacobian @ np.array([0.5]))
        assert ident.trusted
        assert ident.begin_episode() is False  # nothing to revert
    estimate = retrusted.theta.copy()
    assert kept.trusted and len(kept.window) > 0  # without retrust: the last episode's verdict
    assert not retrusted.trusted and retrusted.window == []
    np.testing.assert_allclose(retrusted.used_scales, [1.0])
    truth = 0.0 if back else 0.5
    retrusted.update(jacobian @ (np.array([truth]) - retrusted.theta), jacobian, jacobian @ np.array([truth]))
    assert retrusted.trusted is (not back)
    np.testing.assert_allclose(retrusted.theta, estimate, atol=0.05)  # the estimate itself was kept


def test_dry_friction_is_identified_from_zero_on_a_moving_arm():
    # Reacher's nominal joints have no friction loss; the robot's have 20 N m (a tenth of the
    # motors' peak torque). From transitions of the moving arm (sliding joints, where dry
    # friction acts as a torque against the motion) the additive parameter moves off zero and
    # predicts far better than the nominal model.
    from dimctrl.robot.physics import PhysicalModel, parameters_of
    from dimctrl.robot.simulator import BatchSimulator

    nominal, real, predictor = (BatchSimulator("Reacher-v5") for _ in range(3))
    real.model.dof_frictionloss[:2] = 20.0
    params = parameters_of(predictor.model, ("actuator_gear", "joint_frictionloss"), True, ("joint_frictionloss",))
    assert [p.name for p in params] == ["actuator_gear[#0]", "actuator_gear[#1]", "joint_frictionloss+[*]"]
    physical = PhysicalModel(predictor.model, params)
    ident = PhysicsIdentifier(params, PhysicsConfig(additive=("joint_frictionloss",)))
    rng = np.random.default_rng(0)
    weight = np.ones(nominal.state_dim)

    def transition():
        q = np.concatenate([rng.uniform(-np.pi, np.pi, 2), rng.uniform(-0.2, 0.2, 2)])
        x = np.concatenate([q, rng.choice([-1, 1], 2) * rng.uniform(2.0, 6.0, 2), np.zeros(2)])
        a = rng.uniform(-1, 1, (1, 2))
        return x, a, real.step(x, a)[0]

    for _ in range(200):
        x, a, nxt = transition()
        ident.observe(predictor, physical, x, a, nxt, weight, nominal.step(x, a)[0])
    assert ident.trusted
    np.testing.assert_allclose(ident.scales[2], 2.0, atol=0.05)  # 20 N m added: the reference's one unit
    np.testing.assert_allclose(ident.scales[:2], 1.0, atol=0.01)  # not taken for a weaker motor
    errors = np.zeros(2)
    for _ in range(50):
        x, a, nxt = transition()
        errors += [np.sum((predictor.step(x, a)[0] - nxt) ** 2), np.sum((nominal.step(x, a)[0] - nxt) ** 2)]
    assert errors[0] < 0.01 * errors[1]


@pytest.mark.parametrize("env_id", ["Reacher-v5", "Hopper-v5"])
def test_half_the_probes_on_a_twin_identify_as_the_probes_in_order(env_id):
    # The twin's half steps the same parameters on its own model copy (and MjData) on the helper
    # thread. Where nothing touches the steps are the same to the bit; through Hopper's contacts
    # its own constraint solver's warm start moves the steps at the solver's tolerance only.
    from concurrent.futures import ThreadPoolExecutor

    from dimctrl.estimators.physics_id import ProbeTwin
    from dimctrl.robot.physics import PhysicalModel, parameters_of
    from dimctrl.robot.simulator import BatchSimulator

    real, nominal = BatchSimulator(env_id), BatchSimulator(env_id)
    real.model.actuator_gear[:, 0] *= 0.6
    real.model.dof_damping[:] += 0.5
    runs = []
    with ThreadPoolExecutor(1) as pool:
        for use_twin in (False, True):
            predictor, twin_sim = BatchSimulator(env_id), BatchSimulator(env_id)
            params = parameters_of(predictor.model, ("actuator_gear", "joint_damping", "body_mass"), True)
            physical = PhysicalModel(predictor.model, params)
            twin = ProbeTwin(twin_sim, PhysicalModel(twin_sim.model, params), executor=pool) if use_twin else None
            ident = PhysicsIdentifier(params, PhysicsConfig())
            rng = np.random.default_rng(0)
            x = np.concatenate([real.model.qpos0, np.zeros(real.nv + real.na)])
            for _ in range(60):
                a = rng.uniform(-1, 1, real.action_dim)
                nxt = real.step_one(x, a)
                ident.observe(predictor, physical, x, a, nxt, np.ones(len(x)), nominal.step_one(x, a), twin=twin)
                x = nxt
            runs.append(ident.scales)
    assert len(params) >= 3 and not np.allclose(runs[0], 1.0)  # it identified something, both ways
    if env_id == "Reacher-v5":
        np.testing.assert_array_equal(runs[1], runs[0])
    else:
        np.testing.assert_allclose(runs[1], runs[0], rtol=1e-8)
