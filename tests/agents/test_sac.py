import numpy as np
import pytest
import torch

from dimctrl.agents.sac import SAC
from dimctrl.config import SACConfig
from dimctrl.training.buffer import ReplayBuffer

OBS, ACT = 6, 2


def _filled_buffer(n=512, seed=0):
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(OBS, ACT, n)
    for _ in range(n):
        buf.add(rng.normal(size=OBS), rng.uniform(-2, 2, ACT), rng.normal(), rng.normal(size=OBS), False, np.zeros(ACT))
    return buf


def _agent(seed=0, **kw):
    cfg = SACConfig(hidden=(32, 32), batch_size=64, **kw)
    return SAC(OBS, -2 * np.ones(ACT), 2 * np.ones(ACT), cfg, seed)


def _train(agent, buf, n, seed=0):
    gen = torch.Generator().manual_seed(seed)
    out = {}
    for _ in range(n):
        out = agent.update(buf.sample(agent.config.batch_size, gen))
    return {k: float(v) for k, v in out.items()}


def test_same_seed_gives_the_same_run():
    buf = _filled_buffer()
    a, b = _agent(0), _agent(0)
    assert _train(a, buf, 20) == _train(b, buf, 20)
    obs = np.ones(OBS)
    np.testing.assert_array_equal(a.act(obs), b.act(obs))


def test_different_seeds_give_different_networks():
    obs = np.ones(OBS)
    assert not np.allclose(_agent(0).act(obs), _agent(1).act(obs))


def test_actions_respect_the_bounds():
    agent = _agent()
    acts = agent.act(np.random.default_rng(0).normal(size=(100, OBS)) * 50, deterministic=False)
    assert acts.shape == (100, ACT) and np.all(np.abs(acts) <= 2.0)


def test_each_loss_reaches_only_its_own_parameters():
    """One backward of the summed losses gives each parameter group exactly its own loss's gradient."""
    agent = _agent()
    batch = _filled_buffer().sample(64, torch.Generator().manual_seed(0))
    noise = torch.randn(2, 64, ACT, generator=torch.Generator().manual_seed(1))
    groups = {
        "critic": list(agent.critic.parameters()),
        "actor": list(agent.actor.parameters()),
        "alpha": [agent.log_alpha],
    }

    def gradients(which):
        agent.optimizer.zero_grad(set_to_none=True)
        losses, _ = agent.losses(batch, noise)
        chosen = sum(losses) if which == "all" else losses[("critic", "actor", "alpha").index(which)]
        chosen.backward()
        return {g: [None if p.grad is None else p.grad.clone() for p in ps] for g, ps in groups.items()}

    combined = gradients("all")
    for name in groups:
        alone = gradients(name)
        for g, p in zip(combined[name], alone[name], strict=True):
            torch.testing.assert_close(g, p)
        for other in set(groups) - {name}:
            assert all(p is None for p in alone[other]), f"{name} loss leaks into {other} parameters"


def test_target_critics_track_the_online_critics():
    agent = _agent(tau=0.5)
    buf = _filled_buffer()
    _train(agent, buf, 1)
    for t, o in zip(agent.critic_target.parameters(), agent.critic.parameters(), strict=True):
        assert not torch.equal(t, o)
    agent.config = SACConfig(hidden=(32, 32), batch_size=64, tau=1.0)
    _train(agent, buf, 1)
    for t, o in zip(agent.critic_target.parameters(), agent.critic.parameters(), strict=True):
        torch.testing.assert_close(t, o)


def test_critic_learns_a_constant_reward():
    """With gamma = 0 the critic must regress onto the reward."""
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(OBS, ACT, 256)
    for _ in range(256):
        buf.add(rng.normal(size=OBS), rng.uniform(-2, 2, ACT), 3.0, rng.normal(size=OBS), False, np.zeros(ACT))
    agent = _agent(gamma=0.0, lr=1e-3)
    b = buf.sample(256, torch.Generator().manual_seed(5))
    before = (agent.q_values(b.obs, agent.normalize_action(b.action)) - 3.0).abs().mean()
    _train(agent, buf, 600)
    error = (agent.q_values(b.obs, agent.normalize_action(b.action)) - 3.0).abs()
    assert before > 2.0
    assert error.mean() < 0.15 and error.max() < 1.0


def test_state_dict_round_trip_continues_identically():
    buf = _filled_buffer()
    a = _agent()
    _train(a, buf, 5)
    b = _agent(seed=99)
    b.load_state_dict(a.state_dict())
    assert _train(a, buf, 5, seed=3) == _train(b, buf, 5, seed=3)


def test_bad_action_box_is_refused():
    with pytest.raises(ValueError, match="finite 1-d action box"):
        SAC(3, np.array([1.0]), np.array([-1.0]), SACConfig(), 0)
    with pytest.raises(ValueError, match="finite 1-d action box"):
        SAC(3, np.array([-np.inf]), np.array([1.0]), SACConfig(), 0)


def test_with_an_actor_delay_only_the_critics_learn_at_first():
    agent = _agent(0, actor_delay=2)
    batch = _filled_buffer().sample(64, torch.Generator().manual_seed(0))
    actor = [p.detach().clone() for p in agent.actor.parameters()]
    critic = [p.detach().clone() for p in agent.critic.parameters()]
    alpha = float(agent.log_alpha.detach())
    for _ in range(2):
        agent.update(batch)
    assert all(torch.equal(p, q) for p, q in zip(agent.actor.parameters(), actor, strict=True))
    assert float(agent.log_alpha.detach()) == alpha
    assert not all(torch.equal(p, q) for p, q in zip(agent.critic.parameters(), critic, strict=True))
    agent.update(batch)  # the third update moves the actor
    assert not all(torch.equal(p, q) for p, q in zip(agent.actor.parameters(), actor, strict=True))
    with pytest.raises(ValueError, match="actor_delay"):
        SACConfig(actor_delay=-1)
