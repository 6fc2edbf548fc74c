"""Where the frames of a synthetic recording go: one mp4v video or PNG image sequence per camera.

mp4v videos are verified by reading them back frame by frame (:meth:`VideoSink.close`); where this
OpenCV build cannot write them (:func:`mp4v_works`), PNG image sequences ``NAME/%06d.png`` stand in.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = ["VideoSink", "mp4v_works", "count_video_frames"]


class VideoSink:
    """Writes one camera's frames: an mp4v video, or a PNG image sequence ``NAME/%06d.png``."""

    def __init__(self, folder: Path, name: str, fps: float, size: tuple[int, int], fmt: str):
        self.folder, self.name, self.size, self.fmt = folder, name, size, fmt
        self.count = 0
        self.writer = None
        self.path = folder / f"{name}.mp4"
        if fmt == "mp4":
            self.writer = cv2.VideoWriter(str(self.path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"),
                                          float(fps), size)
            if not self.writer.isOpened():
                raise OSError(f"{self.path}: cannot open an mp4v VideoWriter")
        else:
            d = folder / name
            d.mkdir(parents=True, exist_ok=True)
            for old in d.glob("[0-9][0-9][0-9][0-9][0-9][0-9].png"):   # frames of an overwritten recording
                old.unlink()

    def write(self, img: np.ndarray) -> None:
        if self.writer is not None:
            self.writer.write(img)
        else:
            p = self.folder / self.name / f"{self.count:06d}.png"
            if not cv2.imwrite(str(p), img):
                raise OSError(f"cannot write {p}")
        self.count += 1

    def close(self) -> dict:
        """Finish, verify that the video reads back with every frame; returns the manifest media key."""
        if self.fmt == "png":
            return {"images": f"{self.name}/%06d.png"}
        if self.writer is not None:
            self.writer.release()
            self.writer = None
        n = count_video_frames(self.path, self.size)
        if n != self.count:
            raise OSError(f"{self.path}: reads back {n} of {self.count} frames (try --format png)")
        return {"video": self.path.name}


def mp4v_works(folder: Path, size: tuple[int, int], fps: float) -> bool:
    """Whether this OpenCV build writes mp4v videos that read back frame-exactly (a 3-frame probe)."""
    probe = folder / ".mp4v-probe.mp4"
    try:
        w = cv2.VideoWriter(str(probe), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
        if not w.isOpened():
            return False
        for k in range(3):
            w.write(np.full((size[1], size[0], 3), 60 * k, np.uint8))
        w.release()
        return count_video_frames(probe, size) == 3
    except cv2.error:
        return False
    finally:
        if probe.exists():
            probe.unlink()


def count_video_frames(path: Path, size: tuple[int, int]) -> int:
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        return -1
    n = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if frame.shape[1] != size[0] or frame.shape[0] != size[1]:
                return -1
            n += 1
    finally:
        cap.release()
    return n
