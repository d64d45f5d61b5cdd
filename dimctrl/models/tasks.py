"""Known reward and termination functions of the Gymnasium v5 tasks, on observations.

Model-based training needs ``r(s, a, s')`` and ``done(s')`` for imagined transitions.
Where a task's reward can be computed from its v5 observation layout it is written here
(batched, torch); elsewhere the reward and termination are learned or given by the user
(:mod:`dimctrl.models.outcomes`).

======================== ====================================================================
task                     what is computed here
======================== ====================================================================
InvertedPendulum-v5      exact: done if ``|angle| > 0.2`` or non-finite; reward 1 if not done
InvertedDoublePendulum   tip ``(x, y)`` from cart position and the two angles (links 0.6 m);
-v5                      done if ``y <= 1``. The environment takes the tip from MuJoCo's
                         kinematics one physics substep before the observation, so values
                         differ slightly near the threshold.
Hopper-v5                healthy checks on ``s'`` exact; forward reward uses the mean of the
                         x-velocities in ``s`` and ``s'`` (the environment's displacement over
                         the step is not in the observation), control cost exact
Reacher-v5               exact: ``-|fingertip - target| - |a|^2`` from ``s'``; never done
======================== ====================================================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

RewardFn = Callable[[Tensor, Tensor, Tensor], Tensor]
DoneFn = Callable[[Tensor], Tensor]


@dataclass(frozen=True)
class TaskFunctions:
    """Batched ``reward(s, a, s') -> (B,)`` and ``terminated(s') -> (B,)`` (bool)."""

    reward: RewardFn
    terminated: DoneFn
    note: str


def _ip_done(s2: Tensor) -> Tensor:
    return ~torch.isfinite(s2).all(-1) | (s2[:, 1].abs() > 0.2)


def _ip_reward(s: Tensor, a: Tensor, s2: Tensor) -> Tensor:
    return (~_ip_done(s2)).to(s2.dtype)


def _idp_tip(s2: Tensor) -> tuple[Tensor, Tensor]:
    th1 = torch.atan2(s2[:, 1], s2[:, 3])
    th12 = th1 + torch.atan2(s2[:, 2], s2[:, 4])
    x = s2[:, 0] + 0.6 * torch.sin(th1) + 0.6 * torch.sin(th12)
    y = 0.6 * torch.cos(th1) + 0.6 * torch.cos(th12)
    return x, y


def _idp_done(s2: Tensor) -> Tensor:
    return _idp_tip(s2)[1] <= 1.0


def _idp_reward(s: Tensor, a: Tensor, s2: Tensor) -> Tensor:
    x, y = _idp_tip(s2)
    dist = 0.01 * x.square() + (y - 2.0).square()
    vel = 1e-3 * s2[:, 6].square() + 5e-3 * s2[:, 7].square()
    return 10.0 * (y > 1.0).to(s2.dtype) - dist - vel


def _hopper_healthy(s2: Tensor) -> Tensor:
    z, angle, rest = s2[:, 0], s2[:, 1], s2[:, 1:]
    return (z > 0.7) & (angle > -0.2) & (angle < 0.2) & ((rest > -100) & (rest < 100)).all(-1)


def _hopper_reward(s: Tensor, a: Tensor, s2: Tensor) -> Tensor:
    forward = 0.5 * (s[:, 5] + s2[:, 5])
    return forward + _hopper_healthy(s2).to(s2.dtype) - 1e-3 * a.square().sum(-1)


def _reacher_reward(s: Tensor, a: Tensor, s2: Tensor) -> Tensor:
    return -torch.linalg.vector_norm(s2[:, 8:10], dim=-1) - a.square().sum(-1)


def _never(s2: Tensor) -> Tensor:
    return torch.zeros(s2.shape[0], dtype=torch.bool, device=s2.device)


_TASKS = {
    "InvertedPendulum-v5": TaskFunctions(_ip_reward, _ip_done, "exact"),
    "InvertedDoublePendulum-v5": TaskFunctions(_idp_reward, _idp_done, "tip from observed angles"),
    "Hopper-v5": TaskFunctions(_hopper_reward, lambda s2: ~_hopper_healthy(s2), "forward reward from mean velocity"),
    "Reacher-v5": TaskFunctions(_reacher_reward, _never, "exact"),
}


def task_functions(env_id: str) -> TaskFunctions | None:
    """Known reward/termination for ``env_id``, or None (then they are learned or given by the user)."""
    return _TASKS.get(env_id)


def known_tasks() -> list[str]:
    """Env ids with known reward and termination functions."""
    return list(_TASKS)


def never_terminated(s2: Tensor) -> Tensor:
    """Termination function for tasks without a known one: imagined episodes never end."""
    return _never(s2)
