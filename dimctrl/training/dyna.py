"""DIM-SAC: SAC trained Dyna-style on real and imagined one-step transitions (paper, Alg. 1).

Every ``epoch_length`` environment steps the deep incremental model is refitted on the real
replay buffer (warm start, early stopping). After each real step, ``rollouts_per_step``
one-step model rollouts start from states drawn uniformly from the real buffer: the
current policy picks ``a_t``, the model predicts ``s_{t+1}`` from ``(s_t, a_{t-1}, a_t)``
with the state's recorded ``a_{t-1}`` (the one-step-lookback datum), and the task's reward
and termination functions score it. The trainer then takes its SAC updates on batches that
mix ``real_ratio`` real with model transitions.

:class:`Dyna` is composed into :class:`~dimctrl.training.trainer.Trainer`; it holds the
model, its optimiser, the model buffer and its own generator, and checkpoints them.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch

from dimctrl.agents.sac import SAC
from dimctrl.config import DynaConfig
from dimctrl.errors import DimctrlError
from dimctrl.models.data import TransitionData
from dimctrl.models.fit import FitReport, fit_model
from dimctrl.models.incremental import IncrementalModel
from dimctrl.models.prior import simulator_prior
from dimctrl.models.tasks import TaskFunctions, known_tasks, task_functions
from dimctrl.training.buffer import Batch, ReplayBuffer


class Dyna:
    """The model-based half of DIM-SAC for one run.

    Parameters
    ----------
    env_id : str
        The task (its reward and termination functions score imagined steps).
    obs_dim, action_dim : int
        Sizes.
    config : DynaConfig
        Model-based settings.
    seed : int
        Seeds the model's initialisation, its fits and the rollout sampling.
    device : torch.device
        Where model and buffers live.
    """

    metric_keys = ("model/holdout_error", "model/fit_epochs", "model/fit_s", "model/buffer")
    """Keys of :meth:`metrics`."""

    def __init__(
        self, env_id: str, obs_dim: int, action_dim: int, config: DynaConfig, seed: int, device: torch.device
    ) -> None:
        task = task_functions(env_id)
        if task is None:
            raise DimctrlError(
                f"dim-sac needs the reward and termination functions of {env_id}, which dimctrl does not "
                f"know; tasks with known functions: {', '.join(known_tasks())}"
            )
        self.task: TaskFunctions = task
        self.config, self.seed, self.device = config, seed, device
        prior = simulator_prior(env_id, seed=seed) if config.prior == "simulator" else None
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + 7)
            self.model = IncrementalModel(obs_dim, action_dim, config.model, prior=prior).to(device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.fit.lr)
        capacity = config.rollouts_per_step * config.epoch_length * config.model_retain_epochs
        self.buffer = ReplayBuffer(obs_dim, action_dim, capacity, device)
        self.generator = torch.Generator(device=device).manual_seed(seed + 3)
        self.fits = 0
        self.last_fit: FitReport | None = None

    @property
    def ready(self) -> bool:
        """Whether the model has been fitted at least once."""
        return self.fits > 0

    def refit(self, real: ReplayBuffer) -> FitReport:
        """Refit the model on every real transition (warm start)."""
        b = real.rows()
        to_np = lambda t: t.detach().cpu().numpy()  # noqa: E731
        n = len(real)
        data = TransitionData(
            obs=to_np(b.obs),
            action=to_np(b.action),
            prev_action=to_np(b.prev_action),
            next_obs=to_np(b.next_obs),
            reward=to_np(b.reward),
            terminated=to_np(b.terminated) > 0.5,
            episode=np.zeros(n, np.int64),
            t=np.zeros(n, np.int64),
        )
        self.model.train()
        report = fit_model(self.model, data, self.config.fit, seed=self.seed + self.fits, optimizer=self.optimizer)
        self.model.eval()
        self.fits += 1
        self.last_fit = report
        return report

    @torch.no_grad()
    def rollout(self, real: ReplayBuffer, agent: SAC) -> None:
        """Imagine one step from ``rollouts_per_step`` real states and store the results."""
        start = real.sample(self.config.rollouts_per_step, self.generator)
        action = agent.sample_actions(start.obs)
        nxt = self.model.predict(start.obs, start.prev_action, action)
        reward = self.task.reward(start.obs, action, nxt)
        done = self.task.terminated(nxt)
        keep = torch.isfinite(nxt).all(-1) & torch.isfinite(reward)
        self.buffer.add_batch(
            Batch(
                obs=start.obs[keep],
                action=action[keep],
                reward=reward[keep],
                next_obs=nxt[keep],
                terminated=done[keep],
                prev_action=start.prev_action[keep],
            )
        )

    def sample(self, real: ReplayBuffer, batch_size: int, generator: torch.Generator) -> Batch:
        """A SAC batch of ``real_ratio`` real and the rest model transitions."""
        if len(self.buffer) == 0:
            return real.sample(batch_size, generator)
        n_real = round(self.config.real_ratio * batch_size)
        parts = [real.sample(n_real, generator)] if n_real else []
        if batch_size - n_real:
            parts.append(self.buffer.sample(batch_size - n_real, generator))
        if len(parts) == 1:
            return parts[0]
        return Batch(*(torch.cat([getattr(p, f) for p in parts]) for f in Batch.__dataclass_fields__))

    def metrics(self) -> dict[str, float]:
        """Model metrics for the trainer's log."""
        if self.last_fit is None:
            return {}
        return {
            "model/holdout_error": self.last_fit.holdout_error,
            "model/fit_epochs": float(self.last_fit.epochs),
            "model/fit_s": self.last_fit.wall_s,
            "model/buffer": float(len(self.buffer)),
        }

    def state_dict(self) -> dict[str, Any]:
        return copy.deepcopy(
            {
                "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "buffer": self.buffer.state_dict(),
                "generator": self.generator.get_state(),
                "fits": self.fits,
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.generator.set_state(state["generator"])
        self.fits = int(state["fits"])
