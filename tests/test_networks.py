import torch
from torch import nn

from dimctrl.networks import EnsembleLinear, EnsembleMLP, mlp


def test_ensemble_linear_matches_independent_linear_layers():
    torch.manual_seed(0)
    layer = EnsembleLinear(3, 5, 4)
    x = torch.randn(3, 7, 5)
    out = layer(x)
    for e in range(3):
        expected = x[e] @ layer.weight[e] + layer.bias[e]
        torch.testing.assert_close(out[e], expected)


def test_single_output_path_matches_matrix_product():
    torch.manual_seed(0)
    layer = EnsembleLinear(2, 6, 1)
    x = torch.randn(2, 9, 6)
    torch.testing.assert_close(layer(x), torch.baddbmm(layer.bias, x, layer.weight))


def test_detached_params_pass_gradient_to_input_only():
    torch.manual_seed(0)
    net = EnsembleMLP(2, 4, 1, (8, 8))
    x = torch.randn(5, 4, requires_grad=True)
    net(x, detach_params=True).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is None for p in net.parameters())


def test_shared_input_is_broadcast_to_every_member():
    torch.manual_seed(0)
    net = EnsembleMLP(2, 3, 2, (4,))
    x = torch.randn(6, 3)
    torch.testing.assert_close(net(x), net(x.expand(2, 6, 3)))


def test_plain_mlp_shapes():
    net = mlp(3, 2, (16, 16))
    assert isinstance(net[-1], nn.Linear) and net(torch.zeros(4, 3)).shape == (4, 2)
