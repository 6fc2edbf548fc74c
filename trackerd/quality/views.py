"""``trackerd eval --views``: how well a track agrees with the recording's own views, without ground truth.

Per camera and tracked frame (frames whose ``tracking_state`` is ``tracking``):

* **IoU** of the projected model with the silhouette: the tracker's ``camera_overlap`` in poses.jsonl
  (the silhouette the tracker saw; docs/outputs.md).
* **Reprojection against a 2D detector** (:mod:`trackerd.quality.keypoints`): each of the 13 compared
  points of the tracked skeleton is projected into the camera (full resolution, with the lens
  distortion) and compared with the detector's point where the detector's score is at least
  ``min_score``. The distance is reported in pixels and as a fraction of the **subject's image
  height**: the projected length of a vertical segment as tall as the tracked body (its leg, pelvis,
  torso and head lengths plus the ankle's height), standing under the tracked pelvis -- the subject's
  size in that view whatever his arms and legs do. **PCK** is the share of compared points within
  ``pck`` (default 5 %) of that height.
* **Limbs lost**: a limb (an arm: elbow and wrist; a leg: knee and ankle) *disagrees* with the detector
  in a view when one of its points that the detector sees is farther than ``disagree`` (default 10 %)
  of the subject's image height from it. A frame where a limb disagrees in at least ``lost_views``
  views (default 2) flags the limb; ``lost_frames`` (default 5) consecutive flagged frames are a
  *limb lost* stretch.

Over the track:

* **joint jitter**: the mean |second difference| of each joint per frame, in mm, over runs of three
  consecutive tracked frames (and the mean acceleration in m/s^2);
* **bone-length constancy**: the standard deviation and range of each bone's length over the tracked
  frames (the model's bones are rigid: anything but 0 means the body was exchanged during the track,
  which ``body_changes`` counts) and of the triangulated detector skeleton's arm and leg bones;
* **triangulation**: the detector's points of all views with score ``min_score`` or more intersected
  in 3D (least squares over the viewing rays; with three views or more the view that reprojects worst
  is dropped while it is off by more than ``disagree`` of the image height), and each tracked point's
  distance to it in mm -- an independent 3D reference.

The detector's answers are cached per recording (:class:`~trackerd.quality.keypoints.KeypointCache`)
so that evaluating another run of the same recording decodes and detects only what is new.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from trackerd.errors import ConfigError, RecordingError
from trackerd.model.body import BONES, JOINT_INDEX, JOINTS
from trackerd.quality.keypoints import KEYPOINT_INDEX, KEYPOINTS, KeypointCache, KeypointDetector, Keypoints

__all__ = ["LIMBS", "LIMB_JOINTS", "ViewQuality", "body_height", "subject_height_px", "crop_box", "pick_subject", "intersect_rays",
           "reprojection_px", "limbs_lost", "joint_jitter", "bone_constancy", "triangulate", "view_metrics",
           "detect_all", "evaluate_views"]

log = logging.getLogger(__name__)

#: The limbs of the "limb lost" flag, each with its compared points (names of KEYPOINTS).
LIMBS = {"l_arm": ("l_elbow", "l_wrist"), "r_arm": ("r_elbow", "r_wrist"),
         "l_leg": ("l_knee", "l_ankle"), "r_leg": ("r_knee", "r_ankle")}
#: The points of the issue's limb PCK (wrists, elbows, knees, ankles).
LIMB_JOINTS = tuple(j for pts in LIMBS.values() for j in pts)
_KP = {n: i for i, n in enumerate(KEYPOINTS)}
#: Arm and leg bones among the compared points (for the triangulated skeleton's constancy).
_KP_BONES = [("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"), ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"),
             ("l_hip", "l_knee"), ("l_knee", "l_ankle"), ("r_hip", "r_knee"), ("r_knee", "r_ankle")]
_SWAP = np.array([_KP[n.replace("l_", "#").replace("r_", "l_").replace("#", "r_")] for n in KEYPOINTS])
_ANKLE_HEIGHT = 0.07 / 0.43   # BodyDims: the ankle's height above the floor per lower-leg length


# ----------------------------------------------------------------------------- geometry
def body_height(joints: np.ndarray) -> np.ndarray:
    """Standing height (metres) of tracked skeletons (..., 16, 3): leg, pelvis, torso and head lengths
    plus the ankle's height (the model's proportion of it to the lower leg)."""
    J = np.asarray(joints, float)
    L = lambda a, b: np.linalg.norm(J[..., JOINT_INDEX[a], :] - J[..., JOINT_INDEX[b], :], axis=-1)  # noqa: E731
    lower = 0.5 * (L("l_knee", "l_ankle") + L("r_knee", "r_ankle"))
    upper = 0.5 * (L("l_hip", "l_knee") + L("r_hip", "r_knee"))
    return lower * (1 + _ANKLE_HEIGHT) + upper + L("pelvis", "lumbar") + L("lumbar", "neck") + L("neck", "head_top")


def subject_height_px(cam, joints: np.ndarray) -> float:
    """The subject's image height in ``cam``: a vertical segment of the body's standing height, from
    the floor under the tracked pelvis, projected (pixels; NaN when it is behind the camera)."""
    J = np.asarray(joints, float)
    h = float(body_height(J))
    pel = J[JOINT_INDEX["pelvis"]]
    legs = h - float(np.linalg.norm(J[JOINT_INDEX["pelvis"]] - J[JOINT_INDEX["lumbar"]])
                     + np.linalg.norm(J[JOINT_INDEX["lumbar"]] - J[JOINT_INDEX["neck"]])
                     + np.linalg.norm(J[JOINT_INDEX["neck"]] - J[JOINT_INDEX["head_top"]]))
    foot = np.array([pel[0], pel[1], pel[2] - legs])
    uv, z = cam.project(np.stack([foot, foot + (0.0, 0.0, h)]), return_depth=True)
    if np.any(z <= 0.05):
        return float("nan")
    return float(np.linalg.norm(uv[1] - uv[0]))


def crop_box(cam, joints: np.ndarray, height_px: float, margin: float = 0.2, grid: int = 32):
    """A box around the projected skeleton (16 joints), widened by ``margin`` of the subject's image
    height on every side and rounded outwards to multiples of ``grid`` pixels (so that nearby poses
    share a box and its cached detection); None when the skeleton is behind the camera or off the image."""
    uv, z = cam.project(np.asarray(joints, float), return_depth=True)
    if np.any(z <= 0.05) or not np.all(np.isfinite(uv)) or not np.isfinite(height_px):
        return None
    m = margin * height_px
    x0, y0 = np.floor((uv.min(axis=0) - m) / grid) * grid
    x1, y1 = np.ceil((uv.max(axis=0) + m) / grid) * grid
    x0, y0 = max(0, int(x0)), max(0, int(y0))
    x1, y1 = min(cam.width, int(x1)), min(cam.height, int(y1))
    if x1 - x0 < 16 or y1 - y0 < 16:
        return None
    return (x0, y0, x1, y1)


def reprojection_px(cams, joints: np.ndarray, det_xy: np.ndarray, det_score: np.ndarray,
                    min_score: float = 0.5) -> np.ndarray:
    """(F, C, 13) pixel distances of the tracked points (joints (F, 16, 3)) to the detector's points
    (det_xy (F, C, 13, 2), det_score (F, C, 13)); NaN where the detector's score is under ``min_score``."""
    F, C = det_xy.shape[:2]
    d = np.full((F, C, len(KEYPOINTS)), np.nan)
    P = np.asarray(joints, float)[:, KEYPOINT_INDEX]
    for c, cam in enumerate(cams):
        uv, z = cam.project(P.reshape(-1, 3), return_depth=True)
        uv = uv.reshape(F, len(KEYPOINTS), 2)
        z = z.reshape(F, len(KEYPOINTS))
        ok = (det_score[:, c] >= min_score) & np.all(np.isfinite(det_xy[:, c]), axis=-1) & (z > 0.05)
        dist = np.linalg.norm(uv - det_xy[:, c], axis=-1)
        d[:, c][ok] = dist[ok]
    return d


