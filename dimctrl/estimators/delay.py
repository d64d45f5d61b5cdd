r"""Online identification of the robot's action delay: a bank of one-step predictors.

A robot that applies each action :math:`d` control steps after it was sent moves from
:math:`x_{k-1}` to :math:`x_k` under the action sent at :math:`k-1-d` (the robot's rest before
the first one arrives, as a delayed robot holds at an episode's start). Every candidate delay
:math:`d \in \{0, \dots, D\}` predicts the action's effect
:math:`\Delta_d = W (f(x_{k-1}, a_{k-1-d}) - f(x_{k-1}, a_\mathrm{rest}))` and is judged by how
well that effect, times one gain :math:`0 \le g_d \le g_\max` (``max_gain``) fitted over a
window, explains the measured one :math:`r = W (x_k - f(x_{k-1}, a_\mathrm{rest}))`:

.. math::

    E_d = \min_{0 \le g \le g_\max} \; S^{rr} - 2 g S^{r\Delta}_d + g^2 S^{\Delta\Delta}_d
          + p\, S^{\Delta\Delta}_d (g - 1)^2, \quad
    S \leftarrow \lambda S + (\text{this step's products}),

the least-squares error left with the best gain, pulled towards 1 by ``gain_prior`` :math:`p`
(see its doc for why). The delay in use moves to the best candidate once its error is clearly below the one in use's
(``margin``).

Why a free gain: a robot whose action arrives late looks, in its first steps, like a robot
whose motor does nothing; judged by plain prediction error a weak motor (measured:
InvertedDoublePendulum at 0.3x, a fresh controller) was taken for a delayed one within a step
and the episode lost, while with the gain free a weak motor is explained by candidate 0 and
only a delay by a later one. Candidates differ only where the actions sent differ from step to
step, so a constant command never moves the estimate; nor does a step that the delay in use
explains but for a sliver (``explained``). A delay told by the robot's datasheet is the
starting point (a prior), not a requirement.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dimctrl.config import check_types


@dataclass(frozen=True)
class DelayConfig:
    """Settings of the action delay's identification."""

    enabled: bool = True
    """Identify the delay online (False: the robot's facts alone say it)."""
    max_delay: int = 4
    """The largest delay considered, in control steps."""
    memory: float = 0.9
    """Forgetting of each candidate's windowed error per step (about ``1 / (1 - memory)`` steps)."""
    margin: float = 0.5
    """Move to a candidate whose windowed error is below this share of the one in use."""
    min_steps: int = 1
    """Steps of evidence before the first move (per episode)."""
    gain_prior: float = 0.001
    """Pull of each candidate's gain towards 1, as a share of its effect's weight: with none, a
    robot whose action has not arrived yet looks like one whose motor does nothing, and a
    delay shows only once two different actions have arrived (one step later: on IDP at delay 1
    that step lost 2 of 3 episodes); with the pull it shows at the first step. A motor weaker
    than about 0.05x of nominal would be taken for a delay at its first step. Measured on IDP
    with the motor at 0.3x (fresh controllers, seeds 1100-1109): 0.02 moved the delay falsely on
    2 starts and lost one of them (4 of 10 held, 5 without the bank); 0.001 moved on the same 2
    for a step and held 5 of 10, as without the bank; unannounced delays were found alike."""

    max_gain: float = 5.0
    """Largest gain a candidate may claim (relative to the predictor in use): without a bound a
    candidate under which a small action arrived explains a large push's response with a huge
    gain. Measured on InvertedDoublePendulum with heavier poles (a fresh controller, seed 1,
    the cautious first action of 0.07): the next push of 1.0 was explained as the 0.07 arriving
    one step late with a gain of 30, the delay moved to 1, the gears were read under it at 7.95
    and the poles fell."""

    explained: float = 1e-3
    """No move while the delay in use leaves less than this share of the measured effect
    unexplained: the candidates are then ranked by what neither models. Measured on
    InvertedPendulum with an unannounced one-step delay (seeds 0-9, fresh controllers): the
    loop settled into a cycle of period 3, where delay 1 left 4e-4 of the effect and delay 4
    (a period later, the same actions but for a drift) 2e-4; the bank moved to 4 at step 760
    and the pendulum fell five steps later."""

    settle: int = 50
    """Steps of each episode in which every step is judged; after them only every ``every``-th
    (a delay that changes later is still followed, within tens of steps, at a sixth of the cost:
    the bank steps the simulator ``max_delay + 2`` times a call)."""
    every: int = 10
    """After ``settle`` steps, judge one step in this many."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.settle < 0 or self.every < 1:
            raise ValueError("config fields need settle >= 0 and every >= 1")
        if not self.max_gain > 0:
            raise ValueError(f"config field 'max_gain' must be positive, got {self.max_gain}")
        if self.max_delay < 0 or self.min_steps < 1 or not self.gain_prior >= 0 or not 0 <= self.explained < 1:
            raise ValueError(
                "config fields need max_delay >= 0, min_steps >= 1, gain_prior >= 0 and explained in [0, 1)"
            )
        if not (0 < self.memory < 1 and 0 < self.margin < 1):
            raise ValueError("config fields 'memory' and 'margin' must lie in (0, 1)")


class DelayEstimator:
    """The delay in use and the bank's evidence.

    Parameters
    ----------
    config : DelayConfig
        Settings.
    prior : int
        The delay to start from (the robot's facts).
    """

    def __init__(self, config: DelayConfig, prior: int = 0) -> None:
        self.config = config
        self.prior = int(prior)
        self.delay = self.prior
        self.moves = 0
        self._clear()

    def _clear(self) -> None:
        k = self.config.max_delay + 1
        self._s_rr, self._s_rd, self._s_dd = 0.0, np.zeros(k), np.zeros(k)
        self.errors = np.zeros(k)
        """Each candidate's windowed error with its best gain (this episode)."""
        self.steps = 0
        self.unsettled = False
        """Whether the last step judged left open that the action in use had not arrived yet:
        a candidate under which no action has reached the robot (more steps of delay than
        actions sent) explains the evidence about as well (within ``margin``) as the one in use,
        whose action is not the rest. In a delayed robot's first steps its motor seems to do
        nothing, and a gear learned from such a step reads near zero."""

    def reset(self, prior: int | None = None, keep: bool = True) -> None:
        """A new episode: the evidence starts again; the delay in use stays where it was
        identified (``keep``) or returns to the prior."""
        if prior is not None:
            self.prior = int(prior)
        self.delay = self.delay if keep else self.prior
        self._clear()

    def due(self, step: int) -> bool:
        """Whether the bank judges the episode's step ``step`` (every one of the first
        ``settle``, then one in ``every``)."""
        cfg = self.config
        return cfg.enabled and (step < cfg.settle or step % cfg.every == 0)

    def candidates(self, sent: list[np.ndarray], rest: np.ndarray) -> np.ndarray:
        """``(D + 1, m)``: the action each candidate delay says the robot applied during the last
        step, from the actions ``sent`` so far (oldest first; the last is the one sent at the last
        step)."""
        return np.stack([sent[-1 - d] if d < len(sent) else rest for d in range(self.config.max_delay + 1)])

    def observe(
        self, last_state: np.ndarray, x: np.ndarray, sent: list[np.ndarray], rest: np.ndarray,
        step: Callable[[np.ndarray, np.ndarray], np.ndarray], weight: np.ndarray,
    ) -> bool:  # fmt: skip
        """Judge every candidate on the step from ``last_state`` to the measured ``x``; returns
        whether the delay in use moved.

        Parameters
        ----------
        last_state, x : ndarray
            ``(nx,)`` the states before and after the step.
        sent : list of ndarray
            The actions sent so far this episode (the last ``max_delay + 1`` suffice).
        rest : ndarray
            What the robot applies before the first action reaches it.
        step : callable
            ``step(states (K, nx), actions (K, m)) -> (K, nx)``: the predictor.
        weight : ndarray
            ``(nx,)`` weights of the error (inverse typical one-step changes).
        """
        cfg = self.config
        self.unsettled = False
        if not cfg.enabled:
            return False
        actions = np.vstack([rest[None], self.candidates(sent, rest)])
        predicted = step(np.repeat(last_state[None], len(actions), 0), actions)
        effect = weight * (predicted[1:] - predicted[0])
        measured = weight * (x - predicted[0])
        if not (np.isfinite(effect).all() and np.isfinite(measured).all()):
            return False
        lam = cfg.memory
        self._s_rr = lam * self._s_rr + float(measured @ measured)
        self._s_rd = lam * self._s_rd + effect @ measured
        self._s_dd = lam * self._s_dd + (effect**2).sum(axis=1)
        # The gain's least squares with a pull to 1 of gain_prior times the effect's own weight:
        # min_g S_rr - 2 g S_rd + g^2 S_dd + p S_dd (g - 1)^2, over 0 <= g <= max_gain (the
        # error is a parabola in g, so the clipped optimum is the bounded one).
        p, dd = cfg.gain_prior, self._s_dd
        g = np.minimum(np.maximum((self._s_rd + p * dd) / np.maximum((1 + p) * dd, 1e-300), 0.0), cfg.max_gain)
        self.errors = np.maximum(self._s_rr - 2 * g * self._s_rd + g**2 * dd + p * dd * (g - 1) ** 2, 0.0)
        self.steps += 1
        best = int(np.argmin(self.errors))
        d = self.delay
        clearly = self.errors[best] < cfg.margin * self.errors[d]
        unexplained = self.errors[d] > cfg.explained * self._s_rr  # the one in use leaves more than a sliver
        moved = best != d and self.steps >= cfg.min_steps and bool(clearly and unexplained)
        if moved:
            self.delay = best
            self.moves += 1
        self._judge_arrival(len(sent), actions[1:], rest)
        return moved

    def _judge_arrival(self, sent: int, candidates: np.ndarray, rest: np.ndarray) -> None:
        """:attr:`unsettled` for this step, ``sent`` actions sent so far and each candidate's
        applied action."""
        d, errors = self.delay, self.errors
        if d >= sent or np.array_equal(candidates[d], rest):
            return  # the action in use is the rest itself
        # The candidates from ``sent`` on say nothing has arrived (none once every one's has).
        self.unsettled = bool((errors[d] >= self.config.margin * errors[sent:]).any())

    def state_dict(self) -> dict[str, int]:
        """The delay identified (the evidence is per episode)."""
        return {"delay": self.delay}
