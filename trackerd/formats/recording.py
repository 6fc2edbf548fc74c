"""Recording folders: multi-camera videos (or image sequences), calibration, background plates and
optional ground truth, described by a ``manifest.yaml`` (format: docs/recordings.md).

:meth:`Recording.open` validates the whole manifest up front -- unknown keys, wrong types, missing
files, paths that escape the folder, cameras absent from the calibration, frame sizes that do not
match the calibration -- and raises :class:`~trackerd.errors.RecordingError` naming the manifest, the
key and what was expected. Heavy things (background images, ground truth) load on first use.

End of stream (:meth:`Recording.iter_frames`): by default frame sets are yielded while *every*
camera delivers a frame (the shortest stream); the trackers (``trackerd track``, and ``replay``
through the daemon's acquisition) go on until the *last* camera ends, a camera that ended earlier
missing from the sets after (``until_last``). Both stop at the manifest's ``frames`` if given. A
camera that ends early is logged as a warning naming the camera and the index.
"""
from __future__ import annotations

import json
import logging
import math
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
import yaml

from trackerd.model.body import DIM_FIELDS, JOINTS, NDOF, BodyDims, get_body
from trackerd.formats.calibration import check_image_size, load_calibration
from trackerd.model.camera import Camera
from trackerd.errors import ConfigError, RecordingError

__all__ = ["MANIFEST_NAME", "CameraEntry", "Recording", "write_manifest", "validate_manifest"]

log = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.yaml"
TOP_KEYS = {"fps", "calibration", "cameras", "ground_truth", "frames", "size", "source", "info", "body",
            "allow_outside"}
CAMERA_KEYS = {"name", "video", "images", "background", "timestamps", "start_number"}
SOURCES = ("synthetic", "real")
_PATTERN_RE = re.compile(r"%0?\d*d")
GT_KEYS = {"frame", "t", "joints", "state"}


@dataclass
class CameraEntry:
    """One camera of a recording: its calibration and its media (absolute paths)."""

    name: str
    camera: Camera                       # from the calibration, reconciled with the frame size
    video: Path | None = None
    images: str | None = None            # printf pattern of an absolute path, e.g. /rec/cam1/%06d.png
    start_number: int = 0                # first index of an image sequence
    background: Path | None = None
    timestamps: Path | None = None       # one capture time (s) per frame, one per line

    @property
    def media(self) -> str:
        return str(self.video) if self.video is not None else str(self.images)

    def image_path(self, index: int) -> str:
        return self.images % (self.start_number + index)


