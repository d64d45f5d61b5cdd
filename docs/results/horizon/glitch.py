"""One glitched observation at step 50: the horizon residual with and without the innovation gate.

InvertedDoublePendulum, the shipped DIM-SAC policy, MPC (at most 1000 OSQP iterations per
solve), seeds 0-9, one controller per row (its identification kept over the episodes, as on a
robot that runs many). "Without" sets the gate
beyond any error (``PhysicsConfig(gate=1e300)``), which is the controller before the gate.

    python docs/results/horizon/glitch.py --json docs/results/horizon/glitch.json
"""

from __future__ import annotations

import argparse
import warnings

import dimctrl
from dimctrl import atomic
from dimctrl.controllers.horizon import ResidualConfig, ResidualController
from dimctrl.estimators.physics_id import PhysicsConfig
from dimctrl.stats import format_ci

GLITCHES = {
    "no glitch": None,
    "every coordinate 1e3": (slice(None), "set", 1e3),
    "cart velocity +10 m/s": (5, "add", 10.0),
    "cart position +1 m": (0, "add", 1.0),
}


def episodes(scenario: str, gate: float, glitch: tuple | None, seeds: range, at: int) -> list[float]:
    # OSQP bounded by iterations, not the clock, so that the table repeats on any machine.
    cfg = ResidualConfig(mode="mpc", physics=PhysicsConfig(gate=gate), time_limit=3600.0, max_iter=1000)
    ctrl = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=cfg)
    returns = []
    for seed in seeds:
        env = dimctrl.make_env("InvertedDoublePendulum-v5", scenario=scenario, seed=seed)
        obs, _ = env.reset(seed=seed)
        ctrl.reset(obs)
        total, done, k = 0.0, False, 0
        while not done:
            seen = obs.copy()
            if glitch is not None and k == at:
                where, how, value = glitch
                seen[where] = value if how == "set" else seen[where] + value
            obs, reward, terminated, truncated, _ = env.step(ctrl.compute(seen))
            total, done, k = total + float(reward), terminated or truncated, k + 1
        returns.append(total)
        env.close()
    return returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="idp-damped,idp-weak-actuator")
    parser.add_argument("--json", help="write the returns here")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", category=RuntimeWarning)  # the network's overflow on 1e3
    result: dict = {}
    print(f"| scenario, gate | {' | '.join(GLITCHES)} |\n|---|{'---|' * len(GLITCHES)}")
    for scenario in args.scenarios.split(","):
        for label, gate in (("without", 1e300), ("with", PhysicsConfig().gate)):
            row = {name: episodes(scenario, gate, g, range(10), 50) for name, g in GLITCHES.items()}
            result[f"{scenario}, {label}"] = row
            cells = [f"{format_ci(r, '.0f')} ({sum(x > 9000 for x in r)} held)" for r in row.values()]
            print(f"| {scenario}, {label} the gate | {' | '.join(cells)} |", flush=True)
    if args.json:
        atomic.write_json(args.json, result)


if __name__ == "__main__":
    main()
