"""Held-out prediction errors of dynamics models, one step and k steps open loop."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from dimctrl.models.data import TransitionData


def _windows(data: TransitionData, horizon: int) -> np.ndarray:
    """Start rows ``t`` whose next ``horizon`` rows are consecutive steps of one episode."""
    n = len(data)
    starts = np.arange(max(0, n - horizon + 1))
    ok = np.ones(len(starts), dtype=bool)
    for k in range(1, horizon):
        ok &= (data.episode[starts + k] == data.episode[starts]) & (data.t[starts + k] == data.t[starts] + k)
    return starts[ok]


def score(
    predict: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
    train: TransitionData,
    test: TransitionData,
    horizon: int,
) -> dict[str, float | None]:
    """One-step and ``horizon``-step normalised errors of ``predict`` on ``test`` (the latter
    None where no episode of ``train`` and of ``test`` runs ``horizon`` steps).

    Both are normalised by statistics of the training rows, the same for every model. A
    coordinate the training rows hold constant in all but a few steps (``d_std = 0`` in
    :meth:`TransitionData.scales <dimctrl.models.data.TransitionData.scales>`, such as
    InvertedDoublePendulum's constraint force) is left out: its floored spread would turn one
    held-out spike into an error that outweighs every other coordinate.
    """
    t = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    d1 = train.scales(with_prev_action=False)["d_std"]  # the one-step change's spread, 0 if held
    moving = d1 > 0
    d1 = np.where(moving, d1, 1.0)
    with torch.no_grad():
        pred = predict(t(test.obs), t(test.prev_action), t(test.action)).numpy()
    one = float(np.mean(np.square((pred - test.next_obs) / d1)[:, moving]))

    tw, sw = _windows(train, horizon), _windows(test, horizon)
    if len(tw) == 0 or len(sw) == 0:  # no episode runs that long: there is no k-step error to give
        return {"one_step": one, "k_step": None, "k_step_windows": 0}
    dk = np.maximum((train.next_obs[tw + horizon - 1] - train.obs[tw]).std(0), 1e-6)
    s = t(test.obs[sw])
    with torch.no_grad():
        for k in range(horizon):
            s = predict(s, t(test.prev_action[sw + k]), t(test.action[sw + k]))
            s = torch.nan_to_num(s, nan=1e6, posinf=1e6, neginf=-1e6).clamp(-1e6, 1e6)
    err_k = np.square((s.numpy() - test.next_obs[sw + horizon - 1]) / dk)[:, moving]
    return {"one_step": one, "k_step": float(np.mean(err_k)), "k_step_windows": len(sw)}
