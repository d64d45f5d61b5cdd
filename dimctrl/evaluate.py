r"""The scenario x controller matrix: ``dimctrl evaluate``.

For one policy, every matching scenario is run with every controller setting
(:mod:`dimctrl.finetune`), plus the pretrained policy on the nominal robot as the
reference. Each cell reports the mean return and the recovery ratio

.. math::

    \text{recovery} = \frac{R_\text{controller} - R_\text{pretrained}}{R_\text{nominal} - R_\text{pretrained}},

1 when the controller recovers the nominal return, 0 when it adds nothing, negative when it
makes things worse. Where a scenario costs the pretrained policy less than
``min_loss`` of its nominal return the ratio is not defined (reported as None): there is
nothing to recover.
"""

from __future__ import annotations

import contextlib
import fnmatch
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from dimctrl.config import check_types, same_config, to_dict
from dimctrl.errors import DimctrlError
from dimctrl.finetune import HORIZON, FinetuneConfig, check_parts, ctrl_env_id
from dimctrl.finetune import run as run_finetune
from dimctrl.resources import shown_path
from dimctrl.stats import format_ci
from dimctrl.sweep import Cell, CellResult, run_sweep


@dataclass(frozen=True)
class EvaluateConfig:
    """What ``dimctrl evaluate`` runs."""

    base: FinetuneConfig = field(default_factory=FinetuneConfig)
    """Policy, controllers, episodes, seeds (its scenario is replaced per row)."""
    scenarios: str = "*"
    """Comma-separated globs over the names of the scenarios written for the policy's
    environment, and paths of scenario files (``.toml``)."""
    warmups: tuple[int, ...] = ()
    """Real-step budgets: for each, the horizon settings run again after that many warm-up
    steps on the robot, as columns ``NAME@STEPS`` (see ``FinetuneConfig.warmup_steps``)."""
    fresh: bool = False
    """Also the horizon settings with a new controller every episode (a robot's first run), as
    columns ``NAME@fresh`` beside those kept over the episodes."""
    min_loss: float = 0.05
    """Smallest loss of return (share of nominal) for which a recovery ratio is reported."""
    baselines: tuple[tuple[str, str], ...] = ()
    """(column name, policy artifact) pairs run alone on every scenario, e.g. a policy trained
    with domain randomisation; ``{scenario}`` in the path picks one policy per scenario (e.g.
    the pretrained policy fine-tuned on each). Tracked against the same model as the main policy."""

    def __post_init__(self) -> None:
        check_types(self)


def matching_scenarios(env_id: str, pattern: str) -> dict[str, str]:
    """The scenarios for ``env_id`` that ``pattern`` selects: name -> name or file path.

    ``pattern`` is comma-separated; each entry is a glob over the names on the search path
    or, written as a path (``.toml`` suffix or a folder separator), a scenario file.

    Raises
    ------
    DimctrlError
        If nothing matches, or a file is written for another environment.
    """
    from dimctrl.scenarios import get_scenario, list_scenarios, looks_like_path

    names = sorted(s.name for s in list_scenarios(env=env_id))
    entries = [p.strip() for p in pattern.split(",") if p.strip()]
    chosen: dict[str, str] = {}
    for entry in entries:
        if looks_like_path(entry):
            scenario = get_scenario(entry)
            if scenario.env not in (None, env_id):
                raise DimctrlError(f"scenario file {entry} is written for {scenario.env}, not for {env_id}")
            chosen[scenario.name] = entry
        else:
            chosen.update({n: n for n in names if fnmatch.fnmatch(n, entry)})
    if not chosen:
        raise DimctrlError(f"no scenario for {env_id} matches {pattern!r}; there are: {', '.join(names)}")
    return dict(sorted(chosen.items()))


def recovery(ret: float, pretrained: float, nominal: float, min_loss: float) -> float | None:
    """The recovery ratio, or None where the scenario costs less than ``min_loss`` of nominal."""
    loss = nominal - pretrained
    if loss <= min_loss * max(abs(nominal), 1e-9):
        return None
    return (ret - pretrained) / loss


@dataclass(frozen=True)
class _Column:
    """One controller column of one row: what a cell runs."""

    row: str | None
    """The scenario's name; None for the nominal robot."""
    column: str
    config: FinetuneConfig


