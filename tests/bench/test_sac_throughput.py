import json
import subprocess
import sys

import pytest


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
