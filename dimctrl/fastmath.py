"""Faster fp32 matrix products on CPUs where MKL takes a slow path.

PyTorch sends fp32 matrix products on x86 CPUs to MKL, which on AMD processors runs a
generic code path at about half the speed of the machine. oneDNN, bundled with PyTorch,
has fast AVX-512 kernels for any vendor, but PyTorch only routes fp32 products to it when
``torch.backends.mkldnn.matmul.fp32_precision`` is ``"bf16"`` ("reduced precision
allowed"). On processors with bf16 matrix units (Intel AMX) oneDNN then really does round
inputs to bf16; on others it keeps full fp32 precision and only the faster kernel is used.

:func:`fast_fp32_matmul` applies that setting for a block of code **only if** a probe on
this machine shows that the products stay fp32-accurate, so results never lose precision;
otherwise it changes nothing. The setting is restored on exit, so code outside the block
(and other libraries in the same process) see PyTorch's defaults.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator

import torch

_FLAG_VALUE = "bf16"
_TOLERANCE = 1e-5  # fp32 rounding gives ~3e-7 here; bf16 inputs give ~2e-3


def _backend() -> object | None:
    mkldnn = getattr(torch.backends, "mkldnn", None)
    matmul = getattr(mkldnn, "matmul", None)
    return matmul if matmul is not None and hasattr(matmul, "fp32_precision") else None


@functools.cache
def onednn_fp32_is_exact() -> bool:
    """Whether oneDNN's fp32 products are fp32-accurate here (probed once per process).

    Compares a batched 256x256 product against a float64 reference under the oneDNN
    setting; relative error below 1e-5 means no bf16 rounding took place.
    """
    backend = _backend()
    if backend is None or not torch.backends.mkldnn.is_available():
        return False
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(2, 256, 256, generator=gen)
    b = torch.randn(2, 256, 256, generator=gen)
    reference = torch.bmm(a.double(), b.double())
    old = backend.fp32_precision  # type: ignore[attr-defined]
    try:
        backend.fp32_precision = _FLAG_VALUE  # type: ignore[attr-defined]
        out = torch.bmm(a, b)
    except (RuntimeError, ValueError):
        return False
    finally:
        backend.fp32_precision = old  # type: ignore[attr-defined]
    error = float((out.double() - reference).norm() / reference.norm())
    return error < _TOLERANCE


@contextlib.contextmanager
def fast_fp32_matmul(enabled: bool = True) -> Iterator[None]:
    """Route fp32 products to oneDNN inside the block when that stays fp32-accurate.

    Parameters
    ----------
    enabled : bool
        False makes this a no-op (use PyTorch's default kernels).
    """
    backend = _backend()
    if not enabled or backend is None or not onednn_fp32_is_exact():
        yield
        return
    old = backend.fp32_precision  # type: ignore[attr-defined]
    backend.fp32_precision = _FLAG_VALUE  # type: ignore[attr-defined]
    try:
        yield
    finally:
        backend.fp32_precision = old  # type: ignore[attr-defined]
