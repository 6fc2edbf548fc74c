"""Foreground extraction for real scenes that have no clean background plate.

A recorded scene (the Pose2Sim demo, a lab with people walking about) rarely comes with an empty-scene
image per camera. This module builds one and restricts segmentation to where the subject can be:

* :class:`CaptureVolume` -- an axis-aligned 3D box (metres, world frame) around the place the subject
  stands or moves (a treadmill, a marked area). :meth:`CaptureVolume.mask` projects the box into a
  camera (its 12 edges densely sampled, through the lens distortion) and fills the convex hull: the
  region of interest (ROI). Everything outside -- other people, monitors, doors -- can never be
  foreground, and it keeps the tracker's automatic start (which triangulates the silhouette centroids)
  from being pulled towards them.
* :func:`compose_plate` -- an empty-scene plate composed from several *sources* that each show the
  background at most pixels: medians of consecutive segments of the video (the subject is somewhere
  else in each segment) and extra stills of the same camera (e.g. Pose2Sim's calibration images, in
  which other people stand in other places), colour-matched to the video first. Per pixel the
  candidate value that the most sources agree on wins (*consensus*); a subject that stays on a pixel
  for most of the clip (a stance foot) then loses as long as some segments or the still show the floor
  there, which a plain median over all frames cannot do.
* :class:`RealScenePlate` -- a :class:`~trackerd.imaging.processing.BackgroundModel` that segments against such a
  plate (the same max-channel threshold and Horprasert shadow test as
  :class:`~trackerd.imaging.processing.StaticPlate`) and drops everything outside the ROI.
  :meth:`RealScenePlate.build` makes one from frames + stills + ROI.
* :class:`MaskedBackground` -- the ROI around any other model (median, MOG2, KNN), for comparisons.
* :class:`TrainedAdaptive` -- OpenCV MOG2/KNN learnt over a set of frames beforehand (a second pass over
  a recording) and then frozen, so it is valid from the first frame.

All of it works at tracking resolution: plates are composed from frames already resized with
:func:`~trackerd.imaging.processing.resize_to_tracking` (100 portrait frames at 270x480 are 39 MB per camera).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from trackerd.model.camera import Camera
from trackerd.errors import ConfigError, InputError
from trackerd.imaging.processing import BackgroundModel, ProcessingConfig, _energy, foreground_from_plate, resize_to_tracking

__all__ = ["CaptureVolume", "VisualHull", "fit_still", "register_still", "match_colors", "temporal_spread",
           "compose_plate", "RealScenePlate", "MaskedBackground", "TrainedAdaptive", "PlateInfo"]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- region of interest

@dataclass(frozen=True)
class CaptureVolume:
    """An axis-aligned box in world coordinates (metres) that contains the subject at all times."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self):
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ConfigError(None, "capture_volume", "lo and hi as three finite numbers each (metres)",
                              (self.lo, self.hi))
        if not np.all(hi > lo):
            raise ConfigError(None, "capture_volume", "hi > lo on every axis", (self.lo, self.hi))
        object.__setattr__(self, "lo", tuple(float(v) for v in lo))
        object.__setattr__(self, "hi", tuple(float(v) for v in hi))

    def corners(self) -> np.ndarray:
        """(8, 3) corner points."""
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return np.array([[(hi if i & 1 else lo)[0], (hi if i & 2 else lo)[1], (hi if i & 4 else lo)[2]]
                         for i in range(8)])

    def edge_points(self, per_edge: int = 16) -> np.ndarray:
        """Points along the box's 12 edges (the hull of their projections is the box's image, also
        under lens distortion, which bends straight edges)."""
        c = self.corners()
        t = np.linspace(0.0, 1.0, per_edge)[:, None]
        pts = [c[a] + t * (c[b] - c[a]) for a in range(8) for b in range(a + 1, 8)
               if bin(a ^ b).count("1") == 1]
        return np.concatenate(pts)

    def contains(self, X) -> np.ndarray:
        X = np.asarray(X, float).reshape(-1, 3)
        return np.all((X >= np.asarray(self.lo)) & (X <= np.asarray(self.hi)), axis=1)

    def mask(self, camera: Camera, margin_px: int = 0) -> np.ndarray:
        """The box's image in ``camera``: uint8 (height, width), 1 inside, dilated by ``margin_px``.

        A box that reaches behind the camera has no bounded image; then the whole frame is returned
        (and a warning logged) rather than a wrong region.
        """
        pts = self.edge_points()
        uv, z = camera.project(pts, return_depth=True)
        m = np.zeros((camera.height, camera.width), np.uint8)
        if np.any(z <= 0.05) or not np.all(np.isfinite(uv)):
            log.warning("camera %s: the capture volume reaches behind the camera; no region of interest",
                        camera.name)
            m[:] = 1
            return m
        hull = cv2.convexHull(np.round(uv * 4).astype(np.int32))
        cv2.fillConvexPoly(m, hull, 1, lineType=cv2.LINE_8, shift=2)
        if margin_px > 0:
            m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1,) * 2))
        return m


