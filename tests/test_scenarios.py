import dataclasses

import mujoco
import numpy as np
import pytest

from dimctrl.envs import make_env, mujoco_handles
from dimctrl.errors import ScenarioError, UnknownNameError
from dimctrl.scenarios import ModelPerturber, Range, get_scenario, list_scenarios, load_scenario

from .conftest import SCENARIO_DIR

SHIPPED = sorted(SCENARIO_DIR.glob("*.toml"))


def test_a_set_ships_for_each_task():
    envs = {load_scenario(p).env for p in SHIPPED}
    assert {"InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Hopper-v5", "Reacher-v5"} <= envs


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_scenario_loads_applies_and_restores(path):
    scenario = load_scenario(path)
    assert scenario.env and scenario.description and not scenario.is_nominal
    env = make_env(scenario.env)
    model, data = mujoco_handles(env)
    before = {
        k: getattr(model, k).copy()
        for k in ("body_mass", "geom_friction", "dof_damping", "dof_armature", "dof_frictionloss", "actuator_gear")
    }
    perturber = ModelPerturber(model, data, scenario, scenario.env)
    perturber.apply(scenario.sample(np.random.default_rng(0)))
    changed = [k for k, v in before.items() if not np.array_equal(getattr(model, k), v)]
    model_changes = bool(scenario.changes)
    assert bool(changed) == model_changes, f"{path.name}: model changed {changed}"
    perturber.restore()
    for k, v in before.items():
        np.testing.assert_array_equal(getattr(model, k), v)


def test_scale_factors_do_not_compound():
    scenario = get_scenario("ip-heavy-pole")
    env = make_env("InvertedPendulum-v5")
    model, data = mujoco_handles(env)
    pole = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pole")
    nominal_mass, nominal_inertia = model.body_mass[pole], model.body_inertia[pole].copy()
    perturber = ModelPerturber(model, data, scenario)
    for _ in range(3):
        perturber.apply(scenario.sample(np.random.default_rng(0)))
    assert model.body_mass[pole] == pytest.approx(10 * nominal_mass)
    np.testing.assert_allclose(model.body_inertia[pole], 10 * nominal_inertia)
    # mj_setConst ran: the derived subtree mass of the cart includes the heavier pole.
    cart = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "cart")
    assert model.body_subtreemass[cart] == pytest.approx(model.body_mass[cart] + 10 * nominal_mass)


def test_add_and_joint_and_unnamed_actuator_addressing(write_toml):
    path = write_toml("[joint_damping]\nthigh_joint = { add = 2.5 }\n[actuator_gear]\nfoot_joint = 0.5\n")
    scenario = load_scenario(path)
    env = make_env("Hopper-v5", scenario=scenario)
    env.reset(seed=0)
    model, _ = mujoco_handles(env)
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "thigh_joint")
    assert model.dof_damping[model.jnt_dofadr[jid]] == pytest.approx(1.0 + 2.5)
    np.testing.assert_allclose(model.actuator_gear[:, 0], [200, 200, 100])


def test_armature_scales_the_joints_reflected_inertia(write_toml):
    # Reacher's links weigh 0.036 kg; its joints' armature (1.0) is nearly all of their inertia.
    scenario = load_scenario(write_toml("[joint_armature]\njoint0 = 3.0\n"))
    env = make_env("Reacher-v5", scenario=scenario)
    env.reset(seed=0)
    model, data = mujoco_handles(env)
    np.testing.assert_allclose(model.dof_armature[:2], [3.0, 1.0])
    mujoco.mj_forward(model, data)
    dense = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, dense)
    assert dense[0, 0] > 3.0  # the mass matrix carries it
    env.close()
    np.testing.assert_allclose(model.dof_armature[:2], [1.0, 1.0])


def test_friction_loss_is_added_to_joints_that_have_none(write_toml):
    # Reacher's joints have no dry friction in the nominal model: the robot's gearbox brings it.
    scenario = load_scenario(write_toml("[joint_frictionloss]\njoint1 = { add = 20.0 }\n"))
    env = make_env("Reacher-v5", scenario=scenario)
    env.reset(seed=0)
    model, data = mujoco_handles(env)
    np.testing.assert_allclose(model.dof_frictionloss, [0.0, 20.0, 0.0, 0.0])
    free = make_env("Reacher-v5")
    free.reset(seed=0)
    push = np.array([0.0, 0.05])  # 10 N m at the elbow, half of what the friction holds
    env.step(push)
    free.step(push)
    assert abs(data.qvel[1]) < 0.1 * abs(mujoco_handles(free)[1].qvel[1])  # held, but for the constraint's softness
    env.close()
    free.close()
    np.testing.assert_allclose(model.dof_frictionloss, 0.0)
    with pytest.raises(ScenarioError, match="friction loss < 0 for 'joint0'"):
        make_env("Reacher-v5", scenario=write_toml("[joint_frictionloss]\njoint0 = { add = -1.0 }\n", "bad.toml"))


