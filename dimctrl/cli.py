"""The `dimctrl` command line: the edge where configuration dataclasses are built.

    dimctrl pretrain --env InvertedPendulum-v5 --steps 20000 --seed 0 --out runs/ip
    dimctrl pretrain --resume runs/ip
    dimctrl scenarios list [--env Hopper-v5]
    dimctrl scenarios show hopper-weak-actuators
    dimctrl policies
    dimctrl envs
    dimctrl bench sac-throughput --json sac_throughput.json

Every command that produces results takes ``--json PATH`` and writes a machine-readable
summary there. Library errors print one line (``error: ...``) and exit with status 2;
an interrupted training run exits with 130 after writing its checkpoint.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import os
import statistics
import sys
import types
import typing
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from dimctrl import atomic
from dimctrl.config import DynaConfig, FitConfig, MBPOConfig, ModelConfig, SACConfig, TrainConfig, field_docs
from dimctrl.errors import DimctrlError

# -- dataclass fields as flags ---------------------------------------------------------------

_TRAIN_FLAGS = {
    "init_from": "init-from",
    "env_id": "env",
    "algo": "algo",
    "steps": "steps",
    "seed": "seed",
    "learning_starts": "learning-starts",
    "updates_per_step": "updates-per-step",
    "buffer_size": "buffer-size",
    "eval_every": "eval-every",
    "eval_episodes": "eval-episodes",
    "checkpoint_every": "checkpoint-every",
    "log_every": "log-every",
    "device": "device",
    "scenario": "scenario",
    "policy": "policy",
    "increment_limit": "increment-limit",
    "reward": "reward",
    "termination": "termination",
}


_MODEL_FLAGS = {
    "form": "model-form",
    "inputs": "model-inputs",
    "hidden": "model-hidden",
    "diagonal": "model-diagonal",
    "loss": "model-loss",
    "members": "model-members",
}
_FIT_FLAGS = {
    "lr": "model-lr",
    "batch_size": "model-batch-size",
    "patience": "model-patience",
    "max_epochs": "model-max-epochs",
}
_DYNA_FLAGS = {
    "epoch_length": "epoch-length",
    "rollouts_per_step": "rollouts-per-step",
    "model_retain_epochs": "model-retain-epochs",
    "real_ratio": "real-ratio",
    "prior": "prior",
    "oracle": "oracle",
}


def _parse_tuple(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.replace(" ", "").split(",") if x)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 256,256, got {text!r}") from exc


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from exc
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _parse_names(text: str) -> tuple[str, ...]:
    return tuple(x for x in text.replace(" ", "").split(",") if x)


def _parse_pair(text: str) -> tuple[float, float]:
    try:
        low, high = (float(x) for x in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected two comma-separated numbers such as -5,2, got {text!r}") from exc
    return low, high


def _flag_type(annotation: Any) -> tuple[Any, dict[str, Any]]:
    """argparse ``type`` (and extra kwargs) for a dataclass field annotation."""
    hints = annotation
    origin = typing.get_origin(hints)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(hints) if a is not type(None)]
        return _flag_type(members[0])
    if hints is bool:
        return None, {"action": argparse.BooleanOptionalAction}
    if origin is tuple:
        items = typing.get_args(hints)
        if items[-1] is not Ellipsis:
            return _parse_pair, {"metavar": "LOW,HIGH"}
        return (_parse_names, {"metavar": "A,B"}) if items[0] is str else (_parse_tuple, {"metavar": "N,N"})
    return hints, {}


_FINETUNE_FLAGS = {
    "episodes": "episodes", "max_steps": "max-steps", "seed": "seed", "model": "model", "twin": "twin",
    "horizon": "horizon", "solve_iterations": "solve-iterations",
}  # fmt: skip
"""The flags finetune and evaluate share, generated from :class:`~dimctrl.finetune.FinetuneConfig`
(its field docs as help, its defaults)."""


def _add_fields(parser: argparse.ArgumentParser, cls: type, names: dict[str, str], defaults: Any = None) -> None:
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    defaults = defaults if defaults is not None else cls()
    for f in dataclasses.fields(cls):
        if f.name not in names:
            continue
        kind, extra = _flag_type(hints[f.name])
        default = getattr(defaults, f.name)
        metavar = names[f.name].upper().replace("-", "_")
        kwargs: dict[str, Any] = {"dest": f"{cls.__name__}.{f.name}", "default": None, "metavar": metavar, **extra}
        if extra.get("action") is argparse.BooleanOptionalAction:
            del kwargs["metavar"]
        if kind is not None:
            kwargs["type"] = kind
        parser.add_argument(f"--{names[f.name]}", help=f"{docs.get(f.name, '')} (default: {default})", **kwargs)


def _build(base: Any, args: argparse.Namespace, **nested: Any) -> Any:
    """``base`` (a config instance) changed by the flags the user actually gave."""
    prefix = f"{type(base).__name__}."
    given = {k.removeprefix(prefix): v for k, v in vars(args).items() if k.startswith(prefix) and v is not None}
    return dataclasses.replace(base, **given, **nested)


def _train_config(args: argparse.Namespace) -> TrainConfig:
    dyna = DynaConfig()
    model, fit = _build(dyna.model, args), _build(dyna.fit, args)
    config = _build(TrainConfig(), args, sac=_build(SACConfig(), args), dyna=_build(dyna, args, model=model, fit=fit))
    if config.dyna.oracle and config.algo != "dim-sac":
        raise DimctrlError(f"--oracle replaces DIM-SAC's model by the simulator; not for --algo {config.algo}")
    if config.algo in ("mbpo", "mnm"):
        config = _mbpo_defaults(config, args)
    return config


def _mbpo_defaults(config: TrainConfig, args: argparse.Namespace) -> TrainConfig:
    """MBPO's published per-task settings (epoch, rollout schedule, updates per step, entropy
    target, exploration steps) where the user gave no flag; the model-based flags
    (``--epoch-length``, ``--real-ratio``, ...) set MBPO's fields of the same name."""
    from dimctrl.bench.learning_curves import PRESETS

    given = lambda name: getattr(args, name, None) is not None  # noqa: E731
    task = PRESETS["paper"].get(config.env_id)
    mbpo = config.mbpo
    if task is not None:
        mbpo = dataclasses.replace(mbpo, epoch_length=task.epoch_length, rollout_schedule=task.rollout_schedule)
    flags = {f.name for f in dataclasses.fields(MBPOConfig)}
    mbpo = dataclasses.replace(mbpo, **{k: getattr(args, f"DynaConfig.{k}") for k in flags if given(f"DynaConfig.{k}")})
    changes: dict[str, Any] = {"mbpo": mbpo}
    if task is not None:
        if not given("TrainConfig.updates_per_step"):
            changes["updates_per_step"] = task.utd
        if not given("TrainConfig.learning_starts"):
            changes["learning_starts"] = task.learning_starts
        if not given("SACConfig.target_entropy"):
            changes["sac"] = dataclasses.replace(config.sac, target_entropy=task.target_entropy)
    return dataclasses.replace(config, **changes)


