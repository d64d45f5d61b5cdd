"""The closed loop: its linearisation held over a few steps (``ResidualConfig.relinearize``), a
plan kept for the steps after it (``ResidualConfig.replan``) and the cautious first action
(``ResidualConfig.initial_gain``)."""

from __future__ import annotations

import itertools
from concurrent.futures import Executor, Future
from dataclasses import replace

import numpy as np
import pytest

from dimctrl.controllers.horizon import ResidualConfig, ResidualController
from dimctrl.envs import make_env


def _counting(ctrl):
    """Count the controller's fresh linearisations (the real method, called through)."""
    calls = []
    linearize = ctrl.loop.linearize

    def counted(*args, **kwargs):
        calls.append(ctrl.state.steps)
        return linearize(*args, **kwargs)

    ctrl.loop.linearize = counted
    return calls


def _run(ctrl, steps, seed=0, scenario=None):
    env = make_env("InvertedDoublePendulum-v5", scenario=scenario, seed=seed)
    obs, _ = env.reset(seed=seed)
    ctrl.reset(obs)
    total = 0.0
    for _ in range(steps):
        obs, r, terminated, truncated, _ = env.step(ctrl.compute(obs))
        total += r
        assert not (terminated or truncated)
    return total


@pytest.mark.parametrize("every", [1, 3])
def test_the_linearisation_is_made_every_relinearize_steps_on_a_steady_robot(every):
    ctrl = ResidualController.from_artifact(
        "dim-sac-InvertedDoublePendulum-v5", config=ResidualConfig(relinearize=every, replan=1)
    )  # a plan (and so a linearisation where not held) at every step
    calls = _counting(ctrl)
    total = _run(ctrl, 30)
    # Held for ``every`` steps at most; on the nominal robot the gears-only model's estimate (a
    # motor read as 0.89 from the integrators' difference) moves once, at its first trust.
    assert calls[0] == 0 and all(0 < b - a <= every for a, b in itertools.pairwise(calls))
    assert len(calls) == 30 if every == 1 else len(calls) <= 30 // every + 2
    assert total > 0.99 * 30 * 9.35
    assert ctrl.diagnostics.status in ("solved", "unconstrained", "active set")


def test_a_move_of_the_parameters_in_use_makes_a_new_linearisation():
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=ResidualConfig(relinearize=10))
    calls = _counting(ctrl)
    _run(ctrl, 40, seed=1, scenario="idp-weak-actuator")
    # The weak motor is identified and trusted within the first steps, and its estimate moves
    # by more than 1% several times as it settles: each move linearises anew.
    assert calls[0] == 0 and len(calls) < 40
    assert any(b - a < 10 for a, b in itertools.pairwise(calls))  # before the ten steps ran out
    assert abs(ctrl.gain[0] - 1.0) > 0.1
    before = len(calls)
    _run(ctrl, 3, seed=2, scenario="idp-weak-actuator")
    assert calls[before] == 0  # an episode starts from a new linearisation


_REPLAN = ResidualConfig(replan=3, max_iter=1000, time_limit=10.0)  # repeatable on a busy machine


def _statuses(ctrl, steps, seed=0, scenario=None, kick=None):
    """Each step's status and action; ``kick`` (step, push): the cart's velocity pushed there."""
    env = make_env("InvertedDoublePendulum-v5", scenario=scenario, seed=seed)
    obs, _ = env.reset(seed=seed)
    ctrl.reset(obs)
    out = []
    for k in range(steps):
        if kick is not None and k == kick[0]:
            data = env.unwrapped.data
            data.qvel[0] += kick[1]
            obs = env.unwrapped._get_obs()
        action = ctrl.compute(obs)
        out.append((ctrl.diagnostics.status, action, obs))
        obs, _, terminated, truncated, _ = env.step(action)
        assert not (terminated or truncated)
    return out


def test_a_plan_is_kept_for_replan_steps_at_most_and_with_replan_1_never():
    steady = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=_REPLAN)
    run = _statuses(steady, 60, scenario="idp-weak-actuator")
    reused = [status == "reused" for status, _, _ in run]
    assert not reused[0] and sum(reused) >= 10  # a balanced robot keeps its plans
    assert all(not all(reused[k : k + 3]) for k in range(len(reused) - 2))  # two in a row at most
    every = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=replace(_REPLAN, replan=1))
    assert all(status != "reused" for status, _, _ in _statuses(every, 30, scenario="idp-weak-actuator"))