def _columns(cfg: EvaluateConfig, env_id: str, scenarios: dict[str, str]) -> list[_Column]:
    """Every (row, column) of the matrix and the finetune run behind it."""
    controllers = tuple(dict.fromkeys(("none", *cfg.base.controllers)))
    # Every controller on the nominal robot too: what it costs where there is nothing to fix.
    out = [_Column(None, c, replace(cfg.base, scenario=None, controllers=(c,))) for c in controllers]
    horizon = tuple(c for c in controllers if c in HORIZON)
    for name, spec in scenarios.items():
        out += [_Column(name, c, replace(cfg.base, scenario=spec, controllers=(c,))) for c in controllers]
        for steps in cfg.warmups if horizon else ():
            out += [
                _Column(name, f"{c}@{steps}", replace(cfg.base, scenario=spec, controllers=(c,), warmup_steps=steps))
                for c in horizon
            ]
        if cfg.fresh:
            out += [
                _Column(name, f"{c}@fresh", replace(cfg.base, scenario=spec, controllers=(c,), fresh=True))
                for c in horizon
            ]
        for column, path in cfg.baselines:
            model = cfg.base.model or cfg.base.policy  # the main policy's model tracks the baseline too
            policy = path.format(scenario=name)
            alone = replace(cfg.base, policy=policy, model=model, scenario=spec, controllers=("none",))
            out.append(_Column(name, column, alone))
    return out


def run_cell(config: dict[str, Any]) -> dict[str, Any]:
    """A sweep cell: one controller setting on one robot, all episodes (a horizon controller
    keeps its identification from one episode to the next, so episodes are not split)."""
    from dimctrl.config import from_dict

    cfg = from_dict(FinetuneConfig, config)
    cell = run_finetune(cfg)["controllers"][cfg.controllers[0]]
    cell.pop("error_trace", None)
    return dict(cell)


def _key(column: _Column) -> str:
    """``nominal/COLUMN`` or ``scenario=NAME/COLUMN``, other characters than ``A-Za-z0-9._=+-`` as ``_``."""
    safe = lambda text: re.sub(r"[^A-Za-z0-9._=+-]", "_", text)  # noqa: E731
    row = "nominal" if column.row is None else f"scenario={safe(column.row)}"
    return f"{row}/{safe(column.column)}"


def _cell(column: _Column) -> Cell:
    config = {"config": to_dict(column.config)}
    return Cell(_key(column), "dimctrl.evaluate:run_cell", config, same="dimctrl.evaluate:same_cell")


def same_cell(recorded: dict[str, Any], kwargs: dict[str, Any]) -> bool:
    """Whether a recorded cell is this one: the same FinetuneConfig once both are rebuilt with
    today's defaults (a setting added since counts as its default)."""
    return same_config(FinetuneConfig, recorded.get("config"), kwargs.get("config"))


def cells(cfg: EvaluateConfig) -> list[Cell]:
    """The matrix as independent sweep cells, one per (robot, controller setting)."""
    env_id = ctrl_env_id(cfg.base)
    return [_cell(c) for c in _columns(cfg, env_id, matching_scenarios(env_id, cfg.scenarios))]


