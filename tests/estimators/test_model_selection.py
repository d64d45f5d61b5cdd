"""The simpler models (the gears, and rivals of one quantity each) beside the full identification while it is young."""

from __future__ import annotations

import numpy as np
import pytest

from dimctrl.estimators.model_selection import SelectedIdentifier
from dimctrl.estimators.physics_id import PhysicsConfig, PhysicsIdentifier
from dimctrl.robot.physics import PhysicalModel, parameters_of
from dimctrl.robot.simulator import BatchSimulator

ENV = "InvertedDoublePendulum-v5"
QUANTITIES = ("actuator_gear", "joint_damping", "body_mass")
GEARS = PhysicsConfig(simpler=("actuator_gear",))


def _setup(change):
    """A fresh identifier for IDP, its predictor, and transitions of a real robot changed by ``change``."""
    nominal, real, predictor = (BatchSimulator(ENV) for _ in range(3))
    change(real.model)
    params = parameters_of(predictor.model, QUANTITIES, grouped=True)
    physical = PhysicalModel(predictor.model, params)
    rng = np.random.default_rng(0)
    weight = np.ones(nominal.state_dim)

    def learn(ident):
        x = np.concatenate([rng.normal(0, 0.1, 3), rng.normal(0, 0.5, 3)])
        a = rng.uniform(-1, 1, (1, 1))
        ident.observe(predictor, physical, x, a, real.step(x, a)[0], weight, nominal.step(x, a)[0])

    return params, learn


def _weak(model):
    model.actuator_gear[:, 0] *= 0.3


def test_a_weak_motor_is_placed_within_two_steps_by_the_gears_alone():
    params, learn = _setup(_weak)
    ident = SelectedIdentifier(params, GEARS)
    learn(ident)
    assert ident.selected == "simpler" and ident.trusted  # a gear is placed by one transition
    learn(ident)
    assert ident.selected == "simpler" and ident.trusted
    gear = [i for i, p in enumerate(params) if p.quantity == "actuator_gear"]
    assert abs(ident.used_scales[gear[0]] - 0.3) < 0.03
    assert np.all(np.delete(ident.used_scales, gear) == 1.0)  # the others nominal
    full = PhysicsIdentifier(params, PhysicsConfig())  # the full model alone, for comparison
    _, learn_full = _setup(_weak)
    for _ in range(2):
        learn_full(full)
    assert abs(full.scales[gear[0]] - 0.3) > 0.1  # its log-scale linearisation falls short


def test_damping_the_gears_cannot_explain_selects_the_full_model():
    def damped(model):
        model.dof_damping[:] *= 20.0

    params, learn = _setup(damped)
    ident = SelectedIdentifier(params, GEARS)
    for _ in range(8):
        learn(ident)
    damping = [i for i, p in enumerate(params) if p.quantity == "joint_damping"]
    assert ident.selected == "full" and ident.used_scales[damping[0]] > 5.0


RIVALS = PhysicsConfig(simpler=("actuator_gear",), rivals=("joint_damping",))


def _damped(model):
    model.dof_damping[:] *= 20.0


def test_one_transition_tells_damped_joints_from_a_weak_motor():
    # Each simpler model fits the first transition with its one scale; the one that fits it
    # best competes with the full model from the first step.
    damping = [1]  # QUANTITIES' grouped parameters: gear, damping, mass
    params, learn = _setup(_damped)
    assert [p.quantity for p in params] == list(QUANTITIES)
    ident = SelectedIdentifier(params, RIVALS)
    assert [index for index, _ in ident.candidates] == [[0], damping]
    learn(ident)
    assert ident.index == damping and ident.selected == "simpler" and ident.trusted
    assert ident.used_scales[1] > 5.0 and ident.used_scales[0] == 1.0  # the motor nominal
    gears_only = SelectedIdentifier(params, GEARS)  # without the rival: the damping read as a weaker motor
    _, learn_again = _setup(_damped)
    learn_again(gears_only)
    assert gears_only.index == [0] and gears_only.used_scales[1] == 1.0
    params, learn = _setup(_weak)
    ident = SelectedIdentifier(params, RIVALS)
    learn(ident)
    assert ident.lead == 0 and ident.index == [0] and abs(ident.used_scales[0] - 0.3) < 0.03


def test_after_their_steps_only_the_leading_simpler_model_goes_on():
    params, learn = _setup(_damped)
    ident = SelectedIdentifier(
        params, PhysicsConfig(simpler=("actuator_gear",), rivals=("joint_damping",), rival_steps=3)
    )
    for _ in range(3):
        learn(ident)
    assert ident.lead == 1 and not ident.rivals_compete
    gears, damping = (model for _, model in ident.candidates)
    assert gears.updates == damping.updates == 3
    for _ in range(2):
        learn(ident)
    assert gears.updates == 3 and damping.updates == 5 and ident.lead == 1  # the lead alone learns, and keeps it
    with pytest.raises(ValueError, match="rival_steps"):
        PhysicsConfig(rival_steps=-1)


