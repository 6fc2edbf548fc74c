"""Ring buffer: live (latest wins, drops counted) and lossless (FIFO, blocking) policies, with real threads."""
from __future__ import annotations

import threading
import time

import pytest

from trackerd.errors import ConfigError
from trackerd.capture.ringbuffer import RingBuffer


def test_rejects_bad_arguments():
    with pytest.raises(ConfigError, match="ring_buffer.capacity"):
        RingBuffer(0)
    with pytest.raises(ConfigError, match=r"ring_buffer.policy.*live, lossless"):
        RingBuffer(4, policy="fifo")


def test_live_get_returns_newest_and_counts_skipped():
    rb = RingBuffer(4, "live")
    assert rb.last_seq == -1
    assert [rb.put(i) for i in range(3)] == [0, 1, 2]
    assert rb.get_entry(timeout=0) == (2, 2)
    s = rb.stats()
    assert (s.puts, s.gets, s.drops, s.skipped, s.size) == (3, 1, 2, 2, 0)
    assert rb.get(timeout=0.01) is None


def test_live_put_overwrites_oldest_when_full():
    rb = RingBuffer(3, "live")
    for i in range(10):
        assert rb.put(i) == i           # never blocks
    s = rb.stats()
    assert s.overwritten == 7 and s.size == 3 and s.high_water == 3
    assert rb.get(timeout=0) == 9
    s = rb.stats()
    assert s.drops == 9 == s.puts - s.gets


def test_lossless_fifo_and_put_timeout():
    rb = RingBuffer(2, "lossless")
    assert rb.put("a") == 0 and rb.put("b") == 1
    t = time.monotonic()
    assert rb.put("c", timeout=0.1) is None         # full: blocks, then gives up
    assert 0.08 <= time.monotonic() - t < 1.0
    assert rb.get() == "a" and rb.get() == "b"
    s = rb.stats()
    assert s.drops == 0 and s.put_timeouts == 1


def test_live_slow_consumer_drops_equal_produced_minus_consumed():
    rb = RingBuffer(4, "live")
    n = 300
    got: list[int] = []

    def consumer():
        while True:
            e = rb.get_entry(timeout=2.0)
            if e is None:
                return
            got.append(e[1])
            time.sleep(0.003)       # slower than the producer

    th = threading.Thread(target=consumer)
    th.start()
    for i in range(n):
        rb.put(i)
        if i % 10 == 0:
            time.sleep(0.001)
    rb.close()
    th.join(5)
    assert not th.is_alive()
    s = rb.stats()
    assert s.puts == n and s.gets == len(got)
    assert 0 < len(got) < n                             # the consumer really was slow
    assert s.drops == n - len(got)
    assert got == sorted(got) and len(set(got)) == len(got)   # newest first, never twice
    assert got[-1] == n - 1                              # the newest item is always delivered


def test_lossless_never_drops_and_blocks_producer():
    rb = RingBuffer(3, "lossless")
    n = 60
    got: list[int] = []
    produced_at: list[float] = []

    def producer():
        for i in range(n):
            assert rb.put(i) == i
            produced_at.append(time.monotonic())
        rb.close()

    th = threading.Thread(target=producer)
    t0 = time.monotonic()
    th.start()
    time.sleep(0.2)
    assert len(produced_at) == 3                         # blocked after filling the buffer
    while True:
        item = rb.get(timeout=2.0)
        if item is None:
            break
        got.append(item)
        time.sleep(0.002)
    th.join(2)
    assert got == list(range(n))
    s = rb.stats()
    assert s.drops == 0 and s.puts == s.gets == n and s.high_water == 3
    assert produced_at[-1] - t0 > 0.2 + 0.002 * (n - 4)  # the producer waited for the consumer


def test_close_wakes_blocked_consumer_and_producer():
    rb = RingBuffer(1, "lossless")
    results = {}

    def consumer(name, buf):
        t = time.monotonic()
        results[name] = (buf.get(), time.monotonic() - t)

    empty = RingBuffer(2, "live")
    c = threading.Thread(target=consumer, args=("c", empty))
    c.start()
    rb.put("x")

    def producer():
        t = time.monotonic()
        results["p"] = (rb.put("y"), time.monotonic() - t)

    p = threading.Thread(target=producer)
    p.start()
    time.sleep(0.1)
    assert c.is_alive() and p.is_alive()                  # both are blocked (no timeout)
    empty.close()
    rb.close()
    c.join(1)
    p.join(1)
    assert not c.is_alive() and not p.is_alive()
    assert results["c"][0] is None and results["p"][0] is None
    assert rb.get() == "x"                                # items stored before close still drain
    assert rb.get() is None and rb.put("z") is None


def test_stop_event_unblocks():
    rb = RingBuffer(1, "lossless")
    stop = threading.Event()
    threading.Timer(0.1, stop.set).start()
    t = time.monotonic()
    assert rb.get(stop=stop) is None
    assert time.monotonic() - t < 1.0