def run(
    cfg: EvaluateConfig,
    folder: str | Path | None = None,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    progress: Callable[[CellResult, int, int], None] | None = None,
) -> dict[str, Any]:
    """The whole matrix; returns the JSON-ready result.

    The cells (one controller setting on one robot) run through :func:`dimctrl.sweep.run_sweep`:
    in this process by default, in ``workers`` processes or on Ray on request, each cell's
    record written to ``folder`` as it finishes (so a run again with the same folder computes
    only what is missing; None: a temporary folder, nothing kept).

    Raises
    ------
    DimctrlError
        On a bad scenario or baseline, or if a cell fails (after the others have finished).
    """
    env_id = ctrl_env_id(cfg.base)
    scenarios = matching_scenarios(env_id, cfg.scenarios)
    check_parts(cfg.base)
    names = [column for column, _ in cfg.baselines]
    repeated = sorted({c for c in names if names.count(c) > 1})
    if repeated:
        raise DimctrlError(f"baseline name(s) {', '.join(map(repr, repeated))} given more than once; name each once")
    for column, path in cfg.baselines:
        if column in cfg.base.controllers:
            raise DimctrlError(f"baseline name {column!r} is also a controller setting; choose another")
        for name in scenarios:  # a "{scenario}" in the path: one policy per scenario (by name)
            if ctrl_env_id(replace(cfg.base, policy=path.format(scenario=name))) != env_id:
                raise DimctrlError(f"baseline {column!r} ({path.format(scenario=name)}) is not a policy for {env_id}")
    columns = _columns(cfg, env_id, scenarios)
    sweep = [_cell(c) for c in columns]
    with contextlib.ExitStack() as stack:
        where = folder if folder is not None else stack.enter_context(tempfile.TemporaryDirectory())
        done = run_sweep(sweep, where, backend=backend, workers=workers, address=address, progress=progress)
    failed = {k: r.error for k, r in done.items() if not r.ok}
    if failed:
        first = next(iter(failed))
        detail = (failed[first] or "").splitlines()[0]
        kept = f"; the finished cells are kept in {folder}, run again to retry" if folder is not None else ""
        raise DimctrlError(f"{len(failed)} evaluation cell(s) failed, first {first}: {detail}{kept}")
    table: dict[str | None, dict[str, Any]] = {}
    for col, cell in zip(columns, sweep, strict=True):
        table.setdefault(col.row, {})[col.column] = dict(done[cell.key].result)
    on_nominal = table.pop(None)
    for cell in on_nominal.values():
        cell["recovery"] = None
        if "distance_return_mean" in cell:
            cell["recovery_distance"] = None
    nominal = on_nominal["none"]
    controllers = tuple(dict.fromkeys(("none", *cfg.base.controllers)))
    rows: dict[str, Any] = {}
    for name in scenarios:
        row = table[name]
        pretrained = row["none"]["return_mean"]
        for cell in row.values():
            cell["recovery"] = recovery(cell["return_mean"], pretrained, nominal["return_mean"], cfg.min_loss)
            if "distance_return_mean" in cell and "distance_return_mean" in nominal:
                cell["recovery_distance"] = recovery(
                    cell["distance_return_mean"], row["none"]["distance_return_mean"],
                    nominal["distance_return_mean"], cfg.min_loss,
                )  # fmt: skip
        rows[name] = row
    return {
        "env_id": env_id,
        "policy": shown_path(cfg.base.policy),
        "model": shown_path(cfg.base.model),
        "episodes": cfg.base.episodes,
        "seed": cfg.base.seed,
        "solve_iterations": cfg.base.solve_iterations,
        "controllers": [
            *controllers,
            *(f"{c}@{n}" for n in cfg.warmups for c in controllers if c in HORIZON),
            *(f"{c}@fresh" for c in controllers if c in HORIZON and cfg.fresh),
            *(column for column, _ in cfg.baselines),
        ],
        "warmups": list(cfg.warmups),
        "fresh": cfg.fresh,
        "baselines": {column: shown_path(path) for column, path in cfg.baselines},
        "nominal_return": nominal["return_mean"],
        "nominal_return_std": nominal["return_std"],
        "nominal_tracking_rms": nominal["tracking_rms"],
        "nominal": on_nominal,
        "scenarios": rows,
    }


def scenario_cost(result: dict[str, Any], name: str) -> tuple[float, float | None]:
    """What scenario ``name`` costs the pretrained policy alone.

    Returns the loss of return as a share of the nominal return (positive: worse), and the
    tracking error as a multiple of the nominal robot's (None where that is not recorded).
    """
    nominal = result["nominal_return"]
    alone = result["scenarios"][name]["none"]
    loss = (nominal - alone["return_mean"]) / max(abs(nominal), 1e-9)
    reference = result.get("nominal_tracking_rms")
    ratio = alone["tracking_rms"] / reference if reference else None
    return loss, ratio


def _table(caption: str, headers: list[str], rows: list[list[str]]) -> list[str]:
    """A markdown table under a caption line, as lines."""
    return [caption, "", "| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)] + [
        "| " + " | ".join(row) + " |" for row in rows
    ]


def _per_episode(cell: dict[str, Any], key: str) -> list[float] | None:
    """The per-episode values behind a cell's mean ``key``, where the cell records them."""
    if key == "return_mean":
        return cell.get("returns")
    if key == "distance_mean" and "distance_returns" in cell:
        return [-d / n for d, n in zip(cell["distance_returns"], cell["steps"], strict=True)]
    return None


