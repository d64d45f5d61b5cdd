"""The command line, run as a user runs it (subprocesses)."""

import json
import subprocess
import sys

import pytest


def dimctrl(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "dimctrl.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_pretrain_writes_json_summary(tmp_path):
    out = tmp_path / "s.json"
    r = dimctrl(
        "pretrain", "--env", "InvertedPendulum-v5", "--algo", "sac", "--steps", "300", "--seed", "1",
        "--learning-starts", "100", "--hidden", "32,32", "--eval-every", "150", "--eval-episodes", "1",
        "--no-progress", "--out", str(tmp_path / "run"), "--json", str(out),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    s = json.loads(out.read_text())
    for key in ("env", "algo", "steps", "seed", "eval_return_mean", "eval_return_std", "learning_curve", "wall_s"):
        assert key in s
    assert s["env"] == "InvertedPendulum-v5" and s["steps"] == 300 and s["seed"] == 1
    assert [step for step, _ in s["learning_curve"]] == [150, 300]
    assert "eval return" in r.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["pretrain", "--env", "Nope-v0", "--steps", "10"], "unknown environment 'Nope-v0'"),
        (["pretrain", "--steps", "0"], "'steps' must be a positive integer"),
        (["pretrain", "--scenario", "hopper-heavy-torso", "--steps", "10"], "written for Hopper-v5"),
        (["pretrain", "--resume", "/nonexistent/run"], "no checkpoint.pt to resume from"),
        (["scenarios", "show", "no-such-scenario"], "unknown scenario 'no-such-scenario'"),
    ],
)
def test_bad_input_gives_one_clear_line_and_status_2(args, message, tmp_path):
    if args[0] == "pretrain" and "--resume" not in args:
        args = [*args, "--out", str(tmp_path / "r"), "--no-progress"]
    r = dimctrl(*args)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr


def test_resume_refuses_changed_settings(tmp_path):
    r = dimctrl("pretrain", "--resume", str(tmp_path), "--lr", "0.1")
    assert r.returncode == 2 and "only --steps may change" in r.stderr


def test_scenarios_list_and_show_json(tmp_path):
    out = tmp_path / "list.json"
    r = dimctrl("scenarios", "list", "--env", "Hopper-v5", "--json", str(out))
    assert r.returncode == 0, r.stderr
    listed = json.loads(out.read_text())
    assert listed and {s["env"] for s in listed} == {"Hopper-v5"}
    r = dimctrl("scenarios", "show", "hopper-weak-actuators", "--json", str(out))
    assert r.returncode == 0 and "actuator_gear[*] x0.6" in r.stdout
    assert json.loads(out.read_text())["effects"] == ["actuator_gear[*] x0.6"]


def test_envs_lists_both_families():
    r = dimctrl("envs")
    assert r.returncode == 0 and "Hopper-v5" in r.stdout and "dmc:cartpole-balance" in r.stdout


def test_collect_then_fit_model_offline(tmp_path):
    data = tmp_path / "ip.npz"
    r = dimctrl("collect", "--env", "InvertedPendulum-v5", "--steps", "600", "--out", str(data))
    assert r.returncode == 0, r.stderr
    out = tmp_path / "fit.json"
    r = dimctrl(
        "fit-model", "--data", str(data), "--form", "affine", "--hidden", "32,32", "--max-epochs", "5",
        "--out", str(tmp_path / "model"), "--json", str(out),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    summary = json.loads(out.read_text())
    assert summary["env"] == "InvertedPendulum-v5" and summary["epochs"] <= 5 and summary["one_step"] < 1.0
    from dimctrl.artifacts import load_model

    model = load_model(tmp_path / "model", env_id="InvertedPendulum-v5")
    assert model.config.form == "affine"


def test_fit_model_reports_a_bad_data_file(tmp_path):
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    r = dimctrl("fit-model", "--data", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "m"))
    assert r.returncode == 2 and "not a readable .npz" in r.stderr
    assert not (tmp_path / "m").exists()


def test_pretrain_dim_sac_flags_reach_the_config(tmp_path):
    r = dimctrl(
        "pretrain", "--env", "InvertedPendulum-v5", "--algo", "dim-sac", "--steps", "150", "--learning-starts", "100",
        "--updates-per-step", "2", "--hidden", "16", "--model-form", "paper", "--model-inputs", "s,a_prev,a",
        "--model-hidden", "16", "--rollouts-per-step", "8", "--epoch-length", "50", "--model-max-epochs", "2",
        "--eval-every", "0", "--no-progress", "--out", str(tmp_path / "run"),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "run" / "policy" / "metadata.json").read_text())
    assert meta["model"]["config"] == {
        "form": "paper",
        "inputs": ["s", "a_prev", "a"],
        "hidden": [16],
        "diagonal": False,
    }
    assert meta["config"]["dyna"]["rollouts_per_step"] == 8
