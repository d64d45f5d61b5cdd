import numpy as np
import pytest
import torch

from dimctrl.training.buffer import ReplayBuffer


def _fill(buf, n, start=0):
    for i in range(start, start + n):
        buf.add(np.full(3, i), np.full(2, -i), float(i), np.full(3, i + 1), i % 7 == 0, np.full(2, -(i - 1)))


def test_fields_come_back_in_their_columns():
    buf = ReplayBuffer(3, 2, 10)
    _fill(buf, 5)
    b = buf.view(buf.storage[:5])
    np.testing.assert_array_equal(b.obs[:, 0].numpy(), np.arange(5))
    np.testing.assert_array_equal(b.next_obs[:, 0].numpy(), np.arange(1, 6))
    np.testing.assert_array_equal(b.action[:, 1].numpy(), -np.arange(5))
    np.testing.assert_array_equal(b.reward.numpy(), np.arange(5))
    np.testing.assert_array_equal(b.terminated.numpy(), [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(b.prev_action[:, 0].numpy(), -(np.arange(5) - 1))


def test_ring_overwrites_the_oldest():
    buf = ReplayBuffer(3, 2, 4)
    _fill(buf, 6)
    assert len(buf) == 4 and buf.pos == 2
    assert sorted(buf.storage[:, 0].tolist()) == [2, 3, 4, 5]


def test_sampling_is_seeded_and_in_range():
    buf = ReplayBuffer(3, 2, 100)
    _fill(buf, 50)
    a = buf.sample(32, torch.Generator().manual_seed(0))
    b = buf.sample(32, torch.Generator().manual_seed(0))
    torch.testing.assert_close(a.obs, b.obs)
    assert a.obs.shape == (32, 3) and a.obs.max() < 50


def test_empty_buffer_refuses_to_sample():
    with pytest.raises(RuntimeError, match="empty"):
        ReplayBuffer(3, 2, 4).sample(1, torch.Generator())


def test_state_round_trip():
    buf = ReplayBuffer(3, 2, 8)
    _fill(buf, 5)
    other = ReplayBuffer(3, 2, 8)
    other.load_state_dict(buf.state_dict())
    assert (other.size, other.pos) == (5, 5)
    torch.testing.assert_close(other.storage, buf.storage)


def test_growing_capacity_unrolls_a_wrapped_ring():
    buf = ReplayBuffer(3, 2, 4)
    _fill(buf, 6)  # holds 2, 3, 4, 5 with the cursor at 2
    bigger = ReplayBuffer(3, 2, 10)
    bigger.load_state_dict(buf.state_dict())
    assert bigger.storage[:4, 0].tolist() == [2, 3, 4, 5] and (bigger.size, bigger.pos) == (4, 4)
    _fill(bigger, 1, start=6)
    assert bigger.storage[4, 0] == 6


def test_layout_mismatch_is_refused():
    with pytest.raises(ValueError, match="layout mismatch"):
        ReplayBuffer(4, 2, 8).load_state_dict(ReplayBuffer(3, 2, 8).state_dict())
