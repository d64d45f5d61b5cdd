"""One BLAS thread inside a control step (:mod:`dimctrl.threads`)."""

import numpy as np
import pytest
from threadpoolctl import ThreadpoolController

from dimctrl.threads import OneBlasThread


def _counts() -> list[int]:
    return [lib.get_num_threads() for lib in ThreadpoolController().select(user_api="blas").lib_controllers]


def test_the_blas_libraries_run_one_thread_inside_and_get_their_count_back_after():
    np.ones((2, 2)) @ np.ones((2, 2))  # NumPy's BLAS loaded
    blas = ThreadpoolController().select(user_api="blas")
    with blas.limit(limits=2):
        if not _counts() or max(_counts()) < 2:
            pytest.skip("no BLAS library here runs two threads")
        outside = _counts()
        one = OneBlasThread()
        with one:
            assert set(_counts()) == {1}
            with one:  # nested: still one, and the outer block's count is not lost
                assert set(_counts()) == {1}
            assert set(_counts()) == {1}
        assert _counts() == outside
        with pytest.raises(RuntimeError), one:  # an error inside gives the count back too
            raise RuntimeError("inside")
        assert _counts() == outside


def test_side_by_side_returns_both_results_and_waits_for_the_pool_where_this_side_raises():
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor

    from dimctrl.threads import side_by_side

    with ThreadPoolExecutor(1) as pool:
        assert side_by_side(pool, lambda: 1, lambda: threading.current_thread().name) == (
            1,
            pool.submit(lambda: threading.current_thread().name).result(),
        )
        ended = []

        def slow() -> None:
            time.sleep(0.05)
            ended.append(True)

        def fails() -> None:
            raise RuntimeError("this side failed")

        with pytest.raises(RuntimeError, match="this side failed"):
            side_by_side(pool, fails, slow)
        assert ended == [True]  # the pool's half had ended before the error came through


def test_resolved_gives_a_value_or_its_futures_result():
    from concurrent.futures import Future

    from dimctrl.threads import resolved

    done = Future()
    done.set_result(3)
    assert resolved(done) == 3 and resolved(4) == 4


def test_alongside_waits_for_a_task_started_before_even_where_this_side_fails():
    import time
    from concurrent.futures import ThreadPoolExecutor

    from dimctrl.threads import alongside

    with ThreadPoolExecutor(1) as pool:
        ended = []

        def slow() -> int:
            time.sleep(0.05)
            ended.append(True)
            return 7

        assert alongside(pool.submit(slow), lambda: 2) == (2, 7)

        def fails() -> None:
            raise RuntimeError("this side failed")

        ended.clear()
        with pytest.raises(RuntimeError, match="this side failed"):
            alongside(pool.submit(slow), fails)
        assert ended == [True]
