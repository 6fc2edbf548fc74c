"""The image-processing stage on a Warp device: decoded frames go up, the maps stay there.

:class:`DeviceProcessor` turns a :class:`~trackerd.records.FrameSet` into an
:class:`~trackerd.records.ObservationSet` whose ``maps`` (a :class:`DeviceMaps`) hold the
silhouettes, edges, distance maps, colour images and camera validity on the device, for the tracker's
:class:`~trackerd.track.engine.SwarmEngine` to take without a host round trip
(:meth:`SwarmEngine.set_device_observations`). The kernels are in trackerd.imaging.kernels; this
module owns the buffers, the launch order, the stream and the hand-over. The host path
(trackerd.imaging.processing) is the reference; the differences are listed in the kernels module.

Per frame set: each camera's frame is copied into a pinned staging buffer (a frame larger than the
buffers makes them grow, once, with a warning), one host-to-device copy per set, then the whole
sequence of kernels -- one CUDA graph per output slot where capture is available -- and an event
the engine's stream waits on. The maps live in ``slots`` output slots that go round: a slot is
busy from :meth:`DeviceProcessor.process` until :meth:`DeviceProcessor.release` (the evaluation
stage releases it once the frame set was estimated; a hand-over that drops a set releases it too).

``ObservationSet.observations`` is a :class:`LazyObservations`: the host copies of the maps, made
on first access only (the automatic start, the viewer); the steady-state frame never makes them.

Background models: ``plate`` (the plate is resized once on the host and uploaded) and ``median``
(the first frames are collected on the host; then its plate is uploaded). MOG2/KNN have no device
implementation: :func:`device_supported` says so and the daemon keeps the host path for them.
"""
from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from trackerd.errors import ConfigError, InputError
from trackerd.imaging import kernels as K
from trackerd.imaging.config import ProcessingConfig
from trackerd.imaging.processing import (BackgroundModel, MedianBackground, StaticPlate, _check_frame, _ellipse,
                                         _energy, empty_observation, make_background, resize_to_tracking,
                                         use_floor)
from trackerd.records import FrameSet, Observation, ObservationSet

__all__ = ["DeviceMaps", "DeviceProcessor", "LazyObservations", "device_supported", "load_kernels"]

log = logging.getLogger(__name__)

PARALLEL_COPY_BYTES = 4 << 20      # a frame set at least this large is staged on a thread per camera
_LOAD_LOCK = threading.Lock()
_LOADED: set[str] = set()


def load_kernels(device) -> None:
    """Compile/load the imaging kernels for ``device`` (before any capture and worker thread)."""
    key = str(device)
    with _LOAD_LOCK:
        if key not in _LOADED:
            wp.load_module(K, device=device)
            _LOADED.add(key)


def device_supported(config: ProcessingConfig) -> str | None:
    """None when the device path can run ``config``; else the reason it cannot."""
    if config.background not in ("plate", "median"):
        return f"background {config.background!r} has no device implementation (plate and median have)"
    return None


@dataclass
class DeviceMaps:
    """One frame set's maps on the device (one output slot of a :class:`DeviceProcessor`).

    ``silhouette`` and ``edges`` (C, H, W) uint8 0/1, ``distance`` (C, H, W) float32 in [0, 1],
    ``image`` (C, H, W, 3) uint8 BGR at tracking resolution, ``valid`` (C,) int32; ``ready`` is
    recorded on the processing stream once they are written (None on the CPU device, whose launches
    are synchronous)."""

    slot: int
    silhouette: wp.array
    edges: wp.array
    distance: wp.array
    image: wp.array
    valid: wp.array
    ready: object | None
    device: object
    present: tuple[bool, ...] = ()     # cameras that delivered a usable frame in this set
    seq: int = -1                      # the frame set the slot holds now


