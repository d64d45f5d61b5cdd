"""What a robot's datasheet says, given to a controller as one value: :class:`RobotFacts`.

The action delay, the actuator range and slew limit (where narrower than the simulator's) and
the sensors' noise. :meth:`RobotFacts.resolve` checks them against a controller's sizes and the
policy's range and returns :class:`Actuators` (range and slew as arrays) beside the delay and
the sensors' variance.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from dimctrl.controllers.limits import check_range, check_slew
from dimctrl.envs.wrappers import actuate
from dimctrl.errors import ControllerError
from dimctrl.scenarios import MAX_DELAY


@dataclass(frozen=True, eq=False)
class RobotFacts:
    """A robot's known facts. Every field's default is "as the simulator": no delay, the
    policy's range, no slew limit, noiseless sensors."""

    action_delay: int = 0
    """Control steps between sending an action and the robot applying it. The actions sent but
    not yet applied become part of the state: each step the predictor rolls the measured state
    through them, and the policy and the residual act on that predicted state."""
    low: Any = None
    """The actuators' lower bounds (one per actuator), if narrower than the policy's range."""
    high: Any = None
    """The actuators' upper bounds."""
    slew: Any = None
    """The largest change of the applied action per step (one number or one per actuator)."""
    sensor_noise: Any = 0.0
    """The standard deviation of each observation coordinate (one number for all). With noise,
    every measured state is filtered (:class:`~dimctrl.estimators.state_filter.StateFilter`,
    the identified predictor as the model) before anything else sees it."""

    @classmethod
    def of_scenario(cls, scenario: Any, low: np.ndarray, high: np.ndarray, ceiling: bool = False) -> RobotFacts:
        """The facts a scenario's robot would list (a range of noise: its middle; no delay
        where the scenario does not announce it), for a policy acting in ``[low, high]``; for the
        ``ceiling``, which knows the true robot, the delay in any case."""
        from dimctrl.scenarios import Range, get_scenario

        spec = get_scenario(scenario)
        noise = spec.observation_noise
        sd = float(noise) if not isinstance(noise, Range) else 0.5 * (noise.low + noise.high)
        narrow = spec.action_range != 1.0 or spec.action_slew is not None
        lo, hi, slew = spec.actuator_limits(low, high) if narrow else (None, None, None)
        return cls(spec.action_delay if spec.delay_announced or ceiling else 0, lo, hi, slew, sd)

    def resolve(
        self, m: int, n: int, within: tuple[np.ndarray, np.ndarray], slew_share: float | None = None,
        filterable: bool = True,
    ) -> tuple[Actuators, int, np.ndarray | None]:  # fmt: skip
        """The actuators, the delay and the sensors' variance (None: noiseless) for ``m``
        actuators, ``n`` observation coordinates and the policy's range ``within``; without a
        slew of its own, ``slew_share`` of the range (a controller's setting); ``filterable``:
        whether the controller can filter the observations (a layout maps them to states).

        Raises
        ------
        ControllerError
            For a delay that is not a whole number in [0, :data:`MAX_DELAY`], a bound that is not
            finite, of the wrong length, crossed or outside ``within``, a slew that is not
            positive, or a noise that is not finite and >= 0 (or not filterable).
        """
        delay = self.action_delay
        if isinstance(delay, bool) or not isinstance(delay, numbers.Integral) or not 0 <= delay <= MAX_DELAY:
            raise ControllerError(
                f"the action delay must be a whole number of steps in [0, {MAX_DELAY}], got {delay!r}"
            )
        if (self.low is None) != (self.high is None):
            raise ControllerError("give the actuator range's low and high together")
        low, high = within if self.low is None else check_range(self.low, self.high, m, within, "actuator limits")
        slew = check_slew(self.slew, m)
        try:
            sd = np.broadcast_to(np.asarray(self.sensor_noise, float), (n,))
        except (TypeError, ValueError) as exc:
            raise ControllerError(f"the sensor noise must be one number or {n}, got {self.sensor_noise!r}") from exc
        if not (np.all(np.isfinite(sd)) and np.all(sd >= 0)):
            raise ControllerError(
                f"the sensor noise must be finite standard deviations >= 0, got {self.sensor_noise!r}"
            )
        var = sd**2
        if np.any(var > 0) and not filterable:
            raise ControllerError(
                "the state filter needs an observation that determines the state (a layout); "
                "give the filtered state with compute(obs, state=...)"
            )
        if slew is None and slew_share is not None:  # the configured share of the range
            slew = slew_share * (within[1] - within[0])
        limited = slew is not None or bool(np.any(np.asarray(low) > within[0]) or np.any(np.asarray(high) < within[1]))
        return (
            Actuators(np.array(low, float), np.array(high, float), slew, limited),
            int(delay),
            var.copy() if np.any(var > 0) else None,
        )


@dataclass(frozen=True, eq=False)
class Actuators:
    """The range and slew the robot's actuators apply to a command."""

    low: np.ndarray
    high: np.ndarray
    slew: np.ndarray | None
    limited: bool = False
    """Narrower than the policy's range or slew-limited (the prediction is not the reference)."""

    @property
    def rest(self) -> np.ndarray:
        """What the robot applies before its first action arrives: zero, within the range."""
        return np.clip(np.zeros_like(self.low), self.low, self.high)

    def safe(self, candidates: tuple[np.ndarray | None, ...], previous: np.ndarray | None) -> np.ndarray:
        """The first finite candidate (else the range's centre) through the range and slew."""
        for candidate in (*candidates, 0.5 * (self.low + self.high)):
            if candidate is not None and np.all(np.isfinite(candidate)):
                return self(np.asarray(candidate, float)[None], previous)[0]
        raise AssertionError("the range's centre is finite")  # pragma: no cover - limits are checked finite

    def one(self, command: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
        """What the actuators make of one command ``(m,)``: range, then slew."""
        return actuate(command, self.low, self.high, self.slew, previous)

    def __call__(self, commands: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
        """What the actuators make of a sequence of commands ``(k, m)``: range, then slew."""
        out = np.empty_like(commands)
        for j, command in enumerate(commands):
            out[j] = previous = self.one(command, previous)
        return out
