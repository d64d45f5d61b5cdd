import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from dimctrl.artifacts import load_policy
from dimctrl.config import SACConfig, TrainConfig
from dimctrl.errors import ArtifactError, DimctrlError
from dimctrl.training.trainer import Trainer, load_checkpoint

TINY = {"learning_starts": 100, "eval_every": 200, "eval_episodes": 1, "log_every": 50}
TINY_SAC = SACConfig(hidden=(32, 32), batch_size=32)
TINY_FLAGS = [
    "--learning-starts",
    "100",
    "--hidden",
    "32,32",
    "--batch-size",
    "32",
    "--eval-every",
    "0",
    "--no-progress",
]


def _config(steps=400, seed=0, **kw):
    return TrainConfig(env_id="InvertedPendulum-v5", steps=steps, seed=seed, sac=TINY_SAC, **{**TINY, **kw})


def test_a_tiny_run_writes_a_complete_run_folder(tmp_path):
    summary = Trainer(_config(), tmp_path / "run", show_progress=False).run()
    run = tmp_path / "run"
    files = ("run.json", "train.csv", "eval.csv", "checkpoint.pt", "summary.json", "policy/metadata.json")
    for name in (*files, "learning_curve.png"):
        assert (run / name).exists(), name
    assert any((run / "tb").iterdir())
    assert (run / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert summary["steps"] == 400 and summary["updates"] == 301
    assert [s for s, _ in summary["learning_curve"]] == [200, 400]
    assert json.loads((run / "run.json").read_text())["status"] == "finished"
    policy = load_policy(run)
    assert policy.env_id == "InvertedPendulum-v5" and policy.metadata["training"]["steps"] == 400


def test_same_seed_gives_the_same_run(tmp_path):
    a = Trainer(_config(seed=3), tmp_path / "a", show_progress=False).run()
    b = Trainer(_config(seed=3), tmp_path / "b", show_progress=False).run()
    assert a["eval_returns"] == b["eval_returns"] and a["learning_curve"] == b["learning_curve"]
    wa, wb = (load_checkpoint(tmp_path / r)["agent"]["actor"] for r in ("a", "b"))
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0)


def test_existing_run_is_not_overwritten(tmp_path):
    Trainer(_config(steps=150), tmp_path / "run", show_progress=False).run()
    with pytest.raises(DimctrlError, match="already holds a run; pass --resume"):
        Trainer(_config(steps=150), tmp_path / "run", show_progress=False)


def test_resume_extends_a_finished_run(tmp_path):
    Trainer(_config(steps=300), tmp_path / "run", show_progress=False).run()
    summary = Trainer.resume(tmp_path / "run", steps=500, show_progress=False).run()
    ckpt = load_checkpoint(tmp_path / "run")
    assert summary["steps"] == 500 and ckpt["buffer"]["size"] == 500 and summary["updates"] == 401


def test_corrupt_checkpoint_is_reported(tmp_path):
    Trainer(_config(steps=150), tmp_path / "run", show_progress=False).run()
    path = tmp_path / "run" / "checkpoint.pt"
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ArtifactError, match="corrupt checkpoint"):
        Trainer.resume(tmp_path / "run")


