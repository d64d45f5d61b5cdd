r"""Physical models of a young robot side by side: :class:`SelectedIdentifier`.

In its first steps the full identification (gears, damping, armature, masses, friction) has
more parameters than the data can tell apart: on InvertedDoublePendulum a uniform scale of
the masses leaves the poles' swinging as it is (gravity and inertia scale alike) and changes
the cart only through force over mass, so a cart motor at 0.3x was identified as a motor at
0.6x with masses 1.6x heavier and a damping that jumped between its bounds, and a fresh
controller lost the pendulum within 12-16 steps on 3 of 10 starts (seeds 1100-1109).

A simpler model, the gears alone (:attr:`PhysicsConfig.simpler`, the other parameters at
their nominal values), is identified beside it from the same steps, and the predictor uses
a trusted model over one that is not (whose prediction is the nominal robot's), and between
two trusted ones the one whose errors over the trust window, each step judged before
learning from it, are smaller: the simpler one unless the full one's are below
``simpler_ratio`` times its own. A
prequential model selection: a model with parameters the data cannot pin predicts its next
step worse, so the data must earn the full model its place, and keeps earning it: by default
the selection goes on for as long as the identification runs (``simpler_steps=None``); with a
number it ends after the full model's first that many updates and the full model is used alone.

Rivals (:attr:`PhysicsConfig.rivals`): further simpler models of one quantity each, the
damping alone or the added armature alone, identified beside the gears alike. The simpler
model that competes with the full one is the trusted one whose errors over its window, its
first step at its fit, are the smallest. From one transition the gears read 20x damping on
InvertedDoublePendulum as a motor at 0.92x, the damping alone as 12x.
"""

from __future__ import annotations

import functools
from concurrent.futures import Future
from dataclasses import replace
from typing import Any

import numpy as np

from dimctrl.estimators.physics_id import PhysicsConfig, PhysicsIdentifier, ProbeTwin
from dimctrl.robot.physics import Parameter


def _expand(scales: np.ndarray, index: list[int], p: int) -> np.ndarray:
    """Scales of ``p`` parameters: ``scales`` at ``index``, nominal (1) elsewhere."""
    full = np.ones(p)
    full[index] = scales
    return full


class _Subset:
    """A physical model that writes the scales of some parameters, the others nominal."""

    def __init__(self, physical: Any, index: list[int], p: int) -> None:
        self.physical, self.index, self.p = physical, index, p

    def apply(self, scales: np.ndarray) -> None:
        self.physical.apply(_expand(scales, self.index, self.p))


