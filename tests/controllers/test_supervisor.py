"""The supervisor fades out on evidence, records why, and fades back in."""

from __future__ import annotations

import pytest

from dimctrl.controllers.supervisor import Supervisor, SupervisorConfig

CFG = SupervisorConfig(window=5, saturation_steps=4, fade_steps=2, cooldown=3, error_floor=0.1)


def test_quiet_loop_keeps_full_weight():
    sup = Supervisor(CFG)
    assert all(sup.update(0.2, 0.01, 0.02, False) == 1.0 for _ in range(50))
    assert sup.trips == 0 and sup.reason == ""


def test_error_growth_fades_out_and_back_in():
    sup = Supervisor(CFG)
    for _ in range(5):
        sup.update(0.2, None, None, False)
    weights = [sup.update(1.0, None, None, False) for _ in range(7)]
    assert sup.trips == 1 and "error grew" in sup.last_reason
    assert weights[-1] == 0.0 and weights.index(0.0) >= 1  # ramped, not switched
    later = [sup.update(1.0, None, None, False) for _ in range(6)]
    assert later[-1] == 1.0 and sup.reason == ""


def test_saturation_and_mismatch_fire():
    sup = Supervisor(CFG)
    for _ in range(4):
        sup.update(0.0, None, None, True)
    assert "clipped" in sup.reason
    sup = Supervisor(CFG)
    for _ in range(5):
        sup.update(0.5, 1.0, 0.1, False)
    assert "predictions" in sup.reason


def test_disabled_supervisor_never_fades():
    sup = Supervisor(SupervisorConfig(enabled=False))
    assert all(sup.update(100.0, 1e6, 1e-6, True) == 1.0 for _ in range(200))


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="growth_ratio"):
        SupervisorConfig(growth_ratio=1.0)


def test_running_sums_stay_exact_after_huge_errors():
    sup = Supervisor(CFG)
    for _ in range(30):
        sup.update(1e12, None, None, False)
    for _ in range(600):
        sup.update(0.2, None, None, False)
    assert sup.trips == 0
    assert sup._sums[0] == pytest.approx(5 * 0.2) and sup._sums[1] == pytest.approx(5 * 0.2)
