"""The horizon residual: simulator stepping, solvers, identification, and the controller on MuJoCo."""

from __future__ import annotations

from dataclasses import replace

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dimctrl.controllers.facts import RobotFacts
from dimctrl.controllers.horizon import ResidualConfig, ResidualController
from dimctrl.controllers.solvers import HorizonMPC, condense, feedback_gains, plan_clamped_lqr, plan_lqr
from dimctrl.envs import make_env, mujoco_handles
from dimctrl.errors import ControllerError, ObservationError
from dimctrl.estimators.correction import CorrectionConfig, TwinCorrection
from dimctrl.estimators.physics_id import PhysicsConfig, PhysicsIdentifier
from dimctrl.robot.physics import QUANTITIES, PhysicalModel, parameters_of
from dimctrl.robot.simulator import BatchSimulator

TASKS = ["InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Hopper-v5", "Reacher-v5"]


@pytest.mark.parametrize("env_id", TASKS)
def test_the_batch_simulator_steps_like_the_environment(env_id):
    sim = BatchSimulator(env_id)
    env = make_env(env_id, seed=0)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(60):
        a = rng.uniform(env.action_space.low, env.action_space.high)
        nxt, _, terminated, truncated, _ = env.step(a)
        predicted = sim.obs_of(sim.step(sim.state_of(obs), a[None]))[0]
        keep = np.arange(len(obs)) != 8 if env_id.startswith("InvertedDouble") else slice(None)  # f_c
        worst = max(worst, float(np.abs(predicted - nxt)[keep].max()))
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset()
    # Reacher's fingertip: Gymnasium reports RK4's last-stage kinematics, about 1e-3 m off.
    assert worst < (3e-3 if env_id == "Reacher-v5" else 1e-9)


@pytest.mark.parametrize("env_id", TASKS)
def test_a_one_evaluation_integrator_steps_close_to_the_models_own(env_id):
    exact, fast = BatchSimulator(env_id), BatchSimulator(env_id, integrator="euler")
    assert exact.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4  # the shipped tasks' own
    assert fast.model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    env = make_env(env_id, seed=0)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    gaps, moves = [], []
    for _ in range(40):
        a = rng.uniform(env.action_space.low, env.action_space.high)
        x = exact.state_of(obs[None])[0]
        truth = exact.step_one(x, a)
        gaps.append(np.linalg.norm(fast.step_one(x, a) - truth))
        moves.append(np.linalg.norm(truth - x))
        obs, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            obs, _ = env.reset()
    assert BatchSimulator(env_id, integrator="auto").integrator == ("model" if env_id == "Hopper-v5" else "euler")
    assert 0 < np.median(gaps) < 0.1 * np.median(moves)  # another integrator, a small share of a step


def test_a_euler_copy_steps_with_the_models_own_integrator_within_exactly():
    exact, fast = (
        BatchSimulator("InvertedDoublePendulum-v5"),
        BatchSimulator("InvertedDoublePendulum-v5", integrator="euler"),
    )
    x, a = np.array([0.1, 0.05, -0.1, 0.3, -0.2, 0.4]), np.array([0.5])
    with fast.exactly():
        np.testing.assert_array_equal(fast.step_one(x, a), exact.step_one(x, a))
    assert fast.model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER  # planning in Euler again
    assert not np.array_equal(fast.step_one(x, a), exact.step_one(x, a))
    with pytest.raises(ValueError, match="'identify_integrator'"):
        ResidualConfig(identify_integrator="rk4")


def _read_gear(config: ResidualConfig, strength: float) -> float:
    """The input gain the default controller reads on InvertedDoublePendulum's motor at
    ``strength`` after 40 steps."""
    env = make_env("InvertedDoublePendulum-v5", seed=0)
    env.unwrapped.model.actuator_gear[:, 0] *= strength
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    for _ in range(40):
        obs, _, terminated, _, _ = env.step(ctrl.compute(obs))
        assert not terminated
    return float(ctrl.gain[0])


def test_the_identification_reads_the_motor_in_the_models_own_physics_though_the_copies_plan_in_euler():
    default = ResidualConfig()
    assert default.identify_integrator == "judged"
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=default)
    assert ctrl.model.predictor.cheaper and ctrl.model.identifier.full.fast_probes  # sensitivities in Euler
    hopper = ResidualController.from_artifact("dim-sac-Hopper-v5")
    assert not hopper.model.predictor.cheaper and not hopper.model.identifier.full.fast_probes  # RK4 alike
    # Judged by the copies' Euler steps, part of the integrators' difference reads as a weaker motor.
    assert abs(_read_gear(default, 0.5) - 0.5) < 0.02
    assert abs(_read_gear(replace(default, identify_integrator="same"), 0.5) - 0.5) > 0.03


def test_armature_is_identified_from_zero_by_default_where_nothing_touches():
    def quantities(ctrl: ResidualController) -> dict[str, bool]:
        params = ctrl.model.identifier.full.parameters
        return {p.name: p.reference is not None for p in params}

    idp = quantities(ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5"))
    added = [f"joint_armature+[{j}]" for j in ("slider", "hinge", "hinge2")]  # one amount per joint
    assert [name for name, is_added in idp.items() if is_added] == added
    assert "joint_damping[*]" in idp and "body_mass[*]" in idp  # what the model has, grouped as before
    reacher = quantities(ResidualController.from_artifact("dim-sac-Reacher-v5"))
    # Its arm's joints have armature (a scale), its target's none (no actuator moves them); the
    # motors turn hinges, so dry friction is added there (IDP's cart, a slide, gets none).
    assert "joint_armature[*]" in reacher and [name for name, is_added in reacher.items() if is_added] == [
        "joint_frictionloss+[*]"
    ]
    hopper = quantities(ResidualController.from_artifact("dim-sac-Hopper-v5"))
    assert not any(hopper.values())
    off = ResidualConfig(physics=PhysicsConfig(additive=()))
    none_added = quantities(ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=off))
    assert not any(none_added.values())


def test_a_nominal_robot_behind_noisy_sensors_earns_no_trust_in_a_noise_fitted_estimate():
    # Judged by the filtered states, whose filter leans on the predictor the estimate sets,
    # estimates fitted to the noise were trusted on 18% of these 300 steps (34% on another
    # episode); judged by the raw measurements, on none.
    from dimctrl.scenarios import get_scenario

    ctrl = ResidualController.from_artifact("dim-sac-InvertedPendulum-v5")
    ctrl.set_facts(RobotFacts.of_scenario(get_scenario("ip-noisy"), ctrl.robot.low, ctrl.robot.high))
    env = make_env("InvertedPendulum-v5", scenario="ip-noisy", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    trusted = []
    for _ in range(300):
        obs, _, terminated, truncated, _ = env.step(ctrl.compute(obs))
        trusted.append(ctrl.model.identifier.trusted)
        assert not (terminated or truncated)
    assert ctrl.model.identifier.updates > 200 and not any(trusted)


def test_an_unknown_integrator_is_refused_by_name():
    with pytest.raises(ControllerError, match="integrator must be one of"):
        BatchSimulator("InvertedPendulum-v5", integrator="rk5")
    with pytest.raises(ValueError, match="'integrator'"):
        ResidualConfig(integrator="rk5")


def test_gear_scaling_is_the_actuator_strength():
    sim = BatchSimulator("InvertedPendulum-v5")
    physical = PhysicalModel(sim.model, parameters_of(sim.model, ("actuator_gear",)))
    x = np.zeros((1, 4))
    half = sim.step(x, np.array([[1.0]]))
    physical.apply(np.array([0.5]))
    np.testing.assert_allclose(sim.step(x, np.array([[2.0]])), half, atol=1e-12)  # 2 x 0.5 = 1 x 1
    physical.apply(np.ones(1))
    np.testing.assert_allclose(sim.step(x, np.array([[1.0]])), half)


@pytest.mark.parametrize("env_id", TASKS)
def test_collision_detection_is_skipped_only_where_no_contact_can_occur(env_id):
    import gymnasium as gym
    import mujoco

    sim = BatchSimulator(env_id)
    skipped = bool(sim.model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT))
    assert skipped == (env_id != "Hopper-v5")  # only Hopper's geoms can touch (its foot, the floor)
    plain = mujoco.MjModel.from_xml_path(gym.make(env_id).unwrapped.fullpath)
    data = mujoco.MjData(plain)
    rng = np.random.default_rng(1)
    for _ in range(20):  # the same physics, to the bit
        x = np.concatenate([plain.qpos0 + 0.3 * rng.normal(size=sim.nq), rng.normal(size=sim.nv)])
        a = rng.uniform(-1, 1, sim.action_dim)
        data.qpos[:], data.qvel[:], data.ctrl[:] = x[: sim.nq], x[sim.nq :], a
        mujoco.mj_step(plain, data, sim.frame_skip)
        np.testing.assert_array_equal(sim.step_one(x, a), np.concatenate([data.qpos, data.qvel]))


def test_condensing_held_matrices_is_the_general_condensation():
    A, B, _, _, _ = _problem(3)
    held_A, held_B = [A[0]] * len(A), [B[0]] * len(B)  # one object repeated: the fast path
    copies_A, copies_B = [A[0].copy() for _ in A], [B[0].copy() for _ in B]
    np.testing.assert_array_equal(condense(held_A, held_B), condense(copies_A, copies_B))


