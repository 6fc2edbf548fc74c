"""Retarget BVH motion capture onto the 26-DOF body model (:mod:`trackerd.model.body`).

Steps (:func:`retarget`):

1. **BVH joint positions.** FK of the BVH skeleton (:mod:`trackerd.sim.bvh`), lengths times
   ``unit_scale`` (CMU: 0.056444 m per unit), axes converted from BVH (Y up, the subject's rest pose
   facing +Z, its left towards +X) to ours (Z up, facing +x, left +y): ``ours = (z, x, y)``, a proper
   rotation.
2. **Joint correspondence** (:data:`JOINT_MAPS`, chosen automatically by the names present). Our
   ``pelvis`` (the root) is the midpoint of the two BVH hip joints, because in the body model the root
   lies on the hip line, halfway between ``l_hip`` and ``r_hip``. Our ``lumbar`` is the lumbar joint
   at the top of the pelvis cone, straight above the root in the pelvis frame; in CMU skeletons the
   lumbar joint (``Hips``/``lowerback``) sits a few cm *behind* the hip line, so the lumbar target is
   placed at the same height above the hip midpoint along the BVH pelvis's up axis but without that
   backward offset (otherwise the fit would tilt the pelvis back by ~20 degrees). ``head`` is the
   BVH head's End Site (the top of the head); the other joints map one to one.
3. **Resampling** to the output rate: BVH positions are linearly interpolated at the output frame
   times ``start + k / fps`` (BVH clips are 120 Hz, so linear interpolation is accurate), then fitted.
4. **Body.** A preset (:func:`trackerd.model.body.get_body`) scaled by the least-squares factor that best
   matches its segment lengths to the BVH skeleton's (legs, arms, trunk, head, shoulder and hip
   widths), or scaled to an explicit ``height``. With ``adapt=True`` the lengths are taken from the
   BVH skeleton itself (radii from the scaled preset), which lowers the residual.
5. **Fit.** Per frame, ``scipy.optimize.least_squares`` on the 16 joint positions, bounded by
   ``DOF_LOWER``/``DOF_UPPER``, warm-started from the previous frame (root position from the hip
   midpoint, the first frame's yaw from the hip line), with a Jacobian from one batched FK call and a
   weak pull towards the previous frame (smoothness) and towards zero limb twist (unobservable when a
   limb is straight). Yaw stays continuous; it only jumps by exactly 2 pi if the subject turns so far
   that it would leave the ``root_yaw`` limits.
6. **Placement.** The motion is centred on the capture volume (the middle of the root's horizontal
   range over the segment goes to x = y = 0) and lifted so the lowest fitted ankle over the segment is
   ``ankle_height`` above the floor z = 0.

The ground truth of a synthetic recording is the model's FK of the fitted states, so the rendered
body and the ground truth agree exactly; :attr:`RetargetResult.residual_mm` says how far that is from
the original mocap joints (different proportions: typically a few cm).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from trackerd.model.body import (DOF_INDEX, DOF_LOWER, DOF_UPPER, JOINT_INDEX, JOINTS, NDOF, BodyDims,
                   forward_kinematics, get_body, neutral_pose)
from trackerd.sim.bvh import BVH, load_bvh
from trackerd.errors import BVHError, ConfigError

__all__ = ["CMU_UNIT", "JOINT_MAPS", "RetargetResult", "bvh_to_model_axes", "choose_joint_map",
           "bvh_joint_positions", "resample_positions", "fit_body", "fit_states", "retarget"]

log = logging.getLogger(__name__)

CMU_UNIT = 0.056444  # metres per CMU length unit (1/0.45 inch)

# Our joint -> BVH joint name. "pelvis" is always the midpoint of l_hip and r_hip.
# "cmu": the CMU ASF-derived naming of the cgspeed BVH release (LeftShoulder = the humerus head).
# "mb": MotionBuilder/Mixamo-style naming (LeftArm = the humerus head, LeftShoulder = the clavicle).
JOINT_MAPS: dict[str, dict[str, str]] = {
    "cmu": {
        "lumbar": "lowerback", "neck": "Neck", "head_top": "Head_End",
        "l_shoulder": "LeftShoulder", "l_elbow": "LeftElbow", "l_wrist": "LeftWrist",
        "r_shoulder": "RightShoulder", "r_elbow": "RightElbow", "r_wrist": "RightWrist",
        "l_hip": "LeftHip", "l_knee": "LeftKnee", "l_ankle": "LeftAnkle",
        "r_hip": "RightHip", "r_knee": "RightKnee", "r_ankle": "RightAnkle",
    },
    "mb": {
        "lumbar": "Spine", "neck": "Neck", "head_top": "Head_End",
        "l_shoulder": "LeftArm", "l_elbow": "LeftForeArm", "l_wrist": "LeftHand",
        "r_shoulder": "RightArm", "r_elbow": "RightForeArm", "r_wrist": "RightHand",
        "l_hip": "LeftUpLeg", "l_knee": "LeftLeg", "l_ankle": "LeftFoot",
        "r_hip": "RightUpLeg", "r_knee": "RightLeg", "r_ankle": "RightFoot",
    },
}
# BVH Y-up (x left, z forward) -> ours Z-up (x forward, y left): ours = M @ bvh.
_AXES = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

_TWIST = [DOF_INDEX[n] for n in ("l_shoulder_twist", "r_shoulder_twist", "l_hip_twist", "r_hip_twist")]
_YAW = DOF_INDEX["root_yaw"]
# Per-joint weights of the position residual: the lumbar joint is a soft constraint (its definition differs
# most between skeletons), everything else counts fully.
_WEIGHTS = np.ones(len(JOINTS))
_WEIGHTS[JOINT_INDEX["lumbar"]] = 0.5


def bvh_to_model_axes(p: np.ndarray) -> np.ndarray:
    """Convert (..., 3) BVH-axes vectors (Y up) to the model's axes (Z up)."""
    return np.asarray(p) @ _AXES.T


