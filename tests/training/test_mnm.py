import numpy as np
import torch

from dimctrl.agents.sac import SAC
from dimctrl.batch import Batch
from dimctrl.config import MnMConfig, SACConfig
from dimctrl.training.mnm import MnM, RatioClassifier
from dimctrl.training.trainer import Trainer

from .test_mbpo import TINY_MBPO, _config, _real_buffer


def _transitions(n, shift, gen):
    s = torch.randn(n, 4, generator=gen)
    a = torch.rand(n, 1, generator=gen) * 6 - 3
    nxt = s + 0.1 * torch.randn(n, 4, generator=gen) + shift
    return Batch(s, a, torch.ones(n), nxt, torch.zeros(n), a)


def test_the_classifier_separates_clearly_distinguishable_real_and_model_transitions():
    torch.manual_seed(0)
    clf = RatioClassifier(4, 1, MnMConfig(classifier_hidden=(64, 64), classifier_lr=1e-3))
    gen = torch.Generator().manual_seed(0)
    clf.set_scales(_transitions(1000, 0.0, gen))
    for _ in range(300):  # real: s' = s + noise; model: the same states and actions, s' moved by 1
        clf.update(_transitions(128, 0.0, gen), _transitions(128, 1.0, gen), gen)
    real, fake = _transitions(500, 0.0, gen), _transitions(500, 1.0, gen)
    with torch.no_grad():
        r_real, r_fake = clf.log_ratio(real), clf.log_ratio(fake)
    accuracy = 0.5 * ((r_real > 0).float().mean() + (r_fake < 0).float().mean())
    assert accuracy > 0.95
    assert r_real.mean() > 1.0 and r_fake.mean() < -1.0


def test_the_classifier_cannot_separate_identical_distributions():
    torch.manual_seed(0)
    clf = RatioClassifier(4, 1, MnMConfig(classifier_hidden=(64, 64), classifier_lr=1e-3))
    gen = torch.Generator().manual_seed(1)
    clf.set_scales(_transitions(1000, 0.0, gen))
    for _ in range(300):
        clf.update(_transitions(128, 0.0, gen), _transitions(128, 0.0, gen), gen)
    with torch.no_grad():
        ratio = clf.log_ratio(_transitions(1000, 0.0, gen))
    assert ratio.abs().mean() < 0.5


def test_model_transitions_get_the_log_ratio_added_to_their_reward_and_real_ones_do_not():
    mnm = MnM("InvertedPendulum-v5", 4, 1, TINY_MBPO, MnMConfig(), gamma=0.99, seed=0, device=torch.device("cpu"))
    real = _real_buffer()
    agent = SAC(4, -3 * np.ones(1), 3 * np.ones(1), SACConfig(hidden=(16,)), 0)
    mnm.refit(real, agent)
    mnm.rollout(real, agent)
    batch = mnm.sample(real, 100, torch.Generator().manual_seed(0))
    n_real = round(TINY_MBPO.real_ratio * 100)
    assert torch.equal(batch.reward[:n_real], torch.ones(n_real))  # the real buffer's rewards
    model_rows = Batch(*(getattr(batch, f)[n_real:] for f in Batch.__dataclass_fields__))
    with torch.no_grad():
        ratio = mnm.classifier.log_ratio(model_rows).clamp(-10, 10)
    raw = (model_rows.next_obs[:, 1].abs() <= 0.2).float()  # the task's reward of those rows
    torch.testing.assert_close(batch.reward[n_real:], raw + ratio)
    assert set(mnm.metrics()) >= {"mnm/classifier_loss", "mnm/classifier_accuracy", "mnm/log_ratio"}


def test_the_model_steps_on_the_bound_move_the_model_and_nothing_else():
    mnm = MnM("InvertedPendulum-v5", 4, 1, TINY_MBPO, MnMConfig(model_steps=5), gamma=0.99, seed=0,
              device=torch.device("cpu"))  # fmt: skip
    real = _real_buffer()
    agent = SAC(4, -3 * np.ones(1), 3 * np.ones(1), SACConfig(hidden=(16,)), 0)
    mnm.refit(real, agent)
    mnm.rollout(real, agent)
    before_model = [p.detach().clone() for p in mnm.model.parameters()]
    before_agent = [p.detach().clone() for p in (*agent.actor.parameters(), *agent.critic.parameters())]
    before_clf = [p.detach().clone() for p in mnm.classifier.parameters()]
    mnm._model_steps(real, agent)
    assert any(not torch.equal(a, b) for a, b in zip(before_model, mnm.model.parameters(), strict=True))
    after_agent = (*agent.actor.parameters(), *agent.critic.parameters())
    assert all(torch.equal(a, b) for a, b in zip(before_agent, after_agent, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(before_clf, mnm.classifier.parameters(), strict=True))


def test_tiny_mnm_run_end_to_end_and_resumes(tmp_path):
    trainer = Trainer(_config("mnm", steps=300), tmp_path / "run", show_progress=False)
    summary = trainer.run()
    assert summary["steps"] == 300 and isinstance(trainer.dyna, MnM) and trainer.dyna.dyna.fits == 3
    header = (tmp_path / "run" / "train.csv").read_text().splitlines()[0]
    assert "mnm_classifier_accuracy" in header
    resumed = Trainer.resume(tmp_path / "run", steps=400, show_progress=False)
    assert isinstance(resumed.dyna, MnM) and resumed.dyna.dyna.fits == 3
    assert resumed.run()["steps"] == 400
