"""Soft actor-critic (Haarnoja et al. 2018), the whole update readable in one file.

Twin critics with clipped double-Q targets, Polyak-averaged target critics, automatic
entropy temperature, deterministic evaluation (``tanh`` of the mean).

What makes it fast on a CPU, where a SAC update is dominated by small-op overhead:

* the two critics are one batched network (:class:`~dimctrl.networks.EnsembleMLP`);
* critic, actor and temperature losses are summed and differentiated in **one**
  backward pass, and all parameters take one fused Adam step. The losses do not leak
  into each other: the actor's Q term is evaluated with detached critic weights, the
  temperature loss uses a detached log-probability, the actor loss a detached
  temperature. (So the actor is improved against the critic of the same step rather than
  the freshly updated one, as in a simultaneous gradient step.)
* that backward pass is written out by hand (:mod:`dimctrl.agents.sac_backward`; the
  tests hold it to autograd's gradients of :meth:`SAC.losses`, which stays the readable
  definition), with the actor and the online critics each run once on two batches'
  rows: autograd's per-operation cost is gone and the matrix products are larger;
* target critics are updated with one ``torch._foreach_lerp_`` call;
* fp32 products go to oneDNN's kernels where they are fp32-accurate on the machine
  (:mod:`dimctrl.fastmath`; twice MKL's speed on AMD processors);
* nothing in :meth:`SAC.update` reads a value back to the host: metrics come back as
  tensors and are only turned into numbers when the trainer logs them.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dimctrl.agents.actor import TanhGaussianActor
from dimctrl.agents.sac_backward import Layers, affine_layers, update_gradients
from dimctrl.batch import Batch
from dimctrl.config import SACConfig
from dimctrl.fastmath import fast_fp32_matmul
from dimctrl.networks import EnsembleMLP


class SAC:
    """A soft actor-critic agent for a box action space.

    Parameters
    ----------
    obs_dim : int
        Observation width.
    action_low, action_high : array_like
        Bounds of the environment's action box; the networks work in ``[-1, 1]`` and
        actions are mapped affinely to these bounds.
    config : SACConfig
        Hyperparameters.
    seed : int
        Seeds the network initialisation and the agent's own sampling generator.
    device : torch.device or str
        Where the networks live.
    seeds : int
        1: one agent. E > 1: E independent agents (seeds) trained in one process as one
        batched network: every layer of the actor, the 2E critics and the E temperatures
        carry a leading seed dimension, batches are ``(E, B, .)`` (one per seed) and observations
        ``(E, n)`` or ``(E, B, n)``. The seeds share nothing but the kernels that compute them,
        so the small matrix products of E updates become one larger product each. Seed ``i``
        is not bit-identical to a one-seed agent of seed ``seed + i``.
    """

    metric_keys = ("losses/critic", "losses/actor", "losses/alpha", "charts/alpha", "charts/entropy", "charts/q")
    """Keys of the metrics dict :meth:`update` returns."""

    def __init__(
        self,
        obs_dim: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        config: SACConfig,
        seed: int,
        device: torch.device | str = "cpu",
        seeds: int = 1,
    ) -> None:
        if seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {seeds}")
        self.config, self.seeds = config, seeds
        self.device = torch.device(device)
        low = np.asarray(action_low, dtype=np.float32)
        high = np.asarray(action_high, dtype=np.float32)
        if low.shape != high.shape or low.ndim != 1 or not np.all(np.isfinite(low) & np.isfinite(high) & (high > low)):
            raise ValueError(f"SAC needs a finite 1-d action box with high > low, got low={low}, high={high}")
        self.obs_dim, self.action_dim = obs_dim, low.shape[0]
        self.action_low, self.action_high = low, high
        self._center = torch.as_tensor((high + low) / 2, device=self.device)
        self._half = torch.as_tensor((high - low) / 2, device=self.device)
        self.target_entropy = -float(self.action_dim) if config.target_entropy is None else float(config.target_entropy)

        # nn.Module constructors draw from torch's global RNG: seed it for this block only.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            members = 0 if seeds == 1 else seeds
            self.actor = TanhGaussianActor(obs_dim, self.action_dim, config.hidden, config.log_std_bounds, members)
            # Members [critic 1 of every seed, critic 2 of every seed].
            self.critic = EnsembleMLP(2 * seeds, obs_dim + self.action_dim, 1, config.hidden)
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # One temperature per seed, shaped to broadcast against (E, B) (a scalar for one seed).
        shape = () if seeds == 1 else (seeds, 1)
        self.log_alpha = torch.full(shape, float(np.log(config.init_alpha)), dtype=torch.float32, device=self.device)
        self.log_alpha.requires_grad_(True)

        fused = self.device.type in ("cpu", "cuda")
        params = [*self.actor.parameters(), *self.critic.parameters(), self.log_alpha]
        self.optimizer = torch.optim.Adam(params, lr=config.lr, fused=fused)
        self._online: list[Tensor] = list(self.critic.parameters())
        self._target: list[Tensor] = list(self.critic_target.parameters())
        self.layers = Layers(affine_layers(self.actor), affine_layers(self.critic), affine_layers(self.critic_target))
        """The networks' ``(weight, bias)`` pairs, for the hand-written backward pass."""
        self.generator = torch.Generator(device=self.device).manual_seed(seed + 1)
        self.updates = 0

    # -- acting ------------------------------------------------------------------------

    def normalize_action(self, action: Tensor) -> Tensor:
        """Map environment-unit actions to ``[-1, 1]``."""
        return (action - self._center) / self._half

    def unnormalize_action(self, action: Tensor) -> Tensor:
        """Map ``[-1, 1]`` actions to environment units."""
        return self._center + self._half * action

    @torch.inference_mode()
    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Action in environment units for one observation (or a batch of them)."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        single = x.dim() == (1 if self.seeds == 1 else 2)
        x = x.unsqueeze(-2) if single else x
        # No fast_fp32_matmul here: for one observation the products are tiny, and MKL's
        # small-matrix path beats oneDNN's fixed cost per call.
        if deterministic:
            a = self.actor.deterministic(x)
        else:
            noise = torch.randn(*x.shape[:-1], self.action_dim, generator=self.generator, device=self.device)
            a = self.actor.sample(x, noise)[0]
        out = self.unnormalize_action(a).cpu().numpy()
        return out[..., 0, :] if single else out

    @torch.no_grad()
    def sample_actions(self, obs: Tensor) -> Tensor:
        """Stochastic policy actions in environment units for a batch of observation tensors."""
        noise = torch.randn(*obs.shape[:-1], self.action_dim, generator=self.generator, device=self.device)
        with fast_fp32_matmul(self.config.fast_matmul):
            return self.unnormalize_action(self.actor.sample(obs, noise)[0])

    # -- learning ----------------------------------------------------------------------

    def q_values(self, obs: Tensor, action_norm: Tensor, target: bool = False, detach: bool = False) -> Tensor:
        """Twin Q-values ``(2, B)`` of normalised actions (``(2, E, B)`` for E seeds)."""
        net = self.critic_target if target else self.critic
        x = torch.cat([obs, action_norm], -1)
        if self.seeds == 1:
            return net(x, detach_params=detach).squeeze(-1)
        q = net(x.repeat(2, 1, 1), detach_params=detach).squeeze(-1)  # (2E, B): each seed's batch, twice
        return q.reshape(2, self.seeds, -1)

    def update(self, batch: Batch) -> dict[str, Tensor]:
        """One gradient step on critics, actor and temperature; returns metric tensors."""
        noise = torch.randn(
            (2, *batch.action.shape), generator=self.generator, device=self.device, dtype=batch.action.dtype
        )
        with fast_fp32_matmul(self.config.fast_matmul):
            if self.config.hand_backward:
                metrics = update_gradients(self, batch, noise)
            else:
                losses, metrics = self.losses(batch, noise)
                self.optimizer.zero_grad(set_to_none=True)
                sum(losses).backward()  # type: ignore[union-attr]
            self.optimizer.step()
            with torch.no_grad():
                torch._foreach_lerp_(self._target, self._online, self.config.tau)
        self.updates += 1
        return metrics

    def losses(self, batch: Batch, noise: Tensor) -> tuple[tuple[Tensor, Tensor, Tensor], dict[str, Tensor]]:
        """The three SAC losses of one batch.

        Parameters
        ----------
        batch : Batch
            Transitions with actions in environment units.
        noise : Tensor
            Standard normal draws ``(2, B, action_dim)``: the first for the next-state
            action of the target, the second for the reparameterised policy action.

        Returns
        -------
        losses : tuple of Tensor
            ``(critic, actor, temperature)`` losses. Each reaches only its own
            parameters (see the module docstring), so their sum can be differentiated
            in one backward pass.
        metrics : dict of str to Tensor
            Detached scalars for logging.
        """
        cfg = self.config
        alpha = self.log_alpha.detach().exp()

        with torch.no_grad():
            next_action, next_logp = self.actor.sample(batch.next_obs, noise[0])
            q_next = self.q_values(batch.next_obs, next_action, target=True).min(0).values
            target = batch.reward + cfg.gamma * (1.0 - batch.terminated) * (q_next - alpha * next_logp)

        # Means over the batch, sums over critics and seeds: each seed's losses are its own.
        q = self.q_values(batch.obs, self.normalize_action(batch.action))
        critic_loss = 0.5 * (q - target).square().mean(-1).sum()

        new_action, logp = self.actor.sample(batch.obs, noise[1])
        q_pi = self.q_values(batch.obs, new_action, detach=True).min(0).values
        over_seeds = (lambda x: x) if self.seeds == 1 else (lambda x: x.sum())  # one seed: no extra op
        actor_loss = over_seeds((alpha * logp - q_pi).mean(-1))
        entropy_gap = logp.detach().mean(-1, keepdim=self.seeds > 1) + self.target_entropy
        alpha_loss = over_seeds(-self.log_alpha * entropy_gap)

        metrics = {
            "losses/critic": critic_loss.detach(),
            "losses/actor": actor_loss.detach(),
            "losses/alpha": alpha_loss.detach(),
            "charts/alpha": alpha if self.seeds == 1 else alpha.mean(),
            "charts/entropy": -logp.detach().mean(),
            "charts/q": q.detach().mean(),
        }
        if self.updates < cfg.actor_delay:  # the critics learn first (zero gradients: Adam moves nothing)
            actor_loss, alpha_loss = actor_loss * 0.0, alpha_loss * 0.0
        return (critic_loss, actor_loss, alpha_loss), metrics

    # -- persistence -------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """A snapshot of everything needed to continue training exactly: weights, optimiser, RNG."""
        return copy.deepcopy(
            {
                "actor": self.actor.state_dict(),
                "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "log_alpha": self.log_alpha.detach(),
                "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state(),
                "updates": self.updates,
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state written by :meth:`state_dict`."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.updates = int(state["updates"])
