"""The learned reward, the learned termination and the user's termination function."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest
import torch

import dimctrl
from dimctrl.config import FitConfig
from dimctrl.errors import DimctrlError
from dimctrl.models.data import collect, smooth_random_actor
from dimctrl.models.outcomes import (
    Outcomes,
    RewardModel,
    TerminationModel,
    fit_outcomes,
    resolve,
    score_termination,
    user_termination,
)
from dimctrl.models.tasks import task_functions

FIT = FitConfig(max_epochs=60, patience=5)


def _random_data(env_id: str, steps: int, seed: int = 0):
    env = dimctrl.make_env(env_id, seed=seed)
    rng = np.random.default_rng(seed)
    box = env.action_space
    data = collect(env, steps, smooth_random_actor(box.low, box.high, rng), seed=seed, rng=rng)
    env.close()
    return data.split_episodes(0.25, np.random.default_rng(seed))


def test_the_learned_reward_predicts_reachers_known_reward_on_held_out_episodes():
    train, test = _random_data("Reacher-v5", 6000)
    parts, scores = fit_outcomes(train, test, FIT, seed=0)
    error = scores["reward"]["holdout_error"]
    print(f"Reacher reward model: held-out error {error:.4f} of the variance, rmse {scores['reward']['rmse']:.4f}")
    assert error < 0.05  # a reward model that predicted the mean would score 1.0
    # Against the task's own function on the held-out rows (the environment's reward is the same one).
    known = task_functions("Reacher-v5")
    assert known is not None
    s, a, s2 = (torch.as_tensor(x, dtype=torch.float32) for x in (test.obs, test.action, test.next_obs))
    with torch.no_grad():
        gap = (parts["reward"](s, a, s2) - known.reward(s, a, s2)).abs()
    spread = float(np.std(test.reward))
    assert float(gap.median()) < 0.1 * spread, (float(gap.median()), spread)
    assert "termination" not in parts  # Reacher never terminates: no classifier


def test_the_termination_classifier_tells_hoppers_falls_on_held_out_episodes():
    train, test = _random_data("Hopper-v5", 8000)
    parts, scores = fit_outcomes(train, test, FIT, seed=0)
    done = scores["termination"]
    print(
        f"Hopper termination classifier: accuracy {done['accuracy']:.4f}, balanced {done['balanced_accuracy']:.4f}, "
        f"precision {done['precision']}, recall {done['recall']} ({done['terminations']} of {done['rows']} rows)"
    )
    assert done["terminations"] >= 30  # random actions make it fall often enough to score
    assert done["accuracy"] > 0.98 and done["balanced_accuracy"] > 0.8
    # It agrees with the known health check on the held-out next states.
    known = task_functions("Hopper-v5")
    assert known is not None
    s2 = torch.as_tensor(test.next_obs, dtype=torch.float32)
    with torch.no_grad():
        agree = (parts["termination"](s2) == known.terminated(s2)).float().mean()
    assert float(agree) > 0.97


def test_a_classifier_that_saw_no_termination_says_never_and_nan_states_end():
    model = TerminationModel(3)
    states = torch.tensor([[0.0, 1.0, 2.0], [float("nan"), 0.0, 0.0]])
    assert model(states).tolist() == [False, True]


def test_score_termination_counts():
    s = score_termination(np.array([1, 0, 1, 0], bool), np.array([1, 1, 0, 0], bool))
    assert (s.accuracy, s.balanced_accuracy, s.precision, s.recall) == (0.5, 0.5, 0.5, 0.5)
    assert score_termination(np.zeros(3, bool), np.zeros(3, bool)).recall is None


def test_the_reward_model_is_differentiable_in_the_next_state():
    model = RewardModel(4, 1)
    s2 = torch.zeros(2, 4, requires_grad=True)
    model(torch.zeros(2, 4), torch.zeros(2, 1), s2).sum().backward()
    assert s2.grad is not None and torch.isfinite(s2.grad).all()


def test_auto_picks_known_never_or_learned_by_task():
    assert resolve("Hopper-v5", "auto", "auto") == ("known", "known")
    assert resolve("dmc:cartpole-balance", "auto", "auto") == ("learned", "never")
    assert resolve("Walker2d-v5", "auto", "auto") == ("learned", "learned")
    assert resolve("Hopper-v5", "learned", "m:f") == ("learned", "m:f")
    with pytest.raises(DimctrlError, match=r"knows the reward and termination of .* not of Walker2d-v5"):
        resolve("Walker2d-v5", "known", "auto")
    with pytest.raises(DimctrlError, match="--reward 'guess'"):
        resolve("Walker2d-v5", "guess", "auto")
    with pytest.raises(DimctrlError, match="--termination 'sometimes'"):
        resolve("Walker2d-v5", "auto", "sometimes")


def test_outcomes_skip_the_classifier_until_a_termination_is_seen():
    train, _ = _random_data("Reacher-v5", 400)
    outcomes = Outcomes("Reacher-v5", 10, 2, "learned", "learned", torch.device("cpu"))
    outcomes.refit(train, FitConfig(max_epochs=2), seed=0)
    assert set(outcomes.reports) == {"reward"}
    assert not bool(outcomes.terminated(torch.zeros(5, 10)).any())


# -- the user's termination function ------------------------------------------------------------


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    (tmp_path / "my_robot_terms.py").write_text(
        textwrap.dedent(
            """
            import numpy as np
            calls = []

            def fallen(obs):
                calls.append(obs.shape)
                return obs[:, 0] < 0.8

            def two_args(obs, other):
                return obs[:, 0] < 0.8

            def scores(obs):
                return obs[:, 0]

            def one_bool(obs):
                return bool(obs[0, 0] < 0.8)

            def broken(obs):
                raise KeyError("height")
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "my_robot_terms"
    sys.modules.pop("my_robot_terms", None)


SAMPLE = np.random.default_rng(0).normal(1.0, 0.3, (32, 17))


def test_a_good_termination_function_is_returned(user_module):
    fn = user_termination(f"{user_module}:fallen", SAMPLE)
    assert fn(SAMPLE).dtype == np.bool_


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("no_such_module_xyz:f", "cannot import module 'no_such_module_xyz'"),
        ("{m}:missing", "has no function 'missing'"),
        ("{m}:two_args", "must take one argument"),
        ("{m}:scores", "returned float64 values; it must return booleans"),
        ("{m}:one_bool", r"returned shape \(\) for 32 observations"),
        ("{m}:broken", "raised KeyError on a \\(32, 17\\) batch"),
        ("{m}", "expected auto, known, learned, never or module:function"),
    ],
)
def test_a_bad_termination_function_is_refused_by_name(user_module, name, message):
    with pytest.raises(DimctrlError, match=message):
        user_termination(name.format(m=user_module), SAMPLE)
