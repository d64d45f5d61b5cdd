import torch

from dimctrl.fastmath import _backend, fast_fp32_matmul, onednn_fp32_is_exact


def test_products_stay_fp32_accurate_inside_the_block():
    gen = torch.Generator().manual_seed(1)
    a, b = torch.randn(64, 128, generator=gen), torch.randn(128, 32, generator=gen)
    reference = a.double() @ b.double()
    with fast_fp32_matmul():
        out = a @ b
    rel = float((out.double() - reference).norm() / reference.norm())
    assert rel < 1e-5


def test_setting_is_restored_after_the_block():
    backend = _backend()
    if backend is None:
        return
    before = backend.fp32_precision
    with fast_fp32_matmul():
        inside = backend.fp32_precision
    assert backend.fp32_precision == before
    assert inside == ("bf16" if onednn_fp32_is_exact() else before)


def test_disabled_changes_nothing():
    backend = _backend()
    if backend is None:
        return
    before = backend.fp32_precision
    with fast_fp32_matmul(enabled=False):
        assert backend.fp32_precision == before