def choose_joint_map(bvh: BVH, mapping: str | dict[str, str] | None = None) -> dict[str, int]:
    """Our joint name -> BVH joint index, for a named map, an explicit dict, or the first that fits."""
    if isinstance(mapping, dict):
        candidates = {"custom": mapping}
    elif mapping is None:
        candidates = JOINT_MAPS
    elif mapping in JOINT_MAPS:
        candidates = {mapping: JOINT_MAPS[mapping]}
    else:
        raise ConfigError(None, "joint map", f"one of {sorted(JOINT_MAPS)} or a dict", mapping)
    missing_by_map = {}
    for name, m in candidates.items():
        idx = {ours: bvh.find(theirs) for ours, theirs in m.items()}
        missing = [m[k] for k, v in idx.items() if v is None]
        need = set(JOINTS) - {"pelvis"} - set(m)
        if need:
            raise ConfigError(None, f"joint map {name}", f"entries for {sorted(need)}")
        if not missing:
            return {k: int(v) for k, v in idx.items()}
        missing_by_map[name] = missing
    first = next(iter(missing_by_map))
    raise BVHError(bvh.source, "HIERARCHY",
                   f"the joints of a known skeleton ({', '.join(f'{k}: missing {v[:4]}' for k, v in missing_by_map.items())})",
                   f"{len(bvh.joints)} joints ({first} map tried first)")


@dataclass
class BVHPositions:
    """Mocap joints in our names and axes (metres), at the BVH's frame rate."""

    joints: np.ndarray           # (F, 16, 3) in JOINTS order
    fps: float
    source: str
    joint_map: dict[str, int]


