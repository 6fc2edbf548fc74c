"""A bounded, thread-safe ring buffer between acquisition (producer) and processing (consumer).

Two policies:

* ``"live"`` -- *latest frame wins*. ``put`` never blocks: when the buffer is full the oldest unread
  item is overwritten and counted as a drop. ``get`` returns the **newest** unread item; the older
  unread ones are discarded and counted as drops. A slow consumer therefore always works on the most
  recent frame set and never on a backlog, and after the producer stops
  ``drops == puts - gets`` exactly (nothing is ever delivered twice).
* ``"lossless"`` -- FIFO. ``put`` blocks the producer while the buffer is full (until space, its
  ``timeout``, a ``stop`` event, or :meth:`close`); nothing is ever dropped. Used for offline replay
  ("max" pacing), where every frame must be processed.

Slots hold **references** (FrameSets and their images are not copied on the hot path). A slot is
cleared as soon as its item is read or overwritten, so at most ``capacity`` frame sets are kept alive
by the buffer and memory stays flat however long the consumer stalls. Images are not preallocated per
slot: OpenCV's decoders allocate a fresh array per frame (about 0.1 ms for 960x540x3), and writing into
slot-owned arrays would force the ring to track when downstream stages have finished with a slot --
a lifetime problem (ZeroMQ zero-copy sends, the viewer) for no measurable gain.

Every stored item gets a monotonically increasing sequence number (0, 1, 2, ...), returned by
:meth:`put` and by :meth:`get_entry`.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

from trackerd.errors import ConfigError

__all__ = ["RingBuffer", "RingStats", "POLICIES"]

POLICIES = ("live", "lossless")
_SLICE = 0.05   # seconds between checks of a stop event while blocked


@dataclass
class RingStats:
    """Counters of a :class:`RingBuffer` (a snapshot)."""

    puts: int = 0               # items stored
    gets: int = 0               # items delivered
    drops: int = 0              # items never delivered (live policy only)
    overwritten: int = 0        # ... of which overwritten by put on a full buffer
    skipped: int = 0            # ... of which skipped by get returning the newest
    put_timeouts: int = 0       # lossless puts that gave up (timeout, stop, close)
    high_water: int = 0         # most items ever held at once
    size: int = 0               # items held now
    capacity: int = 0
    closed: bool = False

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class RingBuffer:
    """See the module docstring. ``capacity`` >= 1, ``policy`` "live" or "lossless"."""

    def __init__(self, capacity: int, policy: Literal["live", "lossless"] = "live"):
        if not isinstance(capacity, int) or isinstance(capacity, bool) or capacity < 1:
            raise ConfigError(None, "ring_buffer.capacity", "an integer >= 1", capacity)
        if policy not in POLICIES:
            raise ConfigError(None, "ring_buffer.policy", "one of " + ", ".join(POLICIES), policy)
        self.capacity = capacity
        self.policy = policy
        self._slots: list[Any] = [None] * capacity
        self._write = 0          # sequence number of the next item to store
        self._read = 0           # sequence number of the oldest unread item
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self._stats = RingStats(capacity=capacity)

    # ------------------------------------------------------------------ helpers
    def __len__(self) -> int:
        with self._cond:
            return self._write - self._read

    @property
    def closed(self) -> bool:
        return self._closed

    def _wait(self, pred, timeout: float | None, stop: threading.Event | None) -> bool:
        """Wait on the condition (held) until ``pred()``; False on timeout / stop / close."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not pred():
            if self._closed or (stop is not None and stop.is_set()):
                return False
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return False
            if stop is not None:
                remaining = _SLICE if remaining is None else min(remaining, _SLICE)
            self._cond.wait(remaining)
        return True

    # ------------------------------------------------------------------ producer
    def put(self, item, timeout: float | None = None, stop: threading.Event | None = None) -> int | None:
        """Store ``item``; returns its sequence number, or None if it was not stored.

        live: never blocks (overwrites the oldest unread item when full). lossless: blocks while full,
        for at most ``timeout`` seconds (None: no limit) or until ``stop`` is set or :meth:`close`.
        A closed buffer stores nothing.
        """
        with self._cond:
            if self._closed:
                self._stats.put_timeouts += 1
                return None
            if self._write - self._read >= self.capacity:
                if self.policy == "live":
                    self._slots[self._read % self.capacity] = None
                    self._read += 1
                    self._stats.drops += 1
                    self._stats.overwritten += 1
                elif not self._wait(lambda: self._write - self._read < self.capacity, timeout, stop):
                    self._stats.put_timeouts += 1
                    return None
            seq = self._write
            self._slots[seq % self.capacity] = item
            self._write += 1
            self._stats.puts += 1
            self._stats.high_water = max(self._stats.high_water, self._write - self._read)
            self._cond.notify_all()
            return seq

    # ------------------------------------------------------------------ consumer
    def get_entry(self, timeout: float | None = None,
                  stop: threading.Event | None = None) -> tuple[int, Any] | None:
        """(sequence number, item), or None on timeout, stop, or when closed and empty.

        live: the newest unread item (older unread ones are dropped and counted). lossless: the oldest.
        Items stored before :meth:`close` are still delivered after it.
        """
        with self._cond:
            if not self._wait(lambda: self._write > self._read, timeout, stop):
                if self._write == self._read:
                    return None
            if self.policy == "live":
                skipped = self._write - self._read - 1
                for s in range(self._read, self._write - 1):
                    self._slots[s % self.capacity] = None
                self._read += skipped
                self._stats.drops += skipped
                self._stats.skipped += skipped
            seq = self._read
            slot = seq % self.capacity
            item = self._slots[slot]
            self._slots[slot] = None
            self._read += 1
            self._stats.gets += 1
            self._cond.notify_all()
            return seq, item

    def get(self, timeout: float | None = None, stop: threading.Event | None = None):
        """The next item (see :meth:`get_entry`) or None."""
        e = self.get_entry(timeout, stop)
        return None if e is None else e[1]

    # ------------------------------------------------------------------ control
    def close(self) -> None:
        """No more puts; wakes every blocked producer and consumer (consumers drain what is left)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def stats(self) -> RingStats:
        with self._cond:
            s = RingStats(**self._stats.__dict__)
            s.size = self._write - self._read
            s.closed = self._closed
            return s

    @property
    def last_seq(self) -> int:
        """Sequence number of the most recently stored item (-1 before the first put)."""
        with self._cond:
            return self._write - 1
