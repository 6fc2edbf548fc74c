"""Frame sources: one acquisition thread per camera, each producing :class:`~trackerd.records.Frame`\\ s.

* :class:`VideoFileSource` -- a recorded video replayed as if live (``pacing="realtime"``) or as fast
  as it decodes (``"max"``). Frame *i* is released on ``time.monotonic()`` at ``t0 + pts_i / speed``
  (PTS from ``CAP_PROP_POS_MSEC``; ``index / fps`` when the container gives none), and
  ``t_capture = replay_epoch + pts_i / speed`` -- the time it is released, as if captured live then;
  with ``"max"`` pacing it is the wall time it was decoded. Either way capture-to-publish latency
  means the same for a replay as for a live camera. Looping reopens the file (seeking is slow and
  inexact for some codecs); the frame index keeps counting up and the PTS carries on from the end of
  the previous pass.
* :class:`ImageFolderSource` -- numbered images (``cam1/%06d.png`` or a folder), paced the same way.
* :class:`OpenCVCameraSource` -- a V4L2 device (index or ``/dev/videoN``), a stream URL (RTSP/HTTP)
  or anything else ``cv2.VideoCapture`` opens. ``t_capture = time.time()`` just after ``grab()``.
  ``CAP_PROP_BUFFERSIZE = 1`` (V4L2) so the first frame after a stall is fresh; RTSP gets open/read
  timeouts (``CAP_PROP_OPEN_TIMEOUT_MSEC`` / ``CAP_PROP_READ_TIMEOUT_MSEC``) and TCP transport through
  ``OPENCV_FFMPEG_CAPTURE_OPTIONS``. A lost camera is reopened with exponential back-off, capped.
* :class:`SyntheticSource` -- frames from a Python callable (tests, simulations).

Every source owns its ``cv2.VideoCapture``: it is created, used and released by the source's own
thread and never shared. Frames go into the source's bounded :class:`FrameQueue`, from which the
acquisition manager takes them: replay sources block when it is full (nothing lost, the reader waits),
live sources overwrite the oldest queued frame (latest wins; counted as ``queue_drops``).

Stopping: :meth:`FrameSource.stop` sets the stop event and joins the thread for at most ``timeout``
(1 s). All waits are ``stop.wait()`` slices, so a well-behaved thread exits at once; a thread stuck in
a blocking read (a dead RTSP server, a stalled driver) is a daemon thread and is *abandoned*: the source
is marked finished, whatever it produces later is discarded, and shutdown does not wait for it.

End of stream sets :attr:`FrameSource.finished` (and :attr:`eos` once the queue is drained). A file
that cannot be opened, or that decodes fewer frames than its header announces (truncated or corrupt),
ends that camera's stream with ``read_errors`` incremented and ``error`` set and logged -- not a crash,
and the thread ends, so there is no busy loop. ``CAP_PROP_FRAME_COUNT`` is only used for that check.
"""
from __future__ import annotations

import abc
import collections
import glob
import logging
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Literal

import cv2
import numpy as np

from trackerd.errors import ConfigError, RecordingError
from trackerd.records import Frame

__all__ = ["FrameQueue", "FrameSource", "VideoFileSource", "ImageFolderSource", "OpenCVCameraSource",
           "SyntheticSource", "PACINGS"]

log = logging.getLogger(__name__)

PACINGS = ("realtime", "max")
_SLICE = 0.05          # seconds: longest uninterrupted wait of any source thread
_FPS_WINDOW = 30       # frames over which the measured fps is computed


class FrameQueue:
    """Bounded FIFO of frames from one source thread to the acquisition manager.

    ``block=True``: :meth:`put` waits for space (replay). ``block=False``: a full queue drops its
    oldest frame (live; counted in :attr:`overflow`). ``notify`` is called after every put so the
    manager can sleep on one event for all cameras.
    """

    def __init__(self, maxlen: int, block: bool, notify: Callable[[], None] | None = None):
        self.maxlen = max(1, int(maxlen))
        self.block = block
        self.notify = notify
        self.overflow = 0
        self._q: collections.deque[Frame] = collections.deque()
        self._cond = threading.Condition(threading.Lock())

    def __len__(self) -> int:
        with self._cond:
            return len(self._q)

    def put(self, frame: Frame, stop: threading.Event) -> bool:
        with self._cond:
            while self.block and len(self._q) >= self.maxlen:
                if stop.is_set():
                    return False
                self._cond.wait(_SLICE)
            if len(self._q) >= self.maxlen:
                self._q.popleft()
                self.overflow += 1
            self._q.append(frame)
        if self.notify is not None:
            self.notify()
        return True

    def peek(self) -> Frame | None:
        with self._cond:
            return self._q[0] if self._q else None

    def get_nowait(self) -> Frame | None:
        with self._cond:
            if not self._q:
                return None
            f = self._q.popleft()
            self._cond.notify_all()
            return f

    def get(self, timeout: float | None = None) -> Frame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._q:
                remaining = _SLICE if deadline is None else min(_SLICE, deadline - time.monotonic())
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            f = self._q.popleft()
            self._cond.notify_all()
            return f

    def clear(self) -> int:
        with self._cond:
            n = len(self._q)
            self._q.clear()
            self._cond.notify_all()
            return n


