import numpy as np
import pytest
import torch

from dimctrl.agents.sac import SAC
from dimctrl.artifacts import load_model
from dimctrl.config import EnsembleConfig, FitConfig, MBPOConfig, SACConfig, TrainConfig, rollout_length
from dimctrl.models.ensemble import ProbabilisticEnsemble
from dimctrl.training.buffer import ReplayBuffer
from dimctrl.training.dyna import Dyna
from dimctrl.training.trainer import Trainer, load_checkpoint

TINY_MBPO = MBPOConfig(
    ensemble=EnsembleConfig(members=3, elites=2, hidden=(32, 32)),
    fit=FitConfig(max_epochs=3, patience=2),
    epoch_length=100,
    rollouts_per_step=16,
    rollout_schedule=(0, 2, 1, 3),
)


def _config(algo="mbpo", steps=400, **kw):
    return TrainConfig(
        env_id="InvertedPendulum-v5",
        algo=algo,
        steps=steps,
        learning_starts=100,
        updates_per_step=2,
        eval_every=200,
        eval_episodes=1,
        sac=SACConfig(hidden=(32, 32), batch_size=32),
        mbpo=TINY_MBPO,
        **kw,
    )


def _real_buffer(n=300, seed=0):
    real = ReplayBuffer(4, 1, n)
    rng = np.random.default_rng(seed)
    for _ in range(n):
        s, a = rng.normal(0, 0.05, 4), rng.uniform(-3, 3, 1)
        real.add(s, a, 1.0, s + 0.01 * np.r_[a, a, a, a], False, rng.uniform(-3, 3, 1))
    return real


def test_rollout_length_follows_mbpos_linear_schedule():
    schedule = (20, 100, 1, 15)
    assert [rollout_length(schedule, e) for e in (0, 20, 60, 100, 500)] == [1, 1, 8, 15, 15]
    assert rollout_length((1, 1, 1, 1), 50) == 1
    with pytest.raises(ValueError, match="rollout_schedule"):
        MBPOConfig(rollout_schedule=(10, 5, 1, 1))


def test_tiny_mbpo_run_end_to_end(tmp_path):
    trainer = Trainer(_config(), tmp_path / "run", show_progress=False)
    summary = trainer.run()
    dyna = trainer.dyna
    assert summary["steps"] == 400 and summary["updates"] == 2 * 301
    assert isinstance(dyna, Dyna) and isinstance(dyna.model, ProbabilisticEnsemble)
    assert dyna.fits == 4 and dyna.rollout_length == 3  # epochs 0..3 on the schedule 1 -> 3 over epochs 0..2
    # The buffer holds more than one step per start state: rollouts went on.
    assert len(dyna.buffer) > 16 * 100
    assert isinstance(load_model(tmp_path / "run", env_id="InvertedPendulum-v5"), ProbabilisticEnsemble)
    header = (tmp_path / "run" / "train.csv").read_text().splitlines()[0]
    assert "model_rollout_length" in header and "model_discarded" in header
    resumed = Trainer.resume(tmp_path / "run", steps=500, show_progress=False)
    assert resumed.dyna is not None and resumed.dyna.fits == 4
    assert load_checkpoint(tmp_path / "run")["dyna"]["fits"] == 4


def test_k_step_rollouts_continue_from_predictions_and_stop_at_termination():
    dyna = Dyna("InvertedPendulum-v5", 4, 1, TINY_MBPO, seed=0, device=torch.device("cpu"))
    real = _real_buffer()
    dyna.refit(real)
    dyna.fits = 10  # past the schedule's end: 3-step rollouts
    agent = SAC(4, -3 * np.ones(1), 3 * np.ones(1), SACConfig(hidden=(16,)), 0)
    dyna.rollout(real, agent)
    b = dyna.buffer.rows()
    n = len(dyna.buffer)
    assert 16 < n <= 3 * 16
    # The first 16 rows start at real states; every later one where an earlier imagined
    # step ended without terminating.
    real_states = real.rows().obs
    for row in b.obs[:16]:
        assert bool(((real_states - row).abs().amax(-1) < 1e-6).any())
    for row in b.obs[16:]:
        match = (b.next_obs - row).abs().amax(-1) < 1e-6
        assert bool(match.any()) and not bool(b.terminated[match].bool().any())


def test_non_finite_predictions_are_dropped_and_counted():
    dyna = Dyna("InvertedPendulum-v5", 4, 1, TINY_MBPO, seed=0, device=torch.device("cpu"))
    real = _real_buffer()
    dyna.refit(real)
    original = dyna.model.predict

    def broken(s, a_prev, a, generator=None):
        out = original(s, a_prev, a, generator=generator)
        out[::2] = float("nan")  # every other row diverges
        return out

    dyna.model.predict = broken  # type: ignore[method-assign]
    agent = SAC(4, -3 * np.ones(1), 3 * np.ones(1), SACConfig(hidden=(16,)), 0)
    dyna.rollout(real, agent)
    assert dyna.discarded == 8 and len(dyna.buffer) > 0
    assert bool(torch.isfinite(dyna.buffer.rows().next_obs).all())
    assert dyna.metrics()["model/discarded"] == 8


def test_sampling_reads_only_the_retained_newest_rows():
    buf = ReplayBuffer(1, 1, 10)
    for i in range(10):
        buf.add(np.array([i]), np.zeros(1), 0.0, np.zeros(1), False, np.zeros(1))
    b = buf.sample(200, torch.Generator().manual_seed(0), newest=3)
    assert set(b.obs[:, 0].tolist()) == {7.0, 8.0, 9.0}
