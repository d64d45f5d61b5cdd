"""Benchmark: learning curves of SAC, high update-to-data SAC and DIM-SAC side by side.

Each (algorithm, seed) pair is one `Trainer` run in its own process (runs go in parallel,
one CPU thread each). Per run the deterministic evaluation return is recorded every
``eval_every`` env steps; the report gives, per algorithm, the steps at which each seed
first reached the threshold, their median, the return at the budget, and the wall time per
env step, plus a plot of mean +/- std bands (the paper's Figure 2).

``sac-utd`` is SAC with as many updates per env step as DIM-SAC: without it a model-based
gain cannot be told apart from the gain of more updates.

    dimctrl bench learning-curves --env InvertedPendulum-v5 --algos sac,sac-utd,dim-sac --seeds 3
"""

from __future__ import annotations

import os
import statistics
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dimctrl.config import DynaConfig, TrainConfig, to_dict

THRESHOLDS = {"InvertedPendulum-v5": 950.0, "InvertedDoublePendulum-v5": 9100.0, "Hopper-v5": 3800.0}
"""Returns counted as solved (those used by MBPO and the paper's comparisons)."""

ALGOS = ("sac", "sac-utd", "dim-sac")


@dataclass(frozen=True)
class CurvesConfig:
    """Settings of the learning-curves benchmark."""

    env_id: str = "InvertedPendulum-v5"
    """Environment."""
    algos: tuple[str, ...] = ALGOS
    """Algorithms: sac (1 update per step), sac-utd and dim-sac (utd updates per step)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds, one run each."""
    steps: dict[str, int] = field(default_factory=lambda: {"sac": 20_000, "sac-utd": 6_000, "dim-sac": 6_000})
    """Env-step budget per algorithm."""
    utd: int = 10
    """Updates per env step of sac-utd and dim-sac."""
    learning_starts: int = 500
    """Random steps before learning (MBPO's 500 for the pendulum tasks)."""
    eval_every: int = 500
    """Evaluation period in env steps."""
    eval_episodes: int = 5
    """Episodes per evaluation."""
    threshold: float | None = None
    """Return counted as solved; None: the env's usual threshold."""
    dyna: DynaConfig = field(default_factory=DynaConfig)
    """DIM-SAC's model-based settings."""


def run_config(cfg: CurvesConfig, algo: str, seed: int) -> TrainConfig:
    """The TrainConfig of one run."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(ALGOS)}")
    return TrainConfig(
        env_id=cfg.env_id,
        algo="dim-sac" if algo == "dim-sac" else "sac",
        steps=cfg.steps.get(algo, max(cfg.steps.values())),
        seed=seed,
        learning_starts=cfg.learning_starts,
        updates_per_step=1 if algo == "sac" else cfg.utd,
        eval_every=cfg.eval_every,
        eval_episodes=cfg.eval_episodes,
        checkpoint_every=0,
        dyna=cfg.dyna,
    )


def _run_one(config: dict[str, Any], run_dir: str) -> dict[str, Any]:
    """Worker: one training run with one CPU thread (processes share the machine)."""
    import torch

    torch.set_num_threads(1)
    from dimctrl.config import from_dict
    from dimctrl.training.trainer import Trainer

    summary = Trainer(from_dict(TrainConfig, config), run_dir, show_progress=False).run()
    return {k: summary[k] for k in ("learning_curve", "wall_s", "steps", "eval_return_mean", "seed")}


def first_reaching(curve: list[list[float]], threshold: float) -> int | None:
    """Env steps of the first evaluation at or above ``threshold`` (None if never)."""
    return next((int(s) for s, r in curve if r >= threshold), None)


def run_benchmark(
    cfg: CurvesConfig, out_dir: Path, workers: int | None = None, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Train every (algorithm, seed) pair and summarise; returns the JSON-ready result."""
    threshold = cfg.threshold if cfg.threshold is not None else THRESHOLDS.get(cfg.env_id)
    if threshold is None:
        raise ValueError(f"no default threshold for {cfg.env_id}; pass one")
    jobs = {(a, s): run_config(cfg, a, s) for a in cfg.algos for s in cfg.seeds}
    runs: dict[tuple[str, int], dict[str, Any]] = {}
    workers = workers or os.cpu_count() or 1
    # Longest runs first, so the parallel workers finish together.
    order = sorted(jobs, key=lambda k: -jobs[k].steps * jobs[k].updates_per_step)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(_run_one, to_dict(jobs[k]), str(out_dir / f"{k[0]}-seed{k[1]}")): k for k in order}
        for done in as_completed(futures):
            key = futures[done]
            runs[key] = done.result()
            if progress:
                progress(f"{key[0]} seed {key[1]} done ({len(runs)}/{len(jobs)})")
    result: dict[str, Any] = {
        "benchmark": "learning-curves",
        "env": cfg.env_id,
        "threshold": threshold,
        "config": {**to_dict(cfg), "dyna": to_dict(cfg.dyna)},
        "algos": {},
    }
    for algo in cfg.algos:
        per_seed = [runs[(algo, s)] for s in cfg.seeds]
        reached = [first_reaching(r["learning_curve"], threshold) for r in per_seed]
        solved = [x for x in reached if x is not None]
        steps = jobs[(algo, cfg.seeds[0])].steps
        result["algos"][algo] = {
            "updates_per_step": jobs[(algo, cfg.seeds[0])].updates_per_step,
            "budget": steps,
            "steps_to_threshold": reached,
            # Seeds that never reached the threshold count as the budget (a lower bound).
            "median_steps_to_threshold": statistics.median([x if x is not None else steps for x in reached]),
            "seeds_reaching": len(solved),
            "return_at_budget": [r["learning_curve"][-1][1] for r in per_seed],
            "final_eval_return": [r["eval_return_mean"] for r in per_seed],
            "wall_s": [r["wall_s"] for r in per_seed],
            "ms_per_env_step": statistics.median(1e3 * r["wall_s"] / r["steps"] for r in per_seed),
            "curves": {str(s): r["learning_curve"] for s, r in zip(cfg.seeds, per_seed, strict=True)},
        }
    return result


def plot(result: dict[str, Any], path: Path) -> Path:
    """Mean +/- std of the evaluation return against env steps, one band per algorithm."""
    from dimctrl.plotting import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=120)
    for algo, row in result["algos"].items():
        curves = list(row["curves"].values())
        steps = sorted({s for c in curves for s, _ in c})
        values = np.array([[dict(map(tuple, c)).get(s, np.nan) for s in steps] for c in curves], dtype=float)
        mean, std = np.nanmean(values, 0), np.nanstd(values, 0)
        label = f"{algo} ({row['updates_per_step']} upd/step)"
        ax.plot(steps, mean, label=label)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    ax.axhline(result["threshold"], color="grey", linestyle="--", linewidth=0.8)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(f"{result['env']}: mean ± std over seeds")
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


def parse_steps(default: int, overrides: list[str], algos: tuple[str, ...]) -> dict[str, int]:
    """Step budgets per algorithm from ``--steps`` and ``--steps-for ALGO=N`` flags."""
    steps = {a: default for a in algos}
    for item in overrides:
        name, _, value = item.partition("=")
        if name not in algos or not value.isdigit():
            raise ValueError(f"--steps-for expects ALGO=N with ALGO in {', '.join(algos)}, got {item!r}")
        steps[name] = int(value)
    return steps