def _swapped_better(cams, joints, det_xy, det_score, height, radius, min_score) -> np.ndarray:
    """(F, C) bool: views where the detector's left and right exchanged agree with the track and
    the detector's own labels do not (the detector confused the sides: a back view, crossed legs)."""
    straight = reprojection_px(cams, joints, det_xy, det_score, min_score)
    swapped = reprojection_px(cams, joints, det_xy[:, :, _SWAP], det_score[:, :, _SWAP], min_score)
    lim = [_KP[j] for j in LIMB_JOINTS]
    thr = radius * height[..., None]
    with np.errstate(invalid="ignore"):
        a = np.nanmean(np.where(np.isfinite(straight[..., lim]), straight[..., lim] <= thr, np.nan), axis=-1)
        b = np.nanmean(np.where(np.isfinite(swapped[..., lim]), swapped[..., lim] <= thr, np.nan), axis=-1)
    return np.nan_to_num(b, nan=0.0) >= np.nan_to_num(a, nan=0.0) + 0.5


def intersect_rays(cams, points) -> np.ndarray | None:
    """The world point nearest (least squares) to the viewing rays of ``points``: (camera index,
    pixel (2,)) pairs, two or more; None when the rays are parallel."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c, uv in points:
        d = cams[c].pixel_rays(np.asarray(uv, float))
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ cams[c].center
    try:
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return None


def triangulate(cams, det_xy: np.ndarray, det_score: np.ndarray, height: np.ndarray, min_score: float = 0.5,
                reject: float = 0.10) -> np.ndarray:
    """(F, 13, 3) world points from the detector's points of all views (least squares over the
    viewing rays); NaN where fewer than two views agree (see the module docstring)."""
    F, C = det_xy.shape[:2]
    out = np.full((F, len(KEYPOINTS), 3), np.nan)
    for f in range(F):
        for k in range(len(KEYPOINTS)):
            views = [c for c in range(C) if det_score[f, c, k] >= min_score and np.all(np.isfinite(det_xy[f, c, k]))]
            while len(views) >= 2:
                X = intersect_rays(cams, [(c, det_xy[f, c, k]) for c in views])
                if X is None:
                    break
                err = np.array([np.linalg.norm(cams[c].project(X) - det_xy[f, c, k]) /
                                max(height[f, c], 1.0) if np.isfinite(height[f, c]) else np.inf for c in views])
                if err.max() <= reject:
                    out[f, k] = X
                    break
                if len(views) == 2:
                    break
                views.pop(int(np.argmax(err)))
    return out


def pick_subject(cams, people, volume, reject_px: float = 0.05):
    """The candidate per view (index into ``people[c]``, or None) that is the one person whose hips
    lie inside ``volume`` (a :class:`~trackerd.imaging.realscene.CaptureVolume`) in 3D.

    Every choice of at most one candidate per view (two views or more) is triangulated from the hip
    midpoints (least squares over the viewing rays); among the points inside the volume, the one that
    the most chosen views reproject within ``reject_px`` of the image height wins (then the smallest
    mean error). Each view then gets its candidate nearest that point's projection, or None when none
    is within ``reject_px``. ``people[c]``: a list of (landmarks (33, 2), ...) as
    :meth:`~trackerd.quality.keypoints.MediaPipePose.people` returns. A person outside the volume whom
    a view sees through it is not picked, which no single view can tell."""
    import itertools
    C = len(cams)
    hips = [[np.asarray(p[0])[[23, 24]].mean(axis=0) for p in people[c]] for c in range(C)]
    best, best_score = None, None
    for combo in itertools.product(*[[None] + list(range(len(hips[c]))) for c in range(C)]):
        chosen = [(c, k) for c, k in enumerate(combo) if k is not None]
        if len(chosen) < 2:
            continue
        X = intersect_rays(cams, [(c, hips[c][k]) for c, k in chosen])
        if X is None or not volume.contains(X)[0]:
            continue
        err = [np.linalg.norm(cams[c].project(X) - hips[c][k]) / cams[c].height for c, k in chosen]
        score = (sum(e <= reject_px for e in err), -float(np.mean(err)))
        if best_score is None or score > best_score:
            best, best_score = X, score
    out = [None] * C
    if best is None or best_score[0] < 2:
        return out
    for c in range(C):
        if hips[c]:
            e = [np.linalg.norm(cams[c].project(best) - h) / cams[c].height for h in hips[c]]
            k = int(np.argmin(e))
            out[c] = k if e[k] <= reject_px else None
    return out


# ----------------------------------------------------------------------------- over time
def _runs(flag: np.ndarray, frames: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) frame numbers of runs of True over consecutive frame numbers."""
    out, start, prev = [], None, None
    for ok, fr in zip(flag, frames):
        fr = int(fr)
        if ok and start is not None and prev is not None and fr == prev + 1:
            prev = fr
            continue
        if start is not None:
            out.append((start, prev))
            start = None
        if ok:
            start = prev = fr
        else:
            prev = None
    if start is not None:
        out.append((start, prev))
    return out


