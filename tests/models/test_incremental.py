import numpy as np
import pytest
import torch

from dimctrl.config import FitConfig, ModelConfig
from dimctrl.models.fit import fit_model
from dimctrl.models.incremental import IncrementalModel
from tests.models.conftest import with_rare_coordinate

FAST = FitConfig(max_epochs=60, patience=8)
CONFIGS = [
    ModelConfig("paper", hidden=(32, 32)),
    ModelConfig("paper", inputs=("s", "a_prev", "a"), hidden=(32, 32)),
    ModelConfig("affine", hidden=(32, 32)),
    ModelConfig("affine", hidden=(32, 32), loss="nll"),
    ModelConfig("affine", hidden=(32, 32), loss="nll", members=3),
    ModelConfig("delta", hidden=(32, 32)),
]


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def test_affine_form_recovers_the_input_matrix_of_a_linear_system(linear_data):
    data, A, B, _ = linear_data
    torch.manual_seed(0)
    model = IncrementalModel(4, 2, ModelConfig("affine", hidden=(64, 64)))
    fit_model(model, data, FitConfig(max_epochs=100), seed=0)
    for i in (3, 500, 2000):
        A_hat, B_hat = model.linearize(data.obs[i], data.prev_action[i])
        assert _rel(B_hat, B) < 0.05
        assert _rel(A_hat, A) < 0.05
        _, gain = model.parts(torch.as_tensor(data.obs[i : i + 1]), torch.as_tensor(data.prev_action[i : i + 1]))
        np.testing.assert_allclose(gain[0].detach().numpy(), B_hat, atol=1e-5)  # B is L exactly


def test_paper_form_cannot_represent_drift(linear_data):
    """Documented behaviour: with da = 0 the paper's form predicts s' = s, so it misses the
    drift A s + c - s of a moving system and fits much worse than the affine form."""
    data, *_ = linear_data
    errors = {}
    for form in ("paper", "affine"):
        torch.manual_seed(0)
        model = IncrementalModel(4, 2, ModelConfig(form, hidden=(64, 64)))
        errors[form] = fit_model(model, data, FitConfig(max_epochs=60), seed=0).holdout_error
        if form == "paper":
            s = torch.as_tensor(data.obs[:8])
            a = torch.as_tensor(data.action[:8])
            torch.testing.assert_close(model.predict(s, a, a), s)  # da = 0 -> no change at all
            A_hat, _ = model.linearize(data.obs[0], data.prev_action[0])
            np.testing.assert_allclose(A_hat, np.eye(4), atol=1e-6)
    assert errors["paper"] > 0.1 and errors["paper"] > 100 * errors["affine"]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: c.label)
def test_predict_and_linearize_shapes(config, linear_data):
    data, *_ = linear_data
    model = IncrementalModel(4, 2, config)
    model.set_normalizer(data)
    s, ap, a = (torch.as_tensor(x[:7]) for x in (data.obs, data.prev_action, data.action))
    assert model.predict(s, ap, a).shape == (7, 4)
    A, B = model.linearize(data.obs[0], data.prev_action[0])
    assert A.shape == (4, 4) and B.shape == (4, 2)
    with pytest.raises(ValueError, match="one state and one action"):
        model.linearize(data.obs[:2], data.prev_action[:2])


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: c.label)
def test_jacobian_matches_finite_differences(config, linear_data):
    data, *_ = linear_data
    torch.manual_seed(1)
    model = IncrementalModel(4, 2, config).double()
    model.set_normalizer(data)
    model.double()
    s0, ap = data.obs[10].astype(np.float64), data.prev_action[10].astype(np.float64)

    def f(s, a):
        with torch.no_grad():
            return model.predict(torch.tensor(s)[None], torch.tensor(ap)[None], torch.tensor(a)[None])[0].numpy()

    eps = 1e-6
    A_fd = np.stack([(f(s0 + eps * e, ap) - f(s0 - eps * e, ap)) / (2 * eps) for e in np.eye(4)], 1)
    B_fd = np.stack([(f(s0, ap + eps * e) - f(s0, ap - eps * e)) / (2 * eps) for e in np.eye(2)], 1)
    model.float()
    A, B = model.linearize(s0, ap)
    np.testing.assert_allclose(A, A_fd, atol=1e-4)
    np.testing.assert_allclose(B, B_fd, atol=1e-4)


def test_prior_is_the_starting_point(linear_data):
    data, _, B, _ = linear_data
    model = IncrementalModel(4, 2, ModelConfig("affine", hidden=(16,)), prior=B)
    model.set_normalizer(data)
    A_hat, B_hat = model.linearize(data.obs[0], data.prev_action[0])
    np.testing.assert_allclose(B_hat, B, atol=1e-6)
    np.testing.assert_allclose(A_hat, np.eye(4), atol=1e-6)


def test_a_good_prior_speeds_up_fitting(linear_data):
    data, _, B, _ = linear_data
    short = FitConfig(max_epochs=3, patience=3)
    errors = {}
    for name, prior in (("none", None), ("prior", B)):
        torch.manual_seed(0)
        model = IncrementalModel(4, 2, ModelConfig("paper", hidden=(32,)), prior=prior)
        errors[name] = fit_model(model, data, short, seed=0).holdout_error
    assert errors["prior"] < errors["none"]