class LazyObservations(Sequence):
    """The per-camera :class:`~trackerd.records.Observation` records of one :class:`DeviceMaps`,
    copied to the host on first access (one download for all cameras). Before the slot is released;
    an access after that raises RuntimeError (its maps may already hold a later frame set)."""

    def __init__(self, processor: "DeviceProcessor", maps: DeviceMaps):
        self._proc = processor
        self._maps = maps
        self._seq = maps.seq
        self._obs: list[Observation] | None = None

    def __len__(self) -> int:
        return len(self._maps.present)

    def _load(self) -> list[Observation]:
        if self._obs is None:
            if self._maps.seq != self._seq:
                raise RuntimeError(f"the device maps of frame set {self._seq} were released before they were read")
            self._obs = self._proc.download(self._maps)
        return self._obs

    @property
    def loaded(self) -> bool:
        return self._obs is not None

    def __getitem__(self, i):
        return self._load()[i]

    def __iter__(self):
        return iter(self._load())


@dataclass
class _Work:
    """The scratch buffers of one processing sequence (shared by the slots: one set at a time)."""

    gray: wp.array
    fg: wp.array
    tmp: wp.array
    region: wp.array
    cand: wp.array
    grad: wp.array
    labels: wp.array
    area: wp.array
    flag: wp.array
    g: wp.array
    box: wp.array
    full_box: wp.array
    largest: wp.array
    best: wp.array
    count: wp.array
    fg_count: wp.array
    code: wp.array
    nbox: wp.array


def _offsets(size: int, device) -> wp.array | None:
    k = _ellipse(size)
    if k is None:
        return None
    r = k.shape[0] // 2
    ys, xs = np.nonzero(k)
    return wp.array(np.stack([xs - r, ys - r], axis=1).astype(np.int32), dtype=wp.vec2i, device=device)


