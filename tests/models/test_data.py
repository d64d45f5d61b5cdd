import numpy as np
import pytest

from dimctrl.envs import make_env
from dimctrl.errors import ArtifactError
from dimctrl.models.data import TransitionData, collect, smooth_random_actor
from tests.models.conftest import with_rare_coordinate


@pytest.fixture(scope="module")
def data():
    env = make_env("InvertedPendulum-v5", seed=0)
    rng = np.random.default_rng(0)
    return collect(env, 500, smooth_random_actor(env.action_space.low, env.action_space.high, rng), seed=0)


def test_collected_rows_carry_the_lookback_action(data):
    assert len(data) == 500 and data.obs_dim == 4 and data.action_dim == 1
    same = data.episode[1:] == data.episode[:-1]
    np.testing.assert_array_equal(data.prev_action[1:][same], data.action[:-1][same])
    np.testing.assert_array_equal(data.obs[1:][same], data.next_obs[:-1][same])
    starts = np.r_[True, ~same]
    assert np.all(data.prev_action[starts] == 0) and np.all(data.t[starts] == 0)


def test_split_keeps_episodes_whole(data):
    train, test = data.split_episodes(0.2, np.random.default_rng(0))
    assert not set(train.episode) & set(test.episode)
    assert len(train) + len(test) == len(data) and 0.1 < len(test) / len(data) < 0.5


def test_save_load_round_trip(tmp_path, data):
    data.save(tmp_path / "d.npz", env="InvertedPendulum-v5")
    back, meta = TransitionData.load(tmp_path / "d.npz")
    np.testing.assert_array_equal(back.obs, data.obs)
    assert meta == {"env": "InvertedPendulum-v5"}


def test_bad_files_are_reported(tmp_path, data):
    with pytest.raises(ArtifactError, match="no such data file"):
        TransitionData.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ArtifactError, match=r"not a readable \.npz"):
        TransitionData.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "part.npz", obs=data.obs)
    with pytest.raises(ArtifactError, match="lacks field"):
        TransitionData.load(tmp_path / "part.npz")


def test_nan_and_shape_mismatch_are_refused(data):
    bad = data.obs.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="'obs' holds NaN"):
        TransitionData(**{**data.__dict__, "obs": bad})
    with pytest.raises(ValueError, match="length"):
        TransitionData(**{**data.__dict__, "reward": data.reward[:-1]})


def test_rare_and_constant_coordinates_are_switched_off(linear_data):
    data = with_rare_coordinate(linear_data[0])
    scales = data.scales(with_prev_action=True)
    assert np.all(np.isfinite(scales["s_std"][:4])) and scales["s_std"][4] == np.inf
    assert np.all(scales["d_std"][:4] > 0.01) and scales["d_std"][4] == 0.0
    # The same spike in 2% of the rows is data, not an accident.
    common = with_rare_coordinate(linear_data[0], every=50).scales(with_prev_action=True)
    assert 0 < common["s_std"][4] < np.inf and common["d_std"][4] > 0


def test_collect_refuses_no_steps_and_bad_noise():
    env = make_env("InvertedPendulum-v5", seed=0)
    act = smooth_random_actor(env.action_space.low, env.action_space.high, np.random.default_rng(0))
    for steps in (0, -5):
        with pytest.raises(ValueError, match="steps >= 1"):
            collect(env, steps, act, seed=0)
    for noise in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="action_noise"):
            collect(env, 10, act, seed=0, action_noise=noise)


def test_too_little_data_to_fit_on_is_refused(data):
    data.check_fittable()  # 500 rows in many episodes
    with pytest.raises(ValueError, match="form 1 episode"):
        data.subset(data.episode == 0).check_fittable(min_rows=1)
    with pytest.raises(ValueError, match="too few"):
        data.subset(np.arange(10)).check_fittable()