def limbs_lost(dist: np.ndarray, height: np.ndarray, frames: np.ndarray, disagree: float = 0.10,
               lost_views: int = 2, lost_frames: int = 5) -> dict:
    """Per limb: the frames where it disagrees with the detector in ``lost_views`` views or more, and
    its lost stretches (``lost_frames`` flagged frames or more in a row); see the module docstring."""
    out = {}
    thr = disagree * height
    for limb, pts in LIMBS.items():
        d = dist[..., [_KP[p] for p in pts]]                        # (F, C, 2)
        with np.errstate(invalid="ignore"):
            worst = np.where(np.all(np.isnan(d), axis=-1), np.nan, np.nanmax(np.where(np.isnan(d), -1, d), axis=-1))
            off = np.isfinite(worst) & (worst > thr)                 # (F, C)
        views = off.sum(axis=1)
        flagged = views >= lost_views
        runs = [(a, b) for a, b in _runs(flagged, frames) if b - a + 1 >= lost_frames]
        out[limb] = {"flagged_frames": int(flagged.sum()),
                     "views_compared": int(np.isfinite(worst).sum()),
                     "views_disagreeing": int(off.sum()),
                     "lost": [[a, b] for a, b in runs],
                     "lost_frames": int(sum(b - a + 1 for a, b in runs)),
                     "longest_lost": int(max((b - a + 1 for a, b in runs), default=0))}
    return out