def markdown(result: dict[str, Any]) -> str:
    """The matrix as markdown tables: mean return with its 95% confidence interval (recovery
    ratio) per cell, the distance to the target where the task reports it, then tracking error.

    Each row starts with what the scenario costs the pretrained policy alone (share of the
    nominal return lost; tracking error as a multiple of the nominal robot's). The first row
    is every controller on the nominal robot (baselines trained per scenario have none).
    """
    controllers = result["controllers"]
    on_nominal = result.get("nominal", {})
    scenarios = result["scenarios"]

    def shown(cell: dict[str, Any], key: str, fmt: str) -> str:
        values = _per_episode(cell, key)
        return format(cell[key], fmt) if values is None else format_ci(values, fmt)

    def nominal_row(first: list[str], key: str, fmt: str) -> list[list[str]]:
        if not on_nominal:
            return []
        return [
            [
                "nominal robot",
                *first,
                *(shown(on_nominal[c], key, fmt) if c in on_nominal else "-" for c in controllers),
            ]
        ]

    def with_ratio(cell: dict[str, Any], key: str, ratio: str, fmt: str, c: str) -> str:
        r = cell.get(ratio)
        return shown(cell, key, fmt) + ("" if c == "none" or r is None else f" ({r:+.2f})")

    lines = _table(
        f"{result['env_id']}, nominal return {result['nominal_return']:.1f} ± {result['nominal_return_std']:.1f} "
        f"(pretrained, {result['episodes']} episodes); cells: mean return ± 95% confidence half-width "
        "over the episodes (recovery ratio); "
        "loss: share of the nominal return the scenario costs the pretrained policy",
        ["scenario", "loss", *controllers],
        nominal_row(["-"], "return_mean", ".1f")
        + [
            [name, f"{scenario_cost(result, name)[0]:.0%}", *(with_ratio(cells[c], "return_mean", "recovery", ".1f", c)
                                                              for c in controllers)]
            for name, cells in scenarios.items()
        ],
    )  # fmt: skip
    if any("distance_mean" in cell for cells in scenarios.values() for cell in cells.values()):
        lines.append("")
        lines += _table(
            "Distance to the target (mean per step, m, ± 95% confidence half-width; recovery by distance), "
            "the task's purpose: the return also charges the squared command, which a weaker arm must "
            "spend more of:",
            ["scenario", *controllers],
            nominal_row([], "distance_mean", ".4f")
            + [
                [name, *(with_ratio(cells[c], "distance_mean", "recovery_distance", ".4f", c) for c in controllers)]
                for name, cells in scenarios.items()
            ],
        )
    reference = result.get("nominal_tracking_rms")
    reference_text = "" if reference is None else f" {reference:.3f} on the nominal robot;"
    ratios = {name: scenario_cost(result, name)[1] for name in scenarios}
    lines.append("")
    lines += _table(
        "Tracking error (RMS of the error against the twin's nominal response, normalised by the typical "
        f"one-step change;{reference_text} the measure to read where the return saturates; "
        "x nominal: the pretrained policy's as a multiple of the nominal robot's):",
        ["scenario", "x nominal", *controllers],
        nominal_row(["1.0"], "tracking_rms", ".3f")
        + [
            [name, "-" if ratios[name] is None else f"{ratios[name]:.1f}",
             *(f"{cells[c]['tracking_rms']:.3f}" for c in controllers)]
            for name, cells in scenarios.items()
        ],
    )  # fmt: skip
    return "\n".join(lines) + "\n"


def plot(result: dict[str, Any], path: Path) -> Path:
    """Heatmap of the return relative to nominal, per scenario and controller, annotated."""
    from dimctrl.plotting import pyplot, save_figure

    controllers, names = result["controllers"], list(result["scenarios"])
    nominal = result["nominal_return"]
    values = np.array([[result["scenarios"][s][c]["return_mean"] / nominal for c in controllers] for s in names])
    fig, ax = pyplot().subplots(figsize=(1.6 * len(controllers) + 3, 0.45 * len(names) + 1.8), dpi=120)
    image = ax.imshow(values, cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
    ax.set_xticks(range(len(controllers)), controllers)
    ax.set_yticks(range(len(names)), names)
    for i, s in enumerate(names):
        for j, c in enumerate(controllers):
            r = result["scenarios"][s][c]["recovery"]
            text = f"{values[i, j]:.2f}" + ("" if c == "none" or r is None else f"\n({r:+.2f})")
            ax.text(j, i, text, ha="center", va="center", fontsize=7)
    ax.set_title(f"{result['env_id']}: return / nominal (recovery ratio)")
    fig.colorbar(image, ax=ax, fraction=0.046)
    fig.tight_layout()
    return save_figure(fig, path)