def bvh_joint_positions(bvh: BVH, mapping=None, unit_scale: float = CMU_UNIT) -> BVHPositions:
    """FK of the BVH skeleton for all frames, in the model's joint set, axes and metres."""
    jm = choose_joint_map(bvh, mapping)
    pos, rot = bvh.forward_kinematics(scale=unit_scale, return_rotations=True)
    leg = (np.linalg.norm(pos[0, jm["l_hip"]] - pos[0, jm["l_knee"]])
           + np.linalg.norm(pos[0, jm["l_knee"]] - pos[0, jm["l_ankle"]]))
    if not 0.4 <= leg <= 1.3:
        raise BVHError(bvh.source, "OFFSET (unit)",
                       f"a hip-to-ankle length of 0.4-1.3 m with {unit_scale} m per unit (set the unit scale)",
                       f"{leg:.3f} m")
    out = np.zeros((bvh.n_frames, len(JOINTS), 3))
    for ours, i in jm.items():
        out[:, JOINT_INDEX[ours]] = pos[:, i]
    hipmid = 0.5 * (out[:, JOINT_INDEX["l_hip"]] + out[:, JOINT_INDEX["r_hip"]])
    out[:, JOINT_INDEX["pelvis"]] = hipmid
    # Thorax: as high above the hip midpoint as the BVH lumbar joint, along the pelvis's up axis
    # (the BVH root's +Y), without the lumbar joint's forward/backward offset. The BVH pelvis frame is
    # that of the lumbar joint's parent chain root (the ROOT, index 0).
    up = rot[:, 0, :, 1]
    lum = out[:, JOINT_INDEX["lumbar"]]
    h = np.einsum("fi,fi->f", lum - hipmid, up)
    out[:, JOINT_INDEX["lumbar"]] = hipmid + h[:, None] * up
    return BVHPositions(bvh_to_model_axes(out), bvh.fps, bvh.source, jm)


