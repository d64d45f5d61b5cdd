"""The sweep runner: local and Ray backends, resuming, failures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dimctrl.errors import DimctrlError
from dimctrl.sweep import Cell, run_sweep


def square(x: int, log: str | None = None) -> dict:
    """A cell's work; appends to ``log`` each time it runs (to count runs)."""
    if log is not None:
        with open(log, "a") as f:
            f.write(f"{x}\n")
    return {"x": x, "square": x * x}


def fails(x: int) -> None:
    raise RuntimeError(f"cell {x} diverged to NaN")


def dies(x: int) -> None:
    os._exit(3)  # the worker process ends without an exception


def interrupted(x: int) -> None:
    from dimctrl.errors import Interrupted

    raise Interrupted(f"cell {x} stopped on SIGTERM")


def _cells(n: int, log: Path | None = None) -> list[Cell]:
    kwargs = {} if log is None else {"log": str(log)}
    return [Cell(f"task/seed={i}", "tests.test_sweep:square", {"x": i, **kwargs}) for i in range(n)]


def test_cells_run_and_are_recorded_one_file_each(tmp_path):
    seen = []
    results = run_sweep(_cells(3), tmp_path / "s", progress=lambda r, k, n: seen.append((r.key, k, n)))
    assert [r.result["square"] for r in results.values()] == [0, 1, 4]
    assert seen == [("task/seed=0", 1, 3), ("task/seed=1", 2, 3), ("task/seed=2", 3, 3)]
    record = json.loads((tmp_path / "s" / "task" / "seed=2.json").read_text())
    assert record["status"] == "done" and record["result"] == {"x": 2, "square": 4} and record["kwargs"] == {"x": 2}


def test_an_interrupted_sweep_resumes_without_recomputing_finished_cells(tmp_path):
    log = tmp_path / "runs.log"
    folder = tmp_path / "s"
    run_sweep(_cells(2, log), folder)  # as if the sweep had stopped after two of four cells
    results = run_sweep(_cells(4, log), folder)
    assert log.read_text().split() == ["0", "1", "2", "3"]  # each cell ran once
    assert all(r.ok for r in results.values()) and results["task/seed=3"].result["square"] == 9
    other = [Cell("task/seed=0", "tests.test_sweep:square", {"x": 7})]
    with pytest.raises(DimctrlError, match="other work"):
        run_sweep(other, folder)


def test_a_failing_cell_is_reported_and_the_others_finish(tmp_path):
    cells = [*_cells(2), Cell("task/bad", "tests.test_sweep:fails", {"x": 5})]
    results = run_sweep(cells, tmp_path / "s")
    assert results["task/bad"].status == "failed" and "diverged to NaN" in results["task/bad"].error
    assert results["task/seed=1"].ok
    again = run_sweep(cells, tmp_path / "s")  # a failed cell is tried again; the finished are not
    assert again["task/bad"].status == "failed" and again["task/seed=0"].ok


def test_a_signal_inside_a_cell_stops_the_sweep_and_leaves_the_cell_unrecorded(tmp_path):
    from dimctrl.errors import Interrupted

    log = tmp_path / "runs.log"
    cells = [*_cells(1, log), Cell("task/stopped", "tests.test_sweep:interrupted", {"x": 1}), *_cells(3, log)[1:]]
    with pytest.raises(Interrupted, match="stopped on SIGTERM"):
        run_sweep(cells, tmp_path / "s")
    assert log.read_text().split() == ["0"]  # the cells after it did not run
    assert not (tmp_path / "s" / "task" / "stopped.json").exists()


def test_worker_processes_give_the_same_results_and_survive_a_dying_cell(tmp_path):
    cells = [*_cells(4), Cell("task/crash", "tests.test_sweep:dies", {"x": 0})]
    pooled = run_sweep(cells, tmp_path / "pool", workers=2)
    here = run_sweep(_cells(4), tmp_path / "here")
    assert all(pooled[k].result == here[k].result for k in here)
    assert pooled["task/crash"].status == "failed" and "died" in pooled["task/crash"].error


def test_bad_sweeps_are_refused():
    with pytest.raises(ValueError, match="key"):
        Cell("../escape", "tests.test_sweep:square")
    with pytest.raises(ValueError, match="fn"):
        Cell("a", "square")
    with pytest.raises(ValueError, match="JSON"):
        Cell("a", "tests.test_sweep:square", {"x": object()})
    with pytest.raises(DimctrlError, match="unique"):
        run_sweep([*_cells(1), *_cells(1)], "unused")
    with pytest.raises(DimctrlError, match="backend"):
        run_sweep(_cells(1), "unused", backend="slurm")


