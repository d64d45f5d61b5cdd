import dataclasses

import numpy as np
import pytest
import torch

from dimctrl.bench.learning_curves import (
    GENERIC,
    budget,
    curves_config,
    first_reaching,
    markdown,
    parse_steps,
    run_benchmark,
    run_config,
    zoomed_budget,
)
from dimctrl.models.scoring import score

from ..models.conftest import linear_system_data


def test_score_is_zero_for_the_true_model_and_one_for_no_change():
    data, A, B, c = linear_system_data()
    train, test = data.split_episodes(0.2, np.random.default_rng(0))
    At, Bt, ct = (torch.as_tensor(x, dtype=torch.float32) for x in (A, B, c))
    true = score(lambda s, ap, a: s @ At.T + a @ Bt.T + ct, train, test, horizon=5)
    assert true["one_step"] < 1e-8 and true["k_step"] < 1e-8 and true["k_step_windows"] > 0
    still = score(lambda s, ap, a: s, train, test, horizon=5)
    assert 0.7 < still["one_step"] < 1.3 and 0.7 < still["k_step"] < 1.3


def test_score_leaves_out_a_coordinate_held_constant_but_for_rare_spikes():
    from ..models.conftest import with_rare_coordinate

    data, A, B, c = linear_system_data()
    train, test = with_rare_coordinate(data).split_episodes(0.2, np.random.default_rng(0))
    At, Bt, ct = (torch.as_tensor(x, dtype=torch.float32) for x in (A, B, c))

    def true_but_constant_force(s, ap, a):  # a model that predicts the spike coordinate constant
        return torch.cat([s[:, :4] @ At.T + a @ Bt.T + ct, s[:, 4:]], 1)

    result = score(true_but_constant_force, train, test, horizon=5)
    assert result["one_step"] < 1e-8 and result["k_step"] < 1e-8  # 0.2 from the spikes alone before


def test_first_reaching_and_step_budgets():
    curve = [[500, 10.0], [1000, 960.0], [1500, 900.0]]
    assert first_reaching(curve, 950) == 1000 and first_reaching(curve, 1000) is None
    assert parse_steps(["dim-sac=50"], ("sac", "dim-sac")) == {"dim-sac": 50}
    with pytest.raises(ValueError, match="ALGO=N"):
        parse_steps(["ppo=5"], ("sac",))


def test_run_configs_match_update_ratios_and_mbpos_task_settings():
    cfg = curves_config("Hopper-v5", "quick", utd=7)
    assert run_config(cfg, "sac", 0).updates_per_step == 1
    runs = {a: run_config(cfg, a, 1) for a in ("sac-utd", "mbpo", "mnm", "dim-sac")}
    assert {r.updates_per_step for r in runs.values()} == {7}
    assert [r.algo for r in runs.values()] == ["sac", "mbpo", "mnm", "dim-sac"]
    mbpo = runs["mbpo"]
    assert mbpo.mbpo.epoch_length == 1000 and mbpo.mbpo.rollout_schedule == (20, 100, 1, 15)
    assert mbpo.sac.target_entropy == -1.0 and runs["sac-utd"].sac.target_entropy is None
    assert all(r.learning_starts == 5000 for r in runs.values())
    assert budget(cfg, "sac") == 60_000 and budget(cfg, "dim-sac") == 15_000
    with pytest.raises(ValueError, match="unknown algorithm"):
        run_config(cfg, "ppo", 0)
    with pytest.raises(ValueError, match="unknown preset"):
        curves_config("Hopper-v5", "huge")
    with pytest.raises(ValueError, match=r"no settings for Reacher-v5.*quick preset takes any task"):
        curves_config("Reacher-v5", "paper")
    generic = curves_config("dmc:cartpole-swingup", algos=("sac", "dim-sac-learned", "mbpo-learned"))
    assert generic.settings == GENERIC
    learned = run_config(generic, "dim-sac-learned", 0)
    assert (learned.algo, learned.reward, learned.updates_per_step) == ("dim-sac", "learned", GENERIC.utd)
    assert run_config(generic, "mbpo-learned", 0).algo == "mbpo"


