"""The evaluation matrix for any robot and any policy: scenarios x controller settings.

Each cell runs ``episodes`` episodes from the same seeded starts; the controller of a cell is
built once and kept over its episodes (its identification carries over, as on a real robot).
The settings:

============  ===========================================================================
pretrained    the policy alone
gain          the policy's action divided by the actuator gains identified online (the
              plain gain correction: ``ResidualConfig(mode="gain")``)
lqr, mpc      the default horizon residual (simulator twin, physical identification)
oracle        the MPC predicting with the true robot's model (the environment's own, given
              each episode): the ceiling of the control structure
============  ===========================================================================

The robot's facts that a datasheet gives (action delay, actuator range, slew) are told to
every residual controller, as ``dimctrl finetune`` does.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from dimctrl import rollout
from dimctrl.envs import make_env, mujoco_handles
from dimctrl.stats import format_ci, mean_ci

SETTINGS = ("pretrained", "gain", "lqr", "mpc", "oracle")


def build(setting: str, robot: Any, policy: Any, scenario: Any, solve_iterations: int | None, horizon: int = 10) -> Any:
    """The controller of one setting (None: the policy alone) for a scenario's robot."""
    from dimctrl.controllers.facts import RobotFacts
    from dimctrl.controllers.horizon import ResidualConfig, ResidualController

    if setting == "pretrained":
        return None
    if setting not in SETTINGS:
        from dimctrl.errors import UnknownNameError

        raise UnknownNameError(f"unknown setting {setting!r}; one of {', '.join(SETTINGS)}")
    mode = {"gain": "gain", "lqr": "lqr"}.get(setting, "mpc")
    cfg = ResidualConfig(mode=mode, horizon=horizon)  # type: ignore[arg-type]
    if solve_iterations is not None:  # the MPC's work bounded by iterations: the same on any machine
        cfg = replace(cfg, time_limit=3600.0, max_iter=solve_iterations)
    ctrl = ResidualController(robot, policy, cfg, true_model=robot.model if setting == "oracle" else None)
    if scenario is not None:  # what the robot's datasheet says (the sensors' noise needs a layout's filter)
        facts = RobotFacts.of_scenario(scenario, ctrl.policy_low, ctrl.policy_high, ceiling=setting == "oracle")
        ctrl.set_facts(replace(facts, sensor_noise=facts.sensor_noise if ctrl.nominal.has_layout else 0.0))
    return ctrl


def run_cell(
    env_id: str, robot: Any, policy: Any, scenario: str | None, setting: str, episodes: int, seed: int,
    solve_iterations: int | None = 1000, horizon: int = 10, max_steps: int | None = None,
) -> dict[str, Any]:  # fmt: skip
    """One cell: the episode returns (and mean step latency) of a setting on a scenario."""
    from dimctrl.policies import as_policy
    from dimctrl.scenarios import get_scenario

    ctrl = build(setting, robot, policy, scenario, solve_iterations, horizon)
    act = as_policy(policy, robot) if ctrl is None else ctrl
    changes_at = get_scenario(scenario).at_step if scenario is not None else 0
    returns, latency = [], []
    for k in range(episodes):
        env = make_env(env_id, scenario=scenario, seed=seed + k)
        model = mujoco_handles(env)[0]
        if setting == "oracle":
            ctrl.set_true_model(model)  # this episode's robot (a randomised scenario draws anew)

        def changed(step: int, *_: Any, live: Any = model) -> None:  # the oracle told when the robot changes
            if setting == "oracle" and changes_at and step == changes_at:
                ctrl.set_true_model(live)

        episode = rollout.run_episode(env, act, seed + k, max_steps, changed)  # a controller keeps its identification
        returns.append(episode.ret)
        latency.append(float(np.median(episode.latency_us)))
        env.close()
    return {"returns": returns, "latency_us": float(np.median(latency))}