def test_without_feedback_a_kept_plans_action_is_the_policys_at_the_measured_state_plus_the_planned_residual():
    config = replace(_REPLAN, replan_feedback=False)
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config)
    env = make_env("InvertedDoublePendulum-v5", scenario="idp-weak-actuator", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    checked = 0
    for _ in range(60):
        plan = ctrl.loop._plan
        planned = None if plan is None else (plan.u[plan.age + 1].copy(), plan.gain.copy())
        action = ctrl.compute(obs)
        if ctrl.diagnostics.status == "reused" and planned is not None:
            u, gain = planned
            pretrained = ctrl.loop.policy_actions(obs[None], None)[0] / gain
            np.testing.assert_allclose(action, np.clip(pretrained + u, -1.0, 1.0), atol=1e-12)
            checked += 1
        obs, *_ = env.step(action)
    assert checked >= 10


def test_with_replan_feedback_a_kept_residual_is_corrected_by_the_plans_lqr_gain():
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=_REPLAN)  # the default
    env = make_env("InvertedDoublePendulum-v5", scenario="idp-weak-actuator", seed=0)
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs)
    corrections = []
    for _ in range(60):
        plan = ctrl.loop._plan
        action = ctrl.compute(obs)
        if ctrl.diagnostics.status == "reused":
            k = plan.age
            delta = np.zeros(ctrl.nx)  # the plan's residuals' effect on its prediction
            for j in range(k):
                delta = plan.A[j] @ delta + plan.B[j] @ plan.u[j]
            off = ctrl.nominal.state_of(obs)[0] - plan.xb[k] - delta
            u = plan.u[k] - plan.gains[k] @ off
            pretrained = ctrl.loop.policy_actions(obs[None], None)[0] / plan.gain
            np.testing.assert_allclose(action, np.clip(pretrained + u, -1.0, 1.0), atol=1e-12)
            corrections.append(float(np.abs(plan.gains[k] @ off).max()))
        obs, _, terminated, truncated, _ = env.step(action)
        assert not (terminated or truncated)
    assert len(corrections) >= 10 and max(corrections) > 1e-4  # kept plans, and corrected ones


def test_a_state_off_the_plans_prediction_is_planned_for_anew():
    # A push to the cart just before a step that keeps its plan: the measured state leaves the
    # plan's prediction, so that step solves a new plan.
    def run(kick=None):
        ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=_REPLAN)
        return [status for status, _, _ in _statuses(ctrl, 60, scenario="idp-weak-actuator", kick=kick)]

    quiet = run()
    k = next(k for k in range(40, 60) if quiet[k] == "reused")
    kicked = run((k, 0.3))
    assert kicked[:k] == quiet[:k] and kicked[k] in ("solved", "unconstrained", "active set")


def test_replan_settings_are_checked():
    with pytest.raises(ValueError, match="replan"):
        ResidualConfig(replan=0)
    with pytest.raises(ValueError, match="replan_tolerance"):
        ResidualConfig(replan_tolerance=-1.0)


def _first_steps(ctrl, steps, seed=0, scenario=None):
    """The actions of an episode's first ``steps``, the policy's own beside them, and the status."""
    env = make_env("InvertedDoublePendulum-v5", scenario=scenario, seed=seed)
    obs, _ = env.reset(seed=seed)
    ctrl.reset(obs)
    out = []
    for _ in range(steps):
        action = ctrl.compute(obs)
        pretrained = ctrl.loop.policy_actions(obs[None], None)[0]
        out.append((action[0], pretrained[0], ctrl.diagnostics.status))
        obs, *_ = env.step(action)
    return out


def test_the_first_action_on_a_robot_nothing_is_known_of_is_the_cautious_gain_correction():
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")
    (a0, pretrained0, status0), (_, _, status1) = _first_steps(ctrl, 2, seed=2)
    # Seed 2's first pretrained action is well inside the range: divided by the prior 1.5.
    assert abs(pretrained0) > 0.1 and a0 == pytest.approx(pretrained0 / 1.5, rel=1e-9)
    assert status0 == "cautious" and status1 != "cautious"  # from the first update on, the residual
    # Kept over episodes: the next episode starts from what was learned, with no caution.
    assert _first_steps(ctrl, 1, seed=3)[0][2] != "cautious"


