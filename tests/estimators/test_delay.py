"""The action delay's identification: a bank of one-step predictors with a free gain."""

from __future__ import annotations

import numpy as np
import pytest

from dimctrl.estimators.delay import DelayConfig, DelayEstimator


def _linear_plant(delay: int, gain: float, steps: int, seed: int, prior: int = 0, m: int = 2):
    """x' = x + gain B a_{k-delay} with random actions; returns the estimator's delay after each step."""
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(4, m))

    def model(states, actions):  # the nominal model: gain 1
        return states + actions @ B.T

    est = DelayEstimator(DelayConfig(), prior=prior)
    x, sent, rest, found = np.zeros(4), [], np.zeros(m), []
    for _ in range(steps):
        a = rng.uniform(-1, 1, size=m)
        sent.append(a)
        applied = sent[-1 - delay] if delay < len(sent) else rest
        x_next = x + gain * B @ applied
        est.observe(x, x_next, sent, rest, model, np.ones(4))
        found.append(est.delay)
        x = x_next
    return found


@pytest.mark.parametrize("delay", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_delay_up_to_four_is_found_on_a_linear_plant_within_its_own_steps_plus_one(delay, seed):
    found = _linear_plant(delay, 1.0, 30, seed)
    assert found[delay] == delay and set(found[delay:]) == {delay}  # found at the step its first action lands


@pytest.mark.parametrize("gain", [0.3, 0.5, 2.0, 5.0])
def test_a_weaker_or_stronger_motor_is_not_taken_for_a_delay(gain):
    for seed in range(5):
        assert set(_linear_plant(0, gain, 40, seed)) == {0}


def test_a_told_delay_is_where_it_starts_and_a_wrong_one_is_left_within_steps():
    assert set(_linear_plant(2, 1.0, 30, 0, prior=2)) == {2}
    found = _linear_plant(0, 1.0, 30, 0, prior=3)
    assert found[2] == 0 and set(found[2:]) == {0}


def test_a_constant_command_never_moves_it():
    est = DelayEstimator(DelayConfig(), prior=1)
    a = np.array([0.5])
    for _ in range(20):
        est.observe(np.zeros(2), np.array([0.5, 0.0]), [a] * 5, a, lambda s, u: s + np.c_[u, 0 * u], np.ones(2))
    assert est.delay == 1 and est.moves == 0


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="memory"):
        DelayConfig(memory=1.0)
    with pytest.raises(ValueError, match="max_delay"):
        DelayConfig(max_delay=-1)
    with pytest.raises(ValueError, match="max_gain"):
        DelayConfig(max_gain=0.0)


def _first_steps(delay: int, steps: int, seed: int = 0) -> list[bool]:
    """:attr:`DelayEstimator.unsettled` after each of a linear plant's first steps."""
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(4, 1))
    est = DelayEstimator(DelayConfig())
    x, sent, rest, unsettled = np.zeros(4), [], np.zeros(1), []
    for _ in range(steps):
        sent.append(rng.uniform(0.5, 1.0, size=1))
        applied = sent[-1 - delay] if delay < len(sent) else rest
        x_next = x + B @ applied
        est.observe(x, x_next, sent, rest, lambda s, u: s + u @ B.T, np.ones(4))
        unsettled.append(est.unsettled)
        x = x_next
    return unsettled


def test_a_step_that_a_not_yet_arrived_action_explains_is_unsettled_until_the_first_action_lands():
    # Without a delay the first action's effect shows at once: nothing is left open.
    assert _first_steps(0, 6) == [False] * 6
    # With one of two steps the robot rests at first; the delay in use says the rest was
    # applied (the bank moves at once), so the gear is not misread there either; once the
    # first action lands the candidates that said "nothing arrived" are refuted.
    for delay in (1, 2):
        assert not any(_first_steps(delay, 6)[delay:])


def test_a_robot_that_barely_responds_in_its_first_step_leaves_open_whether_the_action_arrived():
    # The motor at 0.03x: the bank keeps delay 0 (a gear near zero explains the step), but a
    # candidate that says no action has arrived yet explains it about as well: unsettled.
    B, a, model = np.ones((3, 1)), np.array([0.8]), (lambda s, u: s + u @ np.ones((1, 3)))
    est = DelayEstimator(DelayConfig())
    est.observe(np.zeros(3), 0.03 * B @ a, [a], np.zeros(1), model, np.ones(3))
    assert est.delay == 0 and est.unsettled
    # The same step where the robot moved as the action says: settled.
    est = DelayEstimator(DelayConfig())
    est.observe(np.zeros(3), B @ a, [a], np.zeros(1), model, np.ones(3))
    assert est.delay == 0 and not est.unsettled


def test_a_delay_that_explains_all_but_a_sliver_is_kept_whatever_the_others_do_in_the_sliver():
    # Delay 1 under a command of period 3 with a little drift, so that the action sent four
    # steps back is nearly the one applied; the plant's response leans towards that older one
    # in the drift, as a model error might. Candidate 4 then errs less in what is left, but
    # delay 1 explains all but a sliver and stays (with explained=0 the bank moves to 4).
    def run(explained: float) -> list[int]:
        rng = np.random.default_rng(0)
        B = rng.normal(size=(4, 1))
        cycle = np.array([[-2.4], [0.26], [2.1]])
        est = DelayEstimator(DelayConfig(explained=explained), prior=1)
        x, sent, rest, found = np.zeros(4), [], np.zeros(1), []
        for k in range(100):
            sent = [*sent[-4:], cycle[k % 3] + 0.01 * rng.normal(size=1)]
            applied = sent[-2] if len(sent) > 1 else rest
            older = sent[-5] if len(sent) > 4 else applied
            x_next = x + B @ (applied + 0.9 * (older - applied))
            est.observe(x, x_next, sent, rest, lambda s, u: s + u @ B.T, np.ones(4))
            found.append(est.delay)
            x = x_next
        return found

    assert set(run(1e-3)) == {1}
    assert 4 in run(0.0)


@pytest.mark.parametrize("max_gain", [5.0, 1e9])
def test_a_small_first_action_cannot_claim_a_large_push_by_a_large_gain(max_gain):
    # Delay 0; the robot answers the first, small action weakly (0.1x) and the next, large one
    # strongly (2x): one gain for both leaves an error, while a delay of 1 with a free gain of
    # 40 would explain the large push as the small action arriving late.
    B = np.array([1.0, 0.5, -0.3, 0.2])
    est = DelayEstimator(DelayConfig(max_gain=max_gain))
    x, sent, rest = np.zeros(4), [], np.zeros(1)
    for a, c in ((0.05, 0.1), (1.0, 2.0)):
        sent.append(np.array([a]))
        x_next = x + c * B * a
        est.observe(x, x_next, sent, rest, lambda s, u: s + u @ B[None], np.ones(4))
        x = x_next
    assert est.delay == (0 if max_gain == 5.0 else 1)
