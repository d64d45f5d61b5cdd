"""Dyna-style training on real and imagined transitions: DIM-SAC (paper, Alg. 1) and MBPO.

Every ``epoch_length`` environment steps the dynamics model is refitted on the real replay
buffer (warm start, early stopping), and so are a learned reward and termination where the
run learns them (:mod:`dimctrl.models.outcomes`). After each real step, ``rollouts_per_step``
model rollouts start from states drawn uniformly from the real buffer: the current policy
picks ``a_t``, the model predicts ``s_{t+1}``, and the run's reward and termination score
it; a rollout goes on for the scheduled number of steps or until it terminates. The trainer
then takes its SAC updates on batches that mix ``real_ratio`` real with model transitions.

=========== ===================================== ============================================
algorithm   model                                 rollouts
=========== ===================================== ============================================
dim-sac     deep incremental model, from          one step (the paper's), the prediction
            ``(s_t, a_{t-1}, a_t)``                itself; the state's recorded ``a_{t-1}``
mbpo        probabilistic ensemble (7 members,    1 to k steps on MBPO's linear schedule, each
            5 elites) from ``(s_t, a_t)``          step a sample of a random elite (Janner et al.)
=========== ===================================== ============================================

MBPO generates its 100k rollouts at once after each refit; here the same number is spread
over the epoch's steps (400 per step), so each comes from the current policy. The model
buffer keeps ``model_retain_epochs`` epochs of rollouts at the current length (sampling
reads the newest ones when the length grows and shrinks). Imagined steps whose prediction
or reward is not finite are dropped, their rollouts end there, and they are counted
(``model/discarded``).

:class:`Dyna` is composed into :class:`~dimctrl.training.trainer.Trainer`; it holds the
model, its optimiser, the model buffer and its own generator, and checkpoints them.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dimctrl.agents.sac import SAC
from dimctrl.batch import Batch
from dimctrl.config import DynaConfig, MBPOConfig, rollout_length
from dimctrl.envs.incremental import IncrementalMap
from dimctrl.models.data import TransitionData
from dimctrl.models.ensemble import ProbabilisticEnsemble
from dimctrl.models.fit import FitReport, fit_model
from dimctrl.models.incremental import IncrementalModel
from dimctrl.models.outcomes import Outcomes, TerminationFn
from dimctrl.models.prior import simulator_prior
from dimctrl.training.buffer import ReplayBuffer


class SimulatorPredictor:
    """Next observations from the nominal simulator (:class:`DynaConfig.oracle
    <dimctrl.config.DynaConfig>`): each observation is mapped to the simulator state it
    determines, stepped with its action and mapped back."""

    def __init__(self, env_id: str) -> None:
        from dimctrl.errors import DimctrlError
        from dimctrl.robot.simulator import BatchSimulator

        self.simulator = BatchSimulator(env_id)
        if self.simulator.robot.layout is None:
            raise DimctrlError(
                f"--oracle imagines with the simulator, stepping the state each observation determines; "
                f"{env_id}'s observation does not determine its state (InvertedPendulum, InvertedDoublePendulum, "
                "Hopper and Reacher's do)"
            )

    def predict(self, s: Tensor, a: Tensor) -> Tensor:
        """``(B, n)`` next observations of ``(B, n)`` observations under ``(B, m)`` actions."""
        sim = self.simulator
        x = sim.state_of(s.detach().cpu().double().numpy())
        nxt = sim.obs_of(sim.step(x, a.detach().cpu().double().numpy()))
        return torch.as_tensor(nxt, dtype=s.dtype, device=s.device)


class Dyna:
    """The model-based half of DIM-SAC or MBPO for one run.

    Parameters
    ----------
    env_id : str
        The task.
    obs_dim, action_dim : int
        Sizes.
    config : DynaConfig or MBPOConfig
        Model-based settings: a :class:`~dimctrl.config.DynaConfig` gives DIM-SAC's deep
        incremental model, an :class:`~dimctrl.config.MBPOConfig` MBPO's ensemble.
    seed : int
        Seeds the model's initialisation, its fits and the rollout sampling.
    device : torch.device
        Where model and buffers live.
    increments : IncrementalMap, optional
        The agent has an incremental policy (:mod:`dimctrl.envs.incremental`): its
        transitions are ``((s, a_prev), u, (s', a))``; the model is fitted on and imagines
        the robot's ``(s, a_prev, a, s')``, and model transitions are stored in the agent's view.
    reward, termination : str
        Where imagined steps' rewards and terminations come from (``auto``, ``known``,
        ``learned``, ``never``, ``module:function``; :mod:`dimctrl.models.outcomes`).
    termination_fn : callable, optional
        The user's termination function, already checked; it replaces ``termination``.
    """

    metric_keys = (
        "model/holdout_error",
        "model/fit_epochs",
        "model/fit_s",
        "model/buffer",
        "model/rollout_length",
        "model/discarded",
        "model/reward_holdout_error",
        "model/termination_holdout_error",
    )
    """Keys of :meth:`metrics`."""

    def __init__(
        self,
        env_id: str,
        obs_dim: int,
        action_dim: int,
        config: DynaConfig | MBPOConfig,
        seed: int,
        device: torch.device,
        increments: IncrementalMap | None = None,
        reward: str = "auto",
        termination: str = "auto",
        termination_fn: TerminationFn | None = None,
    ) -> None:
        self.outcomes = Outcomes(env_id, obs_dim, action_dim, reward, termination, device, termination_fn)
        self.config, self.seed, self.device = config, seed, device
        self.model: IncrementalModel | ProbabilisticEnsemble
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + 7)
            if isinstance(config, MBPOConfig):
                self.model = ProbabilisticEnsemble(obs_dim, action_dim, config.ensemble).to(device)
            else:
                prior = simulator_prior(env_id, seed=seed) if config.prior == "simulator" else None
                self.model = IncrementalModel(obs_dim, action_dim, config.model, prior=prior).to(device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.fit.lr)
        self.oracle = SimulatorPredictor(env_id) if isinstance(config, DynaConfig) and config.oracle else None
        self.increments = increments
        longest = max(config.rollout_schedule[2:])
        capacity = config.rollouts_per_step * config.epoch_length * longest * config.model_retain_epochs
        view = obs_dim + (action_dim if increments is not None else 0)  # what the agent observes
        self.buffer = ReplayBuffer(view, action_dim, capacity, device)
        self.generator = torch.Generator(device=device).manual_seed(seed + 3)
        self.fits = 0
        self.discarded = 0
        self.last_fit: FitReport | None = None

    @property
    def ready(self) -> bool:
        """Whether the model has been fitted at least once."""
        return self.fits > 0

    @property
    def rollout_length(self) -> int:
        """The current rollout length (the schedule's value at the number of epochs so far)."""
        return rollout_length(self.config.rollout_schedule, max(0, self.fits - 1))

    @property
    def retained(self) -> int:
        """Model transitions the buffer keeps at the current rollout length."""
        cfg = self.config
        return cfg.rollouts_per_step * cfg.epoch_length * self.rollout_length * cfg.model_retain_epochs

    def refit(self, real: ReplayBuffer, agent: SAC | None = None) -> FitReport:
        """Refit the model on every real transition (warm start); ``agent`` is not used."""
        b = real.rows()
        to_np = lambda t: t.detach().cpu().numpy()  # noqa: E731
        n = len(real)
        s, a_prev, a, s_next = (
            (b.obs, b.prev_action, b.action, b.next_obs) if self.increments is None else self.increments.robot(b)
        )
        data = TransitionData(
            obs=to_np(s),
            action=to_np(a),
            prev_action=to_np(a_prev),
            next_obs=to_np(s_next),
            reward=to_np(b.reward),
            terminated=to_np(b.terminated) > 0.5,
            episode=np.zeros(n, np.int64),
            t=np.zeros(n, np.int64),
        )
        self.model.train()
        report = fit_model(self.model, data, self.config.fit, seed=self.seed + self.fits, optimizer=self.optimizer)
        self.model.eval()
        self.outcomes.refit(data, self.config.fit, seed=self.seed + self.fits)
        self.fits += 1
        self.last_fit = report
        return report

    @torch.no_grad()
    def rollout(self, real: ReplayBuffer, agent: SAC) -> None:
        """Imagine rollouts from ``rollouts_per_step`` real states and store their steps."""
        start = real.sample(self.config.rollouts_per_step, self.generator)
        obs, prev_action = start.obs, start.prev_action
        for _ in range(self.rollout_length):
            action = agent.sample_actions(obs)
            nxt, reward, done = self._imagine(obs, prev_action, action)
            finite = torch.isfinite(nxt).all(-1) & torch.isfinite(reward)
            self.discarded += int((~finite).sum())
            self.buffer.add_batch(
                Batch(
                    obs=obs[finite],
                    action=action[finite],
                    reward=reward[finite],
                    next_obs=nxt[finite],
                    terminated=done[finite],
                    prev_action=prev_action[finite],
                )
            )
            going = finite & ~done
            if not bool(going.any()):
                break
            obs, prev_action = nxt[going], action[going]

    def _imagine(self, obs: Tensor, prev_action: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """One imagined step in the agent's view: next observations, rewards, terminations."""
        inc = self.increments
        if inc is None:
            s, a_prev, a = obs, prev_action, action
        else:  # the robot's state, previous and applied action
            s, a_prev, a = obs[:, : inc.obs_dim], obs[:, inc.obs_dim :], inc.applied(obs, action)
        if self.oracle is not None:
            s_next = self.oracle.predict(s, a)
        elif isinstance(self.model, ProbabilisticEnsemble):  # a sample of a random elite
            s_next = self.model.predict(s, a_prev, a, generator=self.generator)
        else:
            s_next = self.model.predict(s, a_prev, a)
        reward, done = self.outcomes.reward(s, a, s_next), self.outcomes.terminated(s_next)
        return (s_next if inc is None else torch.cat([s_next, a], -1)), reward, done

    def sample_parts(
        self, real: ReplayBuffer, batch_size: int, generator: torch.Generator
    ) -> tuple[Batch | None, Batch | None]:
        """The real and the model rows of a SAC batch (``real_ratio`` real; all real while
        the model buffer is empty); a part with no rows is None."""
        if len(self.buffer) == 0:
            return real.sample(batch_size, generator), None
        n_real = round(self.config.real_ratio * batch_size)
        real_part = real.sample(n_real, generator) if n_real else None
        model_part = (
            self.buffer.sample(batch_size - n_real, generator, newest=self.retained) if batch_size - n_real else None
        )
        return real_part, model_part

    def sample(self, real: ReplayBuffer, batch_size: int, generator: torch.Generator) -> Batch:
        """A SAC batch of ``real_ratio`` real and the rest model transitions."""
        parts = [p for p in self.sample_parts(real, batch_size, generator) if p is not None]
        if len(parts) == 1:
            return parts[0]
        return Batch.cat(parts)

    def metrics(self) -> dict[str, float]:
        """Model metrics for the trainer's log."""
        if self.last_fit is None:
            return {}
        return {
            "model/holdout_error": self.last_fit.holdout_error,
            "model/fit_epochs": float(self.last_fit.epochs),
            "model/fit_s": self.last_fit.wall_s,
            "model/buffer": float(min(len(self.buffer), self.retained)),
            "model/rollout_length": float(self.rollout_length),
            "model/discarded": float(self.discarded),
            **self.outcomes.metrics(),
        }

    def state_dict(self) -> dict[str, Any]:
        return copy.deepcopy(
            {
                "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "buffer": self.buffer.state_dict(),
                "generator": self.generator.get_state(),
                "fits": self.fits,
                "discarded": self.discarded,
                "outcomes": self.outcomes.state_dict(),
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.generator.set_state(state["generator"])
        self.fits = int(state["fits"])
        self.discarded = int(state.get("discarded", 0))
        if "outcomes" in state:
            self.outcomes.load_state_dict(state["outcomes"])