class DeviceProcessor:
    """The processing stage on ``device`` for ``n_cameras`` cameras (see the module docstring).

    Args:
        n_cameras: cameras of the rig.
        config: the processing options (``tracking_size`` None needs ``input_sizes``, all equal).
        device: a Warp device name ("cuda:0", "cpu").
        plates: per camera a BGR plate (``background: plate``), or ``backgrounds`` per camera.
        input_sizes: the expected (width, height) of each camera's frames (the calibration's), for the
            staging buffers; a larger frame later grows them (logged). Default: the tracking size.
        slots: output slots that go round (at least 2).
        use_graph: capture one CUDA graph per slot (CUDA only; CPU launches directly).
        floor: a :class:`~trackerd.imaging.floor.FloorCheck` of the rig at tracking resolution (the
            floor test, when ``config.floor_shadows``), or None.
    """

    def __init__(self, n_cameras: int, config: ProcessingConfig | None = None, device: str = "cuda:0", *,
                 plates: list[np.ndarray | None] | None = None,
                 backgrounds: list[BackgroundModel] | None = None,
                 input_sizes: list[tuple[int, int]] | None = None, slots: int = 3, use_graph: bool = True,
                 floor=None):
        from contextlib import nullcontext

        from trackerd.track.engine import device_lock, resolve_device

        self.config = cfg = config if config is not None else ProcessingConfig()
        why = device_supported(cfg)
        if why is not None:
            raise ConfigError(None, "processing.device", "the host path (processing.device: host) for this "
                              "background model", why)
        self.n_cameras = C = int(n_cameras)
        if C < 1:
            raise ConfigError(None, "cameras", "at least one camera", C)
        if backgrounds is None:
            plates = plates if plates is not None else [None] * C
            if len(plates) != C:
                raise ConfigError(None, "processing.plates", f"{C} plates (one per camera)", len(plates))
            backgrounds = [make_background(cfg, p, source=f"camera {c}") for c, p in enumerate(plates)]
        if len(backgrounds) != C:
            raise ConfigError(None, "processing.backgrounds", f"{C} models (one per camera)", len(backgrounds))
        for c, bg in enumerate(backgrounds):
            if not isinstance(bg, (StaticPlate, MedianBackground)):
                raise ConfigError(None, f"processing.backgrounds[{c}]", "a StaticPlate or MedianBackground "
                                  "for the device path", type(bg).__name__)
        self.backgrounds = list(backgrounds)
        if cfg.tracking_size is not None:
            self.width, self.height = (int(v) for v in cfg.tracking_size)
        else:
            sizes = {tuple(s) for s in (input_sizes or [])}
            if len(sizes) != 1:
                raise ConfigError(None, "processing.tracking_size", "a tracking size, or input_sizes all "
                                  "equal, for the device path", sorted(sizes) or None)
            self.width, self.height = sizes.pop()
        sizes = [tuple(int(v) for v in s) for s in (input_sizes or [(self.width, self.height)] * C)]
        if len(sizes) != C:
            raise ConfigError(None, "input_sizes", f"{C} sizes (one per camera)", len(sizes))
        self.device = resolve_device(device)
        self.is_cuda = self.device.is_cuda
        self.stream = wp.Stream(self.device) if self.is_cuda else None
        # the CPU device's launches take turns with the tracker's (trackerd.track.engine.device_lock)
        self._cpu_lock = nullcontext() if self.is_cuda else device_lock(str(self.device))
        self._dl_stream = wp.Stream(self.device) if self.is_cuda else None
        load_kernels(self.device)
        self.reach = int(np.ceil(cfg.distance_max))
        self._open = _offsets(cfg.open_size, self.device)
        self._close = _offsets(cfg.close_size, self.device)
        self._dilate = _offsets(cfg.canny_dilate, self.device) if "canny" in cfg.edge_method else None
        self._cross = _offsets(3, self.device)         # the floor test's core (a 3x3 cross)
        H, W, d = self.height, self.width, self.device
        self.work = _Work(
            gray=wp.zeros((C, H, W), dtype=wp.uint8, device=d), fg=wp.zeros((C, H, W), dtype=wp.uint8, device=d),
            tmp=wp.zeros((C, H, W), dtype=wp.uint8, device=d), region=wp.zeros((C, H, W), dtype=wp.uint8, device=d),
            cand=wp.zeros((C, H, W), dtype=wp.uint8, device=d), grad=wp.zeros((C, H, W), dtype=wp.vec3i, device=d),
            labels=wp.zeros((C, H * W), dtype=wp.int32, device=d), area=wp.zeros((C, H * W), dtype=wp.int32, device=d),
            flag=wp.zeros((C, H * W), dtype=wp.int32, device=d), g=wp.zeros((C, H, W), dtype=wp.int32, device=d),
            box=wp.zeros((C, 4), dtype=wp.int32, device=d),
            full_box=wp.array(np.tile(np.array([[0, 0, W - 1, H - 1]], np.int32), (C, 1)), dtype=wp.int32, device=d),
            largest=wp.zeros(C, dtype=wp.uint64, device=d), best=wp.zeros(C, dtype=wp.uint64, device=d),
            count=wp.zeros(C, dtype=wp.int32, device=d), fg_count=wp.zeros(C, dtype=wp.int32, device=d),
            code=wp.zeros((C, H, W), dtype=wp.uint8, device=d), nbox=wp.zeros((C, 4), dtype=wp.int32, device=d))
        self.floor_index = None
        if use_floor(cfg, floor):
            if (floor.n_cameras, floor.width, floor.height) != (C, W, H):
                raise ConfigError(None, "floor", f"a floor test for {C} cameras at {W}x{H}",
                                  f"{floor.n_cameras} cameras at {floor.width}x{floor.height}")
            self.floor_index = wp.array(floor.index, dtype=wp.int32, device=d)
        self.plate = wp.zeros((C, H, W, 3), dtype=wp.uint8, device=d)
        self.energy = wp.full((C, H, W), 100.0, dtype=float, device=d)
        self.present = wp.zeros(C, dtype=wp.int32, device=d)
        self.h_present = wp.zeros(C, dtype=wp.int32, device="cpu", pinned=self.is_cuda)
        self.in_size = wp.zeros(C, dtype=wp.vec2i, device=d)
        self.h_in_size = wp.zeros(C, dtype=wp.vec2i, device="cpu", pinned=self.is_cuda)
        self._alloc_frames(max(w for w, _ in sizes), max(h for _, h in sizes))
        n = max(2, int(slots))
        self.slots = [DeviceMaps(slot=i, silhouette=wp.zeros((C, H, W), dtype=wp.uint8, device=d),
                                 edges=wp.zeros((C, H, W), dtype=wp.uint8, device=d),
                                 distance=wp.ones((C, H, W), dtype=float, device=d),
                                 image=wp.zeros((C, H, W, 3), dtype=wp.uint8, device=d),
                                 valid=wp.zeros(C, dtype=wp.int32, device=d),
                                 ready=wp.Event(d) if self.is_cuda else None, device=d,
                                 present=(False,) * C)
                      for i in range(n)]
        self._free = list(range(n))
        self._cond = threading.Condition(threading.Lock())
        self._dl_lock = threading.Lock()
        self._uploaded = wp.Event(d) if self.is_cuda else None
        self._upload_pending = False
        self.errors = 0
        self._dl: list | None = None         # pinned host buffers of download(), made on first use
        self._copy_pool = None               # staging threads (large frames), made on first use
        if self.is_cuda:
            # every allocation above, with its fill, is queued on the device's current stream: this
            # stream's work (the plates' upload first) must come after it
            self.stream.wait_stream(self.device.stream)
        self._plate_ready = [False] * C
        for c in range(C):
            self._upload_plate(c)
        self.graphs: list | None = None
        if use_graph and self.is_cuda:
            try:
                graphs = []
                for s in self.slots:
                    with wp.ScopedCapture(device=d, stream=self.stream) as cap:
                        self._sequence(s)
                    graphs.append(cap.graph)
                self.graphs = graphs
            except Exception as e:      # direct launches do the same work, with more host time
                log.warning("image processing on %s: graph capture failed (%s); launching kernels directly", d, e)
        log.info("image processing on %s: %d cameras at %dx%d, %s", d, C, W, H,
                 "one CUDA graph per slot" if self.graphs else "direct launches")

    # ------------------------------------------------------------------ buffers
    def _alloc_frames(self, width: int, height: int) -> None:
        C, d = self.n_cameras, self.device
        self.cap_w, self.cap_h = int(width), int(height)
        self.frames = wp.zeros((C, self.cap_h, self.cap_w, 3), dtype=wp.uint8, device=d)
        self.h_frames = wp.zeros((C, self.cap_h, self.cap_w, 3), dtype=wp.uint8, device="cpu", pinned=self.is_cuda)
        self._h_frames_np = self.h_frames.numpy()
        if self.is_cuda and getattr(self, "stream", None) is not None:
            self.stream.wait_stream(self.device.stream)      # the new buffer's zero fill first

    def _upload_plate(self, c: int) -> None:
        bg = self.backgrounds[c]
        plate = bg if isinstance(bg, StaticPlate) else bg.plate
        if plate is None:
            return
        small = np.ascontiguousarray(resize_to_tracking(plate.plate, (self.width, self.height)))
        energy = _energy(small.astype(np.float32))
        d, s = self.device, self.stream
        wp.copy(self.plate, wp.array(small[None], dtype=wp.uint8, device="cpu"), dest_offset=c * small.size,
                count=small.size, stream=s)
        wp.copy(self.energy, wp.array(energy[None], dtype=float, device="cpu"), dest_offset=c * energy.size,
                count=energy.size, stream=s)
        if s is not None:
            wp.synchronize_stream(s)       # the temporary host arrays above must outlive the copies
        self._plate_ready[c] = True

    # ------------------------------------------------------------------ the sequence
    def _launch(self, kernel, dim, inputs):
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, stream=self.stream)

    def _uf(self, mask, want: int, box, conn8: int, with_area: int = 1) -> None:
        w, C, H, W = self.work, self.n_cameras, self.height, self.width
        self._launch(K.uf_init, (C, H, W), [mask, want, box, w.labels, w.area, w.flag])
        self._launch(K.uf_merge, (C, H, W), [w.labels, H, W, conn8])
        self._launch(K.uf_compress, (C, H * W), [w.labels, with_area, w.area])

    def _sequence(self, slot: DeviceMaps) -> None:
        """Every kernel of one frame set, in order, writing into ``slot`` (recorded once per slot)."""
        cfg, w, C, H, W = self.config, self.work, self.n_cameras, self.height, self.width
        px = (C, H, W)
        self._launch(K.resize_frames, px, [self.frames, self.in_size, slot.image, w.gray])
        self._launch(K.plate_foreground, px, [slot.image, self.plate, self.energy, float(cfg.threshold),
                                              int(cfg.shadow_suppression), float(cfg.shadow_brightness_min),
                                              float(cfg.shadow_brightness_max), float(cfg.shadow_chroma_max ** 2),
                                              w.fg, w.code])
        if self.floor_index is not None:
            self._launch(K.floor_restore, px, [w.code, self.floor_index, self.present, w.region])
            self._launch(K.morph, px, [w.region, self._cross, 0, w.tmp])      # the cores
            self._uf(w.region, 1, w.full_box, 1, with_area=0)
            self._launch(K.core_roots, px, [w.labels, w.tmp, w.flag])
            self._launch(K.rest_apply, px, [w.labels, w.flag, w.fg])
        if self._open is not None:
            self._launch(K.morph, px, [w.fg, self._open, 0, w.tmp])
            self._launch(K.morph, px, [w.tmp, self._open, 1, w.fg])
        if self._close is not None:
            self._launch(K.morph, px, [w.fg, self._close, 1, w.tmp])
            self._launch(K.morph, px, [w.tmp, self._close, 0, w.fg])
        # connected components (8-connected) and the selection
        self._launch(K.reset_cameras, C, [w.box, W, H, w.largest, w.best, w.count, w.fg_count, w.nbox])
        self._uf(w.fg, 1, w.full_box, 1)
        self._launch(K.comp_largest, (C, H * W), [w.labels, w.area, w.largest])
        kf = wp.float64(cfg.keep_fraction)
        if cfg.max_components == 0:
            self._launch(K.comp_keep_all, (C, H * W), [w.labels, w.area, w.largest, int(cfg.min_component_area),
                                                        kf, w.flag])
        else:
            for _ in range(cfg.max_components):
                self._launch(K.comp_round, (C, H * W), [w.labels, w.area, w.largest, int(cfg.min_component_area),
                                                         kf, w.flag, w.best])
                self._launch(K.comp_mark, C, [w.best, w.flag])
        if cfg.near_fraction > 0:
            self._launch(K.comp_largest_box, (C, H * W), [w.labels, w.largest, W, w.nbox])
            self._launch(K.comp_near, (C, H * W), [w.labels, w.area, w.nbox, W, wp.float64(cfg.near_fraction),
                                                    int(cfg.min_component_area), w.flag])
        self._launch(K.comp_apply, px, [w.labels, w.flag, slot.silhouette, w.box, w.count])
        if cfg.fill_holes_max > 0:
            self._uf(slot.silhouette, 0, w.box, 0)
            self._launch(K.hole_flags, px, [w.labels, w.box, W, w.flag])
            self._launch(K.hole_fill, px, [w.labels, w.area, w.flag, w.count, wp.float64(cfg.fill_holes_max),
                                           slot.silhouette])
        # edges
        canny = "canny" in cfg.edge_method
        if cfg.edge_method != "canny":
            self._launch(K.boundary, px, [slot.silhouette, slot.edges])
        if canny:
            lo, hi = sorted((int(np.floor(cfg.canny_low)), int(np.floor(cfg.canny_high))))
            self._launch(K.sobel, px, [w.gray, w.grad])
            self._launch(K.canny_nms, px, [w.grad, lo, hi, w.cand])
            self._uf(w.cand, 2, w.full_box, 1, with_area=0)     # hysteresis: components, no areas
            self._launch(K.strong_roots, px, [w.labels, w.cand, w.flag])
            region = slot.silhouette
            if self._dilate is not None:
                self._launch(K.morph, px, [slot.silhouette, self._dilate, 1, w.region])
                region = w.region
            self._launch(K.combine_edges, px, [w.labels, w.flag, region, int(cfg.edge_method != "canny"),
                                               slot.edges])
        # distance map and validity
        self._launch(K.edt_columns, px, [slot.edges, self.reach, w.g])
        self._launch(K.edt_rows, px, [w.g, self.reach, float(1.0 / cfg.distance_max), slot.distance])
        if cfg.min_foreground_px > 0:
            self._launch(K.count_mask, px, [slot.silhouette, w.fg_count])
        self._launch(K.camera_valid, C, [self.present, w.fg_count, int(cfg.min_foreground_px), slot.valid])

    # ------------------------------------------------------------------ slots
    def acquire(self, timeout: float | None = None, stop: threading.Event | None = None) -> DeviceMaps | None:
        """A free output slot (waits for one; None on timeout or when ``stop`` is set)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._free:
                if stop is not None and stop.is_set():
                    return None
                rem = 0.05 if deadline is None else min(0.05, deadline - time.monotonic())
                if rem <= 0:
                    return None
                self._cond.wait(rem)
            return self.slots[self._free.pop(0)]

    def release(self, maps: DeviceMaps | None) -> None:
        """The slot's frame set is done with (estimated, or dropped by a hand-over); idempotent."""
        if maps is None:
            return
        with self._cond:
            if maps.slot not in self._free:
                maps.seq = -1
                self._free.append(maps.slot)
                self._cond.notify_all()

    @property
    def free_slots(self) -> int:
        with self._cond:
            return len(self._free)

    # ------------------------------------------------------------------ per frame set
    def _check(self, c: int, image) -> np.ndarray | None:
        """Camera c's frame as BGR, or None while its model has no plate yet (median collection)."""
        frame = _check_frame(image)
        bg = self.backgrounds[c]
        if isinstance(bg, StaticPlate):
            bg.check_frame_size(frame)
        elif not self._plate_ready[c]:
            bg.segment(np.ascontiguousarray(resize_to_tracking(frame, (self.width, self.height))), self.config)
            if bg.plate is None:
                return None
            self._upload_plate(c)
        return frame

    def _copy_in(self, c: int, frame: np.ndarray) -> None:
        h, w = frame.shape[:2]
        self._h_frames_np[c, :h, :w] = frame
        self.h_in_size.numpy()[c] = (w, h)

    def _stage(self, frames: dict[int, np.ndarray]) -> None:
        """The frames into the staging buffer (grown first if one is larger; large frames copied on
        a thread per camera: numpy releases the GIL)."""
        w = max((f.shape[1] for f in frames.values()), default=0)
        h = max((f.shape[0] for f in frames.values()), default=0)
        if w > self.cap_w or h > self.cap_h:
            log.warning("a %dx%d frame is larger than the device buffers (%dx%d): growing them; frames are "
                        "processed without the captured graphs from now on", w, h, self.cap_w, self.cap_h)
            self._alloc_frames(max(w, self.cap_w), max(h, self.cap_h))
            self.graphs = None
        if len(frames) > 1 and sum(f.nbytes for f in frames.values()) >= PARALLEL_COPY_BYTES:
            if self._copy_pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._copy_pool = ThreadPoolExecutor(max_workers=min(self.n_cameras, os.cpu_count() or 1),
                                                     thread_name_prefix="stage")
            list(self._copy_pool.map(lambda cf: self._copy_in(*cf), frames.items()))
        else:
            for c, f in frames.items():
                self._copy_in(c, f)

    def process(self, frameset: FrameSet, stop: threading.Event | None = None) -> ObservationSet | None:
        """Submit ``frameset``'s processing (asynchronous on CUDA) into a free slot; the returned set's
        ``maps`` are complete once ``maps.ready`` has fired. None when ``stop`` was set while waiting
        for a slot."""
        t0 = time.perf_counter()
        n = len(frameset.images)
        if n != self.n_cameras:
            raise InputError(None, "frameset.images", f"{self.n_cameras} cameras", n)
        slot = self.acquire(stop=stop)
        if slot is None:
            return None
        try:
            if self._upload_pending:       # the previous set's staging copy must be done before rewriting it
                wp.synchronize_event(self._uploaded)
                self._upload_pending = False
            present = np.zeros(n, np.int32)
            frames: dict[int, np.ndarray] = {}
            for c, (im, ok) in enumerate(zip(frameset.images, frameset.valid)):
                if not ok or im is None:
                    continue
                try:
                    f = self._check(c, im)
                except Exception:
                    self.errors += 1
                    log.error("processing camera %d of frame set %d failed", c, frameset.seq, exc_info=True)
                    continue
                if f is not None:
                    frames[c] = f
                    present[c] = 1
            self._stage(frames)
            self.h_present.numpy()[:] = present
            t1 = time.perf_counter()
            with self._cpu_lock:
                self._submit(slot)
        except BaseException:
            self.release(slot)
            raise
        slot.present = tuple(bool(v) for v in present)
        slot.seq = frameset.seq
        obs = ObservationSet(seq=frameset.seq, index=frameset.index, observations=LazyObservations(self, slot),
                             frameset=frameset, maps=slot)
        frameset.timings["processing.stage"] = (t1 - t0) * 1e3
        frameset.timings["processing"] = (time.perf_counter() - t0) * 1e3
        return obs

    def _submit(self, slot: DeviceMaps) -> None:
        s = self.stream
        wp.copy(self.frames, self.h_frames, stream=s)
        wp.copy(self.in_size, self.h_in_size, stream=s)
        wp.copy(self.present, self.h_present, stream=s)
        if s is not None:
            s.record_event(self._uploaded)
            self._upload_pending = True
        if self.graphs is not None:
            wp.capture_launch(self.graphs[slot.slot], stream=s)
        else:
            self._sequence(slot)
        if s is not None:
            s.record_event(slot.ready)

    def wait(self, maps: DeviceMaps) -> None:
        """Block until ``maps`` are written (benchmarks; the engine waits on the device instead)."""
        if maps.ready is not None:
            wp.synchronize_event(maps.ready)

    def download(self, maps: DeviceMaps) -> list[Observation]:
        """Host copies of the maps (one Observation per camera; invalid cameras get empty maps)."""
        arrays = (maps.silhouette, maps.edges, maps.distance, maps.image, maps.valid)
        with self._dl_lock:
            if maps.ready is not None:
                if self._dl is None:
                    self._dl = [wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=True) for a in arrays]
                self._dl_stream.wait_event(maps.ready)
                for h, a in zip(self._dl, arrays):
                    wp.copy(h, a, stream=self._dl_stream)
                wp.synchronize_stream(self._dl_stream)
                sil, edges, dist, image, valid = (h.numpy().copy() for h in self._dl)
            else:
                sil, edges, dist, image, valid = (a.numpy().copy() for a in arrays)
        out = []
        for c in range(self.n_cameras):
            if valid[c]:
                out.append(Observation(silhouette=sil[c], edges=edges[c], distance=dist[c], valid=True,
                                       image=image[c]))
            elif maps.present[c]:     # a frame, but too few silhouette pixels (min_foreground_px)
                out.append(Observation(silhouette=sil[c], edges=edges[c], distance=dist[c], valid=False,
                                       image=image[c]))
            else:
                out.append(empty_observation((self.height, self.width)))
        return out

    def process_host(self, frameset: FrameSet) -> ObservationSet:
        """:meth:`process`, then the host copies, and the slot released (tests, tools)."""
        obs = self.process(frameset)
        try:
            observations = list(obs.observations)
        finally:
            self.release(obs.maps)
        return ObservationSet(seq=obs.seq, index=obs.index, observations=observations, frameset=frameset)

    def close(self) -> None:
        """Wait for the submitted work; stop the staging threads."""
        if self.stream is not None:
            wp.synchronize_stream(self.stream)
        if self._copy_pool is not None:
            self._copy_pool.shutdown(wait=True)
            self._copy_pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
