import json
import subprocess
import sys

import pytest
import torch


def test_benchmark_reports_both_implementations_and_the_ratio(tmp_path):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "bench.json"
    r = subprocess.run(
        [sys.executable, "-m", "dimctrl.cli", "bench", "sac-throughput", "--rounds", "2", "--updates-per-round", "3",
         "--json", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    for name in ("dimctrl", "sb3"):
        assert result[name]["ms_per_update_median"] > 0 and len(result[name]["rounds_ms"]) == 2
    assert result["ratio_vs_sb3"] == pytest.approx(
        result["sb3"]["ms_per_update_median"] / result["dimctrl"]["ms_per_update_median"]
    )
    assert result["shapes"] == {"obs_dim": 11, "action_dim": 3, "hidden": [256, 256], "batch_size": 256}
    assert "ratio_vs_sb3" in r.stdout


def test_sbx_joins_as_a_third_peer_when_installed(tmp_path):
    pytest.importorskip("sbx")  # JAX then runs in a subprocess: forking a process that holds it can deadlock
    out = tmp_path / "bench.json"
    r = subprocess.run(
        [sys.executable, "-m", "dimctrl.cli", "bench", "sac-throughput", "--rounds", "3", "--updates-per-round", "2",
         "--no-sb3", "--sbx", "--json", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    assert len(result["sbx"]["rounds_ms"]) == 3 and result["sbx"]["ms_per_update_median"] > 0
    assert result["ratio_vs_sbx"] == pytest.approx(
        result["sbx"]["ms_per_update_median"] / result["dimctrl"]["ms_per_update_median"]
    )
    assert "ratio_vs_sb3" not in result and "ratio_vs_sbx" in r.stdout


def test_batched_seeds_are_timed_and_reported_per_seed():
    from dimctrl.bench.sac_throughput import ThroughputConfig, run_benchmark

    cfg = ThroughputConfig(rounds=2, updates_per_round=2, warmup=1, buffer_fill=800, include_sb3=False,
                           batched_seeds=(3,))  # fmt: skip
    result = run_benchmark(cfg)
    row = result["dimctrl-x3"]
    assert row["seeds"] == 3 and len(row["rounds_ms"]) == 2
    assert row["updates_per_s_per_seed"] == pytest.approx(3 * row["updates_per_s"])


def test_the_floor_replays_exactly_the_updates_matrix_products():
    from dimctrl.bench.sac_throughput import _RecordProducts

    a, b = torch.randn(4, 3), torch.randn(3, 5)
    with _RecordProducts() as recorder:
        c = a @ b
        torch.relu(c)  # not a product
        torch.addmm(torch.zeros(5), a, b)
        torch.baddbmm(torch.zeros(2, 1, 5), a.expand(2, 4, 3), b.expand(2, 3, 5))
    assert [f.__name__ for f, _, _ in recorder.calls] == ["matmul", "addmm", "baddbmm"]
    assert recorder.calls[0][1][0] is a  # the very tensors, to be multiplied again


def test_autograd_and_floor_rows_come_with_every_run():
    from dimctrl.bench.sac_throughput import ThroughputConfig, run_benchmark

    cfg = ThroughputConfig(rounds=2, updates_per_round=2, warmup=1, buffer_fill=800, include_sb3=False)
    result = run_benchmark(cfg)
    for name in ("dimctrl", "dimctrl-autograd", "matmul-floor"):
        assert len(result[name]["rounds_ms"]) == 2
    assert result["times_the_floor"]["matmul-floor"] == 1.0
    assert result["times_the_floor"]["dimctrl"] == pytest.approx(
        result["dimctrl"]["ms_per_update_median"] / result["matmul-floor"]["ms_per_update_median"]
    )
