"""The supervisor: fade the residual out when it makes things worse, and back in later.

Three monitors watch the loop while the residual is applied at full weight:

* error growth: the mean normalised error over the last ``window`` steps exceeds
  ``growth_ratio`` times the mean over the window before, and ``error_floor``;
* saturation: the residual has been clipped (increment bound or actuator range) for
  ``saturation_steps`` steps in a row;
* prediction mismatch: over the last ``window`` steps the error model's one-step
  predictions of the error are worse, by ``mismatch_ratio``, than predicting "no change"
  (and the error exceeds ``error_floor``): the model the residual relies on no longer
  describes the robot.

When one fires, the residual weight ``w`` ramps to 0 over ``fade_steps`` steps (the
pretrained action alone remains), the reason is recorded, and after ``cooldown`` steps
``w`` ramps back to 1 with fresh monitors.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from dimctrl.config import check_types


@dataclass(frozen=True)
class SupervisorConfig:
    """Settings of the supervisor."""

    enabled: bool = True
    """Whether the supervisor may fade the residual out."""
    window: int = 20
    """Steps per comparison window."""
    growth_ratio: float = 2.0
    """Error growth that counts as "worse" (recent window mean over the window before)."""
    error_floor: float = 0.5
    """Normalised error below which no monitor fires (1 = a typical one-step change)."""
    saturation_steps: int = 50
    """Consecutive clipped steps that count as "at its bounds for long"."""
    mismatch_ratio: float = 3.0
    """How much worse than "no change" the error model's predictions may be."""
    fade_steps: int = 10
    """Steps to ramp the residual weight between 0 and 1."""
    cooldown: int = 100
    """Steps at weight 0 before fading back in."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.window < 2 or self.saturation_steps < 1 or self.fade_steps < 1 or self.cooldown < 0:
            raise ValueError("window >= 2, saturation_steps >= 1, fade_steps >= 1 and cooldown >= 0 are required")
        if self.growth_ratio <= 1 or self.mismatch_ratio <= 1 or self.error_floor < 0:
            raise ValueError("growth_ratio and mismatch_ratio must exceed 1; error_floor must be >= 0")


class Supervisor:
    """Tracks the residual weight ``w`` in [0, 1] and why it changed."""

    def __init__(self, config: SupervisorConfig) -> None:
        self.config = config
        self.trips = 0
        self.last_reason = ""
        self.reset()

    def reset(self) -> None:
        """Full weight, empty monitors."""
        self.weight = 1.0
        self._target = 1.0
        self._off_for = 0
        self.reason = ""
        self._clear()

    def _clear(self) -> None:
        self._errors: deque[float] = deque()  # the last 2 windows: [before | recent]
        self._pairs: deque[tuple[float, float]] = deque()  # (model, naive) over the last window
        self._sums = [0.0, 0.0, 0.0, 0.0]  # before, recent, model, naive
        self._pushes = 0
        self._saturated = 0

    def update(self, error: float, model_err: float | None, naive_err: float | None, saturated: bool) -> float:
        """One step of evidence; returns the weight to apply to this step's residual.

        Parameters
        ----------
        error : float
            Normalised error norm measured now.
        model_err, naive_err : float or None
            Squared error of the error model's prediction of this step's error, and of
            predicting the previous error (None on the first step).
        saturated : bool
            Whether the last residual was clipped.
        """
        cfg = self.config
        if not cfg.enabled:
            return 1.0
        if self._target == 1.0 and self.weight >= 1.0:
            reason = self._check(error, model_err, naive_err, saturated)
            if reason:
                self._target, self._off_for, self.reason, self.last_reason = 0.0, 0, reason, reason
                self.trips += 1
        elif self._target == 0.0 and self.weight <= 0.0:
            self._off_for += 1
            if self._off_for >= cfg.cooldown:
                self._target, self.reason = 1.0, ""
                self._clear()
        step = 1.0 / cfg.fade_steps
        if self._target > self.weight:
            self.weight = min(self.weight + step, 1.0)
        elif self._target < self.weight:
            self.weight = max(self.weight - step, 0.0)
        return self.weight

    def blend(self, full: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """The command at the current weight: ``full`` at 1, ``fallback`` at 0, between them while
        fading."""
        return full if self.weight >= 1.0 else self.weight * full + (1.0 - self.weight) * fallback

    def _push(self, error: float, model_err: float | None, naive_err: float | None) -> None:
        """Slide the windows, keeping running sums (no pass over the windows per step)."""
        w, sums = self.config.window, self._sums
        self._errors.append(error)
        sums[1] += error
        if len(self._errors) > w:  # the oldest recent value moves to "before"
            moved = self._errors[-w - 1]
            sums[1] -= moved
            sums[0] += moved
        if len(self._errors) > 2 * w:
            sums[0] -= self._errors.popleft()
        if model_err is not None and naive_err is not None:
            self._pairs.append((model_err, naive_err))
            sums[2] += model_err
            sums[3] += naive_err
            if len(self._pairs) > w:
                old_model, old_naive = self._pairs.popleft()
                sums[2] -= old_model
                sums[3] -= old_naive
        self._pushes += 1
        if self._pushes % (50 * w) == 0:  # re-add exactly now and then: running sums drift
            values = list(self._errors)
            sums[0], sums[1] = sum(values[:-w]), sum(values[-w:])
            sums[2], sums[3] = sum(p for p, _ in self._pairs), sum(q for _, q in self._pairs)

    def _check(self, error: float, model_err: float | None, naive_err: float | None, saturated: bool) -> str:
        cfg, w = self.config, self.config.window
        self._push(error, model_err, naive_err)
        self._saturated = self._saturated + 1 if saturated else 0
        if self._saturated >= cfg.saturation_steps:
            return f"residual clipped for {self._saturated} steps in a row"
        before, recent, model, naive = (x / w for x in self._sums)
        if len(self._errors) == 2 * w and recent > cfg.error_floor and recent > cfg.growth_ratio * before:
            return f"error grew from {before:.3g} to {recent:.3g} while the residual was active"
        mean_error = (before + recent) * w / len(self._errors)
        if len(self._pairs) == w and mean_error > cfg.error_floor and model > cfg.mismatch_ratio * naive:
            return f"error model predictions {model / max(naive, 1e-12):.3g}x worse than 'no change'"
        return ""