def test_the_ray_backend_returns_what_the_local_one_does(tmp_path):
    ray = pytest.importorskip("ray")
    cells = [*_cells(3), Cell("task/bad", "tests.test_sweep:fails", {"x": 1})]
    try:
        remote = run_sweep(cells, tmp_path / "ray", backend="ray")
    finally:
        ray.shutdown()
    local = run_sweep(cells, tmp_path / "local")
    assert {k: (r.status, r.result) for k, r in remote.items()} == {k: (r.status, r.result) for k, r in local.items()}


def echo(shape: list[int]) -> dict:
    return {"shape": shape}


def test_a_cell_whose_kwargs_hold_tuples_is_recognised_as_finished(tmp_path):
    # JSON gives a tuple back as a list; the record must still count as this cell's.
    cells = [Cell("c", "tests.test_sweep:echo", {"shape": (2, 3)})]
    first = run_sweep(cells, tmp_path)
    stamp = (tmp_path / "c.json").stat().st_mtime_ns
    again = run_sweep(cells, tmp_path)
    assert again["c"].result == first["c"].result == {"shape": [2, 3]}
    assert (tmp_path / "c.json").stat().st_mtime_ns == stamp


def same_x(recorded: dict, kwargs: dict) -> bool:
    return recorded.get("x") == kwargs.get("x")  # "log" is not part of the work


def test_a_cell_can_say_which_recorded_work_is_its_own(tmp_path):
    log = tmp_path / "log.txt"
    first = [Cell("c", "tests.test_sweep:square", {"x": 3}, same="tests.test_sweep:same_x")]
    run_sweep(first, tmp_path / "s")
    # Today's cell has a new argument; by its own rule the recorded cell is the same work.
    today = [Cell("c", "tests.test_sweep:square", {"x": 3, "log": str(log)}, same="tests.test_sweep:same_x")]
    assert run_sweep(today, tmp_path / "s")["c"].result == {"x": 3, "square": 9} and not log.exists()
    other = [Cell("c", "tests.test_sweep:square", {"x": 4}, same="tests.test_sweep:same_x")]
    with pytest.raises(DimctrlError, match="recorded for other work"):
        run_sweep(other, tmp_path / "s")


def lingers(pid_file: str) -> None:
    Path(pid_file).write_text(str(os.getpid()))
    time.sleep(120)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_workers_end_when_the_sweep_process_is_killed(tmp_path):
    # A sweep killed from outside once left its workers training on, into the folders a
    # restarted sweep then used.
    pids = [tmp_path / f"pid{i}" for i in range(2)]
    cells = [Cell(f"c{i}", "tests.test_sweep:lingers", {"pid_file": str(p)}) for i, p in enumerate(pids)]
    script = (
        "import sys; from dimctrl.sweep import Cell, run_sweep; "
        f"run_sweep({cells!r}, {str(tmp_path / 'cells')!r}, workers=2)"
    )
    sweep = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).parents[1])
    deadline = time.monotonic() + 60
    while not all(p.exists() and p.read_text() for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    workers = [int(p.read_text()) for p in pids]
    assert all(_alive(w) for w in workers)
    sweep.kill()
    sweep.wait()
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers)


def test_an_edited_record_is_not_used_but_computed_again_with_a_warning(tmp_path, caplog):
    log = tmp_path / "runs.log"
    folder = tmp_path / "s"
    run_sweep(_cells(2, log), folder)
    path = folder / "task" / "seed=1.json"
    record = json.loads(path.read_text())
    record["result"]["square"] = 12345  # a number the cell cannot give
    path.write_text(json.dumps(record))
    with caplog.at_level("WARNING", logger="dimctrl"):
        results = run_sweep(_cells(2, log), folder)
    assert results["task/seed=1"].result["square"] == 1  # recomputed, not read back
    assert log.read_text().split() == ["0", "1", "1"]  # only the edited cell ran again
    assert "seed=1.json" in caplog.text and "checksum" in caplog.text
    assert json.loads(path.read_text())["result"]["square"] == 1


def test_an_unreachable_ray_cluster_fails_fast(tmp_path):
    pytest.importorskip("ray")
    start = time.perf_counter()
    with pytest.raises(DimctrlError, match=r"no Ray cluster answers at 127\.0\.0\.1:1"):
        run_sweep(_cells(1), tmp_path / "s", backend="ray", address="127.0.0.1:1")
    assert time.perf_counter() - start < 30
    with pytest.raises(DimctrlError, match="HOST:PORT"):
        run_sweep(_cells(1), tmp_path / "s", backend="ray", address="nowhere")
