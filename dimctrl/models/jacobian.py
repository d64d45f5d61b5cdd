"""Linearisation of any dynamics model with a ``predict(s, a_prev, a)`` method."""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch
from torch import Tensor


class Predictor(Protocol):
    def predict(self, s: Tensor, a_prev: Tensor, a: Tensor) -> Tensor: ...


def linearize(
    model: Predictor, s: np.ndarray, a_prev: np.ndarray, device: torch.device
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``A = ds'/ds`` and ``B = ds'/da_t`` of ``model.predict`` at ``a_t = a_{t-1}``.

    Computed by reverse-mode autodiff (``torch.func.jacrev``), exact up to float32.
    """
    st = torch.as_tensor(np.asarray(s, np.float32), device=device)
    ap = torch.as_tensor(np.asarray(a_prev, np.float32), device=device)
    if st.dim() != 1 or ap.dim() != 1:
        raise ValueError(f"linearize takes one state and one action, got shapes {tuple(st.shape)}, {tuple(ap.shape)}")

    def step(s_: Tensor, a_: Tensor) -> Tensor:
        return model.predict(s_[None], ap[None], a_[None])[0]

    with torch.enable_grad():
        jac_s, jac_a = torch.func.jacrev(step, argnums=(0, 1))(st, ap)
    return jac_s.detach().cpu().numpy(), jac_a.detach().cpu().numpy()
