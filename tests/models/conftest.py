import numpy as np
import pytest

from dimctrl.models.data import TransitionData


def linear_system_data(n=4, m=2, episodes=40, steps=100, seed=0, drift=True):
    """Transitions of s' = A s + B a (+ a constant drift c), with A, B, c returned."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.05 * rng.normal(size=(n, n))
    A *= 0.98 / max(abs(np.linalg.eigvals(A)))
    B = 0.5 * rng.normal(size=(n, m))
    c = 0.05 * rng.normal(size=n) if drift else np.zeros(n)
    rows = {k: [] for k in ("obs", "action", "prev_action", "next_obs", "reward", "terminated", "episode", "t")}
    for ep in range(episodes):
        s, a_prev = rng.normal(size=n), np.zeros(m)
        for t in range(steps):
            a = rng.uniform(-1, 1, m)
            s2 = A @ s + B @ a + c
            for k, v in zip(rows, (s, a, a_prev, s2, 0.0, False, ep, t), strict=True):
                rows[k].append(v)
            s, a_prev = s2, a
    kinds = {"terminated": bool, "episode": np.int64, "t": np.int64}
    data = TransitionData(**{k: np.asarray(v, dtype=kinds.get(k, np.float32)) for k, v in rows.items()})
    return data, A, B, c


@pytest.fixture(scope="session")
def linear_data():
    return linear_system_data()


def with_rare_coordinate(data, every=400, value=0.25):
    """``data`` plus a state coordinate that is 0 but for a spike in one step of every
    ``every`` (0.25% of the rows, as InvertedDoublePendulum's constraint force)."""
    n = len(data)
    spike = np.zeros(n, np.float32)
    spike[every // 2 :: every] = value
    after = np.roll(spike, 1)  # the spike is the next state of one row and the state of the next
    after[data.t == 0] = 0.0
    fields = {f: getattr(data, f) for f in data.__dataclass_fields__}
    fields["next_obs"] = np.concatenate([data.next_obs, spike[:, None]], 1)
    fields["obs"] = np.concatenate([data.obs, after[:, None]], 1)
    return TransitionData(**fields)