def test_friction_scales_the_sliding_coefficient_only(write_toml):
    env = make_env("Hopper-v5", scenario=load_scenario(write_toml("[geom_friction]\nfoot_geom = 2.0\n")))
    model, _ = mujoco_handles(env)
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "foot_geom")
    nominal = make_env("Hopper-v5").unwrapped.model.geom_friction[gid]
    np.testing.assert_allclose(model.geom_friction[gid], [2 * nominal[0], nominal[1], nominal[2]])


def test_ranges_are_drawn_per_episode_and_reproducible():
    env = make_env("InvertedPendulum-v5", scenario="ip-randomized", seed=3)
    draws = [env.reset()[1]["scenario"]["body_mass[pole]"] for _ in range(5)]
    assert len(set(draws)) == 5 and all(0.2 <= d <= 10.0 for d in draws)
    env2 = make_env("InvertedPendulum-v5", scenario="ip-randomized", seed=3)
    assert [env2.reset()[1]["scenario"]["body_mass[pole]"] for _ in range(5)] == draws


def test_action_delay_shifts_actions(write_toml):
    scenario = load_scenario(write_toml("[action]\ndelay = 2\n"))
    env = make_env("InvertedPendulum-v5", scenario=scenario, seed=0)
    env.reset(seed=0)
    applied = []
    for a in (1.0, 2.0, 3.0, -1.0):
        env.step(np.array([a], dtype=np.float32))
        applied.append(float(env.unwrapped.data.ctrl[0]))
    assert applied == [0.0, 0.0, 1.0, 2.0]


def test_an_unannounced_delay_acts_on_the_robot_but_is_not_in_its_facts(write_toml):
    from dimctrl.controllers.facts import RobotFacts

    hidden = load_scenario(write_toml("[action]\ndelay = 2\nannounced = false\n"))
    told = load_scenario(write_toml("[action]\ndelay = 2\n", "told.toml"))
    assert hidden.action_delay == told.action_delay == 2 and not hidden.delay_announced and told.delay_announced
    low, high = np.array([-3.0]), np.array([3.0])
    assert RobotFacts.of_scenario(hidden, low, high).action_delay == 0
    assert RobotFacts.of_scenario(told, low, high).action_delay == 2
    assert "not announced" in " ".join(hidden.describe())


def test_observation_noise_changes_observations_not_state(write_toml):
    scenario = load_scenario(write_toml("[observation]\nnoise_std = 0.1\n"))
    env = make_env("InvertedPendulum-v5", scenario=scenario, seed=0)
    obs, _ = env.reset(seed=0)
    data = env.unwrapped.data
    true = np.concatenate([data.qpos, data.qvel])
    assert 0.01 < np.abs(obs - true).max() < 1.0


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_scenario_measurably_changes_what_the_robot_does(path):
    """Same start, same actions: the perturbed robot's observations leave the nominal ones (a
    change timed for later in the episode, here from the start: its timing has a test of its own)."""
    scenario = dataclasses.replace(load_scenario(path), at_step=0)
    runs = []
    for spec in (scenario, None):
        env = make_env(scenario.env, scenario=spec, seed=0)
        obs, _ = env.reset(seed=0)
        low, high = env.action_space.low, env.action_space.high
        actions = np.random.default_rng(1).uniform(low, high, size=(20, len(low)))
        trace = [obs]
        for a in actions:
            obs, _, terminated, truncated, _ = env.step(a.astype(np.float32))
            trace.append(obs)
            if terminated or truncated:
                break
        runs.append(np.array(trace))
        env.close()
    steps = min(len(runs[0]), len(runs[1]))
    assert np.abs(runs[0][:steps] - runs[1][:steps]).max() > 1e-3, f"{path.name} changes nothing measurable"


def test_the_scenario_measurably_changes_the_dynamics():
    """Same state, same action: the heavy pole moves differently from the nominal one."""

    def step_from_reset(scenario):
        env = make_env("InvertedPendulum-v5", scenario=scenario)
        env.reset(seed=0)
        obs = None
        for _ in range(10):
            obs, *_ = env.step(np.array([1.0], dtype=np.float32))
        return obs

    assert np.abs(step_from_reset("ip-heavy-pole") - step_from_reset(None)).max() > 1e-3


# -- bad input -------------------------------------------------------------------------------

