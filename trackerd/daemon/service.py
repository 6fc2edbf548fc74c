"""The daemon's pipeline: the paper's soft real-time thread layout, its hand-overs and its shutdown.

Data flows one way through bounded hand-overs (docs/architecture.md has the diagram)::

    cam-0 .. cam-N   one acquisition thread per camera (trackerd.capture.sources), each owning its VideoCapture
        |  FrameQueue per camera (replay: blocks the reader; live: oldest frame dropped)
    acquisition      AcquisitionManager: frames -> synchronised FrameSets (by index or timestamp)
        |  RingBuffer (live: latest frame set wins, overwritten sets counted; lossless: producer waits)
        |  (tee -> recorder thread, when record_input is configured)
    processing       ProcessingPool: FrameSet -> ObservationSet (silhouettes, edges, distance maps)
        |  _Mailbox (live: 1 slot, newest wins; lossless: 2 slots, producer waits)
    evaluation       the Tracker (PSO in Warp kernels) on its device; with several devices one
        |            worker thread per device, in lock step, best fitness wins (see _Evaluator)
        |  Publisher queue (never blocks the tracker)            RerunViewer queue (drops when full)
    zmq-pub          ZeroMQ PUB socket + poses.jsonl + the timing log      rerun-viewer thread

Each frame set carries its stage spans (``time.monotonic()`` start/end of acquisition, ring wait,
processing, hand-over wait, estimation); the publisher thread adds its queue wait and send time and
writes the line of the timing log, with the end-to-end latency from the oldest capture timestamp to
the end of publishing (trackerd.outputs.timing).

:class:`Pipeline` is driven from the main thread: :meth:`Pipeline.start` opens everything (cameras,
calibration, devices -- kernels are compiled here, before READY=1), :meth:`Pipeline.run_until` is the
supervisor loop (sd_notify STATUS every second, WATCHDOG=1 only while frame sets complete, thread
health, end of stream), and :meth:`Pipeline.stop` shuts down in a fixed order within a time budget
(default 2 s): sources -> ring buffer -> processing -> evaluation -> publisher flush -> timing log ->
viewer -> input recorder. :func:`run_pipeline` wraps the three with signal handling, for the commands.
"""
from __future__ import annotations

import collections
import dataclasses
import gc
import json
import logging
import math
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from trackerd.model.body import BodyDims, get_body
from trackerd.model.camera import Camera
from trackerd.config import Config, build_processing_config, build_tracker_config
from trackerd.errors import ConfigError, DeviceError
from trackerd.capture.ringbuffer import RingBuffer
from trackerd.records import FrameSet, ObservationSet, PoseEstimate

__all__ = ["Rig", "build_rig", "sync_mode", "resolve_devices", "resolve_body", "Pipeline", "PipelineStats",
           "InputRecorder", "run_pipeline", "install_signal_handlers", "STOP_BUDGET_S"]

log = logging.getLogger("trackerd.service")

STOP_BUDGET_S = 2.0
ON_DEMAND_CREDITS = 2      # frame sets between reading and estimation in max-speed lossless replay
# Shares of the stop budget per stage (sources, processing, evaluation, publisher, viewer+recorder).
_STOP_SHARES = {"acquisition": 0.25, "processing": 0.15, "evaluation": 0.25, "publisher": 0.2, "rest": 0.15}
_SLICE = 0.05                 # longest uninterrupted wait of any pipeline thread
_MAX_CONSECUTIVE_ERRORS = 25  # estimation failures in a row after which the pipeline is "failed"


def _freeze_heap() -> None:
    """Collect once, then move every object alive after start-up (the imported modules, the kernels'
    host state, the buffers) into the garbage collector's permanent generation. A full collection
    must otherwise walk all of them while it holds the GIL, which stops every pipeline thread (14.9 ms
    in a 60-frame CPU replay on the 2-core machine; docs/benchmarks.md). Objects made while tracking
    are still collected as usual."""
    gc.collect()
    gc.freeze()


# ================================================================================ the rig
@dataclass
class Rig:
    """What the configuration resolves to before anything runs: cameras, their sources and plates."""

    cameras: list[Camera]                  # calibrated, at the cameras' own resolution, source order
    names: list[str]
    sources: list[Any]                     # trackerd.capture.sources.FrameSource, one per camera (not started)
    plates: list[np.ndarray | None]
    fps: float | None                      # nominal frame rate (None: unknown, live cameras)
    kind: str                              # "live" | "replay"
    recording: Any = None                  # trackerd.formats.recording.Recording when replaying one
    calibration_path: Path | None = None


def _camera_from_calibration(cfg: Config, calib: dict[str, Camera], name: str, key: str) -> Camera:
    if name not in calib:
        raise ConfigError(cfg.source, key, f"a camera of the calibration {cfg.calibration.path} "
                          f"({', '.join(sorted(calib))})", name)
    return calib[name]