def test_the_rivals_state_round_trips_and_a_state_that_does_not_fit_is_refused():
    params, learn = _setup(_damped)
    ident = SelectedIdentifier(params, RIVALS)
    for _ in range(2):
        learn(ident)
    saved = ident.state_dict()
    assert saved["lead"] == 1 and len(saved["rivals"]) == 1
    other = SelectedIdentifier(params, RIVALS)
    other.load_state_dict(saved)
    assert other.lead == 1 and other.selected == ident.selected
    np.testing.assert_allclose(other.used_scales, ident.used_scales, rtol=1e-12)  # kept as log-scales
    with pytest.raises(ValueError, match="rivals"):
        other.load_state_dict({**saved, "rivals": saved["rivals"] * 2})
    with pytest.raises(ValueError, match="lead"):
        other.load_state_dict({**saved, "lead": 2})
    np.testing.assert_allclose(other.used_scales, ident.used_scales, rtol=1e-12)  # nothing changed by a refusal
    older = {k: v for k, v in saved.items() if k not in ("rivals", "lead")}  # saved before the rivals
    other.load_state_dict(older)
    assert other.lead == 0 and other.candidates[1][1].updates == 0
    with pytest.raises(ValueError, match="rivals"):
        PhysicsConfig(rivals=("motor",))


def test_the_selection_ends_after_its_steps_and_its_state_round_trips():
    params, learn = _setup(_weak)
    ident = SelectedIdentifier(params, PhysicsConfig(simpler=("actuator_gear",), simpler_steps=5))
    for _ in range(5):
        learn(ident)
    assert ident.active is False
    learn(ident)
    assert ident.selected == "full"
    saved = ident.state_dict()
    other = SelectedIdentifier(params, PhysicsConfig(simpler=("actuator_gear",), simpler_steps=5))
    other.load_state_dict(saved)
    np.testing.assert_array_equal(other.used_scales, ident.used_scales)
    assert other.selected == "full" and other.simpler.updates == ident.simpler.updates
    with pytest.raises(ValueError, match="selected"):
        other.load_state_dict({**saved, "selected": "both"})
    older = {k: v for k, v in saved.items() if k not in ("simpler", "selected")}  # a state from before
    other.load_state_dict(older)
    assert other.selected == "full" and other.simpler.updates == 0


def test_by_default_the_selection_goes_on_and_keeps_the_gears_where_they_alone_changed():
    params, learn = _setup(_weak)
    ident = SelectedIdentifier(params, GEARS)  # simpler_steps=None
    for _ in range(120):  # past the 100 updates the selection used to end after
        learn(ident)
    assert ident.active and ident.simpler is not None and ident.simpler.updates == 120
    assert ident.selected == "simpler"  # the full model's extra parameters predict no better
    gear = next(i for i, p in enumerate(params) if p.quantity == "actuator_gear")
    assert abs(ident.used_scales[gear] - 0.3) < 0.03


def test_no_simpler_model_where_it_would_be_the_full_one():
    params = parameters_of(BatchSimulator(ENV).model, ("actuator_gear",))
    ident = SelectedIdentifier(params, GEARS)
    assert ident.simpler is None and ident.selected == "full"
    full = parameters_of(BatchSimulator(ENV).model, QUANTITIES, grouped=True)
    assert SelectedIdentifier(full, PhysicsConfig(simpler=())).simpler is None  # off where asked
    assert SelectedIdentifier(full, PhysicsConfig()).simpler is not None  # the gears, by default
    with pytest.raises(ValueError, match="simpler"):
        PhysicsConfig(simpler=("motor",))


def test_a_restart_drops_what_the_gears_learned_and_keeps_the_full_model():
    params, learn = _setup(_weak)
    ident = SelectedIdentifier(params, GEARS)
    for _ in range(3):
        learn(ident)
    full = ident.full.state_dict()
    ident.restart_simpler()  # as where the action delay in use moved
    assert ident.simpler is not None and ident.simpler.updates == 0 and not ident.simpler.trusted
    np.testing.assert_array_equal(ident.full.state_dict()["log_scale"], full["log_scale"])
    learn(ident)  # one transition places the gear again
    assert ident.simpler.updates == 1 and ident.simpler.trusted and abs(ident.simpler.scales[0] - 0.3) < 0.03


