import json

import numpy as np
import pytest
import torch

from dimctrl import artifacts
from dimctrl.agents.actor import TanhGaussianActor
from dimctrl.artifacts import load_policy, read_metadata, save_policy
from dimctrl.envs import make_env
from dimctrl.errors import ArtifactError, ObservationError


@pytest.fixture
def saved(tmp_path):
    env = make_env("Hopper-v5")
    torch.manual_seed(0)
    actor = TanhGaussianActor(11, 3, (32, 32), (-5.0, 2.0))
    path = save_policy(
        tmp_path / "policy", actor, "Hopper-v5", env.observation_space, env.action_space, "sac", {"k": 1}, {"steps": 0}
    )
    return path, actor, env


def test_round_trip_gives_the_same_actions(saved):
    path, actor, _ = saved
    policy = load_policy(path, env_id="Hopper-v5")
    obs = np.random.default_rng(0).normal(size=(16, 11))
    expected = torch.tanh(actor(torch.as_tensor(obs, dtype=torch.float32))[0]).detach().numpy()
    np.testing.assert_allclose(policy.act(obs), expected, atol=1e-6)  # Hopper's box is [-1, 1]
    assert policy.act(obs[0]).shape == (3,)
    meta = read_metadata(path)
    assert meta["env_id"] == "Hopper-v5" and meta["observation"]["shape"] == [11] and meta["action"]["shape"] == [3]
    assert meta["dimctrl_version"] and meta["config"] == {"k": 1}


def test_policy_output_is_inside_the_action_box(tmp_path):
    env = make_env("InvertedPendulum-v5")  # box [-3, 3]
    actor = TanhGaussianActor(4, 1, (8,), (-5.0, 2.0))
    path = save_policy(
        tmp_path / "p", actor, "InvertedPendulum-v5", env.observation_space, env.action_space, "sac", {}, {}
    )
    acts = load_policy(path).act(1e6 * np.random.default_rng(0).normal(size=(100, 4)))
    assert np.all(acts >= -3) and np.all(acts <= 3)


@pytest.mark.parametrize(
    ("obs", "message"),
    [
        (np.zeros(10), r"shape \(11,\) or \(B, 11\), got \(10,\)"),
        (np.zeros((2, 3, 11)), r"got \(2, 3, 11\)"),
        (np.array([np.nan] + [0.0] * 10), "non-finite observation"),
        (np.array([np.inf] + [0.0] * 10), "non-finite observation"),
    ],
)
def test_bad_observations_are_refused(saved, obs, message):
    with pytest.raises(ObservationError, match=message):
        load_policy(saved[0]).act(obs)


def test_truncated_weights_file_is_detected(saved):
    path = saved[0]
    weights = next(path.glob("actor-*.safetensors"))
    weights.write_bytes(weights.read_bytes()[:-100])
    with pytest.raises(ArtifactError, match=r"checksum mismatch.*truncated"):
        load_policy(path)


def test_corrupt_metadata_is_detected(saved):
    (saved[0] / "metadata.json").write_text('{"format": "dimctrl-po')
    with pytest.raises(ArtifactError, match="corrupt metadata"):
        load_policy(saved[0])


def test_wrong_env_and_newer_format_are_refused(saved):
    path = saved[0]
    with pytest.raises(ArtifactError, match="trained for Hopper-v5, not for Reacher-v5"):
        load_policy(path, env_id="Reacher-v5")
    meta = json.loads((path / "metadata.json").read_text())
    meta["format_version"] = 99
    (path / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="newer than this dimctrl"):
        load_policy(path)


def _resign(path, meta):
    """Write metadata with a matching checksum: a consistent artifact whose content is wrong."""
    meta = {k: v for k, v in meta.items() if k != "metadata_sha256"}
    meta["metadata_sha256"] = artifacts._metadata_digest(meta)
    (path / "metadata.json").write_text(json.dumps(meta))


def test_architecture_mismatch_is_refused(saved):
    path = saved[0]
    meta = json.loads((path / "metadata.json").read_text())
    meta["actor"]["hidden"] = [64, 64]
    _resign(path, meta)
    with pytest.raises(ArtifactError, match="do not fit the recorded architecture"):
        load_policy(path)


def test_missing_folder_and_non_artifact(tmp_path):
    with pytest.raises(ArtifactError, match="no such artifact folder"):
        load_policy(tmp_path / "nowhere")
    with pytest.raises(ArtifactError, match="not an artifact"):
        load_policy(tmp_path)