def test_learning_curves_end_to_end_resume_and_report(tmp_path):
    cfg = curves_config("InvertedPendulum-v5", algos=("sac", "mbpo"), seeds=(0,), steps=250, sac_steps=250,
                        utd=1, eval_every=125, learning_starts=150)  # fmt: skip
    cfg = dataclasses.replace(cfg, eval_episodes=1)
    cfg = dataclasses.replace(cfg, settings=dataclasses.replace(cfg.settings, epoch_length=50))
    result = run_benchmark(cfg, tmp_path, workers=1)
    assert set(result["algos"]) == {"sac", "mbpo"} and result["failed"] == {}
    row = result["algos"]["mbpo"]
    assert row["budget"] == 250 and [s for s, _ in row["curves"]["0"]] == [125, 250] and row["updates_per_s"] > 0
    table = markdown(result)
    assert "| mbpo | 1 | 250 |" in table and "steps to threshold" in table
    # A second run with the same folder recomputes nothing: the records are read back.
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "cells").iterdir()}
    again = run_benchmark(cfg, tmp_path, workers=1)
    assert again["algos"]["mbpo"]["curves"] == row["curves"]
    assert stamps == {p.name: p.stat().st_mtime_ns for p in (tmp_path / "cells").iterdir()}


def test_a_recorded_run_from_before_a_setting_existed_is_still_that_run():
    from dimctrl.bench.learning_curves import same_run
    from dimctrl.config import to_dict

    cfg = curves_config("InvertedPendulum-v5")
    current = {"config": to_dict(run_config(cfg, "dim-sac", 0)), "run_dir": "runs/x"}
    older = {"config": {k: v for k, v in current["config"].items() if k not in ("policy", "increment_limit")},
             "run_dir": "runs/x"}  # fmt: skip
    assert same_run(older, current)
    incremental = {"config": to_dict(run_config(cfg, "dim-sac-inc", 0)), "run_dir": "runs/x"}
    assert not same_run(older, incremental)  # the record is the absolute-policy run
    assert not same_run({**older, "run_dir": "runs/y"}, current)
    assert not same_run({"config": {"no_such_field": 1}}, current)
    dyna = current["config"]["dyna"]
    before_losses = dict(current["config"])
    before_losses["dyna"] = {k: v for k, v in dyna.items() if k != "oracle"}
    before_losses["dyna"]["model"] = {k: v for k, v in dyna["model"].items() if k != "loss"}
    assert same_run({"config": before_losses, "run_dir": "runs/x"}, current)


def test_model_variants_of_dim_sac():
    from dimctrl.bench.learning_curves import base_algo

    cfg = curves_config("InvertedDoublePendulum-v5")
    plain, nll, oracle = (run_config(cfg, a, 0) for a in ("dim-sac", "dim-sac-nll", "dim-sac-oracle"))
    assert plain.dyna.model.loss == "mse" and not plain.dyna.oracle
    assert nll.dyna.model.loss == "nll" and not nll.dyna.oracle
    assert oracle.dyna.oracle and oracle.dyna.model.loss == "mse"
    assert {nll.algo, oracle.algo} == {"dim-sac"} and nll.steps == plain.steps
    assert [base_algo(a) for a in ("dim-sac-inc", "dim-sac-nll", "sac-utd-inc", "mnm")] == [
        "dim-sac", "dim-sac", "sac-utd", "mnm",
    ]  # fmt: skip


def test_a_budget_that_dwarfs_the_others_gets_a_zoomed_panel():
    assert zoomed_budget([20_000, 6000, 6000, 6000]) == 6000
    assert zoomed_budget([60_000, 15_000, 4000]) == 15_000
    assert zoomed_budget([8000, 6000]) is None and zoomed_budget([6000, 6000]) is None