class VisualHull:
    """Foreground kept only where the views agree in 3D: a voxel grid fills the capture volume, a
    voxel is *occupied* in a frame when its centre falls on foreground in at least ``min_views``
    cameras (a camera that does not see the voxel counts as agreeing), and each camera keeps the
    foreground pixels within the image of the occupied voxels (:meth:`apply`).

    Something that only one camera sees as foreground -- a blinking LED, a reflection, a person
    outside the volume who stands in front of it in one view -- has no occupied voxels behind it and
    is dropped; the subject, seen by the others, stays. ``min_views`` lower than the number of
    cameras lets a part missing from some views (a plate's ghost, an occlusion) survive in the rest.

    A person outside the volume whom every camera sees *through* it leaves consistent "phantom"
    voxels where the viewing rays cross. With ``keep_fraction`` set, only the 3D connected
    components (26-neighbourhood) of occupied voxels with at least that fraction of the largest
    one's voxels are kept: the subject is the largest consistent body in the volume, and a phantom
    apart from him goes.
    """

    def __init__(self, cameras: Sequence[Camera], volume: "CaptureVolume", voxel: float = 0.03,
                 min_views: int | None = None, keep_fraction: float | None = 0.5):
        if not 0.005 <= voxel <= 0.5:
            raise ConfigError(None, "voxel", "a voxel edge of 0.005..0.5 m", voxel)
        C = len(cameras)
        self.min_views = C - 1 if min_views is None else int(min_views)
        if not 1 <= self.min_views <= C:
            raise ConfigError(None, "min_views", f"a number of views in 1..{C}", min_views)
        lo, hi = np.asarray(volume.lo), np.asarray(volume.hi)
        axes = [np.arange(lo[i] + voxel / 2, hi[i], voxel) for i in range(3)]
        if keep_fraction is not None and not 0.0 <= keep_fraction <= 1.0:
            raise ConfigError(None, "keep_fraction", "a fraction of the largest 3D component in [0, 1], or None",
                              keep_fraction)
        self.keep_fraction = keep_fraction
        self.grid = tuple(len(a) for a in axes)
        X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        self.voxel, self.n_voxels = float(voxel), len(X)
        self.sizes = [(c.width, c.height) for c in cameras]
        self._px, self._inside, self._grow = [], [], []
        for cam in cameras:
            uv, z = cam.project(X, return_depth=True)
            u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
            inside = (z > 0.05) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
            self._inside.append(inside)
            self._px.append(np.where(inside, v * cam.width + u, 0))
            # the footprint of one voxel in this camera (pixels), for drawing the occupied ones
            f = float(np.mean([cam.K[0, 0], cam.K[1, 1]]))
            zz = z[inside] if inside.any() else np.array([1.0])
            self._grow.append(max(1, int(np.ceil(0.75 * f * voxel / float(np.median(zz))))))

    def occupied(self, masks: Sequence[np.ndarray]) -> np.ndarray:
        """(n_voxels,) bool for one frame's raw foreground masks (one per camera, nonzero = foreground)."""
        if len(masks) != len(self._px):
            raise InputError(None, "masks", f"{len(self._px)} masks, one per camera", len(masks))
        votes = np.zeros(self.n_voxels, np.int16)
        for c, m in enumerate(masks):
            if m is None:
                votes += 1
                continue
            if (m.shape[1], m.shape[0]) != self.sizes[c]:
                raise InputError(None, f"masks[{c}]", f"a {self.sizes[c][0]}x{self.sizes[c][1]} mask", m.shape[::-1])
            fg = m.reshape(-1)[self._px[c]] > 0
            votes += fg | ~self._inside[c]
        occ = votes >= self.min_views
        if self.keep_fraction is None or not occ.any():
            return occ
        from scipy import ndimage
        lab, n = ndimage.label(occ.reshape(self.grid), structure=np.ones((3, 3, 3), bool))
        if n <= 1:
            return occ
        sizes = np.bincount(lab.ravel())[1:]
        keep = np.zeros(n + 1, bool)
        keep[1:] = sizes >= self.keep_fraction * sizes.max()
        return keep[lab.ravel()]

    def apply(self, masks: Sequence[np.ndarray]) -> list[np.ndarray]:
        """The masks (0/255 uint8) reduced to the image of the occupied voxels, camera by camera."""
        occ = self.occupied(masks)
        out = []
        for c, m in enumerate(masks):
            if m is None:
                out.append(None)
                continue
            w, h = self.sizes[c]
            img = np.zeros(h * w, np.uint8)
            sel = occ & self._inside[c]
            img[self._px[c][sel]] = 255
            img = img.reshape(h, w)
            g = self._grow[c]
            img = cv2.dilate(img, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * g + 1,) * 2))
            out.append(cv2.bitwise_and(m, img))
        return out


