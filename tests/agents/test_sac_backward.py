"""The hand-written backward pass gives autograd's gradients of SAC.losses."""

import numpy as np
import pytest
import torch

from dimctrl.agents.sac import SAC
from dimctrl.agents.sac_backward import update_gradients
from dimctrl.batch import Batch
from dimctrl.config import SACConfig

OBS, ACT, B = 5, 2, 16


def _agent(seeds=1, hidden=(32, 32), **kw):
    cfg = SACConfig(hidden=hidden, batch_size=B, **kw)
    return SAC(OBS, -2 * np.ones(ACT), 2 * np.ones(ACT), cfg, seed=0, seeds=seeds)


def _batch_and_noise(seeds, seed=3):
    g = torch.Generator().manual_seed(seed)
    shape = (B,) if seeds == 1 else (seeds, B)
    rand = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    batch = Batch(
        obs=rand(*shape, OBS),
        action=4 * torch.rand(*shape, ACT, generator=g) - 2,
        reward=rand(*shape),
        next_obs=rand(*shape, OBS),
        terminated=(torch.rand(*shape, generator=g) < 0.3).float(),
        prev_action=torch.zeros(*shape, ACT),
    )
    return batch, rand(2, *shape, ACT)


def _params(agent):
    return [*agent.actor.parameters(), *agent.critic.parameters(), agent.log_alpha]


def _autograd(agent, batch, noise):
    agent.optimizer.zero_grad(set_to_none=True)
    losses, metrics = agent.losses(batch, noise)
    sum(losses).backward()
    grads = [p.grad.clone() for p in _params(agent)]
    agent.optimizer.zero_grad(set_to_none=True)
    return grads, metrics


@pytest.mark.parametrize("seeds", [1, 3])
@pytest.mark.parametrize("hidden", [(32, 32), (24,), (16, 8, 12)])
def test_gradients_and_metrics_equal_autograds(seeds, hidden):
    agent = _agent(seeds, hidden)
    batch, noise = _batch_and_noise(seeds)
    # Move the targets off the online critics, so that a mix-up of the two would show.
    with torch.no_grad():
        for p in agent.critic_target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    reference, ref_metrics = _autograd(agent, batch, noise)
    metrics = update_gradients(agent, batch, noise)
    for p, ref in zip(_params(agent), reference, strict=True):
        assert p.grad is not None and p.grad.shape == p.shape
        torch.testing.assert_close(p.grad, ref, rtol=1e-4, atol=1e-6)
        assert ref.abs().max() > 0  # every parameter gets a gradient: none is vacuously equal
    assert set(metrics) == set(ref_metrics) == set(SAC.metric_keys)
    for k in metrics:
        torch.testing.assert_close(metrics[k], ref_metrics[k], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("seeds", [1, 3])
def test_during_the_actor_delay_only_the_critics_get_gradients(seeds):
    agent = _agent(seeds, actor_delay=5)
    batch, noise = _batch_and_noise(seeds)
    reference, _ = _autograd(agent, batch, noise)
    update_gradients(agent, batch, noise)
    n_actor = len(list(agent.actor.parameters()))
    for i, (p, ref) in enumerate(zip(_params(agent), reference, strict=True)):
        torch.testing.assert_close(p.grad, ref, rtol=1e-4, atol=1e-6)
        frozen = i < n_actor or p is agent.log_alpha
        assert bool((p.grad == 0).all()) == frozen


def test_training_with_either_backward_stays_together():
    """Twenty updates from the same start: the two ways of differentiating give the same agent."""
    hand, auto = _agent(), _agent(hand_backward=False)
    batches = [_batch_and_noise(1, seed=s)[0] for s in range(20)]
    for batch in batches:
        m_hand, m_auto = hand.update(batch), auto.update(batch)
    for p, q in zip(_params(hand), _params(auto), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(m_hand["losses/critic"], m_auto["losses/critic"], rtol=1e-4, atol=1e-5)
    obs = np.ones(OBS)
    np.testing.assert_allclose(hand.act(obs), auto.act(obs), rtol=1e-4, atol=1e-5)
