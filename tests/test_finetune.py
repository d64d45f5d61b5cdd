"""dimctrl finetune: end to end on a tiny budget, and its errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dimctrl.envs import make_env
from dimctrl.errors import DimctrlError
from dimctrl.finetune import FinetuneConfig, controller_config, plot, run
from tests.conftest import IP_POLICY


def test_every_controller_runs_and_is_recorded(ip_artifact, tmp_path):
    five = ("none", "gain", "lqr", "mpc", "lqr-drift")
    cfg = FinetuneConfig(str(ip_artifact), "ip-weak-actuator", controllers=five, episodes=2, max_steps=30)
    result = run(cfg)
    assert result["env_id"] == "InvertedPendulum-v5" and tuple(result["controllers"]) == five
    assert controller_config("lqr-drift", cfg.residual).cancel_drift and not cfg.residual.cancel_drift
    mfac = run(FinetuneConfig(policy=str(ip_artifact), scenario="ip-weak-actuator", controllers=("mfac",),
                              episodes=1, max_steps=30))["controllers"]["mfac"]  # fmt: skip
    assert mfac["steps"] == [30] and mfac["identified_gain"] is None
    for name, row in result["controllers"].items():
        assert row["steps"] == [30, 30] and len(row["returns"]) == 2 and row["latency_us_median"] > 0
        assert len(row["error_trace"]) == 30 and np.isfinite(row["tracking_rms"])
        assert (row["identified_gain"] is None) == (name == "none")
    assert abs(result["controllers"]["lqr"]["identified_gain"][0] - 0.3) < 0.05
    rows = result["controllers"]
    assert all(0.0 <= r["at_limit_share"] <= 1.0 for r in rows.values())
    assert rows["gain"]["at_limit_share"] >= rows["none"]["at_limit_share"]  # a_d / 0.3 reaches the limit sooner
    assert plot(result, tmp_path / "f.png").stat().st_size > 0


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="controllers"):
        FinetuneConfig(controllers=("pid",))
    with pytest.raises(ValueError, match="solve_iterations"):
        FinetuneConfig(solve_iterations=0)


def test_an_iteration_bound_replaces_the_mpcs_time_limit():
    import dimctrl.finetune as finetune

    cfg = FinetuneConfig("dim-sac-InvertedDoublePendulum-v5", "idp-damped", controllers=("h-mpc",), episodes=1,
                         max_steps=5, solve_iterations=7)  # fmt: skip
    ctrl, _ = finetune.horizon_controller(cfg, "h-mpc")
    assert ctrl.loop.mpc.max_iter == 7 and ctrl.loop.mpc.time_limit >= 3600
    result = run(cfg)
    assert result["solve_iterations"] == 7 and result["controllers"]["h-mpc"]["steps"] == [5]
    default, _ = finetune.horizon_controller(FinetuneConfig(controllers=("h-mpc",)), "h-mpc")
    assert default.loop.mpc.time_limit == 0.005


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "dimctrl.cli", *args], capture_output=True, text=True, timeout=300)


def test_cli_end_to_end_and_clear_errors(ip_artifact, tmp_path):
    out = tmp_path / "ft.json"
    r = _cli("finetune", "--policy", str(ip_artifact), "--scenario", "ip-weak-actuator", "--controller", "none,lqr",
             "--episodes", "1", "--max-steps", "20", "--json", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert set(json.loads(out.read_text())["controllers"]) == {"none", "lqr"} and (tmp_path / "ft.png").exists()
    r = _cli("finetune", "--policy", str(tmp_path / "nothing-here"), "--episodes", "1")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "nothing-here" in r.stderr
    r = _cli("finetune", "--policy", str(ip_artifact), "--scenario", "no-such-scenario")
    assert r.returncode == 2 and "unknown scenario 'no-such-scenario'" in r.stderr
    r = _cli("finetune", "--policy", str(ip_artifact), "--controller", "pid")
    assert r.returncode == 2 and "controllers must be among" in r.stderr


def test_evaluate_matrix_recovery_markdown_and_heatmap(ip_artifact, tmp_path):
    from dimctrl.evaluate import EvaluateConfig, markdown, recovery, scenario_cost
    from dimctrl.evaluate import plot as heatmap
    from dimctrl.evaluate import run as evaluate

    assert recovery(80.0, 60.0, 100.0, 0.05) == pytest.approx(0.5)
    assert recovery(50.0, 60.0, 100.0, 0.05) == pytest.approx(-0.25)
    assert recovery(99.0, 98.0, 100.0, 0.05) is None  # costs 2%: nothing to recover
    base = FinetuneConfig(policy=str(ip_artifact), controllers=("lqr",), episodes=1, max_steps=15)
    cfg = EvaluateConfig(base=base, scenarios="ip-weak*,ip-strong*", baselines=(("sac", str(IP_POLICY)),))
    result = evaluate(cfg)
    assert list(result["scenarios"]) == ["ip-strong-actuator", "ip-weak-actuator"]
    assert result["controllers"] == ["none", "lqr", "sac"] and result["nominal_return"] == 15.0
    table = markdown(result)
    assert "| ip-weak-actuator | 0% | 15.0 | 15.0 | 15.0 |" in table  # 15 steps survived: no loss, no ratio
    loss, ratio = scenario_cost(result, "ip-strong-actuator")
    alone = result["scenarios"]["ip-strong-actuator"]["none"]["tracking_rms"]
    assert loss == 0.0 and ratio == pytest.approx(alone / result["nominal_tracking_rms"])
    assert f"| ip-strong-actuator | {ratio:.1f} | {alone:.3f} |" in table
    assert set(result["nominal"]) == {"none", "lqr"}  # controllers on the nominal robot; no baselines
    assert "| nominal robot | - | 15.0 | 15.0 | - |" in table
    tracked = [result["nominal"][c]["tracking_rms"] for c in ("none", "lqr")]
    assert f"| nominal robot | 1.0 | {tracked[0]:.3f} | {tracked[1]:.3f} | - |" in table
    assert heatmap(result, tmp_path / "h.png").stat().st_size > 0
    result["scenarios"]["ip-weak-actuator"]["lqr"]["returns"] = [10.0, 20.0]  # t(0.975, 1) = 12.706
    assert "| ip-weak-actuator | 0% | 15.0 | 15.0 ± 63.5 | 15.0 |" in markdown(result)


def test_evaluate_unknown_glob_lists_the_scenarios(ip_artifact):
    from dimctrl.errors import DimctrlError
    from dimctrl.evaluate import matching_scenarios

    with pytest.raises(DimctrlError, match=r"no scenario for InvertedPendulum-v5 matches 'zzz'.*ip-damped"):
        matching_scenarios("InvertedPendulum-v5", "zzz")


def test_default_run_uses_the_shipped_policy_and_model():
    from dimctrl.artifacts import load_model
    from dimctrl.finetune import DEFAULT_POLICY

    cfg = FinetuneConfig(controllers=("none", "gain"), episodes=1, max_steps=25)
    assert cfg.model is None and load_model(DEFAULT_POLICY, "InvertedDoublePendulum-v5") is not None
    result = run(cfg)
    assert result["env_id"] == "InvertedDoublePendulum-v5" and result["scenario"] == "idp-weak-actuator"
    assert abs(result["controllers"]["gain"]["identified_gain"][0] - 0.3) < 0.1


def test_evaluate_takes_scenario_files_beside_globs(ip_artifact, tmp_path):
    from dimctrl.evaluate import EvaluateConfig, matching_scenarios
    from dimctrl.evaluate import run as evaluate

    path = tmp_path / "my-pole.toml"
    path.write_text('env = "InvertedPendulum-v5"\n[body_mass]\npole = 3.0\n')
    assert matching_scenarios("InvertedPendulum-v5", f"ip-weak*,{path}") == {
        "ip-weak-actuator": "ip-weak-actuator",
        "my-pole": str(path),
    }
    base = FinetuneConfig(policy=str(ip_artifact), controllers=("gain",), episodes=1, max_steps=10)
    result = evaluate(EvaluateConfig(base=base, scenarios=str(path)))
    assert list(result["scenarios"]) == ["my-pole"]
    other = tmp_path / "hopper.toml"
    other.write_text('env = "Hopper-v5"\n[body_mass]\ntorso = 2.0\n')
    with pytest.raises(DimctrlError, match="written for Hopper-v5, not for InvertedPendulum-v5"):
        matching_scenarios("InvertedPendulum-v5", str(other))


def test_finetune_refuses_a_negative_seed():
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        FinetuneConfig(seed=-1)


def test_a_warm_up_budget_is_run_and_every_measured_episode_starts_from_it(monkeypatch):
    import dimctrl.finetune as finetune

    seen, starts = [], []
    real_run_episode = finetune.run_episode

    def spy(cfg, name, index, made=None):
        seen.append((cfg.seed + index, cfg.max_steps))
        starts.append(made[0].identification_state()["log_scale"].copy())
        return real_run_episode(cfg, name, index, made)

    monkeypatch.setattr(finetune, "run_episode", spy)
    cfg = FinetuneConfig("dim-sac-InvertedPendulum-v5", "ip-weak-actuator", controllers=("h-mpc",), episodes=2,
                         max_steps=40, warmup_steps=70)  # fmt: skip
    result = run(cfg)
    warm = [s for s in seen if s[0] >= 10_000]
    assert sum(steps for _, steps in warm) == 70 and warm[-1][1] == 30  # two episodes, the last cut at the budget
    assert [s[0] for s in seen if s[0] < 10_000] == [0, 1]
    np.testing.assert_array_equal(starts[-1], starts[-2])  # both measured episodes start from the warm-up's state
    assert result["warmup_steps"] == 70 and np.any(starts[-1] != 0.0)
    with pytest.raises(ValueError, match="warmup_steps"):
        FinetuneConfig(warmup_steps=-1)


def test_the_identification_state_round_trips_and_names_its_parameters():
    from dimctrl.controllers.horizon import ResidualController
    from dimctrl.errors import ControllerError

    a = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")
    state = a.identification_state()
    state["log_scale"] = np.full_like(state["log_scale"], 0.1)
    state["trusted"], state["selected"] = True, "full"  # the full model's estimate in use
    b = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5")
    b.load_identification(json.loads(json.dumps(state, default=lambda v: v.tolist())))
    np.testing.assert_allclose(b.model.identifier.used_scales, np.exp(0.1))
    other = ResidualController.from_artifact("dim-sac-Hopper-v5")
    with pytest.raises(ControllerError, match="parameters"):
        other.load_identification(state)


def test_the_identification_state_carries_the_twin_correction_and_the_trust_windows():
    from dimctrl.controllers.horizon import ResidualConfig, ResidualController
    from dimctrl.estimators.correction import CorrectionConfig

    config = ResidualConfig(correction=CorrectionConfig(enabled=True))
    a = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config)
    env = make_env("InvertedDoublePendulum-v5", scenario="idp-damped", seed=0)
    obs, _ = env.reset(seed=0)
    a.reset(obs)
    for _ in range(15):
        obs, *_ = env.step(a.compute(obs))
    state = json.loads(json.dumps(a.identification_state(), default=lambda v: v.tolist()))
    assert state["correction"]["updates"] > 0 and len(state["window"]) > 0
    b = ResidualController.from_artifact("dim-sac-InvertedDoublePendulum-v5", config=config)
    b.load_identification(state)
    np.testing.assert_allclose(b.model.correction.theta, a.model.correction.theta)
    np.testing.assert_allclose(b.model.correction.basis, a.model.correction.basis)
    assert b.model.identifier.full.window == a.model.identifier.full.window
    assert list(b.model.correction._window) == list(a.model.correction._window)
    del state["correction"]  # a state saved without one: the correction starts from its prior
    b.load_identification(state)
    assert b.model.correction.updates == 0 and not np.any(b.model.correction.theta)


def test_reacher_reports_the_distance_to_the_target():
    cfg = FinetuneConfig("dim-sac-Reacher-v5", "reacher-weak-actuators", controllers=("none",), episodes=1)
    row = run(cfg)["controllers"]["none"]
    assert 0.0 < row["distance_mean"] < 0.3 and row["distance_return_mean"] == pytest.approx(-50 * row["distance_mean"])


def test_evaluate_refuses_a_malformed_budget():
    r = _cli("evaluate", "--warmup-steps", "1000,lots")
    assert r.returncode == 2 and "--warmup-steps takes comma-separated step counts" in r.stderr
    r = _cli("evaluate", "--warmup-steps", "-5")
    assert r.returncode == 2 and "must be >= 0" in r.stderr


def test_the_learned_twin_settings_run_on_the_shipped_twin():
    cfg = FinetuneConfig("dim-sac-InvertedDoublePendulum-v5", None, controllers=("h-mpc-learned",), episodes=1,
                         max_steps=20)  # fmt: skip
    row = run(cfg)["controllers"]["h-mpc-learned"]
    assert row["steps"] == [20] and np.isfinite(row["return_mean"]) and len(row["identified_gain"]) == 1


def test_the_oracle_predicts_with_each_episodes_draw_of_a_randomised_robot():
    import dimctrl.finetune as finetune

    cfg = FinetuneConfig("dim-sac-InvertedDoublePendulum-v5", "idp-randomized", controllers=("h-oracle",),
                         episodes=2, max_steps=3)  # fmt: skip
    made = finetune.horizon_controller(cfg, "h-oracle")
    gears = []
    for index in range(2):
        finetune.run_episode(cfg, "h-oracle", index, made)
        gears.append(float(made[0].predictor.model.actuator_gear[0, 0]))
        env = make_env("InvertedDoublePendulum-v5", scenario="idp-randomized", seed=index)
        _, info = env.reset(seed=index)
        drawn = env.unwrapped.model.actuator_gear[0, 0]
        env.close()
        assert gears[-1] == pytest.approx(drawn) and info["scenario"]
    assert gears[0] != gears[1]  # two episodes, two robots


def test_evaluate_cells_give_the_same_matrix_in_workers_and_resume_from_their_records(ip_artifact, tmp_path):
    from dimctrl.evaluate import EvaluateConfig, cells
    from dimctrl.evaluate import run as evaluate

    base = FinetuneConfig(policy=str(ip_artifact), controllers=("gain", "h-mpc"), episodes=2, max_steps=30,
                          solve_iterations=200)  # fmt: skip
    cfg = EvaluateConfig(base=base, scenarios="ip-weak*", warmups=(20,))
    keys = [c.key for c in cells(cfg)]
    assert keys == ["nominal/none", "nominal/gain", "nominal/h-mpc", "scenario=ip-weak-actuator/none",
                    "scenario=ip-weak-actuator/gain", "scenario=ip-weak-actuator/h-mpc",
                    "scenario=ip-weak-actuator/h-mpc_20"]  # fmt: skip

    def measured(result):  # all but the solve times, which no two runs share
        rows = {"nominal": result["nominal"], **result["scenarios"]}
        return {r: {c: {k: v for k, v in cell.items() if not k.startswith("latency")} for c, cell in row.items()}
                for r, row in rows.items()}  # fmt: skip

    here = evaluate(cfg)
    spread = evaluate(cfg, tmp_path / "cells", workers=2)
    assert measured(spread) == measured(here)
    assert measured(here)["ip-weak-actuator"]["h-mpc"]["tracking_rms"] > 0
    assert here["controllers"] == ["none", "gain", "h-mpc", "h-mpc@20"]
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "cells").rglob("*.json")}
    assert len(stamps) == len(keys)
    assert evaluate(cfg, tmp_path / "cells") == spread  # read back, nothing recomputed
    assert stamps == {p: p.stat().st_mtime_ns for p in (tmp_path / "cells").rglob("*.json")}


def test_an_evaluation_cell_that_fails_is_named_and_the_others_are_kept(ip_artifact, tmp_path, monkeypatch):
    import dimctrl.evaluate as evaluate_module
    from dimctrl.evaluate import EvaluateConfig

    real_run = evaluate_module.run_finetune

    def flaky(cfg, progress=None):
        if cfg.scenario == "ip-weak-actuator" and cfg.controllers == ("gain",):
            raise RuntimeError("solver exploded")
        return real_run(cfg, progress)

    monkeypatch.setattr(evaluate_module, "run_finetune", flaky)
    base = FinetuneConfig(policy=str(ip_artifact), controllers=("gain",), episodes=1, max_steps=10)
    cfg = EvaluateConfig(base=base, scenarios="ip-weak*")
    with pytest.raises(DimctrlError, match=r"1 evaluation cell\(s\) failed, first scenario=ip-weak-actuator/gain: "
                                           r"RuntimeError: solver exploded"):  # fmt: skip
        evaluate_module.run(cfg, tmp_path)
    records = {str(p.relative_to(tmp_path)): json.loads(p.read_text())["status"] for p in tmp_path.rglob("*.json")}
    assert records == {"nominal/none.json": "done", "nominal/gain.json": "done",
                       "scenario=ip-weak-actuator/none.json": "done",
                       "scenario=ip-weak-actuator/gain.json": "failed"}  # fmt: skip
    monkeypatch.setattr(evaluate_module, "run_finetune", real_run)
    assert evaluate_module.run(cfg, tmp_path)["scenarios"]["ip-weak-actuator"]["gain"]["return_mean"] > 0


def test_a_recorded_evaluation_cell_from_before_a_setting_existed_is_still_that_cell():
    from dimctrl.config import to_dict
    from dimctrl.evaluate import same_cell

    today = {"config": to_dict(FinetuneConfig(controllers=("gain",)))}
    older = {"config": {k: v for k, v in today["config"].items() if k != "solve_iterations"}}
    assert same_cell(older, today)
    bounded = {"config": to_dict(FinetuneConfig(controllers=("gain",), solve_iterations=200))}
    assert not same_cell(older, bounded) and not same_cell({"config": {"nope": 1}}, today)


def test_the_fresh_protocol_builds_a_new_controller_for_every_episode(monkeypatch):
    import dimctrl.finetune as finetune

    controllers, starts = [], []
    real_run_episode = finetune.run_episode

    def spy(cfg, name, index, made=None):
        controllers.append(made[0])  # kept alive, so no two share an id
        starts.append(made[0].identification_state()["log_scale"].copy())
        return real_run_episode(cfg, name, index, made)

    monkeypatch.setattr(finetune, "run_episode", spy)
    kept = dict(policy="dim-sac-InvertedPendulum-v5", scenario="ip-weak-actuator", controllers=("h-mpc",),
                episodes=3, max_steps=40)  # fmt: skip
    run(FinetuneConfig(**kept))
    assert len({id(c) for c in controllers}) == 1 and np.any(
        starts[-1] != 0.0
    )  # one controller, its identification carried
    controllers.clear()
    starts.clear()
    result = run(FinetuneConfig(**kept, fresh=True))
    assert len({id(c) for c in controllers}) == 3 and all(np.all(s == 0.0) for s in starts)  # each episode from nothing
    assert result["fresh"] is True
    with pytest.raises(ValueError, match="exclude each other"):
        FinetuneConfig(fresh=True, warmup_steps=10)
