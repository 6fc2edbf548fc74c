"""Image processing: camera frames -> silhouettes, edges and edge distance maps (the tracker's inputs).

Per camera and frame:

1. **resize** the BGR frame to the tracking resolution with ``INTER_AREA`` (before anything else:
   segmentation at 480x270 costs a quarter of 960x540 and the area filter averages sensor noise);
2. **segment** against a per-camera background model:

   * :class:`StaticPlate` -- an empty-scene image. A pixel is a foreground *candidate* when its largest
     per-channel absolute difference to the plate exceeds ``threshold``. Candidates that are merely
     *shadow* are then removed with the Horprasert et al. (1999) decomposition of the colour ``I``
     against the plate colour ``E``: brightness distortion ``alpha = I.E / E.E`` and normalised
     chromaticity distortion ``cd = |I - alpha E| / |E|``. A shadow is darker than the plate
     (``shadow_brightness_min <= alpha <= shadow_brightness_max``) with the same chroma
     (``cd <= shadow_chroma_max``). Deterministic, and a still subject never fades.
   * :class:`MedianBackground` -- collects the first ``n_frames`` frames, takes their per-pixel median
     as the plate, then behaves as a :class:`StaticPlate` (works when the subject moves during them).
   * :class:`AdaptiveBackground` -- OpenCV MOG2 or KNN with ``detectShadows``. It learns at OpenCV's
     automatic rate for ``warmup_frames`` frames and then at ``learning_rate`` (default **0**: the
     model is frozen, so a subject standing still is not absorbed into the background; the price is
     that slow lighting changes are not followed either -- set a small rate such as 1e-4 to trade
     one for the other). Shadow pixels (value 127) are dropped when shadow suppression is on.

   While a model warms up (median collection, MOG2/KNN warm-up) the observation is ``valid=False``.
3. **clean** the mask: morphological open (removes speckle), close (bridges small gaps), keep the
   largest connected component(s) (all components of at least ``keep_fraction`` of the largest and
   ``min_component_area`` pixels, at most ``max_components``), fill holes up to ``fill_holes_max``
   of the silhouette area (small holes are segmentation misses; large ones, such as the gap between
   an arm on the hip and the torso, are real background and are kept);
4. **edges** -- the silhouette's own boundary (mask pixels with a background 4-neighbour), which is
   what the tracker's edge term compares the model outline against; plus ``cv2.Canny`` edges of
   the frame inside a dilated silhouette (``edge_method="silhouette+canny"``, the default, which the
   tracker's inner edges need), or only the boundary (``"silhouette"``), or only Canny (``"canny"``);
5. **distance map** -- ``cv2.distanceTransform`` (L2, mask 3) of the non-edge pixels, divided by
   ``distance_max`` pixels and clipped to [0, 1], float32: 0 on edges, 1 at ``distance_max`` or beyond.

:func:`build_observation` does this for one frame; :class:`ProcessingPool` does it for all cameras of
a :class:`~trackerd.records.FrameSet` on a thread pool (every cv2 call releases the GIL).
"""
from __future__ import annotations

import abc
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from trackerd.errors import ConfigError, InputError
from trackerd.imaging.config import BACKGROUND_METHODS, EDGE_METHODS, ProcessingConfig
from trackerd.records import FrameSet, Observation, ObservationSet

__all__ = [
    "BACKGROUND_METHODS", "EDGE_METHODS", "ProcessingConfig", "BackgroundModel", "StaticPlate",
    "MedianBackground", "AdaptiveBackground", "make_background", "resize_to_tracking",
    "foreground_from_plate", "clean_mask", "silhouette_edges", "distance_map", "build_observation",
    "build_observations", "segment_frame", "observation_from_mask",
    "empty_observation", "ProcessingPool",
]

log = logging.getLogger(__name__)

STAGES = ("resize", "segment", "clean", "edges", "distance")


# --------------------------------------------------------------------------- helpers

def _ellipse(size: int) -> np.ndarray | None:
    return None if size <= 1 else cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
_SUM3 = np.ones((1, 3), np.float32)     # cv2.transform kernel: sum of the three channels


