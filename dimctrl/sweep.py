"""A sweep of independent cells, run locally or on a Ray cluster, resumable cell by cell.

A benchmark or an evaluation is a set of independent cells (a seed of an algorithm on a task;
a scenario x controller x episode block). :func:`run_sweep` runs them and writes each cell's
result to its own JSON file in the sweep's folder the moment it finishes (atomically), so:

* an interrupted sweep, run again with the same folder, skips every finished cell and runs
  only what is left;
* each record carries a checksum; one that was changed after it was written is not used
  (the cell runs again, with a warning);
* a cell that raises (or whose worker process dies) is recorded as failed, with its error,
  and the others carry on; a failed cell is tried again by the next run;
* the result does not depend on the backend: ``local`` (this process with ``workers=1``,
  else a pool of spawned processes) or ``ray`` (``address=None`` starts a local Ray
  instance; Ray is an optional extra, ``pip install ray``).

A cell names its work by import path (``"package.module:function"``) and keyword arguments
that JSON can hold, so it can be sent to another process or machine and recorded beside its
result.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import os
import re
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

from dimctrl.atomic import write_text
from dimctrl.errors import DimctrlError, Interrupted

log = logging.getLogger(__name__)  # a child of the "dimctrl" logger
BACKENDS = ("local", "ray")
_SAFE = re.compile(r"[A-Za-z0-9._=+-]+")


@dataclass(frozen=True)
class Cell:
    """One independent piece of a sweep.

    Parameters
    ----------
    key : str
        Unique within the sweep; ``/``-separated parts of letters, digits and ``._=+-`` (it
        names the result file, e.g. ``"hopper-damped/h-mpc"``).
    fn : str
        ``"package.module:function"``, called as ``function(**kwargs)``; it returns what JSON
        can hold.
    kwargs : dict
        Its keyword arguments (JSON-serialisable).
    same : str, optional
        ``"package.module:function"`` telling whether a recorded cell's kwargs describe the same
        work as these: ``function(recorded, kwargs) -> bool``. By default they must be equal
        (as JSON holds them); a sweep whose kwargs hold a config can instead compare the
        configs rebuilt with today's defaults, so that a setting added since a record was
        written counts as having had its default.
    """

    key: str
    fn: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    same: str | None = None

    def __post_init__(self) -> None:
        parts = self.key.split("/")
        if not self.key or not all(_SAFE.fullmatch(p) and p not in (".", "..") for p in parts):
            raise ValueError(f"cell key {self.key!r}: use '/'-separated parts of letters, digits and ._=+-")
        if ":" not in self.fn:
            raise ValueError(f"cell {self.key!r}: fn must be 'package.module:function', got {self.fn!r}")
        try:
            json.dumps(self.kwargs)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"cell {self.key!r}: kwargs must be JSON-serialisable ({exc})") from exc


@dataclass(frozen=True)
class CellResult:
    """What one cell gave: ``status`` ``"done"`` (with ``result``) or ``"failed"`` (with
    ``error``), and the seconds it took."""

    key: str
    status: Literal["done", "failed"]
    result: Any = None
    error: str | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "done"


def execute(cell: Cell) -> CellResult:
    """Run one cell here and now; an exception becomes a failed result carrying its traceback."""
    start = time.perf_counter()
    try:
        module, name = cell.fn.split(":", 1)
        fn = getattr(importlib.import_module(module), name)
        # It must be recordable, and it is returned as it will be read back (tuples as lists).
        result = json.loads(json.dumps(fn(**cell.kwargs), allow_nan=True))
        return CellResult(cell.key, "done", result=result, seconds=time.perf_counter() - start)
    except Interrupted:  # a signal asked to stop: the sweep ends, the cell stays unrecorded
        raise
    except Exception as exc:  # a cell's failure is data, not the sweep's end
        error = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}"
        return CellResult(cell.key, "failed", error=error, seconds=time.perf_counter() - start)


def _path(folder: Path, key: str) -> Path:
    return folder / f"{key}.json"


def _digest(record: dict[str, Any]) -> str:
    """SHA-256 of a record's canonical JSON without its own checksum."""
    body = {k: v for k, v in record.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode("utf-8")).hexdigest()


def _write(folder: Path, cell: Cell, res: CellResult) -> None:
    path = _path(folder, cell.key)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"key": cell.key, "fn": cell.fn, "kwargs": cell.kwargs, "status": res.status,
              "result": res.result, "error": res.error, "seconds": res.seconds}  # fmt: skip
    write_text(path, json.dumps({**record, "sha256": _digest(record)}, indent=1) + "\n")


def load_finished(folder: Path, cells: Sequence[Cell], quiet: bool = False) -> dict[str, CellResult]:
    """The cells of ``cells`` that a sweep in ``folder`` already finished (status done, the same
    work recorded). A file for the same key but other work is an error: the folder belongs to
    another sweep. A record whose checksum does not match (edited after it was written, or
    written by a dimctrl that kept none) is not used: the cell runs again, with a warning
    (``quiet``: none)."""
    finished: dict[str, CellResult] = {}
    for cell in cells:
        path = _path(folder, cell.key)
        if not path.exists():
            continue
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:  # a write is atomic: this is someone else's file
            raise DimctrlError(f"{path}: not a sweep cell's record ({exc}); remove it or use another folder") from exc
        if not isinstance(record, dict):
            raise DimctrlError(f"{path}: not a sweep cell's record (no JSON object); remove it or use another folder")
        if record.get("fn") != cell.fn or not _same_work(cell, record.get("kwargs")):
            raise DimctrlError(f"{path}: recorded for other work than cell {cell.key!r}; choose another folder")
        if record.get("sha256") != _digest(record):
            if not quiet:
                log.warning("%s: the record does not match its checksum (changed after it was written); "
                            "cell %s runs again", path, cell.key)  # fmt: skip
            continue
        if record.get("status") == "done":
            finished[cell.key] = CellResult(cell.key, "done", result=record.get("result"), seconds=record["seconds"])
    return finished


