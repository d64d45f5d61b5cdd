"""DIM-SAC, MBPO and MnM on tasks whose reward and termination dimctrl does not know."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from dataclasses import replace

import numpy as np
import pytest

import dimctrl
from dimctrl.artifacts import load_model, load_outcomes, load_policy
from dimctrl.config import (
    DynaConfig,
    EnsembleConfig,
    FitConfig,
    MBPOConfig,
    MnMConfig,
    ModelConfig,
    SACConfig,
    TrainConfig,
)
from dimctrl.errors import DimctrlError
from dimctrl.models.outcomes import RewardModel, TerminationModel
from dimctrl.training.trainer import Trainer, load_checkpoint

FIT = FitConfig(max_epochs=3, patience=2)
SMALL = {
    "dyna": DynaConfig(model=ModelConfig("affine", hidden=(32, 32)), fit=FIT, epoch_length=100, rollouts_per_step=16),
    "mbpo": MBPOConfig(ensemble=EnsembleConfig(members=3, elites=2, hidden=(32, 32)), fit=FIT, epoch_length=100,
                       rollouts_per_step=16),
}  # fmt: skip


MNM = MnMConfig(classifier_hidden=(32,), model_steps=5)


def _config(env_id: str, algo: str, steps: int = 250, **kw):
    return TrainConfig(
        env_id=env_id, algo=algo, steps=steps, learning_starts=100, updates_per_step=1, eval_every=0,
        sac=SACConfig(hidden=(32, 32), batch_size=32), mnm=MNM, **SMALL, **kw,
    )  # fmt: skip


@pytest.mark.parametrize("algo", ["dim-sac", "mbpo", "mnm"])
@pytest.mark.parametrize("env_id", ["dmc:cartpole-balance", "Walker2d-v5"])
def test_model_based_training_runs_where_dimctrl_knows_no_reward(tmp_path, env_id, algo):
    trainer = Trainer(_config(env_id, algo), tmp_path / "run", show_progress=False)
    summary = trainer.run()
    assert summary["steps"] == 250 and np.isfinite(summary["eval_return_mean"])
    outcomes = trainer.dyna.outcomes
    assert outcomes.reward_source == "learned"
    assert outcomes.termination_source == ("never" if env_id.startswith("dmc:") else "learned")
    assert np.isfinite(outcomes.reports["reward"].holdout_error)
    # The imagined rewards are the reward model's, not zeros or the environment's.
    b = trainer.dyna.buffer if algo != "mnm" else trainer.dyna.dyna.buffer
    rows = b.rows()
    assert len(b) > 0 and float(rows.reward.std()) > 0
    header = (tmp_path / "run" / "train.csv").read_text().splitlines()[0]
    assert "model_reward_holdout_error" in header
    # The artifact carries the learned reward (and termination where one was learned).
    parts = load_outcomes(tmp_path / "run")
    assert isinstance(parts["reward"], RewardModel)
    if env_id == "Walker2d-v5":
        assert isinstance(parts["termination"], TerminationModel)  # random Walker2d steps fall within 250
    assert load_model(tmp_path / "run", env_id=env_id) is not None


def test_a_dmc_dim_sac_artifact_drives_the_residual_controller_and_feeds_fit_model(tmp_path):
    Trainer(_config("dmc:cartpole-balance", "dim-sac", steps=200), tmp_path / "run", show_progress=False).run()
    policy = load_policy(tmp_path / "run")
    env = dimctrl.make_env("dmc:cartpole-balance", seed=0)
    model, data = dimctrl.mujoco_handles(env)
    model.actuator_gear[:, 0] *= 0.6
    ctrl = dimctrl.ResidualController.from_env(env, policy, dimctrl.ResidualConfig(time_limit=3600.0, max_iter=100))
    obs, _ = env.reset(seed=0)
    ctrl.reset(obs, state=data)
    for _ in range(20):
        action = ctrl.compute(obs, state=data)
        assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0 + 1e-9)
        obs, *_ = env.step(action)
    env.close()
    cli = [sys.executable, "-m", "dimctrl.cli"]
    npz, out = tmp_path / "d.npz", tmp_path / "model"
    run = lambda *a: subprocess.run([*cli, *a], capture_output=True, text=True, timeout=300)  # noqa: E731
    r = run("collect", "--env", "dmc:cartpole-balance", "--policy", str(tmp_path / "run"), "--steps", "2000",
            "--out", str(npz))  # fmt: skip
    assert r.returncode == 0, r.stderr
    r = run("fit-model", "--data", str(npz), "--out", str(out), "--max-epochs", "3", "--hidden", "32,32",
            "--json", str(tmp_path / "f.json"))  # fmt: skip
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "f.json").read_text())
    # Reported (its bound is tested on a task with a known reward, tests/models/test_outcomes.py).
    assert np.isfinite(summary["outcomes"]["reward"]["holdout_error"])
    assert "termination" not in summary["outcomes"]  # a dm_control task never terminates
    assert "reward model: held-out episodes error" in r.stdout
    assert isinstance(load_outcomes(out)["reward"], RewardModel)


def test_a_python_termination_function_is_used_and_recorded_for_resume(tmp_path):
    calls = []

    def fallen(obs):
        calls.append(obs.shape[0])
        return obs[:, 0] < 0.8

    cfg = _config("Walker2d-v5", "dim-sac", steps=200)
    trainer = Trainer(cfg, tmp_path / "run", show_progress=False, termination=fallen)
    trainer.run()
    assert trainer.config.termination == "python"  # a local function: not importable by name
    assert 16 in calls  # called on a batch of imagined next observations
    assert "termination" not in load_outcomes(tmp_path / "run")  # none learned
    with pytest.raises(DimctrlError, match="pass it again"):
        Trainer.resume(tmp_path / "run", steps=300, show_progress=False)
    resumed = Trainer.resume(tmp_path / "run", steps=300, show_progress=False, termination=fallen)
    assert resumed.run()["steps"] == 300
    assert load_checkpoint(tmp_path / "run")["config"]["termination"] == "python"


def test_a_known_reward_can_be_learned_instead(tmp_path):
    cfg = _config("InvertedPendulum-v5", "dim-sac", steps=200, reward="learned")
    trainer = Trainer(cfg, tmp_path / "r", show_progress=False)
    trainer.run()
    assert trainer.dyna.outcomes.reward_source == "learned"
    assert trainer.dyna.outcomes.termination_source == "known"


@pytest.fixture
def terms_module(tmp_path):
    (tmp_path / "walker_terms.py").write_text(
        textwrap.dedent(
            """
            import os

            def fallen(obs):
                with open(os.environ["CALLS_LOG"], "a") as f:
                    f.write(f"{obs.shape[0]}\\n")
                return (obs[:, 0] < 0.8) | (obs[:, 0] > 2.0)

            def height(obs):
                return obs[:, 0]
            """
        )
    )
    return tmp_path


def _pretrain(tmp_path, module_dir, termination, *extra):
    import os

    env = {**os.environ, "PYTHONPATH": str(module_dir), "CALLS_LOG": str(tmp_path / "calls.txt")}
    args = [sys.executable, "-m", "dimctrl.cli", "pretrain", "--env", "Walker2d-v5", "--algo", "dim-sac",
            "--steps", "200", "--learning-starts", "100", "--hidden", "32,32", "--model-hidden", "32,32",
            "--epoch-length", "100", "--rollouts-per-step", "8", "--eval-every", "0", "--no-progress",
            "--termination", termination, "--out", str(tmp_path / "run"), *extra]  # fmt: skip
    return subprocess.run(args, capture_output=True, text=True, timeout=300, env=env)


def test_the_cli_calls_a_users_termination_function(tmp_path, terms_module):
    r = _pretrain(tmp_path, terms_module, "walker_terms:fallen")
    assert r.returncode == 0, r.stderr
    sizes = [int(x) for x in (tmp_path / "calls.txt").read_text().split()]
    assert sizes[0] == 32 and 8 in sizes  # first the check on the task's observations, then the rollouts
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["config"]["termination"] == "walker_terms:fallen"


def test_the_cli_refuses_a_bad_termination_function_before_training(tmp_path, terms_module):
    # Every other kind of bad function: tests/models/test_outcomes.py.
    r = _pretrain(tmp_path, terms_module, "walker_terms:height")
    assert r.returncode != 0 and "returned float64 values; it must return booleans" in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()  # nothing was started


@pytest.mark.parametrize(
    ("termination", "message"),
    [("no_such_terms:fallen", "cannot import module 'no_such_terms'"), ("os.path:nope", "has no function 'nope'")],
)
def test_the_trainer_refuses_a_bad_termination_function_before_training(tmp_path, termination, message):
    cfg = replace(_config("Walker2d-v5", "dim-sac"), termination=termination)
    with pytest.raises(DimctrlError, match=message):
        Trainer(cfg, tmp_path / "run", show_progress=False)
    assert not (tmp_path / "run").exists()


def test_known_on_an_unknown_task_is_refused(tmp_path):
    with pytest.raises(DimctrlError, match="use --reward learned"):
        Trainer(replace(_config("Walker2d-v5", "mbpo"), reward="known"), tmp_path / "r", show_progress=False)


def test_the_oracle_says_why_it_cannot_run_where_the_observation_hides_the_state(tmp_path):
    cfg = _config("dmc:cartpole-balance", "dim-sac")
    cfg = replace(cfg, dyna=replace(cfg.dyna, oracle=True))
    with pytest.raises(DimctrlError, match=r"--oracle imagines with the simulator.*does not determine its state"):
        Trainer(cfg, tmp_path / "run", show_progress=False)
