import numpy as np
import torch

from dimctrl.config import EnsembleConfig, FitConfig
from dimctrl.models.ensemble import ProbabilisticEnsemble
from dimctrl.models.fit import fit_model
from tests.models.conftest import with_rare_coordinate


def test_ensemble_fits_a_linear_system_and_picks_elites(linear_data):
    data, _, B, _ = linear_data
    torch.manual_seed(0)
    model = ProbabilisticEnsemble(4, 2, EnsembleConfig(members=4, elites=2, hidden=(32, 32)))
    report = fit_model(model, data, FitConfig(max_epochs=40), seed=0)
    assert report.holdout_error < 0.01
    assert len(set(model.elite_idx.tolist())) == 2
    _, B_hat = model.linearize(data.obs[0], data.prev_action[0])
    assert np.linalg.norm(B_hat - B) / np.linalg.norm(B) < 0.1
    s, ap, a = (torch.as_tensor(x[:5]) for x in (data.obs, data.prev_action, data.action))
    mean = model.predict(s, ap, a)
    sample = model.predict(s, ap, a, generator=torch.Generator().manual_seed(0))
    assert mean.shape == sample.shape == (5, 4) and not torch.equal(mean, sample)


def test_members_see_their_own_batches():
    model = ProbabilisticEnsemble(3, 1, EnsembleConfig(members=3, elites=1, hidden=(8,)))
    assert model.batch_shape == (3,)
    s = torch.randn(3, 16, 3)
    a = torch.randn(3, 16, 1)
    assert model.loss(s, a, a, s + 0.1).dim() == 0
    assert model.errors(s, a, a, s + 0.1).shape == (3,)


def test_a_rare_coordinate_neither_dominates_the_held_out_error_nor_moves(linear_data):
    # A coordinate non-zero in 0.25% of the rows (InvertedDoublePendulum's constraint force)
    # once made the held-out error 1e10 and picked the elites by one row.
    data = with_rare_coordinate(linear_data[0])
    torch.manual_seed(0)
    model = ProbabilisticEnsemble(5, 2, EnsembleConfig(members=4, elites=2, hidden=(32, 32)))
    report = fit_model(model, data, FitConfig(max_epochs=40), seed=0)
    assert report.holdout_error < 0.01
    s, ap, a = (torch.as_tensor(x[:200]) for x in (data.obs, data.prev_action, data.action))
    gen = torch.Generator().manual_seed(0)
    for prediction in (model.predict(s, ap, a), model.predict(s, ap, a, generator=gen), model.rsample(s, a)):
        assert torch.equal(prediction[..., 4], s[:, 4].expand_as(prediction[..., 4]))
