"""The calibration runs behind ``trackerd calib intrinsics | extrinsics | check``: detection over the
camera sources, the calibration steps, the reprojection figures and the written calibration file.

Host orchestration only; the steps themselves are :mod:`~trackerd.calibrate.views`,
:mod:`~trackerd.calibrate.intrinsics`, :mod:`~trackerd.calibrate.extrinsics` and
:mod:`~trackerd.calibrate.report`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from trackerd.calibrate.boards import Board, Detection, detect_board
from trackerd.calibrate.extrinsics import ExtrinsicsResult, calibrate_extrinsics
from trackerd.calibrate.intrinsics import IntrinsicsResult, calibrate_intrinsics
from trackerd.calibrate.report import CameraFigures, reprojection
from trackerd.calibrate.views import CameraSource, detect_views, select_views
from trackerd.errors import CalibrationError
from trackerd.formats.calibration import check_image_size, load_calibration, save_calibration
from trackerd.model.camera import Camera

__all__ = ["Detected", "detect_sources", "IntrinsicsRun", "run_intrinsics", "ExtrinsicsRun", "run_extrinsics",
           "run_check", "detect_recording", "LOW_COVERAGE", "overall_rms"]

log = logging.getLogger(__name__)

#: Below this coverage of the image by the views' corners, the principal point is poorly determined.
LOW_COVERAGE = 0.5


@dataclass
class Detected:
    """One camera's board detections."""

    source: CameraSource
    detections: list[Detection]
    size: tuple[int, int]
    examined: int


def detect_sources(sources: list[CameraSource], board: Board, *, step: int = 1) -> dict[str, Detected]:
    """Detect ``board`` in every view of every source (``step``: every n-th image or frame)."""
    if step < 1:
        raise CalibrationError(None, "--step", "a whole number >= 1", step)
    out = {}
    for src in sources:
        dets, size, seen = detect_views(src, board, step=step)
        log.info("camera %s: board found in %d of %d views", src.name, len(dets), seen)
        out[src.name] = Detected(src, dets, size, seen)
    return out


def overall_rms(pairs: list[tuple[float, int]]) -> float:
    """RMS over several cameras from (RMS, corner count) pairs."""
    n = sum(c for _, c in pairs)
    return float(np.sqrt(sum(r * r * c for r, c in pairs) / n)) if n else float("nan")


@dataclass
class IntrinsicsRun:
    results: list[IntrinsicsResult]
    detected: dict[str, Detected]
    stats: dict[str, dict]                      # per camera: detected, blurred, not_chosen
    path: Path | None = None
    rms: float = float("nan")                   # over all cameras' corners


def run_intrinsics(sources: list[CameraSource], board: Board, out: Path | None, *, step: int = 1,
                   max_views: int = 40, distortion: str = "k1k2p1p2", fix_principal_point: bool = False,
                   fix_aspect_ratio: bool = False, max_view_rms: float | None = None) -> IntrinsicsRun:
    """Intrinsics of each source's camera; the rig (extrinsics: identity) written to ``out`` if given."""
    if max_views < 3:
        raise CalibrationError(None, "--max-views", "at least 3 views per camera", max_views)
    if max_view_rms is not None and not max_view_rms > 0:
        raise CalibrationError(None, "--max-view-rms", "a positive RMS in pixels", max_view_rms)
    detected = detect_sources(sources, board, step=step)
    results, stats = [], {}
    for nm, d in detected.items():
        chosen, st = select_views(d.detections, d.size, max_views)
        stats[nm] = st
        r = calibrate_intrinsics(nm, board, chosen, d.size, distortion=distortion,
                                 fix_principal_point=fix_principal_point, fix_aspect_ratio=fix_aspect_ratio,
                                 max_view_rms=max_view_rms)
        if r.coverage < LOW_COVERAGE and not fix_principal_point:
            log.warning("camera %s: the views cover %.0f %% of the image; its principal point may be poorly "
                        "determined (add views near the edges and corners, or pass --fix-principal-point)",
                        nm, 100 * r.coverage)
        results.append(r)
    rms = overall_rms([(r.rms, sum(len(v) for v in r.views_used)) for r in results])
    path = save_calibration([r.camera for r in results], out, error=rms) if out is not None else None
    return IntrinsicsRun(results, detected, stats, path, rms)


@dataclass
class ExtrinsicsRun:
    result: ExtrinsicsResult
    detected: dict[str, Detected]
    figures: list[CameraFigures]
    intrinsics: list[IntrinsicsResult] = field(default_factory=list)   # when computed from these views
    path: Path | None = None
    rms: float = float("nan")