BAD = [
    ("[body_mass\npole = 2", "not valid TOML"),
    ("colour = 'red'", r"unknown key\(s\) colour"),
    ("[body_mass]\npole = -1.0", r"\[body_mass\]\.pole: expected a positive number"),
    ("[body_mass]\npole = 'heavy'", r"\[body_mass\]\.pole: expected a positive number or a range"),
    ("[body_mass]\npole = [2.0, 1.0]", r"low <= high"),
    ("[body_mass]\npole = { scale = 2, add = 1 }", "exactly one of 'scale' or 'add'"),
    ("[body_mass]\npole = { scale = [0.5, 2], dist = 'normal' }", "dist = 'uniform' or 'loguniform'"),
    ("[action]\ndelay = 1.5", r"\[action\]\.delay: expected an integer"),
    ("[action]\nlag = 1", r"\[action\]: expected a table with the keys 'delay', 'announced', 'range', 'slew'"),
    ("[action]\ndelay = 1\nannounced = 'no'", r"\[action\]\.announced: expected true or false"),
    ("[action]\nrange = 1.5", r"\[action\]\.range: expected a share of the actuator range in \(0, 1\]"),
    ("[action]\nslew = 0", r"\[action\]\.slew: expected a share of the actuator range per step"),
    ("[observation]\nnoise_std = -0.1", r"\[observation\]\.noise_std"),
    ("body_mass = 3", r"\[body_mass\]: expected a table"),
    ("name = 3", "name: expected a string"),
]


@pytest.mark.parametrize(("text", "message"), BAD, ids=[m for _, m in BAD])
def test_malformed_files_name_file_key_and_expectation(write_toml, text, message):
    path = write_toml(text, "broken.toml")
    with pytest.raises(ScenarioError, match=message) as info:
        load_scenario(path)
    assert "broken.toml" in str(info.value)


def test_unknown_mujoco_name_lists_the_valid_ones(write_toml):
    scenario = load_scenario(write_toml("[body_mass]\npolee = 2.0\n"))
    with pytest.raises(ScenarioError, match=r"'polee'.*valid bodies: cart, pole, or '\*'"):
        make_env("InvertedPendulum-v5", scenario=scenario)


def test_scenario_for_another_env_is_refused():
    with pytest.raises(ScenarioError, match="written for Hopper-v5"):
        make_env("InvertedPendulum-v5", scenario="hopper-heavy-torso")


def test_unknown_scenario_name_lists_known_ones():
    with pytest.raises(UnknownNameError, match=r"unknown scenario 'nope'.*ip-heavy-pole"):
        get_scenario("nope")


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ScenarioError, match=r"missing\.toml: cannot read"):
        load_scenario(tmp_path / "missing.toml")


def test_registry_filters_by_env():
    names = {s.name for s in list_scenarios(env="Reacher-v5")}
    assert names and all(n.startswith("reacher-") for n in names)


def test_loguniform_range_stays_in_bounds():
    r = Range(0.5, 2.0, "loguniform")
    draws = [r.draw(np.random.default_rng(i)) for i in range(200)]
    assert min(draws) >= 0.5 and max(draws) <= 2.0
    assert abs(np.median(np.log(draws))) < 0.2  # log-symmetric around 1


# -- ranges and values that no robot can have -----------------------------------------------


def test_a_range_that_can_reach_a_negative_mass_is_refused_at_creation(write_toml):
    # Hopper's torso is 3.7 kg: add = [-5.1, 10] would fail at whichever reset draws below -3.5.
    path = write_toml('env = "Hopper-v5"\n[body_mass]\ntorso = { add = [-5.1, 10] }\n')
    with pytest.raises(ScenarioError, match=r"body_mass\[torso\] = -5.1.*mass <= 0 for 'torso'"):
        make_env("Hopper-v5", scenario=path)