def _problem(seed, n=4, m=2, H=6):
    rng = np.random.default_rng(seed)
    A = [np.eye(n) + 0.1 * rng.normal(size=(n, n)) for _ in range(H)]
    B = [rng.normal(size=(n, m)) for _ in range(H)]
    d = [rng.normal(size=n) for _ in range(H)]
    return A, B, d, np.diag(rng.uniform(0.5, 2.0, n)), 0.1 * np.eye(m)


def test_the_riccati_recursion_is_the_least_squares_optimum():
    A, B, d, Q, R = _problem(0)
    H, m = len(A), B[0].shape[1]
    G = condense(A, B)
    w = np.tile(np.diag(Q), H)
    U = np.linalg.solve(G.T @ (w[:, None] * G) + np.kron(np.eye(H), R), -G.T @ (w * np.concatenate(d)))
    np.testing.assert_allclose(plan_lqr(A, B, d, Q, R), U.reshape(H, m), atol=1e-10)


def test_the_feedback_gains_answer_a_deviation_as_the_plan_made_from_it_does():
    # A deviation e of the first state moves the later predicted deviations by the free response
    # A_{l-1} .. A_0 e; the plan made for those is the plan for d with -K_0 e added at stage 0.
    A, B, d, Q, R = _problem(5)
    e = np.random.default_rng(6).normal(size=A[0].shape[0])
    moved, free = [], e
    for j in range(len(A)):
        free = A[j] @ free
        moved.append(d[j] + free)
    K = feedback_gains(A, B, Q, R)
    np.testing.assert_allclose(plan_lqr(A, B, moved, Q, R)[0], plan_lqr(A, B, d, Q, R)[0] - K[0] @ e, atol=1e-10)


def test_the_feedback_gains_of_a_long_horizon_are_the_stationary_lqr_gain():
    import control

    A, B, _, Q, R = _problem(7, H=1)
    K = feedback_gains([A[0]] * 200, [B[0]] * 200, Q, R)
    # python-control's dlqr: cost sum x'Qx + u'Ru from x_0, here Q weighs x_1 .. x_H (the same gain)
    stationary, _, _ = control.dlqr(A[0], B[0], Q, R)
    np.testing.assert_allclose(K[0], stationary, rtol=1e-6, atol=1e-8)


def _feedback(seed, n=4, m=2, H=6):
    rng = np.random.default_rng(seed)
    return [0.3 * rng.normal(size=(m, n)) for _ in range(H)], rng.uniform(-0.5, 0.5, (H, m))


def test_the_clamped_riccati_plan_is_plain_where_no_bound_binds():
    A, B, d, Q, R = _problem(3)
    F, actions = _feedback(3)
    m = B[0].shape[1]
    u, held, passes = plan_clamped_lqr(A, B, d, Q, R, F, actions, -1e6 * np.ones(m), 1e6 * np.ones(m))
    np.testing.assert_allclose(u, plan_lqr(A, B, d, Q, R), atol=1e-9)
    assert not held.any() and passes == 1


def _applied_and_cost(u, A, B, d, Q, R, F, actions, clip=False):
    """Simulate the linear deviation model; the applied actions and the tracking cost."""
    dx, cost, applied = np.zeros(len(d[0])), 0.0, []
    for j in range(len(A)):
        a = actions[j] + F[j] @ dx + u[j]
        if clip:
            a = np.clip(a, -1.0, 1.0)
        r = a - actions[j] - F[j] @ dx
        applied.append(a)
        dx = A[j] @ dx + B[j] @ r
        cost += r @ R @ r + (dx + d[j]) @ Q @ (dx + d[j])
    return np.array(applied), cost


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("seed", range(5))
def test_the_clamped_riccati_plan_reaches_the_range_constrained_mpc(seed, m):
    A, B, d, Q, R = _problem(seed, m=m)
    F, actions = _feedback(seed, m=m)
    H = len(A)
    d = [10 * x for x in d]  # so large that the range binds
    low, high = -np.ones(m), np.ones(m)
    u, held, cold = plan_clamped_lqr(A, B, d, Q, R, F, actions, low, high, iterations=20)
    mpc = HorizonMPC(H, m, low, high, eps=1e-9, max_iter=100000, time_limit=10.0)
    result = mpc.solve(A, B, d, Q, R, F, actions, actions[0])
    assert result.solved and held.any()
    applied, cost = _applied_and_cost(u, A, B, d, Q, R, F, actions)
    assert np.all(applied >= low - 1e-9) and np.all(applied <= high + 1e-9)  # policy feedback included
    _, optimum = _applied_and_cost(result.u, A, B, d, Q, R, F, actions)
    _, clipped = _applied_and_cost(plan_lqr(A, B, d, Q, R), A, B, d, Q, R, F, actions, clip=True)
    # Stage-wise clamping is not a QP solver: measured within 3% of the optimum on these problems
    # (equal on 14 of 15), and better than clipping the unconstrained plan.
    assert optimum - 1e-6 <= cost <= 1.03 * optimum and cost < clipped
    if m == 1:
        np.testing.assert_allclose(u, result.u, atol=1e-5)
    again, _, passes = plan_clamped_lqr(A, B, d, Q, R, F, actions, low, high, active=held)
    if cold < 20:  # it converged (the one it did not cycles between two held sets)
        assert passes <= 2 and _applied_and_cost(again, A, B, d, Q, R, F, actions)[1] <= 1.03 * optimum


def test_finite_horizon_lqr_equals_unconstrained_mpc():
    A, B, d, Q, R = _problem(1)
    H, m, n = len(A), B[0].shape[1], A[0].shape[0]
    mpc = HorizonMPC(H, m, -1e3 * np.ones(m), 1e3 * np.ones(m))
    result = mpc.solve(A, B, d, Q, R, [np.zeros((m, n))] * H, np.zeros((H, m)), np.zeros(m))
    assert result.solved
    np.testing.assert_allclose(result.u, plan_lqr(A, B, d, Q, R), atol=2e-3)


def test_a_terminal_gradient_is_the_same_linear_term_in_every_solver():
    A, B, d, Q, R = _problem(4)
    H, m, n = len(A), B[0].shape[1], A[0].shape[0]
    g = 5.0 * np.random.default_rng(4).normal(size=n)
    G = condense(A, B)
    w = np.tile(np.diag(Q), H)
    # The least-squares optimum of the tracking cost plus g' delta x_H.
    rhs = -G.T @ (w * np.concatenate(d)) - 0.5 * G[-n:].T @ g
    U = np.linalg.solve(G.T @ (w[:, None] * G) + np.kron(np.eye(H), R), rhs).reshape(H, m)
    np.testing.assert_allclose(plan_lqr(A, B, d, Q, R, terminal_gradient=g), U, atol=1e-9)
    assert not np.allclose(U, plan_lqr(A, B, d, Q, R), atol=1e-3)  # the term does move the plan
    F, actions = _feedback(4)
    wide = 1e6 * np.ones(m)
    clamped, _, _ = plan_clamped_lqr(A, B, d, Q, R, F, actions, -wide, wide, terminal_gradient=g)
    np.testing.assert_allclose(clamped, U, atol=1e-8)
    mpc = HorizonMPC(H, m, -1e3 * np.ones(m), 1e3 * np.ones(m), eps=1e-9, max_iter=100000, time_limit=10.0)
    result = mpc.solve(A, B, d, Q, R, [np.zeros((m, n))] * H, np.zeros((H, m)), np.zeros(m), terminal_gradient=g)
    assert result.solved
    np.testing.assert_allclose(result.u, U, atol=1e-5)


def test_mpc_keeps_the_applied_actions_in_range_and_slew():
    A, B, d, Q, R = _problem(2)
    H, m, n = len(A), B[0].shape[1], A[0].shape[0]
    d = [10 * x for x in d]  # a deviation the unconstrained residual would answer with large actions
    base = np.full((H, m), 0.5)
    mpc = HorizonMPC(H, m, -np.ones(m), np.ones(m), slew=np.full(m, 0.2))
    result = mpc.solve(A, B, d, Q, R, [np.zeros((m, n))] * H, base, np.full(m, 0.5))
    applied = base + result.u
    assert result.solved and np.all(applied <= 1 + 1e-4) and np.all(applied >= -1 - 1e-4)
    steps = np.diff(np.vstack([np.full((1, m), 0.5), applied]), axis=0)
    assert np.all(np.abs(steps) <= 0.2 + 1e-4)
    assert np.abs(plan_lqr(A, B, d, Q, R)).max() > 1.0  # the constraints did bind


def test_the_twin_correction_identifies_a_linear_mismatch_and_earns_trust():
    rng = np.random.default_rng(0)
    n, m = 3, 1
    truth = 0.05 * rng.normal(size=(n, n + m + 1))
    corr = TwinCorrection(n, m, np.ones(n), CorrectionConfig(enabled=True, forgetting=1.0))
    assert not corr.trusted and np.all(corr(np.ones(n), np.ones(m)) == 0)
    for _ in range(200):
        s, a = rng.normal(size=n), rng.normal(size=m)
        corr.update(s, a, truth @ np.concatenate([s, a, [1.0]]))
    assert corr.trusted
    np.testing.assert_allclose(corr.theta, truth, rtol=1e-3, atol=1e-5)  # the prior P0 biases it slightly
    restored = TwinCorrection(n, m, np.ones(n), CorrectionConfig())
    restored.load_state_dict(corr.state_dict())
    np.testing.assert_array_equal(restored.theta, corr.theta)