def joint_jitter(joints: np.ndarray, tracking: np.ndarray, fps: float, frames: np.ndarray | None = None) -> dict:
    """Mean |second difference| per joint (mm) and mean acceleration (m/s^2) over triples of
    consecutive tracked frames (consecutive frame numbers when ``frames`` is given)."""
    J = np.asarray(joints, float)
    t = np.asarray(tracking, bool)
    if J.shape[0] < 3:
        return {"jitter_mm": None, "p95_jitter_mm": None, "mean_accel_ms2": None, "per_joint_mm": {}, "frames": 0}
    ok = t[2:] & t[1:-1] & t[:-2]
    if frames is not None:
        fr = np.asarray(frames)
        ok &= (fr[2:] - fr[1:-1] == 1) & (fr[1:-1] - fr[:-2] == 1)
    if not ok.any():
        return {"jitter_mm": None, "p95_jitter_mm": None, "mean_accel_ms2": None, "per_joint_mm": {}, "frames": 0}
    mag = np.linalg.norm(J[2:] - 2 * J[1:-1] + J[:-2], axis=2)[ok]     # (K, 16) metres per frame^2
    return {"jitter_mm": float(mag.mean() * 1000.0), "p95_jitter_mm": float(np.percentile(mag, 95) * 1000.0),
            "mean_accel_ms2": float(mag.mean() * fps * fps),
            "per_joint_mm": {j: float(mag[:, i].mean() * 1000.0) for i, j in enumerate(JOINTS)},
            "frames": int(ok.sum())}