def test_ranges_are_checked_in_combination(write_toml):
    # Each range alone is fine on the 1 kg-ish IP pole; together their low ends are not.
    env = make_env("InvertedPendulum-v5")
    model, _ = mujoco_handles(env)
    pole = model.body_mass[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pole")]
    text = f"[body_mass]\npole = {{ scale = [0.1, 1.0] }}\n'*' = {{ add = [{-0.5 * pole:.6f}, 0.0] }}\n"
    with pytest.raises(ScenarioError, match="mass <= 0 for 'pole'"):
        make_env("InvertedPendulum-v5", scenario=write_toml(text))


@pytest.mark.parametrize(
    "entry", ["{ add = -200 }", "{ add = -300 }", "{ add = [-250, 0] }"], ids=["dead", "reversed", "range"]
)
def test_an_actuator_gear_offset_that_kills_or_reverses_a_motor_is_refused(write_toml, entry):
    # Hopper's gears are 200: -200 gives a dead motor, -300 a reversed one.
    path = write_toml(f"[actuator_gear]\nthigh_joint = {entry}\n")
    with pytest.raises(ScenarioError, match="gear zero or reversed for 'the actuator of thigh_joint'"):
        make_env("Hopper-v5", scenario=path)
    ok = write_toml("[actuator_gear]\nthigh_joint = { add = -100 }\n", "ok.toml")
    make_env("Hopper-v5", scenario=ok).close()  # halving a motor is a real robot


def test_valid_ranges_still_load(write_toml):
    path = write_toml('[body_mass]\ntorso = { add = [-3.0, 10] }\n[joint_damping]\n"*" = { add = [0, 2] }\n')
    env = make_env("Hopper-v5", scenario=path, seed=0)
    for seed in range(5):
        env.reset(seed=seed)
    env.close()


# -- looking scenarios up by name ----------------------------------------------------------


def test_a_folder_named_like_a_scenario_does_not_hide_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ip-heavy-pole").mkdir()
    assert get_scenario("ip-heavy-pole").source == SCENARIO_DIR / "ip-heavy-pole.toml"
    make_env("InvertedPendulum-v5", scenario="ip-heavy-pole").close()


def test_a_broken_user_file_does_not_break_other_lookups(tmp_path, monkeypatch):
    (tmp_path / "mine.toml").write_text("[body_mass\n")
    monkeypatch.setenv("DIMCTRL_SCENARIO_PATH", str(tmp_path))
    assert get_scenario("ip-heavy-pole").name == "ip-heavy-pole"
    assert "ip-heavy-pole" in {s.name for s in list_scenarios()}
    with pytest.raises(ScenarioError, match=r"mine\.toml: not valid TOML"):
        get_scenario("mine")  # the broken file itself still says what is wrong
    from dimctrl.scenarios import scan_scenarios

    assert tmp_path / "mine.toml" in scan_scenarios().broken


def test_a_user_file_with_a_shipped_name_overrides_it_and_is_listed_once(tmp_path, monkeypatch):
    (tmp_path / "heavier.toml").write_text(
        'name = "ip-heavy-pole"\nenv = "InvertedPendulum-v5"\n[body_mass]\npole = 3.0\n'
    )
    monkeypatch.setenv("DIMCTRL_SCENARIO_PATH", str(tmp_path))
    names = [s.name for s in list_scenarios()]
    assert names.count("ip-heavy-pole") == 1
    chosen = get_scenario("ip-heavy-pole")
    assert chosen.source == tmp_path / "heavier.toml" and chosen.changes[0].value == 3.0
    from dimctrl.scenarios import scan_scenarios

    assert [s.source for s in scan_scenarios().shadowed] == [SCENARIO_DIR / "ip-heavy-pole.toml"]


def test_a_non_utf8_file_is_reported(write_toml):
    path = write_toml("")
    path.write_bytes(b'description = "caf\xe9"\n')
    with pytest.raises(ScenarioError, match=r"case\.toml: not a UTF-8 text file"):
        load_scenario(path)


def test_actuator_range_and_slew_limit_what_the_robot_applies(write_toml):
    path = write_toml('env = "InvertedPendulum-v5"\n[action]\nrange = 0.5\nslew = 0.1\n')
    env = make_env("InvertedPendulum-v5", scenario=path, seed=0)
    env.reset(seed=0)
    model, data = mujoco_handles(env)
    full = float(model.actuator_ctrlrange[0, 1])  # 3: the range is [-3, 3]
    applied = []
    for command in (3.0, 3.0, -3.0, 0.05):
        env.step(np.array([command], dtype=np.float32))
        applied.append(float(data.ctrl[0]))
    # clipped to half the range, then moving by at most 0.1 x 6 = 0.6 per step
    np.testing.assert_allclose(applied, [0.5 * full, 0.5 * full, 0.5 * full - 0.6, 0.5 * full - 1.2], atol=1e-6)
    low, high, slew = env.actuator_limits()
    np.testing.assert_allclose([low[0], high[0], slew[0]], [-1.5, 1.5, 0.6])


def test_a_change_at_a_step_holds_the_nominal_robot_until_then_and_keeps_the_state(write_toml):
    scenario = load_scenario(write_toml("at_step = 3\n\n[actuator_gear]\nslider = 0.5\n"))
    assert scenario.at_step == 3 and "from step 3" in scenario.describe()[0]
    env = make_env("InvertedPendulum-v5", scenario=scenario, seed=0)
    model, data = env.unwrapped.model, env.unwrapped.data
    nominal = float(model.actuator_gear[0, 0])
    for episode in range(2):  # every episode starts nominal again
        env.reset(seed=episode)
        gears = []
        for _ in range(5):
            qpos = data.qpos.copy()
            env.step(np.array([1.0], dtype=np.float32))
            gears.append(float(model.actuator_gear[0, 0]))
            assert not np.array_equal(data.qpos, qpos)
        assert gears == [nominal, nominal, 0.5 * nominal, 0.5 * nominal, 0.5 * nominal]
    with pytest.raises(ScenarioError, match="at_step: expected a whole number"):
        load_scenario(write_toml("at_step = -1\n", "bad.toml"))
