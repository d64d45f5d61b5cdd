"""Benchmark: prediction accuracy of the deep incremental model's forms against MBPO's ensemble.

For each environment one data set is collected and shared by every form: smooth random
actions plus a trained policy's actions (with exploration noise). Whole episodes are held
out for testing. Each form is fitted with the same stopping rule
(:func:`dimctrl.models.fit.fit_model`) and scored on the held-out episodes:

* ``one_step``: squared error of ``s_{t+1}``, per dimension in units of the std of the
  one-step state change, averaged over dimensions (1.0 = predicting no change);
* ``k_step``: the same for ``s_{t+k}`` after ``k`` open-loop model steps driven by the
  recorded actions, in units of the std of the k-step change.

    dimctrl bench model-accuracy --env InvertedPendulum-v5,Hopper-v5 --json accuracy.json
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dimctrl.artifacts import load_policy
from dimctrl.config import EnsembleConfig, FitConfig, ModelConfig, check_types
from dimctrl.envs import make_env
from dimctrl.errors import DimctrlError
from dimctrl.models.data import TransitionData, collect, smooth_random_actor
from dimctrl.models.ensemble import ProbabilisticEnsemble
from dimctrl.models.fit import fit_model
from dimctrl.models.incremental import IncrementalModel
from dimctrl.models.scoring import score
from dimctrl.resources import shipped_policies


@dataclass(frozen=True)
class AccuracyConfig:
    """Settings of the model-accuracy benchmark."""

    envs: tuple[str, ...] = ("InvertedPendulum-v5", "Hopper-v5")
    """Environments to benchmark."""
    random_steps: int = 10_000
    """Transitions of smooth random actions per environment."""
    policy_steps: int = 10_000
    """Transitions of the trained policy per environment (0 to skip)."""
    policy_noise: float = 0.1
    """Gaussian action noise on the policy, as a fraction of the action range."""
    holdout: float = 0.2
    """Share of episodes held out for testing."""
    horizon: int = 10
    """Open-loop steps of the multi-step error."""
    hidden: tuple[int, ...] = (200, 200, 200)
    """Hidden widths of the incremental forms (the ensemble keeps MBPO's 4x200)."""
    fit: FitConfig = field(default_factory=FitConfig)
    """Stopping rule and optimiser, the same for every form."""
    seed: int = 0
    """Seed of data collection, splits and initialisation."""

    def __post_init__(self) -> None:
        check_types(self)


def _policy_path(env_id: str) -> Path | None:
    return shipped_policies().get(f"sac-{env_id}")


def build_dataset(env_id: str, cfg: AccuracyConfig, policy: str | Path | None = None) -> tuple[TransitionData, str]:
    """Collect the shared data set of one environment; returns it and a description."""
    env = make_env(env_id, seed=cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    box: Any = env.action_space
    low, high = box.low, box.high
    parts = [collect(env, cfg.random_steps, smooth_random_actor(low, high, rng), seed=cfg.seed, rng=rng)]
    source = f"{cfg.random_steps} smooth random"
    if cfg.policy_steps:
        path = Path(policy) if policy else _policy_path(env_id)
        if path is None:
            raise DimctrlError(
                f"no trained policy for {env_id}: expected a shipped policy sac-{env_id} or pass one "
                "(dimctrl pretrain --env ... --out DIR), or use --policy-steps 0"
            )
        pi = load_policy(path, env_id=env_id)
        parts.append(collect(env, cfg.policy_steps, pi.act, seed=cfg.seed + 1, action_noise=cfg.policy_noise, rng=rng))
        source += f" + {cfg.policy_steps} policy ({path.name}, noise {cfg.policy_noise})"
    return TransitionData.concat(parts), source


def candidates(obs_dim: int, action_dim: int, cfg: AccuracyConfig) -> dict[str, Callable[[], torch.nn.Module]]:
    """The model forms compared (diagonal only where L is square)."""
    h = cfg.hidden
    forms: dict[str, Callable[[], torch.nn.Module]] = {
        "paper": lambda: IncrementalModel(obs_dim, action_dim, ModelConfig("paper", hidden=h)),
        "paper[s,a_prev,a]": lambda: IncrementalModel(
            obs_dim, action_dim, ModelConfig("paper", inputs=("s", "a_prev", "a"), hidden=h)
        ),
        "affine": lambda: IncrementalModel(obs_dim, action_dim, ModelConfig("affine", hidden=h)),
    }
    if obs_dim == action_dim:
        forms["affine-diag"] = lambda: IncrementalModel(
            obs_dim, action_dim, ModelConfig("affine", hidden=h, diagonal=True)
        )
    forms["delta"] = lambda: IncrementalModel(obs_dim, action_dim, ModelConfig("delta", hidden=h))
    forms["ensemble"] = lambda: ProbabilisticEnsemble(obs_dim, action_dim, EnsembleConfig())
    return forms


def run_benchmark(
    cfg: AccuracyConfig,
    policies: dict[str, str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run every form on every environment; returns the JSON-ready result."""
    result: dict[str, Any] = {"benchmark": "model-accuracy", "horizon": cfg.horizon, "envs": {}}
    for env_id in cfg.envs:
        started = time.perf_counter()
        data, source = build_dataset(env_id, cfg, (policies or {}).get(env_id))
        train, test = data.split_episodes(cfg.holdout, np.random.default_rng(cfg.seed))
        rows: dict[str, Any] = {}
        for name, make in candidates(data.obs_dim, data.action_dim, cfg).items():
            if progress:
                progress(f"{env_id}: fitting {name}")
            torch.manual_seed(cfg.seed)
            model = make()
            # MBPO regularises its ensemble with weight decay; the other forms train without.
            fit_cfg = cfg.fit if name != "ensemble" else dataclasses.replace(cfg.fit, weight_decay=5e-5)
            report = fit_model(model, train, fit_cfg, seed=cfg.seed)  # type: ignore[arg-type]
            model.eval()
            rows[name] = {
                **score(model.predict, train, test, cfg.horizon),  # type: ignore[arg-type]
                "fit_wall_s": report.wall_s,
                "epochs": report.epochs,
                "parameters": sum(p.numel() for p in model.parameters()),
            }
        result["envs"][env_id] = {
            "data": source,
            "train_rows": len(train),
            "test_rows": len(test),
            "obs_dim": data.obs_dim,
            "action_dim": data.action_dim,
            "forms": rows,
            "wall_s": time.perf_counter() - started,
        }
        ens = rows["ensemble"]["one_step"]
        result["envs"][env_id]["affine_vs_ensemble_one_step"] = rows["affine"]["one_step"] / max(ens, 1e-12)
    return result


def plot(result: dict[str, Any], path: Path) -> Path:
    """Grouped bars of one-step and k-step error per form, one panel per environment."""
    from dimctrl.plotting import pyplot, save_figure

    envs = list(result["envs"])
    fig, axes = pyplot().subplots(1, len(envs), figsize=(5.5 * len(envs), 3.8), dpi=120, squeeze=False)
    for ax, env_id in zip(axes[0], envs, strict=True):
        forms = result["envs"][env_id]["forms"]
        names = list(forms)
        x = np.arange(len(names))
        for offset, key, label in ((-0.2, "one_step", "1 step"), (0.2, "k_step", f"{result['horizon']} steps")):
            ax.bar(x + offset, [max(forms[n][key] or 0.0, 1e-6) for n in names], width=0.4, label=label)
        ax.set_yscale("log")
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.set_ylabel("normalised error (1 = no change)")
        ax.set_title(env_id)
        ax.grid(alpha=0.3, axis="y")
        ax.legend()
    return save_figure(fig, path)
