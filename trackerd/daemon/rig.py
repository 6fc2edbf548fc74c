"""The rig a configuration describes: cameras, their sources and calibration, the body and the devices the
tracker runs on, resolved before any thread starts."""
from __future__ import annotations


import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from trackerd.model.body import BodyDims, get_body
from trackerd.model.camera import Camera
from trackerd.config import Config
from trackerd.errors import ConfigError, DeviceError


log = logging.getLogger(__name__)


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
