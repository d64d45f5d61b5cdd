"""Learning checks: minutes each, so marked slow (run with `pytest -m slow`)."""

import pytest

from dimctrl.config import TrainConfig
from dimctrl.training.trainer import Trainer


@pytest.mark.slow
def test_sac_solves_inverted_pendulum_in_20k_steps(tmp_path):
    summary = Trainer(
        TrainConfig(env_id="InvertedPendulum-v5", steps=20_000, seed=0), tmp_path, show_progress=False
    ).run()
    assert summary["eval_return_mean"] >= 950, summary["learning_curve"]
