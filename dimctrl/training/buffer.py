"""Replay buffer: preallocated, on the training device, sampled without host syncs."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from dimctrl.batch import Batch


class ReplayBuffer:
    """A ring buffer of transitions stored as one ``(capacity, width)`` tensor.

    All fields of a transition sit side by side in one row, so sampling a batch is one
    gather; the fields of :class:`Batch` are column views of it.

    Parameters
    ----------
    obs_dim, action_dim : int
        Widths of observations and actions.
    capacity : int
        Number of transitions kept; the oldest is overwritten first.
    device : torch.device or str
        Where the storage lives (the training device).
    """

    def __init__(self, obs_dim: int, action_dim: int, capacity: int, device: torch.device | str = "cpu") -> None:
        if capacity <= 0:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        self.obs_dim, self.action_dim, self.capacity = obs_dim, action_dim, capacity
        self.device = torch.device(device)
        widths = {
            "obs": obs_dim,
            "action": action_dim,
            "reward": 1,
            "next_obs": obs_dim,
            "terminated": 1,
            "prev_action": action_dim,
        }
        self._slices: dict[str, slice] = {}
        start = 0
        for name, w in widths.items():
            self._slices[name] = slice(start, start + w)
            start += w
        self.width = start
        self.storage = torch.zeros(capacity, self.width, dtype=torch.float32, device=self.device)
        self._row = np.zeros(self.width, dtype=np.float32)
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        prev_action: np.ndarray,
    ) -> None:
        """Append one transition (numpy inputs, environment units)."""
        row, s = self._row, self._slices
        row[s["obs"]] = obs
        row[s["action"]] = action
        row[s["reward"]] = reward
        row[s["next_obs"]] = next_obs
        row[s["terminated"]] = float(terminated)
        row[s["prev_action"]] = prev_action
        self.storage[self.pos].copy_(torch.from_numpy(row))
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def add_batch(self, batch: Batch) -> None:
        """Append a batch of transitions (tensors, environment units), wrapping around."""
        rows = torch.cat(
            [
                batch.obs,
                batch.action,
                batch.reward[:, None],
                batch.next_obs,
                batch.terminated.to(batch.obs.dtype)[:, None],
                batch.prev_action,
            ],
            dim=1,
        ).to(self.storage.device)
        n = rows.shape[0]
        if n > self.capacity:
            rows, n = rows[-self.capacity :], self.capacity
        first = min(n, self.capacity - self.pos)
        self.storage[self.pos : self.pos + first] = rows[:first]
        self.storage[: n - first] = rows[first:]
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def rows(self) -> Batch:
        """Every stored transition, as column views (oldest first only until the ring wraps)."""
        return self.view(self.storage[: self.size])

    def sample(self, batch_size: int, generator: torch.Generator, newest: int | None = None) -> Batch:
        """Draw ``batch_size`` transitions uniformly with replacement (from the ``newest``
        ones only, if given: a buffer whose retention shrinks without losing rows)."""
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        if newest is None or newest >= self.size:
            idx = torch.randint(0, self.size, (batch_size,), generator=generator, device=self.device)
        else:
            back = torch.randint(1, max(1, newest) + 1, (batch_size,), generator=generator, device=self.device)
            idx = (self.pos - back) % self.capacity
        return self.view(self.storage[idx])

    def view(self, rows: Tensor) -> Batch:
        """Split rows of the storage layout into a :class:`Batch` of column views."""
        s = self._slices
        return Batch(
            obs=rows[:, s["obs"]],
            action=rows[:, s["action"]],
            reward=rows[:, s["reward"]].squeeze(-1),
            next_obs=rows[:, s["next_obs"]],
            terminated=rows[:, s["terminated"]].squeeze(-1),
            prev_action=rows[:, s["prev_action"]],
        )

    def state_dict(self) -> dict[str, Any]:
        """The filled part of the buffer and its cursor, for checkpoints."""
        return {
            "storage": self.storage[: self.size].cpu().clone(),
            "pos": self.pos,
            "size": self.size,
            "capacity": self.capacity,
            "width": self.width,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a buffer written by :meth:`state_dict`.

        The layout must match; the capacity may be larger than the saved one (a run whose
        step budget was extended), in which case the saved ring is unrolled oldest first.
        """
        size, pos = int(state["size"]), int(state["pos"])
        if state["width"] != self.width:
            raise ValueError(
                f"replay buffer layout mismatch: checkpoint rows have width {state['width']}, expected {self.width}"
            )
        if size > self.capacity:
            raise ValueError(f"checkpoint holds {size} transitions, more than this buffer's capacity {self.capacity}")
        rows = state["storage"]
        if state["capacity"] != self.capacity and size == state["capacity"]:
            rows = torch.cat([rows[pos:], rows[:pos]])  # oldest first
            pos = size % self.capacity
        self.storage[:size].copy_(rows)
        self.size, self.pos = size, pos