def _same_work(cell: Cell, recorded: Any) -> bool:
    current = json.loads(json.dumps(cell.kwargs))  # as JSON holds it (a tuple comes back as a list)
    if cell.same is None or not isinstance(recorded, dict):
        return bool(recorded == current)
    module, name = cell.same.split(":", 1)
    return bool(getattr(importlib.import_module(module), name)(recorded, current))


def run_sweep(
    cells: Iterable[Cell], folder: str | Path, backend: str = "local", workers: int = 1,
    address: str | None = None, progress: Callable[[CellResult, int, int], None] | None = None,
) -> dict[str, CellResult]:  # fmt: skip
    """Run every cell not yet finished in ``folder``; returns all cells' results by key.

    Parameters
    ----------
    cells : iterable of Cell
        The sweep (keys unique).
    folder : path
        Where each cell's record is written as it finishes (created if missing).
    backend : {"local", "ray"}
        Local processes (``workers=1``: this process) or a Ray cluster.
    workers : int
        Local processes at a time (ignored by Ray, which schedules on its cluster).
    address : str, optional
        Ray: the cluster to join (None: start a local instance).
    progress : callable, optional
        Called after each cell with its result, the number finished and the total.
    """
    cells = list(cells)
    keys = [c.key for c in cells]
    if len(set(keys)) != len(keys):
        repeated = sorted({k for k in keys if keys.count(k) > 1})
        raise DimctrlError(f"sweep cell keys must be unique; repeated: {repeated}")
    if backend not in BACKENDS:
        raise DimctrlError(f"sweep backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if workers < 1:
        raise DimctrlError(f"sweep workers must be >= 1, got {workers}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    results = load_finished(folder, cells)
    todo = [c for c in cells if c.key not in results]
    total, count = len(cells), len(results)

    def finish(cell: Cell, res: CellResult) -> None:
        nonlocal count
        _write(folder, cell, res)
        results[cell.key] = res
        count += 1
        if progress is not None:
            progress(res, count, total)

    if backend == "ray":
        _run_ray(todo, address, finish)
    elif workers == 1:
        for cell in todo:
            finish(cell, execute(cell))
    else:
        _run_pool(todo, workers, finish)
    return {k: results[k] for k in keys}


def _exit_with(parent: int, every: float = 1.0) -> None:
    """A worker's initialiser: end this process once ``parent`` is gone. A sweep killed from
    outside (``kill``, a closed session) otherwise leaves its workers training on, writing into
    the run folders a restarted sweep uses."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="sweep-parent-watch").start()


def _run_pool(todo: list[Cell], workers: int, finish: Callable[[Cell, CellResult], None]) -> None:
    """Spawned worker processes (a fresh interpreter each: no state shared with this one) that
    end with this process. A worker that dies takes the pool down with every cell in it; those
    cells then run again one at a time, each in a process of its own, so only the one that
    kills its process fails."""
    context, parent = get_context("spawn"), os.getpid()

    def pool(size: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(size, mp_context=context, initializer=_exit_with, initargs=(parent,))

    suspects: list[Cell] = []
    with pool(workers) as workers_pool:
        running: dict[Future[CellResult], Cell] = {workers_pool.submit(execute, c): c for c in todo}
        for future in as_completed(running):
            try:
                finish(running[future], future.result())
            except BrokenProcessPool:
                suspects.append(running[future])
    for cell in suspects:
        with pool(1) as alone:
            try:
                res = alone.submit(execute, cell).result()
            except BrokenProcessPool:
                res = CellResult(cell.key, "failed", error="its worker process died (a crash, not an exception)")
        finish(cell, res)


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Refuse a Ray address (``HOST:PORT`` or ``ray://HOST:PORT``) where nothing answers, which
    ``ray.init`` would otherwise retry for minutes."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise DimctrlError(f"--address takes HOST:PORT (or ray://HOST:PORT) of a Ray cluster, got {address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise DimctrlError(
            f"no Ray cluster answers at {address} ({exc.strerror or exc}); start one with 'ray start --head' "
            "or leave --address out to start a local one"
        ) from exc


def _run_ray(todo: list[Cell], address: str | None, finish: Callable[[Cell, CellResult], None]) -> None:
    try:
        import ray
    except ImportError as exc:
        raise DimctrlError("the ray backend needs Ray: pip install ray (or the 'ray' extra)") from exc
    if not ray.is_initialized():
        if address not in (None, "auto", "local"):
            _check_reachable(address)
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(execute)
    running = {remote.remote(c): c for c in todo}
    while running:
        ready, _ = ray.wait(list(running), num_returns=1)
        for ref in ready:
            cell = running.pop(ref)
            try:
                res = ray.get(ref)
            except Exception as exc:  # a worker that died
                res = CellResult(cell.key, "failed", error=f"{type(exc).__name__}: {exc}")
            finish(cell, res)
