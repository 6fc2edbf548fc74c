"""The mocap subject's own body, for the renderers that do not draw the tracker's model.

:func:`build_subject` turns a BVH clip into a :class:`Subject`: the BVH skeleton itself (its own
bone lengths), optionally scaled to another stature with a seeded factor per segment group
(:func:`scale_skeleton`), its joints followed through the clip, resampled to the output rate and
placed on the floor, and a body around them:

* **Ground truth**: the skeleton's joints mapped to trackerd's joint definitions exactly as
  :func:`trackerd.sim.retarget.bvh_joint_positions` maps them (``pelvis`` the hip-joint midpoint,
  ``lumbar`` above it, ``neck`` the neck base, ``head_top``, the shoulder, elbow, wrist, hip, knee and
  ankle centres), never the tracker model's forward kinematics.
* **Body** (:class:`SubjectShape`): radii and sizes as fractions of the stature (anthropometric
  tables, Drillis & Contini), times a ``build`` factor for the radii: muscle-shaped limbs around the
  bones, a pelvis, a waist narrower than the chest, a neck, an ellipsoid head, hands along the
  skeleton's hand axis and feet along its foot axis. :meth:`Subject.capsules` and
  :meth:`Subject.ellipsoids` give it as primitives (the capsule renderer, :mod:`trackerd.sim.capsules`).
* **Parts** (:data:`PARTS`) carry the frames that clothing patterns follow (:mod:`trackerd.sim.clothing`).
* **Presets** (:data:`SUBJECTS`, ``trackerd synth --subject NAME``): the skeleton as it is, or scaled
  to other statures and builds; each names the cone renderer's nearest body preset, so that both
  renderers can draw "the same" person.
* **Placement**: centred like the retarget (the middle of the pelvis's horizontal range at x = y = 0)
  and lifted so that the lowest point of the body over the clip touches the floor z = 0.

:func:`measurements` gives the true segment lengths and widths (distances between the ground-truth
joints), which the recording's manifest carries so that a fitted body can be scored.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from trackerd.errors import BVHError, ConfigError
from trackerd.model.body import JOINT_INDEX, JOINTS
from trackerd.sim.bvh import BVH
from trackerd.sim.retarget import (CMU_UNIT, BVHPositions, bvh_joint_positions, bvh_to_model_axes,
                                   choose_joint_map, resample_positions)

__all__ = ["ANKLE_HEIGHT", "GROUPS", "PARTS", "SUBJECTS", "SubjectSpec", "SubjectPreset", "SubjectShape", "Subject",
           "scale_skeleton", "skeleton_stature", "build_subject", "measurements", "subject_preset"]

ANKLE_HEIGHT = 0.039          # ankle centre above the sole, a fraction of the stature
GROUPS = ("legs", "arms", "trunk", "head", "hips", "shoulders")
PARTS = ["pelvis", "torso", "neck", "head", "l_upper_arm", "l_forearm", "l_hand", "r_upper_arm", "r_forearm",
         "r_hand", "l_thigh", "l_shank", "l_foot", "r_thigh", "r_shank", "r_foot"]
PART_INDEX = {n: i for i, n in enumerate(PARTS)}
# Landmarks beyond the 16 joints: direction points 0.1 m from a joint along one of its axes, the toe
# tips, the head base and two points along the spine (:func:`_landmarks`).
EXTRA = ["l_toe_end", "r_toe_end", "l_hand_axis", "r_hand_axis", "l_hand_width", "r_hand_width",
         "l_foot_lateral", "r_foot_lateral", "head_base", "head_forward", "spine_base", "spine1", "spine2"]
LANDMARKS = JOINTS + EXTRA
LM = {n: i for i, n in enumerate(LANDMARKS)}
_AUX = 0.1                    # metres from the joint to its direction points


@dataclass(frozen=True)
class SubjectSpec:
    """How the rendered subject differs from the mocap skeleton.

    ``height``: stature in metres (None: the skeleton's own); ``build``: factor on every radius and
    torso width (1: average, 0.8 slim, 1.3 heavy); ``proportions``: standard deviation of the seeded
    log-factor per segment group (:data:`GROUPS`) on top of the stature's scale (0: the skeleton's own
    proportions)."""

    height: float | None = None
    build: float = 1.0
    proportions: float = 0.0

    def validate(self, source=None) -> "SubjectSpec":
        if self.height is not None and not (1.0 <= self.height <= 2.3):
            raise ConfigError(source, "subject height", "a stature of 1.0..2.3 m", self.height)
        if not (0.6 <= self.build <= 1.6):
            raise ConfigError(source, "build", "a build factor of 0.6..1.6", self.build)
        if not (0.0 <= self.proportions <= 0.15):
            raise ConfigError(source, "proportions", "a proportions spread of 0..0.15", self.proportions)
        return self

    @property
    def identity(self) -> bool:
        """Whether the skeleton is drawn at its own size and proportions."""
        return self.height is None and self.proportions == 0.0


@dataclass(frozen=True)
class SubjectPreset:
    """A named subject: how the capsule renderer changes the mocap skeleton (``spec``), and the cone
    renderer's nearest body preset (``cone_body``, scaled to ``spec.height``; fitted to the skeleton
    where that is None)."""

    spec: SubjectSpec
    cone_body: str
    about: str


SUBJECTS: dict[str, SubjectPreset] = {
    "mocap": SubjectPreset(SubjectSpec(), "medium", "the mocap skeleton at its own size and proportions, average build"),
    "average": SubjectPreset(SubjectSpec(height=1.70, build=1.0, proportions=0.04), "medium",
                             "1.70 m, average build, segment proportions drawn from the seed"),
    "tall": SubjectPreset(SubjectSpec(height=1.88, build=0.88, proportions=0.05), "slim",
                          "1.88 m, slim, segment proportions drawn from the seed"),
    "heavy": SubjectPreset(SubjectSpec(height=1.65, build=1.3, proportions=0.04), "broad",
                           "1.65 m, heavy build, segment proportions drawn from the seed"),
}


def subject_preset(name: str, source=None) -> SubjectPreset:
    """The preset called ``name`` (:data:`SUBJECTS`); a ConfigError naming the choices otherwise."""
    if name not in SUBJECTS:
        raise ConfigError(source, "subject", f"one of {', '.join(SUBJECTS)}", name)
    return SUBJECTS[name]


# ----------------------------------------------------------------------------- skeleton
def _ancestors(bvh: BVH, i: int) -> list[int]:
    out = []
    while bvh.joints[i].parent >= 0:
        i = bvh.joints[i].parent
        out.append(i)
    return out


def bone_groups(bvh: BVH, jm: dict[str, int]) -> list[str]:
    """The segment group (:data:`GROUPS`) of the bone into each BVH joint (its ``OFFSET``)."""
    mapped = {v: k for k, v in jm.items()}
    groups = []
    for i in range(len(bvh.joints)):
        name = mapped.get(i, "")
        above = {mapped[a] for a in _ancestors(bvh, i) if a in mapped}
        if name in ("l_hip", "r_hip"):
            g = "hips"
        elif name in ("l_shoulder", "r_shoulder"):
            g = "shoulders"
        elif name.endswith(("_knee", "_ankle")) or above & {"l_ankle", "r_ankle"}:
            g = "legs"
        elif name.endswith(("_elbow", "_wrist")) or above & {"l_wrist", "r_wrist"}:
            g = "arms"
        elif name == "head_top" or "neck" in above:
            g = "head"
        else:
            g = "trunk"
        groups.append(g)
    return groups


def skeleton_stature(bvh: BVH, jm: dict[str, int] | None = None, unit_scale: float = CMU_UNIT) -> float:
    """Standing height (m) of the skeleton: legs straight (thigh + shank), the trunk and head as in
    the rest pose (hip line to the top of the head), and the ankle :data:`ANKLE_HEIGHT` above the sole."""
    jm = jm or choose_joint_map(bvh)
    rest = bvh.rest_positions() * unit_scale
    J = {k: rest[v] for k, v in jm.items()}
    leg = 0.5 * sum(np.linalg.norm(J[f"{s}_hip"] - J[f"{s}_knee"]) + np.linalg.norm(J[f"{s}_knee"] - J[f"{s}_ankle"])
                    for s in "lr")
    up = np.array([0.0, 1.0, 0.0])     # BVH Y up
    trunk = float((J["head_top"] - 0.5 * (J["l_hip"] + J["r_hip"])) @ up)
    return float((leg + trunk) / (1.0 - ANKLE_HEIGHT))


def scale_skeleton(bvh: BVH, spec: SubjectSpec, seed: int = 0, unit_scale: float = CMU_UNIT,
                   mapping=None) -> tuple[BVH, dict[str, float]]:
    """The BVH with its bones scaled for ``spec``: every group by exp(N(0, ``proportions``)) (seeded,
    clipped to 2.5 sigma), then all by one factor that makes the stature ``spec.height``; the root's
    translation by the legs' factor (stride and hip height follow the legs). Returns (BVH, factor per group); the
    same BVH object when ``spec`` keeps the skeleton as it is."""
    if spec.identity:
        return bvh, {g: 1.0 for g in GROUPS}
    jm = choose_joint_map(bvh, mapping)
    base = 1.0 if spec.height is None else spec.height / skeleton_stature(bvh, jm, unit_scale)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    z = np.clip(rng.standard_normal(len(GROUPS)), -2.5, 2.5)
    factors = {g: float(base * np.exp(spec.proportions * z[k])) for k, g in enumerate(GROUPS)}
    groups = bone_groups(bvh, jm)
    joints = [replace(j, offset=j.offset * factors[g]) for j, g in zip(bvh.joints, groups)]
    if spec.height is not None:
        # the groups' spread changes the stature: scale everything back to the height asked for
        k = spec.height / skeleton_stature(BVH(bvh.source, joints, bvh.frame_time, bvh.motion), jm, unit_scale)
        factors = {g: v * k for g, v in factors.items()}
        joints = [replace(j, offset=j.offset * factors[g]) for j, g in zip(bvh.joints, groups)]
    motion = bvh.motion.copy()
    root = bvh.joints[0]
    for k, ch in enumerate(root.channels):
        if ch.endswith("position"):
            motion[:, root.channel_start + k] *= factors["legs"]
    return BVH(bvh.source, joints, bvh.frame_time, motion), factors


def _chain(bvh: BVH, top: int, bottom: int) -> list[int]:
    """BVH joints from ``bottom`` up to its ancestor ``top`` (both included), bottom first."""
    out = [bottom]
    while out[-1] != top:
        p = bvh.joints[out[-1]].parent
        if p < 0:
            raise BVHError(bvh.source, "HIERARCHY", f"{bvh.joints[top].name} above {bvh.joints[bottom].name}")
        out.append(p)
    return out


def _along(pos: np.ndarray, chain: list[int], rest: np.ndarray, fraction: float) -> np.ndarray:
    """(F, 3) points at ``fraction`` of the chain's rest length, between the same two joints every frame."""
    seg = np.linalg.norm(np.diff(rest[chain], axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    target = fraction * cum[-1]
    k = int(np.clip(np.searchsorted(cum, target, side="right") - 1, 0, len(seg) - 1))
    w = (target - cum[k]) / seg[k] if seg[k] > 1e-9 else 0.0
    return (1 - w) * pos[:, chain[k]] + w * pos[:, chain[k + 1]]


def _landmarks(bvh: BVH, jm: dict[str, int], unit_scale: float, mapping) -> np.ndarray:
    """(F, len(LANDMARKS), 3) in the model's axes (metres) at the BVH's frames."""
    gt = bvh_joint_positions(bvh, mapping, unit_scale).joints
    pos, rot = bvh.forward_kinematics(scale=unit_scale, return_rotations=True)
    rest = bvh.rest_positions() * unit_scale
    f = pos.shape[0]
    ex = np.zeros((f, len(EXTRA), 3))
    x_axis, z_axis = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])   # BVH: +X the subject's left, +Z forward

    def turned(j: int, d: np.ndarray) -> np.ndarray:
        """(F, 3) the rest direction ``d`` turned with joint ``j``, unit length."""
        return np.einsum("fij,j->fi", rot[:, j], d / np.linalg.norm(d))

    def aux(j: int, d: np.ndarray) -> np.ndarray:
        return pos[:, j] + _AUX * turned(j, d)

    E = {n: i for i, n in enumerate(EXTRA)}
    for s in "lr":
        ank, wri, elb = jm[f"{s}_ankle"], jm[f"{s}_wrist"], jm[f"{s}_elbow"]
        below = [i for i in range(len(bvh.joints)) if ank in _ancestors(bvh, i)]
        if below:
            tip = max(below, key=lambda i: np.linalg.norm(rest[i] - rest[ank]))
            ex[:, E[f"{s}_toe_end"]] = pos[:, tip]
        else:   # no toes in the skeleton: the foot points along the ankle's forward axis
            ex[:, E[f"{s}_toe_end"]] = pos[:, ank] + 0.13 * turned(ank, z_axis)
        # In the rest pose every joint frame is the world's: the forearm's rest direction, turned with
        # the wrist, is the hand's axis.
        ex[:, E[f"{s}_hand_axis"]] = aux(wri, rest[wri] - rest[elb])
        ex[:, E[f"{s}_hand_width"]] = aux(wri, z_axis)
        ex[:, E[f"{s}_foot_lateral"]] = aux(ank, x_axis)
    neck, top = jm["neck"], jm["head_top"]
    head_chain = _chain(bvh, neck, top)[::-1]
    ex[:, E["head_base"]] = _along(pos, head_chain, rest, 0.5)
    ex[:, E["head_forward"]] = ex[:, E["head_base"]] + _AUX * turned(bvh.joints[top].parent, z_axis)
    spine = _chain(bvh, jm["lumbar"], neck)[::-1]
    ex[:, E["spine_base"]] = pos[:, jm["lumbar"]]
    ex[:, E["spine1"]] = _along(pos, spine, rest, 1 / 3)
    ex[:, E["spine2"]] = _along(pos, spine, rest, 2 / 3)
    return np.concatenate([gt, bvh_to_model_axes(ex)], axis=1)