def _cameras_of(path: Path, names: list[str]) -> dict[str, Camera]:
    """The cameras of a calibration file by name; every one of ``names`` must be there."""
    cams = {c.name: c for c in load_calibration(path)}
    for nm in names:
        if nm not in cams:
            raise CalibrationError(path, f"camera {nm!r}", f"a camera of the intrinsics file (it has "
                                   f"{', '.join(cams)})", "missing")
    return cams


def _starting_cameras(detected: dict[str, Detected], board: Board, intrinsics: Path | None, *,
                      distortion: str, fix_principal_point: bool, fix_aspect_ratio: bool):
    names = list(detected)
    if intrinsics is None:
        res = [calibrate_intrinsics(nm, board, d.detections, d.size, distortion=distortion,
                                    fix_principal_point=fix_principal_point, fix_aspect_ratio=fix_aspect_ratio)
               for nm, d in detected.items()]
        return [r.camera for r in res], res
    cams = _cameras_of(intrinsics, names)
    out = []
    for nm in names:
        w, h = detected[nm].size
        c = check_image_size(cams[nm], w, h, str(detected[nm].source.path))
        out.append(replace(c, R=np.eye(3), t=np.zeros(3)))
    return out, []


def run_extrinsics(sources: list[CameraSource], board: Board, out: Path | None, *, intrinsics: Path | None = None,
                   step: int = 1, origin: str = "first-camera", floor_view: str | None = None,
                   refine_intrinsics: bool = False, distortion: str = "k1k2p1p2",
                   fix_principal_point: bool = False, fix_aspect_ratio: bool = False) -> ExtrinsicsRun:
    """Camera poses from synchronised board views (the n-th image of every folder, or frame n of every
    video, is one moment), bundle-adjusted; the rig written to ``out`` if given.

    ``intrinsics``: a calibration file holding every camera (by name) whose K and distortion start the
    adjustment (``refine_intrinsics`` frees them); without it, each camera's intrinsics are first
    calibrated from its own views of the board.
    """
    if len(sources) < 2:
        raise CalibrationError(None, "NAME=PATH", "at least two cameras for extrinsics", len(sources))
    if intrinsics is not None:      # a missing camera is reported before the images are searched
        _cameras_of(intrinsics, [s.name for s in sources])
    detected = detect_sources(sources, board, step=step)
    start, intr = _starting_cameras(detected, board, intrinsics, distortion=distortion,
                                    fix_principal_point=fix_principal_point, fix_aspect_ratio=fix_aspect_ratio)
    views = {nm: d.detections for nm, d in detected.items()}
    res = calibrate_extrinsics(start, board, views, origin=origin, floor_key=floor_view,
                               fix_intrinsics=not refine_intrinsics, distortion=distortion,
                               fix_aspect_ratio=fix_aspect_ratio, fix_principal_point=fix_principal_point)
    figs = reprojection(res.cameras, board, views)
    rms = overall_rms([(f.rms, f.corners) for f in figs if f.corners])
    path = save_calibration(res.cameras, out, error=rms) if out is not None else None
    return ExtrinsicsRun(res, detected, figs, intr, path, rms)


def run_check(calibration: Path, board: Board, views: dict[str, list[Detection]]) -> list[CameraFigures]:
    """Reprojection figures of the calibration file on board views (camera name -> detections)."""
    cams = load_calibration(calibration)
    by_name = {c.name: c for c in cams}
    missing = [nm for nm in views if nm not in by_name]
    if missing:
        raise CalibrationError(calibration, f"camera {missing[0]!r}", f"a camera of the calibration (it has "
                               f"{', '.join(by_name)})", "missing")
    return reprojection(cams, board, views)


def detect_recording(recording, board: Board, *, step: int = 1) -> dict[str, list[Detection]]:
    """Board detections in an opened :class:`~trackerd.formats.recording.Recording`, every ``step``-th frame
    (the view key is the frame index)."""
    if step < 1:
        raise CalibrationError(None, "--step", "a whole number >= 1", step)
    views: dict[str, list[Detection]] = {e.name: [] for e in recording.entries}
    for i, imgs in enumerate(recording.iter_frames()):
        if i % step:
            continue
        for e, im in zip(recording.entries, imgs):
            d = detect_board(im, board, source=f"{e.media}#{i}", key=str(i))
            if d is not None:
                views[e.name].append(d)
    return views
