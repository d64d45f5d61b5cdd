import numpy as np
import pytest
import torch

from dimctrl.artifacts import load_model, load_policy
from dimctrl.config import DynaConfig, FitConfig, ModelConfig, SACConfig, TrainConfig
from dimctrl.envs import make_env
from dimctrl.envs.incremental import IncrementalActions
from dimctrl.errors import DimctrlError, ObservationError
from dimctrl.training.trainer import Trainer


def test_the_view_holds_the_previous_action_and_each_step_moves_it_by_at_most_the_limit():
    env = IncrementalActions(make_env("InvertedPendulum-v5"), limit=0.2)  # actions in [-3, 3]: 1.2 per step
    assert env.observation_space.shape == (5,) and env.action_space.shape == (1,)
    obs, _ = env.reset(seed=0)
    assert obs[4] == 0.0
    applied = []
    for u in (1.0, 1.0, -0.5, 1.0, 1.0, 1.0, 1.0):
        obs, _, terminated, _, info = env.step(np.array([u], np.float32))
        applied.append(float(info["action"][0]))
        assert obs[4] == pytest.approx(applied[-1])
        if terminated:
            break
    expected = np.clip(np.cumsum([1.2, 1.2, -0.6, 1.2, 1.2, 1.2, 1.2]), -3, 3)[: len(applied)]
    np.testing.assert_allclose(applied, expected, rtol=1e-6)
    obs, _ = env.reset(seed=1)
    assert obs[4] == 0.0  # a new episode starts from rest
    with pytest.raises(ValueError, match="increment limit"):
        IncrementalActions(make_env("InvertedPendulum-v5"), limit=0.0)


def _config(algo, steps=300):
    return TrainConfig(
        env_id="InvertedPendulum-v5", algo=algo, policy="incremental", steps=steps, learning_starts=100,
        updates_per_step=2, eval_every=150, eval_episodes=1, sac=SACConfig(hidden=(32, 32), batch_size=32),
        dyna=DynaConfig(model=ModelConfig("affine", hidden=(32, 32)), fit=FitConfig(max_epochs=3, patience=2),
                        epoch_length=100, rollouts_per_step=16),
    )  # fmt: skip


@pytest.fixture(scope="module")
def dim_sac_run(tmp_path_factory):
    """A tiny incremental DIM-SAC run on InvertedPendulum: the trainer and its folder."""
    folder = tmp_path_factory.mktemp("incremental") / "run"
    trainer = Trainer(_config("dim-sac"), folder, show_progress=False)
    trainer.run()
    return trainer, folder


def test_an_incremental_dim_sac_run_fits_the_robots_model_and_saves_an_incremental_policy(dim_sac_run):
    trainer, folder = dim_sac_run
    dyna, inc = trainer.dyna, trainer.increments
    assert dyna is not None and inc is not None and trainer.agent.obs_dim == 5
    model = load_model(folder)
    assert (model.obs_dim, model.action_dim) == (4, 1)  # the robot's state, not the agent's view
    # Imagined transitions are in the agent's view; their action part is the applied action.
    b = dyna.buffer.rows()
    torch.testing.assert_close(b.next_obs[:, 4:], inc.applied(b.obs, b.action))
    # The newest ones (after the last refit) are the model's prediction from the robot's (s, a_prev, a).
    last = dyna.buffer.storage[dyna.buffer.pos - 16 : dyna.buffer.pos]
    newest = dyna.buffer.view(last)
    s, a_prev, a = newest.obs[:, :4], newest.obs[:, 4:], newest.next_obs[:, 4:]
    torch.testing.assert_close(newest.next_obs[:, :4], dyna.model.predict(s, a_prev, a))
    policy = load_policy(folder)
    assert policy.increment_limit == pytest.approx(0.2) and (policy.obs_dim, policy.action_dim) == (4, 1)
    prev = np.array([2.9])
    action = policy.act(np.zeros(4), prev)
    assert 1.7 - 1e-6 <= action[0] <= 3.0  # within one increment (1.2) of the previous action, inside the box
    assert policy.act(np.zeros((3, 4)), np.zeros((3, 1))).shape == (3, 1)
    with pytest.raises(ObservationError, match="incremental: call act"):
        policy.act(np.zeros(4))
    with pytest.raises(ObservationError, match="previous action"):
        policy.act(np.zeros(4), np.zeros(2))


def _episode(controller, policy, steps=25):
    """Actions of ``controller`` on InvertedPendulum and what the policy alone would do there,
    given the action applied a step earlier (rest before the first)."""
    env = make_env("InvertedPendulum-v5", seed=3)
    obs, _ = env.reset(seed=3)
    controller.reset(obs)
    prev, out = np.zeros(1), []
    for _ in range(steps):
        action = controller.compute(obs)
        out.append((action, policy.act(obs, prev)))
        obs, _, terminated, _, _ = env.step(action.astype(np.float32))
        prev = action
        if terminated:
            break
    return np.array(out)


def test_the_controllers_run_an_incremental_policy_on_the_previous_applied_action(dim_sac_run):
    from dimctrl.baselines.one_step import OneStepConfig, OneStepController
    from dimctrl.controllers.config import ResidualConfig
    from dimctrl.controllers.horizon import ResidualController
    from dimctrl.errors import ControllerError
    from dimctrl.finetune import controller_config
    from dimctrl.frozen import FrozenPolicy

    _, folder = dim_sac_run
    policy = load_policy(folder)
    frozen = FrozenPolicy(policy)
    assert frozen.incremental and frozen.rest.tolist() == [0.0]
    obs, prev = np.random.default_rng(0).normal(size=(2, 5, 4)), np.linspace(-3, 3, 5)[:, None]
    np.testing.assert_allclose(frozen(obs[0], prev), policy.act(obs[0], prev), atol=1e-5)
    with pytest.raises(ControllerError, match="previous action"):
        frozen(obs[0])
    # Without a residual the controllers act as the policy does, fed the applied action.
    plain = controller_config("none", OneStepConfig())  # finetune's "none": no residual, no identification
    pairs = _episode(OneStepController.from_artifact(folder, config=plain), policy)
    np.testing.assert_allclose(pairs[:, 0], pairs[:, 1], atol=1e-5)
    # On the nominal robot the horizon residual's prediction is its reference: no residual. The
    # copies integrate as the robot does (RK4): with the default Euler copies the identification
    # may take up their model error near a fall, which is not what this test is about. Nor is
    # the cautious first action, which this briefly trained policy's loop may call for (a
    # doubled first push that it does not absorb): initial_gain=1 keeps the policy's own.
    exact = ResidualConfig(integrator="model", initial_gain=1.0)
    pairs = _episode(ResidualController.from_artifact(folder, mode="lqr", config=exact), policy)
    np.testing.assert_allclose(pairs[:, 0], pairs[:, 1], atol=1e-5)


def test_mnm_and_a_mismatched_init_refuse_incremental_policies_with_a_clear_error(tmp_path):
    Trainer(_config("sac", steps=150), tmp_path / "run", show_progress=False).run()
    with pytest.raises(DimctrlError, match="not implemented for mnm"):
        Trainer(_config("mnm"), tmp_path / "other", show_progress=False)
    absolute = TrainConfig(env_id="InvertedPendulum-v5", steps=120, init_from=str(tmp_path / "run"),
                           sac=SACConfig(hidden=(32, 32)))  # fmt: skip
    with pytest.raises(DimctrlError, match="an incremental policy, but this run trains --policy absolute"):
        Trainer(absolute, tmp_path / "third", show_progress=False)