@pytest.mark.parametrize(
    "config, oracle",
    [(ResidualConfig(initial_gain=1.0), False), (ResidualConfig(feedforward="none"), False), (ResidualConfig(), True)],
)
def test_no_caution_where_it_is_turned_off_without_the_feedforward_and_for_the_ceiling(config, oracle):
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config, ceiling=oracle)
    if oracle:  # the ceiling knows the robot: a 2x motor
        ctrl.set_true_model(make_env("InvertedDoublePendulum-v5", scenario="idp-strong-actuator").unwrapped.model)
    (a0, pretrained0, status0), *_ = _first_steps(ctrl, 1, seed=2, scenario="idp-strong-actuator")
    assert status0 != "cautious"
    if oracle:  # the true gears' feed-forward, and a small residual on top
        assert a0 == pytest.approx(pretrained0 / 2.0, abs=0.02)
    else:  # the pretrained action itself (the prediction is the nominal robot's)
        assert a0 == pytest.approx(pretrained0, abs=1e-12)


def test_the_cautious_first_action_holds_a_fresh_start_on_a_stronger_motor():
    # Seed 0 on the 2x motor: the pretrained first push (initial_gain 1) loses the poles within
    # the first tens of steps, the cautious one holds them.
    held = {}
    for gain in (1.0, 1.5):
        config = ResidualConfig(initial_gain=gain, max_iter=1000, time_limit=10.0)
        ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config)
        env = make_env("InvertedDoublePendulum-v5", scenario="idp-strong-actuator", seed=0)
        obs, _ = env.reset(seed=0)
        ctrl.reset(obs)
        steps, ended = 0, False
        while steps < 100 and not ended:
            obs, _, terminated, truncated, _ = env.step(ctrl.compute(obs))
            steps, ended = steps + 1, terminated or truncated
        held[gain] = steps
    assert held[1.0] < 100 and held[1.5] == 100


class _Inline(Executor):
    """Runs each task at once, on the calling thread."""

    def submit(self, fn, /, *args, **kwargs):
        done = Future()
        done.set_result(fn(*args, **kwargs))
        return done


def test_the_helper_thread_changes_no_action_on_hopper(monkeypatch):
    """The reference on the helper thread, half the probes (the Jacobians', the identification's
    on its twin copy, the delay bank's candidates), the identification's nominal prediction and
    a kept plan's feedback gains there give
    the same actions as the same work on this thread (OSQP's time limit lifted: the solves
    then run to the same iterate)."""
    actions, kept = {}, {}
    for where in ("helper", "inline"):
        if where == "inline":
            monkeypatch.setattr("dimctrl.controllers.closed_loop.helper", _Inline)
            monkeypatch.setattr("dimctrl.estimators.physics_id.helper", _Inline)
        ctrl = ResidualController.from_artifact("dim-sac-Hopper-v5", mode="mpc", config=ResidualConfig(time_limit=1.0))
        assert ctrl.loop._side_rollouts and ctrl.loop._side_probes  # auto: Hopper's copies plan with RK4
        assert ctrl.model._twin is not None and isinstance(ctrl.model._twin.pool, _Inline) == (where == "inline")
        env = make_env("Hopper-v5", scenario="hopper-weak-actuators", seed=3)
        obs, _ = env.reset(seed=3)
        ctrl.reset(obs)
        actions[where] = []
        kept[where] = 0
        for _ in range(25):
            actions[where].append(ctrl.compute(obs))
            kept[where] += ctrl.diagnostics.status == "reused"
            obs, _, terminated, truncated, _ = env.step(actions[where][-1])
            assert not (terminated or truncated)
    assert all((a == b).all() for a, b in zip(actions["helper"], actions["inline"], strict=True))
    assert kept["helper"] == kept["inline"] >= 5  # kept plans, corrected by gains made on either thread


@pytest.mark.parametrize(("env_id", "side", "used"), [
    ("InvertedDoublePendulum-v5", "auto", False), ("InvertedDoublePendulum-v5", "on", True),
    ("Hopper-v5", "off", False),
])  # fmt: skip
def test_auto_uses_the_helper_thread_where_the_copies_plan_with_rk4(env_id, side, used):
    ctrl = ResidualController.from_artifact(f"dim-sac-{env_id}", mode="mpc", config=ResidualConfig(side_thread=side))
    assert ctrl.loop._side_rollouts == used and ctrl.loop._side_probes == used
    assert ctrl.model.side_physics == used and (ctrl.model._twin is not None) == used  # the identification's twin


def test_an_unknown_side_thread_setting_is_refused_by_name():
    with pytest.raises(ValueError, match="side_thread"):
        ResidualConfig(side_thread="both")
