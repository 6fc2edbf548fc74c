"""2D keypoint detectors for evaluating a track against its own views, and their cache.

Every detector answers one question: where, in this camera's full-resolution image of this frame,
are the 13 compared points (:data:`KEYPOINTS`: the pelvis and the shoulders, elbows, wrists, hips,
knees and ankles)? The pelvis is the midpoint of the hips on both sides (the model's root lies
exactly there); the model's neck and head top have no counterpart in common detectors and are not
compared.

* :class:`MediaPipePose` -- MediaPipe Pose (the ``mediapipe`` wheel, optional extra
  ``trackerd[keypoints]``), the solution API with the full landmark model, which ships inside the
  wheel: nothing is downloaded at run time. Each image is detected on its own
  (``static_image_mode``), so no detection leans on the previous frame. It finds one person per
  image; with other people in view it is given a crop around the subject (``box``).
* :class:`ProjectedTruth` -- the ground-truth joints of a synthetic recording projected into each
  camera (optionally with pixel noise): the detector whose answer is known, for tests and for
  checking the measures themselves.

:class:`KeypointCache` keeps what a detector found, per recording, in one ``.npz`` file keyed by
camera, frame and crop box, so that evaluating another run of the same recording costs no detection.
"""
from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from trackerd.errors import ConfigError, InputError
from trackerd.model.body import JOINT_INDEX

__all__ = ["KEYPOINTS", "KEYPOINT_INDEX", "MEDIAPIPE_LANDMARKS", "Keypoints", "KeypointDetector",
           "MediaPipePose", "ProjectedTruth", "KeypointCache", "make_detector", "DETECTORS"]

log = logging.getLogger(__name__)

#: The compared points, as trackerd joint names (trackerd.model.body.JOINTS).
KEYPOINTS = ("pelvis", "l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist",
             "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle")
#: Their indices into trackerd.model.body.JOINTS (a tracked (16, 3) joint array).
KEYPOINT_INDEX = np.array([JOINT_INDEX[n] for n in KEYPOINTS])
#: MediaPipe Pose landmark(s) for each compared point (the subject's own left and right, as in
#: MediaPipe); two landmarks mean their midpoint.
MEDIAPIPE_LANDMARKS: dict[str, tuple[int, ...]] = {
    "pelvis": (23, 24), "l_shoulder": (11,), "l_elbow": (13,), "l_wrist": (15,), "r_shoulder": (12,),
    "r_elbow": (14,), "r_wrist": (16,), "l_hip": (23,), "l_knee": (25,), "l_ankle": (27,), "r_hip": (24,),
    "r_knee": (26,), "r_ankle": (28,),
}

Box = tuple[int, int, int, int]   # x0, y0, x1, y1 in full-resolution pixels (x1, y1 exclusive)


@dataclass
class Keypoints:
    """One detection: ``xy`` (13, 2) full-resolution pixels (NaN where nothing was found) and
    ``score`` (13,) in [0, 1] (the detector's visibility or confidence; 0 where nothing was found)."""

    xy: np.ndarray
    score: np.ndarray

    @classmethod
    def none(cls) -> "Keypoints":
        return cls(np.full((len(KEYPOINTS), 2), np.nan, np.float32), np.zeros(len(KEYPOINTS), np.float32))


@runtime_checkable
class KeypointDetector(Protocol):
    """What :func:`trackerd.quality.views.evaluate_views` needs of a detector.

    ``cache_id``: a file-name-safe identity of the detector and its settings (the cache key), or
    None for a detector whose answers are not cached. ``needs_images``: whether :meth:`detect`
    looks at ``image`` (if not, it is passed None and no video is decoded).
    """

    cache_id: str | None
    needs_images: bool

    def detect(self, image: np.ndarray | None, box: Box | None, *, camera: int, frame: int) -> Keypoints:
        """The 13 points in ``image`` (BGR, full resolution), looked for inside ``box`` (None: the whole image)."""
        ...