def resample_positions(pos: BVHPositions, fps: float, start: float = 0.0,
                       frames: int | None = None, seconds: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions at ``start + k / fps`` by linear interpolation: returns (times (N,), (N, 16, 3)).

    ``frames`` or ``seconds`` limit the length; by default up to the end of the clip.
    """
    n_src = pos.joints.shape[0]
    dur = (n_src - 1) / pos.fps
    if not (0.0 <= start <= dur):
        raise ConfigError(pos.source, "start", f"a start time within the clip (0 .. {dur:.3f} s)", start)
    avail = int(np.floor((dur - start) * fps + 1e-9)) + 1
    if frames is None:
        frames = avail if seconds is None else int(round(seconds * fps))
    if frames < 1:
        raise ConfigError(pos.source, "frames", "at least one output frame", frames)
    if frames > avail:
        raise ConfigError(pos.source, "frames",
                          f"at most {avail} frames at {fps} fps from {start} s (the clip lasts {dur:.3f} s)", frames)
    t = start + np.arange(frames) / fps
    u = np.clip(t * pos.fps, 0, n_src - 1)
    i0 = np.minimum(np.floor(u).astype(int), n_src - 2) if n_src > 1 else np.zeros(frames, dtype=int)
    a = (u - i0)[:, None, None]
    i1 = np.minimum(i0 + 1, n_src - 1)
    return t, (1.0 - a) * pos.joints[i0] + a * pos.joints[i1]


# ----------------------------------------------------------------------------- body
def _lengths(j: np.ndarray) -> np.ndarray:
    """Segment lengths comparable between skeletons, from (16, 3) (or (F, 16, 3) -> median)."""
    J = JOINT_INDEX
    j = np.asarray(j, dtype=np.float64)
    if j.ndim == 2:
        j = j[None]

    def d(a, b):
        return np.linalg.norm(j[:, J[a]] - j[:, J[b]], axis=-1)

    shoulder_mid = 0.5 * (j[:, J["l_shoulder"]] + j[:, J["r_shoulder"]])
    L = np.stack([
        0.5 * (d("l_hip", "l_knee") + d("r_hip", "r_knee")),
        0.5 * (d("l_knee", "l_ankle") + d("r_knee", "r_ankle")),
        0.5 * (d("l_shoulder", "l_elbow") + d("r_shoulder", "r_elbow")),
        0.5 * (d("l_elbow", "l_wrist") + d("r_elbow", "r_wrist")),
        0.5 * d("l_hip", "r_hip"),
        0.5 * d("l_shoulder", "r_shoulder"),
        np.linalg.norm(shoulder_mid - j[:, J["pelvis"]], axis=-1),
        d("neck", "head_top"),
    ], axis=-1)
    return np.median(L, axis=0)


def fit_body(targets: np.ndarray, body: str | BodyDims = "medium", height: float | None = None,
             adapt: bool = False) -> BodyDims:
    """The body for mocap joints ``targets`` (F, 16, 3).

    ``height`` given: the preset scaled to it. Otherwise the preset scaled by the least-squares factor
    matching its segment lengths to the mocap skeleton's. ``adapt``: then also take the segment
    lengths (legs, arms, trunk, head, hip and shoulder widths) from the mocap skeleton.
    """
    base = get_body(body) if isinstance(body, str) else body
    if height is not None:
        scaled = replace(base.scaled_to_height(height), name=base.name)
    else:
        model = _lengths(forward_kinematics(_straight(base), base).joints)
        bvh = _lengths(targets)
        s = float(model @ bvh / (model @ model))
        scaled = replace(base.scaled(s), name=base.name)
    if not adapt:
        return scaled
    L = _lengths(targets)
    d = scaled
    # Trunk: hip line -> shoulder line = pelvis_len + torso_len - shoulder_drop; split as the preset does.
    trunk_model = d.pelvis_len + d.torso_len - d.shoulder_drop
    k = L[6] / trunk_model
    adapted = replace(d, upper_leg_len=L[0], lower_leg_len=L[1], upper_arm_len=L[2], lower_arm_len=L[3],
                      hip_half_width=L[4], shoulder_half_width=L[5], pelvis_len=d.pelvis_len * k,
                      torso_len=d.torso_len * k, shoulder_drop=d.shoulder_drop * k, head_len=L[7],
                      name=f"{base.name}-adapted")
    return replace(adapted, height=adapted.model_height())


def _straight(body: BodyDims) -> np.ndarray:
    """Zero pose at standing height (arms and legs straight down)."""
    s = np.zeros(NDOF)
    s[2] = body.standing_root_height()
    return s


# ----------------------------------------------------------------------------- fit
def _initial_root(target: np.ndarray) -> tuple[np.ndarray, float]:
    """Root position (the hip midpoint) and yaw from the hip line (left hip - right hip = pelvis +y)."""
    J = JOINT_INDEX
    d = target[J["l_hip"]] - target[J["r_hip"]]
    return target[J["pelvis"]].copy(), float(np.arctan2(-d[0], d[1]))


def fit_states(targets: np.ndarray, body: BodyDims, *, smooth: float = 0.01, twist: float = 0.02,
               x0: np.ndarray | None = None, max_nfev: int = 60, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Fit a 26-DOF state to each frame of ``targets`` (N, 16, 3); returns (states (N, 26), rms (N,) m).

    ``smooth`` (m per rad) pulls the joint angles towards the previous frame's, ``twist`` the four limb
    twists towards zero; both are small next to the joint position terms.
    """
    targets = np.asarray(targets, dtype=np.float64)
    n = targets.shape[0]
    lo = DOF_LOWER.copy()
    hi = DOF_UPPER.copy()
    eps = 1e-7
    w = np.repeat(_WEIGHTS, 3)
    h = 1e-6
    steps = np.eye(NDOF) * h
    states = np.zeros((n, NDOF))
    rms = np.zeros(n)
    prev = None
    for f in range(n):
        T = targets[f]
        root, yaw0 = _initial_root(T)
        if prev is None:
            x = neutral_pose(body) if x0 is None else np.array(x0, dtype=np.float64)
            if x0 is None:
                x[0:3] = root
                x[_YAW] = yaw0
        else:
            x = prev.copy()
            x[0:3] = root
        x = np.clip(x, lo + eps, hi - eps)
        ref = x.copy()
        tvec = T.ravel()

        def res(xx, tvec=tvec, ref=ref):
            J = forward_kinematics(xx, body).joints.ravel()
            r = [(J - tvec) * w]
            if prev is not None:
                r.append(smooth * (xx[3:] - ref[3:]))
            r.append(twist * xx[_TWIST])
            return np.concatenate(r)

        def jac(xx, ref=ref):
            P = np.vstack([xx[None], xx[None] + steps])
            J = forward_kinematics(P, body).joints.reshape(NDOF + 1, -1)
            dJ = ((J[1:] - J[0]) / h).T * w[:, None]
            blocks = [dJ]
            if prev is not None:
                S = np.zeros((NDOF - 3, NDOF))
                S[:, 3:] = np.eye(NDOF - 3) * smooth
                blocks.append(S)
            Tw = np.zeros((len(_TWIST), NDOF))
            Tw[np.arange(len(_TWIST)), _TWIST] = twist
            blocks.append(Tw)
            return np.vstack(blocks)

        sol = least_squares(res, x, jac=jac, bounds=(lo, hi), method="trf", x_scale=1.0,
                            ftol=tol, xtol=tol, gtol=tol, max_nfev=max_nfev)
        x = sol.x
        # Keep the yaw inside its limits without ever jumping by anything but 2 pi.
        if x[_YAW] > hi[_YAW] - 1.0:
            x[_YAW] -= 2 * np.pi
        elif x[_YAW] < lo[_YAW] + 1.0:
            x[_YAW] += 2 * np.pi
        states[f] = x
        d = forward_kinematics(x, body).joints - T
        rms[f] = float(np.sqrt(np.mean(np.sum(d * d, axis=-1))))
        prev = x
    return states, rms


@dataclass
class RetargetResult:
    """Fitted model motion for a segment of a BVH clip."""

    source: str                  # the BVH file
    fps: float                   # output frame rate
    start: float                 # seconds into the clip of output frame 0
    times: np.ndarray            # (N,) seconds into the clip
    body: BodyDims
    states: np.ndarray           # (N, 26) fitted states (placed: centred, on the floor)
    joints: np.ndarray           # (N, 16, 3) model FK of ``states`` = the ground truth
    targets: np.ndarray          # (N, 16, 3) mocap joints after the same placement
    offset: np.ndarray           # (3,) added to the mocap positions (metres) to centre them
    joint_map: dict[str, str] = field(default_factory=dict)
    source_fps: float = 0.0      # the BVH clip's frame rate

    @property
    def n_frames(self) -> int:
        return int(self.states.shape[0])

    @property
    def joint_error_mm(self) -> np.ndarray:
        """(N, 16) distance between fitted model joints and mocap joints, mm."""
        return np.linalg.norm(self.joints - self.targets, axis=-1) * 1000.0

    @property
    def residual_mm(self) -> float:
        """Mean joint distance between model and mocap over all frames and joints (mm)."""
        return float(self.joint_error_mm.mean())

    def per_joint_mm(self) -> dict[str, float]:
        e = self.joint_error_mm.mean(axis=0)
        return {n: float(e[i]) for i, n in enumerate(JOINTS)}


def retarget(bvh: BVH | str | Path, fps: float = 25.0, *, start: float = 0.0, frames: int | None = None,
             seconds: float | None = None, body: str | BodyDims = "medium", height: float | None = None,
             adapt: bool = False, center: bool = True, mapping=None,
             unit_scale: float = CMU_UNIT) -> RetargetResult:
    """Retarget a segment of a BVH clip to the body model at ``fps`` (see the module docstring)."""
    if not isinstance(bvh, BVH):
        bvh = load_bvh(bvh)
    if not (np.isfinite(fps) and 0 < fps <= 1000):
        raise ConfigError(None, "fps", "a frame rate in (0, 1000]", fps)
    pos = bvh_joint_positions(bvh, mapping, unit_scale)
    times, T = resample_positions(pos, fps, start, frames, seconds)
    dims = fit_body(T, body, height=height, adapt=adapt)
    offset = np.zeros(3)
    if center:
        pel = T[:, JOINT_INDEX["pelvis"], :2]
        offset[:2] = -0.5 * (pel.min(axis=0) + pel.max(axis=0))
    T = T + offset
    states, _ = fit_states(T, dims)
    J = forward_kinematics(states, dims).joints
    ank = np.minimum(J[:, JOINT_INDEX["l_ankle"], 2], J[:, JOINT_INDEX["r_ankle"], 2])
    dz = dims.ankle_height - float(ank.min())
    dz = float(np.clip(dz, DOF_LOWER[2] - states[:, 2].min() + 1e-6, DOF_UPPER[2] - states[:, 2].max() - 1e-6))
    states[:, 2] += dz
    J[..., 2] += dz
    T = T.copy()
    T[..., 2] += dz
    offset[2] = dz
    names = {k: bvh.joints[v].name for k, v in pos.joint_map.items()}
    res = RetargetResult(bvh.source, float(fps), float(start), times, dims, states, J, T, offset, names, float(bvh.fps))
    log.info("retargeted %s: %d frames at %g fps, body %s %.2f m, residual %.1f mm",
             bvh.source, res.n_frames, fps, dims.name, dims.model_height(), res.residual_mm)
    return res
