"""Dense solves for the tiny systems of the control loop, straight through LAPACK.

At the sizes of a controller step (m <= a few, n ~ 10) ``numpy.linalg.solve`` and
``cholesky`` spend most of their few microseconds in the Python wrapper; calling LAPACK's
``dgesv``/``dpotrf`` directly is 3-5x cheaper. Failures raise ``numpy.linalg.LinAlgError``
as NumPy's would.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack


def solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``x`` with ``A x = b`` for a square, non-singular ``A`` (``b`` a vector or matrix)."""
    _, _, x, info = lapack.dgesv(A, b)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular matrix (LAPACK dgesv info {info})")
    return np.asarray(x)


def cholesky_upper(A: np.ndarray) -> np.ndarray:
    """Upper-triangular ``U`` with ``U' U = A`` for a symmetric positive definite ``A``."""
    U, info = lapack.dpotrf(A, lower=0, clean=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"matrix not positive definite (LAPACK dpotrf info {info})")
    return np.asarray(U)


def cholesky_solve(U: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``x`` with ``U' U x = b`` for the upper-triangular factor ``U`` of :func:`cholesky_upper`."""
    x, info = lapack.dpotrs(U, b, lower=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"bad Cholesky factor (LAPACK dpotrs info {info})")
    return np.asarray(x)
