import numpy as np
import pytest

from dimctrl.baselines.identification import GainIdentifier, IdentificationConfig

N, M = 4, 2
RNG = np.random.default_rng(0)
L = RNG.normal(size=(N, M))


def _feed(ident, true_L, steps=200, offset=None, seed=1):
    rng = np.random.default_rng(seed)
    resets = 0
    for _ in range(steps):
        a = rng.uniform(-1, 1, M)
        residual = (true_L - L) @ a + (0 if offset is None else offset) + 1e-4 * rng.normal(size=N)
        resets += ident.update(residual, L, a)
    return resets


@pytest.mark.parametrize("factor", [0.5, 2.0])
@pytest.mark.parametrize("mode", ["gain", "rls"])
def test_identified_gain_converges_within_five_percent(factor, mode):
    gains = np.array([factor, 1.0 / factor])
    ident = GainIdentifier(N, M, IdentificationConfig(mode=mode))
    true_L = L * gains[None, :]
    assert _feed(ident, true_L, offset=np.array([0.01, -0.02, 0.0, 0.03])) == 0
    rel = np.linalg.norm(ident.corrected(L) - true_L) / np.linalg.norm(true_L)
    assert rel < 0.05
    if mode == "gain":
        np.testing.assert_allclose(ident.gain, gains, rtol=0.05)
    np.testing.assert_allclose(ident.offset, [0.01, -0.02, 0.0, 0.03], atol=5e-3)


def test_prior_holds_without_excitation():
    ident = GainIdentifier(N, M, IdentificationConfig())
    for _ in range(50):
        ident.update(np.zeros(N), L, np.zeros(M))
    np.testing.assert_allclose(ident.gain, 1.0)


def test_wrong_signed_plant_stays_bounded_and_triggers_resets():
    ident = GainIdentifier(N, M, IdentificationConfig(reset_window=20))
    resets = _feed(ident, -L, steps=300)
    assert resets >= 1 and ident.resets == resets
    low, high = ident.config.gain_bounds
    assert np.all(np.isfinite(ident.gain)) and np.all((ident.gain >= low) & (ident.gain <= high))


def test_non_finite_data_is_ignored():
    ident = GainIdentifier(N, M, IdentificationConfig())
    ident.update(np.full(N, np.nan), L, np.ones(M))
    np.testing.assert_allclose(ident.gain, ident.config.initial_gain)  # still the cautious start


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="'mode' must be gain, rls or off"):
        IdentificationConfig(mode="magic")
    with pytest.raises(ValueError, match="gain_bounds"):
        IdentificationConfig(gain_bounds=(1.5, 3.0))