def bone_constancy(joints: np.ndarray, bones, names) -> dict:
    """Per bone (pairs of indices into the points of ``joints`` (F, P, 3); NaN frames skipped): mean
    length, standard deviation and range in mm, and the largest standard deviation."""
    J = np.asarray(joints, float)
    per = {}
    for a, b in bones:
        L = np.linalg.norm(J[:, a] - J[:, b], axis=-1) * 1000.0
        L = L[np.isfinite(L)]
        if L.size:
            per[f"{names[a]}-{names[b]}"] = {"mean_mm": float(L.mean()), "std_mm": float(L.std()),
                                             "range_mm": float(L.max() - L.min()), "frames": int(L.size)}
    return {"per_bone": per, "max_std_mm": max((v["std_mm"] for v in per.values()), default=None)}


# ----------------------------------------------------------------------------- the record
def _stats(v: np.ndarray) -> dict:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"mean": None, "median": None, "min": None, "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "min": float(v.min()), "n": int(v.size)}


@dataclass
class ViewQuality:
    """The measures of :func:`view_metrics` (arrays over the tracked frames) and their summaries."""

    cameras: list[str]
    detector: str
    frames: np.ndarray            # (F,) frame numbers of the tracked frames
    iou: np.ndarray               # (F, C)
    dist_px: np.ndarray           # (F, C, 13), NaN where not compared
    height_px: np.ndarray         # (F, C)
    swapped: np.ndarray           # (F, C) bool: the detector confused left and right
    pck: float
    limbs: dict
    jitter: dict
    bones: dict
    triangulated: dict
    frames_total: int
    det_xy: np.ndarray | None = None      # (F, C, 13, 2) the detector's points at the tracked frames
    det_score: np.ndarray | None = None   # (F, C, 13)
    settings: dict = field(default_factory=dict)

    @property
    def rel(self) -> np.ndarray:
        return self.dist_px / self.height_px[..., None]

    def _pck(self, sel=slice(None), cam=slice(None)) -> float | None:
        r = self.rel[:, cam][..., sel]
        r = r[np.isfinite(r)]
        return float((r <= self.pck).mean()) if r.size else None

    def per_camera(self) -> dict:
        lim = [_KP[j] for j in LIMB_JOINTS]
        out = {}
        for c, name in enumerate(self.cameras):
            d = self.dist_px[:, c]
            iou = _stats(self.iou[:, c])
            v = self.iou[:, c][np.isfinite(self.iou[:, c])]
            out[name] = {"iou_mean": iou["mean"], "iou_min": iou["min"],
                         "iou_over_0.7": float((v >= 0.7).mean()) if v.size else None,
                         "median_px": _stats(d)["median"], "median_height": _stats(self.rel[:, c])["median"],
                         "pck": self._pck(cam=c), "pck_limbs": self._pck(lim, cam=c),
                         "height_px": _stats(self.height_px[:, c])["median"],
                         "compared": int(np.isfinite(d).sum()),
                         "lr_swapped_views": float(self.swapped[:, c].mean()) if self.swapped.size else None}
        return out

    def per_joint(self) -> dict:
        out = {}
        for k, name in enumerate(KEYPOINTS):
            out[name] = {"median_px": _stats(self.dist_px[..., k])["median"], "pck": self._pck([k]),
                         "triangulated_mm": self.triangulated.get("per_joint_mm", {}).get(name)}
        return out

    def summary(self) -> dict:
        lim = [_KP[j] for j in LIMB_JOINTS]
        iou = self.iou[np.isfinite(self.iou)]
        return {"detector": self.detector, "frames": self.frames_total, "tracked_frames": int(len(self.frames)),
                "iou_mean": float(iou.mean()) if iou.size else None,
                "iou_min_camera_mean": min((v["iou_mean"] for v in self.per_camera().values()
                                            if v["iou_mean"] is not None), default=None),
                "median_px": _stats(self.dist_px)["median"], "median_height": _stats(self.rel)["median"],
                "pck": self._pck(), "pck_limbs": self._pck(lim), "pck_radius": self.pck,
                "longest_limb_lost": max((v["longest_lost"] for v in self.limbs.values()), default=0),
                "limbs_lost_frames": {k: v["lost_frames"] for k, v in self.limbs.items()},
                "jitter_mm": self.jitter.get("jitter_mm"),
                "triangulated_mean_mm": self.triangulated.get("mean_mm"),
                "lr_swapped_views": float(self.swapped.mean()) if self.swapped.size else None}

    def to_dict(self) -> dict:
        return {"summary": self.summary(), "settings": self.settings, "per_camera": self.per_camera(),
                "per_joint": self.per_joint(), "limbs": self.limbs, "jitter": self.jitter, "bones": self.bones,
                "triangulated": self.triangulated}

    def table(self) -> str:
        f = lambda v, p=3: "-" if v is None else f"{v:.{p}f}"          # noqa: E731
        pc = lambda v: "-" if v is None else f"{100 * v:.1f} %"         # noqa: E731
        s = self.summary()
        lines = [f"quality without ground truth ({self.detector}; {s['tracked_frames']} of {s['frames']} frames "
                 f"tracked; PCK radius {100 * self.pck:.0f} % of the subject's image height)", "",
                 "| camera | IoU mean | IoU min | IoU >= 0.7 | median px | median / height | PCK | PCK limbs | "
                 "height px | l/r swapped |", "|---|---|---|---|---|---|---|---|---|---|"]
        for name, v in self.per_camera().items():
            lines.append(f"| {name} | {f(v['iou_mean'])} | {f(v['iou_min'])} | {pc(v['iou_over_0.7'])} | "
                         f"{f(v['median_px'], 1)} | {pc(v['median_height'])} | {pc(v['pck'])} | "
                         f"{pc(v['pck_limbs'])} | {f(v['height_px'], 0)} | {pc(v['lr_swapped_views'])} |")
        lines.append(f"| **all** | {f(s['iou_mean'])} | | | {f(s['median_px'], 1)} | {pc(s['median_height'])} | "
                     f"{pc(s['pck'])} | {pc(s['pck_limbs'])} | | {pc(s['lr_swapped_views'])} |")
        lines += ["", "| point | median px | PCK | from the triangulation (mm) |", "|---|---|---|---|"]
        for name, v in self.per_joint().items():
            lines.append(f"| {name} | {f(v['median_px'], 1)} | {pc(v['pck'])} | {f(v['triangulated_mm'], 0)} |")
        lines += ["", "| limb | frames flagged | lost stretches (>= "
                  f"{self.settings.get('lost_frames', '?')} frames) | longest |", "|---|---|---|---|"]
        for limb, v in self.limbs.items():
            st = ", ".join(f"{a}-{b}" for a, b in v["lost"]) or "none"
            lines.append(f"| {limb} | {v['flagged_frames']} | {st} | {v['longest_lost']} |")
        lines += ["", f"joint jitter {f(self.jitter.get('jitter_mm'), 1)} mm (95th percentile "
                  f"{f(self.jitter.get('p95_jitter_mm'), 1)} mm); bone length std, tracked skeleton: "
                  f"{f(self.bones.get('tracked', {}).get('max_std_mm'), 1)} mm at most, body changes "
                  f"{self.bones.get('body_changes', 0)}; triangulated detector skeleton: "
                  f"{f(self.bones.get('triangulated', {}).get('max_std_mm'), 1)} mm at most; "
                  f"tracked points from the triangulation: {f(self.triangulated.get('mean_mm'), 1)} mm on average "
                  f"({self.triangulated.get('points', 0)} points)"]
        return "\n".join(lines)