def test_failed_save_leaves_the_previous_artifact_intact(saved, monkeypatch):
    path, _, env = saved
    before = load_policy(path).act(np.zeros(11))

    def explode(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(artifacts.atomic, "write_json", explode)
    other = TanhGaussianActor(11, 3, (32, 32), (-5.0, 2.0))
    with pytest.raises(OSError, match="disk full"):
        save_policy(path, other, "Hopper-v5", env.observation_space, env.action_space, "sac", {}, {})
    monkeypatch.undo()
    np.testing.assert_array_equal(load_policy(path).act(np.zeros(11)), before)
    assert not list(path.glob(".*.tmp"))


def test_resaving_replaces_and_cleans_up(saved):
    path, _, env = saved
    other = TanhGaussianActor(11, 3, (32, 32), (-5.0, 2.0))
    save_policy(path, other, "Hopper-v5", env.observation_space, env.action_space, "sac", {}, {})
    assert len(list(path.glob("*.safetensors"))) == 1
    np.testing.assert_allclose(
        load_policy(path).act(np.zeros(11)), torch.tanh(other(torch.zeros(1, 11))[0][0]).detach().numpy(), atol=1e-6
    )


def test_bounds_that_no_actuator_has_are_refused(saved):
    path = saved[0]
    meta = json.loads((path / "metadata.json").read_text())
    meta["action"]["low"] = meta["action"]["high"]
    _resign(path, meta)
    with pytest.raises(ArtifactError, match="action bounds must be finite with low < high"):
        load_policy(path)


def test_edited_metadata_is_reported_like_edited_weights(saved):
    path = saved[0]
    meta = json.loads((path / "metadata.json").read_text())
    meta["action"]["low"], meta["action"]["high"] = [-1000.0] * 3, [1000.0] * 3
    (path / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="metadata checksum mismatch; the file was changed after saving"):
        load_policy(path)


def test_a_weights_file_name_outside_the_artifact_is_refused(saved, tmp_path):
    path = saved[0]
    outside = tmp_path / "outside.safetensors"
    weights = next(path.glob("actor-*.safetensors"))
    outside.write_bytes(weights.read_bytes())
    meta = json.loads((path / "metadata.json").read_text())
    meta["files"]["actor"]["file"] = "../outside.safetensors"
    _resign(path, meta)  # a consistent file: the name alone must be refused
    with pytest.raises(ArtifactError, match=r"weights file of 'actor' is '\.\./outside\.safetensors'"):
        load_policy(path)


def test_a_format_1_artifact_is_refused_until_upgraded(saved):
    from dimctrl.artifacts import upgrade_artifact

    path = saved[0]
    meta = json.loads((path / "metadata.json").read_text())
    meta["format_version"] = 1
    del meta["metadata_sha256"]
    (path / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match=r"has no metadata checksum.*upgrade_artifact"):
        load_policy(path)
    upgrade_artifact(path)
    assert load_policy(path).env_id == "Hopper-v5"


@pytest.mark.parametrize(
    ("obs", "message"),
    [
        ("hello", "expects a numeric array, got str"),
        (np.zeros(11, dtype=complex), "expects real numbers, got a complex array"),
        (np.full(11, 1e300), "beyond float32 range"),
    ],
    ids=["text", "complex", "huge"],
)
def test_observations_that_are_not_real_float32_numbers_are_refused(saved, obs, message):
    with pytest.raises(ObservationError, match=message):
        load_policy(saved[0]).act(obs)


def test_shipped_policies_load_by_name_from_any_folder(tmp_path, monkeypatch):
    from dimctrl.resources import shipped_policies, shown_path

    monkeypatch.chdir(tmp_path)
    names = set(shipped_policies())
    assert {"dim-sac-InvertedDoublePendulum-v5", "dim-sac-Hopper-v5", "sac-InvertedPendulum-v5"} <= names
    for name in names:
        assert load_policy(name).env_id in name
        assert shown_path(shipped_policies()[name]) == name
    assert load_policy("policies/dim-sac-Hopper-v5").env_id == "Hopper-v5"  # the documented form, outside a checkout
    with pytest.raises(ArtifactError, match=r"shipped policies, usable by name: .*dim-sac-Hopper-v5"):
        load_policy("dim-sac-Walker-v5")


def test_saving_removes_only_the_weights_files_its_own_metadata_named(saved):
    path, _, env = saved
    (path / "mine-12345678.safetensors").write_bytes(b"someone else's")
    old = {p.name for p in path.glob("actor-*.safetensors")}
    other = TanhGaussianActor(11, 3, (32, 32), (-5.0, 2.0))
    save_policy(path, other, "Hopper-v5", env.observation_space, env.action_space, "sac", {}, {})
    names = {p.name for p in path.iterdir()}
    assert "mine-12345678.safetensors" in names and not old & names  # the old actor went, the stranger stayed
    assert (path / "mine-12345678.safetensors").read_bytes() == b"someone else's"


def test_a_new_artifact_that_fails_half_way_leaves_nothing(tmp_path, monkeypatch):
    env = make_env("Hopper-v5")

    def explode(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(artifacts.atomic, "write_json", explode)
    actor = TanhGaussianActor(11, 3, (32, 32), (-5.0, 2.0))
    with pytest.raises(OSError, match="disk full"):
        save_policy(tmp_path / "new", actor, "Hopper-v5", env.observation_space, env.action_space, "sac", {}, {})
    assert list(tmp_path.iterdir()) == []  # neither the folder nor a hidden partial one
