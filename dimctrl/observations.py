"""Checks of the observations a policy or a controller is handed.

Everything that acts on a robot's measurements checks them here first: a wrong shape, a batch
where one observation is expected, text, complex numbers, NaN or inf, or values float32
cannot hold are refused with an :class:`~dimctrl.errors.ObservationError` that names what
was wrong and where.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dimctrl.errors import ObservationError

_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _real_array(obs: Any, who: str) -> np.ndarray:
    """``obs`` as a float64 array, refusing what is not real numbers or that float32 cannot hold."""
    try:
        raw = np.asarray(obs)
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise ObservationError(f"{who} expects a numeric array, got {type(obs).__name__} ({exc})") from exc
    if raw.dtype.kind == "c":
        raise ObservationError(f"{who} expects real numbers, got a complex array ({raw.dtype})")
    if raw.dtype.kind not in "biuf":
        raise ObservationError(f"{who} expects a numeric array, got {type(obs).__name__} of dtype {raw.dtype}")
    x = raw.astype(np.float64, copy=False)
    if not np.isfinite(x).all():
        raise ObservationError(f"{who} got a non-finite observation (NaN or inf at index {_where(~np.isfinite(x))})")
    huge = np.abs(x) > _FLOAT32_MAX
    if huge.any():
        raise ObservationError(
            f"{who} got an observation beyond float32 range (|x| > {_FLOAT32_MAX:.1e} at index {_where(huge)}); "
            "the networks compute in float32"
        )
    return x


def _where(mask: np.ndarray) -> list[Any]:
    """The first few indices where ``mask`` holds (plain integers for a vector)."""
    return (np.flatnonzero(mask) if mask.ndim == 1 else np.argwhere(mask)).tolist()[:5]


def check_observation(obs: Any, obs_dim: int, who: str) -> np.ndarray:
    """Return ``obs`` as a float32 array of shape ``(obs_dim,)`` or ``(B, obs_dim)``.

    Raises
    ------
    ObservationError
        If it is not a real numeric array, the shape is wrong, or any entry is NaN,
        infinite or beyond float32 range.
    """
    x = _real_array(obs, who)
    if x.ndim not in (1, 2) or x.shape[-1] != obs_dim:
        raise ObservationError(f"{who} expects observations of shape ({obs_dim},) or (B, {obs_dim}), got {x.shape}")
    return x.astype(np.float32)


def check_single_observation(obs: Any, obs_dim: int, who: str) -> np.ndarray:
    """Return one observation as a float64 array of shape ``(obs_dim,)`` (for controllers).

    Raises
    ------
    ObservationError
        If it is not a real numeric array, is a batch, has the wrong shape, or any entry
        is NaN, infinite or beyond float32 range.
    """
    x = _real_array(obs, who)
    if x.shape != (obs_dim,):
        if x.ndim == 2 and x.shape[-1] == obs_dim:
            raise ObservationError(f"{who} takes one observation of shape ({obs_dim},), not a batch {x.shape}")
        raise ObservationError(f"{who} expects one observation of shape ({obs_dim},), got {x.shape}")
    return x
