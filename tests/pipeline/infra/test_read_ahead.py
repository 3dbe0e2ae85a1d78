"""The one read-ahead (pipeline/infra/read_ahead.py) that the extraction and the training loop share."""

import threading
import time

import pytest

from pipeline.infra.read_ahead import ReadAhead


def test_items_come_in_order_and_at_most_depth_ahead():
    made = []

    def produce():
        for i in range(10):
            made.append(i)
            yield i

    r = ReadAhead(produce, depth=2)
    it = iter(r)
    assert next(it) == 0
    time.sleep(0.3)  # the thread runs ahead until the queue is full: 2 waiting, 1 held by the blocked put
    assert len(made) <= 4
    assert list(it) == list(range(1, 10))
    r.close()


def test_an_error_in_the_thread_is_raised_at_the_consumer_as_it_was():
    def produce():
        yield 1
        raise KeyError("frame 3")

    r = ReadAhead(produce)
    it = iter(r)
    assert next(it) == 1
    with pytest.raises(KeyError, match="frame 3"):
        next(it)
    r.close()


def test_close_stops_a_thread_whose_items_were_never_taken():
    def produce():
        i = 0
        while True:
            yield i
            i += 1

    r = ReadAhead(produce, depth=1, name="fr3d-test-read-ahead")
    time.sleep(0.05)
    r.close()
    assert not any(t.name == "fr3d-test-read-ahead" for t in threading.enumerate())


def test_inline_makes_the_items_in_the_callers_thread():
    where = []

    def produce():
        for i in range(3):
            where.append(threading.current_thread())
            yield i

    r = ReadAhead(produce, threaded=False)
    assert list(r) == [0, 1, 2] and set(where) == {threading.current_thread()}
    r.close()
