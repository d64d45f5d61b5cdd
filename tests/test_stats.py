import math

import numpy as np
import pytest

from dimctrl.errors import DimctrlError
from dimctrl.stats import format_ci, mean_ci


def test_mean_ci_is_the_student_t_interval():
    mean, half = mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    # s = sqrt(2.5), t(0.975, 4) = 2.776445
    assert mean == 3.0 and half == pytest.approx(2.776445 * math.sqrt(2.5) / math.sqrt(5), rel=1e-6)
    assert mean_ci([1.0, 2.0, 3.0, 4.0, 5.0], level=0.99)[1] > half
    assert mean_ci(np.full(10, 7.0)) == (7.0, 0.0)


def test_one_value_has_no_interval():
    mean, half = mean_ci([4.0])
    assert mean == 4.0 and math.isnan(half)
    assert format_ci([4.0], ".1f") == "4.0"
    assert format_ci([1.0, 3.0], ".1f") == "2.0 ± 12.7"


@pytest.mark.parametrize(
    ("values", "level", "message"),
    [([], 0.95, "no values"), ([1.0, math.nan], 0.95, "non-finite"), ([1.0, 2.0], 1.0, "level")],
)
def test_bad_input_is_named(values, level, message):
    with pytest.raises(DimctrlError, match=message):
        mean_ci(values, level)
