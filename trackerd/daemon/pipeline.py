"""The daemon's pipeline: the paper's soft real-time thread layout, its hand-overs and its shutdown.

Data flows one way through bounded hand-overs (docs/architecture.md has the diagram)::

    cam-0 .. cam-N   one acquisition thread per camera (trackerd.capture.sources), each owning its VideoCapture
        |  FrameQueue per camera (replay: blocks the reader; live: oldest frame dropped)
    acquisition      AcquisitionManager: frames -> synchronised FrameSets (by index or timestamp)
        |  RingBuffer (live: latest frame set wins, overwritten sets counted; lossless: producer waits)
        |  (tee -> recorder thread, when record_input is configured)
    processing       ProcessingPool: FrameSet -> ObservationSet (silhouettes, edges, distance maps);
        |            or DeviceProcessor on the evaluation device (processing.device): the maps stay
        |            there, in output slots the evaluation stage releases (trackerd.imaging.device)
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
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from trackerd.model.body import BodyDims
from trackerd.config import Config, build_processing_config, build_tracker_config
from trackerd.errors import ConfigError
from trackerd.records import FrameSet, ObservationSet, PoseEstimate
from trackerd.daemon.rig import Rig, build_rig, processing_workers, resolve_body, resolve_devices, sync_mode
from trackerd.daemon.handover import CLOSED, Mailbox, TeeRing
from trackerd.daemon.evaluator import Evaluator, preallocate
from trackerd.capture.recorder import InputRecorder

log = logging.getLogger(__name__)


STOP_BUDGET_S = 2.0
ON_DEMAND_CREDITS = 2      # frame sets between reading and estimation in max-speed lossless replay
# Shares of the stop budget per stage (sources, processing, evaluation, publisher, viewer+recorder).
_STOP_SHARES = {"acquisition": 0.25, "processing": 0.15, "evaluation": 0.25, "publisher": 0.2, "rest": 0.15}
_MAX_CONSECUTIVE_ERRORS = 25  # estimation failures in a row after which the pipeline is "failed"


def _freeze_heap() -> None:
    """Collect once, then move every object alive after start-up (the imported modules, the kernels'
    host state, the buffers) into the garbage collector's permanent generation. A full collection
    must otherwise walk all of them while it holds the GIL, which stops every pipeline thread (about
    15 ms in a 60-frame CPU replay on the 2-core development machine). Objects made while tracking
    are still collected as usual."""
    gc.collect()
    gc.freeze()


def processing_device(setting: str, devices: list[str], pcfg, source=None) -> tuple[str | None, str]:
    """Where the processing stage runs: (a Warp device for trackerd.imaging.device, or None for the
    host path, and the reason). ``setting`` is ``processing.device``: "host"; "auto" (the evaluation
    device when there is one and it is CUDA, and the options have a device implementation); or a
    device name, which must then be the only evaluation device (ConfigError otherwise)."""
    from trackerd.imaging.device import device_supported

    unsupported = device_supported(pcfg)
    if setting == "host":
        return None, "processing.device: host"
    if setting == "auto":
        if len(devices) != 1:
            return None, f"{len(devices)} evaluation devices (the device path needs one)"
        if not devices[0].startswith("cuda"):
            return None, f"the tracker runs on {devices[0]}"
        if unsupported:
            return None, unsupported
        return devices[0], f"processing.device: auto, the tracker runs on {devices[0]}"
    if devices != [setting]:
        raise ConfigError(source, "processing.device", f"host, auto, or the one evaluation device "
                          f"(devices.use: {devices})", setting)
    if unsupported:
        raise ConfigError(source, "processing.device", "host or auto for these options", f"{setting}: {unsupported}")
    return setting, f"processing.device: {setting}"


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
        self.ring: TeeRing | None = None
        self.pool = None
        self.mailbox: Mailbox | None = None
        self.evaluator: Evaluator | None = None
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
        from trackerd.track.config import edge_cue_warning
        from trackerd.track.tracker import Tracker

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
        self.budget = None
        if tcfg.budget == "auto":
            from trackerd.track.budget import choose_budget
            self._status("starting: measuring the PSO budget")
            self.budget = choose_budget(cams_trk, self.body_dims, tcfg, self.devices[0], self.frame_period_ms)
            tcfg = tcfg.replace(particles=self.budget.particles, iterations=self.budget.iterations)
            log.info("tracker budget: %s", self.budget.describe())
        for i, dev in enumerate(self.devices):
            tc = tcfg.replace(seed=tcfg.seed + i) if i else tcfg
            t1 = time.monotonic()
            trk = Tracker(cams_trk, body=body_arg, config=tc, device=dev)
            preallocate(trk)
            self.trackers.append(trk)
            log.info("tracker on %s ready in %.2f s (%d particles x %d iterations, %dx%d)", dev,
                     time.monotonic() - t1, tc.particles, tc.iterations, cams_trk[0].width, cams_trk[0].height)
        self.evaluator = Evaluator(self.trackers, self.devices)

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
                                       tracker={"particles": tcfg.particles, "iterations": tcfg.iterations,
                                                "budget": tcfg.budget,
                                                **({"budget_p90_ms": self.budget.timed,
                                                    "budget_limit_ms": self.budget.limit_ms}
                                                   if self.budget is not None and self.budget.timed else {})},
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
        box_size = 2 if lossless else 1
        from trackerd.imaging.floor import rig_floor
        floor = rig_floor(cams_trk, tcfg.volume_min, tcfg.volume_max, pcfg)
        proc_dev, why = processing_device(cfg.processing.device, self.devices, pcfg, cfg.source)
        if proc_dev is not None:
            from trackerd.imaging.device import DeviceProcessor

            t1 = time.monotonic()
            # slots: one being processed, the mailbox's, one being estimated
            self.pool = DeviceProcessor(len(rig.cameras), pcfg, proc_dev, plates=rig.plates,
                                        input_sizes=[(c.width, c.height) for c in rig.cameras], slots=box_size + 2,
                                        floor=floor)
            self.trackers[0].engine.attach_maps(self.pool.slots)
            log.info("processing on %s (device path; %s): maps handed to the tracker on the device, ready in "
                     "%.2f s", proc_dev, why, time.monotonic() - t1)
        else:
            workers = cfg.processing.workers or processing_workers(len(rig.cameras))
            self.pool = ProcessingPool(len(rig.cameras), pcfg, workers=workers, plates=rig.plates, floor=floor)
            log.info("processing on the host (%d OpenCV threads; %s)", workers, why)
        self.ring = TeeRing(cfg.ring_buffer.capacity, cfg.ring_buffer.policy,
                             tee=self.recorder.submit if self.recorder is not None else None,
                             max_sets=cfg.sources.max_frames)
        self.mailbox = Mailbox(box_size, lossless, on_drop=self._release_maps)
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
                    obs = pool.process(fs) if self._device_maps is None else pool.process(fs, stop=self._abort)
                except Exception:
                    self._count_error("processing")
                    log.error("processing frame set %d failed", fs.seq, exc_info=True)
                    self._credit()
                    continue
                if obs is None:             # stopped while waiting for a free device slot
                    break
                fs.timings["_t_proc1"] = time.monotonic()
                with self._lock:
                    self._processed += 1
                if not box.put(obs, self._abort):
                    self._release_maps(obs)
        except Exception:
            self._fail("processing thread crashed", exc_info=True)
        finally:
            box.close()

    @property
    def _device_maps(self):
        """The DeviceProcessor when the processing stage runs on the device, else None."""
        from trackerd.imaging.device import DeviceProcessor

        return self.pool if isinstance(self.pool, DeviceProcessor) else None

    def _release_maps(self, obs) -> None:
        """A frame set's device slot is free again (estimated, dropped or discarded)."""
        maps = getattr(obs, "maps", None)
        if maps is not None and self._device_maps is not None:
            self._device_maps.release(maps)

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
                if obs is CLOSED:
                    break
                if obs is None:
                    continue
                if self._abort.is_set():
                    break
                fs: FrameSet = obs.frameset
                self._credit()
                t0 = time.monotonic()
                try:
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
                finally:
                    self._release_maps(obs)     # after the viewer took its copies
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
                # the particles only for the viewer's sampled frames (a synchronising read of the swarm)
                swarm = self.evaluator.swarm_sample() if self.viewer.swarm_due() else None
                self.viewer.submit(est, obs, frameset=fs, swarm=swarm)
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
        start = getattr(self.trackers[0], "start_progress", None) if self.trackers else None
        if start is not None:       # the automatic start runs for many frame times on a CPU: say so
            return (f"tracking {ncam} cameras on {'+'.join(self.devices)}: automatic start, search {start[0]} of "
                    f"{start[1]}, poses {s.published}, drops {s.drops_total}")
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
