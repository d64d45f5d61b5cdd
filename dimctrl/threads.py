"""One BLAS thread for a control step's linear algebra (:class:`OneBlasThread`), and one
helper thread for the physics a control step can do side by side (:func:`helper`,
:func:`side_by_side`, :func:`alongside`, :func:`resolved`), and one worker thread for what a
control step leaves for after its action (:func:`worker`).

A control step's matrices are small (tens to a few hundred rows), but OpenBLAS splits the
larger of its products over every core from about 260 thousand multiply-adds on (on Hopper the
condensed MPC's, not on the smaller tasks). Handing a product to a second thread and waiting
for it costs more than the product, and after each product that thread spins for more work:
where the control loop shares the machine (an evaluation's workers, a robot's own processes)
it takes a core from someone. Its rounding also depends on the number of threads, so a run
repeats exactly only where that number is fixed. Measured on Hopper with MPC, 150 steps
beside an evaluation's two workers on this project's 2-core machine: the second thread ran
for 2.7 s of the run's 9.6 s, which took 4.5 s with one thread; the median call 24.3 and 14.7
ms against 8.6 and 10.8 (two rounds); an evaluation of five Hopper scenarios, 20 episodes,
23 against 7 minutes with the BLAS libraries at one thread. On a quiet machine the medians
were alike (``docs/controller.md``).

:mod:`threadpoolctl` finds the BLAS libraries loaded in the process; their thread counts are
set to one inside the block and put back after it (a few microseconds). The counts are the
process's, so one shared block serves every controller (:func:`on_one_blas_thread`).

MuJoCo's ``mj_step`` releases the interpreter lock, so two chains of simulator steps on two
``MjData`` run on two cores at once (Hopper, 400 control steps on each of two: 61 ms one after
the other, 32 ms side by side). :func:`helper` is the process's one persistent helper thread
for that; handing it a task and waiting for the result costs about 20 µs. :func:`side_by_side`
runs one task there while this thread runs another.
"""

from __future__ import annotations

import functools
import os
import threading
from collections.abc import Callable
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from types import TracebackType
from typing import Any, TypeVar

_F = TypeVar("_F", bound=Callable[..., Any])
_T = TypeVar("_T")
_U = TypeVar("_U")


class OneBlasThread:
    """A reusable context manager: the process's BLAS libraries run one thread inside it.

    The libraries are looked up at the first entry (those loaded by then: NumPy's and SciPy's
    OpenBLAS, torch's); each gets back the count it had outside the outermost block.
    """

    def __init__(self) -> None:
        self._libraries: list[Any] | None = None
        self._outside: list[int] = []
        self._depth = 0
        self._lock = threading.Lock()

    def __enter__(self) -> OneBlasThread:
        with self._lock:
            self._depth += 1
            if self._depth == 1:
                self._one()
        return self

    def _one(self) -> None:
        if self._libraries is None:
            from threadpoolctl import ThreadpoolController

            self._libraries = list(ThreadpoolController().select(user_api="blas").lib_controllers)
        self._outside = [lib.get_num_threads() for lib in self._libraries]
        for lib, n in zip(self._libraries, self._outside, strict=True):
            if n != 1:
                lib.set_num_threads(1)

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        with self._lock:
            self._depth -= 1
            if self._depth > 0:
                return
            for lib, n in zip(self._libraries or [], self._outside, strict=True):
                if n != 1:
                    lib.set_num_threads(n)


_SHARED = OneBlasThread()


def on_one_blas_thread(method: _F) -> _F:
    """Run ``method`` inside the process's shared :class:`OneBlasThread` block."""

    @functools.wraps(method)
    def within(*args: Any, **kwargs: Any) -> Any:
        with _SHARED:
            return method(*args, **kwargs)

    return within  # type: ignore[return-value]


_HELPER: tuple[int, ThreadPoolExecutor] | None = None  # with the process that started it
_HELPER_LOCK = threading.Lock()


def helper() -> ThreadPoolExecutor:
    """The process's one helper thread (started at the first call, a daemon-like worker that
    ends with the interpreter; a forked child starts its own). Its tasks run one at a time, in
    the order handed in: a task must not wait on another task of this helper."""
    global _HELPER
    with _HELPER_LOCK:
        if _HELPER is None or _HELPER[0] != os.getpid():
            _HELPER = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="dimctrl-helper"))
        return _HELPER[1]


_WORKER: tuple[int, ThreadPoolExecutor] | None = None
_WORKER_LOCK = threading.Lock()


def worker() -> ThreadPoolExecutor:
    """The process's one thread for work a control step leaves for after its action (the
    identification learning from the step: ``ResidualConfig.deferred_learning``), started at
    the first call (a forked child starts its own). Apart from :func:`helper`, so that its tasks
    may hand the helper their physics and wait for it."""
    global _WORKER
    with _WORKER_LOCK:
        if _WORKER is None or _WORKER[0] != os.getpid():
            _WORKER = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="dimctrl-worker"))
        return _WORKER[1]


def side_by_side(pool: Executor, here: Callable[[], _T], there: Callable[[], _U]) -> tuple[_T, _U]:
    """``there`` on ``pool``'s thread while ``here`` runs on this one; both results. The pool's
    task is waited for even where ``here`` raises: what it works on is free again only then."""
    return alongside(pool.submit(there), here)


def alongside(task: Future[_U], here: Callable[[], _T]) -> tuple[_T, _U]:
    """``here`` on this thread while ``task`` (started already) runs on its own; both results.
    The task is waited for even where ``here`` raises (:func:`side_by_side`)."""
    try:
        mine = here()
    finally:
        theirs = task.result()
    return mine, theirs


def resolved(value: _T | Future[_T]) -> _T:
    """``value``, or where it is being made on another thread (a future), its result."""
    return value.result() if isinstance(value, Future) else value