def _start(run, steps, extra=()):
    cmd = [sys.executable, "-m", "dimctrl.cli", "pretrain", "--env", "InvertedPendulum-v5", "--steps", str(steps)]
    cmd += ["--checkpoint-every", "300", "--out", str(run), *TINY_FLAGS, *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_checkpoint(run, proc, timeout=120):
    deadline = time.time() + timeout
    while not (run / "checkpoint.pt").exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "no checkpoint appeared"
        time.sleep(0.05)
    time.sleep(0.5)  # let it run on past the checkpoint, so the kill loses steps


def _csv_steps(path):
    with path.open() as f:
        return [int(r["step"]) for r in csv.DictReader(f)]


def test_killed_run_resumes_to_the_right_step_count_and_buffer(tmp_path):
    run = tmp_path / "run"
    proc = _start(run, 1500)
    _wait_for_checkpoint(run, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = load_checkpoint(run)["progress"]["step"]
    assert 300 <= killed_at < 1500 and killed_at % 300 == 0
    out = tmp_path / "summary.json"
    done = subprocess.run(
        [sys.executable, "-m", "dimctrl.cli", "pretrain", "--resume", str(run), "--no-progress", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads(out.read_text())
    ckpt = load_checkpoint(run)
    assert summary["steps"] == 1500 and ckpt["progress"]["step"] == 1500
    assert ckpt["buffer"]["size"] == 1500 and summary["updates"] == 1500 - 100 + 1
    steps = _csv_steps(run / "train.csv")
    assert steps == sorted(set(steps)) and steps[-1] == 1500  # no step logged twice


@pytest.mark.skipif(os.name != "posix", reason="POSIX signals")
def test_interrupt_writes_a_checkpoint_at_the_current_step(tmp_path):
    run = tmp_path / "run"
    proc = _start(run, 100_000)
    _wait_for_checkpoint(run, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "--resume" in err
    status = json.loads((run / "run.json").read_text())
    ckpt = load_checkpoint(run)
    assert status["status"] == "interrupted"
    assert ckpt["progress"]["step"] == status["step"] == ckpt["buffer"]["size"] > 300


def test_init_from_starts_with_the_other_runs_agent_and_checks_the_env(tmp_path):
    import torch

    from dimctrl.errors import DimctrlError

    Trainer(_config(steps=300), tmp_path / "base", show_progress=False).run()
    fine = Trainer(
        _config(steps=150, init_from=str(tmp_path / "base"), scenario="ip-weak-actuator"),
        tmp_path / "fine",
        show_progress=False,
    )
    base_actor = Trainer.resume(tmp_path / "base", show_progress=False).agent.actor.state_dict()
    for name, value in fine.agent.actor.state_dict().items():
        assert torch.equal(value, base_actor[name]), name
    summary = fine.run()
    assert summary["steps"] == 150
    with pytest.raises(DimctrlError, match="that run trained InvertedPendulum-v5"):
        Trainer(
            TrainConfig(env_id="Hopper-v5", steps=10, sac=TINY_SAC, init_from=str(tmp_path / "base")),
            tmp_path / "bad",
            show_progress=False,
        )


def test_init_from_a_policy_artifact_takes_its_actor_with_fresh_critics(tmp_path):
    import torch

    from dimctrl.artifacts import load_policy
    from dimctrl.config import SACConfig
    from dimctrl.errors import DimctrlError

    shipped = load_policy("dim-sac-InvertedPendulum-v5")
    sac = SACConfig(hidden=tuple(shipped.actor.hidden), batch_size=32)
    cfg = dataclasses.replace(_config(steps=10, init_from="dim-sac-InvertedPendulum-v5"), sac=sac)
    fine = Trainer(cfg, tmp_path / "fine", show_progress=False)
    for name, value in fine.agent.actor.state_dict().items():
        assert torch.equal(value, shipped.actor.state_dict()[name]), name
    with pytest.raises(DimctrlError, match="its actor is"):
        Trainer(_config(steps=10, init_from="dim-sac-InvertedPendulum-v5"), tmp_path / "bad", show_progress=False)
    with pytest.raises(DimctrlError, match="neither a run folder nor a policy artifact"):
        Trainer(_config(steps=10, init_from=str(tmp_path / "nothing")), tmp_path / "bad2", show_progress=False)


def _crash_at(trainer, step):
    """Make the trainer's environment raise at ``step``, as a bad reset or a simulator error would."""
    inner = trainer.env.step
    count = {"n": 0}

    def step_or_crash(action):
        count["n"] += 1
        if count["n"] == step:
            raise RuntimeError("simulator exploded")
        return inner(action)

    trainer.env.step = step_or_crash


def test_a_crash_marks_the_run_failed_not_running(tmp_path):
    trainer = Trainer(_config(steps=300), tmp_path / "run", show_progress=False)
    _crash_at(trainer, 50)
    with pytest.raises(RuntimeError, match="simulator exploded"):
        trainer.run()
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["status"] == "failed" and "simulator exploded" in record["error"]


def test_a_run_that_died_before_its_first_checkpoint_can_be_resumed(tmp_path):
    trainer = Trainer(_config(steps=300, checkpoint_every=1000), tmp_path / "run", show_progress=False)
    _crash_at(trainer, 120)
    with pytest.raises(RuntimeError):
        trainer.run()
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    with pytest.raises(DimctrlError, match="already holds a run; pass --resume"):
        Trainer(_config(steps=300), tmp_path / "run", show_progress=False)
    summary = Trainer.resume(tmp_path / "run", show_progress=False).run()  # starts again from step 0
    assert summary["steps"] == 300 and load_checkpoint(tmp_path / "run")["buffer"]["size"] == 300
    assert _csv_steps(tmp_path / "run" / "train.csv") == list(range(50, 301, 50))  # logged once


def test_a_second_process_cannot_train_the_same_run(tmp_path):
    run = tmp_path / "run"
    Trainer(_config(steps=150), run, show_progress=False).run()
    holder = subprocess.Popen(  # another process holding the run's lock, as a running pretrain does
        [sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'a+'); f.write('4242'); f.flush(); "
         "fcntl.flock(f, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(60)", str(run / "run.lock")],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = (run / "checkpoint.pt").read_bytes()
        with pytest.raises(DimctrlError, match=r"being trained by another process \(pid 4242\)"):
            Trainer.resume(run, steps=300, show_progress=False).run()
        assert (run / "checkpoint.pt").read_bytes() == before
    finally:
        holder.kill()
        holder.wait()


def test_a_resume_from_a_checkpoint_that_moved_on_is_refused(tmp_path):
    run = tmp_path / "run"
    Trainer(_config(steps=150), run, show_progress=False).run()
    first = Trainer.resume(run, steps=300, show_progress=False)
    second = Trainer.resume(run, steps=450, show_progress=False)
    first.run()
    with pytest.raises(DimctrlError, match=r"checkpoint changed since it was loaded \(step 150 -> 300\)"):
        second.run()
    assert load_checkpoint(run)["progress"]["step"] == 300
