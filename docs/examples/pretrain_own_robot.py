"""Your own robot in pretraining: a hand-written MJCF arm as a Gymnasium task, trained by DIM-SAC.

    python docs/examples/pretrain_own_robot.py [--steps N]

dimctrl knows the reward and termination of four tasks only; on any other, DIM-SAC (like MBPO
and MnM) learns the reward of its imagined transitions from the real ones and takes the
termination you give. Here the two-link arm of ``own_mjcf_robot.py`` must hold its posture; an episode ends when the
shoulder swings more than 1.5 rad from it (``swung_away``, the termination passed to the
trainer). The task is registered with Gymnasium, so ``dimctrl pretrain --env
pretrain_own_robot:OwnArm-v0 --termination pretrain_own_robot:swung_away`` trains it from the
command line as well (with this folder on ``PYTHONPATH``).

Printed: the return of a zero action and of the trained policy (10 seeded episodes each), the
learned reward's held-out error and what the artifact holds. The default budget (1000 steps,
one update per step) shows the pieces working in about a minute; it is far too short to learn
the posture (the policy ends below the zero action), which takes a budget like the
benchmarks' (``--steps``).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.envs.mujoco import MujocoEnv
from own_mjcf_robot import ARM, TARGET  # the same arm and posture (this script's folder is on sys.path)

from dimctrl.artifacts import load_outcomes, load_policy
from dimctrl.config import DynaConfig, TrainConfig
from dimctrl.training.evaluate import run_episodes
from dimctrl.training.trainer import Trainer


def swung_away(obs: np.ndarray) -> np.ndarray:
    """The termination: ``(B, 4)`` observations -> ``(B,)`` booleans (shoulder error > 1.5 rad)."""
    return np.abs(obs[:, 0]) > 1.5


class OwnArm(MujocoEnv):
    """The arm as a Gymnasium MuJoCo task: observation = angle errors to the posture and velocities,
    reward = minus the squared angle error, minus a small action cost."""

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "render_fps": 50}  # noqa: RUF012

    def __init__(self, **kwargs: object) -> None:
        path = Path(tempfile.mkdtemp()) / "arm.xml"
        path.write_text(ARM)
        space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
        super().__init__(str(path), 4, observation_space=space, **kwargs)  # type: ignore[arg-type]

    def _observe(self) -> np.ndarray:
        return np.concatenate([self.data.qpos - TARGET, self.data.qvel])

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.do_simulation(action, self.frame_skip)
        obs = self._observe()
        reward = -float(np.sum(obs[:2] ** 2)) - 0.01 * float(np.sum(np.square(action)))
        return obs, reward, bool(swung_away(obs[None])[0]), False, {}

    def reset_model(self) -> np.ndarray:
        self.set_state(TARGET + self.np_random.uniform(-0.4, 0.4, 2), self.init_qvel)
        return self._observe()


if "OwnArm-v0" not in gym.registry:
    gym.register("OwnArm-v0", entry_point=OwnArm, max_episode_steps=150)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="environment steps (default: 1000, a try)")
    parser.add_argument("--out", default=None, help="run folder (default: a temporary one)")
    args = parser.parse_args()
    run = Path(args.out or tempfile.mkdtemp()) / "own-arm"
    config = TrainConfig(
        env_id="OwnArm-v0", algo="dim-sac", steps=args.steps, learning_starts=500, eval_every=0,
        dyna=DynaConfig(rollouts_per_step=50),
    )  # fmt: skip
    env = gym.make("OwnArm-v0")
    before = run_episodes(lambda obs: np.zeros(2), env, 10, seed=0)["return_mean"]
    trainer = Trainer(config, run, show_progress=False, termination=swung_away)
    summary = trainer.run()
    policy = load_policy(run)
    after = run_episodes(policy.act, env, 10, seed=0)["return_mean"]
    outcomes = trainer.dyna.outcomes if trainer.dyna is not None else None
    assert outcomes is not None
    print(f"reward of imagined steps: {outcomes.reward_source}; termination: swung_away (your function)")
    print(f"return over 10 episodes: zero action {before:.1f}, DIM-SAC after {summary['steps']} steps {after:.1f}")
    print(f"learned reward, held-out error: {outcomes.reports['reward'].holdout_error:.4f} of the reward's variance")
    print(f"the artifact {run} holds the policy, the model and: {', '.join(load_outcomes(run))}")
    env.close()


if __name__ == "__main__":
    main()
