import numpy as np
import pytest
import torch

from dimctrl.artifacts import load_model, load_policy
from dimctrl.config import DynaConfig, FitConfig, ModelConfig, SACConfig, TrainConfig
from dimctrl.errors import DimctrlError
from dimctrl.training.buffer import ReplayBuffer
from dimctrl.training.dyna import Dyna
from dimctrl.training.trainer import Trainer, load_checkpoint

TINY_DYNA = DynaConfig(
    model=ModelConfig("affine", hidden=(32, 32)),
    fit=FitConfig(max_epochs=3, patience=2),
    epoch_length=100,
    rollouts_per_step=16,
)


def _config(steps=300, **kw):
    return TrainConfig(
        env_id="InvertedPendulum-v5",
        algo="dim-sac",
        steps=steps,
        learning_starts=100,
        updates_per_step=2,
        eval_every=150,
        eval_episodes=1,
        sac=SACConfig(hidden=(32, 32), batch_size=32),
        dyna=TINY_DYNA,
        **kw,
    )


def test_tiny_dim_sac_run_end_to_end(tmp_path):
    trainer = Trainer(_config(), tmp_path / "run", show_progress=False)
    summary = trainer.run()
    assert summary["steps"] == 300 and summary["updates"] == 2 * 201
    assert trainer.dyna is not None and trainer.dyna.fits == 3  # at steps 100, 200 and 300
    assert len(trainer.dyna.buffer) == 16 * 100  # one epoch of one-step rollouts retained
    # The artifact carries policy and model together.
    policy = load_policy(tmp_path / "run")
    model = load_model(tmp_path / "run", env_id="InvertedPendulum-v5")
    obs = np.zeros(4)
    A, B = model.linearize(obs, np.zeros(1))
    assert A.shape == (4, 4) and B.shape == (4, 1) and policy.act(obs).shape == (1,)
    assert policy.metadata["model"]["config"]["form"] == "affine"
    header = (tmp_path / "run" / "train.csv").read_text().splitlines()[0]
    assert "model_holdout_error" in header


def test_an_ensemble_model_trains_and_comes_back_from_the_artifact(tmp_path):
    from dataclasses import replace

    model_config = ModelConfig("affine", hidden=(32, 32), loss="nll", members=3)
    cfg = replace(_config(steps=200), dyna=replace(TINY_DYNA, model=model_config))
    trainer = Trainer(cfg, tmp_path / "run", show_progress=False)
    trainer.run()
    model = load_model(tmp_path / "run", env_id="InvertedPendulum-v5")
    assert model.config == model_config and model.ensemble
    s, ap, a = torch.zeros(5, 4), torch.zeros(5, 1), torch.ones(5, 1)
    assert trainer.dyna is not None
    torch.testing.assert_close(model.predict(s, ap, a), trainer.dyna.model.predict(s, ap, a))


def test_dim_sac_resumes_with_its_model_and_model_buffer(tmp_path):
    Trainer(_config(steps=200), tmp_path / "run", show_progress=False).run()
    ckpt = load_checkpoint(tmp_path / "run")
    assert ckpt["dyna"]["fits"] == 2 and ckpt["dyna"]["buffer"]["size"] == 1600
    resumed = Trainer.resume(tmp_path / "run", steps=300, show_progress=False)
    assert resumed.dyna is not None and resumed.dyna.fits == 2 and len(resumed.dyna.buffer) == 1600
    summary = resumed.run()
    assert summary["steps"] == 300 and resumed.dyna.fits == 3


def test_imagined_transitions_follow_the_model_and_the_task_functions():
    dyna = Dyna("InvertedPendulum-v5", 4, 1, TINY_DYNA, seed=0, device=torch.device("cpu"))
    real = ReplayBuffer(4, 1, 200)
    rng = np.random.default_rng(0)
    for _ in range(200):
        real.add(
            rng.normal(0, 0.05, 4), rng.uniform(-3, 3, 1), 1.0, rng.normal(0, 0.05, 4), False, rng.uniform(-3, 3, 1)
        )
    dyna.refit(real)
    from dimctrl.agents.sac import SAC

    agent = SAC(4, -3 * np.ones(1), 3 * np.ones(1), SACConfig(hidden=(16,)), 0)
    dyna.rollout(real, agent)
    b = dyna.buffer.rows()
    assert len(dyna.buffer) == 16
    torch.testing.assert_close(dyna.model.predict(b.obs, b.prev_action, b.action), b.next_obs)
    expected = (b.next_obs[:, 1].abs() <= 0.2).float()
    torch.testing.assert_close(b.reward, expected)
    mixed = dyna.sample(real, 20, torch.Generator().manual_seed(0))
    assert mixed.obs.shape == (20, 4)


def test_the_oracle_imagines_what_the_simulator_does():
    from dataclasses import replace

    import gymnasium as gym

    from dimctrl.agents.sac import SAC

    env = gym.make("InvertedPendulum-v5")
    real = ReplayBuffer(4, 1, 200)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    while len(real) < 200:
        action = rng.uniform(-3, 3, 1)
        nxt, reward, terminated, truncated, _ = env.step(action)
        real.add(obs, action, reward, nxt, terminated, np.zeros(1))
        obs = env.reset()[0] if terminated or truncated else nxt
    dyna = Dyna("InvertedPendulum-v5", 4, 1, replace(TINY_DYNA, oracle=True), seed=0, device=torch.device("cpu"))
    dyna.refit(real)  # the model is still fitted (and saved), but not imagined with
    agent = SAC(4, -3 * np.ones(1), 3 * np.ones(1), SACConfig(hidden=(16,)), 0)
    dyna.rollout(real, agent)
    b = dyna.buffer.rows()
    for i in range(4):  # each imagined step is the environment's step from that state
        env.reset(seed=0)
        s = b.obs[i].double().numpy()
        env.unwrapped.set_state(s[:2], s[2:])
        expected = env.step(b.action[i].numpy())[0]
        np.testing.assert_allclose(b.next_obs[i].numpy(), expected, atol=1e-5)
    assert not torch.allclose(dyna.model.predict(b.obs, b.prev_action, b.action), b.next_obs, atol=1e-3)


def test_a_task_without_known_functions_learns_its_reward():
    dyna = Dyna("dmc:cartpole-balance", 5, 1, TINY_DYNA, seed=0, device=torch.device("cpu"))
    assert (dyna.outcomes.reward_source, dyna.outcomes.termination_source) == ("learned", "never")
    with pytest.raises(DimctrlError, match="use --reward learned"):
        Dyna("dmc:cartpole-balance", 5, 1, TINY_DYNA, seed=0, device=torch.device("cpu"), reward="known")


def test_policy_without_model_says_so(tmp_path):
    from dimctrl.errors import ArtifactError

    cfg = TrainConfig(
        env_id="InvertedPendulum-v5", steps=120, learning_starts=100, eval_every=0, sac=SACConfig(hidden=(8,))
    )
    Trainer(cfg, tmp_path / "run", show_progress=False).run()
    with pytest.raises(ArtifactError, match="holds no dynamics model"):
        load_model(tmp_path / "run")
