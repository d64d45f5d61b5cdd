"""Benchmark: the paper's comparison, learning curves of SAC, MBPO, MnM and DIM-SAC side by side.

Each (algorithm, seed) pair is one :class:`~dimctrl.training.trainer.Trainer` run, a cell of a
:mod:`dimctrl.sweep` (local processes, one CPU thread each, or a Ray cluster). A cell's record
is written when its run finishes, so an interrupted benchmark run again with the same
``--out`` trains only the runs that were not finished. Per run the deterministic evaluation
return is recorded every ``eval_every`` env steps; the report gives, per algorithm, the steps
at which each seed first reached the threshold, the return at the budget, the wall time and
the SAC updates per second, as JSON, a markdown table and a plot of mean +/- std bands (the
paper's Figure 2).

=========== =======================================================================
algorithm   what it is
=========== =======================================================================
sac         SAC, one update per env step
sac-utd     SAC with the model-based methods' updates per env step: without it a
            model-based gain cannot be told apart from the gain of more updates
mbpo        MBPO (Janner et al. 2019): ensemble, k-step rollouts, its per-task settings
mnm         MnM (Eysenbach et al. 2022) on MBPO's settings (dimctrl.training.mnm)
dim-sac     the paper's DIM-SAC: deep incremental model, one-step rollouts
dim-sac-inc DIM-SAC with the paper's incremental policy: it sees ``(s, a_{t-1})`` and
            moves each actuator by at most 0.2 of its range per step
sac-utd-inc sac-utd with the incremental policy (tells the policy form's effect from
            the model's)
dim-sac-nll DIM-SAC whose incremental model is fitted by the Gaussian negative
            log-likelihood (``ModelConfig.loss="nll"``) instead of the squared error
dim-sac-ens DIM-SAC with an ensemble of five incremental models fitted by their
            likelihood (``ModelConfig(loss="nll", members=5)``), imagining with their mean
dim-sac-    DIM-SAC imagining with the nominal simulator (``DynaConfig.oracle``): its
oracle      scheme with perfect predictions, what no model can improve on
dim-sac-    DIM-SAC (MBPO) whose imagined rewards come from a reward model fitted on the
learned     real transitions (``TrainConfig(reward="learned")``) instead of the task's
(mbpo-      known function: on a task with a known reward it shows what learning it
learned)    costs (dimctrl.models.outcomes)
=========== =======================================================================

Presets (:data:`PRESETS`): ``paper`` uses MBPO's published budgets and update ratios (a
cluster's worth of compute); ``quick`` fits a 2-core machine (smaller budgets, and 5 updates
per step on InvertedDoublePendulum and Hopper instead of MBPO's 20). A task neither preset
names (the user's own, another Gymnasium or dm_control task) gets :data:`GENERIC` under
``quick``; pass ``--threshold``, and ``--steps`` to fit its budget.

    dimctrl bench learning-curves --env InvertedPendulum-v5 --preset quick --json curves.json
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from dimctrl.config import (
    DynaConfig,
    MBPOConfig,
    ModelConfig,
    SACConfig,
    TrainConfig,
    check_types,
    from_dict,
    same_config,
    to_dict,
)
from dimctrl.sweep import Cell, CellResult, run_sweep

THRESHOLDS = {"InvertedPendulum-v5": 950.0, "InvertedDoublePendulum-v5": 9100.0, "Hopper-v5": 3800.0}
"""Returns counted as solved (those used by MBPO and the paper's comparisons)."""

ALGOS = ("sac", "sac-utd", "mbpo", "mnm", "dim-sac")
"""The paper's comparison (the default)."""
VARIANTS = ("dim-sac-inc", "sac-utd-inc", "dim-sac-nll", "dim-sac-ens", "dim-sac-oracle", "dim-sac-learned",
            "mbpo-learned")  # fmt: skip
"""``-inc``: with the paper's incremental policy (dimctrl.envs.incremental) instead of an
absolute one; ``-nll``: DIM-SAC's model fitted by its Gaussian likelihood; ``-ens``: an
ensemble of five such models; ``-oracle``: DIM-SAC imagining with the simulator itself;
``-learned``: the reward of imagined transitions learned instead of the task's function."""
MODEL_VARIANTS = {"-nll": ModelConfig(loss="nll"), "-ens": ModelConfig(loss="nll", members=5)}
"""DIM-SAC's model in the variants that change it."""


@dataclass(frozen=True)
class EnvPreset:
    """One environment's settings in a preset."""

    steps: int
    """Env-step budget of sac-utd and the model-based methods."""
    sac_steps: int
    """Env-step budget of sac (one update per step learns more slowly)."""
    utd: int
    """Updates per env step of sac-utd and the model-based methods."""
    learning_starts: int
    """Random steps before learning (MBPO's: 500 for the pendulums, 5000 for Hopper)."""
    eval_every: int
    """Evaluation period in env steps."""
    epoch_length: int
    """MBPO's epoch: env steps between model refits (250 for the pendulums, 1000 for Hopper)."""
    rollout_schedule: tuple[int, int, int, int]
    """MBPO's rollout length schedule (first epoch, last epoch, length before, after)."""
    target_entropy: float | None
    """MBPO's per-task SAC entropy target (mbpo and mnm only; the others, and None, use
    -action_dim)."""

    def __post_init__(self) -> None:
        check_types(self)


def _pendulum(steps: int, sac_steps: int, utd: int, target_entropy: float) -> EnvPreset:
    return EnvPreset(steps, sac_steps, utd, learning_starts=500, eval_every=500, epoch_length=250,
                     rollout_schedule=(1, 1, 1, 1), target_entropy=target_entropy)  # fmt: skip


def _hopper(steps: int, sac_steps: int, utd: int) -> EnvPreset:
    return EnvPreset(steps, sac_steps, utd, learning_starts=5000, eval_every=1000, epoch_length=1000,
                     rollout_schedule=(20, 100, 1, 15), target_entropy=-1.0)  # fmt: skip


PRESETS: dict[str, dict[str, EnvPreset]] = {
    "quick": {
        "InvertedPendulum-v5": _pendulum(6_000, 20_000, utd=10, target_entropy=-0.05),
        "InvertedDoublePendulum-v5": _pendulum(8_000, 30_000, utd=5, target_entropy=-0.5),
        "Hopper-v5": _hopper(15_000, 60_000, utd=5),
    },
    "paper": {
        "InvertedPendulum-v5": _pendulum(15_000, 15_000, utd=10, target_entropy=-0.05),
        "InvertedDoublePendulum-v5": _pendulum(20_000, 20_000, utd=20, target_entropy=-0.5),
        "Hopper-v5": _hopper(125_000, 125_000, utd=20),
    },
}
"""Per preset and environment. ``paper``: MBPO's budgets and update ratios (its Figure 2 runs
Hopper for 125k steps). ``quick``: what 3 seeds of five algorithms fit on 2 cores in hours."""

GENERIC = EnvPreset(steps=10_000, sac_steps=20_000, utd=5, learning_starts=1_000, eval_every=1_000, epoch_length=250,
                    rollout_schedule=(1, 1, 1, 1), target_entropy=None)  # fmt: skip
"""The quick settings of a task no preset names: MBPO's epoch of 250 steps and one-step rollouts,
5 updates per step, the entropy target ``-action_dim``."""


@dataclass(frozen=True)
class CurvesConfig:
    """Settings of one learning-curves benchmark (one environment)."""

    env_id: str = "InvertedPendulum-v5"
    """Environment."""
    preset: str = "quick"
    """The preset the settings came from (recorded in the result)."""
    algos: tuple[str, ...] = ALGOS
    """Algorithms to compare."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds, one run each."""
    settings: EnvPreset = field(default_factory=lambda: PRESETS["quick"]["InvertedPendulum-v5"])
    """Budgets, update ratio and MBPO's per-task settings."""
    steps: dict[str, int] = field(default_factory=dict)
    """Env-step budget per algorithm, overriding the preset's."""
    eval_episodes: int = 5
    """Episodes per evaluation."""
    threshold: float | None = None
    """Return counted as solved; None: the env's usual threshold."""

    def __post_init__(self) -> None:
        check_types(self)
        if not self.seeds or min(self.seeds) < 0 or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"config field 'seeds' must be distinct seeds >= 0, at least one, got {self.seeds}")