def test_diagonal_gain_on_a_square_system():
    from .conftest import linear_system_data

    data, _, _, _ = linear_system_data(n=2, m=2, drift=False)
    torch.manual_seed(0)
    model = IncrementalModel(2, 2, ModelConfig("affine", hidden=(32, 32), diagonal=True))
    fit_model(model, data, FAST, seed=0)
    _, B = model.linearize(data.obs[0], data.prev_action[0])
    assert B[0, 1] == 0 and B[1, 0] == 0
    with pytest.raises(ValueError, match="as many state coordinates as actions"):
        IncrementalModel(4, 2, ModelConfig("affine", diagonal=True))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"form": "magic"}, "'form' must be one of"),
        ({"inputs": ("s", "velocity")}, "'inputs' must be distinct names"),
        ({"form": "affine", "inputs": ("s", "a_prev", "a")}, "no longer be linear in da"),
        ({"loss": "l2"}, "'loss' must be one of"),
        ({"members": 0}, "'members' must be a positive integer"),
    ],
)
def test_bad_configs_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ModelConfig(**kwargs)


def test_prior_shape_is_checked():
    with pytest.raises(ValueError, match=r"prior L0 must have shape \(4, 2\)"):
        IncrementalModel(4, 2, ModelConfig("affine"), prior=np.zeros((2, 4)))


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: c.label)
def test_a_rare_coordinate_is_held_constant_and_left_out_of_the_fit(config, linear_data):
    torch.manual_seed(0)
    plain = fit_model(IncrementalModel(4, 2, config), linear_data[0], FAST, seed=0).holdout_error
    data = with_rare_coordinate(linear_data[0])
    torch.manual_seed(0)
    model = IncrementalModel(5, 2, config)
    report = fit_model(model, data, FAST, seed=0)
    assert report.holdout_error < 1.5 * plain  # the spikes do not count (once 1e10 times more)
    s, ap, a = (torch.as_tensor(x[:200]) for x in (data.obs, data.prev_action, data.action))
    assert torch.equal(model.predict(s, ap, a)[:, 4], s[:, 4])
    A, B = model.linearize(data.obs[0], data.prev_action[0])
    assert np.all(B[4] == 0) and np.all(A[4] == np.eye(5)[4]) and np.all(A[:, 4] == np.eye(5)[:, 4])  # an ignored input


def test_the_likelihood_fit_learns_where_the_state_change_is_noisy(linear_data):
    """Rows with s_0 > 0.5 get a random kick (a fall, a contact): the likelihood fit gives
    them a larger variance than the calm rows and still predicts the calm rows' mean."""
    from dataclasses import replace

    data, *_ = linear_data
    rng = np.random.default_rng(0)
    wild = data.obs[:, 0] > 0.5
    kick = wild[:, None] * rng.normal(0.0, 1.0, data.next_obs.shape)
    train = replace(data, next_obs=(data.next_obs + kick).astype(np.float32)).subset(np.arange(len(data) - 1000))
    torch.manual_seed(0)
    model = IncrementalModel(4, 2, ModelConfig("affine", hidden=(64, 64), loss="nll"))
    fit_model(model, train, FAST, seed=0)
    s, ap, a, s2 = (torch.as_tensor(x[-1000:]) for x in (data.obs, data.prev_action, data.action, data.next_obs))
    calm = torch.as_tensor(~wild[-1000:])
    with torch.no_grad():
        var, error = model.variance(s, ap, a), (model.predict(s, ap, a) - s2).abs()
    assert var[~calm].mean() > 4 * var[calm].mean()  # the kicks have variance 1
    assert 0.5 < float(var[~calm].mean()) < 2.0
    change = (s2 - s).abs()[calm].mean()
    assert error[calm].mean() < 0.3 * change  # predicting no change scores 1.0
    with pytest.raises(ValueError, match="predicts no variance"):
        IncrementalModel(4, 2, ModelConfig("affine")).variance(s, ap, a)


def test_an_ensemble_is_the_mean_of_its_members_and_stays_affine_in_da(linear_data):
    data, _, B, _ = linear_data
    torch.manual_seed(0)
    model = IncrementalModel(4, 2, ModelConfig("affine", hidden=(32, 32), members=4))
    assert model.batch_shape == (4,)
    report = fit_model(model, data, FAST, seed=0)
    s, ap, a = (torch.as_tensor(x[:50]) for x in (data.obs, data.prev_action, data.action))
    with torch.no_grad():
        members = model._mean(model.net(model._features(s, ap, None)), s, ap, a)
        assert members.shape == (4, 50, 4) and not torch.allclose(members[0], members[1])
        torch.testing.assert_close(model.predict(s, ap, a), members.mean(0))
        drift, gain = model.parts(s, ap)
        torch.testing.assert_close(model.predict(s, ap, a), s + drift + (gain @ (a - ap)[..., None])[..., 0])
        errors = model.errors(s, ap, a, torch.as_tensor(data.next_obs[:50]))
    assert errors.shape == (4,)  # one held-out error per member for early stopping
    _, B_hat = model.linearize(data.obs[0], data.prev_action[0])
    assert _rel(B_hat, B) < 0.05 and report.holdout_error < 0.01