def _synthetic_generator(opts: dict, camera: int, cfg: Config, key: str, size: tuple[int, int]):
    """A moving disc over a fixed gradient background (a test source with a matching 'plate')."""
    allowed = {"frames", "radius", "speed", "seed"}
    for k in opts:
        if k not in allowed:
            raise ConfigError(cfg.source, f"{key}.synthetic.{k}", f"one of {', '.join(sorted(allowed))}", k)
    frames = opts.get("frames")
    if frames is not None and (isinstance(frames, bool) or not isinstance(frames, int) or frames < 1):
        raise ConfigError(cfg.source, f"{key}.synthetic.frames", "an integer >= 1 (or absent: endless)", frames)
    w, h = size
    radius = float(opts.get("radius", max(3.0, h / 8)))
    speed = float(opts.get("speed", 2.0))
    rng = np.random.default_rng(int(opts.get("seed", camera)))
    gx = np.linspace(40, 200, w, dtype=np.float32)[None, :]
    gy = np.linspace(30, 90, h, dtype=np.float32)[:, None]
    bg = np.stack([gx + 0 * gy, gy + 0 * gx, np.full((h, w), 120, np.float32)], -1).astype(np.uint8)
    phase = rng.uniform(0, 2 * np.pi)

    def gen(i: int):
        if frames is not None and i >= frames:
            return None
        img = bg.copy()
        cx = int(w / 2 + (w / 3) * math.sin(phase + speed * i / 25.0))
        cv2.circle(img, (cx, h // 2), int(radius), (240, 240, 240), -1)
        return img

    return gen, bg


def _probe_fps(path: Path) -> float | None:
    """The frame rate a video file's container announces (None if it does not open or says nothing)."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
    finally:
        cap.release()
    return float(fps) if fps and math.isfinite(fps) and 0 < fps <= 1000 else None


def _replay_queue_size(pacing: str) -> int:
    """Frames a file source may decode ahead. Paced replay keeps 8 to absorb decoding jitter; as fast
    as possible (``max``), back-pressure stops the reader anyway, and every frame decoded ahead only
    waits in the queue, adding one frame time of capture-to-publish latency: keep 2 (decoding of the
    next frame still overlaps the hand-over of this one)."""
    return 2 if pacing == "max" else 8


def build_rig(cfg: Config) -> Rig:
    """Resolve the configuration's cameras: calibration, one (unstarted) source each, background plates.

    Raises ConfigError / CalibrationError / RecordingError naming the file and the key.
    """
    from trackerd.capture.sources import ImageFolderSource, OpenCVCameraSource, SyntheticSource, VideoFileSource

    s = cfg.sources
    sources: list = []
    plates: list = []
    if cfg.recording is not None:
        from trackerd.formats.recording import Recording

        rec = Recording.open(cfg.recording)
        fps = float(s.fps or rec.fps)
        for c, e in enumerate(rec.entries):
            if e.video is not None:
                src = VideoFileSource(e.video, c, fps=fps, pacing=s.pacing, speed=s.speed, loop=s.loop, name=e.name,
                                      queue_size=_replay_queue_size(s.pacing))
            else:
                src = ImageFolderSource(e.images, c, fps=fps, pacing=s.pacing, speed=s.speed, loop=s.loop,
                                        start=e.start_number, name=e.name, queue_size=_replay_queue_size(s.pacing))
            sources.append(src)
        cameras = rec.cameras
        names = rec.camera_names
        plates = rec.backgrounds()
        rig = Rig(cameras, names, sources, plates, fps, "replay", rec, rec.calibration_path)
    else:
        from trackerd.formats.calibration import load_calibration

        calib = {c.name: c for c in load_calibration(cfg.calibration.path)}
        cameras, names = [], []
        fps_seen: list[float] = []
        kinds = set()
        for c, cc in enumerate(s.cameras):
            key = f"sources.cameras[{c}]"
            cam = _camera_from_calibration(cfg, calib, cc.name, f"{key}.name")
            fps = cc.fps or s.fps
            if cc.kind == "video":
                fps = fps or _probe_fps(cc.video)
                src = VideoFileSource(cc.video, c, fps=fps, pacing=s.pacing, speed=s.speed, loop=s.loop,
                                      name=cc.name, queue_size=_replay_queue_size(s.pacing))
            elif cc.kind == "images":
                pattern = cc.images
                src = ImageFolderSource(pattern, c, fps=fps or 30.0, pacing=s.pacing, speed=s.speed,
                                        loop=s.loop, name=cc.name, queue_size=_replay_queue_size(s.pacing))
                fps = fps or 30.0
            elif cc.kind in ("device", "url"):
                dev = cc.device if cc.kind == "device" else cc.url
                src = OpenCVCameraSource(dev, c, width=cc.width, height=cc.height, fps=cc.fps,
                                         fourcc=cc.fourcc if cc.kind == "device" else None, name=cc.name)
            else:
                gen, _bg = _synthetic_generator(cc.synthetic or {}, c, cfg, key, (cam.width, cam.height))
                fps = fps or 25.0
                src = SyntheticSource(gen, c, fps=fps, pacing=s.pacing, speed=s.speed, live=True, name=cc.name)
            kinds.add(src.kind)
            if fps:
                fps_seen.append(float(fps))
            sources.append(src)
            cameras.append(cam)
            names.append(cc.name)
        plates = [None] * len(cameras)
        for c, cc in enumerate(s.cameras):
            if cc.kind == "synthetic":
                plates[c] = _synthetic_generator(cc.synthetic or {}, c, cfg, f"sources.cameras[{c}]",
                                                 (cameras[c].width, cameras[c].height))[1]
        rig = Rig(cameras, names, sources, plates, min(fps_seen) if fps_seen else None,
                  "replay" if kinds == {"replay"} else "live", None, cfg.calibration.path)
    _check_file_names(cfg, rig)
    if cfg.processing.plates is not None:
        folder = cfg.processing.plates
        if not folder.is_dir():       # not made yet (trackerd plate writes it): plates stay unknown
            log.warning("processing.plates: %s does not exist (make it with trackerd plate)", folder)
        for c, name in enumerate(rig.names if folder.is_dir() else []):
            p = folder / f"{name}.png"
            if p.is_file():
                img = cv2.imread(str(p), cv2.IMREAD_COLOR)
                if img is None:
                    raise ConfigError(p, "(file)", "a readable PNG background plate", "unreadable")
                rig.plates[c] = img
    return rig


def _check_file_names(cfg: Config, rig: Rig) -> None:
    """Camera names become file names (plates, input recordings: ``<folder>/<name>.png``): a name
    with a path separator, NUL or '.'/'..' would read or write outside that folder. Refused, naming
    the file the name came from (manifest or calibration)."""
    for c, name in enumerate(rig.names):
        if "/" in name or "\\" in name or "\0" in name or name.strip() in ("", ".", ".."):
            src = rig.recording.manifest_path if rig.recording is not None else cfg.source
            key = f"cameras[{c}].name" if rig.recording is not None else f"sources.cameras[{c}].name"
            raise ConfigError(src, key, "a camera name usable as a file name (no '/', '\\', NUL, '.' or '..')",
                              name)


def sync_mode(cfg: Config, rig: Rig) -> str:
    """``sources.mode``, defaulting to "index" for recordings and files, "timestamp" for live cameras."""
    return cfg.sources.mode or ("index" if rig.kind == "replay" else "timestamp")


def resolve_body(cfg: Config, recording=None) -> tuple[str | BodyDims, BodyDims]:
    """(what Tracker gets, the BodyDims for the viewer). ``height: auto`` hands the preset name to the
    tracker, which then picks the body and scale at initialisation; otherwise the body is fixed."""
    b = cfg.body
    try:
        if b.preset == "recording":
            dims = recording.body() if recording is not None else None
            if dims is None:
                raise ConfigError(cfg.source, "body.preset", "a recording whose manifest has a body "
                                  "(synthetic recordings) for preset: recording", None)
            return dims, dims
        if b.preset == "auto":              # the automatic start picks the preset and its scale
            return "auto", get_body("medium")
        if b.height == "auto":
            dims = get_body(b.preset)
            return b.preset, dims
        dims = get_body(b.preset, height=b.height)
        return dims, dims
    except ConfigError as e:
        if e.source == cfg.source:
            raise
        raise ConfigError(cfg.source, "body.preset", e.expected, b.preset) from None


def processing_workers(n_cameras: int) -> int:
    """``processing.workers: auto``: one thread per camera (a frame set's cameras are processed in
    parallel), at most as many as the process may run on."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, min(int(n_cameras), cpus))


def resolve_devices(cfg: Config) -> list[str]:
    """The devices the evaluation threads will use. A configured CUDA device that is not there is
    replaced by the CPU when ``devices.fallback_to_cpu`` (said loudly), else DeviceError with the reason."""
    from trackerd.track.engine import resolve_device

    out: list[str] = []
    for name in cfg.devices.use:
        if name == "cpu":
            if "cpu" not in out:
                out.append("cpu")
            continue
        try:
            resolve_device(name)
            out.append(name)
        except DeviceError as e:
            if not cfg.devices.fallback_to_cpu:
                raise DeviceError(f"{e}; configured in {cfg.source or 'the configuration'} devices.use "
                                  f"(set devices.fallback_to_cpu: true to run on the CPU instead)") from None
            log.warning("GPU MISSING: %s -- falling back to the CPU (devices.fallback_to_cpu is true); "
                        "expect a much lower frame rate", e)
            if "cpu" not in out:
                out.append("cpu")
    return out


# ================================================================================ hand-overs
class _Mailbox:
    """Bounded hand-over between two pipeline threads.

    live: a full mailbox drops its oldest item for the new one (newest wins, counted in ``drops``).
    lossless: ``put`` waits for space (checking ``stop`` every slice). ``close`` lets the consumer drain
    what is left and then see :data:`_CLOSED`.
    """

    def __init__(self, capacity: int, lossless: bool):
        self.capacity = max(1, capacity)
        self.lossless = lossless
        self._q: collections.deque = collections.deque()
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self.drops = 0
        self.puts = 0

    def put(self, item, stop: threading.Event) -> bool:
        with self._cond:
            while self.lossless and len(self._q) >= self.capacity:
                if stop.is_set() or self._closed:
                    return False
                self._cond.wait(_SLICE)
            if self._closed:
                return False
            if len(self._q) >= self.capacity:
                self._q.popleft()
                self.drops += 1
            self._q.append(item)
            self.puts += 1
            self._cond.notify_all()
            return True

    def get(self, timeout: float):
        with self._cond:
            deadline = time.monotonic() + timeout
            while not self._q:
                if self._closed:
                    return _CLOSED
                rem = deadline - time.monotonic()
                if rem <= 0:
                    return None
                self._cond.wait(min(rem, _SLICE))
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
            n = len(self._q)
            self._q.clear()
            self._cond.notify_all()
            return n

    def __len__(self) -> int:
        with self._cond:
            return len(self._q)


_CLOSED = object()


class _TeeRing(RingBuffer):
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


# ================================================================================ evaluation
def _adopt(tracker, state: np.ndarray, previous: np.ndarray | None) -> None:
    """Re-centre a device's swarm on the consensus pose (multi-device lock step)."""
    engine = getattr(tracker, "engine", None)
    if engine is None or not getattr(tracker, "initialized", False):
        return
    engine.set_center(state, previous)
    tracker.last_state = np.asarray(state, dtype=np.float64).copy()


def _preallocate(tracker) -> None:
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
        self.lock = lock            # shared by the workers of one device (see _Evaluator)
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
                        _adopt(self.tracker, *adopt)
                    res = self.tracker.step(obs.observations, frame=obs.index)
            except Exception as e:  # noqa: BLE001 - reported by the coordinator
                log.error("estimation on %s failed for frame %d", self.device, obs.index, exc_info=True)
                res = e
            self.outbox.put(res)


class _Evaluator:
    """Runs the tracker(s) for one ObservationSet. One device: in the calling (evaluation) thread.
    Several: lock step over the device workers -- every device searches with its own swarm (seed+i),
    the best fitness is the frame's estimate, and every swarm is re-centred on it before the next frame
    (independent sub-swarms with a CPU-side gbest merge: no cross-GPU traffic inside an iteration)."""

    def __init__(self, trackers: list, devices: list[str]):
        self.trackers = trackers
        self.devices = devices
        # Trackers on the same device take turns: Warp's CPU tile kernels (and CPU graph replays)
        # crash when two threads launch them at once; different GPUs run concurrently.
        locks = {d: threading.Lock() for d in devices}
        self.workers = [_DeviceWorker(t, d, i, locks[d]) for i, (t, d) in enumerate(zip(trackers, devices))] \
            if len(trackers) > 1 else []
        self._consensus: tuple[np.ndarray, np.ndarray | None] | None = None
        self.wins = [0] * len(trackers)

    def start(self) -> None:
        for w in self.workers:
            w.thread.start()

    def step(self, obs: ObservationSet, stop: threading.Event) -> PoseEstimate:
        if not self.workers:
            return self.trackers[0].step(obs.observations, frame=obs.index)
        adopt = self._consensus
        for w in self.workers:
            w.inbox.put((obs, adopt))
        results = []
        for w in self.workers:
            while True:
                try:
                    results.append(w.outbox.get(timeout=_SLICE))
                    break
                except queue.Empty:
                    if stop.is_set() and not w.thread.is_alive():
                        raise RuntimeError(f"evaluation worker {w.device} died")
        good = [(i, r) for i, r in enumerate(results) if isinstance(r, PoseEstimate)]
        if not good:
            raise RuntimeError(f"estimation failed on every device: {results[0]!r}")
        i, best = min(good, key=lambda ir: ir[1].fitness if math.isfinite(ir[1].fitness) else math.inf)
        self.wins[i] += 1
        if best.tracking_state == "tracking":
            prev = self._consensus[0] if self._consensus is not None else None
            self._consensus = (best.state.copy(), prev)
        else:
            self._consensus = None
        best.timings["device_index"] = float(i)
        return best

    def close(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        for w in self.workers:
            try:
                w.inbox.put_nowait(None)
            except queue.Full:
                pass
        for w in self.workers:
            w.thread.join(max(0.0, deadline - time.monotonic()))


# ================================================================================ input recorder
_CONTAINERS = {"mp4v": ".mp4", "avc1": ".mp4", "h264": ".mp4", "FFV1": ".mkv", "MJPG": ".avi", "XVID": ".avi",
               "HFYU": ".avi", "png ": ".avi"}


class InputRecorder:
    """Writes the raw frame sets the sources delivered as a recording folder that ``trackerd replay``
    plays back: one video per camera (cv2.VideoWriter; FFV1 by default, lossless, so a replay decodes
    the very pixels that were tracked), ``<camera>_timestamps.txt`` (one capture time per frame, the
    recording format), ``capture.jsonl`` (per frame set: seq, index, per-camera capture times and
    validity), a copy of the calibration, the background plates when known, and ``manifest.yaml``
    (written last, at :meth:`close`, describing exactly the frames written).

    The recording starts at the first complete frame set; a camera missing from a later set gets its
    previous frame repeated (counted in the manifest's ``info.filled``) so all videos stay in step.
    :meth:`submit` never blocks longer than ``block_s``; a set that does not fit is dropped and counted.
    """

    def __init__(self, folder, cameras: list[Camera], names: list[str], *, fps: float | None,
                 fourcc: str = "FFV1", overwrite: bool = False, plates: list | None = None,
                 queue_size: int = 256, block_s: float = 1.0, info: dict | None = None, source=None,
                 body: BodyDims | None = None):
        self.folder = Path(folder)
        if self.folder.exists() and any(self.folder.iterdir()) and not overwrite:
            raise ConfigError(source, "record_input.path", "a new or empty folder (or overwrite: true)",
                              str(self.folder))
        self.folder.mkdir(parents=True, exist_ok=True)
        self.cameras = cameras
        self.names = names
        self.fps = fps
        self.fourcc = fourcc
        self.ext = _CONTAINERS.get(fourcc, ".avi")
        self.plates = plates or [None] * len(cameras)
        self._probe_codec(source)
        self.info = dict(info or {})
        self.body = body                     # the subject's body, when the input had one (a recording)
        self.block_s = block_s
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._writers: list[cv2.VideoWriter | None] = [None] * len(cameras)
        self._sizes: list[tuple[int, int] | None] = [None] * len(cameras)
        self._last: list[np.ndarray | None] = [None] * len(cameras)
        self._ts = [open(self.folder / f"{n}_timestamps.txt", "w", encoding="utf-8") for n in names]
        self._log = open(self.folder / "capture.jsonl", "w", encoding="utf-8")
        self.frames = 0
        self.dropped = 0
        self.skipped_incomplete = 0
        self.filled = [0] * len(cameras)
        self._t_first: float | None = None
        self._t_last: float | None = None
        self._started = False
        self.manifest: Path | None = None
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._stop_now = threading.Event()
        self._thread.start()

    def _probe_codec(self, source) -> None:
        """Fail at start, not on the first frame, when this OpenCV build cannot write the codec."""
        probe = self.folder / f".codec-probe{self.ext}"
        try:
            wr = cv2.VideoWriter(str(probe), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*self.fourcc), 25.0, (64, 48))
            ok = wr.isOpened()
            if ok:
                wr.write(np.zeros((48, 64, 3), np.uint8))
            wr.release()
        finally:
            probe.unlink(missing_ok=True)
        if not ok:
            raise ConfigError(source, "record_input.fourcc", "a codec this OpenCV build can write (FFV1, mp4v, MJPG)",
                              self.fourcc)

    # --------------------------------------------------------------- producer side
    def submit(self, fs: FrameSet) -> bool:
        try:
            self._q.put(fs, timeout=self.block_s)
            return True
        except queue.Full:
            self.dropped += 1
            if self.dropped == 1 or self.dropped % 100 == 0:
                log.warning("input recorder %s falls behind: %d frame sets dropped", self.folder, self.dropped)
            return False

    # --------------------------------------------------------------- writer thread
    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None or self._stop_now.is_set():
                return
            try:
                self.write(item)
            except Exception:     # a full disk must not take the tracking down: count and go on
                self.dropped += 1
                log.error("input recorder: cannot write frame set %d", item.seq, exc_info=True)

    def write(self, fs: FrameSet) -> None:
        """Write one frame set (recorder thread, or the caller's thread for ``trackerd record``)."""
        if not self._started:
            if not all(v and im is not None for v, im in zip(fs.valid, fs.images)):
                self.skipped_incomplete += 1
                return
            self._started = True
        filled = []
        for c, (im, ok) in enumerate(zip(fs.images, fs.valid)):
            if not ok or im is None:
                im = self._last[c]
                filled.append(c)
                self.filled[c] += 1
            if self._writers[c] is None:
                h, w = im.shape[:2]
                p = self.folder / f"{self.names[c]}{self.ext}"
                wr = cv2.VideoWriter(str(p), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*self.fourcc),
                                     float(self.fps or 25.0), (w, h))
                if not wr.isOpened():
                    raise ConfigError(None, "record_input.fourcc", "a codec this OpenCV build can write "
                                      "(FFV1, mp4v, MJPG)", self.fourcc)
                self._writers[c] = wr
                self._sizes[c] = (w, h)
            if (im.shape[1], im.shape[0]) != self._sizes[c]:
                im = cv2.resize(im, self._sizes[c], interpolation=cv2.INTER_AREA)
            self._writers[c].write(np.ascontiguousarray(im))
            self._last[c] = im
        ts = [float(t) if ok and math.isfinite(t) else None for t, ok in zip(fs.t_capture, fs.valid)]
        good = [t for t in ts if t is not None]
        t_ref = min(good) if good else (self._t_last or 0.0)
        for c, f in enumerate(self._ts):
            t = ts[c] if ts[c] is not None else t_ref
            f.write(f"{t:.6f}\n")
        self._log.write(json.dumps({"seq": fs.seq, "index": fs.index, "frame": self.frames, "t_capture": ts,
                                    "valid": [bool(v) for v in fs.valid], "filled": filled}) + "\n")
        if self._t_first is None:
            self._t_first = t_ref
        self._t_last = t_ref
        self.frames += 1

    # --------------------------------------------------------------- finishing
    def close(self, timeout: float = 5.0) -> Path | None:
        """Write what is queued (within ``timeout``), release the videos and write the manifest."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                self._q.put(None, timeout=0.05)
                break
            except queue.Full:
                if time.monotonic() > deadline:
                    self._stop_now.set()     # out of time: the rest of the queue is not written
                    break
        self._thread.join(max(0.05, deadline - time.monotonic()))
        if self._thread.is_alive():
            self._stop_now.set()
            self._thread.join(0.5)
        left = self._q.qsize()
        if left:
            self.dropped += left
            log.warning("input recorder: %d queued frame sets not written (stop budget)", left)
        return self.finish()

    def finish(self) -> Path | None:
        for w in self._writers:
            if w is not None:
                w.release()
        for f in self._ts:
            f.close()
        self._log.close()
        if self.frames == 0:
            log.warning("input recorder %s: no complete frame set; no recording written", self.folder)
            return None
        from trackerd.formats.calibration import save_calibration
        from trackerd.formats.recording import write_manifest

        cams = []
        for cam, size in zip(self.cameras, self._sizes):
            if size is not None and (cam.width, cam.height) != size:
                cam = cam.scaled(*size) if abs(size[0] / size[1] - cam.width / cam.height) < 0.01 else cam
            cams.append(cam)
        save_calibration(cams, self.folder / "calibration.toml")
        entries = []
        for c, name in enumerate(self.names):
            e = {"name": name, "video": f"{name}{self.ext}", "timestamps": f"{name}_timestamps.txt"}
            plate = self.plates[c]
            if plate is not None and self._sizes[c] is not None and (plate.shape[1], plate.shape[0]) == self._sizes[c]:
                cv2.imwrite(str(self.folder / f"{name}_bg.png"), plate)
                e["background"] = f"{name}_bg.png"
            entries.append(e)
        fps = self.fps
        if fps is None:
            span = (self._t_last or 0.0) - (self._t_first or 0.0)
            fps = (self.frames - 1) / span if self.frames > 1 and span > 0 else 25.0
        manifest = {
            "fps": round(float(fps), 6),
            "frames": self.frames,
            "source": "real",
            "calibration": "calibration.toml",
            "cameras": entries,
            "info": {**self.info, "recorded_by": "trackerd record_input", "codec": self.fourcc,
                     "capture_log": "capture.jsonl", "filled": dict(zip(self.names, self.filled)),
                     "dropped": self.dropped, "skipped_incomplete_at_start": self.skipped_incomplete,
                     "t_first": self._t_first, "t_last": self._t_last},
        }
        sizes = {s for s in self._sizes if s is not None}
        if len(sizes) == 1:
            manifest["size"] = list(next(iter(sizes)))
        if self.body is not None:
            manifest["body"] = {"preset": self.body.name, "height": round(self.body.model_height(), 6),
                                "dims": {k: round(float(v), 6) for k, v in self.body.to_dict().items()
                                         if k not in ("name", "height")}}
        self.manifest = write_manifest(self.folder, manifest)
        log.info("input recording: %d frame sets x %d cameras in %s", self.frames, len(self.names), self.folder)
        return self.manifest


# ================================================================================ the pipeline
@dataclass
class PipelineStats:
    """Counters of one run (a snapshot). ``drops`` = sets produced - sets tracked, by where they went."""

    produced: int = 0               # frame sets stored into the ring buffer
    processed: int = 0              # ... taken by the processing stage
    tracked: int = 0                # ... estimated (one pose each)
    published: int = 0              # poses sent by the publisher thread
    drops: dict[str, int] = field(default_factory=dict)
    errors: dict[str, int] = field(default_factory=dict)
    unfinished: int = 0             # in flight when the run was stopped (not tracked, not dropped)
    fps: float = 0.0                # published poses per second over the last second
    latency_ms_last: float | None = None
    latency_ms_p50: float | None = None
    latency_ms_max: float | None = None
    devices: list[str] = field(default_factory=list)
    incomplete_sets: int = 0        # frame sets with a camera missing
    elapsed_s: float = 0.0

    @property
    def drops_total(self) -> int:
        return int(sum(self.drops.values()))

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["drops_total"] = self.drops_total
        return d


class Pipeline:
    """The daemon's pipeline for one configuration (see the module docstring).

    Args:
        cfg: the validated configuration.
        watchdog: a :class:`trackerd.daemon.notify.Watchdog` (READY/STATUS/WATCHDOG/STOPPING); None: no sd_notify.
        viewer: a RerunViewer to use instead of the one ``cfg.rerun`` describes (the ``--rerun`` options).
        tracker_overrides: TrackerConfig fields that win over ``cfg.tracker`` (command-line options).
        on_estimate: called in the evaluation thread with each (estimate, frame set) -- tests, demo.
    """

    def __init__(self, cfg: Config, *, watchdog=None, viewer=None, tracker_overrides: dict | None = None,
                 on_estimate: Callable[[PoseEstimate, FrameSet], None] | None = None,
                 viewer_options: dict | None = None):
        self.cfg = cfg
        self.viewer_options = dict(viewer_options or {})
        self.watchdog = watchdog
        self._viewer_override = viewer
        self.viewer = None
        self.tracker_overrides = dict(tracker_overrides or {})
        self.on_estimate = on_estimate
        self.rig: Rig | None = None
        self.devices: list[str] = []
        self.trackers: list = []
        self.acquisition = None
        self.ring: _TeeRing | None = None
        self.pool = None
        self.mailbox: _Mailbox | None = None
        self.evaluator: _Evaluator | None = None
        self.publisher = None
        self.timing_log = None
        self.recorder: InputRecorder | None = None
        self.body_dims: BodyDims | None = None
        self._abort = threading.Event()          # stop taking new work (shutdown)
        self._gates: list[threading.Semaphore] = []   # on-demand reading credits (max-speed replay)
        self._threads: dict[str, threading.Thread] = {}
        self._lock = threading.Lock()
        self._tracked = 0
        self._processed = 0
        self._published = 0
        self._errors: dict[str, int] = collections.Counter()
        self._consecutive_errors = 0
        self._failed: str | None = None
        self._failed_input: Exception | None = None   # a failure caused by bad input (exit 78)
        self._lat: collections.deque = collections.deque(maxlen=256)   # (t_monotonic, latency_ms)
        self._pub_times: collections.deque = collections.deque(maxlen=512)
        self._eval_done = threading.Event()
        self._started_at = 0.0
        self._stopped = False
        self.frame_period_ms: float | None = None

    # ------------------------------------------------------------------------ start
    def start(self, hold_sources: bool = False) -> "Pipeline":
        """Open everything and start the threads. On any failure what was opened is closed again and
        the error (ConfigError/CalibrationError/RecordingError: exit 78; DeviceError: exit 1) propagates.

        ``hold_sources``: everything runs but the cameras are not started until :meth:`release_sources`
        (lets a caller connect a subscriber first, so no pose is published before anyone listens).
        """
        try:
            self._start()
            _freeze_heap()
            if not hold_sources:
                self.release_sources()
        except BaseException:
            self._cleanup_after_failed_start()
            raise
        return self

    def release_sources(self) -> None:
        """Start the cameras (acquisition threads and the acquisition manager)."""
        if self._started_at:
            return
        self._started_at = time.monotonic()
        self.acquisition.start()

    def _status(self, text: str) -> None:
        if self.watchdog is not None:
            self.watchdog.status(text)

    def _start(self) -> None:
        from trackerd.capture.acquisition import AcquisitionManager
        from trackerd.imaging.processing import ProcessingPool
        from trackerd.outputs.publisher import CurveConfig as PubCurve
        from trackerd.outputs.publisher import Publisher
        from trackerd.outputs.timing import TimingLog
        from trackerd.track.tracker import Tracker, edge_cue_warning

        cfg = self.cfg
        t0 = time.monotonic()
        self._status("starting: opening calibration and cameras")
        rig = self.rig = build_rig(cfg)
        pcfg = build_processing_config(cfg)
        if pcfg.background == "plate":
            missing = [n for n, p in zip(rig.names, rig.plates) if p is None]
            if missing:
                raise ConfigError(cfg.source, "processing.plates" if cfg.recording is None else "recording",
                                  "a background plate for every camera (trackerd plate -c CONFIG --out DIR, "
                                  "then processing.plates: DIR), or processing.background: median|mog2|knn",
                                  f"none for {', '.join(missing)}")
        size = pcfg.tracking_size
        cams_trk = [c.scaled(*size) if size is not None else c for c in rig.cameras]
        body_arg, self.body_dims = resolve_body(cfg, rig.recording)
        overrides = dict(self.tracker_overrides)
        if "fps" not in cfg.tracker and "fps" not in overrides and rig.fps:
            overrides["fps"] = float(rig.fps)
        tcfg = build_tracker_config(cfg, **overrides)
        warning = edge_cue_warning(tcfg, pcfg.edge_method)
        if warning:
            log.warning("%s: %s", cfg.source, warning)
        self.frame_period_ms = 1000.0 / rig.fps if rig.fps else 1000.0 / tcfg.fps

        # devices: compile the kernels and capture the graphs here, in the main thread, before READY
        self._status("starting: compiling kernels")
        if self.watchdog is not None:       # cold compiles can be slow: tell systemd (no-op outside it)
            from trackerd.daemon.notify import sd_notify
            sd_notify("EXTEND_TIMEOUT_USEC=180000000")
        self.devices = resolve_devices(cfg)
        for i, dev in enumerate(self.devices):
            tc = dataclasses.replace(tcfg, seed=tcfg.seed + i) if i else tcfg
            t1 = time.monotonic()
            trk = Tracker(cams_trk, body=body_arg, config=tc, device=dev)
            _preallocate(trk)
            self.trackers.append(trk)
            log.info("tracker on %s ready in %.2f s (%d particles x %d iterations, %dx%d)", dev,
                     time.monotonic() - t1, tc.particles, tc.iterations, cams_trk[0].width, cams_trk[0].height)
        self.evaluator = _Evaluator(self.trackers, self.devices)

        # output side first, so nothing produced can be lost for want of a consumer
        lossless = cfg.lossless
        if cfg.timing.log is not None:
            self.timing_log = TimingLog(cfg.timing.log, self.frame_period_ms, deadline_ms=cfg.timing.deadline_ms,
                                        fsync=cfg.timing.fsync,
                                        info={"config": cfg.source, "devices": self.devices, "cameras": rig.names,
                                              "source": rig.kind, "policy": cfg.ring_buffer.policy,
                                              "particles": tcfg.particles, "iterations": tcfg.iterations,
                                              "tracking_size": list(size) if size else None})
        pc = cfg.publisher
        curve = PubCurve(pc.curve.server_secret_key, pc.curve.authorized_keys) if pc.curve is not None else None
        try:
            self.publisher = Publisher(pc.endpoint, hwm=pc.hwm, queue_size=4096 if lossless else 32, curve=curve,
                                       allow_remote=pc.allow_remote, cameras=rig.names,
                                       body=self.body_dims.name, source=rig.kind, jsonl=pc.poses_jsonl,
                                       timing_log=self.timing_log, stats_provider=self._stats_for_publisher,
                                       on_published=self._on_published)
        except ConfigError as e:
            raise ConfigError(cfg.source, e.field.replace("publish.", "publisher."), e.expected, e.got) from None
        self.publisher.start()
        if self._viewer_override is not None:
            self.viewer = self._viewer_override
        elif cfg.rerun.mode != "off":
            from trackerd.outputs.viewer import viewer_from_config
            self.viewer = viewer_from_config(cfg.rerun, rig.cameras, self.body_dims, **self.viewer_options)
        if cfg.record_input.path is not None:
            self.recorder = InputRecorder(cfg.record_input.path, rig.cameras, rig.names, fps=rig.fps,
                                          fourcc=cfg.record_input.fourcc, overwrite=cfg.record_input.overwrite,
                                          plates=rig.plates, source=cfg.source,
                                          info={"config": cfg.source, **({"replayed_from": str(cfg.recording)}
                                                                         if cfg.recording is not None else {})},
                                          body=rig.recording.body() if rig.recording is not None else None)

        # the hand-overs and the stages
        workers = cfg.processing.workers or processing_workers(len(rig.cameras))
        self.pool = ProcessingPool(len(rig.cameras), pcfg, workers=workers, plates=rig.plates)
        self.ring = _TeeRing(cfg.ring_buffer.capacity, cfg.ring_buffer.policy,
                             tee=self.recorder.submit if self.recorder is not None else None,
                             max_sets=cfg.sources.max_frames)
        self.mailbox = _Mailbox(2 if lossless else 1, lossless)
        timeout_ms = cfg.sources.timeout_ms or (10_000.0 if lossless and rig.kind == "replay" else 200.0)
        tol = cfg.sources.tolerance_ms
        if tol is None:
            tol = 0.5 * (self.frame_period_ms or 33.3)
        silent = cfg.sources.stall_timeout_ms
        if lossless and rig.kind == "replay":   # readers wait for the tracker: that is not a silent camera
            silent = max(silent, timeout_ms)
        # max-speed lossless replay reads on demand: each camera reads a frame only against a credit,
        # and the evaluation thread returns one per camera as it takes a frame set, so at most
        # ON_DEMAND_CREDITS sets are between reading and estimation (no queue fills up behind the
        # slowest stage; capture-to-publish latency stays a few stage times at full throughput)
        self._gates = []
        if lossless and rig.kind == "replay" and cfg.sources.pacing == "max":
            for src in rig.sources:
                src.gate = threading.Semaphore(ON_DEMAND_CREDITS)
                self._gates.append(src.gate)
        self.acquisition = AcquisitionManager(rig.sources, mode=sync_mode(cfg, rig), tolerance_ms=tol,
                                              timeout_ms=timeout_ms, ring=self.ring, silent_after_ms=silent)
        self.evaluator.start()
        self._threads["evaluation"] = threading.Thread(target=self._evaluation_loop, name="evaluation", daemon=True)
        self._threads["processing"] = threading.Thread(target=self._processing_loop, name="processing", daemon=True)
        for th in self._threads.values():
            th.start()
        log.info("pipeline up in %.2f s: %d cameras (%s), devices %s, ring %d/%s, publishing on %s",
                 time.monotonic() - t0, len(rig.cameras), rig.kind, ", ".join(self.devices),
                 cfg.ring_buffer.capacity, cfg.ring_buffer.policy, self.publisher.endpoint)

    def _cleanup_after_failed_start(self) -> None:
        try:
            self.stop(timeout=STOP_BUDGET_S, quiet=True)
        except Exception:       # the original error matters more
            log.debug("cleanup after a failed start raised", exc_info=True)

    # ------------------------------------------------------------------------ stage threads
    def _processing_loop(self) -> None:
        """Ring buffer -> ProcessingPool -> evaluation mailbox."""
        ring, pool, box = self.ring, self.pool, self.mailbox
        checked = [False] * len(self.rig.cameras)
        try:
            while not self._abort.is_set():
                entry = ring.get_entry(timeout=0.2, stop=self._abort)
                if entry is None:
                    if ring.closed and len(ring) == 0:
                        break
                    continue
                _, fs = entry
                t_got = time.monotonic()
                fs.timings["_t_proc0"] = t_got
                if not all(checked):
                    self._check_sizes(fs, checked)
                    if self._failed is not None:
                        break
                try:
                    obs = pool.process(fs)
                except Exception:
                    self._count_error("processing")
                    log.error("processing frame set %d failed", fs.seq, exc_info=True)
                    self._credit()
                    continue
                fs.timings["_t_proc1"] = time.monotonic()
                with self._lock:
                    self._processed += 1
                box.put(obs, self._abort)
        except Exception:
            self._fail("processing thread crashed", exc_info=True)
        finally:
            box.close()

    def _credit(self) -> None:
        """A frame set left the reading-to-estimation stretch: every camera may read one more."""
        for g in self._gates:
            g.release()

    def _check_sizes(self, fs: FrameSet, checked: list[bool]) -> None:
        """First frame of each camera: its size must fit the calibration (same size, encoder padding or
        a uniform rescale); another aspect ratio means the wrong camera or calibration: stop (exit 78)."""
        from trackerd.formats.calibration import check_image_size
        from trackerd.errors import CalibrationError

        for c, (im, ok) in enumerate(zip(fs.images, fs.valid)):
            if checked[c] or not ok or im is None:
                continue
            checked[c] = True
            try:
                check_image_size(self.rig.cameras[c], im.shape[1], im.shape[0], self.rig.names[c])
            except CalibrationError as e:
                self._failed_input = e
                self._fail(f"camera {self.rig.names[c]}: {e}")

    def _evaluation_loop(self) -> None:
        """Evaluation mailbox -> tracker(s) -> publisher (+ viewer). Runs in order, one set at a time."""
        box, ev = self.mailbox, self.evaluator
        try:
            while True:
                obs = box.get(timeout=0.2)
                if obs is _CLOSED:
                    break
                if obs is None:
                    continue
                if self._abort.is_set():
                    break
                fs: FrameSet = obs.frameset
                self._credit()
                t0 = time.monotonic()
                try:
                    est = ev.step(obs, self._abort)
                except Exception as e:
                    self._count_error("estimation")
                    log.error("estimation of frame %d failed", obs.index, exc_info=True)
                    with self._lock:
                        self._consecutive_errors += 1
                        n_failed = self._consecutive_errors
                    if n_failed >= _MAX_CONSECUTIVE_ERRORS:   # _fail takes self._lock: call it outside
                        self._fail(f"{n_failed} estimations in a row failed (last: {type(e).__name__}: {e})")
                        break
                    continue
                t1 = time.monotonic()
                with self._lock:
                    self._consecutive_errors = 0
                    self._tracked += 1
                self._hand_over(est, fs, obs, t0, t1)
        except Exception:
            self._fail("evaluation thread crashed", exc_info=True)
        finally:
            self._eval_done.set()

    def _hand_over(self, est: PoseEstimate, fs: FrameSet, obs: ObservationSet, t0: float, t1: float) -> None:
        from trackerd.outputs.protocol import FrameInfo

        tm = fs.timings
        p0, p1 = tm.pop("_t_proc0", fs.t_assembled), tm.pop("_t_proc1", t0)
        acq_ms = tm.get("acquisition", 0.0)
        spans = {"acquisition": (fs.t_assembled - acq_ms / 1000.0, fs.t_assembled),
                 "queue_wait": (fs.t_assembled, p0), "processing": (p0, p1),
                 "evaluation_queue": (p1, t0), "estimation": (t0, t1)}
        est.timings.update({"acquisition": acq_ms, "queue_wait": (p0 - fs.t_assembled) * 1e3,
                            "processing": (p1 - p0) * 1e3, "evaluation_queue": (t0 - p1) * 1e3,
                            "estimation": (t1 - t0) * 1e3, "skew": fs.skew_ms})
        info = FrameInfo(index=int(fs.index), t_capture=[float(t) for t in fs.t_capture],
                         valid=[bool(v) for v in fs.valid], source=fs.source)
        try:
            self.publisher.publish(est, info, spans=spans)
        except RuntimeError:       # the publisher is already closed: shutdown overtook this estimate
            self._count_error("publish_closed")
        if self.viewer is not None:
            try:
                self.viewer.submit(est, obs, frameset=fs)
            except Exception:
                self._count_error("viewer")
                log.debug("viewer submit failed", exc_info=True)
        if self.on_estimate is not None:
            try:
                self.on_estimate(est, fs)
            except Exception:
                log.exception("on_estimate callback failed")

    def _on_published(self, d: dict) -> None:
        """Publisher thread, after each pose went out: the heartbeat of the whole pipeline."""
        now = time.monotonic()
        with self._lock:
            self._published += 1
            self._pub_times.append(now)
            if d.get("latency_ms") is not None:
                self._lat.append((now, float(d["latency_ms"])))
        if self.watchdog is not None:
            self.watchdog.beat(now)

    def _count_error(self, stage: str) -> None:
        with self._lock:
            self._errors[stage] += 1

    def _fail(self, reason: str, exc_info: bool = False) -> None:
        log.error("pipeline failed: %s", reason, exc_info=exc_info)
        with self._lock:
            if self._failed is None:
                self._failed = reason

    # ------------------------------------------------------------------------ stats
    def _drops(self) -> dict[str, int]:
        d: dict[str, int] = {}
        if self.ring is not None:
            rs = self.ring.stats()
            d["ring_overwritten"] = rs.overwritten
            d["ring_skipped"] = rs.skipped
        if self.mailbox is not None:
            d["evaluation_queue"] = self.mailbox.drops
        with self._lock:
            d["failed"] = self._errors.get("estimation", 0) + self._errors.get("processing", 0)
        return d

    def _stats_for_publisher(self) -> dict:
        s = self.stats()
        return {"drops": s.drops, "produced": s.produced, "tracked": s.tracked, "devices": s.devices,
                "latency_ms": s.latency_ms_last}

    def stats(self) -> PipelineStats:
        now = time.monotonic()
        st = PipelineStats(devices=list(self.devices))
        if self.ring is not None:
            st.produced = self.ring.stats().puts
        with self._lock:
            st.processed = self._processed
            st.tracked = self._tracked
            st.published = self._published
            st.errors = dict(self._errors)
            recent = [t for t in self._pub_times if t >= now - 1.0]
            lats = [v for t, v in self._lat]
            st.latency_ms_last = self._lat[-1][1] if self._lat else None
        st.fps = float(len(recent))
        if lats:
            st.latency_ms_p50 = float(np.percentile(lats, 50))
            st.latency_ms_max = float(max(lats))
        st.drops = self._drops()
        st.unfinished = max(0, st.produced - st.tracked - st.drops_total)
        if self.acquisition is not None:
            st.incomplete_sets = int(self.acquisition.incomplete)
        st.elapsed_s = now - self._started_at if self._started_at else 0.0
        return st

    def status_line(self) -> str:
        s = self.stats()
        lat = "-" if s.latency_ms_last is None else f"{s.latency_ms_last:.0f} ms (p50 {s.latency_ms_p50:.0f})"
        ncam = len(self.rig.cameras) if self.rig else 0
        return (f"tracking {ncam} cameras on {'+'.join(self.devices)}: {s.fps:.1f} fps, latency {lat}, "
                f"poses {s.published}, drops {s.drops_total}")

    # ------------------------------------------------------------------------ supervision
    def run_until(self, stop: threading.Event, *, status_period: float = 1.0,
                  log_period: float = 10.0) -> str:
        """The supervisor loop (main thread). Returns "stopped" (``stop`` was set), "eos" (every source
        ended and every frame set went through) or "failed" (a stage thread died; see ``failure``)."""
        wd = self.watchdog
        tick = min(0.25, wd.tick_interval if wd is not None else 0.25)
        next_status = time.monotonic()
        next_log = time.monotonic() + log_period
        while True:
            if stop.wait(tick):
                return "stopped"
            now = time.monotonic()
            if wd is not None:
                wd.tick()
            if now >= next_status:
                if wd is not None:
                    wd.status(self.status_line())
                next_status = now + status_period
            if now >= next_log:
                log.info(self.status_line())
                next_log = now + log_period
            if self._failed is not None:
                return "failed"
            if self._eval_done.is_set():
                if self._failed is None:
                    self._check_sources_at_end()
                return "failed" if self._failed is not None else "eos"

    def _check_sources_at_end(self) -> None:
        """End of stream: cameras that ended with an error are reported; if all did, the run failed."""
        errs = [(s.name, s.error) for s in self.rig.sources if getattr(s, "error", None)]
        for name, err in errs:
            log.error("camera %s ended with an error: %s", name, err)
        if errs and len(errs) == len(self.rig.sources):
            self._fail("every camera ended with an error: " + "; ".join(f"{n}: {e}" for n, e in errs))

    @property
    def failure(self) -> str | None:
        return self._failed

    # ------------------------------------------------------------------------ stop
    def stop(self, timeout: float = STOP_BUDGET_S, quiet: bool = False) -> PipelineStats:
        """Shut down in order within ``timeout`` seconds (idempotent); returns the final stats.

        1. sources + acquisition thread (``AcquisitionManager.stop``; a reader stuck in a blocking read
           is abandoned), which closes the ring buffer;
        2. processing: stops taking from the ring (sets still queued are reported as ``unfinished``);
        3. evaluation: finishes the estimate in progress, then ends (device workers joined);
        4. publisher: sends what was handed over, a last ``stats`` (state "stopping"), writes the
           last pose-file and timing-log lines, closes the socket (LINGER 0);
        5. timing log closed (every line complete), viewer flushed, input recording finalised.
        """
        if self._stopped:
            return self.stats()
        self._stopped = True
        t_end = time.monotonic() + timeout
        budget = lambda share: max(0.02, min(share * timeout, t_end - time.monotonic()))  # noqa: E731
        if self.watchdog is not None and not quiet:
            self.watchdog.stopping(self.status_line())
        # 1. sources and acquisition
        if self.acquisition is not None:
            try:
                self.acquisition.stop(timeout=budget(_STOP_SHARES["acquisition"]))
            except Exception:
                log.exception("stopping the acquisition failed")
        elif self.rig is not None:
            for s in self.rig.sources:        # started nothing yet, but release what exists
                s.request_stop()
        if self.ring is not None:
            self.ring.close()
        # 2. processing
        self._abort.set()
        th = self._threads.get("processing")
        if th is not None:
            th.join(budget(_STOP_SHARES["processing"]))
            if th.is_alive():
                log.warning("processing thread still busy at shutdown; abandoned")
        if self.mailbox is not None:
            self.mailbox.close()
        # 3. evaluation
        th = self._threads.get("evaluation")
        if th is not None:
            th.join(budget(_STOP_SHARES["evaluation"]))
            if th.is_alive():
                log.warning("evaluation thread still in an estimate at shutdown; abandoned (its pose is lost)")
        if self.evaluator is not None:
            self.evaluator.close(budget(0.05))
        if self.mailbox is not None:
            self.mailbox.discard()
        if self.pool is not None:
            threading.Thread(target=self.pool.close, name="processing-close", daemon=True).start()
        # 4. publisher (flushes its queue, writes the pose file and timing log lines)
        if self.publisher is not None:
            try:
                self.publisher.close(timeout=budget(_STOP_SHARES["publisher"]))
            except Exception:
                log.exception("closing the publisher failed")
        # 5. timing log, viewer, recorder
        if self.timing_log is not None:
            self.timing_log.close()
        if self.viewer is not None:
            try:
                self.viewer.close(timeout=budget(0.08))
            except Exception:
                log.exception("closing the viewer failed")
        if self.recorder is not None:
            try:
                self.recorder.close(timeout=max(0.3, t_end - time.monotonic()))
            except Exception:
                log.exception("finalising the input recording failed")
        st = self.stats()
        if not quiet:
            over = time.monotonic() - (t_end - timeout)
            log.info("pipeline stopped in %.2f s: %d frame sets produced, %d tracked, %d published, drops %d %s, "
                     "unfinished %d", over, st.produced, st.tracked, st.published, st.drops_total,
                     {k: v for k, v in st.drops.items() if v}, st.unfinished)
        return st


# ================================================================================ signals + runner
def install_signal_handlers(stop: threading.Event) -> Callable[[], None]:
    """SIGTERM / SIGINT set ``stop`` (main thread only); a second one exits at once (status 130).
    Returns a function restoring the previous handlers."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {}
    count = {"n": 0}

    def handler(signum, frame):
        count["n"] += 1
        if count["n"] > 1:
            log.error("second %s: exiting immediately", signal.Signals(signum).name)
            os._exit(130)
        log.info("%s received: stopping", signal.Signals(signum).name)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        previous[sig] = signal.signal(sig, handler)

    def restore():
        for sig, h in previous.items():
            signal.signal(sig, h)

    return restore


@dataclass
class RunResult:
    reason: str                         # "eos" | "stopped" | "failed"
    stats: PipelineStats
    failure: str | None = None
    endpoint: str | None = None
    bad_input: bool = False             # the failure was bad input found at run time (frame size...)

    @property
    def exit_code(self) -> int:
        if self.reason != "failed":
            return 0
        return 78 if self.bad_input else 1


def run_pipeline(cfg: Config, *, stop: threading.Event | None = None, viewer=None,
                 tracker_overrides: dict | None = None, on_estimate=None, notify: bool = True,
                 stop_timeout: float = STOP_BUDGET_S, on_ready: Callable[[Pipeline], None] | None = None,
                 viewer_options: dict | None = None) -> RunResult:
    """Start a pipeline, supervise it until the end of the stream or a stop request (SIGTERM/SIGINT
    when called from the main thread), and shut it down. Startup errors propagate (the CLI maps them
    to exit status 78 for bad input, 1 otherwise)."""
    from trackerd.daemon.notify import Watchdog

    stop = stop or threading.Event()
    restore = install_signal_handlers(stop)
    wd = Watchdog() if notify else None
    pipe = Pipeline(cfg, watchdog=wd, viewer=viewer, tracker_overrides=tracker_overrides, on_estimate=on_estimate,
                    viewer_options=viewer_options)
    try:
        pipe.start()
        if wd is not None:
            wd.ready(f"ready: {len(pipe.rig.cameras)} cameras, devices {', '.join(pipe.devices)}")
        if on_ready is not None:
            on_ready(pipe)
        reason = pipe.run_until(stop)
        if reason == "eos":
            log.info("end of stream")
        elif reason == "failed":
            log.error("stopping after a failure: %s", pipe.failure)
        st = pipe.stop(stop_timeout)
        return RunResult(reason, st, pipe.failure, pipe.publisher.endpoint if pipe.publisher else None,
                         bad_input=pipe._failed_input is not None)
    finally:
        if not pipe._stopped:
            pipe.stop(stop_timeout)
        restore()
