"""The registry of named controller settings."""

from __future__ import annotations

import pytest

from dimctrl.baselines.one_step import OneStepConfig
from dimctrl.errors import UnknownNameError
from dimctrl.settings import DEFAULTS, HORIZON, SETTINGS, get_setting


def test_every_setting_builds_its_configuration():
    for name, setting in SETTINGS.items():
        if setting.kind == "one-step":
            assert isinstance(setting.one_step(OneStepConfig()), OneStepConfig), name
        if setting.kind == "horizon":
            cfg = setting.residual_config()
            assert cfg.mode == ("lqr" if name.startswith("h-lqr") else "mpc"), name
            assert (cfg.twin == "learned") == ("learned" in name or "adapted" in name), name
            assert (cfg.terminal_value > 0) == ("value" in name), name
            assert setting.ceiling == name.startswith("h-oracle"), name


def test_the_defaults_leave_out_what_returns_the_gain_corrections_result():
    assert "lqr" not in DEFAULTS and "mpc" not in DEFAULTS
    assert {"none", "gain", "h-lqr", "h-mpc", "h-oracle"} <= set(DEFAULTS)
    assert set(HORIZON) == {n for n in SETTINGS if n.startswith("h-")}
    assert get_setting("h-mpc").parts == () and get_setting("lqr").parts == ("model",)
    assert get_setting("h-mpc-learned").parts == ("state_twin",) and get_setting("h-mpc-value").parts == ("value",)


def test_an_unknown_setting_names_the_known_ones():
    with pytest.raises(UnknownNameError, match="h-mpc"):
        get_setting("h-pid")
