"""The `dimctrl` command line: the edge where configuration dataclasses are built.

    dimctrl pretrain --env InvertedPendulum-v5 --steps 20000 --seed 0 --out runs/ip
    dimctrl pretrain --resume runs/ip
    dimctrl scenarios list [--env Hopper-v5]
    dimctrl scenarios show hopper-weak-actuators
    dimctrl envs
    dimctrl bench sac-throughput --json sac_throughput.json

Every command that produces results takes ``--json PATH`` and writes a machine-readable
summary there. Library errors print one line (``error: ...``) and exit with status 2;
an interrupted training run exits with 130 after writing its checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from collections.abc import Sequence
from typing import Any

from dimctrl import atomic
from dimctrl.config import SACConfig, TrainConfig, field_docs
from dimctrl.errors import DimctrlError

# -- dataclass fields as flags ---------------------------------------------------------------

_TRAIN_FLAGS = {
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
}


def _parse_tuple(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.replace(" ", "").split(",") if x)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 256,256, got {text!r}") from exc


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
        return (_parse_tuple, {"metavar": "N,N"}) if items[-1] is Ellipsis else (_parse_pair, {"metavar": "LOW,HIGH"})
    return hints, {}


def _add_fields(parser: argparse.ArgumentParser, cls: type, names: dict[str, str]) -> None:
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    defaults = cls()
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


def _build(cls: type, args: argparse.Namespace, **nested: Any) -> Any:
    """A config dataclass from the flags the user actually gave (others keep defaults)."""
    given = {
        key.split(".", 1)[1]: value
        for key, value in vars(args).items()
        if key.startswith(f"{cls.__name__}.") and value is not None
    }
    return cls(**given, **nested)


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
        given = {k for k, v in vars(args).items() if v is not None and k.split(".")[0] in ("TrainConfig", "SACConfig")}
        if given - {"TrainConfig.steps"}:
            flags = ", ".join(sorted(k.split(".", 1)[1] for k in given))
            raise DimctrlError(
                f"--resume continues a run with its saved settings; only --steps may change (got {flags})"
            )
        trainer = Trainer.resume(args.resume, steps=getattr(args, "TrainConfig.steps"), show_progress=show)
    else:
        try:
            config = _build(TrainConfig, args, sac=_build(SACConfig, args))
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


def cmd_scenarios(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from dimctrl.scenarios import get_scenario, list_scenarios

    console = Console()
    if args.action == "list":
        scenarios = list_scenarios(env=args.env)
        _write_json(args.json, [s.to_dict() for s in scenarios])
        table = Table(title="Scenarios")
        for col in ("name", "env", "effects", "description"):
            table.add_column(col)
        for s in scenarios:
            table.add_row(s.name, s.env or "any", escape("; ".join(s.describe())), escape(s.description))
        console.print(table)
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


def cmd_envs(args: argparse.Namespace) -> int:
    from dimctrl.envs import list_envs

    envs = list_envs()
    _write_json(args.json, envs)
    print("\n".join(envs))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from dimctrl.bench.sac_throughput import ThroughputConfig, run_benchmark

    cfg = ThroughputConfig(rounds=args.rounds, updates_per_round=args.updates_per_round, include_sb3=not args.no_sb3)
    console = Console(stderr=True)
    with console.status("timing SAC updates") as status:
        result = run_benchmark(cfg, progress=lambda msg: status.update(f"timing SAC updates: {msg}"))
    _write_json(args.json, result)
    table = Table(title="SAC gradient updates (Hopper-v5 sizes, batch 256, 2x256 MLPs)")
    for col in ("implementation", "ms / update (median)", "updates / s"):
        table.add_column(col)
    for name in ("dimctrl", "sb3"):
        if name in result:
            r = result[name]
            table.add_row(name, f"{r['ms_per_update_median']:.2f}", f"{r['updates_per_s']:.0f}")
    Console().print(table)
    if "ratio_vs_sb3" in result:
        Console().print(f"ratio_vs_sb3 = {result['ratio_vs_sb3']:.2f}")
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
    p.add_argument("--out", help="run folder to create (default: runs/ENV)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--json", metavar="PATH", help="write the run summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_pretrain)

    p = sub.add_parser("scenarios", help="list or show perturbation scenarios")
    ssub = p.add_subparsers(dest="action", required=True)
    q = ssub.add_parser("list", help="every scenario on the search path")
    q.add_argument("--env", help="only scenarios written for this environment")
    q.add_argument("--json", metavar="PATH", help="write the list as JSON")
    q = ssub.add_parser("show", help="one scenario in detail")
    q.add_argument("name", help="scenario name or TOML path")
    q.add_argument("--json", metavar="PATH", help="write the scenario as JSON")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("envs", help="list the environment ids make_env accepts")
    p.add_argument("--json", metavar="PATH", help="write the list as JSON")
    p.set_defaults(func=cmd_envs)

    p = sub.add_parser("bench", help="benchmarks")
    bsub = p.add_subparsers(dest="benchmark", required=True)
    q = bsub.add_parser("sac-throughput", help="SAC gradient updates per second, ours vs Stable-Baselines3")
    q.add_argument("--rounds", type=int, default=15, help="alternating timing rounds (default: 15)")
    q.add_argument("--updates-per-round", type=int, default=40, help="updates timed per round (default: 40)")
    q.add_argument("--no-sb3", action="store_true", help="time dimctrl's SAC only")
    q.add_argument("--json", metavar="PATH", help="write the result as JSON")
    q.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `dimctrl` command."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except DimctrlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