def test_a_correction_that_predicts_worse_is_reset():
    n, m = 2, 1
    corr = TwinCorrection(n, m, np.ones(n), CorrectionConfig(enabled=True, reset_window=10))
    corr.theta[:] = 5.0  # a diverged estimate
    fired = [corr.update(np.ones(n), np.ones(m), np.full(n, 0.5)) for _ in range(10)]
    assert any(fired) and corr.resets == 1 and np.all(corr.theta == 0)


def _identify(quantity, scale, quantities=QUANTITIES, steps=200, seed=0):
    """Drive the identifier with transitions of an IDP whose ``quantity`` is scaled by ``scale``;
    returns it, the true scales, and the one-step error on new transitions with the identified
    and with the nominal parameters."""
    env_id = "InvertedDoublePendulum-v5"
    nominal, real, predictor = (BatchSimulator(env_id) for _ in range(3))
    params = parameters_of(predictor.model, quantities)
    truth = np.array([scale if p.quantity == quantity else 1.0 for p in params])
    all_params = parameters_of(real.model, (quantity,))
    PhysicalModel(real.model, all_params).apply(np.full(len(all_params), scale))
    physical, ident = PhysicalModel(predictor.model, params), PhysicsIdentifier(params, PhysicsConfig())
    rng = np.random.default_rng(seed)
    weight = np.ones(nominal.state_dim)

    def transition():
        x = np.concatenate([rng.normal(0, 0.3, 3), rng.normal(0, 1.0, 3)])
        a = rng.uniform(-1, 1, (1, 1))
        return x, a, real.step(x, a)[0]

    for _ in range(steps):
        x, a, nxt = transition()
        ident.observe(predictor, physical, x, a, nxt, weight, nominal.step(x, a)[0])
    errors = np.zeros(2)
    for _ in range(50):
        x, a, nxt = transition()
        errors += [np.sum((predictor.step(x, a)[0] - nxt) ** 2), np.sum((nominal.step(x, a)[0] - nxt) ** 2)]
    return ident, truth, errors


def test_the_input_gain_alone_is_identified_exactly():
    ident, truth, _ = _identify("actuator_gear", 0.3, quantities=("actuator_gear",))
    assert ident.trusted
    # the prior (one step's information) and the first, far-off linearisations pull it a little towards 1
    np.testing.assert_allclose(ident.scales, truth, rtol=0.05)


@pytest.mark.parametrize(("quantity", "scale"), [("actuator_gear", 0.3), ("joint_damping", 20.0), ("body_mass", 3.0)])
def test_the_identified_physics_predicts_the_perturbed_robot(quantity, scale):
    # With every scale free, a weaker motor and heavier bodies look alike in one step's data, so
    # the scales need not match the truth one by one; the predictions must.
    # 400 transitions: with the slow default forgetting the first, far-off linearisations fade
    # slowly (20x damping: 6% of the nominal error left after 200, 3% after 400).
    ident, _, (identified, nominal) = _identify(quantity, scale, steps=400)
    assert ident.trusted and identified < 0.05 * nominal


def test_a_mismatch_the_parameters_cannot_explain_is_not_trusted():
    params = parameters_of(BatchSimulator("InvertedPendulum-v5").model, PhysicsConfig().quantities)
    ident = PhysicsIdentifier(params, PhysicsConfig())
    rng = np.random.default_rng(0)
    for _ in range(30):  # errors orthogonal to anything a parameter does, no better than nominal
        J = rng.normal(size=(4, len(params)))
        noise = rng.normal(size=4)
        r = noise - J @ np.linalg.lstsq(J, noise, rcond=None)[0]
        ident.update(r, J, nominal_residual=r)
    assert not ident.trusted and np.all(ident.used_scales == 1.0)


@pytest.fixture(scope="module")
def idp():
    return ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")


def _episode(ctrl, scenario, seed, steps):
    env = make_env("InvertedDoublePendulum-v5", scenario=scenario, seed=seed)
    obs, _ = env.reset(seed=seed)
    ctrl.reset(obs)
    total = 0.0
    for _ in range(steps):
        a = ctrl.compute(obs)
        assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)
        obs, r, terminated, truncated, _ = env.step(a)
        total += r
        if terminated or truncated:
            break
    return total


def test_on_the_nominal_robot_the_residual_stays_small(idp):
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")
    total = _episode(ctrl, None, 0, 150)
    assert total > 0.99 * 150 * 9.35  # the nominal return per step, kept
    assert np.all(np.abs(ctrl.diagnostics.residual) < 0.05)


@pytest.mark.slow
def test_the_horizon_residual_recovers_the_weakened_motor():
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")
    assert _episode(ctrl, "idp-weak-actuator", 1, 300) > 0.99 * 300 * 9.35  # pretrained alone falls in ~15 steps
    # A weaker motor and heavier bodies look alike: the motor's scale over the masses' is the 0.3.
    mass = ctrl.model.identifier.used_scales[[p.quantity == "body_mass" for p in ctrl.model.identifier.parameters]][0]
    assert abs(ctrl.gain[0] / mass - 0.3) < 0.03


def test_bad_observations_are_refused(idp):
    idp.reset(np.zeros(9))
    with pytest.raises(ObservationError, match="shape"):
        idp.compute(np.zeros(8))
    with pytest.raises(ObservationError, match="non-finite"):
        idp.compute(np.full(9, np.nan))


def _trajectory(ctrl, scenario, seed, steps):
    """States of an IDP episode under ``ctrl`` (``reset``/``compute``)."""
    env = make_env("InvertedDoublePendulum-v5", scenario=scenario, seed=seed)
    obs, _ = env.reset(seed=seed)
    ctrl.reset(obs)
    states = [obs]
    for _ in range(steps):
        obs, _, terminated, _, _ = env.step(ctrl.compute(obs))
        states.append(obs)
        if terminated:
            break
    return np.array(states)


class _Pretrained:
    def __init__(self, ctrl):
        self.policy = ctrl.policy

    def reset(self, obs):
        pass

    def compute(self, obs):
        return self.policy(obs[None])[0]


def test_with_a_perfect_predictor_the_real_closed_loop_follows_the_nominal_one(idp):
    # The weakened motor: the whole trajectory stays on the nominal robot's from the same start,
    # which the pretrained policy alone leaves within ~20 steps (and falls).
    nominal = _trajectory(_Pretrained(idp), None, 3, 60)
    oracle = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", ceiling=True)
    oracle.set_true_model(_true_model("InvertedDoublePendulum-v5", "idp-weak-actuator"))
    tracked = _trajectory(oracle, "idp-weak-actuator", 3, 60)
    alone = _trajectory(_Pretrained(idp), "idp-weak-actuator", 3, 60)
    k = min(len(alone), len(nominal))
    assert len(tracked) == len(nominal) == 61
    scale = np.abs(nominal).max(0)[:8] + 1e-3
    tracking = np.abs((tracked - nominal)[:, :8] / scale).max()
    assert tracking < 0.1 * np.abs((alone[:k] - nominal[:k])[:, :8] / scale).max()


def test_with_the_gears_feedforward_the_gain_correction_is_the_horizons_nominal():
    # The motor at 2x, predicted exactly: the policy's actions halved drive the real robot as the
    # nominal one, so the prediction is the reference and the residual is zero.
    oracle = ResidualController.from_artifact(
        "dim-sac-InvertedDoublePendulum-v5", config=ResidualConfig(feedforward="gears"), ceiling=True
    )
    oracle.set_true_model(_true_model("InvertedDoublePendulum-v5", "idp-strong-actuator"))
    np.testing.assert_allclose(oracle.model.gain, [2.0])
    obs, _ = make_env("InvertedDoublePendulum-v5", seed=0).reset(seed=0)
    intended = oracle.policy(obs[None])[0]
    assert 0.05 < abs(intended[0]) < 1.0  # inside the limits, where halving is exact
    oracle.reset(obs)
    np.testing.assert_allclose(oracle.compute(obs), intended / 2.0, atol=1e-6)


@pytest.mark.parametrize("env_id", TASKS)
def test_the_automatic_feedforward_uses_the_gears_wherever_a_simulator_predicts(env_id):
    ctrl = ResidualController.from_artifact(f"dim-sac-{env_id}", config=ResidualConfig(feedforward="auto"))
    assert ctrl.loop.kind == "gears"
    assert ResidualController.from_artifact(f"dim-sac-{env_id}").loop.kind == ctrl.loop.kind  # the default


@pytest.mark.parametrize("env_id", TASKS)
def test_masses_are_identified_per_body_by_default_where_a_contact_can_occur(env_id):
    masses = [p.name for p in ResidualController.from_artifact(f"dim-sac-{env_id}").model.identifier.parameters]
    masses = [name for name in masses if name.startswith("body_mass")]
    if env_id == "Hopper-v5":
        assert masses == ["body_mass[torso]", "body_mass[thigh]", "body_mass[leg]", "body_mass[foot]"]
    else:  # Reacher's links are too light to identify at all
        assert masses == ([] if env_id == "Reacher-v5" else ["body_mass[*]"])
    config = ResidualConfig(physics=PhysicsConfig(apart=()))
    grouped = ResidualController.from_artifact(f"dim-sac-{env_id}", config=config)
    assert [p.name for p in grouped.model.identifier.parameters if p.quantity == "body_mass"] == (
        [] if env_id == "Reacher-v5" else ["body_mass[*]"]
    )