def curves_config(
    env_id: str,
    preset: str = "quick",
    algos: tuple[str, ...] = ALGOS,
    seeds: tuple[int, ...] = (0, 1, 2),
    **changes: Any,
) -> CurvesConfig:
    """The config of ``env_id`` under ``preset``; ``changes`` replace fields of its :class:`EnvPreset`.

    Raises
    ------
    ValueError
        On an unknown preset, environment without preset or algorithm.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    if env_id not in PRESETS[preset] and preset != "quick":
        raise ValueError(
            f"preset {preset!r} has no settings for {env_id}; it has {', '.join(PRESETS[preset])} "
            "(the quick preset takes any task)"
        )
    known = (*ALGOS, *VARIANTS)
    unknown = [a for a in algos if a not in known]
    if unknown or not algos:
        raise ValueError(f"unknown algorithm(s) {', '.join(unknown) or '(none given)'}; choose from {', '.join(known)}")
    base = PRESETS[preset].get(env_id, GENERIC)
    settings = replace(base, **{k: v for k, v in changes.items() if v is not None})
    return CurvesConfig(env_id=env_id, preset=preset, algos=algos, seeds=seeds, settings=settings)


def budget(cfg: CurvesConfig, algo: str) -> int:
    """Env steps of ``algo``'s runs."""
    default = cfg.settings.sac_steps if algo == "sac" else cfg.settings.steps
    return cfg.steps.get(algo, default)