# -- commands ----------------------------------------------------------------------------------


def _write_json(path: str | None, payload: Any) -> None:
    if path:
        atomic.write_json(path, payload)


def cmd_pretrain(args: argparse.Namespace) -> int:
    from dimctrl.training.trainer import Trainer, TrainingInterrupted

    if args.resume and args.out:
        raise DimctrlError("give either --out (a new run) or --resume (continue a run), not both")
    show = not args.no_progress
    if args.resume:
        names = ("TrainConfig", "SACConfig", "DynaConfig", "ModelConfig", "FitConfig")
        given = {k for k, v in vars(args).items() if v is not None and k.split(".")[0] in names}
        if given - {"TrainConfig.steps"}:
            flags = ", ".join(sorted(k.split(".", 1)[1] for k in given))
            raise DimctrlError(
                f"--resume continues a run with its saved settings; only --steps may change (got {flags})"
            )
        trainer = Trainer.resume(args.resume, steps=getattr(args, "TrainConfig.steps"), show_progress=show)
    else:
        try:
            config = _train_config(args)
        except ValueError as exc:
            raise DimctrlError(str(exc)) from exc
        trainer = Trainer(config, args.out or f"runs/{config.env_id}", show_progress=show)
    try:
        summary = trainer.run()
    except TrainingInterrupted as exc:
        print(f"dimctrl: {exc}", file=sys.stderr)
        return 130
    _write_json(args.json, summary)
    _print_summary(summary)
    return 0


