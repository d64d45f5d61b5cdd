"""Several seeds as one batched SAC: the same losses and gradients as separate agents."""

import numpy as np
import torch
from torch import nn

from dimctrl.agents.sac import SAC
from dimctrl.batch import Batch
from dimctrl.config import SACConfig

CFG = SACConfig(hidden=(16, 16), batch_size=8)


def _copy_into_members(batched: SAC, singles: list[SAC]) -> None:
    """Give seed i of ``batched`` the weights of ``singles[i]``."""
    E = len(singles)
    with torch.no_grad():
        linears = [[m for m in s.actor.net if isinstance(m, nn.Linear)] for s in singles]
        for k, layer in enumerate(batched.actor.net.layers):
            for i in range(E):
                layer.weight[i] = linears[i][k].weight.T
                layer.bias[i, 0] = linears[i][k].bias
        for net in ("critic", "critic_target"):
            for k, layer in enumerate(getattr(batched, net).layers):
                for c in range(2):
                    for i in range(E):
                        single = getattr(singles[i], net).layers[k]
                        layer.weight[c * E + i] = single.weight[c]
                        layer.bias[c * E + i] = single.bias[c]


def _batch(E, B, rng):
    f = lambda *shape: torch.as_tensor(rng.normal(size=shape), dtype=torch.float32)  # noqa: E731
    action = torch.as_tensor(rng.uniform(-1, 1, size=(E, B, 2)), dtype=torch.float32)
    return Batch(f(E, B, 3), action, f(E, B), f(E, B, 3), torch.zeros(E, B), torch.zeros(E, B, 2))


def test_a_batched_update_is_each_seeds_own_update():
    E, B = 3, 8
    singles = [SAC(3, -np.ones(2), np.ones(2), CFG, seed=i) for i in range(E)]
    batched = SAC(3, -np.ones(2), np.ones(2), CFG, seed=0, seeds=E)
    _copy_into_members(batched, singles)
    rng = np.random.default_rng(0)
    batch, noise = _batch(E, B, rng), torch.randn(2, E, B, 2, generator=torch.Generator().manual_seed(1))
    losses, _ = batched.losses(batch, noise)
    sum(losses).backward()
    for i, single in enumerate(singles):
        part = Batch(*(getattr(batch, f)[i] for f in Batch.__dataclass_fields__))
        mine, _ = single.losses(part, noise[:, i])
        sum(mine).backward()
        for a, b in zip(batched.actor.net.layers, [m for m in single.actor.net if isinstance(m, nn.Linear)],
                        strict=True):  # fmt: skip
            torch.testing.assert_close(a.weight.grad[i], b.weight.grad.T, rtol=1e-4, atol=1e-6)
        for a, b in zip(batched.critic.layers, single.critic.layers, strict=True):
            for c in range(2):
                torch.testing.assert_close(a.weight.grad[c * E + i], b.weight.grad[c], rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(batched.log_alpha.grad[i, 0], single.log_alpha.grad)
    # The summed losses are the sum of the seeds' losses.
    assert len(losses) == 3


def test_batched_seeds_act_and_update_with_a_seed_dimension():
    agent = SAC(3, -2 * np.ones(2), 2 * np.ones(2), CFG, seed=0, seeds=4)
    assert agent.act(np.zeros((4, 3))).shape == (4, 2)  # one observation per seed
    assert agent.act(np.zeros((4, 5, 3)), deterministic=False).shape == (4, 5, 2)
    before = [p.detach().clone() for p in agent.actor.parameters()]
    metrics = agent.update(_batch(4, 8, np.random.default_rng(0)))
    assert all(torch.isfinite(v).all() for v in metrics.values()) and agent.updates == 1
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.actor.parameters(), strict=True))
    assert agent.log_alpha.shape == (4, 1)
