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
        "--model-hidden", "16", "--model-loss", "nll", "--model-members", "2", "--oracle", "--rollouts-per-step", "8",
        "--epoch-length", "50", "--model-max-epochs", "2", "--eval-every", "0", "--no-progress",
        "--out", str(tmp_path / "run"),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "run" / "policy" / "metadata.json").read_text())
    assert meta["model"]["config"] == {
        "form": "paper",
        "inputs": ["s", "a_prev", "a"],
        "hidden": [16],
        "diagonal": False,
        "loss": "nll",
        "members": 2,
    }
    assert meta["config"]["dyna"]["rollouts_per_step"] == 8 and meta["config"]["dyna"]["oracle"] is True
    r = dimctrl("pretrain", "--env", "InvertedPendulum-v5", "--algo", "mbpo", "--oracle", "--out", str(tmp_path / "m"))
    assert r.returncode == 2 and "not for --algo mbpo" in r.stderr and not (tmp_path / "m").exists()


# -- output paths are checked before the work, results are written before what can fail ----------


@pytest.fixture
def no_work(monkeypatch):
    """Make every long job fail loudly if it starts: a bad output path must stop it first."""
    from dimctrl import evaluate, finetune
    from dimctrl.training import trainer

    def started(*args, **kwargs):
        raise AssertionError("the work started although an output path is bad")

    monkeypatch.setattr(finetune, "run", started)
    monkeypatch.setattr(evaluate, "run", started)
    monkeypatch.setattr(trainer.Trainer, "run", started)