# ----------------------------------------------------------------------------- shape
@dataclass(frozen=True)
class SubjectShape:
    """Sizes of the rendered body in metres (radii and semi-axes), from the stature and build."""

    stature: float
    build: float
    thigh_r: float
    knee_r: float
    calf_r: float
    ankle_r: float
    deltoid_r: float
    upper_arm_r: float
    elbow_r: float
    forearm_r: float
    wrist_r: float
    neck_r: float
    hand_len: float
    hand_w: float
    hand_t: float
    foot_len: float
    foot_w: float
    foot_h: float
    heel_back: float
    head_w: float
    head_d: float
    head_h: float
    hip_w: float
    hip_d: float
    waist_w: float
    waist_d: float
    chest_w: float
    chest_d: float

    @staticmethod
    def of(stature: float, build: float, hip_half_width: float) -> "SubjectShape":
        S, b = stature, build
        thigh = 0.047 * S * b
        return SubjectShape(
            stature=S, build=b, thigh_r=thigh, knee_r=0.030 * S * b ** 0.7, calf_r=0.030 * S * b,
            ankle_r=0.018 * S * b ** 0.5, deltoid_r=0.029 * S * b, upper_arm_r=0.025 * S * b,
            elbow_r=0.020 * S * b ** 0.7, forearm_r=0.022 * S * b, wrist_r=0.0145 * S * b ** 0.5,
            neck_r=0.031 * S * b ** 0.7, hand_len=0.108 * S, hand_w=0.026 * S, hand_t=0.0085 * S * b ** 0.5,
            foot_len=0.152 * S, foot_w=0.028 * S, foot_h=ANKLE_HEIGHT * S, heel_back=0.035 * S,
            head_w=0.044 * S, head_d=0.055 * S, head_h=0.058 * S,
            hip_w=max(hip_half_width + 0.85 * thigh, 0.095 * S * b ** 0.8), hip_d=0.060 * S * b,
            waist_w=0.078 * S * b ** 1.3, waist_d=0.056 * S * b ** 1.5,
            chest_w=0.088 * S * b ** 0.7, chest_d=0.062 * S * b)

    def to_dict(self) -> dict:
        return {k: round(float(v), 5) for k, v in self.__dict__.items()}


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _perp(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """``v`` made perpendicular to the unit ``axis`` and unit length (..., 3)."""
    return _unit(v - np.sum(v * axis, axis=-1, keepdims=True) * axis)


def _lerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    return a + t * (b - a)


@dataclass
class Subject:
    """The placed subject of one clip segment (see the module docstring)."""

    landmarks: np.ndarray          # (F, len(LANDMARKS), 3) metres, placed
    shape: SubjectShape
    times: np.ndarray              # (F,) seconds into the clip
    offset: np.ndarray             # (3,) added to the mocap positions to place them
    factors: dict                  # segment group -> length factor against the mocap skeleton
    source_fps: float
    joint_map: dict

    @property
    def n_frames(self) -> int:
        return int(self.landmarks.shape[0])

    @property
    def joints(self) -> np.ndarray:
        """(F, 16, 3) ground truth in trackerd.model.body.JOINTS order."""
        return self.landmarks[:, :len(JOINTS)]

    def lm(self, name: str) -> np.ndarray:
        return self.landmarks[:, LM[name]]

    # ------------------------------------------------------------------ frames of the body
    def pelvis_frame(self):
        """(lateral, up, forward) unit axes (F, 3) of the pelvis: hip line and the lumbar joint above."""
        lat = _unit(self.lm("l_hip") - self.lm("r_hip"))
        up = _perp(self.lm("lumbar") - self.lm("pelvis"), lat)
        return lat, up, np.cross(lat, up)

    def chest_frame(self):
        """(lateral, up, forward) of the chest: the shoulder line and the spine towards the neck."""
        lat = _unit(self.lm("l_shoulder") - self.lm("r_shoulder"))
        up = _perp(self.lm("neck") - self.lm("spine1"), lat)
        return lat, up, np.cross(lat, up)

    def head_frame(self):
        """(lateral, up, forward) of the head: head base to top, the head joint's forward axis."""
        up = _unit(self.lm("head_top") - self.lm("head_base"))
        fwd = _perp(self.lm("head_forward") - self.lm("head_base"), up)
        return np.cross(up, fwd), up, fwd

    def limb(self, a: str, b: str):
        """(A, B, unit axis, length (F,)) of the bone from joint ``a`` to joint ``b``."""
        A, B = self.lm(a), self.lm(b)
        d = B - A
        L = np.linalg.norm(d, axis=-1)
        return A, B, d / np.maximum(L, 1e-9)[:, None], L

    def hand(self, s: str):
        """(wrist, axis, width axis, palm normal) of the ``s`` ('l'/'r') hand, unit axes (F, 3)."""
        W = self.lm(f"{s}_wrist")
        ax = _unit(self.lm(f"{s}_hand_axis") - W)
        wid = _perp(self.lm(f"{s}_hand_width") - W, ax)
        return W, ax, wid, np.cross(ax, wid)

    def foot(self, s: str):
        """(ankle, forward, lateral, up) of the ``s`` foot, unit axes (F, 3)."""
        A = self.lm(f"{s}_ankle")
        lat = _unit(self.lm(f"{s}_foot_lateral") - A)
        fwd = _perp(self.lm(f"{s}_toe_end") - A, lat)
        return A, fwd, lat, np.cross(fwd, lat)

    # ------------------------------------------------------------------ primitives
    def capsules(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Capsules of the body: A, B (F, N, 3), radius (N,), part (N,) (:data:`PARTS` index)."""
        sh = self.shape
        A, B, r, part = [], [], [], []

        def add(a, b, rad, p):
            A.append(a)
            B.append(b)
            r.append(rad)
            part.append(PART_INDEX[p])

        add(self.lm("neck"), self.lm("head_base"), sh.neck_r, "neck")
        for s in "lr":
            sho = self.lm(f"{s}_shoulder")
            add(_lerp(self.lm("neck"), sho, 0.25), sho, 0.75 * sh.deltoid_r, "torso")
            add(sho, self.lm(f"{s}_elbow"), sh.elbow_r, f"{s}_upper_arm")
            add(self.lm(f"{s}_elbow"), self.lm(f"{s}_wrist"), sh.wrist_r, f"{s}_forearm")
            add(self.lm(f"{s}_hip"), self.lm(f"{s}_knee"), sh.knee_r, f"{s}_thigh")
            add(self.lm(f"{s}_knee"), self.lm(f"{s}_ankle"), sh.ankle_r, f"{s}_shank")
        return np.stack(A, 1), np.stack(B, 1), np.array(r), np.array(part)

    def ellipsoids(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ellipsoids of the body: centre (F, N, 3), axes (F, N, 3, 3) (column k: semi-axis k as a
        vector), part (N,)."""
        sh = self.shape
        C, M, part = [], [], []

        def add(c, axes, semi, p):
            C.append(c)
            M.append(np.stack([ax * s for ax, s in zip(axes, semi)], axis=-1))
            part.append(PART_INDEX[p])

        plat, pup, pfwd = self.pelvis_frame()
        clat, cup, cfwd = self.chest_frame()
        pel, lum, neck = self.lm("pelvis"), self.lm("lumbar"), self.lm("neck")
        trunk = np.linalg.norm(neck - self.lm("spine_base"), axis=-1)[:, None]
        add(pel + pup * (0.01 * sh.stature), (plat, pfwd, pup), (sh.hip_w, sh.hip_d, 0.068 * sh.stature), "pelvis")
        wlat = _unit(plat + clat)
        wup = _perp(self.lm("spine1") - self.lm("spine_base"), wlat)
        add(_lerp(lum, self.lm("spine1"), 0.6) + np.cross(wlat, wup) * (0.1 * sh.waist_d),
            (wlat, np.cross(wlat, wup), wup), (sh.waist_w, sh.waist_d, 0.3 * trunk), "torso")
        add(_lerp(self.lm("spine1"), neck, 0.45) + cfwd * (0.12 * sh.chest_d), (clat, cfwd, cup),
            (sh.chest_w, sh.chest_d, 0.36 * trunk), "torso")
        hlat, hup, hfwd = self.head_frame()
        add(self.lm("head_top") - hup * (sh.head_h - 0.004) + hfwd * (0.15 * sh.head_d), (hlat, hfwd, hup),
            (sh.head_w, sh.head_d, sh.head_h), "head")
        for s in "lr":
            S, E, W = self.lm(f"{s}_shoulder"), self.lm(f"{s}_elbow"), self.lm(f"{s}_wrist")
            _, _, ua, lua = self.limb(f"{s}_shoulder", f"{s}_elbow")
            _, _, fa, lfa = self.limb(f"{s}_elbow", f"{s}_wrist")
            ref = _perp(np.where(np.abs(np.sum(ua * pfwd, -1, keepdims=True)) < 0.9, pfwd, plat), ua)
            add(S, (ref, np.cross(ua, ref), ua), (sh.deltoid_r, sh.deltoid_r, 1.25 * sh.deltoid_r), f"{s}_upper_arm")
            add(_lerp(S, E, 0.42), (ref, np.cross(ua, ref), ua), (sh.upper_arm_r, sh.upper_arm_r, 0.45 * lua[:, None]),
                f"{s}_upper_arm")
            fref = _perp(ref, fa)
            add(_lerp(E, W, 0.3), (fref, np.cross(fa, fref), fa),
                (sh.forearm_r, 0.85 * sh.forearm_r, 0.42 * lfa[:, None]), f"{s}_forearm")
            Wr, hax, hwid, hnorm = self.hand(s)
            add(Wr + hax * (0.45 * sh.hand_len), (hnorm, hwid, hax), (sh.hand_t, sh.hand_w, 0.5 * sh.hand_len),
                f"{s}_hand")
            H, K, Ak = self.lm(f"{s}_hip"), self.lm(f"{s}_knee"), self.lm(f"{s}_ankle")
            _, _, th, lth = self.limb(f"{s}_hip", f"{s}_knee")
            _, _, shk, lsh = self.limb(f"{s}_knee", f"{s}_ankle")
            tref = _perp(pfwd, th)
            add(_lerp(H, K, 0.4), (tref, np.cross(th, tref), th), (sh.thigh_r, sh.thigh_r, 0.55 * lth[:, None]),
                f"{s}_thigh")
            sref = _perp(pfwd, shk)
            add(_lerp(K, Ak, 0.32) - sref * (0.15 * sh.calf_r), (sref, np.cross(shk, sref), shk),
                (sh.calf_r, sh.calf_r, 0.4 * lsh[:, None]), f"{s}_shank")
            A, ffwd, flat, fup = self.foot(s)
            add(A + ffwd * (0.5 * sh.foot_len - sh.heel_back) - fup * (0.55 * sh.foot_h), (ffwd, flat, fup),
                (0.5 * sh.foot_len, sh.foot_w, 0.55 * sh.foot_h), f"{s}_foot")
        return np.stack(C, 1), np.stack(M, 1), np.array(part)

    def lowest_point(self) -> np.ndarray:
        """(F,) height of the body's lowest point in each frame (capsules and ellipsoids)."""
        A, B, r, _ = self.capsules()
        C, M, _ = self.ellipsoids()
        cap = np.minimum(A[..., 2], B[..., 2]) - r
        ell = C[..., 2] - np.linalg.norm(M[..., 2, :], axis=-1)
        return np.minimum(cap.min(axis=1), ell.min(axis=1))

    # ------------------------------------------------------------------ clothing frames
    def part_frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per part the frame its clothing pattern follows: origin, unit axis, unit reference across
        the axis (F, P, 3 each) and the axial coordinate of the origin (F, P): a point P of the part
        is at ``s = s0 + (P - origin) . axis`` along it (along the whole arm from the shoulder, the
        whole leg from the hip, the trunk from the hip line)."""
        F, P = self.n_frames, len(PARTS)
        o = np.zeros((F, P, 3))
        ax = np.zeros((F, P, 3))
        ref = np.zeros((F, P, 3))
        s0 = np.zeros((F, P))
        plat, pup, pfwd = self.pelvis_frame()
        for name in ("pelvis", "torso", "neck"):
            o[:, PART_INDEX[name]], ax[:, PART_INDEX[name]], ref[:, PART_INDEX[name]] = self.lm("pelvis"), pup, plat
        hlat, hup, hfwd = self.head_frame()
        C, _, part = self.ellipsoids()
        o[:, PART_INDEX["head"]] = C[:, list(part).index(PART_INDEX["head"])]
        ax[:, PART_INDEX["head"]], ref[:, PART_INDEX["head"]] = hup, hfwd
        for s in "lr":
            for (a, b, name, first) in ((f"{s}_shoulder", f"{s}_elbow", f"{s}_upper_arm", None),
                                        (f"{s}_elbow", f"{s}_wrist", f"{s}_forearm", (f"{s}_shoulder", f"{s}_elbow")),
                                        (f"{s}_hip", f"{s}_knee", f"{s}_thigh", None),
                                        (f"{s}_knee", f"{s}_ankle", f"{s}_shank", (f"{s}_hip", f"{s}_knee"))):
                A, _, u, _ = self.limb(a, b)
                k = PART_INDEX[name]
                o[:, k], ax[:, k] = A, u
                ref[:, k] = _perp(np.where(np.abs(np.sum(u * pfwd, -1, keepdims=True)) < 0.9, pfwd, plat), u)
                if first is not None:
                    s0[:, k] = self.limb(*first)[3]
            W, hax, hwid, _ = self.hand(s)
            o[:, PART_INDEX[f"{s}_hand"]], ax[:, PART_INDEX[f"{s}_hand"]], ref[:, PART_INDEX[f"{s}_hand"]] = W, hax, hwid
            A, ffwd, flat, _ = self.foot(s)
            o[:, PART_INDEX[f"{s}_foot"]], ax[:, PART_INDEX[f"{s}_foot"]], ref[:, PART_INDEX[f"{s}_foot"]] = A, ffwd, flat
        return o, ax, ref, s0


def build_subject(bvh: BVH, fps: float, *, start: float = 0.0, frames: int | None = None,
                  seconds: float | None = None, spec: SubjectSpec = SubjectSpec(), seed: int = 0,
                  unit_scale: float = CMU_UNIT, mapping=None) -> Subject:
    """The placed :class:`Subject` of a segment of ``bvh`` at ``fps`` (see the module docstring)."""
    spec.validate()
    scaled, factors = scale_skeleton(bvh, spec, seed, unit_scale, mapping)
    jm = choose_joint_map(scaled, mapping)
    lms = _landmarks(scaled, jm, unit_scale, mapping)
    times, T = resample_positions(BVHPositions(lms, scaled.fps, scaled.source, jm), fps, start, frames, seconds)
    stature = skeleton_stature(scaled, jm, unit_scale)
    hip_half = 0.5 * float(np.median(np.linalg.norm(T[:, JOINT_INDEX["l_hip"]] - T[:, JOINT_INDEX["r_hip"]], axis=-1)))
    shape = SubjectShape.of(stature, spec.build, hip_half)
    offset = np.zeros(3)
    pel = T[:, JOINT_INDEX["pelvis"], :2]
    offset[:2] = -0.5 * (pel.min(axis=0) + pel.max(axis=0))
    sub = Subject(T + offset, shape, times, offset, factors, float(scaled.fps),
                  {k: scaled.joints[v].name for k, v in jm.items()})
    dz = -float(sub.lowest_point().min())
    sub.landmarks[..., 2] += dz
    sub.offset[2] = dz
    return sub


def measurements(joints: np.ndarray) -> dict[str, float]:
    """True segment lengths and widths (m) of ground-truth joints (F, 16, 3): distances between the
    joints, the mean over frames (and over both sides for limbs); per side too (``l_thigh`` ...)."""
    J = JOINT_INDEX

    def d(a: str, b: str) -> float:
        return float(np.mean(np.linalg.norm(joints[:, J[a]] - joints[:, J[b]], axis=-1)))

    out = {}
    for name, (a, b) in {"upper_arm": ("shoulder", "elbow"), "forearm": ("elbow", "wrist"),
                         "thigh": ("hip", "knee"), "shank": ("knee", "ankle")}.items():
        sides = [d(f"{s}_{a}", f"{s}_{b}") for s in "lr"]
        out[name] = round(0.5 * sum(sides), 5)
        for s, v in zip("lr", sides):
            out[f"{s}_{name}"] = round(v, 5)
    out["hip_width"] = round(d("l_hip", "r_hip"), 5)
    out["shoulder_width"] = round(d("l_shoulder", "r_shoulder"), 5)
    out["trunk"] = round(d("pelvis", "neck"), 5)
    out["head"] = round(d("neck", "head_top"), 5)
    return out
