r"""The pretrained policy's value on the nominal robot, a terminal objective for the horizon residual.

Tracking the nominal closed loop is the wrong target where a changed robot needs another gait
than the nominal one (Hopper on a slippery floor: even a perfect model of the real robot
recovers nothing by tracking). A task-aware horizon objective judges the end of the horizon
by what the task is for, and the pretrained policy's value

.. math::

    V(s) = \mathbb{E}\Big[\sum_{k \ge 0} \gamma^k r_k \,\Big|\, s_0 = s,\ a_k = \pi(s_k)\Big]

on the nominal robot is what the pretraining knew about that: how much return the policy
still collects from a state. The horizon residual (``ResidualConfig.terminal_value``) then
minimises its tracking cost minus a weight times :math:`V` at the predicted last state, to
first order: the value's gradient there as a linear term.

:func:`fit_value` fits :math:`V` as a regression on Monte Carlo returns: the policy's own
closed loop on the nominal simulator, with a Gaussian action noise of several sizes (one per
episode: the states a perturbed robot visits lie around that loop), each state's discounted
return summed to the end of its episode. An episode cut off by the time limit leaves its last
``truncation_margin`` states out (their returns miss most of their future; at
:math:`\gamma = 0.99`, :math:`\gamma^{300} = 0.05`). A regression on returns converges in a few
thousand steps where a temporal-difference fit of the same network was still far from its
fixed point after 30,000 (measured on Hopper). The shipped DIM-SAC policies carry no critic
(and SAC's soft Q includes the entropy bonus of a stochastic policy, not the deterministic
policy the controller runs), hence a value of its own.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from dimctrl.config import check_types
from dimctrl.networks import mlp
from dimctrl.rollout import transitions, with_noise


@dataclass(frozen=True)
class ValueConfig:
    """How a :class:`ValueFunction` is built and fitted."""

    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths (SiLU: smooth, so its gradient is too)."""
    steps: int = 150_000
    """Simulator steps collected."""
    gamma: float = 0.99
    """Discount of the returns."""
    noise: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.3)
    """Gaussian action noise of the collecting episodes (one drawn per episode), as a share of
    the half range."""
    truncation_margin: int = 300
    """States this close to a time-limit cut are left out (their returns miss their future)."""
    iterations: int = 20_000
    batch_size: int = 512
    lr: float = 1e-3
    holdout: float = 0.05
    """Share of the states held out for the reported fit."""

    def __post_init__(self) -> None:
        check_types(self)
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError("config field 'hidden' must list positive widths")
        if self.steps < 100 or self.iterations < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("config fields need steps >= 100, iterations >= 1, batch_size >= 1, lr > 0")
        if not 0 < self.gamma < 1 or not 0 < self.holdout < 1 or self.truncation_margin < 0:
            raise ValueError("config fields need gamma and holdout in (0, 1), truncation_margin >= 0")
        if min(self.noise, default=0.0) < 0:
            raise ValueError("config field 'noise' must be >= 0")


class ValueFunction(nn.Module):
    """``V(obs)``: an MLP on standardised observations, its output scaled back to returns.

    Parameters
    ----------
    env_id : str
        The task.
    obs_dim : int
        Observation size.
    hidden : tuple of int
        Hidden widths.
    gamma : float
        The discount it was fitted for (recorded, not used).
    """

    obs_mean: Tensor
    obs_std: Tensor
    value_mean: Tensor
    value_std: Tensor

    def __init__(self, env_id: str, obs_dim: int, hidden: tuple[int, ...], gamma: float) -> None:
        super().__init__()
        self.env_id, self.obs_dim, self.hidden, self.gamma = env_id, obs_dim, tuple(hidden), float(gamma)
        self.net = mlp(obs_dim, 1, self.hidden, nn.SiLU)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("value_mean", torch.zeros(()))
        self.register_buffer("value_std", torch.ones(()))

    def spec(self) -> dict[str, Any]:
        """What it takes to rebuild it (for the artifact's metadata)."""
        return {"class": "ValueFunction", "env_id": self.env_id, "obs_dim": self.obs_dim,
                "hidden": list(self.hidden), "gamma": self.gamma}  # fmt: skip

    def forward(self, obs: Tensor) -> Tensor:
        """Values ``(B,)`` of observations ``(B, n)``."""
        return self.net((obs - self.obs_mean) / self.obs_std)[..., 0] * self.value_std + self.value_mean

    def folded(self) -> nn.Sequential:
        """A copy of the network with the standardisation folded into its first and last layers,
        ``V(obs)`` as a plain ``Linear -> SiLU -> ... -> Linear`` stack (for
        :class:`~dimctrl.frozen.FrozenMLP` and its input gradient)."""
        import copy

        net = copy.deepcopy(self.net)
        first, last = net[0], net[-1]
        assert isinstance(first, nn.Linear) and isinstance(last, nn.Linear)
        with torch.no_grad():
            first.bias.sub_((first.weight * (self.obs_mean / self.obs_std)[None]).sum(1))
            first.weight.div_(self.obs_std[None])
            last.weight.mul_(self.value_std)
            last.bias.mul_(self.value_std).add_(self.value_mean)
        return net


