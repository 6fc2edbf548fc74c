"""The input recorder: the raw frame sets the pipeline sees, written as a recording folder (videos,
calibration, manifest) by its own thread, so a capture can be re-tracked later."""
from __future__ import annotations


import json
import logging
import math
import queue
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from trackerd.model.body import BodyDims
from trackerd.model.camera import Camera
from trackerd.errors import ConfigError
from trackerd.records import FrameSet


log = logging.getLogger(__name__)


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
