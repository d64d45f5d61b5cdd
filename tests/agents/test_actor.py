import torch
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from dimctrl.agents.actor import TanhGaussianActor


def test_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    actor = TanhGaussianActor(5, 3, (16,), (-5.0, 2.0))
    obs = torch.randn(64, 5)
    noise = torch.randn(64, 3)
    _, log_prob = actor.sample(obs, noise)
    mu, log_std = actor(obs)
    dist = TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform()])
    u = mu + log_std.exp() * noise
    expected = dist.log_prob(torch.tanh(u).clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1)
    # Compare away from saturation, where the clamp above does not bite.
    ok = (torch.tanh(u).abs() < 0.99).all(-1)
    torch.testing.assert_close(log_prob[ok], expected[ok], rtol=1e-4, atol=1e-4)
    assert ok.sum() > 10


def test_actions_are_in_the_unit_box_and_log_std_in_bounds():
    torch.manual_seed(0)
    actor = TanhGaussianActor(4, 2, (8,), (-3.0, 1.0))
    obs = 100 * torch.randn(256, 4)
    action, _ = actor.sample(obs, torch.randn(256, 2))
    _, log_std = actor(obs)
    assert action.abs().max() <= 1.0
    assert log_std.min() >= -3.0 and log_std.max() <= 1.0
    assert actor.deterministic(obs).abs().max() <= 1.0
