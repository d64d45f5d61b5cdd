"""Train a Stable-Baselines3 SAC policy for a task dimctrl ships no policy for.

The policies ``policies/sb3-sac-*.zip`` were made with this script, to show the
ResidualController around a policy trained outside dimctrl::

    python docs/results/any_task/train_sb3.py HalfCheetah-v5 --out policies/sb3-sac-HalfCheetah-v5.zip
    python docs/results/any_task/train_sb3.py dmc:cartpole-swingup --out policies/sb3-sac-dmc-cartpole-swingup.zip

(60k steps each, one torch thread: 10.6 and 12.3 minutes on 2 cores, the second beside other
work). The model is saved without its replay buffer; load it with
``stable_baselines3.SAC.load(path)`` or ``dimctrl.load_sb3(name_or_path)``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

import dimctrl


class Progress(BaseCallback):
    """Prints the steps done and the minutes taken every 5000 steps."""

    def __init__(self) -> None:
        super().__init__()
        self.start = time.perf_counter()

    def _on_step(self) -> bool:
        if self.num_timesteps % 5000 == 0:
            print(f"{self.num_timesteps} steps, {(time.perf_counter() - self.start) / 60:.1f} min", flush=True)
        return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env")
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = dimctrl.make_env(args.env, seed=args.seed)
    model = SAC(
        "MlpPolicy", env, seed=args.seed, learning_starts=5000, verbose=0, device="cpu",
        policy_kwargs={"net_arch": [args.hidden, args.hidden]},
    )  # fmt: skip
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=Progress())
    minutes = (time.perf_counter() - start) / 60
    returns = []
    for episode in range(5):
        test = dimctrl.make_env(args.env, seed=10_000 + episode)
        obs, _ = test.reset(seed=10_000 + episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = test.step(model.predict(obs, deterministic=True)[0])
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    model.save(args.out, exclude=["replay_buffer", "env"])
    print(
        f"{args.env}: {args.steps} steps in {minutes:.1f} min; return {np.mean(returns):.1f} +- {np.std(returns):.1f}"
    )


if __name__ == "__main__":
    main()