@pytest.mark.parametrize(("env_id", "young"), [("InvertedDoublePendulum-v5", "gain"), ("Hopper-v5", "lqr")])
def test_the_automatic_fallback_is_no_residual_while_a_model_of_a_robot_without_contacts_is_young(env_id, young):
    ctrl = ResidualController.from_artifact(f"dim-sac-{env_id}")
    env = make_env(env_id, scenario=None, seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    assert ctrl.loop.fallback == young  # no update yet
    rival_steps = ctrl.model.identifier.config.rival_steps
    for _ in range(rival_steps + 2):
        obs, *_ = env.step(ctrl.compute(obs))
    assert ctrl.model.identifier.updates > rival_steps and ctrl.loop.fallback == "lqr"
    oracle = ResidualController.from_artifact(f"dim-sac-{env_id}", ceiling=True)
    oracle.reset(obs)
    assert oracle.loop.fallback == "lqr"


@pytest.mark.parametrize("fallback", ["gain", "lqr"])
def test_an_unsolved_mpc_problem_acts_by_its_fallback(fallback):
    # One OSQP iteration (OSQP alone, no active-set method first) solves nothing but a trivial problem: the plans
    # where a bound binds fall back (the weak motor's residuals reach the range on about half of the first 20
    # steps; the others are the unconstrained optimum, no OSQP). With ``gain`` the action is the pretrained one
    # through the gears' feed-forward, no residual; with ``lqr`` the LQR plan's.
    config = ResidualConfig(max_iter=1, replan=1, fallback=fallback, qp_solver="osqp")
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config)
    env = make_env("InvertedDoublePendulum-v5", scenario="idp-weak-actuator", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    residuals = []
    for _ in range(20):
        action = ctrl.compute(obs)
        d = ctrl.diagnostics
        assert d is not None and np.all(np.isfinite(action))
        assert d.status in ("cautious", "unconstrained", "maximum iterations reached")
        if d.fallback:
            assert d.status == "maximum iterations reached"
            residuals.append(float(np.max(np.abs(d.residual))))
        obs, *_ = env.step(action)
    assert len(residuals) >= 8
    if fallback == "gain":
        assert max(residuals) == 0.0
    else:
        assert max(residuals) > 1e-3


def test_a_diverging_identification_falls_back_to_the_pretrained_action():
    # Without the gears' feed-forward, which would divide the actions by the wild gear instead.
    ctrl = ResidualController.from_artifact(
        "dim-sac-InvertedDoublePendulum-v5", config=ResidualConfig(feedforward="none")
    )
    p = ctrl.model.identifier.p
    log_scale = np.array(
        [np.log(4.0) if q.quantity == "actuator_gear" else 0.0 for q in ctrl.model.identifier.parameters]
    )
    wild = {
        "log_scale": log_scale,
        "info": 1e3 * np.eye(p),
        "moment": 1e3 * log_scale,
        "energy": np.ones(p),
        "updates": 100,
        "trusted": True,
    }  # a motor four times too strong, believed
    ctrl.model.identifier.load_state_dict(wild)
    ctrl.model.physical.apply(ctrl.model.identifier.used_scales)
    env = make_env("InvertedDoublePendulum-v5", seed=4)  # the nominal robot: every scale is 1
    obs, _ = env.reset(seed=4)
    ctrl.reset(obs)
    residuals, kept = [], []
    for _ in range(40):
        a = ctrl.compute(obs)
        residuals.append(float(np.abs(ctrl.diagnostics.residual).max()))
        kept.append(ctrl.diagnostics.status == "reused")
        obs, _, terminated, _, _ = env.step(a)
        assert not terminated
    assert residuals[0] > 0.01  # the wild estimate was used at first
    assert not ctrl.model.identifier.trusted  # it predicts worse than nominal: dropped
    # The nominal predictor: a plan is the pretrained action itself; between plans the kept
    # plan's feedback answers only the copies' Euler steps missing the robot's RK4 ones.
    planned = [r for r, k in zip(residuals[-10:], kept[-10:], strict=True) if not k]
    assert planned and max(planned) < 1e-9 and max(residuals[-10:]) < 1e-3


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.2, 3.0), st.floats(0.3, 1.0), st.sampled_from([None, 0.05, 0.5]),
       st.sampled_from(["lqr", "mpc"]))  # fmt: skip
def test_every_action_is_finite_and_in_range(seed, gain, share, slew, mode):
    ctrl = ResidualController.from_artifact("dim-sac-InvertedPendulum-v5", mode=mode)
    ctrl.model.physical.apply(
        np.array([gain if p.quantity == "actuator_gear" else 1.0 for p in ctrl.model.identifier.parameters])
    )
    low, high = -3.0 * share * np.ones(1), 3.0 * share * np.ones(1)
    ctrl.set_facts(RobotFacts(low=low, high=high, slew=None if slew is None else np.full(1, slew * 6.0)))
    rng = np.random.default_rng(seed)
    obs = rng.normal(0, 0.3, 4)
    ctrl.reset(obs)
    previous = None
    for _ in range(4):
        a = ctrl.compute(obs)
        assert np.all(np.isfinite(a)) and np.all(a >= low - 1e-9) and np.all(a <= high + 1e-9)
        if slew is not None and previous is not None:
            assert np.all(np.abs(a - previous) <= slew * 6.0 + 1e-9)
        previous = a
        obs = obs + rng.normal(0, 0.05, 4)


def test_config_is_checked():
    with pytest.raises(ValueError, match="horizon"):
        ResidualConfig(horizon=0)
    with pytest.raises(ValueError, match="mode"):
        ResidualConfig(mode="pid")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_iter"):
        ResidualConfig(max_iter=0)


def test_a_known_action_delay_is_carried_in_the_predictor(idp):
    from dimctrl.errors import ControllerError

    alone = _episode(_Pretrained(idp), "idp-delay", 0, 200)  # one step late: falls at once
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")
    ctrl.set_facts(RobotFacts(action_delay=1))
    held = _episode(ctrl, "idp-delay", 0, 200)
    assert alone < 20 * 9.35 and held > 0.99 * 200 * 9.35
    assert len(ctrl.state.pending) == 1  # the action sent but not yet applied
    with pytest.raises(ControllerError, match="delay"):
        ctrl.set_facts(RobotFacts(action_delay=-1))


class _Slewed:
    """The shipped IDP policy as an incremental one: each step moves the action toward the
    absolute policy's by at most ``limit`` of the range (a policy of ``(obs, prev)``)."""

    incremental = True

    def __init__(self, frozen, limit=0.1):
        self.frozen, self.obs_dim, self.action_dim = frozen, frozen.obs_dim, frozen.action_dim
        self.step = limit * (frozen._high - frozen._low)
        self.rest = np.zeros(self.action_dim)

    def __call__(self, obs, prev):
        u = np.tanh((self.frozen(obs) - prev) / self.step)  # smooth, as a tanh policy is
        return np.clip(prev + self.step * u, -1.0, 1.0)

    def reset(self, obs):
        self.prev = self.rest

    def compute(self, obs):
        self.prev = self(obs[None], self.prev[None])[0]
        return self.prev


def _incremental(idp, true_model=None, **config):
    return ResidualController(
        "InvertedDoublePendulum-v5", _Slewed(idp.policy), ResidualConfig(**config), true_model=true_model
    )


def _true_model(env_id, scenario):
    """The model of a scenario's robot (the ceiling's predictor)."""
    from dimctrl.envs import mujoco_handles

    return mujoco_handles(make_env(env_id, scenario=scenario, seed=0))[0]


def test_an_incremental_policys_closed_loop_follows_the_nominal_one_with_a_perfect_predictor(idp):
    # As above, with the previous action in the closed loop's state: the weakened motor's
    # trajectory stays on the nominal one, which the slewed policy alone leaves and falls.
    nominal = _trajectory(_Slewed(idp.policy), None, 3, 60)
    oracle = _incremental(idp, true_model=_true_model("InvertedDoublePendulum-v5", "idp-weak-actuator"),
                          mode="mpc", max_iter=20000, time_limit=10.0)  # fmt: skip
    tracked = _trajectory(oracle, "idp-weak-actuator", 3, 60)
    alone = _trajectory(_Slewed(idp.policy), "idp-weak-actuator", 3, 60)
    k = min(len(alone), len(nominal))
    assert len(tracked) == len(nominal) == 61
    scale = np.abs(nominal).max(0)[:8] + 1e-3
    tracking = np.abs((tracked - nominal)[:, :8] / scale).max()
    assert tracking < 0.1 * np.abs((alone[:k] - nominal[:k])[:, :8] / scale).max()