def collect_returns(
    env_id: str, policy: Callable[[np.ndarray], np.ndarray], cfg: ValueConfig, seed: int
) -> tuple[np.ndarray, np.ndarray, int]:
    """Observations of the policy's noisy closed loop on the nominal simulator and their
    discounted returns (see the module docstring); also the number of episodes."""
    from dimctrl.robot.description import Robot

    env = Robot.from_env_id(env_id).nominal_env()
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low.astype(float), env.action_space.high.astype(float)
    actor = with_noise(policy, low, high, rng, shares=cfg.noise)
    observations: list[np.ndarray] = []
    returns: list[np.ndarray] = []
    collected, episodes = 0, 0
    seen: list[np.ndarray] = []
    rewards: list[float] = []
    for step in transitions(env, actor, None, rng):
        seen.append(step.obs)
        rewards.append(step.reward)
        if not step.done:
            continue
        terminated = step.terminated
        episodes += 1
        collected += len(rewards)
        ret = np.empty(len(rewards))
        acc = 0.0
        for k in range(len(rewards) - 1, -1, -1):
            acc = rewards[k] + cfg.gamma * acc
            ret[k] = acc
        keep = len(rewards) if terminated else max(0, len(rewards) - cfg.truncation_margin)
        observations.append(np.asarray(seen[:keep], float).reshape(keep, -1))
        returns.append(ret[:keep])
        seen, rewards = [], []
        if collected >= cfg.steps:
            break
    env.close()
    return np.concatenate(observations), np.concatenate(returns), episodes


def fit_value(
    env_id: str, policy: Callable[[np.ndarray], np.ndarray], cfg: ValueConfig, seed: int = 0,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[ValueFunction, dict[str, Any]]:  # fmt: skip
    """Fit the policy's value on the nominal robot; returns it and a report (held-out
    :math:`R^2`, the returns' range, the data's size, seconds)."""
    start = time.perf_counter()
    obs, ret, episodes = collect_returns(env_id, policy, cfg, seed)
    if len(obs) < 10:
        raise ValueError(f"only {len(obs)} usable states: collect more steps or lower truncation_margin")
    torch.manual_seed(seed)
    value = ValueFunction(env_id, obs.shape[1], cfg.hidden, cfg.gamma)
    X, G = torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(ret, dtype=torch.float32)
    value.obs_mean.copy_(X.mean(0))
    value.obs_std.copy_(X.std(0).clamp_min(1e-6))
    value.value_mean.copy_(G.mean())
    value.value_std.copy_(G.std().clamp_min(1e-6))
    order = torch.randperm(len(X), generator=torch.Generator().manual_seed(seed))
    held = max(1, int(cfg.holdout * len(X)))
    test, train = order[:held], order[held:]
    opt = torch.optim.Adam(value.parameters(), lr=cfg.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.iterations)
    target = (G - value.value_mean) / value.value_std
    for it in range(cfg.iterations):
        batch = train[torch.randint(0, len(train), (cfg.batch_size,))]
        pred = value.net((X[batch] - value.obs_mean) / value.obs_std)[:, 0]
        loss = ((pred - target[batch]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
        if progress is not None and (it % 1000 == 0 or it == cfg.iterations - 1):
            progress(it + 1, float(loss.detach()))
    with torch.no_grad():
        residual = value(X[test]) - G[test]
        r2 = 1.0 - float((residual**2).mean() / G[test].var().clamp_min(1e-12))
    report = {
        "holdout_r2": r2,
        "holdout_rmse": float(residual.pow(2).mean().sqrt()),
        "return_min": float(G.min()),
        "return_max": float(G.max()),
        "states": len(X),
        "episodes": episodes,
        "seconds": time.perf_counter() - start,
    }
    return value.eval(), report