class FrameSource(abc.ABC):
    """Base class: the thread, the queue, the counters and the stop logic shared by every source.

    Subclasses implement :meth:`_loop` (runs on the source thread; returns at end of stream) and call
    :meth:`_emit` per frame and :meth:`_pace` to wait for a release time.
    """

    kind: str = "live"          # "live" or "replay" (FrameSet.source)

    def __init__(self, camera_index: int, *, name: str | None = None, queue_size: int = 8,
                 drop_duplicates: bool = True):
        if not isinstance(camera_index, (int, np.integer)) or camera_index < 0:
            raise ConfigError(None, "camera_index", "an integer >= 0", camera_index)
        self.camera_index = int(camera_index)
        self.name = name or f"cam-{self.camera_index}"
        self.queue_size = int(queue_size)
        self.drop_duplicates = drop_duplicates
        self.queue = FrameQueue(self.queue_size, block=(self.kind == "replay"))
        self._stop = threading.Event()
        self._finished = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.t0 = 0.0               # monotonic time of pts 0 (replay pacing)
        self.epoch = 0.0            # wall time of pts 0 (replay t_capture)
        # counters (written by the source thread only; read under no lock: ints are atomic enough)
        self.frames = 0
        self.duplicates = 0
        self.read_errors = 0
        self.reconnects = 0
        self.late = 0               # replay frames released after their due time (> 1 frame late)
        self.error: str | None = None
        # on-demand reading (max-speed lossless replay, set by the pipeline before start): a replay
        # source with pacing "max" reads its next frame only after taking a credit here, so frames
        # are read when the pipeline can take them instead of queueing up behind its slowest stage
        self.gate: threading.Semaphore | None = None
        self.held = False           # waiting for a credit: the pipeline is busy, the camera is not silent
        self.abandoned = False
        self.last_received: float | None = None
        self._last_stamp: Any = None
        self._recv_times: collections.deque[float] = collections.deque(maxlen=_FPS_WINDOW)

    # ------------------------------------------------------------------ control
    def start(self, t0: float | None = None, epoch: float | None = None,
              notify: Callable[[], None] | None = None) -> None:
        """Start the thread. ``t0`` (monotonic) / ``epoch`` (wall) let a manager share one replay clock."""
        if self._thread is not None:
            raise RuntimeError(f"{self.name}: already started")
        now_m, now_w = time.monotonic(), time.time()
        self.t0 = now_m if t0 is None else t0
        self.epoch = (now_w + (self.t0 - now_m)) if epoch is None else epoch
        self.queue.notify = notify
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 1.0) -> bool:
        """Ask the thread to stop and wait at most ``timeout`` s; True if it ended (else abandoned)."""
        self._stop.set()
        th = self._thread
        if th is None:
            self._finished.set()
            return True
        th.join(timeout)
        if th.is_alive():
            self.abandoned = True
            log.warning("%s: thread still blocked %.1f s after stop; abandoned", self.name, timeout)
            self._finished.set()
            self._notify()
            return False
        return True

    def request_stop(self) -> None:
        """Set the stop event without waiting (a manager stops all cameras first, then joins)."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def finished(self) -> bool:
        """The stream has ended (EOS, fatal error, stopped or abandoned); the queue may still hold frames."""
        return self._finished.is_set()

    @property
    def eos(self) -> bool:
        """Finished and nothing left to take."""
        return self._finished.is_set() and len(self.queue) == 0

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and not self.abandoned

    def get(self, timeout: float | None = 0.0) -> Frame | None:
        """Next frame of this camera (FIFO), or None."""
        if timeout == 0.0:
            return self.queue.get_nowait()
        return self.queue.get(timeout)

    @property
    def fps(self) -> float:
        """Frame rate measured over the last frames received (0 before two frames)."""
        ts = list(self._recv_times)
        if len(ts) < 2 or ts[-1] <= ts[0]:
            return 0.0
        return (len(ts) - 1) / (ts[-1] - ts[0])

    def stats(self) -> dict:
        return {
            "name": self.name, "kind": self.kind, "frames": self.frames, "duplicates": self.duplicates,
            "read_errors": self.read_errors, "reconnects": self.reconnects, "late": self.late,
            "queue_drops": self.queue.overflow, "queued": len(self.queue), "fps": round(self.fps, 3),
            "finished": self.finished, "eos": self.eos, "error": self.error,
            "abandoned": self.abandoned, "alive": self.alive,
        }

    # ------------------------------------------------------------------ for subclasses
    def _notify(self):
        n = self.queue.notify
        if n is not None:
            n()

    def _run(self):
        try:
            self._loop()
        except Exception as e:        # a bug or an unexpected backend error: end this camera only
            self.read_errors += 1
            self.error = f"{type(e).__name__}: {e}"
            log.error("%s: acquisition thread failed", self.name, exc_info=True)
        finally:
            self._finished.set()
            self._notify()

    @abc.abstractmethod
    def _loop(self):
        """Implemented by each subclass."""

    def _fail(self, message: str):
        """A fatal stream error: count it, log it, and let :meth:`_loop` return."""
        self.read_errors += 1
        self.error = message
        log.error("%s: %s", self.name, message)

    def _replay_time(self, t_rel: float) -> float:
        """Capture time of a replayed frame: when it is released as if live (``epoch + PTS / speed``)
        with realtime pacing, or when it was decoded with ``pacing="max"``; so capture-to-publish
        latency means the same for a replay as for a live camera."""
        if getattr(self, "pacing", "realtime") == "max":
            return time.time()
        return self.epoch + t_rel / getattr(self, "speed", 1.0)

    def _await_credit(self) -> bool:
        """On-demand reading: wait for a credit from :attr:`gate` (if any); False if stopped meanwhile."""
        g = self.gate
        if g is None:
            return True
        if g.acquire(blocking=False):
            return True
        self.held = True
        try:
            while not self._stop.is_set():
                if g.acquire(timeout=0.1):
                    return True
            return False
        finally:
            self.held = False

    def _pace(self, t_rel: float, speed: float, period: float) -> bool:
        """Wait until ``t0 + t_rel / speed``; False if stopped meanwhile."""
        due = self.t0 + t_rel / speed
        delay = due - time.monotonic()
        if delay > 0:
            return not self._stop.wait(delay)
        if -delay > period:
            self.late += 1
        return not self._stop.is_set()

    def _emit(self, index: int, t_capture: float, image: np.ndarray | None, stamp: Any = None) -> bool:
        """Queue one frame; False if it was not queued (duplicate, stopping or abandoned)."""
        if self._stop.is_set() or self.abandoned:
            return False
        if stamp is not None and stamp == self._last_stamp:
            self.duplicates += 1
            if self.drop_duplicates:
                return False
        self._last_stamp = stamp
        now = time.monotonic()
        frame = Frame(camera=self.camera_index, index=int(index), t_capture=float(t_capture),
                      image=image, t_received=now)
        if not self.queue.put(frame, self._stop):
            return False
        self.frames += 1
        self.last_received = now
        self._recv_times.append(now)
        return True


def _check_pacing(pacing, speed, fps, source):
    if pacing not in PACINGS:
        raise ConfigError(source, "pacing", "one of " + ", ".join(PACINGS), pacing)
    if not (isinstance(speed, (int, float)) and speed > 0 and math.isfinite(speed)):
        raise ConfigError(source, "speed", "a number > 0", speed)
    if fps is not None and not (isinstance(fps, (int, float)) and fps > 0 and math.isfinite(fps)):
        raise ConfigError(source, "fps", "a number > 0 (or null: from the file)", fps)


class VideoFileSource(FrameSource):
    """A video file replayed as a camera. See the module docstring for timing and errors."""

    kind = "replay"

    def __init__(self, path, camera_index: int, fps: float | None = None,
                 pacing: Literal["realtime", "max"] = "realtime", speed: float = 1.0,
                 loop: bool = False, *, name: str | None = None, queue_size: int = 8,
                 decode_threads: int = 1):
        self.path = Path(path)
        _check_pacing(pacing, speed, fps, self.path)
        if not self.path.is_file():
            raise RecordingError(self.path, "video file", "an existing video file", "missing")
        super().__init__(camera_index, name=name, queue_size=queue_size, drop_duplicates=False)
        self.fps_nominal = fps
        self.pacing = pacing
        self.speed = float(speed)
        self.loop = loop
        self.decode_threads = int(decode_threads)
        self.passes = 0

    def _loop(self):
        index = 0
        offset = 0.0             # PTS of the start of this pass (loop)
        while not self._stop.is_set():
            cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG,
                                   [cv2.CAP_PROP_N_THREADS, self.decode_threads])
            try:
                if not cap.isOpened():
                    self._fail(f"{self.path}: cannot open (missing codec, not a video, or truncated)")
                    return
                fps = self.fps_nominal or cap.get(cv2.CAP_PROP_FPS)
                if not fps or not math.isfinite(fps) or fps <= 0 or fps > 1000:
                    log.warning("%s: %s gives no frame rate; assuming 30 fps", self.name, self.path)
                    fps = 30.0
                period = 1.0 / fps
                announced = cap.get(cv2.CAP_PROP_FRAME_COUNT)
                local, last_pts = 0, None
                while not self._stop.is_set():
                    if not self._await_credit():
                        return
                    if not cap.grab():
                        if self.gate is not None:
                            self.gate.release()       # the credit was not used: the next pass may
                        break
                    pts = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                    ok, img = cap.retrieve()
                    if not ok or img is None:
                        break
                    if not math.isfinite(pts) or pts < 0 or (local > 0 and pts == 0.0):
                        pts = local * period          # no usable PTS from the container
                    if last_pts is not None and pts <= last_pts:
                        self.duplicates += 1          # repeated/non-increasing PTS: keep the frame,
                        pts = last_pts + period       # give it the nominal next time
                    last_pts = pts
                    t_rel = offset + pts
                    if self.pacing == "realtime" and not self._pace(t_rel, self.speed, period):
                        return
                    self._emit(index, self._replay_time(t_rel), img, stamp=None)
                    index += 1
                    local += 1
            finally:
                cap.release()
            if self._stop.is_set():
                return
            if local == 0:
                self._fail(f"{self.path}: no decodable frame")
                return
            if announced and announced > 0 and local < announced - 1:
                self._fail(f"{self.path}: truncated or corrupt: decoded {local} of "
                           f"{int(announced)} frames announced by its header")
                return
            self.passes += 1
            if not self.loop:
                return
            offset += last_pts + period


class ImageFolderSource(FrameSource):
    """Numbered images replayed as a camera: ``pattern`` like ``cam1/%06d.png`` or a folder of images.

    Images are read with ``cv2.imread`` on the source thread. A missing number ends the stream; an
    unreadable image is counted in ``read_errors`` and delivered as ``Frame(image=None)`` (the camera
    has nothing for that index), and the stream goes on.
    """

    kind = "replay"
    EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")

    def __init__(self, pattern, camera_index: int, fps: float = 30.0,
                 pacing: Literal["realtime", "max"] = "realtime", speed: float = 1.0,
                 loop: bool = False, start: int | None = None, *, name: str | None = None,
                 queue_size: int = 8):
        self.pattern = str(pattern)
        _check_pacing(pacing, speed, fps, self.pattern)
        if fps is None:
            raise ConfigError(self.pattern, "fps", "a number > 0 for an image sequence", fps)
        super().__init__(camera_index, name=name, queue_size=queue_size, drop_duplicates=False)
        if "%" in self.pattern:
            if start is None:
                start = next((i for i in (0, 1) if os.path.isfile(self._path_of(i))), 0)
            self.paths = None
            self.start_number = int(start)
            if not os.path.isfile(self._path_of(self.start_number)):
                raise RecordingError(self.pattern, "image pattern",
                                     f"an image {self._path_of(self.start_number)}", "missing")
        else:
            if not os.path.isdir(self.pattern):
                raise RecordingError(self.pattern, "image folder",
                                     "a folder of images or a pattern like cam1/%06d.png", "missing")
            self.paths = sorted(p for p in glob.glob(os.path.join(self.pattern, "*"))
                                if p.lower().endswith(self.EXTENSIONS))
            if not self.paths:
                raise RecordingError(self.pattern, "image folder",
                                     "at least one image (" + ", ".join(self.EXTENSIONS) + ")", "none")
            self.start_number = 0
        self.fps_nominal = float(fps)
        self.pacing = pacing
        self.speed = float(speed)
        self.loop = loop

    def _path_of(self, i: int) -> str:
        try:
            return self.pattern % i
        except (TypeError, ValueError):
            raise RecordingError(self.pattern, "image pattern", "one integer field such as %06d",
                                 self.pattern) from None

    def _loop(self):
        period = 1.0 / self.fps_nominal
        index = 0
        while not self._stop.is_set():
            k = 0
            while not self._stop.is_set():
                if self.paths is not None:
                    if k >= len(self.paths):
                        break
                    p = self.paths[k]
                else:
                    p = self._path_of(self.start_number + k)
                    if not os.path.isfile(p):
                        break
                if not self._await_credit():
                    return
                img = cv2.imread(p, cv2.IMREAD_COLOR)
                if img is None:
                    self.read_errors += 1
                    log.error("%s: %s: unreadable image; camera has no frame %d", self.name, p, index)
                t_rel = index * period
                if self.pacing == "realtime" and not self._pace(t_rel, self.speed, period):
                    return
                self._emit(index, self._replay_time(t_rel), img)
                index += 1
                k += 1
            if k == 0:
                self._fail(f"{self.pattern}: no images")
                return
            if not self.loop:
                return


class OpenCVCameraSource(FrameSource):
    """A live camera through ``cv2.VideoCapture``, reopened with capped exponential back-off.

    Args:
        device: V4L2 index (int or "0"), a device path ("/dev/video0"), a URL ("rtsp://...") or a path
            FFmpeg can open.
        width, height, fps, fourcc: requested capture mode (V4L2), None to keep the driver's.
        open_timeout_ms, read_timeout_ms: FFmpeg (RTSP/HTTP/file) open and read timeouts.
        backoff_s: (first, max) seconds between reconnection attempts; doubles after each failure.
        max_consecutive_errors: failed reads in a row after which the capture is reopened.
        max_reconnects: give up (error, end of stream) after this many; None retries forever.
        ffmpeg_options: value for ``OPENCV_FFMPEG_CAPTURE_OPTIONS`` when unset (process-wide).
    """

    kind = "live"

    def __init__(self, device, camera_index: int, *, width: int | None = None,
                 height: int | None = None, fps: float | None = None, fourcc: str | None = "MJPG",
                 open_timeout_ms: int = 5000, read_timeout_ms: int = 5000,
                 backoff_s: tuple[float, float] = (0.25, 5.0), max_consecutive_errors: int = 3,
                 max_reconnects: int | None = None, ffmpeg_options: str | None = "rtsp_transport;tcp",
                 name: str | None = None, queue_size: int = 4):
        super().__init__(camera_index, name=name, queue_size=queue_size, drop_duplicates=True)
        if isinstance(device, str) and device.strip().isdigit():
            device = int(device)
        if not isinstance(device, (int, str, os.PathLike)):
            raise ConfigError(None, f"cameras[{camera_index}].device",
                              "a device index, /dev/videoN path or stream URL", device)
        self.device = device if isinstance(device, int) else str(device)
        if fourcc is not None and len(fourcc) != 4:
            raise ConfigError(None, f"cameras[{camera_index}].fourcc", "four characters such as MJPG",
                              fourcc)
        lo, hi = backoff_s
        if not 0 < lo <= hi:
            raise ConfigError(None, f"cameras[{camera_index}].backoff_s", "0 < first <= max", backoff_s)
        self.width, self.height, self.fps_requested, self.fourcc = width, height, fps, fourcc
        self.open_timeout_ms = int(open_timeout_ms)
        self.read_timeout_ms = int(read_timeout_ms)
        self.backoff_s = (float(lo), float(hi))
        self.max_consecutive_errors = max(1, int(max_consecutive_errors))
        self.max_reconnects = max_reconnects
        self.ffmpeg_options = ffmpeg_options
        self.connected = False
        self.open_failures = 0

    def _is_v4l2(self) -> bool:
        return sys.platform.startswith("linux") and (
            isinstance(self.device, int) or str(self.device).startswith("/dev/video"))

    def _open(self) -> cv2.VideoCapture:
        if self._is_v4l2():
            cap = cv2.VideoCapture(self.device, cv2.CAP_V4L2)
            if cap.isOpened():
                if self.fourcc:
                    cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
                if self.width:
                    cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
                if self.height:
                    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
                if self.fps_requested:
                    cap.set(cv2.CAP_PROP_FPS, self.fps_requested)
        else:
            if self.ffmpeg_options and "://" in str(self.device):
                # Read by FFmpeg at open time; process-wide, so only set when nobody else did.
                os.environ.setdefault("OPENCV_FFMPEG_CAPTURE_OPTIONS", self.ffmpeg_options)
            cap = cv2.VideoCapture(self.device, cv2.CAP_FFMPEG,
                                   [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, self.open_timeout_ms,
                                    cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.read_timeout_ms])
        if cap.isOpened():
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)   # V4L2 honours it: no stale frames after a stall
        return cap

    def _loop(self):
        delay = self.backoff_s[0]
        index = 0
        first = True
        while not self._stop.is_set():
            if not first:
                if self.max_reconnects is not None and self.reconnects >= self.max_reconnects:
                    self._fail(f"{self.device}: gave up after {self.reconnects} reconnection attempts")
                    return
                if self._stop.wait(delay):
                    return
                delay = min(2.0 * delay, self.backoff_s[1])
                self.reconnects += 1
            first = False
            cap = self._open()
            try:
                if not cap.isOpened():
                    self.open_failures += 1
                    log.warning("%s: cannot open %s (attempt %d); retrying in %.2f s", self.name,
                                self.device, self.open_failures, delay)
                    continue
                self.connected = True
                errors_in_row = 0
                while not self._stop.is_set():
                    ok = cap.grab()
                    t_capture = time.time()
                    img = None
                    if ok:
                        ok, img = cap.retrieve()
                    if not ok or img is None:
                        self.read_errors += 1
                        errors_in_row += 1
                        if errors_in_row >= self.max_consecutive_errors:
                            log.warning("%s: %d failed reads from %s; reconnecting", self.name,
                                        errors_in_row, self.device)
                            break
                        continue
                    errors_in_row = 0
                    delay = self.backoff_s[0]
                    # the backend's own frame timestamp (V4L2 buffer time, stream PTS) detects
                    # a frame delivered twice; 0 means the backend has none
                    stamp = cap.get(cv2.CAP_PROP_POS_MSEC)
                    if self._emit(index, t_capture, img, stamp=stamp if stamp > 0 else None):
                        index += 1
            finally:
                cap.release()
                self.connected = False


class SyntheticSource(FrameSource):
    """Frames from ``generator(index)``, for tests and simulation.

    The generator returns an image, ``(image, t_capture)``, or None for end of stream; an exception ends
    the stream with an error. Without an explicit time, ``t_capture`` is ``time.time()`` (``live=True``)
    or ``epoch + index / fps`` (``live=False``). ``fps`` with ``pacing="realtime"`` releases frame i at
    ``t0 + i / fps / speed``. An explicit ``t_capture`` equal to the previous one is a duplicate
    (counted, dropped when ``drop_duplicates``).
    """

    def __init__(self, generator: Callable[[int], Any], camera_index: int, fps: float | None = None,
                 pacing: Literal["realtime", "max"] = "realtime", speed: float = 1.0,
                 live: bool = True, *, name: str | None = None, queue_size: int = 8,
                 drop_duplicates: bool = True):
        _check_pacing(pacing, speed, fps, "synthetic source")
        self.kind = "live" if live else "replay"
        super().__init__(camera_index, name=name, queue_size=queue_size, drop_duplicates=drop_duplicates)
        if not callable(generator):
            raise ConfigError(None, "generator", "a callable index -> image", type(generator).__name__)
        self.generator = generator
        self.fps_nominal = fps
        self.pacing = pacing
        self.speed = float(speed)
        self.live = live

    def _loop(self):
        period = 1.0 / self.fps_nominal if self.fps_nominal else 0.0
        i = 0
        while not self._stop.is_set():
            if self.pacing == "realtime" and period and not self._pace(i * period, self.speed, period):
                return
            try:
                out = self.generator(i)
            except Exception as e:
                self._fail(f"generator raised {type(e).__name__}: {e}")
                return
            if out is None:
                return
            stamp = None
            if isinstance(out, tuple):
                img, t_capture = out
                stamp = t_capture
            else:
                img = out
                t_capture = time.time() if self.live else self.epoch + i * (period or 1 / 30)
            self._emit(i, t_capture, img, stamp=stamp)
            i += 1