def test_an_incremental_policys_jacobians_are_those_of_the_closed_loop_in_x_and_its_own_output(idp):
    ctrl = _incremental(idp, mode="lqr")
    obs, _ = make_env("InvertedDoublePendulum-v5", seed=0).reset(seed=0)
    x, prev = ctrl.nominal.state_of(obs)[0], np.array([0.3])
    a = ctrl.policy(obs[None], prev[None])[0]
    ctrl.reset(obs)
    A, B, F = ctrl.loop.jacobians(ctrl.state, ctrl.actuators, x, ctrl.predictor.step_one(x, a), a, prev)
    nx = ctrl.nx

    def closed_loop(z, u=0.0):  # (x, the policy's previous output) -> the same a step later
        output = ctrl.policy(ctrl.nominal.obs_of(z[None, :nx]), z[None, nx:])[0]
        return np.concatenate([ctrl.predictor.step_one(z[:nx], output + u), output])

    z, h = np.concatenate([x, prev]), 1e-5  # the policy computes in float32: smaller steps are noise
    numeric = np.array([(closed_loop(z + h * e) - closed_loop(z - h * e)) / (2 * h) for e in np.eye(nx + 1)]).T
    assert A.shape == (nx + 1, nx + 1) and B.shape == (nx, 1) and F.shape == (1, nx + 1)
    np.testing.assert_allclose(A, numeric, atol=1e-3 * np.abs(numeric).max())
    pushed = (closed_loop(z, h) - closed_loop(z, -h)) / (2 * h)
    np.testing.assert_allclose(B[:, 0], pushed[:nx], atol=1e-3 * np.abs(B).max())
    assert pushed[nx] == 0.0  # the residual does not reach the policy's own output
    np.testing.assert_allclose(F[0], numeric[nx], atol=1e-2 * np.abs(F).max())


# -- inputs a careful user might get wrong, and glitches: refused clearly or survived ------------


@pytest.fixture(scope="module")
def ip_mpc():
    return ResidualController.from_artifact("dim-sac-InvertedPendulum-v5", mode="mpc")


@pytest.mark.parametrize("mode", ["mpc", "lqr"])
@pytest.mark.parametrize("env_id", ["InvertedPendulum-v5", "InvertedDoublePendulum-v5"])
def test_observations_near_the_float32_limit_give_a_finite_action_in_range(env_id, mode):
    ctrl = ResidualController.from_artifact(f"dim-sac-{env_id}", mode=mode)
    env = make_env(env_id, seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    ctrl.compute(obs)
    for huge in (3e38, -3e38):
        a = ctrl.compute(np.full(ctrl.n, huge))
        assert np.all(np.isfinite(a)) and np.all(a >= ctrl.low) and np.all(a <= ctrl.high), a
    a = ctrl.compute(obs)  # and it goes on
    assert np.all(np.isfinite(a)) and np.all(a >= ctrl.low) and np.all(a <= ctrl.high)


def test_a_policy_gives_a_finite_action_where_its_network_overflows():
    from dimctrl.artifacts import load_policy
    from dimctrl.frozen import FrozenPolicy

    policy = load_policy("dim-sac-InvertedPendulum-v5")
    for act in (policy.act, FrozenPolicy(policy)):
        a = np.asarray(act(np.full((1, 4), 3e38)))
        assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 3.0), a
        np.testing.assert_allclose(a, 0.0, atol=1e-6)  # the range's centre


@pytest.mark.parametrize(
    ("low", "high", "slew", "message"),
    [
        ([np.nan], [0.5], None, "finite"),
        ([-0.5], [np.inf], None, "finite"),
        ([1.0], [-1.0], None, "low < high"),
        ([-1.0, -1.0], [1.0, 1.0], None, "shape"),
        ([-1.0], [1.0], [np.nan], "finite"),
        ([-1.0], [1.0], [-0.1], "positive"),
        ([-1.0], [1.0], [0.0], "positive"),
        ([-5.0], [5.0], None, "leaves the actuators' range"),
        ("low", [1.0], None, "numbers"),
    ],
)
def test_bad_actuator_limits_are_refused_where_they_are_set(ip_mpc, low, high, slew, message):
    from dimctrl.errors import ControllerError

    before = (ip_mpc.low.copy(), ip_mpc.high.copy(), ip_mpc.slew)
    with pytest.raises(ControllerError, match=message):
        ip_mpc.set_facts(RobotFacts(low=low, high=high, slew=slew))
    np.testing.assert_array_equal(ip_mpc.low, before[0])  # the limits in force stay
    np.testing.assert_array_equal(ip_mpc.high, before[1])
    assert ip_mpc.slew is before[2]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon", 2.5),
        ("effort", float("nan")),
        ("fd_step", float("nan")),
        ("linearize", "bogus"),
        ("process_forgetting", 5.0),
        ("process_std", float("inf")),
        ("correction_reset", -1.0),
        ("time_limit", float("nan")),
        ("linearize", 2.5),
        ("initial_gain", 0.0),
        ("initial_gain", float("nan")),
        ("fallback", "none"),
    ],
)
def test_a_bad_residual_config_is_refused_at_construction(field, value):
    with pytest.raises(ValueError, match=f"config field '{field}'"):
        ResidualConfig(**{field: value})


def test_nested_configs_refuse_nan_too():
    with pytest.raises(ValueError, match="prior_weight"):
        PhysicsConfig(prior_weight=float("nan"))
    with pytest.raises(ValueError, match="window"):
        PhysicsConfig(window=2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="bound"):
        CorrectionConfig(bound=float("nan"))
    with pytest.raises(ValueError, match="learn_every"):
        PhysicsConfig(learn_every=0)
    with pytest.raises(ValueError, match="learn_settle"):
        PhysicsConfig(learn_settle=-1)


@pytest.mark.parametrize(("steps", "message"), [(1.7, "whole number"), (float("nan"), "whole number"),
                                                ("2", "whole number"), (10**8, r"\[0, 100\]"), (-1, r"\[0, 100\]"),
                                                (True, "whole number")])  # fmt: skip
def test_a_bad_action_delay_is_refused(ip_mpc, steps, message):
    from dimctrl.errors import ControllerError

    with pytest.raises(ControllerError, match=message):
        ip_mpc.set_facts(RobotFacts(action_delay=steps))
    assert ip_mpc.delay == 0
    ip_mpc.set_facts(RobotFacts(action_delay=np.int64(2)))  # a whole number of any integer type is taken
    assert ip_mpc.delay == 2
    ip_mpc.set_facts(RobotFacts())


@pytest.mark.parametrize("std", [-1.0, float("nan"), [0.1, 0.2], "much"])
def test_bad_sensor_noise_is_refused(ip_mpc, std):
    from dimctrl.errors import ControllerError

    with pytest.raises(ControllerError, match="sensor noise"):
        ip_mpc.set_facts(RobotFacts(sensor_noise=std))
    assert ip_mpc._sensor_var is None


@pytest.mark.parametrize("bad", [np.nan, 50.0, -50.0])
def test_an_identification_state_with_impossible_scales_is_refused(ip_mpc, bad):
    from dimctrl.errors import ControllerError

    state = ip_mpc.identification_state()
    before = ip_mpc.model.identifier.log_scale.copy()
    state["log_scale"] = np.full(ip_mpc.model.identifier.p, bad)
    with pytest.raises(ControllerError, match="log_scale"):
        ip_mpc.load_identification(state)
    np.testing.assert_array_equal(ip_mpc.model.identifier.log_scale, before)
    state = ip_mpc.identification_state()
    state["info"] = np.full((ip_mpc.model.identifier.p, ip_mpc.model.identifier.p), np.nan)
    with pytest.raises(ControllerError, match="info"):
        ip_mpc.load_identification(state)


def test_a_controller_refuses_pickling_and_copying_alike_with_what_to_keep_instead(ip_mpc):
    import copy
    import pickle

    env = make_env("InvertedPendulum-v5", seed=0)
    obs, _ = env.reset(seed=0)
    ip_mpc.reset(obs)
    for _ in range(2):  # after reset, then mid-episode
        for attempt in (pickle.dumps, copy.deepcopy, copy.copy):
            with pytest.raises(TypeError, match="identification_state"):
                attempt(ip_mpc)
        obs, *_ = env.step(ip_mpc.compute(obs))


def test_an_artifact_whose_bounds_exceed_the_robots_range_is_refused():
    from dimctrl.artifacts import load_policy
    from dimctrl.errors import ControllerError
    from dimctrl.frozen import FrozenPolicy

    policy = FrozenPolicy(load_policy("dim-sac-InvertedPendulum-v5"))
    policy._low, policy._high = np.full(1, -1e30), np.full(1, 1e30)
    with pytest.raises(ControllerError, match="leaves the actuators' range"):
        ResidualController("InvertedPendulum-v5", policy)


def test_a_sensor_glitch_is_gated_and_the_episode_holds_as_without_it():
    # One observation of 1e3 at step 50 on the damped pendulum: before the gate the identified
    # scales jumped to their bounds and the episode fell at step 85; the clean run holds.
    def run(glitch):
        solves = ResidualConfig(time_limit=3600.0, max_iter=1000)  # bounded by iterations: the same on any machine
        ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=solves)
        env = make_env("InvertedDoublePendulum-v5", scenario="idp-damped", seed=3)
        obs, _ = env.reset(seed=3)
        ctrl.reset(obs)
        total, scales = 0.0, []
        for k in range(200):
            seen = np.full_like(obs, 1e3) if glitch and k == 50 else obs
            a = ctrl.compute(seen)
            assert ctrl.diagnostics.gated == (glitch and k == 50)
            scales.append(ctrl.model.identifier.scales.copy())
            obs, r, terminated, _, _ = env.step(a)
            total += r
            assert not terminated, f"fell at step {k}"
        return total, np.array(scales), ctrl

    clean, clean_scales, _ = run(False)
    glitched, scales, ctrl = run(True)
    assert ctrl.model.identifier.rejected == 1
    np.testing.assert_allclose(scales[49], scales[51])  # nothing learned from the glitch
    np.testing.assert_allclose(scales[-1], clean_scales[-1], rtol=0.02)
    assert glitched > 0.999 * clean


