"""MnM, "Mismatched No More" (Eysenbach et al. 2022, arXiv 2110.02758), on MBPO's machinery.

MnM optimises one lower bound on the return with both the policy and the model. For a
model ``q(s'|s, a)`` of the real dynamics ``p(s'|s, a)`` the bound is (their Eq. 3, the
form with additive rewards)

    J(pi, q) = E_{pi, q} [ sum_t gamma^t ( r(s_t, a_t) + log p(s_{t+1}|s_t, a_t)
                                                     - log q(s_{t+1}|s_t, a_t) ) ].

``log p - log q`` is unknown; a classifier that tells real from model transitions
estimates it (their Sec. 4). What is implemented here, and the choices the paper leaves:

* **The ratio.** Two classifiers, as in the same author's DARC: ``C_sas(real | s, a, s')``
  and ``C_sa(real | s, a)``; with ``l(x) = log C(x) / (1 - C(x))``,
  ``log p(s'|s,a) / q(s'|s,a) ~= l_sas(s, a, s') - l_sa(s, a)`` (the second removes the
  difference between the real buffer's and the rollouts' ``(s, a)`` distributions). Real
  rows come from the replay buffer, model rows from the model buffer; each env step takes
  one Adam step on both, on standardised inputs with Gaussian noise (``input_noise``).
  The state change ``s' - s`` is fed in place of ``s'``.
* **The policy's reward.** Model transitions are scored with
  ``r + reward_weight * clip(log-ratio, +-ratio_clip)`` when they are sampled for a SAC
  update (so the current classifier scores them); real transitions keep ``r`` (the bound's
  expectation is over model rollouts; on real data the ratio is zero in expectation).
  SAC's entropy term stays as it is.
* **The model's objective.** The paper trains the model on the same bound: the terms of
  ``J`` that depend on ``q`` are ``E_q[r + log-ratio + gamma V(s')]``. A model trained on
  that alone is a generator against a discriminator, so here it refines the maximum
  likelihood fit instead: after each MBPO refit, ``model_steps`` Adam steps on
  ``NLL + model_weight * (-(r + log-ratio + gamma V(s')) / scale)`` with ``s'`` drawn by
  reparameterisation from every member at real states and policy actions, ``V`` the
  critics' soft value (the policy's action at ``s'`` held fixed), ``scale`` the batch's
  mean ``|V|`` (so the weight does not depend on the task's reward scale). Critics,
  policy and classifiers are not changed by these steps.

Everything else (the ensemble, rollouts, schedule, buffers, real-data ratio) is MBPO's
(:class:`~dimctrl.training.dyna.Dyna` with an :class:`~dimctrl.config.MBPOConfig`).
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import Tensor
from torch.nn import functional as F

from dimctrl.agents.sac import SAC
from dimctrl.batch import Batch
from dimctrl.config import MBPOConfig, MnMConfig
from dimctrl.models.fit import FitReport
from dimctrl.models.outcomes import Outcomes, TerminationFn
from dimctrl.networks import mlp
from dimctrl.training.buffer import ReplayBuffer
from dimctrl.training.dyna import Dyna


class RatioClassifier(torch.nn.Module):
    """Two real-vs-model classifiers whose logits give ``log p(s'|s,a) / q(s'|s,a)``.

    Parameters
    ----------
    obs_dim, action_dim : int
        Sizes.
    config : MnMConfig
        Widths, learning rate, input noise.
    """

    mean: Tensor
    std: Tensor

    def __init__(self, obs_dim: int, action_dim: int, config: MnMConfig) -> None:
        super().__init__()
        self.config = config
        width = 2 * obs_dim + action_dim
        self.sa = mlp(obs_dim + action_dim, 1, config.classifier_hidden)
        self.sas = mlp(width, 1, config.classifier_hidden)
        self.obs_dim = obs_dim
        self.register_buffer("mean", torch.zeros(width))
        self.register_buffer("std", torch.ones(width))
        self.optimizer = torch.optim.Adam(self.parameters(), lr=config.classifier_lr)

    def _features(self, batch: Batch) -> Tensor:
        return torch.cat([batch.obs, batch.action, batch.next_obs - batch.obs], -1)

    def set_scales(self, real: Batch) -> None:
        """Standardise inputs with the real transitions' mean and spread."""
        x = self._features(real)
        self.mean.copy_(x.mean(0))
        self.std.copy_(x.std(0).clamp_min(1e-6))

    def logits(self, batch: Batch, noise: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Logits ``(l_sa, l_sas)``, each ``(B,)``, of "this transition is real"."""
        x = (self._features(batch) - self.mean) / self.std
        if noise is not None:
            x = x + noise
        sa = x[:, : x.shape[1] - self.obs_dim]
        return self.sa(sa).squeeze(-1), self.sas(x).squeeze(-1)

    def log_ratio(self, batch: Batch) -> Tensor:
        """The estimate of ``log p(s'|s, a) - log q(s'|s, a)``, ``(B,)``."""
        l_sa, l_sas = self.logits(batch)
        return l_sas - l_sa

    def update(self, real: Batch, fake: Batch, generator: torch.Generator) -> dict[str, float]:
        """One Adam step of both classifiers on equal numbers of real and model rows.

        Returns
        -------
        dict
            ``loss`` (binary cross-entropy, both classifiers) and ``accuracy`` (of the
            ``(s, a, s')`` classifier on this batch, before the step).
        """
        both = Batch.cat([real, fake])
        label = torch.cat([torch.ones(real.obs.shape[0]), torch.zeros(fake.obs.shape[0])]).to(both.obs)
        shape = (both.obs.shape[0], self.mean.shape[0])
        noise = self.config.input_noise * torch.randn(shape, generator=generator, device=both.obs.device)
        l_sa, l_sas = self.logits(both, noise)
        loss = F.binary_cross_entropy_with_logits(l_sa, label) + F.binary_cross_entropy_with_logits(l_sas, label)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        accuracy = ((l_sas.detach() > 0).to(label) == label).to(label).mean()
        return {"loss": float(loss.detach()), "accuracy": float(accuracy)}


class MnM:
    """MnM for one run: MBPO's :class:`~dimctrl.training.dyna.Dyna` plus the ratio classifier.

    Parameters
    ----------
    env_id : str
        The task.
    obs_dim, action_dim : int
        Sizes.
    mbpo : MBPOConfig
        The model-based settings it shares with MBPO.
    config : MnMConfig
        Classifier and bound settings.
    gamma : float
        The discount of the bound's value term (SAC's).
    seed : int
        Seeds the model, the classifiers and their sampling.
    device : torch.device
        Where everything lives.
    reward, termination, termination_fn
        As :class:`~dimctrl.training.dyna.Dyna` takes them; the bound's reward is the run's.
    """

    metric_keys = (*Dyna.metric_keys, "mnm/classifier_loss", "mnm/classifier_accuracy", "mnm/log_ratio")
    """Keys of :meth:`metrics`."""

    def __init__(
        self,
        env_id: str,
        obs_dim: int,
        action_dim: int,
        mbpo: MBPOConfig,
        config: MnMConfig,
        gamma: float,
        seed: int,
        device: torch.device,
        reward: str = "auto",
        termination: str = "auto",
        termination_fn: TerminationFn | None = None,
    ) -> None:
        self.dyna = Dyna(env_id, obs_dim, action_dim, mbpo, seed, device, None, reward, termination, termination_fn)
        self.config, self.gamma = config, gamma
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + 11)
            self.classifier = RatioClassifier(obs_dim, action_dim, config).to(device)
        self.generator = torch.Generator(device=device).manual_seed(seed + 13)
        self._stats: dict[str, float] = {}
        self._ratio: Tensor | None = None  # of the last SAC batch; read only when logged

    @property
    def model(self) -> torch.nn.Module:
        return self.dyna.model

    @property
    def outcomes(self) -> Outcomes:
        """The run's reward and termination of imagined transitions (MBPO's)."""
        return self.dyna.outcomes

    @property
    def ready(self) -> bool:
        return self.dyna.ready

    def refit(self, real: ReplayBuffer, agent: SAC | None = None) -> FitReport:
        """MBPO's maximum-likelihood refit, then the model's steps on the bound."""
        report = self.dyna.refit(real)
        self.classifier.set_scales(real.rows())
        if agent is not None and self.config.model_steps > 0 and len(self.dyna.buffer) > 0:
            self._model_steps(real, agent)
        return report

    def _model_steps(self, real: ReplayBuffer, agent: SAC) -> None:
        model, cfg = self.dyna.model, self.config
        batch_size = self.dyna.config.fit.batch_size
        members = model.config.members
        model.train()
        for _ in range(cfg.model_steps):
            b = real.sample(batch_size * members, self.generator)
            rows = lambda x: x.reshape(members, batch_size, -1)  # noqa: E731
            nll = model.loss(rows(b.obs), rows(b.prev_action), rows(b.action), rows(b.next_obs))
            action = agent.sample_actions(b.obs)
            # Each member imagines its own rows: (E, B, n), flattened in the same order as b.
            nxt = model.rsample(rows(b.obs), rows(action), self.generator)  # type: ignore[operator]
            nxt = nxt.reshape(members * batch_size, -1)
            s, a = b.obs, action
            zero = torch.zeros(len(s), device=s.device)
            imagined = Batch(s, a, zero, nxt, zero, a)
            ratio = self.classifier.log_ratio(imagined).clamp(-cfg.ratio_clip, cfg.ratio_clip)
            value = self._soft_value(agent, nxt)
            reward = self.dyna.outcomes.reward(s, a, nxt)
            bound = reward + cfg.reward_weight * ratio + self.gamma * value
            scale = value.detach().abs().mean() + 1.0
            loss = nll - cfg.model_weight * bound.mean() / scale
            self.dyna.optimizer.zero_grad(set_to_none=True)
            self.classifier.zero_grad(set_to_none=True)
            loss.backward()
            self.dyna.optimizer.step()
        self.classifier.zero_grad(set_to_none=True)
        model.eval()

    def _soft_value(self, agent: SAC, obs: Tensor) -> Tensor:
        """``min_j Q_j(s, a) - alpha log pi(a|s)`` with ``a ~ pi(s)`` held fixed; gradients reach ``s``."""
        with torch.no_grad():
            noise = torch.randn(obs.shape[0], agent.action_dim, generator=self.generator, device=obs.device)
            action, logp = agent.actor.sample(obs.detach(), noise)
            alpha = agent.log_alpha.exp()
        q = agent.q_values(obs, action, detach=True).min(0).values
        return q - alpha * logp

    def rollout(self, real: ReplayBuffer, agent: SAC) -> None:
        """MBPO's rollouts, then one classifier step on real against model transitions."""
        self.dyna.rollout(real, agent)
        if len(self.dyna.buffer) == 0:
            return
        n = self.config.classifier_batch
        fake = self.dyna.buffer.sample(n, self.generator, newest=self.dyna.retained)
        self._stats = self.classifier.update(real.sample(n, self.generator), fake, self.generator)

    def sample(self, real: ReplayBuffer, batch_size: int, generator: torch.Generator) -> Batch:
        """A SAC batch: real rows as they are, model rows with the corrected reward."""
        real_part, model_part = self.dyna.sample_parts(real, batch_size, generator)
        if model_part is None:
            assert real_part is not None  # sample_parts returns at least one part
            return real_part
        with torch.no_grad():
            ratio = self.classifier.log_ratio(model_part).clamp(-self.config.ratio_clip, self.config.ratio_clip)
        self._ratio = ratio
        corrected = Batch(
            model_part.obs,
            model_part.action,
            model_part.reward + self.config.reward_weight * ratio,
            model_part.next_obs,
            model_part.terminated,
            model_part.prev_action,
        )
        if real_part is None:
            return corrected
        return Batch.cat([real_part, corrected])

    def metrics(self) -> dict[str, float]:
        out = self.dyna.metrics()
        stats = self._stats
        if "loss" in stats:
            out["mnm/classifier_loss"] = float(stats["loss"])
            out["mnm/classifier_accuracy"] = float(stats["accuracy"])
        if self._ratio is not None:
            out["mnm/log_ratio"] = float(self._ratio.mean())
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            "dyna": self.dyna.state_dict(),
            "classifier": copy.deepcopy(self.classifier.state_dict()),
            "classifier_optimizer": copy.deepcopy(self.classifier.optimizer.state_dict()),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.dyna.load_state_dict(state["dyna"])
        self.classifier.load_state_dict(state["classifier"])
        self.classifier.optimizer.load_state_dict(state["classifier_optimizer"])
        self.generator.set_state(state["generator"])
