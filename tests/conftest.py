"""Shared fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "disable")

REPO = Path(__file__).resolve().parent.parent
SCENARIO_DIR = REPO / "scenarios"


@pytest.fixture
def write_toml(tmp_path: Path):
    """Write a scenario file into a temporary folder and return its path."""

    def write(text: str, name: str = "case.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


IP_POLICY = REPO / "policies" / "sac-InvertedPendulum-v5"


@pytest.fixture(scope="session")
def ip_artifact(tmp_path_factory) -> Path:
    """The shipped InvertedPendulum policy saved together with an affine model fitted on 3000 steps."""
    import torch

    from dimctrl.artifacts import load_policy, save_policy
    from dimctrl.config import FitConfig, ModelConfig
    from dimctrl.envs import make_env
    from dimctrl.models.data import collect
    from dimctrl.models.fit import fit_model
    from dimctrl.models.incremental import IncrementalModel

    torch.manual_seed(0)
    policy = load_policy(IP_POLICY)
    env = make_env("InvertedPendulum-v5", seed=0)
    data = collect(env, 3000, policy.act, seed=0, action_noise=0.3)
    model = IncrementalModel(4, 1, ModelConfig(form="affine", hidden=(64, 64)))
    fit_model(model, data, FitConfig(max_epochs=30, patience=3), seed=0)
    out = tmp_path_factory.mktemp("artifact") / "ip"
    save_policy(
        out, policy.actor, "InvertedPendulum-v5", env.observation_space, env.action_space, "dim-sac", {}, {},
        model=model.eval(),
    )  # fmt: skip
    env.close()
    return out