def test_after_the_settling_steps_one_step_in_learn_every_is_learned_from_and_every_one_is_gated():
    physics = PhysicsConfig(learn_every=2, learn_settle=40)
    config = ResidualConfig(physics=physics, time_limit=3600.0, max_iter=1000)
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config)
    env = make_env("InvertedDoublePendulum-v5", scenario="idp-weak-actuator", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    identifier, updates, competing = ctrl.model.identifier, [], []
    for k in range(81):
        competing.append(identifier.rivals_compete)  # what the rule reads at this step (rivals: every step)
        seen = np.full_like(obs, 1e3) if k == 61 else obs  # a glitch on a step not learned from
        a = ctrl.compute(seen)
        assert ctrl.diagnostics.gated == (k == 61)
        updates.append(identifier.updates)
        obs, _, terminated, _, _ = env.step(a)
        assert not terminated
    assert updates[40] == 40  # every step learned from until then
    assert sum(competing[41:]) <= 2  # the rivals end their competition by then, or within a step or two
    for k in range(41, 61):  # the even steps, and any while the rivals still compete
        assert updates[k] - updates[k - 1] == int(k % 2 == 0 or competing[k])
    assert not any(competing[61:])
    assert updates[80] - updates[60] == 9  # 62 follows the glitch: judged from a predicted state, not learned from
    assert identifier.rejected == 1


def test_the_gate_refuses_isolated_outliers_but_learns_a_persistent_error():
    params = parameters_of(BatchSimulator("InvertedPendulum-v5").model, ("actuator_gear",))
    ident = PhysicsIdentifier(params, PhysicsConfig())
    J = np.array([[1.0], [0.5], [0.0], [0.0]])
    for _ in range(10):  # ordinary steps
        ident.update(0.01 * J[:, 0], J, nominal_residual=0.01 * J[:, 0])
    before = ident.log_scale.copy()
    ident.update(np.full(4, 1e4), J, nominal_residual=np.full(4, 1e4))  # a glitch
    assert ident.last_rejected and ident.rejected == 1
    np.testing.assert_array_equal(ident.log_scale, before)
    ident.update(0.01 * J[:, 0], J, nominal_residual=0.01 * J[:, 0])  # and the robot as before
    assert not ident.last_rejected
    outcome = []
    for _ in range(4):  # the same large error, step after step: the robot, not a glitch
        ident.update(40.0 * J[:, 0], J, nominal_residual=40.0 * J[:, 0])
        outcome.append(ident.last_rejected)
    assert outcome == [True, True, False, False] and ident.log_scale[0] > before[0]


def _bounded(a, low, high):
    return bool(np.all(np.isfinite(a)) and np.all(a >= low - 1e-9) and np.all(a <= high + 1e-9))


_CONFIGS = {
    "default": {},
    "each": {"linearize": "each", "horizon": 4},
    "feedforward": {"feedforward": "input-matrix"},
    "gears-feedforward": {"feedforward": "gears"},
    "no-feedforward": {"feedforward": "none"},
    "effort": {"effort": 1.0},
    "no-physics": {"physics": PhysicsConfig(enabled=False), "correction": CorrectionConfig(enabled=True)},
}
_BUILT: dict = {}


def _controller(config: str, mode: str) -> ResidualController:
    if (config, mode) not in _BUILT:
        cfg = ResidualConfig(mode=mode, **_CONFIGS[config])  # type: ignore[arg-type]
        _BUILT[config, mode] = ResidualController.from_artifact("dim-sac-InvertedPendulum-v5", config=cfg)
    return _BUILT[config, mode]


_OBSERVATION = st.one_of(
    st.floats(width=32, allow_nan=False, allow_infinity=False),
    st.sampled_from([3.4e38, -3.4e38, 0.0, 1e-30]),
    st.floats(-2.0, 2.0),
)


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(list(_CONFIGS)), st.sampled_from(["lqr", "mpc"]),
    st.lists(st.lists(_OBSERVATION, min_size=4, max_size=4), min_size=1, max_size=5),
    st.floats(-3.0, 2.9), st.floats(0.01, 1.0), st.one_of(st.none(), st.floats(1e-3, 6.0)),
)  # fmt: skip
def test_every_action_is_finite_and_within_the_limits_whatever_the_observations(config, mode, rows, low, width, slew):
    # Observations anywhere in float32's range (glitches near its limit among ordinary ones),
    # any actuator limits inside the policy's range, any slew: the action is always finite and
    # inside the limits, its change within the slew.
    ctrl = _controller(config, mode)
    high = min(low + width * 6.0, 3.0)
    ctrl.set_facts(RobotFacts(low=[low], high=[high], slew=None if slew is None else [slew]))
    ctrl.reset(np.zeros(4), keep_identification=False)
    previous = None
    for row in [[0.0, 0.01, 0.0, 0.0], *rows]:
        a = ctrl.compute(np.array(row))
        assert _bounded(a, low, high), (row, a, ctrl.diagnostics.status)
        if slew is not None and previous is not None:
            assert np.all(np.abs(a - previous) <= slew + 1e-9)
        previous = a


def test_a_step_from_a_predicted_state_is_judged_by_the_gate_but_not_learned_from():
    params = parameters_of(BatchSimulator("InvertedPendulum-v5").model, ("actuator_gear",))
    ident = PhysicsIdentifier(params, PhysicsConfig())
    J = np.array([[1.0], [0.5], [0.0], [0.0]])
    for _ in range(5):
        ident.update(0.1 * J[:, 0], J, nominal_residual=0.1 * J[:, 0])
    before = ident.state_dict()
    ident.update(0.1 * J[:, 0], np.full_like(J, np.nan), nominal_residual=0.1 * J[:, 0], learn=False)
    assert not ident.last_rejected  # its Jacobian is not looked at
    ident.update(np.full(4, 1e4), J, nominal_residual=np.full(4, 1e4), learn=False)
    assert ident.last_rejected
    after = ident.state_dict()
    assert after["updates"] == before["updates"] and after["window"] == before["window"]
    np.testing.assert_array_equal(after["log_scale"], before["log_scale"])


def test_the_supervisor_fades_to_the_gain_correction_and_back_in_after_its_cooldown():
    from dimctrl.controllers.supervisor import SupervisorConfig

    # A hair trigger: any growth of the tracking error over 2 steps trips it.
    touchy = SupervisorConfig(window=2, growth_ratio=1.01, error_floor=0.0, fade_steps=2, cooldown=5)
    seen = {}
    for enabled in (True, False):
        config = ResidualConfig(supervisor=replace(touchy, enabled=enabled))
        ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config)
        env = make_env("InvertedDoublePendulum-v5", seed=0)
        obs, _ = env.reset(seed=0)
        ctrl.reset(obs)
        trace = []
        for _ in range(60):
            a = ctrl.compute(obs)
            d = ctrl.diagnostics
            trace.append((d.weight, d.status, d.supervisor_reason, a.copy(), obs.copy()))
            obs, _, terminated, _, _ = env.step(a)
            if terminated:
                break
        seen[enabled] = trace
    assert {w for w, *_ in seen[False]} == {1.0}  # off: the residual always at full weight
    weights = [w for w, *_ in seen[True]]
    off = weights.index(0.0)
    assert weights[off - 1] == 0.5  # faded out over 2 steps
    _, status, reason, action, _ = seen[True][off]
    assert status == "supervised" and "error grew" in reason
    assert 1.0 in weights[off:]  # back in after the cooldown
    assert np.all(np.abs(action) <= 1.0)


@pytest.mark.parametrize(("scenario", "delay"), [("idp-hidden-delay-1", 1), ("idp-hidden-delay-2", 2)])
def test_a_delay_nobody_told_is_identified_within_its_own_steps_and_the_pendulum_held(scenario, delay):
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")  # told nothing
    assert ctrl.delay == 0
    env = make_env("InvertedDoublePendulum-v5", scenario=scenario, seed=702)  # 8 of seeds 700-709 hold at delay 2
    obs, _ = env.reset(seed=702)
    ctrl.reset(obs)
    found = []
    for _ in range(100):
        obs, _, terminated, _, _ = env.step(ctrl.compute(obs))
        found.append(ctrl.delay)
        assert not terminated
    assert found[delay] == delay and set(found[delay:]) == {delay}  # the step after its first action lands
    state = ctrl.identification_state()
    assert state["delay"] == delay and len(state["pending"]) == delay
    fresh = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")
    fresh.load_identification(state)
    assert fresh.delay == delay and len(fresh.state.pending) == delay
    with pytest.raises(ControllerError, match="delay 9"):
        fresh.load_identification({**state, "delay": 9})


