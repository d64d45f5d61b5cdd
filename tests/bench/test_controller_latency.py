"""The controller-latency benchmark runs end to end and reports what it claims."""

from __future__ import annotations

import json
import math

from dimctrl.bench.controller_latency import LatencyConfig, plot, run_benchmark
from dimctrl.cli import main


def test_small_run_reports_every_setting_with_sane_numbers(tmp_path):
    cfg = LatencyConfig(envs=("InvertedPendulum-v5",), steps=40, warmup=5, cvxpy_samples=4, data_steps=400)
    result = run_benchmark(cfg)
    rows = result["results"]
    assert {r["mode"] for r in rows} == {"lqr", "mpc", "none"}
    for r in rows:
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