def view_metrics(cams, camera_names, frames, joints, tracking, iou, det_xy, det_score, *, fps: float,
                 bodies=None, detector: str = "?", pck: float = 0.05, min_score: float = 0.5,
                 disagree: float = 0.10, lost_views: int = 2, lost_frames: int = 5) -> ViewQuality:
    """All measures from arrays over every frame of a track (F frames, C cameras):
    ``joints`` (F, 16, 3), ``tracking`` (F,) bool, ``iou`` (F, C), ``det_xy`` (F, C, 13, 2),
    ``det_score`` (F, C, 13); ``bodies`` (F,) body names (for the body changes)."""
    for name, v, lo, hi in (("pck", pck, 0.0, 1.0), ("min_score", min_score, 0.0, 1.0),
                            ("disagree", disagree, 0.0, 1.0)):
        if not lo < v <= hi:
            raise ConfigError(None, name, f"a number in ({lo}, {hi}]", v)
    if lost_views < 1 or lost_frames < 1:
        raise ConfigError(None, "lost_views / lost_frames", "whole numbers >= 1", (lost_views, lost_frames))
    frames = np.asarray(frames)
    t = np.asarray(tracking, bool)
    J = np.asarray(joints, float)
    jit = joint_jitter(J, t, fps, frames)
    Jt, ft = J[t], frames[t]
    xy, sc = np.asarray(det_xy, float)[t], np.asarray(det_score, float)[t]
    H = np.array([[subject_height_px(cam, j) for cam in cams] for j in Jt]).reshape(len(Jt), len(cams))
    dist = reprojection_px(cams, Jt, xy, sc, min_score)
    swapped = _swapped_better(cams, Jt, xy, sc, H, pck, min_score)
    limbs = limbs_lost(dist, H, ft, disagree, lost_views, lost_frames)
    tri = triangulate(cams, xy, sc, H, min_score, disagree)
    err = np.linalg.norm(Jt[:, KEYPOINT_INDEX] - tri, axis=-1) * 1000.0      # (F, 13) mm
    per = {n: float(np.nanmean(err[:, k])) if np.isfinite(err[:, k]).any() else None
           for k, n in enumerate(KEYPOINTS)}
    triangulated = {"mean_mm": float(np.nanmean(err)) if np.isfinite(err).any() else None,
                    "points": int(np.isfinite(err).sum()), "per_joint_mm": per}
    body_changes = 0 if bodies is None else int(sum(1 for a, b in zip(list(np.asarray(bodies)[t])[:-1],
                                                                      list(np.asarray(bodies)[t])[1:]) if a != b))
    bones = {"tracked": bone_constancy(Jt, BONES, JOINTS),
             "triangulated": bone_constancy(tri, [(_KP[a], _KP[b]) for a, b in _KP_BONES], KEYPOINTS),
             "body_changes": body_changes}
    return ViewQuality(cameras=list(camera_names), detector=detector, frames=ft,
                       iou=np.asarray(iou, float)[t].reshape(len(ft), len(cams)), dist_px=dist, height_px=H,
                       swapped=swapped, pck=pck, limbs=limbs, jitter=jit, bones=bones, triangulated=triangulated,
                       frames_total=int(len(frames)), det_xy=xy, det_score=sc,
                       settings={"pck": pck, "min_score": min_score, "disagree": disagree,
                                 "lost_views": lost_views, "lost_frames": lost_frames})


