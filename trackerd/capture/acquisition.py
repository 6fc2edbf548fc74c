"""The acquisition manager: per-camera frames -> synchronised FrameSets -> the ring buffer.

One manager thread (``acquisition``) takes frames from every source's queue and assembles sets:

* ``mode="index"`` (recordings): set *k* holds every camera's frame *k*. It is emitted as soon as all
  cameras that can still deliver frame *k* have done so; a camera at end of stream is marked invalid
  at once, and a camera that has not delivered *k* ``timeout_ms`` after the first camera did (lagging,
  stalled) is marked invalid for that set -- the manager never waits forever. Until that camera
  delivers again, later sets do not wait for it (a stalled camera costs one timeout, not one per set).
  Frames that arrive for an index already emitted are discarded and counted as ``late``.
* ``mode="timestamp"`` (live cameras): the reference time is the camera head (oldest queued frame)
  time that the most cameras have a frame within ``tolerance_ms`` of (ties: the earliest), so one
  camera out of step is flagged rather than splitting every set; every camera contributes its frame
  nearest to it. A camera whose nearest frame is more
  than ``tolerance_ms`` away, and that cannot deliver a nearer one (or not within ``timeout_ms``), is
  marked invalid for that set, and the set is counted as ``out_of_sync``. Unused older frames are
  discarded (``unpaired``).

Each emitted :class:`~trackerd.records.FrameSet` gets a sequence number, ``source`` ("replay" when every
camera is a recording, else "live"), ``t_assembled`` and ``timings["acquisition"]`` (ms from the first
of its frames being received to assembly); its ``skew_ms`` property is the spread of its capture times,
which the manager also keeps (last, max, mean).

Camera health is in :meth:`AcquisitionManager.camera_status`: ``ok``, ``lagging`` (missed the last set
on timeout), ``silent`` (no frame for ``silent_after_ms``), ``eos``, ``error``; each transition is
logged (warning for lagging/silent/error). A source held back by the pipeline (on-demand reading
waiting for a credit, e.g. behind a long automatic start) is not silent.
"""
from __future__ import annotations

import collections
import logging
import math
import threading
import time
from typing import Literal, Sequence

from trackerd.errors import ConfigError
from trackerd.capture.ringbuffer import RingBuffer
from trackerd.capture.sources import FrameSource
from trackerd.records import Frame, FrameSet

__all__ = ["AcquisitionManager", "MODES"]

log = logging.getLogger(__name__)

MODES = ("index", "timestamp")
_IDLE_WAIT = 0.05