def run_config(cfg: CurvesConfig, algo: str, seed: int) -> TrainConfig:
    """The TrainConfig of one run."""
    if algo not in (*ALGOS, *VARIANTS):
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join((*ALGOS, *VARIANTS))}")
    s = cfg.settings
    incremental, oracle, learned = algo.endswith("-inc"), algo.endswith("-oracle"), algo.endswith("-learned")
    model = next((m for suffix, m in MODEL_VARIANTS.items() if algo.endswith(suffix)), ModelConfig())
    algo = base_algo(algo)
    mbpo = MBPOConfig(epoch_length=s.epoch_length, rollout_schedule=s.rollout_schedule)
    sac = SACConfig(target_entropy=s.target_entropy) if algo in ("mbpo", "mnm") else SACConfig()
    return TrainConfig(
        env_id=cfg.env_id,
        algo="sac" if algo.startswith("sac") else algo,
        steps=budget(cfg, algo),
        seed=seed,
        learning_starts=s.learning_starts,
        updates_per_step=1 if algo == "sac" else s.utd,
        eval_every=s.eval_every,
        eval_episodes=cfg.eval_episodes,
        checkpoint_every=0,
        policy="incremental" if incremental else "absolute",
        sac=sac,
        dyna=DynaConfig(epoch_length=s.epoch_length, model=model, oracle=oracle),
        mbpo=mbpo,
        reward="learned" if learned else "auto",
    )


def base_algo(algo: str) -> str:
    """The algorithm a variant modifies (``dim-sac-inc`` -> ``dim-sac``)."""
    for suffix in ("-inc", *MODEL_VARIANTS, "-oracle", "-learned"):
        algo = algo.removesuffix(suffix)
    return algo


def train_cell(config: dict[str, Any], run_dir: str) -> dict[str, Any]:
    """A sweep cell: one training run with one CPU thread (cells share the machine; on 2 cores
    a second thread made a sac-utd run 6% slower, not faster). A run
    folder left by an interrupted benchmark is resumed (from step 0: benchmark runs keep
    no periodic checkpoints)."""
    import torch

    torch.set_num_threads(1)
    from dimctrl.training.trainer import Trainer, _holds_run

    if _holds_run(Path(run_dir)):
        trainer = Trainer.resume(run_dir, show_progress=False)
    else:
        trainer = Trainer(from_dict(TrainConfig, config), run_dir, show_progress=False)
    summary = trainer.run()
    keys = ("learning_curve", "wall_s", "steps", "eval_return_mean", "seed", "updates")
    return {k: summary[k] for k in keys}


