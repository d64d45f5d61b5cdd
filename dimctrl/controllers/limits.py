"""Actuator limits handed to a controller: checked once, where they are set.

A range whose bounds are NaN, infinite, the wrong length or crossed (low > high), a slew that
is not positive, or limits wider than the actuators they describe would otherwise surface
later as an OSQP error, a NaN action or an action the robot cannot take.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np

from dimctrl.errors import ControllerError


def _vector(values: Any, m: int, what: str) -> np.ndarray:
    try:
        v = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ControllerError(f"{what} must be {m} numbers, got {values!r}") from exc
    if v.ndim == 0:
        v = np.full(m, float(v))
    if v.shape != (m,):
        raise ControllerError(f"{what} must have shape ({m},) (one per actuator), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ControllerError(f"{what} must be finite, got {v}")
    return v


def check_range(
    low: Any, high: Any, m: int, within: tuple[np.ndarray, np.ndarray] | None = None, what: str = "actuator range"
) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` as float arrays of shape ``(m,)`` (a number stands for every actuator).

    Parameters
    ----------
    low, high : array_like
        The bounds.
    m : int
        Actuators.
    within : (ndarray, ndarray), optional
        A range the bounds must lie inside (the actuators' own).
    what : str
        What the range is, for the error message.

    Raises
    ------
    ControllerError
        If a bound is not finite, the shapes are wrong, ``low >= high`` somewhere, or the range
        leaves ``within``.
    """
    lo, hi = _vector(low, m, f"the {what} (low bounds)"), _vector(high, m, f"the {what} (high bounds)")
    crossed = np.flatnonzero(lo >= hi)
    if crossed.size:
        raise ControllerError(
            f"the {what} needs low < high for every actuator; not so at {crossed.tolist()}: {lo} / {hi}"
        )
    if within is not None:
        outer_lo, outer_hi = within
        slack = 1e-9 * (outer_hi - outer_lo)
        if np.any(lo < outer_lo - slack) or np.any(hi > outer_hi + slack):
            raise ControllerError(f"the {what} [{lo}, {hi}] leaves the actuators' range [{outer_lo}, {outer_hi}]")
    return lo, hi


def check_slew(slew: Any, m: int) -> np.ndarray | None:
    """The largest change per step, as a float array ``(m,)`` of positive numbers (None: none).

    Raises
    ------
    ControllerError
        If it is not finite and positive, or of the wrong shape.
    """
    if slew is None:
        return None
    v = _vector(slew, m, "the slew limit")
    if np.any(v <= 0):
        raise ControllerError(f"the slew limit must be positive (the largest change per step), got {v}")
    return v


@cache
def robot_range(env_id: str) -> tuple[np.ndarray, np.ndarray]:
    """The action space bounds of task ``env_id`` (the robot's actuator range)."""
    from dimctrl.envs import make_env

    env = make_env(env_id)
    try:
        box: Any = env.action_space
        return np.asarray(box.low, float), np.asarray(box.high, float)
    finally:
        env.close()
