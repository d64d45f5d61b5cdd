import numpy as np
import pytest
import torch

from dimctrl.bench.learning_curves import CurvesConfig, first_reaching, parse_steps, run_config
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


def test_first_reaching_and_step_budgets():
    curve = [[500, 10.0], [1000, 960.0], [1500, 900.0]]
    assert first_reaching(curve, 950) == 1000 and first_reaching(curve, 1000) is None
    assert parse_steps(100, ["dim-sac=50"], ("sac", "dim-sac")) == {"sac": 100, "dim-sac": 50}
    with pytest.raises(ValueError, match="ALGO=N"):
        parse_steps(100, ["ppo=5"], ("sac",))


def test_run_configs_match_update_ratios():
    cfg = CurvesConfig(utd=7)
    assert run_config(cfg, "sac", 0).updates_per_step == 1
    utd, dim = run_config(cfg, "sac-utd", 1), run_config(cfg, "dim-sac", 1)
    assert utd.updates_per_step == dim.updates_per_step == 7 and utd.algo == "sac" and dim.algo == "dim-sac"
    with pytest.raises(ValueError, match="unknown algorithm"):
        run_config(cfg, "ppo", 0)