def same_run(recorded: dict[str, Any], kwargs: dict[str, Any]) -> bool:
    """Whether a recorded cell is this run: the same folder and the same TrainConfig once both
    are rebuilt with today's defaults (a setting added since counts as its default)."""
    same = same_config(TrainConfig, recorded.get("config"), kwargs.get("config"))
    return same and recorded.get("run_dir") == kwargs.get("run_dir")


def first_reaching(curve: list[list[float]], threshold: float) -> int | None:
    """Env steps of the first evaluation at or above ``threshold`` (None if never)."""
    return next((int(s) for s, r in curve if r >= threshold), None)


def cells(cfg: CurvesConfig, out_dir: Path) -> list[Cell]:
    """The sweep: one cell per (algorithm, seed), the longest first so workers finish together."""
    jobs = {(a, s): run_config(cfg, a, s) for a in cfg.algos for s in cfg.seeds}
    cost = {"mnm": 1.9, "mbpo": 1.6, "dim-sac": 1.1}  # per update, against SAC's (measured on InvertedPendulum)
    weight = lambda k: jobs[k].steps * jobs[k].updates_per_step * cost.get(base_algo(k[0]), 1.0)  # noqa: E731
    order = sorted(jobs, key=lambda k: -weight(k))
    return [
        Cell(
            f"{a}-seed{s}",
            "dimctrl.bench.learning_curves:train_cell",
            {"config": to_dict(jobs[(a, s)]), "run_dir": str(out_dir / "runs" / f"{a}-seed{s}")},
            same="dimctrl.bench.learning_curves:same_run",
        )
        for a, s in order
    ]


def run_benchmark(
    cfg: CurvesConfig,
    out_dir: Path,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    progress: Callable[[CellResult, int, int], None] | None = None,
) -> dict[str, Any]:
    """Train every (algorithm, seed) pair not yet finished in ``out_dir`` and summarise.

    Returns
    -------
    dict
        The JSON-ready result; runs that failed are listed under ``failed`` with their
        errors and left out of their algorithm's statistics.
    """
    threshold = cfg.threshold if cfg.threshold is not None else THRESHOLDS.get(cfg.env_id)
    if threshold is None:
        raise ValueError(f"no default threshold for {cfg.env_id}; pass one")
    sweep = cells(cfg, out_dir)
    done = run_sweep(sweep, out_dir / "cells", backend=backend, workers=workers, address=address, progress=progress)
    result: dict[str, Any] = {
        "benchmark": "learning-curves",
        "env": cfg.env_id,
        "preset": cfg.preset,
        "threshold": threshold,
        "config": to_dict(cfg),
        "algos": {},
        "failed": {k: r.error for k, r in done.items() if not r.ok},
    }
    for algo in cfg.algos:
        runs = {s: done[f"{algo}-seed{s}"].result for s in cfg.seeds if done[f"{algo}-seed{s}"].ok}
        if runs:
            result["algos"][algo] = summarise(runs, budget(cfg, algo), run_config(cfg, algo, 0), threshold)
    return result


def summarise(runs: dict[int, dict[str, Any]], steps: int, config: TrainConfig, threshold: float) -> dict[str, Any]:
    """One algorithm's row: per seed and aggregated."""
    per_seed = list(runs.values())
    reached = [first_reaching(r["learning_curve"], threshold) for r in per_seed]
    at_budget = [r["learning_curve"][-1][1] for r in per_seed]
    return {
        "updates_per_step": config.updates_per_step,
        "budget": steps,
        "seeds": list(runs),
        "steps_to_threshold": reached,
        # Seeds that never reached the threshold count as the budget (a lower bound).
        "median_steps_to_threshold": statistics.median([x if x is not None else steps for x in reached]),
        "seeds_reaching": sum(x is not None for x in reached),
        "return_at_budget": at_budget,
        "return_at_budget_mean": float(np.mean(at_budget)),
        "return_at_budget_std": float(np.std(at_budget)),
        "final_eval_return": [r["eval_return_mean"] for r in per_seed],
        "wall_s": [r["wall_s"] for r in per_seed],
        "ms_per_env_step": statistics.median(1e3 * r["wall_s"] / r["steps"] for r in per_seed),
        "updates_per_s": statistics.median(r["updates"] / r["wall_s"] for r in per_seed if r["wall_s"] > 0),
        "curves": {str(s): r["learning_curve"] for s, r in runs.items()},
    }