# ----------------------------------------------------------------------------- detection over a recording
def detect_all(rec, detector: KeypointDetector, frames, boxes, cache: KeypointCache | None = None,
               progress_every: int = 25) -> tuple[np.ndarray, np.ndarray, dict]:
    """Run ``detector`` on camera ``c`` of recording frame ``frames[i]`` inside ``boxes[i][c]`` for every
    box that is not None (None: skipped). Returns (xy (F, C, 13, 2), score (F, C, 13), counts)."""
    F, C = len(frames), len(rec.entries)
    xy = np.full((F, C, len(KEYPOINTS), 2), np.nan)
    score = np.zeros((F, C, len(KEYPOINTS)))
    todo: dict[int, list[tuple[int, int]]] = {}
    hits = 0
    for i, fr in enumerate(frames):
        for c in range(C):
            box = boxes[i][c]
            if box is None:
                continue
            kp = cache.get(c, int(fr), box) if cache is not None else None
            if kp is not None:
                xy[i, c], score[i, c] = kp.xy, kp.score
                hits += 1
            else:
                todo.setdefault(int(fr), []).append((i, c))
    done = 0
    if todo:
        if detector.needs_images:
            last = max(todo)
            for fr, imgs in enumerate(rec.iter_frames(0, last + 1)):
                for i, c in todo.get(fr, ()):
                    kp = detector.detect(imgs[c], boxes[i][c], camera=c, frame=fr)
                    xy[i, c], score[i, c] = kp.xy, kp.score
                    if cache is not None:
                        cache.put(c, fr, boxes[i][c], kp)
                    done += 1
                if fr in todo and progress_every and done and (fr % progress_every == 0):
                    log.info("detected frame %d (%d views; %d from the cache)", fr, done, hits)
            if done < sum(len(v) for v in todo.values()):
                raise RecordingError(rec.manifest_path, "frames", f"frames up to {last} in every camera's video "
                                     "(the poses file has them)", "videos that end earlier")
        else:
            for fr, items in todo.items():
                for i, c in items:
                    kp = detector.detect(None, boxes[i][c], camera=c, frame=fr)
                    xy[i, c], score[i, c] = kp.xy, kp.score
                    done += 1
        if cache is not None:
            cache.save()
    return xy, score, {"detected": done, "from_cache": hits}