# --------------------------------------------------------------------------- plate composition

def match_colors(src: np.ndarray, ref: np.ndarray, tol: float = 40.0, rounds: int = 3) -> np.ndarray:
    """``src`` (BGR uint8) mapped per channel by a gain and offset onto ``ref``'s colours.

    The fit uses only pixels where the two images already roughly agree (the same background seen in
    both; people present in one of them are outliers) and is repeated ``rounds`` times with the
    tolerance applied to the corrected image. Stills and video frames of one camera differ in
    exposure and white balance (another capture mode, another time of day).
    """
    if src.shape != ref.shape:
        raise InputError(None, "still", f"an image of the video's size {ref.shape[1]}x{ref.shape[0]}",
                         f"{src.shape[1]}x{src.shape[0]}")
    s = src.reshape(-1, 3).astype(np.float64)
    r = ref.reshape(-1, 3).astype(np.float64)
    gain, off = np.ones(3), np.zeros(3)
    for _ in range(max(1, rounds)):
        cur = s * gain + off
        ok = np.max(np.abs(cur - r), axis=1) <= tol
        if ok.sum() < 100:
            break
        for ch in range(3):
            x, y = s[ok, ch], r[ok, ch]
            A = np.stack([x, np.ones_like(x)], axis=1)
            g, o = np.linalg.lstsq(A, y, rcond=None)[0]
            if 0.3 < g < 3.0:
                gain[ch], off[ch] = g, o
    out = np.clip(s * gain + off, 0, 255).round().astype(np.uint8)
    return out.reshape(src.shape)


