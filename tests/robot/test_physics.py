import numpy as np
import pytest

from dimctrl.estimators.physics_id import PhysicsConfig
from dimctrl.robot import Robot
from dimctrl.robot.physics import PhysicalModel, parameters_of


def _values(model):
    return (model.actuator_gear[:, 0].copy(), model.dof_damping.copy(), model.body_mass.copy(),
            model.body_inertia.copy(), model.dof_armature.copy())  # fmt: skip


def test_apply_writes_nominal_values_times_scales_whatever_was_written_before():
    robot = Robot.from_env_id("InvertedDoublePendulum-v5")
    model = robot.model
    params = parameters_of(model, ("actuator_gear", "joint_damping", "body_mass", "joint_armature"), grouped=True,
                           additive=("joint_armature",))  # fmt: skip
    names = [p.quantity for p in params]
    assert sorted(names) == ["actuator_gear", "body_mass", "joint_armature", "joint_damping"]
    gear, damping, mass, inertia, armature = _values(model)
    physical = PhysicalModel(model, params)
    rng = np.random.default_rng(0)
    for scales in [rng.uniform(0.5, 2.0, len(params)) for _ in range(6)] + [np.ones(len(params))]:
        # one scale moved at a time (as the identification's probes do), then all of them
        for k in range(len(params)):
            probe = np.ones(len(params))
            probe[k] = 1.5
            physical.apply(probe)
        physical.apply(scales)
        physical.apply(scales)  # again: nothing to write
        by = dict(zip(names, scales, strict=True))
        np.testing.assert_array_equal(model.actuator_gear[:, 0], gear * by["actuator_gear"])
        np.testing.assert_array_equal(model.dof_damping, damping * by["joint_damping"])
        moved = list(params[names.index("body_mass")].rows)
        np.testing.assert_array_equal(model.body_mass[moved], mass[moved] * by["body_mass"])
        np.testing.assert_array_equal(model.body_inertia[moved], inertia[moved] * by["body_mass"])
        added = params[names.index("joint_armature")]
        rows = list(added.rows)
        expected = armature[rows] + np.asarray(added.reference) * max(by["joint_armature"] - 1.0, 0.0)
        np.testing.assert_array_equal(model.dof_armature[rows], expected)
    np.testing.assert_array_equal(model.actuator_gear[:, 0], gear)  # the last scales were the nominal ones


def test_apply_refuses_a_wrong_number_of_scales():
    model = Robot.from_env_id("InvertedPendulum-v5").model
    physical = PhysicalModel(model, parameters_of(model, ("actuator_gear", "joint_damping")))
    with pytest.raises(ValueError):
        physical.apply(np.ones(5))


def test_grouped_parameters_can_keep_one_quantity_per_element():
    model = Robot.from_env_id("Hopper-v5").model
    quantities = ("actuator_gear", "joint_damping", "body_mass")
    grouped = [p.name for p in parameters_of(model, quantities, grouped=True)]
    assert grouped == [
        "actuator_gear[#0]",
        "actuator_gear[#1]",
        "actuator_gear[#2]",
        "joint_damping[*]",
        "body_mass[*]",
    ]
    apart = parameters_of(model, quantities, grouped=True, apart=("body_mass",))
    bodies = [p for p in apart if p.quantity == "body_mass"]
    assert [p.name for p in bodies] == ["body_mass[torso]", "body_mass[thigh]", "body_mass[leg]", "body_mass[foot]"]
    assert sorted(r for p in bodies for r in p.rows) == sorted(parameters_of(model, quantities, grouped=True)[-1].rows)
    assert [p.name for p in apart if p.quantity == "joint_damping"] == ["joint_damping[*]"]


def test_friction_loss_is_added_where_an_actuator_drives_the_joint():
    # Reacher's two arm joints are driven (gear 200, controls in [-1, 1]); the target's slides are not.
    model = Robot.from_env_id("Reacher-v5").model
    params = parameters_of(model, ("joint_frictionloss",), grouped=False, additive=("joint_frictionloss",))
    assert [(p.name, p.rows, p.reference) for p in params] == [
        ("joint_frictionloss+[joint0]", (0,), (20.0,)),
        ("joint_frictionloss+[joint1]", (1,), (20.0,)),
    ]
    physical = PhysicalModel(model, params)
    physical.apply(np.array([2.0, 0.5]))  # a tenth of the peak torque added per unit above 1, none below
    np.testing.assert_array_equal(model.dof_frictionloss, [20.0, 0.0, 0.0, 0.0])
    physical.apply(np.ones(2))
    np.testing.assert_array_equal(model.dof_frictionloss, 0.0)
    assert parameters_of(model, ("joint_frictionloss",)) == []  # without additive: nothing to scale


def test_added_armature_goes_where_an_actuator_moves_the_joint_and_apart_with_a_plus():
    idp = Robot.from_env_id("InvertedDoublePendulum-v5").model
    grouped = parameters_of(idp, ("joint_armature",), grouped=True, additive=("joint_armature",))
    assert [p.name for p in grouped] == ["joint_armature+[*]"]
    apart = parameters_of(idp, ("joint_armature",), grouped=True, additive=("joint_armature",),
                          apart=("joint_armature+",))  # fmt: skip
    assert [p.name for p in apart] == ["joint_armature+[slider]", "joint_armature+[hinge]", "joint_armature+[hinge2]"]
    # Reacher's arm has armature (scaled, grouped); its target's slides have none, but no actuator moves them.
    reacher = Robot.from_env_id("Reacher-v5").model
    params = parameters_of(reacher, ("joint_armature",), grouped=True, additive=("joint_armature",),
                           apart=("joint_armature+",))  # fmt: skip
    assert [p.name for p in params] == ["joint_armature[*]"]
    assert PhysicsConfig(apart=("joint_armature+",)).apart == ("joint_armature+",)
    with pytest.raises(ValueError, match="apart"):
        PhysicsConfig(apart=("body_mass+",))


def test_an_arm_s_motors_turn_hinges_and_a_cart_s_does_not():
    from dimctrl.robot.physics import drives_hinges
    from dimctrl.robot.simulator import BatchSimulator

    assert drives_hinges(BatchSimulator("Reacher-v5").model) and drives_hinges(BatchSimulator("Hopper-v5").model)
    assert not drives_hinges(BatchSimulator("InvertedDoublePendulum-v5").model)  # the cart's slide joint
    assert not drives_hinges(BatchSimulator("InvertedPendulum-v5").model)