def evaluate_views(recording, poses_path, detector: KeypointDetector, *, cache_dir=None, frames: int | None = None,
                   crop: str = "track", pck: float = 0.05, min_score: float = 0.5, disagree: float = 0.10,
                   lost_views: int = 2, lost_frames: int = 5) -> ViewQuality:
    """:func:`view_metrics` of a poses.jsonl against ``detector`` on ``recording`` (a folder or an opened
    :class:`~trackerd.formats.recording.Recording`).

    ``crop``: ``track`` (default) -- the detector looks inside a box around the tracked skeleton's
    projection (:func:`crop_box`), so that with other people in view it finds the subject; ``full`` --
    the whole image. ``cache_dir``: where the detector's answers are kept (default: the recording's
    ``keypoints/`` folder); ``frames``: only the first that many poses.
    """
    from trackerd.formats.recording import Recording
    from trackerd.outputs.export import read_poses
    if crop not in ("track", "full"):
        raise ConfigError(None, "crop", "track or full", crop)
    rec = recording if isinstance(recording, Recording) else Recording.open(recording)
    pf = read_poses(poses_path)
    ests = pf.estimates[:frames] if frames is not None else pf.estimates
    if frames is not None and frames < 1:
        raise ConfigError(None, "frames", "a number of frames >= 1", frames)
    C = len(rec.entries)
    bad = [e.frame for e in ests if len(e.camera_overlap) != C]
    if bad:
        raise RecordingError(poses_path, f"frame {bad[0]}: camera_overlap",
                             f"{C} values, one per camera of {rec.manifest_path}", None)
    cams = rec.cameras
    fr = np.array([e.frame for e in ests])
    J = np.array([e.joints for e in ests], float).reshape(len(ests), len(JOINTS), 3)
    tracking = np.array([e.tracking_state == "tracking" for e in ests])
    iou = np.array([[np.nan if v is None else v for v in e.camera_overlap] for e in ests], float)
    boxes = []
    for i in range(len(ests)):
        row = []
        for cam in cams:
            if not tracking[i]:
                row.append(None)
                continue
            h = subject_height_px(cam, J[i])
            row.append(crop_box(cam, J[i], h) if crop == "track" else (0, 0, cam.width, cam.height))
        boxes.append(row)
    cache = None
    if detector.cache_id is not None:
        cache = KeypointCache(Path(cache_dir) if cache_dir is not None else rec.root / "keypoints", detector.cache_id)
    xy, score, counts = detect_all(rec, detector, fr, boxes, cache)
    log.info("%s: %d views detected, %d from the cache", detector.cache_id or type(detector).__name__,
             counts["detected"], counts["from_cache"])
    q = view_metrics(cams, rec.camera_names, fr, J, tracking, iou, xy, score, fps=rec.fps,
                     bodies=[e.body for e in ests], detector=detector.cache_id or type(detector).__name__,
                     pck=pck, min_score=min_score, disagree=disagree, lost_views=lost_views, lost_frames=lost_frames)
    q.settings.update(crop=crop, **counts)
    return q