class MediaPipePose:
    """MediaPipe Pose (solution API, ``model_complexity`` 1: the full landmark model inside the wheel).

    Raises :class:`~trackerd.errors.ConfigError` when mediapipe is not installed, naming the extra.
    """

    needs_images = True

    def __init__(self, model_complexity: int = 1, min_detection_confidence: float = 0.5, *,
                 central: float = 0.5, tries: int = 3):
        try:
            import mediapipe as mp
        except ImportError as e:
            raise ConfigError(None, "detector", "the mediapipe package for the 'mediapipe' detector "
                              "(pip install 'trackerd[keypoints]')", f"not importable: {e}") from None
        if model_complexity not in (0, 1):
            # complexity 2 (the heavy model) is not inside the wheel; mediapipe would download it
            raise ConfigError(None, "model_complexity", "0 or 1 (the landmark models inside the wheel)",
                              model_complexity)
        if not 0.0 < central <= 1.0 or tries < 1:
            raise ConfigError(None, "central / tries", "a fraction in (0, 1] and a whole number >= 1", (central, tries))
        self.model_complexity = int(model_complexity)
        self.central, self.tries = float(central), int(tries)
        self.cache_id = f"mediapipe-{mp.__version__}-c{self.model_complexity}-s{round(100 * self.central)}x{self.tries}"
        self._mp, self._min_conf, self._seg = mp, float(min_detection_confidence), None
        self._pose = mp.solutions.pose.Pose(static_image_mode=True, model_complexity=self.model_complexity,
                                            enable_segmentation=False, min_detection_confidence=self._min_conf)

    def _find(self, pose, image, box):
        """(landmarks (33, 2) full-image pixels, visibilities (33,), result) of the subject inside
        ``box``, or None. With a box smaller than the image, the person found must have the midpoint
        of the hips in the box's central part (the middle ``central`` of its width and height: the box
        is centred on the subject); another person found instead is painted over (grey, the hull of
        the landmarks widened by a tenth of the box's height) and the crop is detected again,
        ``tries`` times at most."""
        import cv2
        if image is None or image.ndim != 3 or image.shape[2] != 3:
            raise InputError(None, "image", "an HxWx3 BGR image", getattr(image, "shape", None))
        h, w = image.shape[:2]
        x0, y0, x1, y1 = (0, 0, w, h) if box is None else box
        crop = np.ascontiguousarray(image[y0:y1, x0:x1, ::-1])   # RGB
        if crop.size == 0:
            return None
        cw, ch = x1 - x0, y1 - y0
        check = (x0, y0, x1, y1) != (0, 0, w, h)
        lo, hi = 0.5 - self.central / 2, 0.5 + self.central / 2
        for _ in range(self.tries if check else 1):
            res = pose.process(crop)
            if not res.pose_landmarks:
                return None
            lm = res.pose_landmarks.landmark
            pts = np.array([(p.x * cw, p.y * ch) for p in lm])
            hip = pts[[23, 24]].mean(axis=0)
            if not check or (lo * cw <= hip[0] <= hi * cw and lo * ch <= hip[1] <= hi * ch):
                return pts + (x0, y0), np.array([float(p.visibility) for p in lm]), res
            crop = crop.copy()
            hull = cv2.convexHull(np.round(pts).astype(np.int32))
            cv2.fillConvexPoly(crop, hull, (128, 128, 128))
            cv2.polylines(crop, [hull], True, (128, 128, 128), max(1, int(0.1 * ch)))
        return None

    def people(self, image, box=None, n: int = 3, segmentation: bool = False) -> list:
        """Up to ``n`` people inside ``box``: each found is painted over before the next is looked for.
        Each is (landmarks (33, 2) full-image pixels, visibilities (33,), mask (H, W) float32 or None)."""
        import cv2
        if segmentation and self._seg is None:
            self._seg = self._mp.solutions.pose.Pose(static_image_mode=True, model_complexity=self.model_complexity,
                                                     enable_segmentation=True, min_detection_confidence=self._min_conf)
        pose = self._seg if segmentation else self._pose
        h, w = image.shape[:2]
        x0, y0, x1, y1 = (0, 0, w, h) if box is None else box
        crop = np.ascontiguousarray(image[y0:y1, x0:x1, ::-1])
        cw, ch = x1 - x0, y1 - y0
        out = []
        for _ in range(n):
            res = pose.process(crop)
            if not res.pose_landmarks:
                break
            pts = np.array([(p.x * cw, p.y * ch) for p in res.pose_landmarks.landmark])
            vis = np.array([float(p.visibility) for p in res.pose_landmarks.landmark])
            mask = None
            if segmentation and res.segmentation_mask is not None:
                mask = np.zeros((h, w), np.float32)
                mask[y0:y1, x0:x1] = res.segmentation_mask
            out.append((pts + (x0, y0), vis, mask))
            crop = crop.copy()
            hull = cv2.convexHull(np.round(pts).astype(np.int32))
            cv2.fillConvexPoly(crop, hull, (128, 128, 128))
            cv2.polylines(crop, [hull], True, (128, 128, 128), max(1, int(0.1 * ch)))
        return out

    def detect(self, image, box=None, *, camera: int = 0, frame: int = 0) -> Keypoints:
        """The subject's 13 points inside ``box`` (see :meth:`_find`); nobody accepted: no points."""
        found = self._find(self._pose, image, box)
        out = Keypoints.none()
        if found is None:
            return out
        pts, vis, _ = found
        for k, name in enumerate(KEYPOINTS):
            ids = list(MEDIAPIPE_LANDMARKS[name])
            out.xy[k] = pts[ids].mean(axis=0)
            out.score[k] = float(vis[ids].min())
        return out

    def person_mask(self, image, box=None) -> np.ndarray | None:
        """MediaPipe's segmentation of the subject found inside ``box`` (as :meth:`detect` finds him):
        float32 (H, W) in [0, 1] at the image's size (0 outside the box), or None."""
        if self._seg is None:
            self._seg = self._mp.solutions.pose.Pose(static_image_mode=True, model_complexity=self.model_complexity,
                                                     enable_segmentation=True,
                                                     min_detection_confidence=self._min_conf)
        found = self._find(self._seg, image, box)
        if found is None or found[2].segmentation_mask is None:
            return None
        h, w = image.shape[:2]
        x0, y0, x1, y1 = (0, 0, w, h) if box is None else box
        m = np.zeros((h, w), np.float32)
        m[y0:y1, x0:x1] = found[2].segmentation_mask
        return m

    def close(self):
        self._pose.close()
        if self._seg is not None:
            self._seg.close()