@pytest.mark.parametrize("seed", [3, 8])
def test_a_robot_at_rest_under_a_delay_nobody_told_is_not_read_as_a_motor_that_does_nothing(seed):
    # An unannounced two-step delay: in the first steps the robot rests whatever was sent. The
    # bank judged in Euler left open whether the action had arrived, and a gear learned from
    # those steps read 0.05 on seed 3 (the bound), which the feed-forward then divided by; the
    # bank judged by the model's own integrator finds the delay at once.
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")
    env = make_env("InvertedDoublePendulum-v5", scenario="idp-hidden-delay-2", seed=seed)
    obs, _ = env.reset(seed=seed)
    ctrl.reset(obs)
    gains, delays = [], []
    for _ in range(6):
        obs, *_ = env.step(ctrl.compute(obs))
        gains.append(float(ctrl.gain[0]))
        delays.append(ctrl.delay)
    assert delays == [0, 1, 2, 2, 2, 2] and min(gains) > 0.8  # each compute judges the step before it


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 4), st.integers(0, 4), st.floats(0.3, 3.0), st.floats(0.3, 1.0), st.integers(0, 1000))
def test_every_action_is_finite_and_in_range_whatever_delay_the_robot_has_and_is_told(true, told, gear, share, seed):
    # An IP robot with any delay up to 4, told any (right or wrong), motors of any strength and
    # actuators narrower than the policy's range: the bank moves the delay, every action stays
    # finite and in range, and what it holds in flight is as many actions as the delay in use.
    from dimctrl.scenarios import Scenario

    scenario = Scenario("random", changes=(), action_delay=true, delay_announced=False)
    env = make_env("InvertedPendulum-v5", scenario=scenario, seed=seed)
    env.unwrapped.model.actuator_gear[:, 0] *= gear
    ctrl = ResidualController.from_artifact("dim-sac-InvertedPendulum-v5")
    low, high = np.array([-3.0 * share]), np.array([3.0 * share])
    ctrl.set_facts(RobotFacts(action_delay=told, low=low, high=high))
    obs, _ = env.reset(seed=seed)
    ctrl.reset(obs)
    for _ in range(25):
        a = ctrl.compute(obs)
        assert _bounded(a, low, high) and len(ctrl.state.pending) == ctrl.delay <= 4
        obs, _, terminated, _, _ = env.step(a)
        if terminated:
            break


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 20), st.floats(0.2, 4.0), st.floats(0.3, 30.0), st.floats(0.3, 1.0), st.integers(0, 1000))
def test_every_action_is_finite_and_in_range_whatever_changes_within_the_episode(at, gear, damping, share, seed):
    # The robot changes at a random step (motor and damping of any size), the actuators are
    # narrower than the policy's range and change detection is on: every action stays finite
    # and in range through the change and whatever the detection does.
    from dimctrl.scenarios import Change, Scenario

    changes = (Change("actuator_gear", "*", "scale", gear), Change("joint_damping", "*", "scale", damping))
    scenario = Scenario("random", changes=changes, at_step=at)
    env = make_env("InvertedDoublePendulum-v5", scenario=scenario, seed=seed)
    ctrl = ResidualController.from_artifact(
        "dim-sac-InvertedDoublePendulum-v5", config=ResidualConfig(physics=PhysicsConfig(change_ratio=10.0))
    )
    low, high = np.array([-share]), np.array([share])
    ctrl.set_facts(RobotFacts(low=low, high=high))
    obs, _ = env.reset(seed=seed)
    ctrl.reset(obs)
    for _ in range(at + 15):
        a = ctrl.compute(obs)
        assert _bounded(a, low, high)
        obs, _, terminated, _, _ = env.step(a)
        if terminated:
            break


@pytest.mark.parametrize("revert", [True, False])
def test_a_change_within_an_episode_is_detected_and_the_nominal_robot_after_it_too(revert):
    physics = PhysicsConfig(change_ratio=10.0, revert_changes=revert)
    config = ResidualConfig(physics=physics, time_limit=3600, max_iter=1000)
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config)
    ident = ctrl.model.identifier
    detected, at_start = [], []
    for episode in range(2):  # the motor drops to 0.3x at step 300; the next episode starts nominal again
        env = make_env("InvertedDoublePendulum-v5", scenario="idp-weakens-at-300", seed=2)
        obs, _ = env.reset(seed=2)
        ctrl.reset(obs)
        at_start.append(float(ctrl.gain[0]))
        for k in range(400 if episode == 0 else 30):
            before = ident.changes
            obs, _, terminated, _, _ = env.step(ctrl.compute(obs))
            assert not terminated
            if ident.changes > before:
                detected.append((episode, k))
    # In the first steps the full model's estimate from one or two transitions (damping read
    # 7.6x here) may predict ten times worse than the nominal robot and be dropped as a change;
    # the claim is about a settled estimate: no detection between its first window and the change.
    assert all(k < ctrl.config.physics.window for e, k in detected if e == 0 and k < 300)
    first = [k for e, k in detected if e == 0 and k >= 300]
    assert first and first[0] <= 320  # found within 20 steps of the change
    if revert:  # the next episode starts from the estimate before the change: the full motor
        assert abs(at_start[1] - 1.0) < 0.1
    else:  # it starts from the weak motor's estimate, and the nominal robot is found at once
        assert at_start[1] < 0.8 and any(e == 1 and k <= 5 for e, k in detected)
    # The motor at full strength again, not the 0.3 it had learned (a nominal motor reads about
    # 0.89 through the copies' Euler steps against the robot's RK4).
    assert abs(ctrl.gain[0] - 1.0) < 0.15


def test_a_control_step_runs_its_products_on_one_blas_thread_and_leaves_the_count_as_it_was():
    from threadpoolctl import ThreadpoolController

    blas = ThreadpoolController().select(user_api="blas")
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")
    env = make_env("InvertedDoublePendulum-v5", scenario="idp-damped", seed=0)
    obs, _ = env.reset(seed=0)
    inside, plan = [], ctrl.loop.plan

    def watched(*args, **kwargs):
        inside.append(max(lib.get_num_threads() for lib in blas.lib_controllers))
        return plan(*args, **kwargs)

    ctrl.loop.plan = watched
    with blas.limit(limits=2):
        outside = [lib.get_num_threads() for lib in blas.lib_controllers]
        ctrl.reset(obs)
        for _ in range(3):
            obs, *_ = env.step(ctrl.compute(obs))
        assert [lib.get_num_threads() for lib in blas.lib_controllers] == outside
    assert inside == [1, 1, 1]


def test_an_estimate_earns_trust_again_each_episode_where_contacts_keep_change_detection_off():
    for env_id, contacts in (("Hopper-v5", True), ("InvertedDoublePendulum-v5", False)):
        ctrl = ResidualController.from_artifact(f"dim-sac-{env_id}")
        physics = ctrl.model.identifier.config
        assert physics.retrust is contacts and (physics.change_ratio == 0.0) is contacts
        rivals = ("joint_damping", "joint_armature", "joint_frictionloss")  # each where the full model has it
        assert physics.rivals == (() if contacts else rivals)  # their defaults alike
        assert ctrl.loop.replan == 3  # and a plan kept for up to three steps


def test_a_quantity_the_nominal_model_lacks_is_identified_from_zero():
    # IDP's pole joints have no armature: no scale can give them one. The additive parameter
    # adds the joints' own inertia times (s - 1); from transitions of a robot with armature 0.05
    # on both hinges it moves off zero and predicts far better than the nominal parameters.
    env_id = "InvertedDoublePendulum-v5"
    nominal, real, predictor = (BatchSimulator(env_id) for _ in range(3))
    hinges = [j for j in range(real.model.njnt) if real.model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    real.model.dof_armature[[int(real.model.jnt_dofadr[j]) for j in hinges]] = 0.05
    params = parameters_of(predictor.model, ("actuator_gear", "joint_armature"), True, ("joint_armature",))
    added = [i for i, p in enumerate(params) if p.reference is not None]
    assert [params[i].name for i in added] == ["joint_armature+[*]"]
    physical = PhysicalModel(predictor.model, params)
    physical.apply(np.full(len(params), 0.5))  # below 1 an additive parameter adds nothing, never less
    assert np.all(predictor.model.dof_armature == 0.0)
    ident = PhysicsIdentifier(params, PhysicsConfig(additive=("joint_armature",)))
    rng = np.random.default_rng(0)
    weight = np.ones(nominal.state_dim)

    def transition():
        x = np.concatenate([rng.normal(0, 0.3, 3), rng.normal(0, 1.0, 3)])
        a = rng.uniform(-1, 1, (1, 1))
        return x, a, real.step(x, a)[0]

    for _ in range(300):
        x, a, nxt = transition()
        ident.observe(predictor, physical, x, a, nxt, weight, nominal.step(x, a)[0])
    assert ident.trusted and ident.scales[added[0]] > 1.001
    assert np.all(predictor.model.dof_armature[[int(real.model.jnt_dofadr[j]) for j in hinges]] > 0.0)
    errors = np.zeros(2)
    for _ in range(50):
        x, a, nxt = transition()
        errors += [np.sum((predictor.step(x, a)[0] - nxt) ** 2), np.sum((nominal.step(x, a)[0] - nxt) ** 2)]
    assert errors[0] < 0.2 * errors[1]


def test_a_fresh_controller_identifies_the_dry_friction_of_an_arm_within_one_episode():
    # Reacher's motors turn hinges without friction loss in the nominal model; the robot's have
    # 20 N m. By default the full model carries it as an additive parameter and a rival of its
    # own (the friction alone) competes with the gears: within the 50 steps of a fresh
    # controller's first episode the predictor uses the friction, at its value, and predicts
    # the robot's steps far better than the nominal model. (On this start the full model, its
    # estimate biased (friction 1.4, damping 4), takes over at the last step, after a push of
    # the second motor to 0.98: the steps before are checked, as well as the predictions.)
    ctrl = ResidualController.from_artifact("dim-sac-Reacher-v5", config=ResidualConfig(max_iter=1000, time_limit=10.0))
    env = make_env("Reacher-v5", scenario="reacher-friction-loss", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    identifier = ctrl.model.identifier
    friction = [p.quantity for p in identifier.parameters].index("joint_frictionloss")
    x, errors, used, done, t = ctrl.robot.measure(env, obs), [], [], False, 0
    while not done:
        a = ctrl.compute(obs)
        obs, _, terminated, truncated, _ = env.step(a)
        done, t, after = terminated or truncated, t + 1, ctrl.robot.measure(env, obs)
        if t > 30:  # the model in use now, against the nominal one, on this step
            w = ctrl.model.weight
            errors.append(
                [
                    np.sum((w * (ctrl.model.step(x, a) - after)) ** 2),
                    np.sum((w * (ctrl.nominal.step_one(x, a) - after)) ** 2),
                ]
            )
            used.append(ctrl.model.identifier.used_scales[friction])
        x = after
    # 20 N m: twice its reference of a tenth of the peak torque, from step 30 on
    assert np.mean(np.abs(np.array(used) - 2.0) < 0.1) >= 0.9
    ours, nominal = np.mean(errors, axis=0)
    assert ours < 0.1 * nominal


# -- learning after the action ----------------------------------------------------------------


def _fed(config: ResidualConfig, steps: int = 30) -> dict:
    """The identification after the same random transitions of an IDP whose motor is at 0.4x,
    fed to the controller's model step by step (the deferred learning waited for after each)."""
    from dimctrl.controllers.diagnostics import ResidualState

    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config)
    model, real = ctrl.model, BatchSimulator(ctrl.robot)
    real.model.actuator_gear[:, 0] *= 0.4
    rng, st = np.random.default_rng(3), ResidualState()
    x = np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 0.2, 3)])
    for k in range(steps):
        a = rng.uniform(-0.5, 0.5, 1)
        st.last_state, st.applied, st.sent, st.steps = x, a, [*st.sent, a], k + 1
        x = real.step_one(x, a)
        model.observe(st, x, np.zeros(1))
        model.start_learning()
        assert (model.settle() is not None) == model.deferred
    return model.identifier.state_dict()