# ----------------------------------------------------------------------------- validation helpers
class _V:
    def __init__(self, manifest: Path):
        self.m = manifest
        self.root = manifest.parent

    def err(self, key: str, expected: str, got: Any = None) -> RecordingError:
        return RecordingError(self.m, key, expected, got)

    def number(self, v, key: str, lo: float, hi: float, what: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo < v <= hi:
            raise self.err(key, what, v)
        return float(v)

    def integer(self, v, key: str, lo: int, what: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise self.err(key, what, v)
        return int(v)

    def string(self, v, key: str, what: str) -> str:
        if not isinstance(v, str) or not v.strip():
            raise self.err(key, what, v)
        return v

    def path(self, v, key: str, allow_outside: bool, what: str) -> Path:
        s = self.string(v, key, what)
        if "\0" in s:
            raise self.err(key, what, s)
        p = Path(s)
        if len(s) > 4000 or any(len(part.encode("utf-8", "surrogatepass")) > 255 for part in p.parts):
            # the OS would refuse it with ENAMETOOLONG (an OSError from is_file(), not a clear error)
            raise self.err(key, f"{what}, each name at most 255 bytes", s)
        if p.is_absolute():
            log.info("%s: %s is an absolute path (%s)", self.m, key, s)
            return Path(os.path.normpath(p))
        full = Path(os.path.normpath(self.root / p))
        root = Path(os.path.normpath(self.root.absolute()))
        try:
            Path(os.path.normpath(full.absolute())).relative_to(root)
        except ValueError:
            if not allow_outside:
                raise self.err(key, "a path inside the recording folder (set allow_outside: true to allow "
                                    "'..' escapes)", s) from None
            log.info("%s: %s points outside the recording folder (%s)", self.m, key, s)
        return full


def validate_manifest(doc: Any, manifest: Path) -> dict:
    """Check a parsed manifest's structure and types (not the files); returns it normalised."""
    v = _V(manifest)
    if not isinstance(doc, dict):
        raise v.err("(top level)", "a mapping with fps, calibration, cameras", type(doc).__name__)
    unknown = sorted(set(map(str, doc)) - TOP_KEYS)
    if unknown:
        raise v.err(unknown[0] or "(top level)", f"one of {', '.join(sorted(TOP_KEYS))}", unknown[0])
    for k in ("fps", "calibration", "cameras"):
        if k not in doc:
            raise v.err(k, {"fps": "the frame rate (frames per second)",
                            "calibration": "the calibration file name",
                            "cameras": "a list of cameras"}[k], "missing")
    out: dict = {}
    out["fps"] = v.number(doc["fps"], "fps", 0.0, 10000.0, "a frame rate > 0 (frames per second)")
    allow = doc.get("allow_outside", False)
    if not isinstance(allow, bool):
        raise v.err("allow_outside", "true or false", allow)
    out["allow_outside"] = allow
    out["calibration"] = v.path(doc["calibration"], "calibration", allow, "the calibration file (a relative path)")
    cams = doc["cameras"]
    if not isinstance(cams, list) or not cams:
        raise v.err("cameras", "a non-empty list of {name, video | images, background}", cams)
    names = set()
    out["cameras"] = []
    for i, c in enumerate(cams):
        key = f"cameras[{i}]"
        if not isinstance(c, dict):
            raise v.err(key, "a mapping {name, video | images, background}", c)
        unk = sorted(set(map(str, c)) - CAMERA_KEYS)
        if unk:
            raise v.err(f"{key}.{unk[0]}", f"one of {', '.join(sorted(CAMERA_KEYS))}")
        name = v.string(c.get("name"), f"{key}.name", "the camera's name in the calibration")
        if name in names:
            raise v.err(f"{key}.name", "a name not used by another camera", name)
        names.add(name)
        e: dict = {"name": name}
        has_v, has_i = "video" in c, "images" in c
        if has_v == has_i:
            raise v.err(key, "exactly one of video (a file) or images (a pattern like cam1/%06d.png)",
                        sorted(k for k in ("video", "images") if k in c) or None)
        if has_v:
            e["video"] = v.path(c["video"], f"{key}.video", allow, "a video file (relative path)")
        else:
            pat = v.string(c["images"], f"{key}.images", "an image pattern like cam1/%06d.png")
            if len(_PATTERN_RE.findall(pat)) != 1 or pat.count("%") != 1:
                raise v.err(f"{key}.images", "a pattern with one integer field such as cam1/%06d.png", pat)
            e["images"] = str(v.path(pat, f"{key}.images", allow, "an image pattern (relative path)"))
        if "start_number" in c:
            if not has_i:
                raise v.err(f"{key}.start_number", "start_number only with images")
            e["start_number"] = v.integer(c["start_number"], f"{key}.start_number", 0, "an integer >= 0")
        for k in ("background", "timestamps"):
            if k in c:
                e[k] = v.path(c[k], f"{key}.{k}", allow, f"a {k} file (relative path)")
        out["cameras"].append(e)
    if "ground_truth" in doc and doc["ground_truth"] is not None:
        out["ground_truth"] = v.path(doc["ground_truth"], "ground_truth", allow, "a ground-truth .jsonl file")
    if "frames" in doc:
        out["frames"] = v.integer(doc["frames"], "frames", 1, "the number of frames (an integer >= 1)")
    if "size" in doc:
        s = doc["size"]
        if (not isinstance(s, list) or len(s) != 2
                or any(isinstance(x, bool) or not isinstance(x, int) or x <= 0 for x in s)):
            raise v.err("size", "[width, height] in pixels (positive integers)", s)
        out["size"] = (int(s[0]), int(s[1]))
    if "source" in doc:
        if doc["source"] not in SOURCES:
            raise v.err("source", f"one of {', '.join(SOURCES)}", doc["source"])
        out["source"] = doc["source"]
    if "info" in doc:
        if not isinstance(doc["info"], dict):
            raise v.err("info", "a mapping of free-form notes", doc["info"])
        out["info"] = doc["info"]
    if "body" in doc:
        out["body"] = _validate_body(v, doc["body"])
    return out


def _validate_body(v: _V, b: Any) -> BodyDims:
    if not isinstance(b, dict):
        raise v.err("body", "a mapping {preset, height, dims}", b)
    unk = sorted(set(map(str, b)) - {"preset", "height", "dims"})
    if unk:
        raise v.err(f"body.{unk[0]}", "one of preset, height, dims")
    preset = b.get("preset", "body")
    if not isinstance(preset, str):
        raise v.err("body.preset", "a preset name", preset)
    dims = b.get("dims")
    if dims is None:
        h = b.get("height")
        if h is not None:
            h = v.number(h, "body.height", 0.5, 2.6, "a height in metres (0.5..2.6)")
        try:
            return get_body(preset, height=h)
        except ConfigError as e:  # from the preset loader: report it against the manifest
            raise v.err("body.preset", "a known body preset", f"{preset} ({e})") from None
    if not isinstance(dims, dict):
        raise v.err("body.dims", "a mapping of BodyDims fields (metres)", dims)
    vals = {}
    for k, x in dims.items():
        if k not in DIM_FIELDS or k == "height":
            raise v.err(f"body.dims.{k}", "a BodyDims field (see docs/body-model.md)")
        vals[k] = v.number(x, f"body.dims.{k}", 0.0, 3.0, "a positive length in metres (0 < x <= 3)")
    body = BodyDims(name=preset, **vals)
    return replace(body, height=body.model_height())


# ----------------------------------------------------------------------------- the recording
@dataclass
class Recording:
    """An opened, validated recording folder. See the module docstring and docs/recordings.md."""

    root: Path
    manifest_path: Path
    fps: float
    entries: list[CameraEntry]
    calibration_path: Path
    ground_truth_path: Path | None = None
    frames: int | None = None
    size: tuple[int, int] | None = None
    source: str = "real"
    info: dict = field(default_factory=dict)
    body_dims: BodyDims | None = None
    _backgrounds: dict = field(default_factory=dict, repr=False)
    _gt: list | None = field(default=None, repr=False)

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, path: str | Path, *, check_media: bool = True) -> "Recording":
        """Open a recording folder (or its manifest file) and validate it.

        ``check_media``: open each video (or the first image) to check that it exists, decodes and has
        the calibrated size (through :func:`trackerd.formats.calibration.check_image_size`).
        """
        p = Path(path)
        manifest = p / MANIFEST_NAME if p.is_dir() else p
        if not manifest.is_file():
            raise RecordingError(manifest, "(file)", f"a recording folder with {MANIFEST_NAME} (or a manifest file)",
                                 "missing")
        try:
            text = manifest.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise RecordingError(manifest, "(file)", "a readable UTF-8 YAML file", str(e)) from None
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise RecordingError(manifest, "(syntax)", "valid YAML (safe subset)", str(e).splitlines()[0]) from None
        except (ValueError, TypeError, IndexError, OverflowError, RecursionError) as e:   # `!!int 1e` etc.
            raise RecordingError(manifest, "(syntax)", "valid YAML with valid scalar values",
                                 f"{type(e).__name__}: {e}") from None
        m = validate_manifest(doc, manifest)
        v = _V(manifest)
        cal = m["calibration"]
        if not cal.is_file():
            raise v.err("calibration", "an existing calibration file", str(cal))
        cams = {c.name: c for c in load_calibration(cal)}
        entries = []
        for i, e in enumerate(m["cameras"]):
            key = f"cameras[{i}]"
            if e["name"] not in cams:
                raise v.err(f"{key}.name", f"a camera of {cal.name} ({', '.join(sorted(cams))})", e["name"])
            ent = CameraEntry(e["name"], cams[e["name"]], e.get("video"), e.get("images"),
                              e.get("start_number", 0), e.get("background"), e.get("timestamps"))
            if ent.video is not None and not ent.video.is_file():
                raise v.err(f"{key}.video", "an existing video file", str(ent.video))
            if ent.images is not None:
                folder = Path(ent.images).parent
                if not folder.is_dir():
                    raise v.err(f"{key}.images", "an existing image folder", str(folder))
                if "start_number" not in e:
                    ent.start_number = next((k for k in (0, 1) if os.path.isfile(ent.images % k)), 0)
                if not os.path.isfile(ent.image_path(0)):
                    raise v.err(f"{key}.images", "an image for the first frame", ent.image_path(0))
            for k in ("background", "timestamps"):
                fp = getattr(ent, k)
                if fp is not None and not fp.is_file():
                    raise v.err(f"{key}.{k}", f"an existing {k} file", str(fp))
            if check_media:
                w, h = _media_size(ent, v, key)
                ent.camera = check_image_size(ent.camera, w, h, ent.media)
            entries.append(ent)
        unused = sorted(set(cams) - {e.name for e in entries})
        if unused:
            log.info("%s: calibration cameras not in the manifest (ignored): %s", manifest, ", ".join(unused))
        gt = m.get("ground_truth")
        if gt is not None and not gt.is_file():
            raise v.err("ground_truth", "an existing ground-truth file", str(gt))
        return cls(root=manifest.parent, manifest_path=manifest, fps=m["fps"], entries=entries,
                   calibration_path=cal, ground_truth_path=gt, frames=m.get("frames"), size=m.get("size"),
                   source=m.get("source", "real"), info=m.get("info", {}), body_dims=m.get("body"))

    # ------------------------------------------------------------------ accessors
    @property
    def cameras(self) -> list[Camera]:
        return [e.camera for e in self.entries]

    @property
    def camera_names(self) -> list[str]:
        return [e.name for e in self.entries]

    def _entry(self, cam: int | str) -> CameraEntry:
        if isinstance(cam, str):
            for e in self.entries:
                if e.name == cam:
                    return e
            raise KeyError(cam)
        return self.entries[cam]

    def background(self, cam: int | str) -> np.ndarray | None:
        """The camera's clean background plate (H, W, 3) uint8 BGR, or None; loaded once, then cached."""
        e = self._entry(cam)
        if e.background is None:
            return None
        if e.name not in self._backgrounds:
            img = cv2.imread(str(e.background), cv2.IMREAD_COLOR)
            if img is None:
                raise RecordingError(self.manifest_path, f"cameras[{self.entries.index(e)}].background",
                                     "a readable image file", str(e.background))
            if (img.shape[1], img.shape[0]) != (e.camera.width, e.camera.height):
                raise RecordingError(self.manifest_path, f"cameras[{self.entries.index(e)}].background",
                                     f"a {e.camera.width}x{e.camera.height} image like the camera's frames",
                                     f"{img.shape[1]}x{img.shape[0]}")
            self._backgrounds[e.name] = img
        return self._backgrounds[e.name]

    def backgrounds(self) -> list[np.ndarray | None]:
        return [self.background(i) for i in range(len(self.entries))]

    def timestamps(self, cam: int | str) -> np.ndarray | None:
        """Per-frame capture times in seconds from the camera's timestamps file, or None."""
        e = self._entry(cam)
        if e.timestamps is None:
            return None
        vals: list[float] = []
        for n, line in enumerate(e.timestamps.read_text(encoding="utf-8").splitlines(), 1):
            s = line.split("#", 1)[0].strip()
            if not s:
                continue
            try:
                t = float(s)
            except ValueError:
                raise RecordingError(e.timestamps, f"line {n}", "a capture time in seconds", s) from None
            if not math.isfinite(t) or (vals and t < vals[-1]):
                raise RecordingError(e.timestamps, f"line {n}", "finite, non-decreasing times", s)
            vals.append(t)
        return np.array(vals)

    def body(self) -> BodyDims | None:
        """The body the recording was made with (synthetic recordings), or None."""
        return self.body_dims

    # ------------------------------------------------------------------ ground truth
    @property
    def has_ground_truth(self) -> bool:
        return self.ground_truth_path is not None

    @property
    def ground_truth(self) -> list[dict]:
        """Ground-truth records ({frame, t?, joints {name: [x, y, z]}, state?}), validated on first use."""
        if self._gt is None:
            self._gt = [] if self.ground_truth_path is None else load_ground_truth(self.ground_truth_path)
        return self._gt

    def ground_truth_joints(self) -> np.ndarray:
        """(F, 16, 3) ground-truth joints in trackerd.model.body.JOINTS order (metres)."""
        gt = self.ground_truth
        if not gt:
            return np.zeros((0, len(JOINTS), 3))
        return np.array([[r["joints"][n] for n in JOINTS] for r in gt], dtype=np.float64)

    def ground_truth_frames(self) -> np.ndarray:
        return np.array([r["frame"] for r in self.ground_truth], dtype=np.int64)

    def ground_truth_states(self) -> np.ndarray | None:
        """(F, 26) ground-truth states, or None if the file has none."""
        gt = self.ground_truth
        if not gt or any("state" not in r for r in gt):
            return None
        return np.array([r["state"] for r in gt], dtype=np.float64)

    # ------------------------------------------------------------------ frames
    def iter_frames(self, start: int = 0, stop: int | None = None,
                    until_last: bool = False) -> Iterator[list[np.ndarray | None]]:
        """Yield per-frame lists of BGR images (one per camera, manifest order) from frame ``start``.

        Ends at ``stop``, at the manifest's ``frames``, or when the cameras run out of frames: by
        default at the first index where any camera has none (every list is complete); with
        ``until_last`` at the index where the last camera has none, a camera that ended earlier
        giving None from then on (the tracking rule: ``trackerd track`` and ``replay`` go on without
        it). A camera that ends before the others or before ``frames`` is logged as a warning naming
        the camera and the index.
        """
        end = self.frames
        if stop is not None:
            end = stop if end is None else min(end, stop)
        readers = [_Reader(e) for e in self.entries]
        ended: set[int] = set()
        try:
            for r in readers:
                r.skip(start)
            i = start
            while end is None or i < end:
                imgs = [None if k in ended else r.read() for k, r in enumerate(readers)]
                new = [k for k, im in enumerate(imgs) if im is None and k not in ended]
                if new:
                    names = ", ".join(self.entries[k].name for k in new)
                    last = len(ended) + len(new) == len(imgs)
                    if self.frames is not None and i < self.frames:
                        log.warning("%s: camera(s) %s ended at frame %d before the manifest's %d frames%s",
                                    self.manifest_path, names, i, self.frames,
                                    "; the frame sets go on without it" if until_last and not last else "")
                    elif not last:
                        log.warning("%s: camera(s) %s ended at frame %d; the others have more frames%s",
                                    self.manifest_path, names, i,
                                    " (the frame sets go on without it)" if until_last else "")
                    ended.update(new)
                    if not until_last or last:
                        return
                for k, (im, e) in enumerate(zip(imgs, self.entries)):
                    if im is not None and (im.shape[1], im.shape[0]) != (e.camera.width, e.camera.height):
                        raise RecordingError(e.media, f"frame {i}",
                                             f"{e.camera.width}x{e.camera.height} pixels",
                                             f"{im.shape[1]}x{im.shape[0]}")
                yield imgs
                i += 1
        finally:
            for r in readers:
                r.close()


class _Reader:
    """Sequential frames of one camera (video or image sequence); None at the end."""

    def __init__(self, e: CameraEntry):
        self.e = e
        self.k = 0
        self.cap = None
        if e.video is not None:
            self.cap = cv2.VideoCapture(str(e.video), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
            if not self.cap.isOpened():
                raise RecordingError(e.video, "(file)", "a video that OpenCV/FFmpeg can open")

    def skip(self, n: int) -> None:
        for _ in range(n):
            if self.cap is not None:
                if not self.cap.grab():
                    return
            self.k += 1

    def read(self) -> np.ndarray | None:
        if self.cap is not None:
            ok, img = self.cap.read()
            if not ok:
                return None
        else:
            p = self.e.image_path(self.k)
            if not os.path.isfile(p):
                return None
            img = cv2.imread(p, cv2.IMREAD_COLOR)
            if img is None:
                raise RecordingError(p, "(file)", "a readable image")
        self.k += 1
        return img

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


def _media_size(e: CameraEntry, v: _V, key: str) -> tuple[int, int]:
    """(width, height) of a camera's frames, from the first decoded frame."""
    if e.video is not None:
        cap = cv2.VideoCapture(str(e.video), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        try:
            ok, img = cap.read() if cap.isOpened() else (False, None)
        finally:
            cap.release()
        if not ok:
            raise v.err(f"{key}.video", "a video that OpenCV/FFmpeg can open and decode", str(e.video))
    else:
        img = cv2.imread(e.image_path(0), cv2.IMREAD_COLOR)
        if img is None:
            raise v.err(f"{key}.images", "readable images", e.image_path(0))
    return int(img.shape[1]), int(img.shape[0])


def load_ground_truth(path: Path) -> list[dict]:
    """Read and validate a ground_truth.jsonl file (one JSON object per line)."""
    out = []
    last = -1
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            where = f"line {n}"
            try:
                r = json.loads(line)
            except json.JSONDecodeError as e:
                raise RecordingError(path, where, "a JSON object", str(e)) from None
            if not isinstance(r, dict):
                raise RecordingError(path, where, "a JSON object {frame, joints, state}", type(r).__name__)
            unk = sorted(set(r) - GT_KEYS)
            if unk:
                raise RecordingError(path, f"{where}.{unk[0]}", f"one of {', '.join(sorted(GT_KEYS))}")
            f = r.get("frame")
            if isinstance(f, bool) or not isinstance(f, int) or f <= last:
                raise RecordingError(path, f"{where}.frame", f"an integer frame index > {last}", f)
            last = f
            j = r.get("joints")
            if not isinstance(j, dict):
                raise RecordingError(path, f"{where}.joints", "a mapping {joint: [x, y, z]}", j)
            for name in JOINTS:
                p = j.get(name)
                if (not isinstance(p, list) or len(p) != 3
                        or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                               for x in p)):
                    raise RecordingError(path, f"{where}.joints.{name}", "[x, y, z] in metres (finite)", p)
            extra = sorted(set(j) - set(JOINTS))
            if extra:
                raise RecordingError(path, f"{where}.joints.{extra[0]}", f"one of {', '.join(JOINTS)}")
            if "state" in r:
                s = r["state"]
                if (not isinstance(s, list) or len(s) != NDOF
                        or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                               for x in s)):
                    raise RecordingError(path, f"{where}.state", f"{NDOF} finite numbers", s)
            if "t" in r:
                t = r["t"]
                if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
                    raise RecordingError(path, f"{where}.t", "a time in seconds", t)
            out.append(r)
    return out


def write_manifest(folder: str | Path, manifest: dict) -> Path:
    """Validate ``manifest`` and write it as ``folder/manifest.yaml`` (atomically). Returns the path."""
    folder = Path(folder)
    path = folder / MANIFEST_NAME
    validate_manifest(manifest, path)
    text = ("# trackerd recording manifest (docs/recordings.md)\n"
            + yaml.safe_dump(manifest, sort_keys=False, default_flow_style=None, width=120))
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
