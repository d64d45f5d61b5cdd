"""A batch of transitions, the unit the agents learn from (filled by the replay buffer)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Batch:
    """A batch of transitions; every field has leading dimension B.

    ``action`` and ``prev_action`` are in environment units; ``prev_action`` is the action
    applied one step earlier (zero at an episode's first step), the one-step-lookback datum
    of the deep incremental model.
    """

    obs: Tensor
    action: Tensor
    reward: Tensor
    next_obs: Tensor
    terminated: Tensor
    prev_action: Tensor

    @staticmethod
    def cat(parts: list[Batch]) -> Batch:
        """The batches' rows one after another."""
        return Batch(*(torch.cat([getattr(p, f) for p in parts]) for f in Batch.__dataclass_fields__))