def test_learning_after_the_action_learns_what_learning_before_it_does():
    # Deferred, the gate judges the step at once and the rest learns on the worker thread; on
    # the same transitions it reaches the same estimate as learning within the call.
    inline, deferred = _fed(ResidualConfig(deferred_learning="off")), _fed(ResidualConfig(deferred_learning="on"))
    assert inline["updates"] == deferred["updates"] == 30
    assert abs(np.exp(inline["simpler"]["log_scale"][0]) - 0.4) < 0.01  # the gears model placed the weak motor
    np.testing.assert_allclose(deferred["log_scale"], inline["log_scale"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(deferred["simpler"]["log_scale"], inline["simpler"]["log_scale"], rtol=0, atol=1e-9)
    assert deferred["selected"] == inline["selected"]


def test_on_hopper_the_identification_learns_after_the_action_and_readers_wait_for_it():
    ctrl = ResidualController.from_artifact("dim-sac-Hopper-v5")
    env = make_env("Hopper-v5", scenario="hopper-weak-actuators", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    assert ctrl.model.deferred  # by default where the identification's RK4 probes use the twin
    for k in range(6):
        obs, *_ = env.step(ctrl.compute(obs))
        if k > 0:  # from the second call on, a step to learn from: in flight once the action is out
            assert ctrl._model._learning is not None
    assert ctrl.identification_state()["updates"] == 5  # waited for: every transition learned from
    assert ctrl._model._learning is None and ctrl.settle() is None
    assert ctrl.model.deferred_us is not None and ctrl.model.deferred_us > 0


def test_an_error_of_the_deferred_learning_is_raised_by_the_next_call(monkeypatch):
    ctrl = ResidualController.from_artifact("dim-sac-Hopper-v5")
    env = make_env("Hopper-v5", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    obs, *_ = env.step(ctrl.compute(obs))

    def broken(*args, **kwargs):
        raise RuntimeError("the identification broke")

    monkeypatch.setattr(ctrl.model.identifier, "observe", broken)
    action = ctrl.compute(obs)  # its action is out; the learning fails on the worker meanwhile
    assert np.isfinite(action).all()
    obs, *_ = env.step(action)
    with pytest.raises(RuntimeError, match="the identification broke"):
        ctrl.compute(obs)
    monkeypatch.undo()
    assert np.isfinite(ctrl.compute(obs)).all()  # nothing left in flight: the next call goes on


@pytest.mark.parametrize("deferred", ["on", "off"])
def test_a_call_that_fails_after_measuring_its_step_still_learns_from_it(monkeypatch, deferred):
    # Inline the step is learned from before the plan; deferred, the learning starts even where
    # the plan raises, so the two agree on what was learned.
    ctrl = ResidualController.from_artifact("dim-sac-Hopper-v5", config=ResidualConfig(deferred_learning=deferred))
    env = make_env("Hopper-v5", scenario="hopper-weak-actuators", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    for _ in range(3):
        obs, *_ = env.step(ctrl.compute(obs))

    def broken(*args, **kwargs):
        raise RuntimeError("the plan broke")

    monkeypatch.setattr(ctrl.loop, "plan_step", broken)
    with pytest.raises(RuntimeError, match="the plan broke"):
        ctrl.compute(obs)
    assert ctrl.identification_state()["updates"] == 3  # the three transitions, the last one too


def test_deferred_learning_is_checked():
    with pytest.raises(ValueError, match="deferred_learning"):
        ResidualConfig(deferred_learning="later")  # type: ignore[arg-type]


def test_the_simpler_models_forget_faster_where_a_contact_can_occur_and_as_told():
    from dimctrl.settings import get_setting

    cases = (
        ("Hopper-v5", ResidualConfig(), 0.99),  # a contact can occur: the gears' shorter memory
        ("Hopper-v5", get_setting("h-mpc-long-gears").residual_config(), 0.999),
        ("InvertedDoublePendulum-v5", ResidualConfig(), 0.999),  # nothing touches: the full model's
    )
    for env_id, config, memory in cases:
        identifier = ResidualController.from_artifact(f"dim-sac-{env_id}", config=config).model.identifier
        assert identifier.full.config.forgetting == 0.999
        assert identifier.candidates
        assert [model.config.forgetting for _, model in identifier.candidates] == [memory] * len(identifier.candidates)
    for bad in (1.5, 0.0):
        with pytest.raises(ValueError, match="simpler_forgetting"):
            PhysicsConfig(simpler_forgetting=bad)


def test_a_velocity_past_the_observations_clip_is_acted_on_as_predicted_and_not_learned_from():
    # Hopper's foot turns past 10 rad/s on the stronger motors (1.5x); read as the clipped -10,
    # those steps took the gears model from 1.50 to 1.28 within eight steps (seed 100).
    ctrl = ResidualController.from_artifact("dim-sac-Hopper-v5", config=ResidualConfig(max_iter=1000, time_limit=10.0))
    env = make_env("Hopper-v5", scenario="hopper-strong-actuators", seed=100)
    obs, _ = env.reset(seed=100)
    ctrl.reset(obs)
    _, data = mujoco_handles(env)
    censored_steps, updates = 0, []
    for _ in range(92):
        true, before = data.qvel.copy(), ctrl.identification_state()["updates"]
        action = ctrl.compute(obs)
        past = np.abs(true) >= 10.0
        if past.any():
            censored_steps += 1
            acted = ctrl.state.last_state[6:]  # the state acted on: past the clip, nearer the truth
            assert (np.abs(acted[past]) > 10.0).all()
            assert (np.abs(acted[past] - true[past]) < np.abs(np.clip(true[past], -10, 10) - true[past])).all()
            updates.append(ctrl.identification_state()["updates"] - before)
        obs, *_ = env.step(action)
    assert censored_steps >= 3 and updates == [0] * len(updates)  # nothing learned from those steps
    np.testing.assert_allclose(ctrl.gain, 1.5, atol=0.02)  # the foot's gear too


def test_past_the_clip_takes_the_prediction_only_where_it_lies_beyond_the_clip_on_its_side():
    from dimctrl.controllers.diagnostics import ResidualState

    model = ResidualController.from_artifact("dim-sac-Hopper-v5").model
    x = np.concatenate([model.nominal.model.qpos0, np.zeros(model.nominal.nv)])
    st = ResidualState()
    censored = np.zeros_like(x, dtype=bool)
    censored[[6, 11]] = True
    read = x.copy()
    read[6], read[11] = 10.0, -10.0
    np.testing.assert_array_equal(model.past_the_clip(st, read, censored), read)  # no last step: as read
    st.last_state, st.applied = x, np.zeros(3)
    predicted = model.step(x, np.zeros(3))
    predicted_past = predicted.copy()
    predicted_past[6], predicted_past[11] = 14.0, 3.0  # past the clip on its side; on the other side
    model.step = lambda *_: predicted_past  # type: ignore[method-assign]
    out = model.past_the_clip(st, read, censored)
    assert out[6] == 14.0 and out[11] == -10.0  # the prediction past the clip, else the clip itself
    np.testing.assert_array_equal(np.delete(out, [6, 11]), np.delete(read, [6, 11]))
