"""Bounded hand-overs between the daemon's pipeline threads: the mailbox from processing to evaluation and
the ring buffer that tees frame sets to the input recorder."""
from __future__ import annotations


import collections
import logging
import threading
import time
from typing import Callable


from trackerd.capture.ringbuffer import RingBuffer
from trackerd.records import FrameSet


log = logging.getLogger(__name__)


SLICE_S = 0.05                 # longest uninterrupted wait of any pipeline thread


# ================================================================================ hand-overs
class Mailbox:
    """Bounded hand-over between two pipeline threads.

    live: a full mailbox drops its oldest item for the new one (newest wins, counted in ``drops``).
    lossless: ``put`` waits for space (checking ``stop`` every slice). ``close`` lets the consumer drain
    what is left and then see :data:`CLOSED`. ``on_drop`` is called with every item that is dropped
    or discarded (the device path frees the item's output slot).
    """

    def __init__(self, capacity: int, lossless: bool, on_drop: Callable[[object], None] | None = None):
        self.on_drop = on_drop
        self.capacity = max(1, capacity)
        self.lossless = lossless
        self._q: collections.deque = collections.deque()
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self.drops = 0
        self.puts = 0

    def put(self, item, stop: threading.Event) -> bool:
        dropped = None
        with self._cond:
            while self.lossless and len(self._q) >= self.capacity:
                if stop.is_set() or self._closed:
                    return False
                self._cond.wait(SLICE_S)
            if self._closed:
                return False
            if len(self._q) >= self.capacity:
                dropped = self._q.popleft()
                self.drops += 1
            self._q.append(item)
            self.puts += 1
            self._cond.notify_all()
        if dropped is not None and self.on_drop is not None:
            self.on_drop(dropped)
        return True

    def get(self, timeout: float):
        with self._cond:
            deadline = time.monotonic() + timeout
            while not self._q:
                if self._closed:
                    return CLOSED
                rem = deadline - time.monotonic()
                if rem <= 0:
                    return None
                self._cond.wait(min(rem, SLICE_S))
            item = self._q.popleft()
            self._cond.notify_all()
            return item

    def close(self) -> int:
        """No more puts; returns how many items are still queued."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
            return len(self._q)

    def discard(self) -> int:
        with self._cond:
            items = list(self._q)
            self._q.clear()
            self._cond.notify_all()
        if self.on_drop is not None:
            for it in items:
                self.on_drop(it)
        return len(items)

    def __len__(self) -> int:
        with self._cond:
            return len(self._q)


CLOSED = object()


class TeeRing(RingBuffer):
    """The ring buffer, plus: every frame set the acquisition manager stores is first offered to the
    input recorder (so the recording holds what the sources delivered, drops included), and the ring
    closes itself after ``max_sets`` sets (``sources.max_frames``)."""

    def __init__(self, capacity: int, policy: str, tee: Callable[[FrameSet], None] | None = None,
                 max_sets: int | None = None):
        super().__init__(capacity, policy)
        self._tee = tee
        self._max_sets = max_sets
        self._offered = 0

    def put(self, item, timeout=None, stop=None):
        if self._max_sets is not None and self._offered >= self._max_sets:
            return None
        self._offered += 1
        if self._tee is not None:
            self._tee(item)
        seq = super().put(item, timeout, stop)
        if self._max_sets is not None and self._offered >= self._max_sets:
            self.close()
        return seq