def fit_still(still: np.ndarray, width: int, height: int, max_pad: int = 16) -> np.ndarray:
    """A still of a camera at the size of its video frames (``width`` x ``height``, full resolution).

    A still a few pixels larger than the video (at most ``max_pad`` on the right or bottom: the video
    was cropped by its encoder, as :func:`trackerd.formats.calibration.check_image_size` allows) is
    cropped there, so that both show the same pixels; any other size is resized (same aspect ratio).
    """
    s = np.asarray(still)
    if s.ndim != 3 or s.shape[2] != 3 or s.dtype != np.uint8:
        raise InputError(None, "still", "an HxWx3 uint8 BGR image", getattr(s, "shape", None))
    h, w = s.shape[:2]
    if (w, h) == (width, height):
        return s
    if 0 <= w - width <= max_pad and 0 <= h - height <= max_pad:
        return np.ascontiguousarray(s[:height, :width])
    if abs(w / h - width / height) > 0.02:
        raise InputError(None, "still", f"an image with the video's aspect ratio ({width}x{height})", f"{w}x{h}")
    return cv2.resize(s, (width, height), interpolation=cv2.INTER_AREA if w > width else cv2.INTER_LINEAR)


def register_still(still: np.ndarray, plate: np.ndarray, max_shift: float = 0.03,
                   iterations: int = 100) -> tuple[np.ndarray, np.ndarray | None]:
    """``still`` warped onto ``plate`` (same size, BGR) by the homography that best aligns their grey
    images (OpenCV's ECC, from the identity), for a camera that moved a little between the still and
    the video. The warp is kept only when it moves no image corner by more than ``max_shift`` of the
    image diagonal and raises the correlation; otherwise the still is returned as it is.

    Returns (still, homography 3x3 or None when not warped)."""
    if still.shape != plate.shape:
        raise InputError(None, "still", f"an image of the plate's size {plate.shape[1]}x{plate.shape[0]}",
                         f"{still.shape[1]}x{still.shape[0]}")
    g_s = cv2.cvtColor(still, cv2.COLOR_BGR2GRAY).astype(np.float32)
    g_p = cv2.cvtColor(plate, cv2.COLOR_BGR2GRAY).astype(np.float32)
    H = np.eye(3, dtype=np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, int(iterations), 1e-5)
    try:
        cc, H = cv2.findTransformECC(g_p, g_s, H, cv2.MOTION_HOMOGRAPHY, crit, None, 5)
    except cv2.error:
        return still, None
    h, w = plate.shape[:2]
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float32).reshape(-1, 1, 2)
    moved = cv2.perspectiveTransform(corners, H.astype(np.float64)).reshape(-1, 2)
    if np.max(np.linalg.norm(moved - corners.reshape(-1, 2), axis=1)) > max_shift * np.hypot(w, h):
        return still, None
    warped = cv2.warpPerspective(still, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_REPLICATE)
    c0 = np.corrcoef(g_s.ravel(), g_p.ravel())[0, 1]
    c1 = np.corrcoef(cv2.cvtColor(warped, cv2.COLOR_BGR2GRAY).astype(np.float32).ravel(), g_p.ravel())[0, 1]
    if not c1 > c0:
        return still, None
    return warped, H


@dataclass
class PlateInfo:
    """How a composed plate came about (for reports, pictures and tests)."""

    segments: int                # number of temporal segment medians
    stills: int                  # number of stills
    source: np.ndarray           # (H, W) uint8: 0 = segment consensus, k = still k (1-based)
    support: np.ndarray          # (H, W) float32: fraction of frames within ``tol`` of the plate value
    still_fraction: float        # fraction of pixels taken from a still
    registered: int = 0          # stills warped onto the video by register_still