def _changing(config, seed):
    """An identifier for IDP on ``config``, and a step of learning from a robot of 0.3x or 2x motor."""
    nominal, weak, strong, predictor = (BatchSimulator(ENV) for _ in range(4))
    weak.model.actuator_gear[:, 0] *= 0.3
    strong.model.actuator_gear[:, 0] *= 2.0
    params = parameters_of(predictor.model, QUANTITIES, grouped=True)
    physical = PhysicalModel(predictor.model, params)
    ident = SelectedIdentifier(params, config)
    rng = np.random.default_rng(seed)
    weight = np.ones(nominal.state_dim)

    def learn(real):
        x = np.concatenate([rng.normal(0, 0.1, 3), rng.normal(0, 0.5, 3)])
        a = rng.uniform(-1, 1, (1, 1))
        ident.observe(predictor, physical, x, a, real.step(x, a)[0], weight, nominal.step(x, a)[0])

    return ident, params, learn, weak, strong


def test_a_detected_change_makes_the_full_model_young_again_and_the_gears_compete_from_no_data():
    config = PhysicsConfig(simpler=("actuator_gear",), simpler_steps=5, change_ratio=10.0)
    ident, params, learn, weak, strong = _changing(config, 0)
    for _ in range(40):
        learn(weak)
    assert not ident.active and ident.selected == "full" and ident.changes == 0
    learn(strong)  # the motor is 2x now, nearly seven times the estimate
    assert ident.changes == 1 and ident.young_from == ident.full.updates and ident.active
    assert ident.simpler.updates == 0  # what the gears learned of the weak motor dropped
    learn(strong)  # one transition places the gear
    assert ident.selected == "simpler" and abs(ident.used_scales[0] - 2.0) < 0.1
    saved = ident.state_dict()
    other = SelectedIdentifier(params, config)
    other.load_state_dict(saved)
    assert other.young_from == ident.young_from and other.active
    with pytest.raises(ValueError, match="young_from"):
        other.load_state_dict({**saved, "young_from": saved["updates"] + 1})
    for _ in range(5):
        learn(strong)
    assert not ident.active and ident.selected == "full"  # the selection ends again after its steps


def test_a_change_undone_at_the_next_start_leaves_the_full_model_as_it_was_before_it():
    config = PhysicsConfig(simpler=("actuator_gear",), simpler_steps=5, change_ratio=10.0, revert_changes=True)
    ident, _, learn, weak, strong = _changing(config, 1)
    for _ in range(40):
        learn(weak)
    settled = ident.used_scales.copy()
    learn(strong)
    learn(strong)
    assert ident.changes == 1 and ident.selected == "simpler"  # within the episode: the gears rule again
    assert ident.begin_episode()  # the next episode: back to the estimate from before the change
    assert ident.young_from == 0 and not ident.active and ident.selected == "full"
    np.testing.assert_allclose(ident.used_scales, settled)


def test_the_twin_halves_started_ahead_identify_as_each_model_in_turn(monkeypatch):
    # With a twin, every learning model's twin half is started at once (the helper steps the full
    # model's half while this thread still works on the gears model's); each MjData steps the
    # same probes in the same order as when each model splits its probes in its own turn, so
    # the estimates are the same to the bit.
    from concurrent.futures import ThreadPoolExecutor

    from dimctrl.estimators.physics_id import ProbeTwin

    real, nominal = BatchSimulator(ENV), BatchSimulator(ENV)
    real.model.actuator_gear[:, 0] *= 0.4
    runs = []
    with ThreadPoolExecutor(1) as pool:
        for mode in ("in turn", "ahead"):
            if mode == "in turn":  # no half started ahead: each model's observe splits its own
                monkeypatch.setattr(PhysicsIdentifier, "start_twin_half", lambda *args, **kwargs: None)
            else:
                monkeypatch.undo()
            predictor, twin_sim = BatchSimulator(ENV), BatchSimulator(ENV)
            params = parameters_of(predictor.model, QUANTITIES, grouped=True)
            physical = PhysicalModel(predictor.model, params)
            twin = ProbeTwin(twin_sim, PhysicalModel(twin_sim.model, params), executor=pool)
            ident = SelectedIdentifier(params, PhysicsConfig(simpler=("actuator_gear",), rivals=("joint_damping",)))
            rng = np.random.default_rng(1)
            for _ in range(40):
                x = np.concatenate([rng.normal(0, 0.1, 3), rng.normal(0, 0.5, 3)])
                a = rng.uniform(-1, 1, (1, 1))
                nxt, nominal_next = real.step(x, a)[0], nominal.step(x, a)[0]
                ident.observe(predictor, physical, x, a, nxt, np.ones(6), nominal_next, twin=twin)
            runs.append((ident.full.scales, [m.scales for _, m in ident.candidates], ident.selected))
    assert len(runs[0][1]) == 2 and not np.allclose(runs[0][0], 1.0)  # the gears, damping's rival, the full model
    np.testing.assert_array_equal(runs[1][0], runs[0][0])
    for ours, theirs in zip(runs[1][1], runs[0][1], strict=True):
        np.testing.assert_array_equal(ours, theirs)
    assert runs[1][2] == runs[0][2]