class ProjectedTruth:
    """The recording's ground-truth joints projected into its cameras (a detector with a known answer).

    ``noise_px``: Gaussian pixel noise (standard deviation) added per point, from ``seed``.
    """

    needs_images = False
    cache_id = None

    def __init__(self, recording, noise_px: float = 0.0, seed: int = 0):
        from trackerd.errors import RecordingError
        if not recording.has_ground_truth:
            raise RecordingError(recording.manifest_path, "ground_truth",
                                 "a recording with ground truth for the 'truth' detector")
        self._cams = recording.cameras
        self._joints = recording.ground_truth_joints()[:, KEYPOINT_INDEX]
        self._index = {int(f): i for i, f in enumerate(recording.ground_truth_frames())}
        self.noise_px = float(noise_px)
        self._rng = np.random.default_rng(seed)

    def detect(self, image, box=None, *, camera: int, frame: int) -> Keypoints:
        i = self._index.get(int(frame))
        if i is None:
            return Keypoints.none()
        cam = self._cams[camera]
        uv, z = cam.project(self._joints[i], return_depth=True)
        if self.noise_px > 0:
            uv = uv + self._rng.normal(0.0, self.noise_px, uv.shape)
        x0, y0, x1, y1 = (0, 0, cam.width, cam.height) if box is None else box
        seen = (z > 0.05) & (uv[:, 0] >= x0) & (uv[:, 0] < x1) & (uv[:, 1] >= y0) & (uv[:, 1] < y1)
        out = Keypoints.none()
        out.xy[seen] = uv[seen]
        out.score[seen] = 1.0
        return out


