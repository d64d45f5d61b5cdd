"""The controller-latency benchmark runs end to end and reports what it claims."""

from __future__ import annotations

import json
import math

import pytest

from dimctrl.bench.controller_latency import LatencyConfig, plot, run_benchmark
from dimctrl.cli import main


def test_small_run_reports_every_setting_with_sane_numbers(tmp_path):
    cfg = LatencyConfig(envs=("InvertedPendulum-v5",), steps=40, warmup=5, cvxpy_samples=4, data_steps=400)
    result = run_benchmark(cfg)
    rows = result["results"]
    assert {r["mode"] for r in rows} == {"lqr", "mpc", "none", "horizon-lqr", "horizon-mpc"}
    for r in rows:
        if r["mode"].startswith("horizon"):
            parts = r["split_us"]
            assert r["calls"] == 40 and 0 < r["compute_us"]["median"] <= r["compute_us"]["p99"]
            assert 0 < sum(parts.values()) <= 1.01 * r["compute_us"]["p99"]
            assert r["identified_scales"] > 0 or "adapted" in r["setting"]  # that one adapts its network instead
            continue
        c = r["compute_us"]
        assert r["calls"] == 40 and 0 < c["median"] <= c["p99"] and math.isfinite(r["compute_replayed_us"]["median"])
        assert sum(r["statuses"].values()) == 40
        if r["mode"] == "mpc":
            assert r["solve_us"]["median"] < c["median"]  # the solve is part of the call
            assert r["cvxpy_samples"] > 0 and r["ratio_vs_cvxpy"] > 0
    assert plot(result, tmp_path / "latency.png").stat().st_size > 0


def test_cli_writes_json_and_plot(tmp_path):
    out = tmp_path / "lat.json"
    args = ["bench", "controller-latency", "--env", "InvertedPendulum-v5", "--steps", "20", "--data-steps", "300"]
    assert main([*args, "--only", "mpc H=10", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    assert [r["setting"] for r in rows] == ["mpc H=10", "mpc H=10 paper error model"]
    assert (tmp_path / "lat.png").exists()  # the plot goes beside the JSON


def test_tasks_without_a_sac_policy_get_the_horizon_settings(tmp_path):
    cfg = LatencyConfig(envs=("InvertedDoublePendulum-v5",), steps=10, warmup=2, only="horizon mpc")
    rows = run_benchmark(cfg)["results"]
    # IDP's shipped artifact carries a learned state twin: its settings are timed too.
    assert [(r["env"], r["setting"], r["twin"]) for r in rows] == [
        ("InvertedDoublePendulum-v5", "horizon mpc", "simulator"),
        ("InvertedDoublePendulum-v5", "horizon mpc learned", "learned"),
        ("InvertedDoublePendulum-v5", "horizon mpc adapted", "learned"),
        ("InvertedDoublePendulum-v5", "horizon mpc held", "simulator"),
        ("InvertedDoublePendulum-v5", "horizon mpc one-thread", "simulator"),
        ("InvertedDoublePendulum-v5", "horizon mpc each-step", "simulator"),
        ("InvertedDoublePendulum-v5", "horizon mpc inline", "simulator"),
        ("InvertedDoublePendulum-v5", "horizon mpc deferred", "simulator"),
        ("InvertedDoublePendulum-v5", "horizon mpc osqp", "simulator"),
    ]
    assert set(rows[0]["split_us"]) == {"identification", "rollouts", "jacobians", "solve"}
    # IDP learns within its calls by default; the deferred setting's learning is timed apart.
    by_name = {r["setting"]: r for r in rows}
    assert not by_name["horizon mpc"]["deferred_learning"] and by_name["horizon mpc"]["deferred_us"]["median"] == 0
    deferred = by_name["horizon mpc deferred"]
    assert deferred["deferred_learning"] and deferred["deferred_us"]["median"] > 0
    assert deferred["call_and_deferred_us"]["median"] > deferred["compute_us"]["median"]
    assert deferred["control_period_us"] == pytest.approx(50_000)


def test_a_tasks_horizon_settings_take_turns_and_each_turn_goes_on_with_its_episode(monkeypatch):
    from dimctrl.bench import controller_latency as bench

    turns = []
    advance = bench._HorizonTimer.advance

    def logged(self, calls):
        turns.append((self.name, self.calls))
        advance(self, calls)

    monkeypatch.setattr(bench._HorizonTimer, "advance", logged)
    cfg = LatencyConfig(envs=("InvertedDoublePendulum-v5",), steps=20, warmup=4, turn=8)
    rows = bench.time_horizons("InvertedDoublePendulum-v5", ["horizon mpc", "horizon mpc inline"], cfg)
    assert turns == [
        ("horizon mpc", 0), ("horizon mpc inline", 0), ("horizon mpc", 8), ("horizon mpc inline", 8),
        ("horizon mpc", 16), ("horizon mpc inline", 16),
    ]  # fmt: skip
    # IDP's damped episode outlasts the 24 calls: one episode, taken up again at each turn.
    assert [(r["setting"], r["calls"], r["episodes"]) for r in rows] == [
        ("horizon mpc", 20, 1), ("horizon mpc inline", 20, 1),
    ]  # fmt: skip
    with pytest.raises(ValueError, match="turn"):
        LatencyConfig(turn=0)
