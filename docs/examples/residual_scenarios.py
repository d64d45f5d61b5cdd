"""Pretrained policy alone vs. with the ResidualController, on perturbed scenarios.

    dimctrl pretrain --env InvertedDoublePendulum-v5 --steps 40000 --seed 0 --out runs/idp
    dimctrl collect --env InvertedDoublePendulum-v5 --policy runs/idp --steps 10000 --noise 0.3 --out idp.npz
    dimctrl fit-model --data idp.npz --form affine --out models/idp
    python docs/examples/residual_scenarios.py --policy runs/idp --model models/idp \\
        --scenarios nominal,idp-weak-actuator,idp-strong-actuator,idp-damped,idp-heavy-poles

Prints the return of each episode and the mean, per scenario and controller setting, and the
identified gain at the end of the episodes. (The scenario benchmark proper, with shipped
DIM-SAC policies, is ``dimctrl evaluate``'s job.)
"""

from __future__ import annotations

import argparse

import numpy as np

from dimctrl.artifacts import load_policy
from dimctrl.controllers.identification import IdentificationConfig
from dimctrl.controllers.mpc import MPCConfig
from dimctrl.controllers.residual import ResidualConfig, ResidualController
from dimctrl.envs import make_env

SETTINGS = {
    "pretrained only": ("model", ResidualConfig(mode="none", identification=IdentificationConfig(mode="off"))),
    "gain id only": ("model", ResidualConfig(mode="none")),
    "lqr": ("model", ResidualConfig(mode="lqr")),
    "mpc H=10": ("model", ResidualConfig(mode="mpc", mpc=MPCConfig(horizon=10))),
    "lqr paper": ("model", ResidualConfig(mode="lqr", error_model="paper")),
    "lqr, simulator twin": ("simulator", ResidualConfig(mode="lqr")),
}


def episode(args: argparse.Namespace, scenario: str | None, twin: str, config: ResidualConfig, seed: int):
    env = make_env(args.env or load_policy(args.policy).env_id, scenario=scenario, seed=seed)
    ctrl = ResidualController.from_artifact(args.policy, model_path=args.model, twin=twin, config=config)
    obs, _ = env.reset(seed=seed)
    ctrl.reset(obs)
    total = 0.0
    for _ in range(args.steps):
        obs, reward, terminated, truncated, _ = env.step(ctrl.compute(obs))
        total += float(reward)
        if terminated or truncated:
            break
    env.close()
    d = ctrl.diagnostics
    return total, None if d is None or d.gain is None else d.gain


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help="policy artifact or run folder")
    parser.add_argument("--model", default=None, help="model artifact (default: the policy artifact's own)")
    parser.add_argument("--env", default=None, help="environment id (default: the policy's)")
    parser.add_argument("--scenarios", default="nominal", help="comma-separated; 'nominal' for none")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=100)
    args = parser.parse_args()
    for scenario in args.scenarios.split(","):
        for name, (twin, config) in SETTINGS.items():
            results = [
                episode(args, None if scenario == "nominal" else scenario, twin, config, args.seed + i)
                for i in range(args.episodes)
            ]
            returns = [r for r, _ in results]
            gains = [g for _, g in results if g is not None]
            gain = f"gain {np.round(np.mean(gains, axis=0), 2)}" if gains else ""
            print(f"{scenario:22s} {name:20s} returns {np.round(returns, 0)} mean {np.mean(returns):7.0f} {gain}")


if __name__ == "__main__":
    main()
