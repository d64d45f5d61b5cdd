"""The command line, run as a user runs it (subprocesses)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dimctrl.errors import DimctrlError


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


# -- nothing a command did not write is deleted or changed; bad input stops before the work ------


def _run(args, capsys):
    """``dimctrl ARGS`` in this process: (exit status, standard error); argparse's own refusals
    count as status 2 too."""
    from dimctrl.cli import main

    try:
        code = main([str(a) for a in args])
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


def _contents(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def ip_data(tmp_path_factory):
    from dimctrl.envs import make_env
    from dimctrl.models.data import collect, smooth_random_actor

    env = make_env("InvertedPendulum-v5", seed=0)
    rng = np.random.default_rng(0)
    data = collect(env, 400, smooth_random_actor(env.action_space.low, env.action_space.high, rng), seed=0, rng=rng)
    path = tmp_path_factory.mktemp("data") / "ip.npz"
    data.save(path, env="InvertedPendulum-v5")
    return path


def test_fit_model_never_replaces_a_policy_or_deletes_what_it_did_not_write(ip_data, tmp_path, capsys):
    import shutil

    from dimctrl.resources import shipped_policy

    victim = tmp_path / "victim"
    shutil.copytree(shipped_policy("dim-sac-InvertedPendulum-v5"), victim)
    before = _contents(victim)
    fit = ["fit-model", "--data", ip_data, "--hidden", "16", "--max-epochs", "1"]
    code, err = _run([*fit, "--out", victim], capsys)
    assert code == 2 and "holds a policy artifact" in err, err
    assert _contents(victim) == before
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "my-12345678.safetensors").write_bytes(b"mine")
    code, err = _run([*fit, "--out", folder], capsys)
    assert code == 2 and "not a model artifact" in err, err
    assert _contents(folder) == {Path("my-12345678.safetensors"): b"mine"}
    model = tmp_path / "model"
    assert _run([*fit, "--out", model], capsys)[0] == 0
    (model / "notes-0000abcd.safetensors").write_bytes(b"notes")  # someone's file beside the model
    old = {p.name for p in model.glob("model-*.safetensors")}
    assert _run([*fit, "--seed", "1", "--out", model], capsys)[0] == 0  # a model of the same kind is replaced
    new = {p.name for p in model.glob("model-*.safetensors")}
    assert len(new) == 1 and new != old and (model / "notes-0000abcd.safetensors").read_bytes() == b"notes"


@pytest.mark.parametrize("command", ["fit-value", "fit-twin"])
def test_a_shipped_policy_is_never_changed_in_place(command, capsys):
    from dimctrl.resources import shipped_policy

    for name in ("sac-InvertedPendulum-v5", str(shipped_policy("dim-sac-Hopper-v5"))):
        folder = shipped_policy(Path(name).name)
        before = _contents(folder)
        code, err = _run([command, "--policy", name, "--steps", "300"], capsys)
        assert code == 2 and "shipped with dimctrl" in err and "--out" in err, err
        assert _contents(folder) == before


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["collect", "--env", "InvertedPendulum-v5", "--steps", "0", "--out", "{tmp}/d.npz"], "positive integer"),
        (["collect", "--env", "InvertedPendulum-v5", "--steps", "-5", "--out", "{tmp}/d.npz"], "positive integer"),
        (["collect", "--env", "InvertedPendulum-v5", "--policy", "sac-InvertedPendulum-v5", "--noise", "-1",
          "--out", "{tmp}/d.npz"], "--noise"),
        (["collect", "--env", "InvertedPendulum-v5", "--policy", "sac-InvertedPendulum-v5", "--noise", "nan",
          "--out", "{tmp}/d.npz"], "--noise"),
        (["fit-model", "--data", "{data}", "--lr", "nan", "--out", "{tmp}/m"], "'lr' must be a finite number"),
        (["fit-twin", "--policy", "dim-sac-InvertedPendulum-v5", "--jacobian-weight", "nan", "--out", "{tmp}/t"],
         "'jacobian_weight' must be a finite number"),
        (["bench", "controller-latency", "--steps", "0"], "positive integer"),
        (["bench", "controller-latency", "--env", "Nope-v5"], "unknown environment 'Nope-v5'"),
        (["bench", "controller-latency", "--only", "zzz"], "nothing to time"),
        (["evaluate", "--policy", "dim-sac-InvertedPendulum-v5", "--out", "{tmp}/a-file"], "is a file"),
        (["bench", "learning-curves", "--seeds", "0"], "positive integer"),
        (["bench", "learning-curves", "--seeds", "-1"], "positive integer"),
        (["bench", "learning-curves", "--workers", "0"], "positive integer"),
        (["evaluate", "--workers", "0"], "positive integer"),
        (["evaluate", "--workers", "-2"], "positive integer"),
    ],
)  # fmt: skip
def test_bad_input_is_one_clear_line_before_any_work(args, message, ip_data, tmp_path, capsys):
    (tmp_path / "a-file").write_text("a file")
    args = [a.format(tmp=tmp_path, data=ip_data) for a in args]
    code, err = _run(args, capsys)
    assert code == 2 and message in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]  # nothing written


@pytest.mark.parametrize("extra", [[], ["--ensemble"]])
def test_too_little_data_is_refused_before_fitting_and_leaves_nothing(extra, tmp_path, capsys):
    from dimctrl.models.data import TransitionData

    rows = 3
    tiny = TransitionData(
        obs=np.zeros((rows, 4), np.float32), action=np.zeros((rows, 1), np.float32),
        prev_action=np.zeros((rows, 1), np.float32), next_obs=np.ones((rows, 4), np.float32),
        reward=np.ones(rows, np.float32), terminated=np.zeros(rows, bool), episode=np.zeros(rows, np.int64),
        t=np.arange(rows),
    )  # fmt: skip
    tiny.save(tmp_path / "tiny.npz", env="InvertedPendulum-v5")
    code, err = _run(["fit-model", "--data", tmp_path / "tiny.npz", *extra, "--out", tmp_path / "m"], capsys)
    assert code == 2 and "too few to fit a model on" in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.npz"]


def test_a_new_model_artifact_is_whole_or_absent(ip_data, tmp_path, capsys, monkeypatch):
    from dimctrl import artifacts

    def broken(directory, meta):
        raise OSError("disk full")

    monkeypatch.setattr(artifacts, "_write_metadata", broken)
    with pytest.raises(OSError, match="disk full"):
        _run(["fit-model", "--data", ip_data, "--hidden", "16", "--max-epochs", "1", "--out", tmp_path / "m"], capsys)
    assert list(tmp_path.iterdir()) == []  # no weights file without metadata, no hidden folder


@pytest.mark.parametrize("command", ["fit-model", "fit-value", "evaluate"])
def test_an_out_that_cannot_be_written_is_refused_before_the_work(command, ip_data, tmp_path, capsys, monkeypatch):
    from dimctrl import evaluate
    from dimctrl.models import fit, value

    def started(*args, **kwargs):
        raise AssertionError("the work started although --out cannot be written")

    for module, name in ((fit, "fit_model"), (value, "fit_value"), (evaluate, "run")):
        monkeypatch.setattr(module, name, started)
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    out = blocker / "out"  # a folder inside a file: nothing can be written there
    args = {
        "fit-model": ["fit-model", "--data", ip_data, "--out", out],
        "fit-value": ["fit-value", "--policy", "dim-sac-InvertedPendulum-v5", "--out", out],
        "evaluate": ["evaluate", "--policy", "dim-sac-InvertedPendulum-v5", "--out", out],
    }[command]
    code, err = _run(args, capsys)
    assert code == 2 and "cannot write there" in err, err


def test_fit_model_checks_the_environment_against_the_data(ip_data, tmp_path, capsys):
    code, err = _run(["fit-model", "--data", ip_data, "--env", "Bogus-v9", "--out", tmp_path / "m"], capsys)
    assert code == 2 and "unknown environment 'Bogus-v9'" in err, err
    code, err = _run(["fit-model", "--data", ip_data, "--env", "Hopper-v5", "--out", tmp_path / "m"], capsys)
    assert code == 2 and "Hopper-v5 has observations (11,)" in err and "(4,)" in err, err
    assert not (tmp_path / "m").exists()


def test_evaluate_checks_baselines_and_artifact_parts_before_the_sweep(monkeypatch):
    from dimctrl import evaluate
    from dimctrl.errors import ArtifactError
    from dimctrl.finetune import FinetuneConfig

    def started(*args, **kwargs):
        raise AssertionError("the sweep started")

    monkeypatch.setattr(evaluate, "run_sweep", started)
    base = FinetuneConfig(policy="dim-sac-InvertedPendulum-v5", controllers=("h-mpc",), episodes=1)
    twice = (("b", "sac-InvertedPendulum-v5"), ("b", "sac-InvertedPendulum-v5"))
    with pytest.raises(DimctrlError, match="'b' given more than once"):
        evaluate.run(evaluate.EvaluateConfig(base=base, scenarios="ip-damped", baselines=twice))
    valueless = FinetuneConfig(policy="dim-sac-InvertedPendulum-v5", controllers=("h-mpc-value",), episodes=1)
    with pytest.raises(ArtifactError, match="'h-mpc-value' needs the policy's value"):
        evaluate.run(evaluate.EvaluateConfig(base=valueless, scenarios="ip-damped"))
    modelless = FinetuneConfig(policy="sac-InvertedPendulum-v5", controllers=("none", "lqr"), episodes=1)
    with pytest.raises(ArtifactError, match="'lqr' needs a dynamics model"):
        evaluate.run(evaluate.EvaluateConfig(base=modelless, scenarios="ip-damped"))
    from dimctrl.finetune import required_parts

    assert required_parts("h-lqr") == () and required_parts("h-mpc") == ()  # the simulator twin needs no model