class AcquisitionManager:
    """Assemble synchronised frame sets from ``sources`` (``sources[c].camera_index == c``).

    Args:
        sources: one :class:`~trackerd.capture.sources.FrameSource` per camera, in camera order.
        mode: "index" (recordings) or "timestamp" (live).
        tolerance_ms: timestamp mode: largest accepted distance of a camera's frame to the reference.
        timeout_ms: how long a set waits for a missing camera after its first frame arrived.
        ring: where sets go; default: 8 slots, "lossless" if every source replays at "max" pacing,
            else "live".
        silent_after_ms: a camera without a frame for this long is "silent" (default 3x timeout, >= 1 s).
        close_ring_at_end: close the ring when every source has ended (the consumer then drains it and
            sees None).
    """

    def __init__(self, sources: Sequence[FrameSource], mode: Literal["index", "timestamp"] = "index",
                 tolerance_ms: float = 20.0, timeout_ms: float = 200.0, ring: RingBuffer | None = None,
                 silent_after_ms: float | None = None, close_ring_at_end: bool = True):
        if mode not in MODES:
            raise ConfigError(None, "acquisition.mode", "one of " + ", ".join(MODES), mode)
        if not sources:
            raise ConfigError(None, "cameras", "at least one camera source", 0)
        for c, s in enumerate(sources):
            if s.camera_index != c:
                raise ConfigError(None, f"cameras[{c}].camera_index",
                                  f"{c} (sources are given in camera order)", s.camera_index)
        if not (tolerance_ms >= 0 and math.isfinite(tolerance_ms)):
            raise ConfigError(None, "acquisition.tolerance_ms", "a number >= 0", tolerance_ms)
        if not (timeout_ms > 0 and math.isfinite(timeout_ms)):
            raise ConfigError(None, "acquisition.timeout_ms", "a number > 0", timeout_ms)
        self.sources = list(sources)
        self.n = len(self.sources)
        self.mode = mode
        self.tolerance = tolerance_ms / 1000.0
        self.timeout = timeout_ms / 1000.0
        self.silent_after = (silent_after_ms / 1000.0 if silent_after_ms is not None
                             else max(1.0, 3.0 * self.timeout))
        self.source_kind = "replay" if all(s.kind == "replay" for s in self.sources) else "live"
        if ring is None:
            lossless = all(s.kind == "replay" and getattr(s, "pacing", "") == "max" for s in self.sources)
            ring = RingBuffer(8, "lossless" if lossless else "live")
        self.ring = ring
        self.close_ring_at_end = close_ring_at_end

        self._wake = threading.Event()
        self._stop = threading.Event()
        self.done = threading.Event()          # every source ended and every set was emitted
        self._thread: threading.Thread | None = None
        self._pending: list[collections.deque[Frame]] = [collections.deque() for _ in range(self.n)]
        self._next_index: int | None = None
        self._seq = 0
        # counters
        self.sets = 0
        self.complete = 0
        self.incomplete = 0
        self.out_of_sync = 0
        self.ring_rejects = 0
        self.skew_ms_last = 0.0
        self.skew_ms_max = 0.0
        self._skew_sum = 0.0
        self.missing = [0] * self.n            # sets each camera was invalid in
        self.timeouts = [0] * self.n           # ... of which because it was waited for in vain
        self.late = [0] * self.n               # frames that arrived after their set was emitted
        self.unpaired = [0] * self.n           # timestamp mode: frames skipped without being used
        self.used = [0] * self.n
        self._last_seen = [time.monotonic()] * self.n
        self._lagging = [False] * self.n       # missed its last set on timeout (status)
        self._no_wait = [False] * self.n       # timed out and silent since: sets do not wait for it
        self._state = ["ok"] * self.n
        self._state_lock = threading.Lock()

    # ------------------------------------------------------------------ control
    def start(self, lead_s: float = 0.05) -> None:
        """Start every source on one shared replay clock (``lead_s`` from now), then the manager."""
        if self._thread is not None:
            raise RuntimeError("acquisition manager already started")
        t0 = time.monotonic() + lead_s
        epoch = time.time() + lead_s
        now = time.monotonic()
        self._last_seen = [now] * self.n
        for s in self.sources:
            s.start(t0=t0, epoch=epoch, notify=self._wake.set)
        self._thread = threading.Thread(target=self._run, name="acquisition", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 1.0) -> None:
        """Stop every source (all at once, then join within ``timeout`` in total) and the manager."""
        deadline = time.monotonic() + timeout
        for s in self.sources:
            s.request_stop()
        self._stop.set()
        self._wake.set()
        for s in self.sources:
            s.stop(timeout=max(0.01, deadline - time.monotonic()))
        if self._thread is not None:
            self._thread.join(max(0.01, deadline - time.monotonic()))
            if self._thread.is_alive():
                log.warning("acquisition thread still running after stop")
        self.ring.close()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ status
    def camera_status(self) -> list[dict]:
        """Per camera: state, counters of this manager and of the source."""
        now = time.monotonic()
        out = []
        for c, s in enumerate(self.sources):
            self._update_state(c, now)
            d = s.stats()
            d.update(camera=c, state=self._state[c], used=self.used[c], missing=self.missing[c],
                     timeouts=self.timeouts[c], late=self.late[c], unpaired=self.unpaired[c],
                     last_frame_age_ms=round((now - self._last_seen[c]) * 1000.0, 1))
            out.append(d)
        return out

    def status(self) -> dict:
        return {
            "mode": self.mode, "source": self.source_kind, "sets": self.sets, "complete": self.complete,
            "incomplete": self.incomplete, "out_of_sync": self.out_of_sync,
            "ring_rejects": self.ring_rejects, "skew_ms_last": round(self.skew_ms_last, 3),
            "skew_ms_max": round(self.skew_ms_max, 3),
            "skew_ms_mean": round(self._skew_sum / self.sets, 3) if self.sets else 0.0,
            "done": self.done.is_set(), "ring": self.ring.stats().as_dict(),
            "cameras": self.camera_status(),
        }

    def _set_state(self, c: int, state: str):
        with self._state_lock:          # status() may be called from any thread
            old = self._state[c]
            if old == state:
                return
            self._state[c] = state
        name = self.sources[c].name
        if state in ("lagging", "silent"):
            log.warning("camera %d (%s) is %s", c, name, state)
        elif state == "error":
            log.warning("camera %d (%s) ended with an error: %s", c, name, self.sources[c].error)
        elif state == "eos":
            log.info("camera %d (%s) reached end of stream", c, name)
        elif state == "ok" and old in ("lagging", "silent"):
            log.info("camera %d (%s) is back", c, name)

    def _update_state(self, c: int, now: float):
        s = self.sources[c]
        if getattr(s, "held", False):   # waiting for the pipeline to take a frame (on-demand reading)
            self._last_seen[c] = now
        if self._done(c):
            self._set_state(c, "error" if s.error else "eos")
        elif now - self._last_seen[c] > self.silent_after:
            self._set_state(c, "silent")
        elif self._lagging[c]:
            self._set_state(c, "lagging")
        else:
            self._set_state(c, "ok")

    # ------------------------------------------------------------------ the thread
    def _done(self, c: int) -> bool:
        """Camera c will deliver nothing more: its stream ended and nothing is left queued or pending."""
        return self.sources[c].eos and not self._pending[c]

    def _drain(self) -> None:
        # At most ``queue_size`` frames per camera are held here: the rest stay in the source's own
        # bounded queue, so a replay reader blocks (back-pressure) and a live one drops its oldest,
        # instead of this list growing without bound while the ring is full (scripts/soak.py checks it).
        for c, s in enumerate(self.sources):
            cap = max(2, s.queue.maxlen)
            while True:
                if len(self._pending[c]) >= cap:
                    if len(s.queue):
                        self._last_seen[c] = time.monotonic()   # delivering, just not taken yet
                        self._no_wait[c] = False
                    break
                f = s.get(0.0)
                if f is None:
                    break
                self._pending[c].append(f)
                self._last_seen[c] = time.monotonic()
                self._no_wait[c] = False

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._wake.clear()
                self._drain()
                now = time.monotonic()
                for c in range(self.n):
                    self._update_state(c, now)
                if all(self._done(c) for c in range(self.n)):
                    break
                if self.mode == "index":
                    wait = self._step_index(now)
                else:
                    wait = self._step_timestamp(now)
                if wait is not None:
                    self._wake.wait(min(max(wait, 0.0005), _IDLE_WAIT))
        except Exception:
            log.error("acquisition thread failed", exc_info=True)
        finally:
            if not self._stop.is_set():
                self.done.set()
                log.info("acquisition finished: %d sets (%d incomplete)", self.sets, self.incomplete)
            if self.close_ring_at_end or self._stop.is_set():
                self.ring.close()

    # index mode --------------------------------------------------------
    def _step_index(self, now: float) -> float | None:
        """Emit set k if it is ready; returns None after emitting, else seconds to wait."""
        pend = self._pending
        k = self._next_index
        if k is not None:
            for c in range(self.n):
                while pend[c] and pend[c][0].index < k:
                    pend[c].popleft()
                    self.late[c] += 1
        heads = [p[0].index for p in pend if p]
        if not heads:
            return _IDLE_WAIT
        if k is None or all(h != k for h in heads):
            k = min(heads)              # no camera has k any more (or first set): next index present
            self._next_index = k
        have = [c for c in range(self.n) if pend[c] and pend[c][0].index == k]
        # cameras that may still deliver k: not finished, and nothing newer than k queued yet
        awaited = [c for c in range(self.n) if not pend[c] and not self._done(c)
                   and not self.sources[c].finished and not self._no_wait[c]]
        if awaited:
            anchor = min(pend[c][0].t_received for c in have)
            remaining = anchor + self.timeout - now
            if remaining > 0:
                return remaining
            for c in awaited:
                self.timeouts[c] += 1
        frames: list[Frame | None] = [pend[c].popleft() if c in have else None for c in range(self.n)]
        self._emit(k, frames, timed_out=awaited)
        self._next_index = k + 1
        return None

    # timestamp mode ----------------------------------------------------
    def _step_timestamp(self, now: float) -> float | None:
        """Emit the next timestamp-matched set if ready; returns None after emitting, else seconds to wait."""
        pend = self._pending
        heads = [pend[c][0] for c in range(self.n) if pend[c]]
        if not heads:
            return _IDLE_WAIT
        tol = self.tolerance
        # The reference is the camera head time that the most cameras can pair with (ties: the
        # earliest), so one camera out of step is flagged instead of splitting every set in two.
        best = None
        for h in sorted(heads, key=lambda f: f.t_capture):
            n_in = sum(any(abs(f.t_capture - h.t_capture) <= tol for f in p) for p in pend if p)
            if best is None or n_in > best[0]:
                best = (n_in, h)
        ref = best[1]
        t_ref, anchor = ref.t_capture, ref.t_received
        chosen: list[int | None] = [None] * self.n    # position in pend[c]
        waiting: list[int] = []
        rejected: list[int] = []
        for c in range(self.n):
            if not pend[c]:
                if not self._done(c) and not self.sources[c].finished and not self._no_wait[c]:
                    waiting.append(c)
                continue
            d = [abs(f.t_capture - t_ref) for f in pend[c]]
            j = min(range(len(d)), key=d.__getitem__)
            if d[j] <= tol:
                chosen[c] = j
            elif pend[c][-1].t_capture < t_ref - tol and not self.sources[c].finished:
                waiting.append(c)        # only older frames so far: a matching one may still come
            else:
                rejected.append(c)       # it has frames on both sides, none close enough
        timed_out: list[int] = []
        if waiting:
            remaining = anchor + self.timeout - now
            if remaining > 0:
                return remaining
            for c in waiting:
                if pend[c]:
                    rejected.append(c)
                else:
                    timed_out.append(c)
                    self.timeouts[c] += 1
        frames: list[Frame | None] = [None] * self.n
        for c in range(self.n):
            j = chosen[c]
            if j is not None:
                for _ in range(j):
                    pend[c].popleft()
                    self.unpaired[c] += 1
                frames[c] = pend[c].popleft()
            else:
                # frames too old to pair with this or any later reference are useless now
                while pend[c] and pend[c][0].t_capture < t_ref - tol:
                    pend[c].popleft()
                    self.unpaired[c] += 1
        if rejected:
            self.out_of_sync += 1
        self._emit(self.sets, frames, timed_out=timed_out, out_of_sync=rejected)
        return None

    # both --------------------------------------------------------------
    def _emit(self, index: int, frames: list[Frame | None], timed_out=(), out_of_sync=()) -> None:
        now = time.monotonic()
        valid = [f is not None and f.image is not None for f in frames]
        received = [f.t_received for f in frames if f is not None]
        fs = FrameSet(seq=self._seq, index=int(index),
                      images=[f.image if f is not None else None for f in frames],
                      t_capture=[f.t_capture if v else math.nan for f, v in zip(frames, valid)],
                      valid=valid, source=self.source_kind, t_assembled=now)
        fs.timings["acquisition"] = (now - min(received)) * 1000.0 if received else 0.0
        self._seq += 1
        self.sets += 1
        if all(valid):
            self.complete += 1
        else:
            self.incomplete += 1
        skew = fs.skew_ms
        self.skew_ms_last = skew
        self.skew_ms_max = max(self.skew_ms_max, skew)
        self._skew_sum += skew
        for c, v in enumerate(valid):
            if v:
                self.used[c] += 1
                self._lagging[c] = False
            else:
                self.missing[c] += 1
        for c in timed_out:
            self._lagging[c] = True
            self._no_wait[c] = True     # until it delivers again: a stalled camera costs one timeout
        for c in out_of_sync:
            log.debug("set %d: camera %d beyond the %.1f ms tolerance", fs.seq, c, self.tolerance * 1e3)
        for c in range(self.n):
            self._update_state(c, now)
        # lossless ring: block (back-pressure to the sources) until space or stop
        if self.ring.put(fs, stop=self._stop) is None:
            self.ring_rejects += 1
