import threading
import time

import pytest

from piano.parallel import available_cores, thread_map


def test_results_come_back_in_input_order_whatever_finishes_first():
    def slow_first(x: int) -> int:
        time.sleep(0.02 * (5 - x))
        return x * x

    assert thread_map(slow_first, range(5), threads=3) == [0, 1, 4, 9, 16]


def test_pieces_run_on_several_threads():
    seen = set()

    def record(_: int) -> None:
        seen.add(threading.get_ident())
        time.sleep(0.05)

    thread_map(record, range(4), threads=2)
    assert len(seen) == 2


def test_one_thread_is_a_plain_loop_in_the_caller():
    assert thread_map(lambda _: threading.get_ident(), range(3), threads=1) == [threading.get_ident()] * 3
    assert thread_map(lambda x: x, []) == []


def test_an_exception_in_a_piece_reaches_the_caller():
    def fail_on_two(x: int) -> int:
        if x == 2:
            raise ValueError("piece 2")
        return x

    with pytest.raises(ValueError, match="piece 2"):
        thread_map(fail_on_two, range(4), threads=2)


def test_available_cores_is_positive():
    assert available_cores() >= 1
