"""What one control step of the horizon residual hands to the next, and what it reports."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class ResidualState:
    """What one control step hands to the next (everything else is recomputed)."""

    last_state: np.ndarray | None = None
    """The simulator state of the last observation."""
    last_action: np.ndarray | None = None
    """The latest action sent (absolute): the one the robot applies just before the next."""
    applied: np.ndarray | None = None
    """The action the robot applied during the last step (with a delay, one sent earlier)."""
    pending: list[np.ndarray] = field(default_factory=list)
    """Actions sent but not yet applied (as many as the robot's action delay), oldest first."""
    open_loop_jacobian: np.ndarray | None = None
    """The predictor's state Jacobian at the last step, without the policy's feedback (the
    Kalman filter's)."""
    expected: np.ndarray | None = None
    """The nominal closed loop's next state planned at the last step (the reference's first)."""
    input_gain: np.ndarray | None = None
    """``feedforward="input-matrix"``: the robot's input gain per actuator from the last step's linearisation
    (None before one: 1)."""
    policy_output: np.ndarray | None = None
    """An incremental policy's last output, its previous action at this step (None: its rest)."""
    sent: list[np.ndarray] = field(default_factory=list)
    """The actions sent this episode, the latest last (as many as the delay identification
    looks back)."""
    predicted_last: bool = False
    """``last_state`` is the prediction put in the place of a measurement the innovation gate
    refused (nothing learns from the step out of it)."""
    steps: int = 0

    def saved(self) -> dict[str, Any]:
        """The actions in flight and the last one sent (:meth:`restore` takes them back)."""
        last = None if self.last_action is None else self.last_action.tolist()
        return {"pending": [a.tolist() for a in self.pending], "last_action": last}

    def restore(self, saved: Any, m: int, within: tuple[np.ndarray, np.ndarray], delay: int) -> None:
        """The actions in flight and the last one sent from a saved state (as many as ``delay``).

        Raises
        ------
        ControllerError
            For actions of the wrong size, non-finite or outside ``within``.
        """
        from dimctrl.errors import ControllerError

        pending, last = saved.get("pending"), saved.get("last_action")
        actions = [np.asarray(a, float) for a in (pending or [])] + ([] if last is None else [np.asarray(last, float)])
        for a in actions:
            if a.shape != (m,) or not np.all(np.isfinite(a)) or np.any(a < within[0]) or np.any(a > within[1]):
                raise ControllerError(
                    f"identification state refused: an action in flight {a!r} is not {m} numbers in range"
                )
        if pending is not None:
            self.pending = [np.asarray(a, float) for a in pending]
            self.hold(delay, np.clip(np.zeros(m), *within))
        if last is not None:
            self.last_action = np.asarray(last, float)

    def retime(self, delay: int, rest: np.ndarray) -> None:
        """The actions in flight and the one applied during the last step as a robot with an
        action delay of ``delay`` steps has them, from the actions sent (``rest`` before the
        first)."""
        padded = [rest] * max(delay + 1 - len(self.sent), 0) + self.sent
        self.pending = padded[len(padded) - delay :] if delay else []
        self.applied = padded[-1 - delay]

    def hold(self, delay: int, rest: np.ndarray) -> None:
        """As many actions in flight as ``delay``: the newest kept, ``rest`` added in front."""
        pending = [rest] * max(delay - len(self.pending), 0) + self.pending
        self.pending = pending[len(pending) - delay :]


@dataclass(frozen=True)
class ResidualDiagnostics:
    """The last ``compute()`` call."""

    residual: np.ndarray
    """The residual applied, ``clip(pi + u_0) - pi``."""
    gain: np.ndarray
    """The identified actuator gains."""
    tracking_error: float
    """How far the robot's last step went from the nominal closed loop's: the RMS, in typical
    one-step changes, of the measured state minus the reference's first step planned at the
    last call (0 at an episode's first step and with an action delay). The horizon residual departs from that step
    where doing so brings the horizon back onto the reference, so this is not what it
    minimises; it compares with the one-step controller's tracking error."""
    solver: str
    status: str
    """What gave the residual: the solver's status (``solved``, or OSQP's reason where it fell
    back, :attr:`~dimctrl.controllers.config.ResidualConfig.fallback`; ``lqr`` for the LQR
    plan), ``reused`` (the last plan's next residual,
    :attr:`~dimctrl.controllers.config.ResidualConfig.replan`), ``off`` (modes none and gain),
    ``cautious`` (an episode's first action), ``gain`` / ``supervised`` (the gain correction),
    ``singular`` or ``non-finite`` (no residual)."""
    fallback: bool
    """True when the MPC did not report solved and its fallback acted (the LQR plan, or no
    residual: :attr:`~dimctrl.controllers.config.ResidualConfig.fallback`)."""
    clipped: bool
    """True when the actuator range cut the residual."""
    timings_us: dict[str, float]
    """Microseconds spent in identification, rollouts (reference and prediction), jacobians,
    solve, and in total."""
    gated: bool = False
    """True when the identification's innovation gate refused the measurement (a sensor
    glitch, :attr:`PhysicsConfig.gate`): the controller acted on the state predicted from the
    last step instead, and nothing learned from it."""
    weight: float = 1.0
    """The supervisor's weight of the residual (1: full; 0: the plain gain correction)."""
    supervisor_reason: str = ""
    """Why the supervisor faded the residual out (empty while it acts)."""


def timings_us(times: list[float]) -> dict[str, float]:
    """Microseconds of each part of one step from its ``perf_counter`` marks (start, then the
    end of identification, rollouts, jacobians and solve; a step without a horizon has only
    the first two), and in total until now."""
    times = times + [times[-1]] * (5 - len(times))
    names = ("identification", "rollouts", "jacobians", "solve")
    timings = {k: (times[i + 1] - times[i]) * 1e6 for i, k in enumerate(names)}
    timings["total"] = (time.perf_counter() - times[0]) * 1e6
    return timings