class SelectedIdentifier:
    """The full identification and, while it is young, simpler ones beside it.

    Parameters
    ----------
    parameters : list of Parameter
        The full model's parameters.
    config : PhysicsConfig
        The identifications' settings and the selection's (``simpler``, ``rivals``,
        ``simpler_ratio``, ``simpler_steps``).
    fast_probes : bool
        As for :class:`~dimctrl.estimators.physics_id.PhysicsIdentifier`.
    """

    def __init__(self, parameters: list[Parameter], config: PhysicsConfig, fast_probes: bool = False) -> None:
        self.config = config
        self.full = PhysicsIdentifier(parameters, config, fast_probes)
        # The gears in linear scale: the step is affine in a gear, so one transition places
        # it; a log-scale's linearisation falls short (0.3 read as 0.5 from the nominal 1),
        # and the normal equations keep that short first reading for a hundred steps and more.
        memory = config.forgetting if config.simpler_forgetting is None else config.simpler_forgetting
        own = replace(config, prior_weight=config.simpler_prior, forgetting=memory)
        self.candidates: list[tuple[list[int], PhysicsIdentifier]] = []
        """The simpler models: the parameters each scales and its identification."""
        kinds = (config.simpler, *((q,) for q in config.rivals or ())) if config.simpler else ()
        for quantities in kinds:
            index = [i for i, p in enumerate(parameters) if p.quantity in quantities]
            # another model than the full one and than those before
            if 0 < len(index) < len(parameters) and all(index != other for other, _ in self.candidates):
                model = PhysicsIdentifier([parameters[i] for i in index], own, fast_probes, linear=True)
                self.candidates.append((index, model))
        self.lead = 0
        """Which simpler model competes with the full one (see :meth:`_leading`)."""
        self.selected = "simpler" if self.candidates else "full"
        """Which model the predictor uses: ``simpler`` or ``full``."""
        self.young_from = 0
        """The full model's update count at its last detected change (0: none): it is young
        again from there, and the simpler model competes again from no data."""
        self._young_before: int | None = None  # young_from before this episode's first change

    @property
    def simpler(self) -> PhysicsIdentifier | None:
        """The simpler model that competes with the full one (None: none does)."""
        return self.candidates[self.lead][1] if self.candidates else None

    @property
    def index(self) -> list[int]:
        """The parameters the competing simpler model scales."""
        return self.candidates[self.lead][0] if self.candidates else []

    # -- the full model's face ---------------------------------------------------------------

    @property
    def parameters(self) -> list[Parameter]:
        return self.full.parameters

    @property
    def p(self) -> int:
        return self.full.p

    @property
    def last_rejected(self) -> bool:
        return self.full.last_rejected

    @property
    def rejected(self) -> int:
        return self.full.rejected

    @property
    def changes(self) -> int:
        return self.full.changes

    @property
    def updates(self) -> int:
        return self.full.updates

    @property
    def log_scale(self) -> np.ndarray:
        return self.full.log_scale

    @property
    def active(self) -> bool:
        """Whether the simpler model still competes: always (``simpler_steps=None``), or over the
        full model's first ``simpler_steps`` updates, and as many after each change it detects."""
        steps = self.config.simpler_steps
        return self.simpler is not None and (steps is None or self.full.updates - self.young_from < steps)

    @property
    def rivals_compete(self) -> bool:
        """Whether the simpler models all learn and compete for the lead: over the full model's
        first ``rival_steps`` updates, and as many after each change it detects (then the
        leading one alone goes on)."""
        return self.full.updates - self.young_from < self.config.rival_steps

    def _chosen(self) -> tuple[PhysicsIdentifier, bool]:
        if self.selected == "simpler" and self.simpler is not None:
            return self.simpler, True
        return self.full, False

    def _as_full(self, scales: np.ndarray, simpler: bool) -> np.ndarray:
        return _expand(scales, self.index, self.p) if simpler else scales

    @property
    def scales(self) -> np.ndarray:
        """The selected model's estimate, as scales of every parameter."""
        chosen, simpler = self._chosen()
        return self._as_full(chosen.scales, simpler)

    @property
    def used_scales(self) -> np.ndarray:
        """What the predictor uses: the selected model's estimate while trusted, else nominal."""
        chosen, simpler = self._chosen()
        return self._as_full(chosen.used_scales, simpler)

    @property
    def trusted(self) -> bool:
        return self._chosen()[0].trusted

    # -- learning --------------------------------------------------------------------------

    def observe(
        self, sim: Any, physical: Any, x: np.ndarray, a: np.ndarray, x_next: np.ndarray,
        weight: np.ndarray, nominal_next: np.ndarray | Future[np.ndarray], learn: bool = True,
        measured: np.ndarray | None = None, twin: ProbeTwin | None = None, judged: np.ndarray | None = None,
    ) -> None:  # fmt: skip
        """Both models learn from one real transition (see :meth:`PhysicsIdentifier.observe`,
        ``twin`` and ``judged`` too, the full model's); then the selection, and ``physical`` is
        left at :attr:`used_scales`."""
        active, rivals = self.active, self.rivals_compete
        turns: list[tuple[PhysicsIdentifier, Any, ProbeTwin | None]] = []  # who learns, in order
        if active:
            for k, (index, model) in enumerate(self.candidates):
                if rivals or k == self.lead:
                    subset = functools.partial(_Subset, index=index, p=self.p)
                    turns.append((model, subset(physical), None if twin is None else twin.subset(subset)))
        turns.append((self.full, physical, twin))
        # Every twin half started at once, in this order: the twin steps the next model's half
        # while this thread still works on the model before (the same steps on each MjData).
        ahead: list[Future[np.ndarray] | None] = []
        changes = self.full.changes
        try:
            if len(turns) > 1:
                ahead = [model.start_twin_half(sim, x, a, its_twin, learn) for model, _, its_twin in turns]
            for k, (model, its_physical, its_twin) in enumerate(turns):
                started = ahead[k] if ahead else None
                its_judged = judged if model is self.full else None
                model.observe(
                    sim, its_physical, x, a, x_next, weight, nominal_next, learn, measured, its_twin, started,
                    its_judged,
                )  # fmt: skip
        finally:  # the twin's MjData is free again only once every half has ended
            for started in ahead:
                if started is not None:
                    started.result()
        if self.full.changes != changes and self.simpler is not None:
            # A changed robot: the full model restarts from few data, which placed damping at its
            # bound from two transitions (InvertedDoublePendulum, poles and motor randomised per
            # episode); the gears alone place the motor from one.
            if self._young_before is None:
                self._young_before = self.young_from
            self.young_from = self.full.updates
            self._reset_candidates()
            active = True
        self._choose(active)
        if self.simpler is not None:  # the full model's observe applied its own scales already
            physical.apply(self.used_scales)

    def judge(
        self, sim: Any, physical: Any, x: np.ndarray, a: np.ndarray, x_next: np.ndarray, weight: np.ndarray,
        nominal_next: np.ndarray,
    ) -> np.ndarray:  # fmt: skip
        """The full model's innovation gate alone, ahead of :meth:`observe` (given the returned
        step as ``judged``): see :meth:`PhysicsIdentifier.judge`; ``physical`` is left at
        :attr:`used_scales`."""
        if self.simpler is None:
            return self.full.judge(sim, physical, x, a, x_next, weight, nominal_next)
        at_estimate = self.full.judge(sim, physical, x, a, x_next, weight, nominal_next, restore=False)
        physical.apply(self.used_scales)  # the selection's, once
        return at_estimate

    def _reset_candidates(self) -> None:
        for _, model in self.candidates:
            model.reset()
        self.lead = 0

    def _choose(self, active: bool) -> None:
        """The simpler model that competes (:meth:`_leading`) and the model the predictor uses."""
        if active and self.simpler is not None:
            self.lead = self._leading() if self.rivals_compete else self.lead
            self.selected = self._select(self.candidates[self.lead][1])
        else:
            self.selected = "full"

    def _leading(self) -> int:
        """Among the trusted simpler models, the one whose errors over its trust window are the
        smallest, its first step counted at its fit (:attr:`PhysicsIdentifier.trust_error`; one
        transition tells a weak motor from damped joints: each model fits it with its one quantity);
        the first (the gears) where none is trusted."""
        trusted = [(model.trust_error, k) for k, (_, model) in enumerate(self.candidates) if model.trusted]
        return min(trusted)[1] if trusted else 0

    def _select(self, simpler: PhysicsIdentifier) -> str:
        """A trusted model over one that is not (the nominal parameters); between two trusted
        ones, the simpler unless the full one's windowed error is below ``simpler_ratio``
        times its own."""
        if self.full.trusted != simpler.trusted:
            return "full" if self.full.trusted else "simpler"
        full, simple = _windowed(self.full), _windowed(simpler)
        return "full" if full < self.config.simpler_ratio * simple else "simpler"

    def restart_simpler(self) -> None:
        """The simpler model without data, the full one kept: where the action delay in use
        moved, what it learned under the wrong delay (a delay read as a gear) is dropped, and
        one transition places it again."""
        self._reset_candidates()
        self._choose(self.active)

    def retire_simpler(self) -> None:
        """The full model alone from now on: with noisy sensors one transition is no basis for
        a gear (InvertedDoublePendulum with sensor noise 0.05: the state filter, whose model is
        the predictor, kept 0.92 of the raw velocity error with the gears model against 0.78
        without)."""
        self.candidates, self.lead, self.selected = [], 0, "full"

    def begin_episode(self) -> bool:
        """A new episode (see :meth:`PhysicsIdentifier.begin_episode`): the full model's revert,
        and with ``retrust`` both models' trust judged again on the new episode's steps."""
        changed = self.full.begin_episode()
        young_before, self._young_before = self._young_before, None
        if changed and young_before is not None and self.candidates:
            # The full model as before the change: young as it was then, the gears from no data.
            self.young_from = young_before
            self._reset_candidates()
            self._choose(self.active)
        if self.candidates and self.config.retrust:
            for _, model in self.candidates:
                model.begin_episode()
            if self.active:
                self._choose(True)
        return changed

    def reset(self) -> None:
        """Back to the nominal robot; no data (the simpler model selected again)."""
        self.full.reset()
        self._reset_candidates()
        self.selected = "simpler" if self.candidates else "full"
        self.young_from, self._young_before = 0, None

    def state_dict(self) -> dict[str, Any]:
        """The full model's state, the first simpler one's (``simpler``), the other simpler
        ones' (``rivals``) and the selection (``lead``, ``selected``)."""
        states = [model.state_dict() for _, model in self.candidates]
        selection = {"selected": self.selected, "young_from": self.young_from, "lead": self.lead}
        return {**self.full.state_dict(), "simpler": states[0] if states else None, "rivals": states[1:], **selection}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (one without the simpler models' starts them afresh
        and selects the full model; one without ``rivals``, saved before them, starts those
        afresh).

        Raises
        ------
        ValueError
            As :meth:`PhysicsIdentifier.load_state_dict`, for an unknown selection, or for
            rivals or a lead that do not fit this identifier's simpler models.
        """
        selected = state.get("selected", "full")
        if selected not in ("full", "simpler"):
            raise ValueError(f"'selected' must be full or simpler, got {selected!r}")
        young_from = state.get("young_from", 0)
        if isinstance(young_from, bool) or not isinstance(young_from, int | np.integer):
            raise ValueError(f"'young_from' must be a count, got {young_from!r}")
        if not 0 <= young_from <= state.get("updates", young_from):
            raise ValueError(f"'young_from' must be within the full model's updates, got {young_from}")
        rivals, lead = state.get("rivals", []), state.get("lead", 0)
        if not isinstance(rivals, list) or (rivals and len(rivals) != len(self.candidates) - 1):
            raise ValueError(f"'rivals' must list the {max(len(self.candidates) - 1, 0)} other simpler models' states")
        count = max(len(self.candidates), 1)
        if isinstance(lead, bool) or not isinstance(lead, int | np.integer) or not 0 <= lead < count:
            raise ValueError(f"'lead' must index one of the {len(self.candidates)} simpler models, got {lead!r}")
        saved = ("simpler", "rivals", "lead", "selected", "young_from")
        self.full.load_state_dict({k: v for k, v in state.items() if k not in saved})
        self.young_from, self._young_before = int(young_from), None
        if not self.candidates:
            self.selected = "full"
            return
        self._reset_candidates()
        if state.get("simpler") is None:
            self.selected = "full"
            return
        for (_, model), saved_state in zip(self.candidates, [state["simpler"], *rivals], strict=False):
            model.load_state_dict(saved_state)
        self.lead, self.selected = int(lead) if rivals else 0, selected


def _windowed(ident: PhysicsIdentifier) -> float:
    """What the predictor would have erred with this model over the trust window: its
    estimate's errors while trusted, else the nominal parameters'."""
    return float(sum(e if ident.trusted else n for e, n in ident.window))
