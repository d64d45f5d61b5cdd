"""The training loop of `dimctrl pretrain`: environment + agent + replay buffer + logger.

A run folder holds everything about one run::

    RUN/
      run.json          config and status (running / interrupted / failed / finished)
      run.lock          held by the process training the run (a second one is refused)
      train.csv         training metrics every `log_every` steps
      eval.csv          deterministic evaluations every `eval_every` steps
      tb/               TensorBoard events
      checkpoint.pt     agent, optimiser, replay buffer, RNG states, progress
      policy/           the saved policy artifact (see dimctrl.artifacts)
      summary.json      the final summary
      learning_curve.png  evaluation return against environment steps

Ctrl-C or SIGTERM writes a checkpoint at the current step and stops; :meth:`Trainer.resume`
continues from the last checkpoint (after a SIGKILL that is the last periodic one; a run
killed before its first checkpoint starts again from step 0 with its recorded settings). The
environment starts a fresh episode on resume; transitions already in the buffer are kept,
and the networks, optimiser and random generators continue exactly where they were.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
import signal
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from dimctrl import atomic
from dimctrl.agents.sac import SAC
from dimctrl.artifacts import save_policy
from dimctrl.config import DynaConfig, MBPOConfig, TrainConfig, from_dict, to_dict
from dimctrl.envs import make_env
from dimctrl.envs.incremental import IncrementalActions, IncrementalMap
from dimctrl.errors import ArtifactError, DimctrlError, Interrupted
from dimctrl.models.outcomes import TerminationFn, check_termination, user_termination
from dimctrl.plotting import plot_learning_curve
from dimctrl.training.buffer import ReplayBuffer
from dimctrl.training.dyna import Dyna
from dimctrl.training.evaluate import run_episodes
from dimctrl.training.logger import RunLogger
from dimctrl.training.mnm import MnM

CHECKPOINT = "checkpoint.pt"
CHECKPOINT_FORMAT = "dimctrl-checkpoint"
CHECKPOINT_VERSION = 1
EVAL_SEED_OFFSET = 10_000
FINAL_EVAL_EPISODES = 10


class TrainingInterrupted(Interrupted):
    """Training stopped on a signal after writing a checkpoint; resume to continue."""

    def __init__(self, run_dir: Path, step: int) -> None:
        super().__init__(f"interrupted at step {step}; checkpoint written, continue with --resume {run_dir}")
        self.run_dir, self.step = run_dir, step


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; ``cuda`` fails clearly without a GPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DimctrlError("--device cuda was asked for, but PyTorch sees no CUDA device")
    return torch.device(name)


@dataclass
class Progress:
    """Counters that a checkpoint carries across a resume."""

    step: int = 0
    episodes: int = 0
    wall_s: float = 0.0
    curve: list[list[float]] = field(default_factory=list)
    recent_returns: list[float] = field(default_factory=list)


@contextlib.contextmanager
def _run_lock(run_dir: Path) -> Iterator[None]:
    """Hold ``RUN/run.lock`` (an advisory ``flock``) while training; refuse a second holder."""
    with (run_dir / "run.lock").open("a+", encoding="utf-8") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            raise DimctrlError(
                f"{run_dir} is being trained by another process (pid {holder}); wait for it or stop it first"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        try:
            yield
        finally:
            f.seek(0)
            f.truncate()
            fcntl.flock(f, fcntl.LOCK_UN)


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[Callable[[], bool]]:
    """Turn SIGINT/SIGTERM into a flag the loop polls, so it can checkpoint and stop."""
    flag = {"stop": False}

    def handler(signum: int, frame: object) -> None:
        flag["stop"] = True

    previous = {}
    with contextlib.suppress(ValueError):  # not the main thread: leave signals alone
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    try:
        yield lambda: flag["stop"]
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


class Trainer:
    """Trains an agent in one environment and writes a run folder.

    Parameters
    ----------
    config : TrainConfig
        What to train and how.
    run_dir : Path
        The run folder; it must not hold a run yet (see :meth:`resume` for that).
    show_progress : bool
        Show a progress bar (rich) with the current return.
    termination : callable, optional
        The robot's termination for imagined transitions (model-based algos), a Python
        function of the ``(B, n)`` next observations (float64 NumPy) returning ``(B,)``
        booleans; it replaces ``config.termination``. A module-level function is recorded as
        ``module:function`` so that a resume finds it again; any other must be passed again
        to :meth:`resume`.

    Raises
    ------
    DimctrlError
        Before anything is trained: a run folder already in use, an unknown task, a
        termination function that cannot be imported, takes other arguments or does not
        return one boolean per observation, a reward or termination named ``known`` on a
        task whose functions dimctrl does not know.
    """

    def __init__(
        self,
        config: TrainConfig,
        run_dir: str | Path,
        show_progress: bool = True,
        termination: TerminationFn | None = None,
        _checkpoint: dict[str, Any] | None = None,
        _restart: bool = False,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.show_progress = show_progress
        self._loaded_step = None if _checkpoint is None else int(_checkpoint["progress"]["step"])
        self._restart = _restart
        if self.run_dir.exists() and not self.run_dir.is_dir():
            raise DimctrlError(f"{self.run_dir}: is a file, not a run folder")
        if _checkpoint is None and not _restart and _holds_run(self.run_dir):
            raise DimctrlError(
                f"{self.run_dir} already holds a run; pass --resume {self.run_dir} to continue it, "
                "or choose another --out"
            )
        if termination is not None:
            config = dataclasses.replace(config, termination=python_name(termination))
        self.config = config
        self.device = resolve_device(config.device)
        torch.manual_seed(config.seed)
        self.env = make_env(config.env_id, scenario=config.scenario, seed=config.seed)
        self.termination_fn = self._termination(termination)
        self.eval_env = make_env(config.env_id, scenario=config.scenario, seed=config.seed + EVAL_SEED_OFFSET)
        obs_space, act_space = self.env.observation_space, self.env.action_space
        if not (isinstance(obs_space, gym.spaces.Box) and isinstance(act_space, gym.spaces.Box)):
            raise DimctrlError(f"{config.env_id}: dimctrl needs Box observation and action spaces")
        self.robot_spaces = (obs_space, act_space)  # what the artifact records
        robot_obs_dim = int(np.prod(obs_space.shape))
        self.increments: IncrementalMap | None = None
        if config.policy == "incremental":
            if config.algo == "mnm":
                raise DimctrlError("--policy incremental is not implemented for mnm; use sac, dim-sac or mbpo")
            self.env = IncrementalActions(self.env, config.increment_limit)
            self.eval_env = IncrementalActions(self.eval_env, config.increment_limit)
            as_tensor = lambda b: torch.as_tensor(b, dtype=torch.float32, device=self.device)  # noqa: E731
            limit = config.increment_limit
            self.increments = IncrementalMap(robot_obs_dim, as_tensor(act_space.low), as_tensor(act_space.high), limit)
            obs_space, act_space = self.env.observation_space, self.env.action_space
            assert isinstance(obs_space, gym.spaces.Box) and isinstance(act_space, gym.spaces.Box)
        self.obs_dim, self.action_dim = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
        self.agent = SAC(self.obs_dim, act_space.low, act_space.high, config.sac, config.seed, self.device)
        self.buffer = ReplayBuffer(self.obs_dim, self.action_dim, min(config.buffer_size, config.steps), self.device)
        self.sampler = torch.Generator(device=self.device).manual_seed(config.seed + 2)
        self.dyna = model_based(
            config, robot_obs_dim, self.action_dim, self.device, self.increments, self.termination_fn
        )
        self.progress = Progress()
        if _checkpoint is not None:
            self._restore(_checkpoint)
        elif config.init_from is not None:
            self._init_agent(config.init_from)

    @classmethod
    def resume(
        cls,
        run_dir: str | Path,
        steps: int | None = None,
        show_progress: bool = True,
        termination: TerminationFn | None = None,
    ) -> Trainer:
        """Continue the run in ``run_dir`` from its checkpoint.

        Parameters
        ----------
        run_dir : path
            A run folder with ``checkpoint.pt``.
        steps : int, optional
            A new, larger step budget (to extend a finished run); by default the saved one.
        termination : callable, optional
            The run's Python termination function, where it was not a module-level one.
        """
        if not (Path(run_dir) / CHECKPOINT).exists() and (Path(run_dir) / "run.json").exists():
            # Killed before its first checkpoint: start again from step 0 with the recorded settings.
            saved = from_dict(TrainConfig, _read_run_record(run_dir)["config"])
            config = dataclasses.replace(saved, steps=steps) if steps is not None else saved
            return cls(config, run_dir, show_progress=show_progress, termination=termination, _restart=True)
        checkpoint = load_checkpoint(run_dir)
        saved = from_dict(TrainConfig, checkpoint["config"])
        if steps is not None and steps < checkpoint["progress"]["step"]:
            raise DimctrlError(f"--steps {steps} is below the {checkpoint['progress']['step']} steps already done")
        config = dataclasses.replace(saved, steps=steps) if steps is not None else saved
        return cls(config, run_dir, show_progress=show_progress, termination=termination, _checkpoint=checkpoint)

    def _termination(self, given: TerminationFn | None) -> TerminationFn | None:
        """The user's termination function, checked on this task's observations before training;
        None where the run's termination is named (auto, known, learned, never)."""
        spec = self.config.termination
        if given is None and spec == "python":
            raise DimctrlError(
                f"{self.run_dir}: this run's termination was a Python function that cannot be imported by name; "
                "pass it again (Trainer.resume(run, termination=fn))"
            )
        if given is None and ":" not in spec:
            return None
        if self.config.algo == "sac":
            raise DimctrlError("--termination scores imagined transitions; --algo sac imagines none")
        sample = observation_sample(self.config.env_id, self.config.scenario, self.config.seed)
        if given is not None:
            check_termination(given, sample, spec)
            return given
        return user_termination(spec, sample)

    # -- checkpoints -------------------------------------------------------------------

    def _init_agent(self, run_dir: str) -> None:
        """Load the SAC agent of another run (same environment) as the starting point; or, from
        a policy artifact (a shipped policy's name), its actor, the critics starting fresh."""
        if not (Path(run_dir) / CHECKPOINT).exists():
            from dimctrl.artifacts import ArtifactError, load_policy

            try:
                policy = load_policy(run_dir)
            except ArtifactError as exc:
                what = "neither a run folder nor a policy artifact"
                raise DimctrlError(f"--init-from {run_dir}: {what}: {exc}") from None
            env_id = self.config.env_id
            form = "incremental" if policy.increment_limit is not None else "absolute"
            if form != self.config.policy:
                raise self._form_mismatch(run_dir, form)
            if policy.env_id != env_id:
                raise DimctrlError(f"--init-from {run_dir}: that policy is for {policy.env_id}, not {env_id}")
            if tuple(policy.actor.hidden) != tuple(self.config.sac.hidden):
                mine = self.config.sac.hidden
                raise DimctrlError(f"--init-from {run_dir}: its actor is {tuple(policy.actor.hidden)}, not {mine}")
            self.agent.actor.load_state_dict(policy.actor.state_dict())
            return
        ckpt = load_checkpoint(run_dir)
        other = from_dict(TrainConfig, ckpt["config"])
        if other.env_id != self.config.env_id:
            raise DimctrlError(f"--init-from {run_dir}: that run trained {other.env_id}, not {self.config.env_id}")
        if other.policy != self.config.policy:
            raise self._form_mismatch(run_dir, other.policy)
        if other.sac.hidden != self.config.sac.hidden:
            mine = self.config.sac.hidden
            raise DimctrlError(f"--init-from {run_dir}: its networks are {other.sac.hidden}, not {mine}")
        self.agent.load_state_dict(ckpt["agent"])

    def _form_mismatch(self, run_dir: str, form: str) -> DimctrlError:
        article = "an" if form[0] in "aeiou" else "a"
        trains = f"this run trains --policy {self.config.policy}"
        return DimctrlError(f"--init-from {run_dir}: {article} {form} policy, but {trains}")

    def _restore(self, ckpt: dict[str, Any]) -> None:
        self.agent.load_state_dict(ckpt["agent"])
        self.buffer.load_state_dict(ckpt["buffer"])
        self.sampler.set_state(ckpt["rng"]["sampler"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        self.env.action_space.np_random.bit_generator.state = ckpt["rng"]["action_space"]
        if self.dyna is not None:
            self.dyna.load_state_dict(ckpt["dyna"])
        self.progress = Progress(**ckpt["progress"])

    def save_checkpoint(self) -> Path:
        """Write ``checkpoint.pt`` atomically (agent, buffer, RNG states, progress)."""
        state = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": to_dict(self.config),
            "agent": self.agent.state_dict(),
            "buffer": self.buffer.state_dict(),
            "rng": {
                "sampler": self.sampler.get_state(),
                "torch": torch.get_rng_state(),
                "action_space": self.env.action_space.np_random.bit_generator.state,
            },
            "progress": self.progress.__dict__,
            "dyna": None if self.dyna is None else self.dyna.state_dict(),
        }
        path = self.run_dir / CHECKPOINT
        atomic.write_with(path, lambda f: torch.save(state, f))
        return path

    def _write_status(self, status: str, error: str | None = None) -> None:
        record: dict[str, Any] = {"status": status, "step": self.progress.step, "config": to_dict(self.config)}
        if error is not None:
            record["error"] = error
        atomic.write_json(self.run_dir / "run.json", record)

    def _check_unchanged(self) -> None:
        """Under the lock: the folder still holds what this trainer was built from."""
        on_disk = (self.run_dir / CHECKPOINT).exists()
        if self._loaded_step is None and not self._restart and _holds_run(self.run_dir):
            raise DimctrlError(f"{self.run_dir}: another process started a run here; choose another --out")
        if self._loaded_step is not None:
            step = int(load_checkpoint(self.run_dir)["progress"]["step"]) if on_disk else None
            if step != self._loaded_step:
                raise DimctrlError(
                    f"{self.run_dir}: the checkpoint changed since it was loaded (step {self._loaded_step} -> {step}); "
                    f"another process trained this run; --resume {self.run_dir} again"
                )

    # -- the loop ----------------------------------------------------------------------

    def evaluate(self, episodes: int) -> dict[str, Any]:
        """Deterministic evaluation on the same seeded initial states every time."""
        return run_episodes(
            lambda o: self.agent.act(o, deterministic=True),
            self.eval_env,
            episodes,
            self.config.seed + EVAL_SEED_OFFSET,
        )

    def run(self) -> dict[str, Any]:
        """Train to ``config.steps`` and return the summary (also written to summary.json).

        Raises
        ------
        DimctrlError
            If another process is training the same run folder.
        TrainingInterrupted
            On SIGINT/SIGTERM, after writing a checkpoint.
        """
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DimctrlError(f"{self.run_dir}: cannot create the run folder ({exc.strerror or exc})") from exc
        with _run_lock(self.run_dir):
            self._check_unchanged()
            try:
                return self._train()
            except TrainingInterrupted:
                raise
            except BaseException as exc:  # the record must not say "running" after a crash
                self._write_status("failed", error=f"{type(exc).__name__}: {exc}")
                raise

    def _train(self) -> dict[str, Any]:
        cfg, prog = self.config, self.progress
        resume_step = prog.step if prog.step > 0 else (0 if self._restart else None)
        keys = list(SAC.metric_keys) + (list(self.dyna.metric_keys) if self.dyna is not None else [])
        logger = RunLogger(self.run_dir, keys, resume_step=resume_step)
        self._write_status("running")
        start_wall = time.perf_counter() - prog.wall_s
        obs, _ = self.env.reset(seed=cfg.seed + prog.step)
        prev_action = np.zeros(self.action_dim, dtype=np.float32)
        episode_return, last_return = 0.0, (prog.recent_returns[-1] if prog.recent_returns else None)
        recent = deque(prog.recent_returns, maxlen=20)
        metrics: dict[str, torch.Tensor] = {}
        bar = _ProgressBar(cfg.steps, prog.step, enabled=self.show_progress, label=f"{cfg.algo} {cfg.env_id}")
        try:
            with _stop_on_signals() as stop_requested, bar:
                while prog.step < cfg.steps:
                    if prog.step < cfg.learning_starts and cfg.init_from is None:
                        action = self.env.action_space.sample()
                    else:
                        action = self.agent.act(obs, deterministic=False)
                    next_obs, reward, terminated, truncated, _ = self.env.step(action)
                    self.buffer.add(obs, action, float(reward), next_obs, terminated, prev_action)
                    episode_return += float(reward)
                    prog.step += 1
                    if terminated or truncated:
                        prog.episodes += 1
                        last_return = episode_return
                        recent.append(episode_return)
                        prog.recent_returns = list(recent)
                        episode_return = 0.0
                        obs, _ = self.env.reset()
                        prev_action = np.zeros(self.action_dim, dtype=np.float32)
                    else:
                        obs, prev_action = next_obs, np.asarray(action, dtype=np.float32)

                    if prog.step >= cfg.learning_starts:
                        metrics = self._learn(prog.step - cfg.learning_starts)

                    prog.wall_s = time.perf_counter() - start_wall
                    if prog.step % cfg.log_every == 0:
                        values = {k: float(v) for k, v in metrics.items()}
                        if self.dyna is not None:
                            values.update(self.dyna.metrics())
                        logger.log_train(prog.step, prog.wall_s, prog.episodes, last_return, values)
                    if cfg.eval_every and prog.step % cfg.eval_every == 0:
                        stats = self.evaluate(cfg.eval_episodes)
                        prog.curve.append([prog.step, stats["return_mean"]])
                        logger.log_eval(prog.step, prog.wall_s, stats)
                        bar.eval_return = stats["return_mean"]
                    bar.update(prog.step, float(np.mean(recent)) if recent else None)
                    if stop_requested():
                        self.save_checkpoint()
                        self._write_status("interrupted")
                        raise TrainingInterrupted(self.run_dir, prog.step)
                    if cfg.checkpoint_every and prog.step % cfg.checkpoint_every == 0 and prog.step < cfg.steps:
                        self.save_checkpoint()
        finally:
            logger.close()
        return self._finish()

    def _learn(self, steps_learning: int) -> dict[str, torch.Tensor]:
        """The updates after one environment step: SAC on real data, or DIM-SAC's Algorithm 1."""
        cfg, dyna = self.config, self.dyna
        if dyna is not None:
            if not dyna.ready or steps_learning % dyna_config(cfg).epoch_length == 0:
                dyna.refit(self.buffer, self.agent)
            dyna.rollout(self.buffer, self.agent)
        metrics: dict[str, torch.Tensor] = {}
        for _ in range(cfg.updates_per_step):
            if dyna is not None:
                batch = dyna.sample(self.buffer, cfg.sac.batch_size, self.sampler)
            else:
                batch = self.buffer.sample(cfg.sac.batch_size, self.sampler)
            metrics = self.agent.update(batch)
        return metrics

    def _finish(self) -> dict[str, Any]:
        cfg, prog = self.config, self.progress
        final = self.evaluate(FINAL_EVAL_EPISODES)
        if not prog.curve or prog.curve[-1][0] != prog.step:
            prog.curve.append([prog.step, final["return_mean"]])
        self.save_checkpoint()
        summary = {
            "env": cfg.env_id,
            "algo": cfg.algo,
            "steps": prog.step,
            "seed": cfg.seed,
            "scenario": cfg.scenario,
            "eval_return_mean": final["return_mean"],
            "eval_return_std": final["return_std"],
            "eval_episodes": FINAL_EVAL_EPISODES,
            "eval_returns": final["returns"],
            "learning_curve": prog.curve,
            "episodes": prog.episodes,
            "updates": self.agent.updates,
            "wall_s": round(prog.wall_s, 2),
            "device": str(self.device),
            "run_dir": str(self.run_dir),
            "policy": str(self.run_dir / "policy"),
        }
        save_policy(
            self.run_dir / "policy",
            self.agent.actor,
            cfg.env_id,
            *self.robot_spaces,
            cfg.algo,
            to_dict(cfg),
            {k: summary[k] for k in ("steps", "eval_return_mean", "eval_return_std", "learning_curve", "wall_s")},
            model=None if self.dyna is None else self.dyna.model,
            increment_limit=cfg.increment_limit if cfg.policy == "incremental" else None,
            outcomes=None if self.dyna is None else self.dyna.outcomes.learned,
        )
        plot_learning_curve(
            prog.curve, self.run_dir / "learning_curve.png", f"{cfg.algo} on {cfg.env_id}, seed {cfg.seed}"
        )
        atomic.write_json(self.run_dir / "summary.json", summary)
        self._write_status("finished")
        return summary


def dyna_config(config: TrainConfig) -> DynaConfig | MBPOConfig:
    """The model-based settings an algorithm reads (``dyna`` for dim-sac, ``mbpo`` for mbpo and mnm)."""
    return config.dyna if config.algo == "dim-sac" else config.mbpo


def model_based(
    config: TrainConfig,
    obs_dim: int,
    action_dim: int,
    device: torch.device,
    increments: IncrementalMap | None = None,
    termination_fn: TerminationFn | None = None,
) -> Dyna | MnM | None:
    """The model-based half of an algorithm: None for sac, a :class:`Dyna` for dim-sac and mbpo,
    :class:`MnM` for mnm. ``obs_dim`` is the robot's observation width (the model's)."""
    if config.algo == "sac":
        return None
    outcomes = (config.reward, config.termination, termination_fn)
    if config.algo == "mnm":
        mnm = (config.mbpo, config.mnm, config.sac.gamma)
        return MnM(config.env_id, obs_dim, action_dim, *mnm, config.seed, device, *outcomes)
    return Dyna(config.env_id, obs_dim, action_dim, dyna_config(config), config.seed, device, increments, *outcomes)


def python_name(fn: TerminationFn) -> str:
    """``module:qualname`` of a function importable by that name, else ``python``."""
    import importlib

    module, name = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if not module or "<" in name or module == "__main__":
        return "python"
    try:
        found: Any = importlib.import_module(module)
        for part in name.split("."):
            found = getattr(found, part)
    except (ImportError, AttributeError):
        return "python"
    return f"{module}:{name}" if found is fn else "python"


def observation_sample(env_id: str, scenario: str | None, seed: int, rows: int = 32) -> np.ndarray:
    """``(rows, n)`` float64 observations of the task for checking a user's function: the first
    steps of episodes under random actions, in an environment of its own (the run's
    environments and their random streams are not touched)."""
    probe = make_env(env_id, scenario=scenario, seed=seed + 31_337)
    try:
        obs, _ = probe.reset(seed=seed + 31_337)
        out = [np.asarray(obs, np.float64).ravel()]
        while len(out) < rows:
            obs, _, terminated, truncated, _ = probe.step(probe.action_space.sample())
            out.append(np.asarray(obs, np.float64).ravel())
            if terminated or truncated:
                obs, _ = probe.reset()
        return np.stack(out)
    finally:
        probe.close()


def _holds_run(run_dir: Path) -> bool:
    return (run_dir / "run.json").exists() or (run_dir / CHECKPOINT).exists()


def _read_run_record(run_dir: str | Path) -> dict[str, Any]:
    path = Path(run_dir) / "run.json"
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{path}: unreadable run record ({exc})") from exc
    if not isinstance(record, dict) or not isinstance(record.get("config"), dict):
        raise ArtifactError(f"{path}: run record holds no config")
    return record


def load_checkpoint(run_dir: str | Path) -> dict[str, Any]:
    """Load and check ``RUN/checkpoint.pt`` (tensors and plain data only; no pickled code).

    Raises
    ------
    ArtifactError
        If the checkpoint is missing, truncated or of another format.
    """
    path = Path(run_dir) / CHECKPOINT
    if not path.exists():
        raise ArtifactError(f"{run_dir}: no {CHECKPOINT} to resume from")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a damaged zip/pickle
        raise ArtifactError(f"{path}: corrupt checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ArtifactError(f"{path}: not a dimctrl checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ArtifactError(f"{path}: checkpoint version {ckpt.get('version')} is not {CHECKPOINT_VERSION}")
    return ckpt


class _ProgressBar:
    """A rich progress bar showing steps/s, recent training return and last eval return."""

    def __init__(self, total: int, start: int, enabled: bool, label: str) -> None:
        self.enabled, self.total, self.start, self.label = enabled, total, start, label
        self.eval_return: float | None = None
        self._last = time.perf_counter()
        self._progress: Any = None

    def __enter__(self) -> _ProgressBar:
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._progress = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[info]}"),
                TimeRemainingColumn(),
            )
            self._progress.__enter__()
            self._task = self._progress.add_task(self.label, total=self.total, completed=self.start, info="")
        return self

    def update(self, step: int, train_return: float | None) -> None:
        if self._progress is None or (time.perf_counter() - self._last < 0.2 and step < self.total):
            return
        self._last = time.perf_counter()
        info = []
        if train_return is not None:
            info.append(f"return {train_return:8.1f}")
        if self.eval_return is not None:
            info.append(f"eval {self.eval_return:8.1f}")
        self._progress.update(self._task, completed=step, info="  ".join(info))

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.__exit__(None, None, None)