def run(
    env_id: str, policy: Any, scenarios: Sequence[str], settings: Sequence[str] = SETTINGS, episodes: int = 10,
    seed: int = 0, solve_iterations: int | None = 1000, horizon: int = 10, max_steps: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """The matrix: the nominal robot with the policy alone, then every scenario x setting.

    Returns a JSON-ready dict: ``nominal`` (returns), ``cells[scenario][setting]`` (returns,
    median latency) and the settings used.
    """
    from dimctrl.errors import DimctrlError, UnknownNameError
    from dimctrl.robot import Robot

    unknown = [s for s in settings if s not in SETTINGS]
    if unknown or not settings:
        raise UnknownNameError(f"unknown settings {unknown or 'none given'}; choose from {', '.join(SETTINGS)}")
    if episodes < 1 or horizon < 1 or (solve_iterations is not None and solve_iterations < 1):
        raise DimctrlError(f"episodes, horizon and solve_iterations must be >= 1, got {episodes}, {horizon}, "
                           f"{solve_iterations}")  # fmt: skip
    say = progress or (lambda _m: None)
    robot = Robot.from_env_id(env_id)
    start = time.perf_counter()
    nominal = run_cell(env_id, robot, policy, None, "pretrained", episodes, seed, max_steps=max_steps)
    say(f"nominal robot: {format_ci(nominal['returns'], '.1f')}")
    cells: dict[str, dict[str, Any]] = {}
    for scenario in scenarios:
        cells[scenario] = {}
        for setting in settings:
            cells[scenario][setting] = cell = run_cell(
                env_id, robot, policy, scenario, setting, episodes, seed, solve_iterations, horizon, max_steps
            )
            say(f"{scenario} {setting}: {format_ci(cell['returns'], '.1f')} ({time.perf_counter() - start:.0f} s)")
    return {
        "env_id": env_id, "episodes": episodes, "seed": seed, "solve_iterations": solve_iterations, "horizon": horizon,
        "settings": list(settings), "nominal": nominal, "cells": cells,
    }  # fmt: skip


def recovery(ret: float, pretrained: float, nominal: float) -> float | None:
    """The share of the loss a setting recovers (None where the scenario costs nothing)."""
    loss = nominal - pretrained
    return None if abs(loss) < 1e-9 else (ret - pretrained) / loss


def markdown(result: dict[str, Any], title: str) -> str:
    """The matrix as a Markdown table: mean return ± 95% half-width (recovery ratio)."""
    settings = result["settings"]
    nominal = mean_ci(result["nominal"]["returns"])[0]
    first, last = result["seed"], result["seed"] + result["episodes"] - 1
    head = (
        f"{title}: nominal return {format_ci(result['nominal']['returns'], '.1f')} (the policy alone, "
        f"{result['episodes']} episodes, seeds {first}-{last}); cells: mean "
        "return ± 95% confidence half-width (recovery: the share of the scenario's loss won back; the oracle's is "
        "the ceiling)"
    )
    lines = [head, "", "| scenario | loss | " + " | ".join(settings) + " |", "|---" * (len(settings) + 2) + "|"]
    for scenario, row in result["cells"].items():
        pre = mean_ci(row["pretrained"]["returns"])[0] if "pretrained" in row else None
        loss = "-" if pre is None or abs(nominal) < 1e-9 else f"{(nominal - pre) / abs(nominal):.0%}"
        out = []
        for s in settings:
            text = format_ci(row[s]["returns"], ".1f")
            r = None if pre is None or s == "pretrained" else recovery(mean_ci(row[s]["returns"])[0], pre, nominal)
            out.append(text if r is None else f"{text} ({r:+.2f})")
        lines.append(f"| {scenario} | {loss} | " + " | ".join(out) + " |")
    latency = {s: np.median([row[s]["latency_us"] for row in result["cells"].values()]) for s in settings}
    lines += ["", "Median step latency (µs, median over the cells): " + ", ".join(
        f"{s} {latency[s]:.0f}" for s in settings)]  # fmt: skip
    return "\n".join(lines) + "\n"