def markdown(result: dict[str, Any]) -> str:
    """The result as a markdown table (one row per algorithm)."""
    lines = [
        f"**{result['env']}** ({result['preset']} preset): env steps until the deterministic evaluation "
        f"first reaches {result['threshold']:g}, per seed (- : not within the budget).",
        "",
        "| algorithm | updates / step | budget | steps to threshold | median | return at budget (mean ± std) "
        "| wall time per run | updates / s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for algo, r in result["algos"].items():
        reached = ", ".join("-" if x is None else f"{x:,}" for x in r["steps_to_threshold"])
        median = r["median_steps_to_threshold"]
        median_text = f"{median:,.0f}" + ("" if r["seeds_reaching"] == len(r["seeds"]) else " (≥)")
        wall = statistics.median(r["wall_s"]) / 60
        lines.append(
            f"| {algo} | {r['updates_per_step']} | {r['budget']:,} | {reached} | {median_text} | "
            f"{r['return_at_budget_mean']:.0f} ± {r['return_at_budget_std']:.0f} | {wall:.1f} min | "
            f"{r['updates_per_s']:.0f} |"
        )
    for key, error in result.get("failed", {}).items():
        first = (error or "").splitlines()[0] if error else "unknown error"
        lines.append(f"\nfailed: {key}: {first}")
    return "\n".join(lines) + "\n"


def zoomed_budget(budgets: list[int]) -> int | None:
    """The budget a second plot panel shows: the longest but one, where the longest is more than
    twice it (None: one panel suffices)."""
    distinct = sorted(set(budgets))
    return distinct[-2] if len(distinct) > 1 and distinct[-1] > 2 * distinct[-2] else None


def plot(result: dict[str, Any], path: Path) -> Path:
    """Mean +/- std of the evaluation return against env steps, one band per algorithm.

    Where the longest budget is more than twice the next (SAC at one update per step, run
    longer than the rest), a second panel shows the steps up to the next budget, where the
    others' curves would otherwise be squeezed against the left edge (:func:`zoomed_budget`).
    """
    from dimctrl.plotting import pyplot, save_figure

    plt = pyplot()
    zoom = zoomed_budget([int(r["budget"]) for r in result["algos"].values()])
    panels = 1 if zoom is None else 2
    fig, axes = plt.subplots(1, panels, figsize=(6.5 * panels, 4), dpi=120, squeeze=False)
    seeds = max((len(r["curves"]) for r in result["algos"].values()), default=0)
    title = f"{result['env']} ({result.get('preset', 'custom')}): mean ± std over {seeds} seeds"
    for k, ax in enumerate(axes[0]):
        for algo, row in result["algos"].items():
            curves = list(row["curves"].values())
            steps = sorted({s for c in curves for s, _ in c})
            values = np.array([[dict(map(tuple, c)).get(s, np.nan) for s in steps] for c in curves], dtype=float)
            mean, std = np.nanmean(values, 0), np.nanstd(values, 0)
            ax.plot(steps, mean, label=f"{algo} ({row['updates_per_step']} upd/step)")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.axhline(result["threshold"], color="grey", linestyle="--", linewidth=0.8)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
        if k == 1:
            assert zoom is not None
            ax.set_xlim(0, zoom * 1.03)
            ax.set_title(f"the first {zoom:,} steps")
        else:
            ax.set_title(title)
            ax.legend(fontsize=8)
    return save_figure(fig, path)


def parse_steps(overrides: list[str], algos: tuple[str, ...]) -> dict[str, int]:
    """Step budgets per algorithm from ``--steps-for ALGO=N`` flags."""
    steps: dict[str, int] = {}
    for item in overrides:
        name, _, value = item.partition("=")
        if name not in algos or not value.isdigit() or int(value) <= 0:
            raise ValueError(f"--steps-for expects ALGO=N with ALGO in {', '.join(algos)}, got {item!r}")
        steps[name] = int(value)
    return steps
