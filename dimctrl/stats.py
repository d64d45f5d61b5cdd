r"""Confidence intervals for the evaluation tables.

An evaluation cell holds a few episode returns (10 by default) from seeded start states. The
tables report their mean with the half-width of the two-sided Student-t interval

.. math::

    \bar x \pm t_{1-\alpha/2,\,n-1} \, \frac{s}{\sqrt n},

with :math:`s` the sample standard deviation (``ddof=1``). Episode returns are far from normal
where episodes end early (a pendulum lost or held), so read the interval as a measure of the
spread between start states, not as an exact coverage statement.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats

from dimctrl.errors import DimctrlError


def mean_ci(values: Sequence[float] | np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of the Student-t confidence interval of ``values``.

    Parameters
    ----------
    values
        One number per episode (at least one, all finite).
    level
        Coverage of the two-sided interval, in (0, 1).

    Returns
    -------
    mean, half_width
        ``half_width`` is NaN for a single value (no spread to estimate) and 0 where all
        values are equal.
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size == 0:
        raise DimctrlError("mean_ci: no values")
    if not np.all(np.isfinite(x)):
        raise DimctrlError(f"mean_ci: non-finite values in {x.tolist()}")
    if not 0.0 < level < 1.0:
        raise DimctrlError(f"mean_ci: level must lie in (0, 1), got {level}")
    mean = float(x.mean())
    if x.size == 1:
        return mean, math.nan
    sem = float(x.std(ddof=1)) / math.sqrt(x.size)
    return mean, float(stats.t.ppf(0.5 + level / 2.0, x.size - 1)) * sem


def format_ci(values: Sequence[float] | np.ndarray, fmt: str, level: float = 0.95) -> str:
    """``"mean ± half-width"`` of ``values`` in format ``fmt`` (the mean alone for one value)."""
    mean, half = mean_ci(values, level)
    return format(mean, fmt) if math.isnan(half) else f"{format(mean, fmt)} ± {format(half, fmt)}"
