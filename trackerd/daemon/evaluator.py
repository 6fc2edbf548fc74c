"""The evaluation stage: one tracker per device; with several devices one worker thread each, in lock
step, the best fitness wins and every tracker goes on from it."""
from __future__ import annotations


import logging
import math
import queue
import threading
import time

import numpy as np

from trackerd.records import ObservationSet, PoseEstimate
from trackerd.daemon.handover import SLICE_S

log = logging.getLogger(__name__)


# ================================================================================ evaluation
def adopt_state(tracker, state: np.ndarray, previous: np.ndarray | None) -> None:
    """Re-centre a device's swarm on the consensus pose (multi-device lock step)."""
    engine = getattr(tracker, "engine", None)
    if engine is None or not getattr(tracker, "initialized", False):
        return
    engine.set_center(state, previous)
    tracker.last_state = np.asarray(state, dtype=np.float64).copy()


def preallocate(tracker) -> None:
    """Build the tracker's lazily created initialisation swarm now, in the main thread: Warp objects
    must not be allocated (or graphs captured) concurrently from several threads (NVIDIA/warp#1491;
    seen here as a segfault with two CPU trackers initialising at once)."""
    make = getattr(tracker, "_get_init_engine", None)
    if callable(make):
        make()


class _DeviceWorker:
    """One evaluation thread per device (multi-device runs): owns its Tracker and Warp stream."""

    def __init__(self, tracker, device: str, index: int, lock: threading.Lock):
        self.tracker = tracker
        self.device = device
        self.lock = lock            # shared by the workers of one device (see Evaluator)
        self.inbox: queue.Queue = queue.Queue(maxsize=1)
        self.outbox: queue.Queue = queue.Queue(maxsize=1)
        self.thread = threading.Thread(target=self._run, name=f"eval-{device}", daemon=True)

    def _run(self) -> None:
        while True:
            job = self.inbox.get()
            if job is None:
                return
            obs, adopt = job
            try:
                with self.lock:
                    if adopt is not None:
                        adopt_state(self.tracker, *adopt)
                    res = self.tracker.step(obs.observations, frame=obs.index, maps=obs.maps)
            except Exception as e:  # noqa: BLE001 - reported by the coordinator
                log.error("estimation on %s failed for frame %d", self.device, obs.index, exc_info=True)
                res = e
            self.outbox.put(res)


class Evaluator:
    """Runs the tracker(s) for one ObservationSet. One device: in the calling (evaluation) thread.
    Several: lock step over the device workers -- every device searches with its own swarm (seed+i),
    the best fitness is the frame's estimate, and every swarm is re-centred on it before the next frame
    (independent sub-swarms with a CPU-side gbest merge: no cross-GPU traffic inside an iteration)."""

    def __init__(self, trackers: list, devices: list[str]):
        self.trackers = trackers
        self.devices = devices
        # Trackers on the same device take turns: Warp's CPU tile kernels (and CPU graph replays)
        # crash when two threads launch them at once; different GPUs run concurrently. The CPU lock is
        # the process's (trackerd.track.engine.device_lock): a CPU DeviceProcessor takes it too.
        from trackerd.track.engine import device_lock

        locks = {d: device_lock(d) if d == "cpu" else threading.Lock() for d in devices}
        self._lock = locks[devices[0]] if devices and devices[0] == "cpu" else None
        self.workers = [_DeviceWorker(t, d, i, locks[d]) for i, (t, d) in enumerate(zip(trackers, devices))] \
            if len(trackers) > 1 else []
        self._consensus: tuple[np.ndarray, np.ndarray | None] | None = None
        self.wins = [0] * len(trackers)
        self.last = 0               # the tracker whose estimate step() returned last

    def start(self) -> None:
        for w in self.workers:
            w.thread.start()

    def step(self, obs: ObservationSet, stop: threading.Event) -> PoseEstimate:
        if not self.workers:
            self.last = 0
            if self._lock is None:
                return self.trackers[0].step(obs.observations, frame=obs.index, maps=obs.maps)
            with self._lock:
                return self.trackers[0].step(obs.observations, frame=obs.index, maps=obs.maps)
        adopt = self._consensus
        for w in self.workers:
            w.inbox.put((obs, adopt))
        results = []
        for w in self.workers:
            while True:
                try:
                    results.append(w.outbox.get(timeout=SLICE_S))
                    break
                except queue.Empty:
                    if stop.is_set() and not w.thread.is_alive():
                        raise RuntimeError(f"evaluation worker {w.device} died")
        good = [(i, r) for i, r in enumerate(results) if isinstance(r, PoseEstimate)]
        if not good:
            raise RuntimeError(f"estimation failed on every device: {results[0]!r}")
        i, best = min(good, key=lambda ir: ir[1].fitness if math.isfinite(ir[1].fitness) else math.inf)
        self.wins[i] += 1
        self.last = i
        if best.tracking_state == "tracking":
            prev = self._consensus[0] if self._consensus is not None else None
            self._consensus = (best.state.copy(), prev)
        else:
            self._consensus = None
        best.timings["device_index"] = float(i)
        return best

    def swarm_sample(self, limit: int = 32) -> np.ndarray | None:
        """Particle states of the swarm that gave the last estimate (Tracker.swarm_sample); call between steps."""
        return self.trackers[self.last].swarm_sample(limit)

    def close(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        for w in self.workers:
            try:
                w.inbox.put_nowait(None)
            except queue.Full:
                pass
        for w in self.workers:
            w.thread.join(max(0.0, deadline - time.monotonic()))