DETECTORS = ("mediapipe", "truth")


def make_detector(name: str, recording=None) -> KeypointDetector:
    """A detector by name: ``mediapipe`` or ``truth`` (needs ``recording``, with ground truth)."""
    if name == "mediapipe":
        return MediaPipePose()
    if name == "truth":
        if recording is None:
            raise ConfigError(None, "detector", "a recording for the 'truth' detector")
        return ProjectedTruth(recording)
    raise ConfigError(None, "detector", f"one of {', '.join(DETECTORS)}", name)


def _key(camera: int, frame: int, box: Box | None) -> str:
    return f"{camera}:{frame}:" + ("full" if box is None else ",".join(str(int(v)) for v in box))


class KeypointCache:
    """Detections of one detector on one recording, in ``folder/<cache_id>.npz``.

    :meth:`get` / :meth:`put` work in memory; :meth:`save` writes the file (temporary file, then
    rename: an interrupted save leaves the previous file intact). A damaged file is ignored with a
    warning and replaced at the next save (it is a cache, not data).
    """

    def __init__(self, folder: str | Path, cache_id: str):
        if not cache_id or any(c in cache_id for c in "/\\:") or cache_id.startswith("."):
            raise ConfigError(None, "cache_id", "a file-name-safe detector identity", cache_id)
        self.path = Path(folder) / f"{cache_id}.npz"
        self._data: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._dirty = False
        if self.path.is_file():
            try:
                with np.load(self.path, allow_pickle=False) as z:
                    keys, xy, score = z["keys"], z["xy"], z["score"]
                if xy.shape[1:] != (len(KEYPOINTS), 2) or score.shape != xy.shape[:2] or len(keys) != len(xy):
                    raise ValueError(f"arrays of shapes {xy.shape}, {score.shape}, {keys.shape}")
                self._data = {str(k): (xy[i], score[i]) for i, k in enumerate(keys)}
            except (OSError, ValueError, KeyError) as e:
                log.warning("%s: unreadable keypoint cache (%s); detecting afresh", self.path, e)

    def __len__(self) -> int:
        return len(self._data)

    def get(self, camera: int, frame: int, box: Box | None) -> Keypoints | None:
        hit = self._data.get(_key(camera, frame, box))
        return None if hit is None else Keypoints(hit[0].copy(), hit[1].copy())

    def put(self, camera: int, frame: int, box: Box | None, kp: Keypoints) -> None:
        self._data[_key(camera, frame, box)] = (np.asarray(kp.xy, np.float32), np.asarray(kp.score, np.float32))
        self._dirty = True

    def save(self) -> bool:
        """Write the file if anything was added; False (with a warning) when the folder is not writable."""
        if not self._dirty:
            return True
        keys = np.array(sorted(self._data))
        xy = np.stack([self._data[k][0] for k in keys]) if len(keys) else np.zeros((0, len(KEYPOINTS), 2), np.float32)
        score = np.stack([self._data[k][1] for k in keys]) if len(keys) else np.zeros((0, len(KEYPOINTS)), np.float32)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=self.path.stem + ".", suffix=".part", dir=self.path.parent)
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, keys=keys, xy=xy, score=score)
            os.replace(tmp, self.path)
        except OSError as e:
            log.warning("%s: keypoint cache not written (%s)", self.path, e)
            return False
        self._dirty = False
        return True