def _consensus(C: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the mean of the largest group of agreeing candidates. ``C`` (K, H, W, 3) int16.

    Returns (value (H, W, 3) uint8, votes (H, W) int: size of the group). Ties go to the earlier
    candidate."""
    K = C.shape[0]
    support = np.zeros((K,) + C.shape[1:3], np.int16)
    for i in range(K):
        support[i] = np.sum(np.max(np.abs(C - C[i][None]), axis=3) <= tol, axis=0)
    best = np.argmax(support, axis=0)
    best_val = np.take_along_axis(C, best[None, :, :, None], axis=0)[0]
    agree = np.max(np.abs(C - best_val[None]), axis=3) <= tol
    val = (C * agree[..., None]).sum(axis=0) / agree.sum(axis=0)[..., None]
    return np.clip(np.round(val), 0, 255).astype(np.uint8), np.take_along_axis(support, best[None], axis=0)[0]


def frame_support(frames: np.ndarray, value: np.ndarray, tol: float, chunk: int = 25) -> np.ndarray:
    """(H, W) float32: fraction of ``frames`` whose pixel is within ``tol`` (max over B, G, R) of ``value``."""
    v = value.astype(np.int16)[None]
    n = np.zeros(value.shape[:2], np.int32)
    for a in range(0, frames.shape[0], chunk):
        n += np.sum(np.max(np.abs(frames[a:a + chunk].astype(np.int16) - v), axis=3) <= tol, axis=0)
    return (n / float(frames.shape[0])).astype(np.float32)


def temporal_spread(frames: np.ndarray, rows: int = 60) -> np.ndarray:
    """(H, W) float32: per pixel, the median over ``frames`` (N, H, W, 3) of the largest per-channel
    deviation from the per-pixel median (grey levels): how much the video changes there."""
    F = np.asarray(frames)
    out = np.zeros(F.shape[1:3], np.float32)
    for a in range(0, F.shape[1], rows):
        blk = F[:, a:a + rows].astype(np.int16)
        med = np.median(blk, axis=0).astype(np.int16)
        out[a:a + rows] = np.median(np.max(np.abs(blk - med[None]), axis=3), axis=0)
    return out


def compose_plate(frames: np.ndarray | Sequence[np.ndarray], stills: Sequence[np.ndarray] = (),
                  segments: int = 5, tol: float = 20.0, confirm: float = 0.05,
                  match_stills: bool = True, register: bool = True,
                  restless: float | None = None) -> tuple[np.ndarray, PlateInfo]:
    """An empty-scene plate from video frames and optional stills of the same camera.

    1. *Segment consensus*: the frames are cut into ``segments`` consecutive runs; each run's per-pixel
       median is a candidate, and per pixel the mean of the largest group of agreeing candidates
       (max per-channel difference <= ``tol``) is taken. A subject that moves about shows the
       background in most runs; one that stays on a pixel for most of the clip does not.
    2. *Stills, confirmed by the video*: a still (colour-matched to the consensus first) replaces the
       consensus at a pixel when the video shows the still's value there in at least ``confirm`` of
       its frames: the subject moved away for a moment and revealed what the still shows, so the
       still is the background and the consensus had the subject in it. Where nothing in the video
       matches the still (another person or a drawn overlay in the still), the consensus stays. Of
       several confirmed stills, the best-confirmed wins.
    3. *Stills where the video is restless* (``restless`` given): where no still is confirmed but the
       video keeps changing -- the median absolute deviation of the frames from their per-pixel median
       (:func:`temporal_spread`) is at least ``restless`` grey levels -- the first still is taken. A
       subject who never leaves a pixel still moves on it (breathing, swaying, arms), so the
       consensus there is his ghost; a static background pixel varies by compression noise only
       (about 2 grey levels in the Pose2Sim videos). The still may be wrong there too (it may show
       another person), but it is not the subject.

    Args:
        frames: (N, H, W, 3) uint8 BGR frames of one camera (tracking resolution).
        stills: other images of the same camera, any size of the same aspect ratio (resized to the
            frames' size), e.g. Pose2Sim's calibration stills.
        segments: number of temporal runs for step 1.
        tol: agreement tolerance (0..255) for steps 1 and 2.
        confirm: fraction of frames that must match a still's value for it to be used (step 2).
        match_stills: fit a per-channel gain/offset of each still to the consensus (:func:`match_colors`).
        register: align each still to the consensus first (:func:`register_still`: the camera moved a
            little between the still and the video).
        restless: step 3's threshold (grey levels), or None to skip it.

    Returns:
        (plate (H, W, 3) uint8 BGR, :class:`PlateInfo`).
    """
    F = np.asarray(frames)
    if F.ndim != 4 or F.shape[-1] != 3 or F.dtype != np.uint8 or F.shape[0] < 1:
        raise InputError(None, "frames", "(N, H, W, 3) uint8 BGR frames, N >= 1", getattr(F, "shape", None))
    if not 0.0 < confirm <= 1.0:
        raise ConfigError(None, "confirm", "a fraction of frames in (0, 1]", confirm)
    n, h, w, _ = F.shape
    k = int(max(1, min(segments, n)))
    bounds = np.linspace(0, n, k + 1).round().astype(int)
    cands = [np.median(F[a:b], axis=0).round() for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    plate, _ = _consensus(np.stack(cands).astype(np.int16), tol)
    source = np.zeros((h, w), np.uint8)
    registered = 0
    if restless is not None and not 0.0 < restless <= 255.0:
        raise ConfigError(None, "restless", "a threshold of (0, 255] grey levels, or None", restless)
    spread = temporal_spread(F) if restless is not None and len(stills) else None
    best_support = np.full((h, w), -1.0, np.float32)
    for i, s in enumerate(stills):
        s = np.asarray(s)
        if s.ndim != 3 or s.shape[2] != 3 or s.dtype != np.uint8:
            raise InputError(None, f"stills[{i}]", "an HxWx3 uint8 BGR image", getattr(s, "shape", None))
        if abs(s.shape[1] / s.shape[0] - w / h) > 0.02:
            raise InputError(None, f"stills[{i}]", f"an image with the frames' aspect ratio ({w}x{h})",
                             f"{s.shape[1]}x{s.shape[0]}")
        s = resize_to_tracking(s, (w, h))
        if register:
            s, Hw = register_still(s, plate)
            registered += Hw is not None
        if match_stills:
            s = match_colors(s, plate)
        sup = frame_support(F, s, tol)
        use = (sup >= confirm) & (sup > best_support)
        if spread is not None and i == 0:
            use |= spread >= restless
        plate[use] = s[use]
        source[use] = i + 1
        best_support = np.where(use, sup, best_support)
    support = frame_support(F, plate, tol)
    info = PlateInfo(segments=len(cands), stills=len(stills), source=source, support=support,
                     still_fraction=float(np.mean(source > 0)), registered=registered)
    return plate, info


# --------------------------------------------------------------------------- background models

class RealScenePlate(BackgroundModel):
    """Segmentation against a composed plate, restricted to a region of interest.

    ``plate``: BGR uint8 at tracking resolution (or any size of that aspect: resized once per size).
    ``roi``: uint8 0/1 mask at the plate's size (1 = may be foreground), or None for the whole frame.
    Foreground = max-channel difference over ``ProcessingConfig.threshold``, minus Horprasert shadows
    (``shadow_*`` options), inside the ROI; the cleaning stage (largest component, holes) follows in
    :func:`~trackerd.imaging.processing.build_observation`.
    """

    def __init__(self, plate: np.ndarray, roi: np.ndarray | None = None, source=None, info: PlateInfo | None = None):
        plate = np.asarray(plate)
        if plate.ndim != 3 or plate.shape[2] != 3 or plate.dtype != np.uint8:
            raise InputError(source, "plate", "an HxWx3 uint8 BGR image", getattr(plate, "shape", None))
        if roi is not None:
            roi = np.asarray(roi)
            if roi.shape != plate.shape[:2]:
                raise InputError(source, "roi", f"a mask of the plate's size {plate.shape[1]}x{plate.shape[0]}",
                                 f"{roi.shape[1] if roi.ndim > 1 else '?'}x{roi.shape[0]}")
            roi = (roi > 0).astype(np.uint8)
        self.plate, self.roi, self.source, self.info = plate, roi, source, info
        self._cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {}

    @classmethod
    def build(cls, frames, stills: Sequence[np.ndarray] = (), roi: np.ndarray | None = None, *,
              segments: int = 5, tol: float = 20.0, confirm: float = 0.05, register: bool = True,
              restless: float | None = None, source=None) -> "RealScenePlate":
        """Compose the plate from ``frames`` (N, H, W, 3) and ``stills`` (:func:`compose_plate`)."""
        plate, info = compose_plate(frames, stills, segments=segments, tol=tol, confirm=confirm, register=register,
                                    restless=restless)
        return cls(plate, roi, source=source, info=info)

    def _at(self, size):
        hit = self._cache.get(size)
        if hit is None:
            p = np.ascontiguousarray(resize_to_tracking(self.plate, size))
            r = None
            if self.roi is not None:
                r = self.roi if self.roi.shape[::-1] == tuple(size) else \
                    cv2.resize(self.roi, size, interpolation=cv2.INTER_NEAREST)
                r = r * np.uint8(255)
            hit = (p, _energy(p.astype(np.float32)), r)
            self._cache[size] = hit
        return hit

    def segment(self, small, cfg: ProcessingConfig):
        return self.segment_parts(small, cfg)[0]

    def segment_parts(self, small, cfg: ProcessingConfig):
        """(mask, shadow, quiet) as a plate's (the floor test's inputs); the mask and the shadow
        inside the ROI, the quiet pixels everywhere (another camera's floor test may look there)."""
        plate, energy, roi = self._at((small.shape[1], small.shape[0]))
        fg, shadow, quiet = foreground_from_plate(small, plate, cfg, energy, parts=True)
        if roi is not None:
            cv2.bitwise_and(fg, roi, dst=fg)
            cv2.bitwise_and(shadow, roi, dst=shadow)
        return fg, shadow, quiet


class MaskedBackground(BackgroundModel):
    """Any background model with its foreground restricted to a region of interest (uint8 0/1)."""

    def __init__(self, inner: BackgroundModel, roi: np.ndarray | None):
        if not isinstance(inner, BackgroundModel):
            raise InputError(None, "inner", "a BackgroundModel", type(inner).__name__)
        self.inner = inner
        self.roi = None if roi is None else (np.asarray(roi) > 0).astype(np.uint8) * np.uint8(255)

    @property
    def ready(self) -> bool:
        return self.inner.ready

    def segment(self, small, cfg):
        fg = self.inner.segment(small, cfg)
        if fg is None or self.roi is None:
            return fg
        roi = self.roi
        if roi.shape != fg.shape:
            roi = cv2.resize(roi, (fg.shape[1], fg.shape[0]), interpolation=cv2.INTER_NEAREST)
        return cv2.bitwise_and(fg, roi)


class TrainedAdaptive(BackgroundModel):
    """OpenCV MOG2 or KNN learnt over ``frames`` beforehand, then frozen (learning rate 0).

    The usual live warm-up (:class:`~trackerd.imaging.processing.AdaptiveBackground`) leaves the first frames
    without observations; with a recording the model can learn from all of it first.
    """

    def __init__(self, frames, method: str = "mog2", *, var_threshold: float = 16.0,
                 dist2_threshold: float = 400.0, detect_shadows: bool = True, passes: int = 1):
        if method == "mog2":
            self.sub = cv2.createBackgroundSubtractorMOG2(history=max(2, len(frames)),
                                                          varThreshold=float(var_threshold),
                                                          detectShadows=bool(detect_shadows))
        elif method == "knn":
            self.sub = cv2.createBackgroundSubtractorKNN(history=max(2, len(frames)),
                                                         dist2Threshold=float(dist2_threshold),
                                                         detectShadows=bool(detect_shadows))
        else:
            raise ConfigError(None, "method", "mog2 or knn", method)
        self.method = method
        for _ in range(max(1, passes)):
            for f in frames:
                self.sub.apply(np.ascontiguousarray(f), learningRate=-1)

    def segment(self, small, cfg):
        fg = self.sub.apply(small, learningRate=0.0)
        cut = 200 if cfg.shadow_suppression else 100   # 127 = shadow
        _, fg = cv2.threshold(fg, cut, 255, cv2.THRESH_BINARY)
        return fg
