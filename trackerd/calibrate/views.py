"""Where the calibration views come from: ``NAME=PATH`` arguments (a folder of images or a video file),
board detection over them, and the choice of views for coverage and sharpness.

A folder's images are taken in natural order of their names (``img2`` before ``img10``); the view key
is the position in that order, so the n-th images of several folders form one synchronised set. A
video's view key is its frame number; ``step`` frames apart are examined (all of them for folders).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from trackerd.calibrate.boards import Board, Detection, detect_board
from trackerd.errors import InputError
from trackerd.formats.calibration import natural_key

__all__ = ["IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "CameraSource", "parse_sources", "iter_images", "detect_views",
           "select_views", "coverage", "COVERAGE_GRID"]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")

#: Coverage is the fraction of the cells of this grid over the image that hold a detected corner.
COVERAGE_GRID = 10


@dataclass(frozen=True)
class CameraSource:
    """One ``NAME=PATH`` argument."""

    name: str
    path: Path

    @property
    def is_video(self) -> bool:
        return self.path.is_file()


def parse_sources(items: list[str], what: str = "NAME=PATH") -> list[CameraSource]:
    """``["cam01=path/to/folder", "cam02=cam02.mp4"]`` -> sources; every path must exist, names unique."""
    out: list[CameraSource] = []
    for it in items:
        name, sep, path = str(it).partition("=")
        if not sep or not name.strip() or not path.strip():
            raise InputError(None, what, "NAME=PATH (a camera name, '=', a folder of images or a video file)", it)
        p = Path(path)
        if not p.exists():
            raise InputError(p, name, "an existing folder of images or video file", "no such file or folder")
        if p.is_file() and p.suffix.lower() not in VIDEO_SUFFIXES:
            raise InputError(p, name, f"a folder of images or a video ({', '.join(VIDEO_SUFFIXES)})", p.suffix)
        if any(s.name == name for s in out):
            raise InputError(None, what, "one PATH per camera name", f"{name} given twice")
        out.append(CameraSource(name.strip(), p))
    if not out:
        raise InputError(None, what, "at least one camera NAME=PATH", "none")
    return out


def _folder_images(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    if not files:
        raise InputError(folder, "images", f"image files ({', '.join(IMAGE_SUFFIXES)}) in the folder", "none")
    return sorted(files, key=lambda p: natural_key(p.name))


def count_views(src: CameraSource) -> int:
    """Images in the folder, or frames the video says it has (a container estimate)."""
    if not src.is_video:
        return len(_folder_images(src.path))
    cap = cv2.VideoCapture(str(src.path))
    try:
        if not cap.isOpened():
            raise InputError(src.path, src.name, "a video that OpenCV can open", "unreadable")
        return int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()


def iter_images(src: CameraSource, *, step: int = 1, keys: set[str] | None = None) -> Iterator[tuple[str, str, np.ndarray]]:
    """(key, source label, BGR image) for every ``step``-th view of a source (only ``keys`` if given)."""
    if not src.is_video:
        for k, p in enumerate(_folder_images(src.path)):
            if k % step or (keys is not None and str(k) not in keys):
                continue
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise InputError(p, src.name, "an image file that OpenCV can decode", "undecodable")
            yield str(k), str(p), img
        return
    cap = cv2.VideoCapture(str(src.path))
    if not cap.isOpened():
        raise InputError(src.path, src.name, "a video that OpenCV can open", "unreadable")
    try:
        k = 0
        while True:
            if k % step == 0 and (keys is None or str(k) in keys):
                ok, img = cap.read()
                if not ok:
                    break
                yield str(k), f"{src.path}#{k}", img
            elif not cap.grab():
                break
            k += 1
    finally:
        cap.release()


def detect_views(src: CameraSource, board: Board, *, step: int = 1, keys: set[str] | None = None,
                 size: tuple[int, int] | None = None) -> tuple[list[Detection], tuple[int, int], int]:
    """Detect the board in a source's views. Returns (detections, image size (w, h), views examined).

    Every image of one camera must have the same size (``size``, if given, too): a mix means two
    cameras' images in one folder.
    """
    dets: list[Detection] = []
    seen = 0
    for key, label, img in iter_images(src, step=step, keys=keys):
        h, w = img.shape[:2]
        if size is None:
            size = (w, h)
        elif (w, h) != tuple(size):
            raise InputError(label, src.name, f"images of one size ({size[0]}x{size[1]}) per camera", f"{w}x{h}")
        seen += 1
        d = detect_board(img, board, source=label, key=key)
        if d is not None:
            dets.append(d)
    if seen == 0:
        raise InputError(src.path, src.name, "at least one image or video frame", "none")
    return dets, size, seen


def coverage(dets: list[Detection], size: tuple[int, int], grid: int = COVERAGE_GRID) -> float:
    """Fraction of a ``grid`` x ``grid`` partition of the image holding at least one detected corner."""
    w, h = size
    cells = np.zeros((grid, grid), bool)
    for d in dets:
        gx = np.clip((d.corners[:, 0] + 0.5) * grid / w, 0, grid - 1).astype(int)
        gy = np.clip((d.corners[:, 1] + 0.5) * grid / h, 0, grid - 1).astype(int)
        cells[gy, gx] = True
    return float(cells.mean())


def _cells(d: Detection, size: tuple[int, int], grid: int) -> set[int]:
    w, h = size
    gx = np.clip((d.corners[:, 0] + 0.5) * grid / w, 0, grid - 1).astype(int)
    gy = np.clip((d.corners[:, 1] + 0.5) * grid / h, 0, grid - 1).astype(int)
    return set((gy * grid + gx).tolist())


def _tilt(d: Detection) -> np.ndarray:
    """A cheap stand-in for the board's orientation: the unit directions of its first row and column
    in the image, and the foreshortening ratio of its sides (affine approximation of the homography)."""
    c = d.corners
    A = np.c_[np.ones(len(c)), c[:, 0] - c[:, 0].mean(), c[:, 1] - c[:, 1].mean()]
    return np.linalg.lstsq(A, c - c.mean(axis=0), rcond=None)[0][1:].ravel() if len(c) >= 3 else np.zeros(4)


def select_views(dets: list[Detection], size: tuple[int, int], max_views: int, *,
                 min_sharpness_ratio: float = 0.35) -> tuple[list[Detection], dict]:
    """Pick at most ``max_views`` detections that cover the image well and are sharp.

    Nothing is dropped when there are no more than ``max_views`` detections. Otherwise views whose
    sharpness (variance of the Laplacian over the board) is under ``min_sharpness_ratio`` times the
    median are dropped as motion-blurred, the least sharp first and no more than the surplus over
    ``max_views`` (the measure falls with the board's size in the image, so it only compares views of a
    video, near in time and scale, fairly). Then, greedily, the view adding most new cells of the
    coverage grid (ties: the sharper, then the most different board orientation) until the budget is
    spent or no view adds a cell; the rest of the budget goes to the views whose orientation differs
    most from those chosen. Returns (chosen views in their original order, counts for the report).
    """
    stats = {"detected": len(dets), "blurred": 0, "not_chosen": 0}
    if len(dets) <= max_views:
        return list(dets), stats
    sharp = np.array([d.sharpness for d in dets])
    med = float(np.median(sharp))
    blurred = [i for i in np.argsort(sharp, kind="stable") if med > 0 and sharp[i] < min_sharpness_ratio * med]
    blurred = set(blurred[:len(dets) - max_views])
    keep = [d for i, d in enumerate(dets) if i not in blurred]
    stats["blurred"] = len(blurred)
    if len(keep) <= max_views:
        return keep, stats
    grid = COVERAGE_GRID
    cells = [_cells(d, size, grid) for d in keep]
    tilts = np.array([_tilt(d) for d in keep])
    chosen: list[int] = []
    covered: set[int] = set()
    left = set(range(len(keep)))

    def novelty(i: int) -> float:
        if not chosen:
            return 0.0
        return float(np.min(np.linalg.norm(tilts[chosen] - tilts[i], axis=1)))

    while left and len(chosen) < max_views:
        best = max(left, key=lambda i: (len(cells[i] - covered), keep[i].sharpness >= med, novelty(i)))
        if len(cells[best] - covered) == 0:
            break
        chosen.append(best)
        covered |= cells[best]
        left.discard(best)
    while left and len(chosen) < max_views:
        best = max(left, key=novelty)
        chosen.append(best)
        left.discard(best)
    stats["not_chosen"] = len(keep) - len(chosen)
    return [keep[i] for i in sorted(chosen)], stats
