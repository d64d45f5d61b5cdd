"""Fitting dynamics models: Adam, a held-out split and early stopping.

One stopping rule for every model, so that forms are compared fairly: an epoch is one
pass worth of random minibatches over the training rows; after each epoch the held-out
error is measured, and training stops when it has not improved by at least
``min_rel_improvement`` for ``patience`` epochs (or after ``max_epochs``). The weights of
the best epoch are restored. For an ensemble, "improved" means any member improved, and
the elites are chosen from the best errors.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from dimctrl.config import FitConfig
from dimctrl.fastmath import fast_fp32_matmul
from dimctrl.models.data import TransitionData


class Fittable(Protocol):
    def set_normalizer(self, data: TransitionData) -> None: ...

    # Called with the rows of ``rows(data, device)`` where a model has that method, else with
    # ``(s, a_prev, a, s_next)``.
    @property
    def loss(self) -> Callable[..., Tensor]: ...
    @property
    def errors(self) -> Callable[..., Tensor]: ...

    def parameters(self) -> Any: ...
    def state_dict(self) -> dict[str, Any]: ...
    def load_state_dict(self, state: dict[str, Any]) -> Any: ...


@dataclass(frozen=True)
class FitReport:
    """What a fit did."""

    epochs: int
    updates: int
    train_loss: float
    holdout_error: float
    best_epoch: int
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def tensors(data: TransitionData, device: torch.device | str = "cpu") -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(s, a_prev, a, s_next)`` as float32 tensors."""
    return tuple(  # type: ignore[return-value]
        torch.as_tensor(x, dtype=torch.float32, device=device)
        for x in (data.obs, data.prev_action, data.action, data.next_obs)
    )


def fit_model(
    model: Fittable,
    data: TransitionData,
    config: FitConfig,
    seed: int,
    normalize: bool = True,
    optimizer: torch.optim.Optimizer | None = None,
) -> FitReport:
    """Fit ``model`` to ``data`` with early stopping on a random held-out share of rows.

    Parameters
    ----------
    model : IncrementalModel, ProbabilisticEnsemble, RewardModel or TerminationModel
        Anything with ``set_normalizer``, ``loss`` and ``errors``; a ``batch_shape``
        attribute (ensembles) gives each member its own minibatches; a ``rows(data, device)``
        method gives the tensors ``loss`` and ``errors`` take (by default ``(s, a_prev, a,
        s_next)``, :func:`tensors`).
    data : TransitionData
        Training rows (the held-out share is taken from them).
    config : FitConfig
        Optimiser and stopping rule.
    seed : int
        Seeds the split and the minibatches.
    normalize : bool
        Recompute the model's normaliser from the training rows first.
    optimizer : torch Optimizer, optional
        Continue with this optimiser (warm starts inside training loops); a new Adam
        otherwise.
    """
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    n = len(data)
    n_hold = min(max(1, int(config.holdout * n)), config.max_holdout, n - 1)
    perm = rng.permutation(n)
    train, hold = data.subset(perm[n_hold:]), data.subset(perm[:n_hold])
    if normalize:
        model.set_normalizer(train)
    device = next(iter(model.parameters())).device
    rows = getattr(model, "rows", tensors)
    tr, ho = rows(train, device), rows(hold, device)
    opt = optimizer or torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    lead: tuple[int, ...] = tuple(getattr(model, "batch_shape", ()))
    gen = torch.Generator(device=device).manual_seed(seed)
    steps_per_epoch = max(1, math.ceil(len(train) / config.batch_size))

    def holdout_error() -> Tensor:
        with torch.no_grad():
            return model.errors(*ho).detach()

    with fast_fp32_matmul():
        best = holdout_error()
        best_state = copy.deepcopy(model.state_dict())
        best_epoch, since, updates, loss = 0, 0, 0, torch.tensor(float("nan"))
        epoch = 0
        for epoch in range(1, config.max_epochs + 1):
            for _ in range(steps_per_epoch):
                idx = torch.randint(0, len(train), (*lead, config.batch_size), generator=gen, device=device)
                loss = model.loss(*(x[idx] for x in tr))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                updates += 1
            err = holdout_error()
            improved = (best - err) / best.clamp_min(1e-12) > config.min_rel_improvement
            if bool(improved.any()):
                best = torch.where(improved, err, best)
                best_state = copy.deepcopy(model.state_dict())
                best_epoch, since = epoch, 0
            else:
                since += 1
                if since >= config.patience:
                    break
        model.load_state_dict(best_state)
        final = holdout_error()
        select = getattr(model, "select_elites", None)
        if select is not None:
            select(final)
            final = final[model.elite_idx]  # type: ignore[attr-defined]
    return FitReport(
        epochs=epoch,
        updates=updates,
        train_loss=float(loss.detach()),
        holdout_error=float(final.mean()),
        best_epoch=best_epoch,
        wall_s=time.perf_counter() - start,
    )