def _bad_paths(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    return [str(blocker / "out.json"), str(tmp_path)]  # inside a file; a folder given as a file


OUTPUT_FLAGS = (
    [("finetune", f) for f in ("--json", "--plot")]
    + [("evaluate", f) for f in ("--json", "--plot", "--markdown")]
    + [("pretrain", "--json")]
)


@pytest.mark.parametrize(("command", "flag"), OUTPUT_FLAGS)
def test_a_bad_output_path_is_refused_before_any_work(command, flag, no_work, tmp_path, capsys):
    from dimctrl.cli import main

    for bad in _bad_paths(tmp_path):
        extra = ["--out", str(tmp_path / "run"), "--steps", "10"] if command == "pretrain" else []
        assert main([command, flag, bad, *extra]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {bad}") and ("cannot write there" in err or "is a folder" in err), err


def test_missing_output_folders_are_created_before_the_work(no_work, tmp_path):
    from dimctrl.cli import main

    out = tmp_path / "new" / "deeper" / "ft.json"
    with pytest.raises(AssertionError, match="work started"):  # the path was fine, so the (patched) work ran
        main(["finetune", "--json", str(out)])
    assert out.parent.is_dir() and not out.exists()


def test_finetune_results_survive_a_failing_plot(ip_artifact, tmp_path, monkeypatch, capsys):
    from dimctrl import finetune
    from dimctrl.cli import main

    def broken_plot(*args, **kwargs):
        raise RuntimeError("no fonts")

    monkeypatch.setattr(finetune, "plot", broken_plot)
    out = tmp_path / "ft.json"
    args = ["finetune", "--policy", str(ip_artifact), "--scenario", "ip-weak-actuator", "--controller", "none",
            "--episodes", "1", "--max-steps", "5"]  # fmt: skip
    with pytest.raises(RuntimeError, match="no fonts"):
        main([*args, "--json", str(out)])
    assert json.loads(out.read_text())["controllers"]["none"]["steps"] == [5]
    assert "none" in capsys.readouterr().out  # the table was printed before the plot


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["finetune", "--horizon", "0", "--controller", "none"], "--horizon 0: config field 'horizon' must be >= 1"),
        (["finetune", "--seed", "-1", "--controller", "none"], "seed must be a non-negative integer"),
        (["evaluate", "--seed", "-3"], "seed must be a non-negative integer"),
        (["pretrain", "--seed", "-1", "--steps", "10"], "'seed' must be an integer in [0, 2**32)"),
    ],
)
def test_bad_numbers_are_one_clear_line(args, message, tmp_path):
    if args[0] == "pretrain":
        args = [*args, "--out", str(tmp_path / "r"), "--no-progress"]
    r = dimctrl(*args)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_scenarios_list_says_which_file_overrides_a_shipped_one(tmp_path):
    import os

    (tmp_path / "mine.toml").write_text(
        'name = "ip-heavy-pole"\nenv = "InvertedPendulum-v5"\n[body_mass]\npole = 3.0\n'
    )
    (tmp_path / "broken.toml").write_text("[body_mass\n")
    env = {**os.environ, "DIMCTRL_SCENARIO_PATH": str(tmp_path), "COLUMNS": "200"}
    r = subprocess.run([sys.executable, "-m", "dimctrl.cli", "scenarios", "list", "--env", "InvertedPendulum-v5"],
                       capture_output=True, text=True, timeout=120, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("ip-heavy-pole") == 1 and "ip-weak-actuator" in r.stdout
    assert "ip-heavy-pole.toml is not used" in r.stderr and "skipped" in r.stderr and "broken.toml" in r.stderr


def test_policies_lists_the_shipped_ones_by_name(tmp_path):
    out = tmp_path / "policies.json"
    r = dimctrl("policies", "--json", str(out))
    assert r.returncode == 0, r.stderr
    listed = {p["name"]: p for p in json.loads(out.read_text())}
    idp = listed["dim-sac-InvertedDoublePendulum-v5"]
    assert idp["env_id"] == "InvertedDoublePendulum-v5" and idp["model"] and idp["eval_return_mean"] > 9000
    assert not listed["sac-Hopper-v5"]["model"]


def test_fit_twin_writes_a_copy_with_the_twin(tmp_path):
    out, summary = tmp_path / "with-twin", tmp_path / "twin.json"
    r = dimctrl(
        "fit-twin", "--policy", "dim-sac-InvertedPendulum-v5", "--steps", "300", "--epochs", "1", "--hidden", "16",
        "--out", str(out), "--json", str(summary),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    report = json.loads(summary.read_text())
    assert report["env"] == "InvertedPendulum-v5" and report["transitions"] == 300 and report["config"]["epochs"] == 1
    from dimctrl.artifacts import load_state_twin

    assert load_state_twin(out).hidden == (16,)
    r = dimctrl("fit-twin", "--policy", "dim-sac-InvertedPendulum-v5", "--steps", "300", "--out", str(out))
    assert r.returncode == 2 and "exists" in r.stderr
    bad = tmp_path / "bad"
    r = dimctrl("fit-twin", "--policy", "dim-sac-InvertedPendulum-v5", "--hidden", "16,x", "--out", str(bad))
    assert r.returncode == 2 and "fit-twin" in r.stderr and not bad.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["twin.json", "with-twin"]  # nothing half-written


def test_fit_value_writes_a_copy_with_the_value(tmp_path):
    out, summary = tmp_path / "with-value", tmp_path / "value.json"
    r = dimctrl(
        "fit-value", "--policy", "dim-sac-InvertedPendulum-v5", "--steps", "1200", "--iterations", "20",
        "--out", str(out), "--json", str(summary),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    report = json.loads(summary.read_text())
    assert report["env"] == "InvertedPendulum-v5" and report["config"]["iterations"] == 20 and report["states"] > 0
    from dimctrl.artifacts import load_state_twin, load_value

    assert load_value(out).env_id == "InvertedPendulum-v5"
    assert load_state_twin(out).env_id == "InvertedPendulum-v5"  # the artifact's other parts are kept
    r = dimctrl("fit-value", "--policy", "dim-sac-InvertedPendulum-v5", "--out", str(out))
    assert r.returncode == 2 and "exists" in r.stderr
    bad = tmp_path / "bad"
    r = dimctrl("fit-value", "--policy", "dim-sac-InvertedPendulum-v5", "--gamma", "1.5", "--out", str(bad))
    assert r.returncode == 2 and "fit-value" in r.stderr and not bad.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["value.json", "with-value"]  # nothing half-written


def test_pretrain_mbpo_takes_mbpos_task_settings_unless_a_flag_says_otherwise():
    from dimctrl.cli import _train_config, build_parser

    parse = lambda *a: _train_config(build_parser().parse_args(["pretrain", *a]))  # noqa: E731
    hopper = parse("--env", "Hopper-v5", "--algo", "mbpo")
    assert hopper.mbpo.epoch_length == 1000 and hopper.mbpo.rollout_schedule == (20, 100, 1, 15)
    assert hopper.updates_per_step == 20 and hopper.learning_starts == 5000 and hopper.sac.target_entropy == -1.0
    mine = parse("--env", "Hopper-v5", "--algo", "mnm", "--updates-per-step", "3", "--epoch-length", "500",
                 "--target-entropy", "-2")  # fmt: skip
    assert mine.updates_per_step == 3 and mine.mbpo.epoch_length == 500 and mine.sac.target_entropy == -2.0
    assert mine.mbpo.rollout_schedule == (20, 100, 1, 15)
    sac = parse("--env", "Hopper-v5", "--algo", "sac")
    assert sac.updates_per_step == 1 and sac.sac.target_entropy is None
