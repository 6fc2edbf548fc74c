"""Intrinsics of one camera from board views: ``cv2.calibrateCamera`` with outlier views dropped.

The views' corners are refined when detected (:func:`trackerd.calibrate.boards.detect_board`). A view
whose own RMS reprojection error is far above the others' (a mis-detection, a bent board, motion blur)
is dropped and the camera calibrated again, one view at a time, worst first, until every view is
within the limit (:data:`OUTLIER_FACTOR` times the median view RMS, and at least
:data:`OUTLIER_FLOOR_PX`) or :data:`MIN_VIEWS` remain.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from trackerd.calibrate.boards import Board, Detection
from trackerd.calibrate.views import coverage
from trackerd.errors import CalibrationError
from trackerd.model.camera import Camera

__all__ = ["DISTORTION_MODELS", "IntrinsicsResult", "calibrate_intrinsics", "distortion_flags", "MIN_VIEWS",
           "OUTLIER_FACTOR", "OUTLIER_FLOOR_PX"]

log = logging.getLogger(__name__)

#: ``--distortion`` choices: which of OpenCV's k1, k2, p1, p2, k3 are estimated (the others are 0).
DISTORTION_MODELS = ("none", "k1", "k1k2", "k1k2p1p2", "k1k2p1p2k3")

#: Fewest views a camera is calibrated from (outlier removal stops there).
MIN_VIEWS = 3
#: A view is an outlier when its RMS exceeds this times the median view RMS ...
OUTLIER_FACTOR = 3.0
#: ... and this many pixels (so that a set of excellent views is not thinned for nothing).
OUTLIER_FLOOR_PX = 0.5


def distortion_flags(model: str) -> int:
    """OpenCV ``calibrateCamera`` flags fixing the coefficients a distortion model leaves out."""
    if model not in DISTORTION_MODELS:
        raise CalibrationError(None, "--distortion", f"one of {', '.join(DISTORTION_MODELS)}", model)
    f = 0
    if "k3" not in model:
        f |= cv2.CALIB_FIX_K3
    if "p1p2" not in model:
        f |= cv2.CALIB_ZERO_TANGENT_DIST
    if "k2" not in model:
        f |= cv2.CALIB_FIX_K2
    if model == "none":
        f |= cv2.CALIB_FIX_K1
    return f


@dataclass
class IntrinsicsResult:
    """A calibrated camera (extrinsics: identity) and how it was obtained."""

    camera: Camera
    rms: float                          # px, over the corners of the views used
    views_used: list[Detection]
    views_dropped: list[tuple[Detection, float]] = field(default_factory=list)   # (view, its RMS px)
    view_rms: np.ndarray = field(default_factory=lambda: np.zeros(0))            # px, per view used
    coverage: float = 0.0               # fraction of the image (COVERAGE_GRID cells) with a corner
    rvecs: list[np.ndarray] = field(default_factory=list)   # board -> camera pose per view used
    tvecs: list[np.ndarray] = field(default_factory=list)
    std: dict = field(default_factory=dict)                 # standard deviations of fx, fy, cx, cy (px)


def _calibrate(board: Board, views: list[Detection], size: tuple[int, int], flags: int, K0: np.ndarray | None):
    obj = [board.object_points[d.ids].astype(np.float32) for d in views]
    img = [d.corners.astype(np.float32).reshape(-1, 1, 2) for d in views]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    f = flags | (cv2.CALIB_USE_INTRINSIC_GUESS if K0 is not None else 0)
    K = None if K0 is None else K0.copy()
    rms, K, dist, rv, tv, sd_in, _, per_view = cv2.calibrateCameraExtended(obj, img, size, K, None, flags=f,
                                                                           criteria=crit)
    return float(rms), K, dist.reshape(-1), rv, tv, per_view.reshape(-1), sd_in.reshape(-1)


def calibrate_intrinsics(name: str, board: Board, views: list[Detection], size: tuple[int, int], *,
                         distortion: str = "k1k2p1p2", fix_principal_point: bool = False,
                         fix_aspect_ratio: bool = False, max_view_rms: float | None = None,
                         min_views: int = MIN_VIEWS) -> IntrinsicsResult:
    """Calibrate one camera from its board views.

    Args:
        name: the camera's name (for the result and for messages).
        board: the board the views show.
        views: detections, all of one image size.
        size: (width, height) of the images.
        distortion: one of :data:`DISTORTION_MODELS`.
        fix_principal_point: keep the principal point at the image centre.
        fix_aspect_ratio: estimate one focal length (fx = fy).
        max_view_rms: drop views above this RMS (px); None: the automatic rule of the module docstring.
        min_views: fewest views to calibrate from.

    Raises:
        CalibrationError: too few views, or a calibration that does not converge to a valid camera.
    """
    w, h = size
    views = [d for d in views if len(d) >= max(board.min_corners, 4)]
    if len(views) < min_views:
        raise CalibrationError(None, f"camera {name!r}.views",
                               f"at least {min_views} views in which the board {board.spec} is found",
                               f"{len(views)} view{'s' if len(views) != 1 else ''}")
    flags = distortion_flags(distortion)
    # a first guess (60 degree field of view, centred) lets the solver start from a sane camera and is
    # required for non-planar initialisation to be skipped when the principal point is fixed
    f0 = 0.5 * max(w, h) / np.tan(np.radians(30.0))
    K0 = np.array([[f0, 0.0, (w - 1) / 2.0], [0.0, f0, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    if fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    if fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    use_guess = fix_principal_point or fix_aspect_ratio
    dropped: list[tuple[Detection, float]] = []
    current = list(views)
    while True:
        rms, K, dist, rv, tv, per_view, sd = _calibrate(board, current, size, flags, K0 if use_guess else None)
        limit = max_view_rms if max_view_rms is not None else \
            max(OUTLIER_FACTOR * float(np.median(per_view)), OUTLIER_FLOOR_PX)
        worst = int(np.argmax(per_view))
        if per_view[worst] <= limit or len(current) <= min_views:
            break
        log.info("camera %s: dropping view %s (RMS %.2f px, limit %.2f px)", name, current[worst].source,
                 per_view[worst], limit)
        dropped.append((current[worst], float(per_view[worst])))
        current.pop(worst)
    if per_view.max() > limit:
        log.warning("camera %s: only %d views left and some are still above %.2f px RMS (%s px); add views",
                    name, len(current), limit, np.round(per_view, 2).tolist())
    cam = Camera(name=name, width=w, height=h, K=K, dist=dist[:5])
    try:
        cam.validate()
    except CalibrationError as e:
        raise CalibrationError(None, f"camera {name!r}.intrinsics", "a calibration converging to a valid camera",
                               e.got) from None
    std = {k: float(v) for k, v in zip(("fx", "fy", "cx", "cy"), sd[:4])}
    return IntrinsicsResult(camera=cam, rms=rms, views_used=current, views_dropped=dropped, view_rms=per_view,
                            coverage=coverage(current, size), rvecs=[r.reshape(3) for r in rv],
                            tvecs=[t.reshape(3) for t in tv], std=std)