def _print_summary(summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{summary['algo']} on {summary['env']} (seed {summary['seed']})", show_header=False)
    table.add_row("env steps", f"{summary['steps']:,}")
    table.add_row("episodes", f"{summary['episodes']:,}")
    table.add_row("gradient updates", f"{summary['updates']:,}")
    table.add_row(
        "eval return",
        f"{summary['eval_return_mean']:.1f} ± {summary['eval_return_std']:.1f} ({summary['eval_episodes']} episodes)",
    )
    table.add_row("wall time", f"{summary['wall_s']:.1f} s")
    table.add_row("policy", summary["policy"])
    Console().print(table)


def _finetune_config(args: argparse.Namespace, controllers: str, **extra: Any) -> Any:
    """The FinetuneConfig behind the flags finetune and evaluate share (``--horizon``: both
    residuals' horizon, the one-step MPC's and the horizon residual's)."""
    from dimctrl import finetune
    from dimctrl.baselines.mpc import MPCConfig
    from dimctrl.baselines.one_step import OneStepConfig

    given = getattr(args, "FinetuneConfig.horizon", None)
    horizon = finetune.FinetuneConfig().horizon if given is None else given
    try:
        residual = OneStepConfig(mpc=MPCConfig(horizon=horizon))
    except ValueError as exc:
        raise DimctrlError(f"--horizon {horizon}: {exc}") from exc
    try:
        base = finetune.FinetuneConfig(
            residual=residual,
            policy=args.policy or str(finetune.DEFAULT_POLICY),
            controllers=tuple(c.strip() for c in controllers.split(",") if c.strip()),
            **extra,
        )
        return _build(base, args)  # the flags generated from FinetuneConfig (_FINETUNE_FLAGS)
    except ValueError as exc:
        raise DimctrlError(str(exc)) from exc


def cmd_finetune(args: argparse.Namespace) -> int:
    from rich.console import Console

    from dimctrl import finetune

    cfg = _finetune_config(args, args.controller, scenario=None if args.scenario == "nominal" else args.scenario)
    cfg = dataclasses.replace(cfg, fresh=args.fresh)
    if cfg.scenario is not None:
        from dimctrl.scenarios import get_scenario

        get_scenario(cfg.scenario)  # an unknown name fails here, listing the known ones
    with Console(stderr=True).status("finetune") as status:
        result = finetune.run(cfg, progress=lambda m: status.update(f"finetune: {m}"))
    _write_json(args.json, result)  # results first: nothing after this can lose them
    rows = []
    for name, r in result["controllers"].items():
        gain = "" if r["identified_gain"] is None else ", ".join(f"{g:.2f}" for g in r["identified_gain"])
        rows.append(
            [name, _mean_std(r["return_mean"], r["return_std"]), f"{r['tracking_rms']:.3f}",
             f"{100 * r['saturated_share']:.0f}%", f"{100 * r['at_limit_share']:.0f}%",
             f"{r['latency_us_median']:.0f}", gain]
        )  # fmt: skip
    title = f"{result['env_id']} on {result['scenario'] or 'nominal'} ({cfg.episodes} episodes, seeds {cfg.seed}..)"
    columns = ["setting", "return", "tracking error", "residual clipped", "at actuator limit", "µs / step",
               "gain"]  # fmt: skip
    _results_table(title, columns, rows, unwrapped=2)  # setting names and returns on one line
    plot_path = finetune.plot(result, Path(_plot_path(args)))
    print(f"plot: {plot_path}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from dimctrl import atomic, evaluate
    from dimctrl.finetune import ctrl_env_id
    from dimctrl.sweep import load_finished

    base = _finetune_config(args, args.controllers)
    baselines = []
    for item in args.baseline:
        column, sep, path = item.partition("=")
        if not sep or not column or not path:
            raise DimctrlError(f"--baseline takes NAME=POLICY_PATH, got {item!r}")
        baselines.append((column, path))
    try:
        warmups = tuple(int(w) for w in args.warmup_steps.split(",") if w.strip()) if args.warmup_steps else ()
    except ValueError as exc:
        raise DimctrlError(f"--warmup-steps takes comma-separated step counts, got {args.warmup_steps!r}") from exc
    if any(w < 0 for w in warmups):
        raise DimctrlError(f"--warmup-steps must be >= 0, got {args.warmup_steps!r}")
    cfg = evaluate.EvaluateConfig(
        base=base, scenarios=args.scenarios, baselines=tuple(baselines), warmups=warmups, fresh=args.fresh
    )
    sweep = evaluate.cells(cfg)
    if args.out:
        atomic.prepare_folder(args.out)
    folder = Path(args.out) / "cells" if args.out else None
    already = len(load_finished(folder, sweep, quiet=True)) if folder is not None and folder.exists() else 0
    workers = args.workers or 1  # None: not given
    with _sweep_progress(len(sweep), already, f"evaluate {ctrl_env_id(base)}: cells") as progress:
        result = evaluate.run(cfg, folder, args.backend, workers, args.address, progress=progress)
    _write_json(args.json, result)  # results first: nothing after this can lose them
    table = evaluate.markdown(result)
    if args.markdown:
        atomic.write_text(args.markdown, table)
    print(table)
    plot_path = evaluate.plot(result, Path(_plot_path(args)))
    print(f"plot: {plot_path}")
    return 0


def cmd_matrix(args: argparse.Namespace) -> int:
    from rich.console import Console

    from dimctrl import atomic, matrix
    from dimctrl.evaluate import matching_scenarios
    from dimctrl.policies import load_any

    policy, env_id = load_any(args.policy, args.env)
    settings = tuple(s.strip() for s in args.settings.split(",") if s.strip())
    scenarios = list(matching_scenarios(env_id, args.scenarios).values())
    with Console(stderr=True).status("matrix") as status:
        result = matrix.run(
            env_id, policy, scenarios, settings, args.episodes, args.seed, args.solve_iterations, args.horizon,
            args.max_steps, progress=lambda m: status.update(f"matrix: {m}"),
        )  # fmt: skip
    result["policy"] = args.policy
    _write_json(args.json, result)  # results first: nothing after this can lose them
    table = matrix.markdown(result, f"{env_id}, policy {args.policy}, horizon {args.horizon}")
    if args.markdown:
        atomic.write_text(args.markdown, table)
    print(table)
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from dimctrl.scenarios import get_scenario, is_shipped, scan_scenarios

    console = Console()
    if args.action == "list":
        registry = scan_scenarios()
        scenarios = [s for s in registry.scenarios.values() if args.env is None or s.env in (None, args.env)]
        _write_json(args.json, [s.to_dict() for s in scenarios])
        table = Table(title="Scenarios")
        for col in ("name", "env", "effects", "description", "from"):
            table.add_column(col, no_wrap=col == "name")
        for s in scenarios:
            origin = "shipped" if is_shipped(s) else str(s.source.parent if s.source else "")
            effects = "; ".join(s.describe())
            table.add_row(escape(s.name), s.env or "any", escape(effects), escape(s.description), escape(origin))
        console.print(table)
        err = Console(stderr=True)
        for hidden in registry.shadowed:
            err.print(escape(f"note: {hidden.source} is not used: {registry.scenarios[hidden.name].source} has the "
                             f"same name ({hidden.name}) and comes first on the search path"))  # fmt: skip
        for path, error in registry.broken.items():
            err.print(escape(f"warning: skipped {path}: {error}"))
        return 0
    scenario = get_scenario(args.name)
    _write_json(args.json, scenario.to_dict())
    console.print(f"[bold]{escape(scenario.name)}[/bold]  ({escape(scenario.env or 'any environment')})")
    if scenario.description:
        console.print(escape(scenario.description))
    for line in scenario.describe():
        console.print(f"  - {escape(line)}")
    if scenario.source:
        console.print(f"file: {escape(str(scenario.source))}")
    return 0


def cmd_policies(args: argparse.Namespace) -> int:
    from dimctrl.artifacts import read_metadata
    from dimctrl.resources import shipped_policies

    rows, listed = [], []
    for name, path in shipped_policies().items():
        meta = read_metadata(path)
        training = meta.get("training", {})
        ret = training.get("eval_return_mean")
        entry = {"name": name, "env_id": meta["env_id"], "algo": meta.get("algo"), "model": "model" in meta,
                 "eval_return_mean": ret, "steps": training.get("steps")}  # fmt: skip
        listed.append(entry)
        rows.append([name, entry["env_id"], str(entry["algo"]), "yes" if entry["model"] else "no",
                     "-" if ret is None else f"{ret:.1f}", f"{entry['steps'] or 0:,}"])  # fmt: skip
    _write_json(args.json, listed)
    columns = ["name", "env", "algo", "dynamics model", "eval return", "env steps"]
    _results_table("Shipped policies (use the name wherever a policy path is taken)", columns, rows, unwrapped=1)
    return 0


def cmd_envs(args: argparse.Namespace) -> int:
    from dimctrl.envs import list_envs

    envs = list_envs()
    _write_json(args.json, envs)
    print("\n".join(envs))
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    import numpy as np

    from dimctrl.artifacts import load_policy
    from dimctrl.envs import make_env
    from dimctrl.models.data import collect, smooth_random_actor

    if not (np.isfinite(args.noise) and args.noise >= 0):
        raise DimctrlError(f"--noise must be a finite share of the action range >= 0, got {args.noise}")
    env = make_env(args.env, scenario=args.scenario, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    act: Any
    if args.policy:
        act = load_policy(args.policy, env_id=args.env).act
        source = f"policy {args.policy} (noise {args.noise})"
    else:
        box: Any = env.action_space
        act = smooth_random_actor(box.low, box.high, rng)
        source = "smooth random actions"
    data = collect(env, args.steps, act, seed=args.seed, action_noise=args.noise if args.policy else 0.0, rng=rng)
    data.save(args.out, env=args.env, source=source, seed=args.seed, scenario=args.scenario)
    summary = {"env": args.env, "rows": len(data), "episodes": int(data.episode.max()) + 1, "source": source}
    _write_json(args.json, {**summary, "out": args.out})
    print(f"wrote {len(data)} transitions ({summary['episodes']} episodes, {source}) to {args.out}")
    return 0


def cmd_fit_model(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from dimctrl.artifacts import save_model
    from dimctrl.config import EnsembleConfig, to_dict
    from dimctrl.models.data import TransitionData
    from dimctrl.models.ensemble import ProbabilisticEnsemble
    from dimctrl.models.fit import fit_model
    from dimctrl.models.incremental import IncrementalModel
    from dimctrl.models.outcomes import fit_outcomes
    from dimctrl.models.prior import simulator_prior
    from dimctrl.models.scoring import score

    data, meta = TransitionData.load(args.data)
    env_id = args.env or meta.get("env")
    if not env_id:
        raise DimctrlError(f"{args.data} does not say which environment it is from; pass --env")
    _check_env_fits(env_id, data.obs_dim, data.action_dim, f"the data in {args.data}")
    try:
        data.check_fittable()
    except ValueError as exc:
        raise DimctrlError(f"{args.data}: {exc}") from exc
    out = _model_out(Path(args.out))
    try:
        fit = _build(FitConfig(), args)
        torch.manual_seed(args.seed)
        model: Any
        if args.ensemble:
            model = ProbabilisticEnsemble(data.obs_dim, data.action_dim, EnsembleConfig())
        else:
            prior = simulator_prior(env_id, seed=args.seed) if args.prior == "simulator" else None
            model = IncrementalModel(data.obs_dim, data.action_dim, _build(ModelConfig(), args), prior=prior)
    except ValueError as exc:
        raise DimctrlError(str(exc)) from exc
    train, test = data.split_episodes(0.2, np.random.default_rng(args.seed))
    report = fit_model(model, train, fit, seed=args.seed)
    scores = score(model.eval().predict, train, test, horizon=10)
    errors = {"training loss": report.train_loss, "held-out error": report.holdout_error, **scores}
    broken = [k for k, v in errors.items() if v is not None and not np.isfinite(v)]
    if broken:
        raise DimctrlError(
            f"the fit diverged ({', '.join(broken)} not finite); nothing was saved: try a smaller --lr or more data"
        )
    parts, outcome_scores = fit_outcomes(train, test, fit, args.seed)
    training = {"data": Path(args.data).name, "fit": report.to_dict(), "fit_config": to_dict(fit), "test": scores}
    save_model(out, model, env_id, {**training, "outcomes": outcome_scores}, outcomes=parts)
    summary = {"env": env_id, "model": type(model).__name__, "out": args.out, **report.to_dict(), **scores}
    _write_json(args.json, {**summary, "outcomes": outcome_scores})
    print(
        f"{summary['model']} fitted in {report.wall_s:.1f} s ({report.epochs} epochs): held-out episodes "
        f"one-step error {scores['one_step']:.4f}, 10-step {_num(scores['k_step'])}; saved to {args.out}"
    )
    reward_error = outcome_scores["reward"]["holdout_error"]
    print(f"reward model: held-out episodes error {reward_error:.4f} of the reward's variance")
    done = outcome_scores.get("termination")
    if done is None:
        print("termination: none in the data, no classifier fitted (imagined episodes would never end)")
    else:
        print(
            f"termination classifier: held-out episodes accuracy {done['accuracy']:.4f}, balanced "
            f"{done['balanced_accuracy']:.4f} ({done['terminations']} terminations in {done['rows']} rows)"
        )
    return 0


def _check_env_fits(env_id: str, obs_dim: int, action_dim: int, what: str) -> None:
    """Refuse an environment that does not exist or whose sizes are not ``what``'s."""
    from dimctrl.envs import make_env

    env = make_env(env_id)  # an unknown id fails here, naming the known ones
    try:
        sizes = (env.observation_space.shape, env.action_space.shape)
    finally:
        env.close()
    if sizes != ((obs_dim,), (action_dim,)):
        raise DimctrlError(
            f"{env_id} has observations {sizes[0]} and actions {sizes[1]}, {what} ({obs_dim},) and ({action_dim},); "
            "pass the --env the data was collected on"
        )


def _model_out(out: Path) -> Path:
    """``fit-model --out``, checked before the fit: a new folder, an empty one, or a model artifact
    to replace (never a policy or anything else), in a place that can be written."""
    from dimctrl.artifacts import read_metadata
    from dimctrl.errors import ArtifactError

    if out.is_dir() and any(out.iterdir()):
        try:
            kind = read_metadata(out).get("kind")
        except ArtifactError as exc:
            raise DimctrlError(f"--out {out} exists and is not a model artifact ({exc}); choose a new folder") from exc
        if kind != "model":
            raise DimctrlError(
                f"--out {out} holds a {kind or 'policy'} artifact; fit-model replaces only a model artifact, "
                "choose a new folder"
            )
    return atomic.prepare_folder(out)


def cmd_fit_twin(args: argparse.Namespace) -> int:
    from rich.console import Console

    from dimctrl.artifacts import save_state_twin
    from dimctrl.config import to_dict
    from dimctrl.frozen import FrozenPolicy
    from dimctrl.models.state_twin import StateTwinConfig, fit_state_twin

    policy, target, cfg = _part_setup(args, "fit-twin", StateTwinConfig(), _twin_flags(args))
    with Console(stderr=True).status("fit-twin: collecting the simulator's transitions") as status:
        twin, report = fit_state_twin(
            policy.env_id, FrozenPolicy(policy), cfg, seed=args.seed,
            progress=lambda epoch, loss: status.update(f"fit-twin: epoch {epoch}/{cfg.epochs}, loss {loss:.5f}"),
        )  # fmt: skip
    training = {**report, "config": to_dict(cfg), "seed": args.seed}
    _save_part(args, target, lambda where: save_state_twin(where, twin, training))
    _write_json(args.json, {"env": policy.env_id, "out": str(target), **training})
    err = report["rollout_error"]["10"]
    drift = "diverged" if err["median"] is None else f"{err['median']:.3f} typical steps (median)"
    print(
        f"state twin for {policy.env_id} fitted in {report['seconds']:.0f} s: held-out one-step error "
        f"{report['holdout_one_step_mse']:.5f}, Jacobian {report['holdout_jacobian_mse']:.5f}; closed loop after "
        f"10 steps {drift}, {100 * err['diverged']:.0f}% of the starts diverged; saved in {target}"
    )
    return 0


def _part_setup(args: argparse.Namespace, command: str, defaults: Any, flags: dict[str, Any]) -> tuple[Any, Path, Any]:
    """The policy, where its fitted part goes (in place, or a new ``--out`` folder) and the
    fit's configuration (``defaults`` with the flags given), checked before any work."""
    from dimctrl.artifacts import artifact_dir, load_policy
    from dimctrl.resources import is_shipped_policy

    policy = load_policy(args.policy)
    target = Path(args.out) if args.out else artifact_dir(args.policy)
    if args.out and target.exists():
        raise DimctrlError(f"--out {target} exists; choose a new folder")
    if not args.out and is_shipped_policy(target):
        raise DimctrlError(
            f"{args.policy} is a policy shipped with dimctrl, which no command changes; "
            f"pass --out NEW_FOLDER to write a copy with the fitted part"
        )
    atomic.prepare_folder(target)
    try:
        cfg = dataclasses.replace(defaults, **{k: v for k, v in flags.items() if v is not None})
    except ValueError as exc:
        raise DimctrlError(f"{command}: {exc}") from exc
    return policy, target, cfg


def _save_part(args: argparse.Namespace, target: Path, save: Callable[[Path], Any]) -> None:
    """Add a fitted part to the artifact in place, or with ``--out`` to a copy that is complete
    before it takes its name."""
    from dimctrl.artifacts import artifact_dir

    if not args.out:
        save(target)
        return
    import shutil
    import tempfile

    target.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))  # its own
    try:
        partial = work / "artifact"
        shutil.copytree(artifact_dir(args.policy), partial)
        save(partial)
        partial.rename(target)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def cmd_fit_value(args: argparse.Namespace) -> int:
    from rich.console import Console

    from dimctrl.artifacts import save_value
    from dimctrl.config import to_dict
    from dimctrl.frozen import FrozenPolicy
    from dimctrl.models.value import ValueConfig, fit_value

    flags = {"steps": args.steps, "iterations": args.iterations, "gamma": args.gamma}
    policy, target, cfg = _part_setup(args, "fit-value", ValueConfig(), flags)
    with Console(stderr=True).status("fit-value: collecting the policy's returns") as status:
        value, report = fit_value(
            policy.env_id, FrozenPolicy(policy), cfg, seed=args.seed,
            progress=lambda it, loss: status.update(f"fit-value: step {it}/{cfg.iterations}, loss {loss:.4f}"),
        )  # fmt: skip
    training = {**report, "config": to_dict(cfg), "seed": args.seed}
    _save_part(args, target, lambda where: save_value(where, value, training))
    _write_json(args.json, {"env": policy.env_id, "out": str(target), **training})
    print(
        f"value of the {policy.env_id} policy fitted in {report['seconds']:.0f} s on {report['states']} states "
        f"({report['episodes']} episodes): held-out R^2 {report['holdout_r2']:.3f}, returns "
        f"{report['return_min']:.0f}..{report['return_max']:.0f}; saved in {target}"
    )
    return 0


def _twin_flags(args: argparse.Namespace) -> dict[str, Any]:
    try:
        hidden = None if args.hidden is None else tuple(int(h) for h in args.hidden.split(","))
    except ValueError as exc:
        raise DimctrlError(f"fit-twin: --hidden takes comma-separated widths, got {args.hidden!r}") from exc
    return {"steps": args.steps, "epochs": args.epochs, "jacobian_weight": args.jacobian_weight, "hidden": hidden}


def _results_table(title: str, columns: list[str], rows: list[list[str]], unwrapped: int = 0) -> None:
    """Print a results table; its first ``unwrapped`` columns never wrap."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=escape(title))
    for i, col in enumerate(columns):
        table.add_column(escape(col), no_wrap=i < unwrapped)
    for row in rows:
        table.add_row(*(escape(cell) for cell in row))
    Console().print(table)


def _mean_std(mean: float, std: float) -> str:
    digits = 0 if max(abs(mean), abs(std)) >= 100 else 1
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _num(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x:.4f}" if abs(x) >= 1e-3 or x == 0 else f"{x:.1e}"


def _plot_path(args: argparse.Namespace) -> str:
    """``--plot``, else beside ``--json``, else the command's default (``plot_default``)."""
    if args.plot:
        return str(args.plot)
    if args.json:
        return str(Path(args.json).with_suffix(".png"))
    return str(args.plot_default.format(out=getattr(args, "out", "")))


def _output_files(args: argparse.Namespace) -> list[str]:
    """Every file the command will write, so each can be checked before any work starts."""
    paths = [getattr(args, "json", None), getattr(args, "markdown", None)]
    if getattr(args, "plot_default", None) is not None:
        paths.append(_plot_path(args))
    if args.command == "collect":
        paths.append(args.out)
    return [p for p in paths if p]


def _bench_model_accuracy(args: argparse.Namespace) -> int:
    from rich.console import Console

    from dimctrl.bench import model_accuracy as bench

    policies = dict(item.split("=", 1) for item in args.policy)
    cfg = bench.AccuracyConfig(
        envs=tuple(e for e in args.env.split(",") if e),
        random_steps=args.random_steps,
        policy_steps=args.policy_steps,
        seed=args.seed,
    )
    with Console(stderr=True).status("model accuracy") as status:
        result = bench.run_benchmark(cfg, policies, progress=lambda m: status.update(f"model accuracy: {m}"))
    _write_json(args.json, result)
    bench.plot(result, Path(_plot_path(args)))
    for env_id, env in result["envs"].items():
        rows = [
            [name, _num(r["one_step"]), _num(r["k_step"]), f"{r['fit_wall_s']:.1f}", f"{r['parameters']:,}"]
            for name, r in env["forms"].items()
        ]
        _results_table(
            f"{env_id}: held-out normalised error ({env['data']})",
            ["form", "1-step", f"{result['horizon']}-step", "fit s", "parameters"],
            rows,
        )
    return 0


@contextlib.contextmanager
def _sweep_progress(total: int, done: int, label: str) -> Iterator[Callable[[Any, int, int], None]]:
    """A rich progress bar over a sweep's cells; yields the sweep's ``progress`` callback.
    Finished cells found in the folder count as done from the start."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("{task.fields[last]}"))  # fmt: skip
    with Progress(*columns, console=console) as bar:
        task = bar.add_task(label, total=total, completed=done, last=f"{done} found finished" if done else "")

        def update(res: Any, count: int, total: int) -> None:
            note = f"{res.key} {'done' if res.ok else 'FAILED'} ({res.seconds / 60:.1f} min)"
            bar.update(task, completed=count, last=note)
            if not res.ok:
                console.print(f"[red]{res.key} failed[/red]: {(res.error or '').splitlines()[0]}")

        yield update


def _bench_learning_curves(args: argparse.Namespace) -> int:
    from dimctrl.bench import learning_curves as bench
    from dimctrl.sweep import load_finished

    algos = _parse_names(args.algos)
    try:
        cfg = bench.curves_config(
            args.env, args.preset, algos, tuple(range(args.seeds)), steps=args.steps, utd=args.utd,
            eval_every=args.eval_every, learning_starts=args.learning_starts,
        )  # fmt: skip
        cfg = dataclasses.replace(cfg, steps=bench.parse_steps(args.steps_for, algos), threshold=args.threshold)
        for algo in algos:
            bench.run_config(cfg, algo, 0)
    except ValueError as exc:
        raise DimctrlError(str(exc)) from exc
    out = Path(args.out)
    sweep = bench.cells(cfg, out)
    already = len(load_finished(out / "cells", sweep, quiet=True))
    workers = args.workers or os.cpu_count() or 1
    label = f"{cfg.env_id} ({cfg.preset}): runs"
    with _sweep_progress(len(sweep), already, label) as progress:
        result = bench.run_benchmark(cfg, out, args.backend, workers, args.address, progress=progress)
    _write_json(args.json, result)
    bench.plot(result, Path(_plot_path(args)))
    table = bench.markdown(result)
    if args.markdown:
        atomic.write_text(args.markdown, table)
    rows = []
    for algo, r in result["algos"].items():
        reached = ", ".join("-" if x is None else f"{x:,}" for x in r["steps_to_threshold"])
        rows.append(
            [
                algo,
                str(r["updates_per_step"]),
                reached,
                f"{r['median_steps_to_threshold']:,.0f}",
                f"{r['return_at_budget_mean']:.0f} ± {r['return_at_budget_std']:.0f}",
                f"{statistics.median(r['wall_s']) / 60:.1f}",
                f"{r['updates_per_s']:.0f}",
            ]
        )
    _results_table(
        f"{result['env']}: env steps to return {result['threshold']:g}",
        ["algo", "updates/step", "steps per seed", "median", "return at budget", "min / run", "updates/s"],
        rows,
    )
    if result["failed"]:
        print(f"{len(result['failed'])} run(s) failed: {', '.join(result['failed'])}; run again to retry them",
              file=sys.stderr)  # fmt: skip
        return 1
    return 0


def _add_sweep_flags(
    parser: argparse.ArgumentParser, out: str | None, what: str, default_workers: str = "CPU cores"
) -> None:
    parser.add_argument("--backend", default="local", choices=["local", "ray"], help="where cells run")
    parser.add_argument("--address", default=None, help="ray: the cluster to join (default: start one here)")
    parser.add_argument(
        "--workers", type=_positive_int, default=None, help=f"local: parallel processes (default: {default_workers})"
    )
    parser.add_argument("--out", default=out, help=f"folder for {what}; run again with it to resume")


def _bench_controller_latency(args: argparse.Namespace) -> int:
    from rich.console import Console

    from dimctrl.bench import controller_latency as bench

    try:
        cfg = bench.LatencyConfig(
            envs=tuple(e for e in args.env.split(",") if e),
            steps=args.steps,
            cvxpy_samples=args.cvxpy_samples,
            data_steps=args.data_steps,
            only=args.only,
            seed=args.seed,
            turn=args.turn,
        )
    except ValueError as exc:
        raise DimctrlError(str(exc)) from exc
    bench.plan(cfg)  # an unknown environment, or nothing to time, is refused before any work
    with Console(stderr=True).status("controller latency") as status:
        result = bench.run_benchmark(cfg, progress=lambda m: status.update(f"controller latency: {m}"))
    _write_json(args.json, result)
    bench.plot(result, Path(_plot_path(args)))
    rows = []
    for r in result["results"]:
        c, solve, ratio = r["compute_us"], r["solve_us"]["median"], r.get("ratio_vs_cvxpy")
        split = r.get("split_us")
        parts = (
            "" if split is None else " / ".join(f"{split[k]:.0f}" for k in ("identification", "rollouts", "jacobians"))
        )
        later = (r.get("deferred_us") or {}).get("median")
        rows.append(
            [r["env"], r["setting"], f"{c['median']:.0f}", f"{c['p99']:.0f}", "-" if solve is None else f"{solve:.0f}",
             "" if ratio is None else f"{ratio:.1f}", str(r["fallbacks"]), parts,
             f"{later:.0f}" if r.get("deferred_learning") and later is not None else "-"]
        )  # fmt: skip
    columns = ["env", "setting", "compute median us", "p99 us", "solve median us", "ratio_vs_cvxpy", "fallbacks",
               "identify / rollouts / jacobians us", "learning after the action us"]  # fmt: skip
    _results_table("OneStepController.compute() per call", columns, rows)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.benchmark == "controller-latency":
        return _bench_controller_latency(args)
    if args.benchmark == "model-accuracy":
        return _bench_model_accuracy(args)
    if args.benchmark == "learning-curves":
        return _bench_learning_curves(args)
    from rich.console import Console
    from rich.table import Table

    from dimctrl.bench.sac_throughput import ThroughputConfig, run_benchmark

    try:
        batched = tuple(int(e) for e in args.seeds.split(",") if e.strip() and int(e) > 1)
    except ValueError as exc:
        raise DimctrlError(f"--seeds takes comma-separated seed counts such as 1,3, got {args.seeds!r}") from exc
    cfg = ThroughputConfig(
        rounds=args.rounds, updates_per_round=args.updates_per_round, include_sb3=not args.no_sb3,
        include_sbx=args.sbx, batched_seeds=batched,
    )  # fmt: skip
    console = Console(stderr=True)
    with console.status("timing SAC updates") as status:
        result = run_benchmark(cfg, progress=lambda msg: status.update(f"timing SAC updates: {msg}"))
    _write_json(args.json, result)
    table = Table(title="SAC gradient updates (Hopper-v5 sizes, batch 256, 2x256 MLPs)")
    for col in ("implementation", "ms / update (median)", "updates / s", "updates / s per seed"):
        table.add_column(col)
    table.add_column("x the matmul floor")
    names = ["dimctrl", "dimctrl-autograd", *(f"dimctrl-x{e}" for e in cfg.batched_seeds), "sb3", "sbx"]
    for name in [*names, "matmul-floor"]:
        if name in result:
            r = result[name]
            per_seed = r.get("updates_per_s_per_seed", r["updates_per_s"])
            ms, floor = f"{r['ms_per_update_median']:.2f}", f"{result['times_the_floor'][name]:.2f}"
            table.add_row(name, ms, f"{r['updates_per_s']:.0f}", f"{per_seed:.0f}", floor)
    Console().print(table)
    for peer in ("sb3", "sbx"):
        if f"ratio_vs_{peer}" in result:
            Console().print(f"ratio_vs_{peer} = {result[f'ratio_vs_{peer}']:.2f}")
    return 0


# -- parser ------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from dimctrl import __version__

    parser = argparse.ArgumentParser(prog="dimctrl", description="Sim-to-real fine-tuning of robot controllers.")
    parser.add_argument("--version", action="version", version=f"dimctrl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("pretrain", help="train a policy in nominal (or perturbed) simulation")
    _add_fields(p, TrainConfig, _TRAIN_FLAGS)
    _add_fields(p, SACConfig, {f.name: f.name.replace("_", "-") for f in dataclasses.fields(SACConfig)})
    _add_fields(p, DynaConfig, _DYNA_FLAGS)
    _add_fields(p, ModelConfig, _MODEL_FLAGS)
    _add_fields(p, FitConfig, _FIT_FLAGS, defaults=DynaConfig().fit)
    p.add_argument("--out", help="run folder to create (default: runs/ENV)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--json", metavar="PATH", help="write the run summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_pretrain)

    from dimctrl.finetune import CONTROLLERS, DEFAULT_SCENARIO, HORIZON, FinetuneConfig

    p = sub.add_parser(
        "finetune",
        help="run a pretrained policy on a perturbed robot with and without the residual controller",
        description="Without arguments: the shipped InvertedDoublePendulum policy and model on the weakened "
        "cart motor: pretrained alone vs. gain identification vs. LQR vs. MPC residual.",
    )
    p.add_argument("--policy", default=None, help="policy artifact or run folder (default: the shipped IDP one)")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario name or TOML path; 'nominal' for none")
    p.add_argument(
        "--controller",
        default=",".join(CONTROLLERS),
        help=f"comma-separated: {', '.join(CONTROLLERS)} (also {', '.join(h for h in HORIZON if h not in CONTROLLERS)})",  # noqa: E501
    )
    _add_fields(p, FinetuneConfig, _FINETUNE_FLAGS)
    p.add_argument("--fresh", action="store_true", help="a new horizon controller every episode (a robot's first run)")
    p.add_argument("--plot", metavar="PNG", help="write the plot here (default: beside --json, or finetune.png)")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON")
    p.set_defaults(func=cmd_finetune, plot_default="finetune.png")

    p = sub.add_parser("evaluate", help="the scenario x controller matrix with recovery ratios")
    p.add_argument("--policy", default=None, help="policy artifact or run folder (default: the shipped IDP one)")
    p.add_argument(
        "--scenarios", default="*", help="comma-separated globs over the env's scenario names, or scenario file paths"
    )
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated settings (see finetune)")
    _add_fields(p, FinetuneConfig, _FINETUNE_FLAGS)
    p.add_argument("--plot", metavar="PNG", help="write the heatmap here (default: beside --json, or evaluate.png)")
    p.add_argument("--markdown", metavar="PATH", help="write the markdown table here")
    p.add_argument(
        "--baseline",
        action="append",
        default=[],
        metavar="NAME=POLICY",
        help="another policy run alone on every scenario (repeatable), e.g. dr-sac=runs/idp-dr",
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="also the horizon settings with a new controller every episode (a robot's first run), as columns "
        "NAME@fresh beside those kept over the episodes",
    )
    p.add_argument(
        "--warmup-steps",
        default="",
        metavar="N,N",
        help="real-step budgets: the horizon settings again after N warm-up steps on the robot, "
        "every measured episode starting from what those steps identified (columns NAME@N)",
    )
    p.add_argument("--json", metavar="PATH", help="write the result as JSON")
    _add_sweep_flags(p, None, "each finished cell's record (default: none kept)", default_workers="1")
    p.set_defaults(func=cmd_evaluate, plot_default="evaluate.png")

    p = sub.add_parser(
        "matrix",
        help="your policy on your robot's scenarios: pretrained, gain, LQR, MPC and the oracle",
        description="The scenario x setting matrix for any policy on any MuJoCo robot: a dimctrl artifact, a "
        "Stable-Baselines3 .zip or module:function (obs -> action). Every residual is the default "
        "ResidualController (the simulator as twin, physical identification); the oracle predicts with each "
        "episode's true robot. 10 episodes per cell from the same seeded starts.",
    )
    p.add_argument("--policy", required=True, help="dimctrl artifact, Stable-Baselines3 .zip, or module:function")
    p.add_argument("--env", default=None, help="the robot's environment id (required unless the policy names it)")
    p.add_argument("--scenarios", default="*", help="comma-separated globs over the env's scenario names, or files")
    p.add_argument("--settings", default="pretrained,gain,lqr,mpc,oracle", help="comma-separated subset")
    p.add_argument("--episodes", type=int, default=10, help="episodes per cell (default: 10)")
    p.add_argument("--seed", type=int, default=0, help="episode i starts from seed + i (default: 0)")
    p.add_argument("--horizon", type=int, default=10, help="the residual's horizon in steps (default: 10)")
    p.add_argument(
        "--solve-iterations",
        type=int,
        default=1000,
        help="OSQP iterations per solve where OSQP solves (the active set stops at 300), no time limit (default: 1000)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: the env's)")
    p.add_argument("--markdown", metavar="PATH", help="write the markdown table here")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON")
    p.set_defaults(func=cmd_matrix)

    p = sub.add_parser("scenarios", help="list or show perturbation scenarios")
    ssub = p.add_subparsers(dest="action", required=True)
    q = ssub.add_parser("list", help="every scenario on the search path")
    q.add_argument("--env", help="only scenarios written for this environment")
    q.add_argument("--json", metavar="PATH", help="write the list as JSON")
    q = ssub.add_parser("show", help="one scenario in detail")
    q.add_argument("name", help="scenario name or TOML path")
    q.add_argument("--json", metavar="PATH", help="write the scenario as JSON")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("policies", help="list the policies shipped with dimctrl (usable by name)")
    p.add_argument("--json", metavar="PATH", help="write the list as JSON")
    p.set_defaults(func=cmd_policies)

    p = sub.add_parser("envs", help="list the environment ids make_env accepts")
    p.add_argument("--json", metavar="PATH", help="write the list as JSON")
    p.set_defaults(func=cmd_envs)

    p = sub.add_parser("bench", help="benchmarks")
    bsub = p.add_subparsers(dest="benchmark", required=True)
    p.set_defaults(func=cmd_bench)
    q = bsub.add_parser("sac-throughput", help="SAC gradient updates per second, ours vs Stable-Baselines3 (and SBX)")
    q.add_argument("--rounds", type=int, default=15, help="alternating timing rounds (default: 15)")
    q.add_argument("--updates-per-round", type=int, default=40, help="updates timed per round (default: 40)")
    q.add_argument("--no-sb3", action="store_true", help="leave Stable-Baselines3 out")
    q.add_argument("--sbx", action="store_true", help="time Stable-Baselines-Jax's SAC too (the sbx extra)")
    q.add_argument("--seeds", default="1", metavar="N,N", help="also E seeds as one batched agent, e.g. 1,3")
    q.add_argument("--json", metavar="PATH", help="write the result as JSON")
    q = bsub.add_parser(
        "controller-latency", help="OneStepController / ResidualController compute() time, LQR and MPC, vs cvxpy"
    )
    q.add_argument("--env", default="InvertedPendulum-v5,Hopper-v5", help="comma-separated env ids")
    q.add_argument("--steps", type=_positive_int, default=2000, help="timed calls per setting (default: 2000)")
    q.add_argument("--cvxpy-samples", type=int, default=100, help="MPC problems re-solved by cvxpy per setting")
    q.add_argument("--data-steps", type=int, default=4000, help="transitions the benchmark's model is fitted on")
    q.add_argument("--only", default="", metavar="TEXT", help="time only settings whose name contains TEXT")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument(
        "--turn", type=_positive_int, default=100, help="a task's horizon settings take turns of this many calls"
    )
    q.add_argument("--plot", metavar="PNG", help="write a bar chart (default: beside --json)")
    q.add_argument("--json", metavar="PATH", help="write the result as JSON")
    q.set_defaults(plot_default="controller_latency.png")
    q = bsub.add_parser("model-accuracy", help="one- and k-step prediction error of each model form")
    q.add_argument("--env", default="InvertedPendulum-v5,Hopper-v5", help="comma-separated env ids")
    q.add_argument("--random-steps", type=int, default=10_000, help="smooth random transitions per env")
    q.add_argument("--policy-steps", type=int, default=10_000, help="trained-policy transitions per env")
    q.add_argument("--policy", action="append", default=[], metavar="ENV=DIR", help="policy to collect data with")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--plot", metavar="PNG", help="write a bar chart (default: beside --json)")
    q.add_argument("--json", metavar="PATH", help="write the result as JSON")
    q.set_defaults(plot_default="model_accuracy.png")
    q = bsub.add_parser("learning-curves", help="the paper's comparison: learning curves side by side (a sweep)")
    q.add_argument("--env", default="InvertedPendulum-v5")
    q.add_argument("--preset", default="quick", choices=["quick", "paper"], help="budgets and update ratios")
    q.add_argument(
        "--algos",
        default="sac,sac-utd,mbpo,mnm,dim-sac",
        help="comma-separated, from the default and dim-sac-inc, sac-utd-inc (incremental policies), "
        "dim-sac-nll (the model fitted by its likelihood), dim-sac-ens (five such models), "
        "dim-sac-oracle (imagining with the simulator)",
    )
    q.add_argument("--seeds", type=_positive_int, default=3, help="seeds 0..K-1 (default: 3)")
    q.add_argument("--steps", type=int, default=None, help="env steps per model-based / sac-utd run (preset's)")
    q.add_argument("--steps-for", action="append", default=[], metavar="ALGO=N", help="per-algorithm step budget")
    q.add_argument("--utd", type=int, default=None, help="updates per env step of sac-utd and model-based (preset's)")
    q.add_argument("--threshold", type=float, default=None, help="return counted as solved (default: per env)")
    q.add_argument("--eval-every", type=int, default=None, help="evaluation period (preset's)")
    q.add_argument("--learning-starts", type=int, default=None, help="random steps before learning (preset's)")
    _add_sweep_flags(q, "runs/learning-curves", "the runs and each finished run's record")
    q.add_argument("--markdown", metavar="PATH", help="write the table as markdown")
    q.add_argument("--plot", metavar="PNG", help="write the curves (default: beside --json)")
    q.add_argument("--json", metavar="PATH", help="write the result as JSON")
    q.set_defaults(plot_default="{out}/learning_curves.png")

    p = sub.add_parser("collect", help="record transitions for model fitting")
    p.add_argument("--env", required=True)
    p.add_argument("--steps", type=_positive_int, default=20_000)
    p.add_argument("--policy", help="policy artifact to act with (default: smooth random actions)")
    p.add_argument("--noise", type=float, default=0.1, help="policy action noise, share of the action range")
    p.add_argument("--scenario", help="collect on a perturbed scenario")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help=".npz file to write")
    p.add_argument("--json", metavar="PATH", help="write a summary as JSON")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("fit-twin", help="fit a learned state twin (for the horizon residual) into a policy artifact")
    p.add_argument("--policy", required=True, help="policy artifact or shipped policy name")
    p.add_argument("--steps", type=int, help="simulator transitions collected (default: 60000)")
    p.add_argument("--epochs", type=int, help="training epochs (default: 40)")
    p.add_argument("--jacobian-weight", type=float, help="Sobolev weight on the simulator's Jacobians (default: 0)")
    p.add_argument("--hidden", help="hidden widths, comma-separated (default: 256,256,256)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--out",
        help="write a copy of the artifact with the twin here (default: add it in place; a shipped policy "
        "is never changed, it needs --out)",
    )
    p.add_argument("--json", metavar="PATH", help="write the fit's report as JSON")
    p.set_defaults(func=cmd_fit_twin)

    p = sub.add_parser(
        "fit-value", help="fit the policy's value on the nominal robot (the horizon residual's terminal objective)"
    )
    p.add_argument("--policy", required=True, help="policy artifact or shipped policy name")
    p.add_argument("--steps", type=int, help="simulator steps collected (default: 150000)")
    p.add_argument("--iterations", type=int, help="regression steps (default: 20000)")
    p.add_argument("--gamma", type=float, help="discount (default: 0.99)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--out",
        help="write a copy of the artifact with the value here (default: add it in place; a shipped policy "
        "is never changed, it needs --out)",
    )
    p.add_argument("--json", metavar="PATH", help="write the fit's report as JSON")
    p.set_defaults(func=cmd_fit_value)

    p = sub.add_parser("fit-model", help="fit a dynamics model offline to a data file")
    p.add_argument("--data", required=True, help=".npz file from dimctrl collect")
    p.add_argument("--env", help="environment (default: as recorded in the data file)")
    _add_fields(p, ModelConfig, {f.name: f.name for f in dataclasses.fields(ModelConfig)})
    _add_fields(p, FitConfig, {f.name: f.name.replace("_", "-") for f in dataclasses.fields(FitConfig)})
    p.add_argument("--prior", choices=("none", "simulator"), default="none", help="prior for L")
    p.add_argument("--ensemble", action="store_true", help="fit MBPO's probabilistic ensemble instead")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="model artifact folder: a new one, or a model artifact to replace")
    p.add_argument("--json", metavar="PATH", help="write a summary as JSON")
    p.set_defaults(func=cmd_fit_model)
    return parser


class _Stderr(logging.StreamHandler):
    """A log handler that writes to whatever ``sys.stderr`` is when it writes."""

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:
        pass


def _print_warnings() -> None:
    """The library's warnings as ``warning: ...`` lines on standard error (once per process)."""
    log = logging.getLogger("dimctrl")
    if not any(h.get_name() == "dimctrl-cli" for h in log.handlers):
        handler = _Stderr()
        handler.set_name("dimctrl-cli")
        handler.setFormatter(logging.Formatter("warning: %(message)s"))
        log.addHandler(handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `dimctrl` command."""
    args = build_parser().parse_args(argv)
    _print_warnings()
    try:
        for path in _output_files(args):  # refuse a bad path before the work, not after it
            atomic.prepare_output(path)
        return int(args.func(args))
    except DimctrlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