def _check_frame(frame, where="frame") -> np.ndarray:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        raise InputError(None, where, "a uint8 numpy image",
                         type(frame).__name__ if not isinstance(frame, np.ndarray) else frame.dtype)
    if frame.ndim == 2:
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    if frame.ndim != 3 or frame.shape[2] not in (3, 4):
        raise InputError(None, where, "an HxW, HxWx3 (BGR) or HxWx4 image", frame.shape)
    if frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    return frame


def resize_to_tracking(frame: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """Resize to (width, height): INTER_AREA when shrinking, INTER_LINEAR when enlarging."""
    if size is None or (frame.shape[1], frame.shape[0]) == tuple(size):
        return frame
    shrink = size[0] <= frame.shape[1] and size[1] <= frame.shape[0]
    return cv2.resize(frame, tuple(size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def foreground_from_plate(small: np.ndarray, plate: np.ndarray, cfg: ProcessingConfig,
                          plate_energy: np.ndarray | None = None, parts: bool = False):
    """Raw foreground mask (uint8 0/255) of ``small`` against ``plate`` (both BGR, same size).

    ``plate_energy`` (E.E per pixel, float32) can be passed precomputed; see the module docstring
    for the shadow test. With ``parts``: (mask, shadow, quiet), ``shadow`` the candidates the shadow
    test removed and ``quiet`` the pixels within half the threshold of the plate (both 0/255; the
    floor test's inputs, :mod:`trackerd.imaging.floor`).
    """
    d = cv2.absdiff(small, plate)
    b, g, r = cv2.split(d)
    dmax = cv2.max(cv2.max(b, g), r)
    _, cand = cv2.threshold(dmax, cfg.threshold, 255, cv2.THRESH_BINARY)
    shadow_full = np.zeros_like(cand) if parts else None
    if cfg.shadow_suppression:
        # The shadow test only matters where there are candidates: work on their bounding box.
        x, y, w, h = cv2.boundingRect(cand)
        if w > 0 and h > 0:
            I = small[y:y + h, x:x + w].astype(np.float32)
            E = plate[y:y + h, x:x + w].astype(np.float32)
            EE = (plate_energy if plate_energy is not None else _energy(plate.astype(np.float32)))[y:y + h, x:x + w]
            IE = cv2.transform(cv2.multiply(I, E), _SUM3)
            II = cv2.transform(cv2.multiply(I, I), _SUM3)
            alpha = cv2.divide(IE, EE)
            # |I - alpha E|^2 / |E|^2 = I.I / E.E - alpha^2
            cd2 = cv2.subtract(cv2.divide(II, EE), cv2.multiply(alpha, alpha))
            shadow = cv2.inRange(alpha, cfg.shadow_brightness_min, cfg.shadow_brightness_max)
            chroma_ok = cv2.compare(cd2, cfg.shadow_chroma_max ** 2, cv2.CMP_LE)
            shadow = cv2.bitwise_and(shadow, chroma_ok)
            roi = cand[y:y + h, x:x + w]
            if parts:
                cv2.bitwise_and(roi, shadow, dst=shadow_full[y:y + h, x:x + w])
            cv2.bitwise_and(roi, cv2.bitwise_not(shadow), dst=roi)
    if not parts:
        return cand
    _, quiet = cv2.threshold(dmax, 0.5 * cfg.threshold, 255, cv2.THRESH_BINARY_INV)
    return cand, shadow_full, quiet


def _energy(E: np.ndarray) -> np.ndarray:
    # E.E per pixel; the floor keeps alpha and cd finite on black plate pixels (~ a grey of 6/255).
    return cv2.max(cv2.transform(cv2.multiply(E, E), _SUM3), 100.0)


def clean_mask(mask: np.ndarray, cfg: ProcessingConfig) -> np.ndarray:
    """Open, close, keep the largest component(s), fill small holes. ``mask`` 0/255 -> uint8 0/1."""
    k = _ellipse(cfg.open_size)
    if k is not None:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
    k = _ellipse(cfg.close_size)
    if k is not None:
        mask = _close_roi(mask, k)
    # every foreground pixel lies inside the bounding box: label that box only (the labelling of
    # the whole frame costs ~10x more when the subject fills a small part of it)
    bx, by, bw, bh = cv2.boundingRect(mask)
    if bw == 0 or bh == 0:
        return np.zeros(mask.shape, np.uint8)
    full = mask
    mask = np.ascontiguousarray(full[by:by + bh, bx:bx + bw])
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return np.zeros(full.shape, np.uint8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-areas, kind="stable")
    largest = int(areas[order[0]])
    keep = [int(i) + 1 for i in order
            if areas[i] >= cfg.min_component_area and areas[i] >= cfg.keep_fraction * largest]
    if cfg.max_components > 0:
        keep = keep[:cfg.max_components]
    if not keep:
        return np.zeros(full.shape, np.uint8)
    if cfg.near_fraction > 0:
        keep = _with_near(keep, labels, stats, int(order[0]) + 1, cfg)
    if len(keep) == n - 1:
        box = cv2.compare(labels, 0, cv2.CMP_GT) // 255
    elif len(keep) == 1:
        box = cv2.compare(labels, keep[0], cv2.CMP_EQ) // 255
    else:
        lut = np.zeros(n, np.uint8)
        lut[keep] = 1
        box = lut[labels]
    sil = np.zeros(full.shape, np.uint8)
    sil[by:by + bh, bx:bx + bw] = box
    if cfg.fill_holes_max > 0:
        sil = _fill_holes(sil, cfg.fill_holes_max)
    return sil


def _with_near(keep: list[int], labels: np.ndarray, stats: np.ndarray, largest: int,
               cfg: ProcessingConfig) -> list[int]:
    """``keep`` and every component of at least ``min_component_area`` pixels with a pixel inside
    the bounding box of component ``largest`` grown by ``near_fraction`` of its height."""
    x, y, w, h = (int(v) for v in stats[largest, :4])
    g = int(cfg.near_fraction * h)
    H, W = labels.shape
    x0, y0, x1, y1 = max(x - g, 0), max(y - g, 0), min(x + w + g, W), min(y + h + g, H)
    near = np.unique(labels[y0:y1, x0:x1])
    near = [int(j) for j in near if j > 0 and stats[j, cv2.CC_STAT_AREA] >= cfg.min_component_area]
    return sorted(set(keep) | set(near))


def _pad_rect(x: int, y: int, w: int, h: int, pad: int, shape) -> tuple[int, int, int, int]:
    """The rectangle grown by ``pad`` pixels on every side, clipped to an image of ``shape``."""
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + w + pad, shape[1]), min(y + h + pad, shape[0])
    return x0, y0, x1, y1


def _close_roi(mask: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Morphological closing, computed only on the foreground's bounding box grown by twice the
    kernel radius (+1): the same result as closing the whole image (dilation cannot reach further
    than one radius from a foreground pixel, and the erosion that follows reads at most one radius
    further), at a fraction of the cost when the subject fills a small part of the frame."""
    x, y, w, h = cv2.boundingRect(mask)
    if w == 0 or h == 0:
        return mask
    r = max(kernel.shape) // 2
    x0, y0, x1, y1 = _pad_rect(x, y, w, h, 2 * r + 1, mask.shape)
    if (x1 - x0) * (y1 - y0) >= 0.8 * mask.size:
        return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    out = np.zeros_like(mask)
    out[y0:y1, x0:x1] = cv2.morphologyEx(np.ascontiguousarray(mask[y0:y1, x0:x1]), cv2.MORPH_CLOSE, kernel)
    return out


def _fill_holes(sil: np.ndarray, max_fraction: float) -> np.ndarray:
    """Fill background regions enclosed by the silhouette whose area <= max_fraction * silhouette."""
    x, y, w, h = cv2.boundingRect(sil)
    if w == 0 or h == 0:
        return sil
    # Holes lie inside the silhouette's bounding box; a 1-pixel background frame around it joins
    # everything outside into one component that touches the border.
    roi = cv2.copyMakeBorder(sil[y:y + h, x:x + w], 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    inv = cv2.compare(roi, 0, cv2.CMP_EQ)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    if n <= 2:
        return sil
    outside = int(labels[0, 0])
    limit = max_fraction * float(cv2.countNonZero(roi))
    holes = np.zeros(n, bool)
    holes[1:] = stats[1:, cv2.CC_STAT_AREA] <= limit
    holes[outside] = False
    if not holes.any():
        return sil
    lut = holes.astype(np.uint8)
    out = sil.copy()
    cv2.bitwise_or(out[y:y + h, x:x + w], lut[labels[1:-1, 1:-1]], dst=out[y:y + h, x:x + w])
    return out


def silhouette_edges(sil: np.ndarray) -> np.ndarray:
    """Boundary pixels of a 0/1 mask: mask pixels with at least one background 4-neighbour (uint8 0/1).

    Pixels on the image border count as having background outside the image.
    """
    eroded = cv2.erode(sil, _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return cv2.subtract(sil, eroded)


def distance_map(edges: np.ndarray, distance_max: float) -> np.ndarray:
    """Distance to the nearest edge pixel / ``distance_max``, clipped to [0, 1], float32 (1 everywhere without edges)."""
    if not edges.any():
        return np.ones(edges.shape, np.float32)
    # Only pixels within distance_max of an edge get a value below 1, and they lie inside the edges'
    # bounding box grown by distance_max (+1): the transform runs on that box alone. Inside it the
    # result is the whole image's: the 3x3 chamfer distance between two pixels is realised by a path
    # that stays inside their bounding box, which the grown box contains.
    x, y, w, h = cv2.boundingRect(edges)
    x0, y0, x1, y1 = _pad_rect(x, y, w, h, int(np.ceil(distance_max)) + 1, edges.shape)
    out = np.ones(edges.shape, np.float32)
    # distanceTransform measures the distance to the nearest ZERO pixel: edges must be the zeros.
    non_edge = cv2.compare(edges[y0:y1, x0:x1], 0, cv2.CMP_EQ)
    dt = cv2.distanceTransform(non_edge, cv2.DIST_L2, 3)
    cv2.multiply(dt, 1.0 / float(distance_max), dst=dt)
    cv2.min(dt, 1.0, dst=dt)
    out[y0:y1, x0:x1] = dt
    return out


# --------------------------------------------------------------------------- background models

class BackgroundModel(abc.ABC):
    """A per-camera background model. Not thread-safe: one per camera, one frame at a time.

    ``segment(small)`` takes a frame already at tracking resolution and returns the raw foreground
    mask (uint8 0/255), or None while the model is still warming up.
    """

    @abc.abstractmethod
    def segment(self, small: np.ndarray, cfg: ProcessingConfig) -> np.ndarray | None:
        """Implemented by each subclass."""

    def segment_parts(self, small: np.ndarray, cfg: ProcessingConfig):
        """(mask, shadow, quiet) for the floor test (:mod:`trackerd.imaging.floor`); a model without
        a plate test gives (mask, None, None)."""
        return self.segment(small, cfg), None, None

    @property
    def ready(self) -> bool:
        return True


class StaticPlate(BackgroundModel):
    """A fixed empty-scene image (full or tracking resolution); resized once per tracking size."""

    def __init__(self, plate_bgr: np.ndarray, source=None):
        self.source = source
        self.plate = _check_frame(plate_bgr, "background plate")
        self._cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def _at(self, size: tuple[int, int]):
        hit = self._cache.get(size)
        if hit is None:
            p = resize_to_tracking(self.plate, size)
            hit = (np.ascontiguousarray(p), _energy(p.astype(np.float32)))
            self._cache[size] = hit
        return hit

    def check_frame_size(self, frame: np.ndarray):
        """A frame of another size than a full-resolution plate means the wrong plate (or camera)."""
        ph, pw = self.plate.shape[:2]
        fh, fw = frame.shape[:2]
        if (ph, pw) != (fh, fw) and abs(pw / ph - fw / fh) > 0.01:
            raise InputError(self.source, "background plate",
                             f"an image with the frame's aspect ratio ({fw}x{fh})", f"{pw}x{ph}")

    def segment(self, small, cfg):
        plate, energy = self._at((small.shape[1], small.shape[0]))
        return foreground_from_plate(small, plate, cfg, energy)

    def segment_parts(self, small, cfg):
        plate, energy = self._at((small.shape[1], small.shape[0]))
        return foreground_from_plate(small, plate, cfg, energy, parts=True)


class MedianBackground(BackgroundModel):
    """Per-pixel median of the first ``n_frames`` frames becomes a :class:`StaticPlate`."""

    def __init__(self, n_frames: int = 30):
        if int(n_frames) < 1:
            raise ConfigError(None, "imaging.median_frames", "an integer >= 1", n_frames)
        self.n_frames = int(n_frames)
        self._frames: list[np.ndarray] = []
        self.plate: StaticPlate | None = None

    @property
    def ready(self) -> bool:
        return self.plate is not None

    def _learn(self, small) -> bool:
        if self.plate is None:
            if self._frames and self._frames[0].shape != small.shape:
                self._frames.clear()
            self._frames.append(small.copy())
            if len(self._frames) < self.n_frames:
                return False
            stack = np.stack(self._frames)
            self._frames = []
            self.plate = StaticPlate(np.median(stack, axis=0).round().astype(np.uint8))
        return True

    def segment(self, small, cfg):
        return self.plate.segment(small, cfg) if self._learn(small) else None

    def segment_parts(self, small, cfg):
        return self.plate.segment_parts(small, cfg) if self._learn(small) else (None, None, None)


class AdaptiveBackground(BackgroundModel):
    """OpenCV MOG2 or KNN; learns during ``warmup_frames`` then at ``learning_rate`` (0: frozen)."""

    def __init__(self, method: str = "mog2", *, history: int = 500, var_threshold: float = 16.0,
                 dist2_threshold: float = 400.0, detect_shadows: bool = True,
                 warmup_frames: int = 30, learning_rate: float = 0.0):
        if method == "mog2":
            self.sub = cv2.createBackgroundSubtractorMOG2(history=int(history),
                                                          varThreshold=float(var_threshold),
                                                          detectShadows=bool(detect_shadows))
        elif method == "knn":
            self.sub = cv2.createBackgroundSubtractorKNN(history=int(history),
                                                         dist2Threshold=float(dist2_threshold),
                                                         detectShadows=bool(detect_shadows))
        else:
            raise ConfigError(None, "imaging.background", "mog2 or knn for an adaptive model", method)
        self.method = method
        self.warmup_frames = int(warmup_frames)
        self.learning_rate = float(learning_rate)
        self.frames_seen = 0

    @property
    def ready(self) -> bool:
        return self.frames_seen > self.warmup_frames

    def segment(self, small, cfg):
        self.frames_seen += 1
        if self.frames_seen <= self.warmup_frames:
            self.sub.apply(small, learningRate=-1)
            return None
        fg = self.sub.apply(small, learningRate=self.learning_rate)
        # 255 = foreground, 127 = shadow (when detectShadows), 0 = background
        cut = 200 if cfg.shadow_suppression else 100
        _, fg = cv2.threshold(fg, cut, 255, cv2.THRESH_BINARY)
        return fg


def make_background(cfg: ProcessingConfig, plate: np.ndarray | None = None, source=None) -> BackgroundModel:
    """The background model ``cfg.background`` asks for (``plate`` is required for "plate")."""
    if cfg.background == "plate":
        if plate is None:
            raise ConfigError(source, "imaging.background",
                              "a background plate image for background: plate (or median/mog2/knn)", None)
        return StaticPlate(plate, source=source)
    if cfg.background == "median":
        return MedianBackground(cfg.median_frames)
    return AdaptiveBackground(cfg.background, history=cfg.adaptive_history,
                              var_threshold=cfg.mog2_var_threshold,
                              dist2_threshold=cfg.knn_dist2_threshold,
                              detect_shadows=cfg.shadow_suppression,
                              warmup_frames=cfg.warmup_frames, learning_rate=cfg.learning_rate)


# --------------------------------------------------------------------------- observations

def empty_observation(shape: tuple[int, int]) -> Observation:
    """An invalid observation (missing camera or warming model): zero maps of the given (h, w)."""
    h, w = shape
    return Observation(silhouette=np.zeros((h, w), np.uint8), edges=np.zeros((h, w), np.uint8),
                       distance=np.zeros((h, w), np.float32), valid=False)


def build_observation(frame_bgr: np.ndarray, background, config: ProcessingConfig | None = None,
                      times: dict | None = None) -> Observation:
    """Silhouette, edges and normalised distance map of one frame at tracking resolution.

    Args:
        frame_bgr: HxWx3 uint8 BGR frame (any resolution; grey or BGRA are converted).
        background: a :class:`BackgroundModel` (kept across frames by the caller), or a plate image
            (numpy BGR) used as a :class:`StaticPlate`.
        config: the options; defaults to ``ProcessingConfig()``.
        times: if given, per-stage milliseconds are written into it (keys :data:`STAGES`).

    Returns:
        An :class:`~trackerd.records.Observation`; ``valid=False`` while the model warms up or when the
        silhouette has fewer than ``config.min_foreground_px`` pixels.
    """
    cfg = config if config is not None else ProcessingConfig()
    small, raw, _, _ = segment_frame(frame_bgr, background, cfg, times)
    return observation_from_mask(small, raw, cfg, times)


def segment_frame(frame_bgr: np.ndarray, background, cfg: ProcessingConfig, times: dict | None = None,
                  parts: bool = False):
    """Steps 1-2 of :func:`build_observation`: (frame at tracking resolution, raw mask 0/255 or None
    while the model warms up, shadow, quiet); with ``parts`` the last two are the floor test's inputs
    (:meth:`BackgroundModel.segment_parts`), else None."""
    frame = _check_frame(frame_bgr)
    if isinstance(background, np.ndarray):
        background = StaticPlate(background)
    if not isinstance(background, BackgroundModel):
        raise InputError(None, "background", "a BackgroundModel or a BGR plate image",
                         type(background).__name__)
    if isinstance(background, StaticPlate):
        background.check_frame_size(frame)
    clock = time.perf_counter
    t0 = clock()
    small = np.ascontiguousarray(resize_to_tracking(frame, cfg.tracking_size))
    t1 = clock()
    if parts:
        raw, shadow, quiet = background.segment_parts(small, cfg)
    else:
        raw, shadow, quiet = background.segment(small, cfg), None, None
    t2 = clock()
    if times is not None:
        times.update(resize=(t1 - t0) * 1e3, segment=(t2 - t1) * 1e3)
    return small, raw, shadow, quiet


def build_observations(images, backgrounds, config: ProcessingConfig | None = None, floor=None,
                       shapes=None) -> list[Observation]:
    """One frame set: :func:`build_observation` per camera, with the floor test
    (:class:`trackerd.imaging.floor.FloorCheck`) between segmentation and cleaning when ``floor``
    is given and ``config.floor_shadows`` is on. ``images[c]`` None: an invalid observation of
    ``shapes[c]`` (h, w)."""
    cfg = config if config is not None else ProcessingConfig()
    if not use_floor(cfg, floor):
        return [build_observation(im, bg, cfg) if im is not None else empty_observation(shape)
                for im, bg, shape in zip(images, backgrounds, shapes)]
    segs = [segment_frame(im, bg, cfg, parts=True) if im is not None else None
            for im, bg in zip(images, backgrounds)]
    return [empty_observation(shape) if sg is None else observation_from_mask(sg[0], m, cfg)
            for sg, m, shape in zip(segs, restore_floor(floor, segs), shapes)]


def floor_wanted(cfg: ProcessingConfig) -> bool:
    """Whether the options ask for the floor test: ``floor_shadows`` with the shadow test of a plate
    model (MOG2/KNN label their own shadows)."""
    return cfg.floor_shadows and cfg.shadow_suppression and cfg.background in ("plate", "median")


def use_floor(cfg: ProcessingConfig, floor) -> bool:
    """Whether the floor test runs: a FloorCheck is given and the options ask for it."""
    return floor is not None and floor_wanted(cfg)


def restore_floor(floor, segs: list) -> list:
    """The raw masks of :func:`segment_frame` results (None for a missing camera) after the floor test."""
    pick = lambda k: [None if sg is None else sg[k] for sg in segs]      # noqa: E731
    return floor.restore(pick(1), pick(2), pick(3))


def observation_from_mask(small: np.ndarray, raw: np.ndarray | None, config: ProcessingConfig | None = None,
                          times: dict | None = None) -> Observation:
    """Steps 3-5 of :func:`build_observation` (clean, edges, distance map) for a frame already at
    tracking resolution and its raw foreground mask (0/255 uint8; None: no observation yet), for
    callers that change the raw masks between segmentation and cleaning (e.g. across cameras,
    :class:`trackerd.imaging.realscene.VisualHull`)."""
    cfg = config if config is not None else ProcessingConfig()
    clock = time.perf_counter
    if raw is None:
        return empty_observation(small.shape[:2])
    if raw.shape != small.shape[:2]:
        raise InputError(None, "mask", f"a {small.shape[1]}x{small.shape[0]} mask like the frame",
                         f"{raw.shape[1]}x{raw.shape[0]}")
    t2 = clock()
    sil = clean_mask(raw, cfg)
    t3 = clock()
    if cfg.edge_method == "canny":
        edges = _canny_inside(small, sil, cfg)
    else:
        edges = silhouette_edges(sil)
        if cfg.edge_method == "silhouette+canny":
            edges = cv2.bitwise_or(edges, _canny_inside(small, sil, cfg))
    t4 = clock()
    dist = distance_map(edges, cfg.distance_max)
    t5 = clock()
    if times is not None:
        times.update(clean=(t3 - t2) * 1e3, edges=(t4 - t3) * 1e3, distance=(t5 - t4) * 1e3)
    valid = cfg.min_foreground_px == 0 or int(cv2.countNonZero(sil)) >= cfg.min_foreground_px
    return Observation(silhouette=sil, edges=edges, distance=dist, valid=valid, image=small)


def _canny_inside(small: np.ndarray, sil: np.ndarray, cfg: ProcessingConfig) -> np.ndarray:
    gray = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
    e = cv2.Canny(gray, cfg.canny_low, cfg.canny_high)
    k = _ellipse(cfg.canny_dilate)
    region = cv2.dilate(sil, k) if k is not None else sil
    return cv2.bitwise_and(cv2.compare(e, 0, cv2.CMP_GT), region * 255) // 255


# --------------------------------------------------------------------------- pool

def _worker_init():
    # Python threads give the parallelism (one camera per task); OpenCV's own pthreads pool on top
    # would oversubscribe the cores. cv2.setNumThreads is process-wide.
    cv2.setNumThreads(1)


class _Done:
    """A future already resolved: :meth:`ProcessingPool.process_serial` runs each task at once."""

    def __init__(self, fn, args):
        try:
            self._value, self._error = fn(*args), None
        except Exception as e:      # re-raised by result(), as a pool's future does
            self._value, self._error = None, e

    @classmethod
    def run(cls, fn, *args) -> "_Done":
        return cls(fn, args)

    def result(self):
        if self._error is not None:
            raise self._error
        return self._value


class ProcessingPool:
    """Turns FrameSets into ObservationSets on ``workers`` threads, one task per camera.

    Each camera has its own background model (``backgrounds[c]``, made from ``plates[c]`` and the
    config when not given) guarded by its own lock, so concurrent :meth:`process` calls are safe
    (frames of one camera are then segmented one at a time). Missing cameras give
    ``Observation(valid=False)`` with zero maps. Times are written into ``frameset.timings``:
    ``"processing"`` (wall ms of the whole set) and ``"processing.<stage>"`` (the slowest camera's ms).
    """

    def __init__(self, n_cameras: int, config: ProcessingConfig | None = None, *, workers: int = 2,
                 plates: list[np.ndarray | None] | None = None,
                 backgrounds: list[BackgroundModel] | None = None, floor=None):
        self.config = config if config is not None else ProcessingConfig()
        self.floor = floor if use_floor(self.config, floor) else None
        self.n_cameras = int(n_cameras)
        if backgrounds is None:
            plates = plates if plates is not None else [None] * self.n_cameras
            if len(plates) != self.n_cameras:
                raise ConfigError(None, "imaging.plates", f"{self.n_cameras} plates (one per camera)",
                                  len(plates))
            backgrounds = [make_background(self.config, p, source=f"camera {c}")
                           for c, p in enumerate(plates)]
        if len(backgrounds) != self.n_cameras:
            raise ConfigError(None, "imaging.backgrounds", f"{self.n_cameras} models (one per camera)",
                              len(backgrounds))
        self.backgrounds = list(backgrounds)
        self._locks = [threading.Lock() for _ in range(self.n_cameras)]
        self.workers = max(1, int(workers))
        self._pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="imgproc",
                                        initializer=_worker_init)
        self._shape = self._tracking_shape(None)
        self.errors = 0

    def _tracking_shape(self, images) -> tuple[int, int] | None:
        if self.config.tracking_size is not None:
            return (self.config.tracking_size[1], self.config.tracking_size[0])
        for im in images or []:
            if im is not None:
                return im.shape[:2]
        return None

    def _segment(self, c: int, image: np.ndarray) -> tuple[tuple, dict]:
        times: dict = {}
        with self._locks[c]:
            seg = segment_frame(image, self.backgrounds[c], self.config, times, parts=self.floor is not None)
        return seg, times

    def _observe(self, small: np.ndarray, raw, times: dict) -> tuple[Observation, dict]:
        return observation_from_mask(small, raw, self.config, times), times

    def _one(self, c: int, image: np.ndarray) -> tuple[Observation, dict]:
        (small, raw, _, _), times = self._segment(c, image)
        return self._observe(small, raw, times)

    def _run(self, frameset: FrameSet, submit) -> ObservationSet:
        """Both phases for every present camera through ``submit(fn, *args) -> future``: without the
        floor test one task per camera; with it the segmentations, the floor test over all of them,
        then the cleaning. A camera whose task fails is logged, counted and marked invalid; the
        others go on."""
        t0 = time.perf_counter()
        n = len(frameset.images)
        if n != self.n_cameras:
            raise InputError(None, "frameset.images", f"{self.n_cameras} cameras", n)
        cams = [c for c, (im, ok) in enumerate(zip(frameset.images, frameset.valid)) if ok and im is not None]
        obs: list[Observation | None] = [None] * n
        stage_max: dict[str, float] = {}

        def collect(futures: dict) -> dict:
            done = {}
            for c, fut in futures.items():
                try:
                    done[c] = fut.result()
                except Exception:
                    # One camera's failure (a bad frame, a wrong plate) must not stop the others:
                    # log it with the traceback, count it, and mark that camera invalid for this set.
                    self.errors += 1
                    log.error("processing camera %d of frame set %d failed", c, frameset.seq, exc_info=True)
            return done

        if self.floor is None:
            results = collect({c: submit(self._one, c, frameset.images[c]) for c in cams})
        else:
            segs = collect({c: submit(self._segment, c, frameset.images[c]) for c in cams})
            listed = [segs[c][0] if c in segs else None for c in range(n)]
            raws = restore_floor(self.floor, listed)
            results = collect({c: submit(self._observe, segs[c][0][0], raws[c], segs[c][1]) for c in segs})
        for c, (o, times) in results.items():
            obs[c] = o
            for k, v in times.items():
                stage_max[k] = max(stage_max.get(k, 0.0), v)
        return self._finish(frameset, obs, stage_max, t0)

    def process(self, frameset: FrameSet) -> ObservationSet:
        """All cameras of ``frameset`` in parallel; returns once every camera is done."""
        return self._run(frameset, self._pool.submit)

    def process_serial(self, frameset: FrameSet) -> ObservationSet:
        """The same as :meth:`process` on the calling thread (reference for tests and benchmarks)."""
        return self._run(frameset, _Done.run)

    def _finish(self, frameset: FrameSet, obs: list, stage_max: dict, t0: float) -> ObservationSet:
        """The set's observations (an empty one where a camera has none) and its stage timings."""
        shape = self._shape or self._tracking_shape(frameset.images) or (1, 1)
        obs = [o if o is not None else empty_observation(shape) for o in obs]
        for k, v in stage_max.items():
            frameset.timings[f"processing.{k}"] = v
        frameset.timings["processing"] = (time.perf_counter() - t0) * 1e3
        return ObservationSet(seq=frameset.seq, index=frameset.index, observations=obs, frameset=frameset)

    def close(self):
        """Wait for running tasks and stop the worker threads."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
