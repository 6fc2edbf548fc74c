"""The paper's body model: 11 truncated cones on a 26-DOF kinematic chain (numpy reference).

Frames: world Z up, metres. In the zero pose the subject stands upright at the origin facing +x,
left side towards +y, arms hanging down, legs straight. Every joint rotation is a product of
elementary rotations about the parent segment's axes (x forward, y left, z up in the zero pose);
see docs/body-model.md for the table. The Warp kernel in :mod:`trackerd.track.kernels.fk` implements the
same chain and is tested against :func:`forward_kinematics`.
"""
from __future__ import annotations

import os
import re
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import yaml

from trackerd.errors import ConfigError

NDOF = 26

# (name, lower, upper, group) -- angles in radians, positions in metres.
_PI = float(np.pi)
DOF_TABLE: list[tuple[str, float, float, str]] = [
    ("root_x", -20.0, 20.0, "position"),
    ("root_y", -20.0, 20.0, "position"),
    ("root_z", 0.2, 2.5, "position"),
    ("root_yaw", -2 * _PI, 2 * _PI, "orientation"),   # about world z
    ("root_pitch", -1.2, 1.2, "orientation"),         # about the pelvis y (lean forward > 0)
    ("root_roll", -0.8, 0.8, "orientation"),          # about the pelvis x
    ("torso_flex", -0.5, 1.4, "spine"),               # forward bend > 0
    ("torso_lateral", -0.6, 0.6, "spine"),            # lean to the subject's right > 0
    ("torso_twist", -0.9, 0.9, "spine"),              # about the spine axis, to the left > 0
    ("head_flex", -0.8, 0.9, "spine"),                # nod forward > 0
    ("l_shoulder_flex", -1.2, 3.1, "arms"),           # raise forward > 0
    ("l_shoulder_abd", -0.5, 3.0, "arms"),            # raise sideways > 0
    ("l_shoulder_twist", -1.6, 1.6, "arms"),          # about the upper-arm axis
    ("l_elbow_flex", 0.0, 2.6, "arms"),
    ("r_shoulder_flex", -1.2, 3.1, "arms"),
    ("r_shoulder_abd", -0.5, 3.0, "arms"),
    ("r_shoulder_twist", -1.6, 1.6, "arms"),
    ("r_elbow_flex", 0.0, 2.6, "arms"),
    ("l_hip_flex", -0.7, 2.2, "legs"),                # thigh forward > 0
    ("l_hip_abd", -0.5, 1.0, "legs"),                 # thigh sideways > 0
    ("l_hip_twist", -0.9, 0.9, "legs"),
    ("l_knee_flex", 0.0, 2.5, "legs"),                # shank backward > 0
    ("r_hip_flex", -0.7, 2.2, "legs"),
    ("r_hip_abd", -0.5, 1.0, "legs"),
    ("r_hip_twist", -0.9, 0.9, "legs"),
    ("r_knee_flex", 0.0, 2.5, "legs"),
]
DOF_NAMES = [d[0] for d in DOF_TABLE]
DOF_LOWER = np.array([d[1] for d in DOF_TABLE])
DOF_UPPER = np.array([d[2] for d in DOF_TABLE])
DOF_GROUPS = [d[3] for d in DOF_TABLE]
DOF_INDEX = {n: i for i, n in enumerate(DOF_NAMES)}

SEGMENTS = ["pelvis", "torso", "head", "l_upper_arm", "l_lower_arm", "r_upper_arm", "r_lower_arm",
            "l_upper_leg", "l_lower_leg", "r_upper_leg", "r_lower_leg"]
NSEG = len(SEGMENTS)
ALL_CONES = (1 << NSEG) - 1   # a bit mask of cones (bit s: SEGMENTS[s]) that selects all of them

JOINTS = ["pelvis", "lumbar", "neck", "head_top", "l_shoulder", "l_elbow", "l_wrist", "r_shoulder",
          "r_elbow", "r_wrist", "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle"]
NJOINT = len(JOINTS)
JOINT_INDEX = {n: i for i, n in enumerate(JOINTS)}
# Bones for drawing skeletons (pairs of joint indices).
BONES = [(0, 1), (1, 2), (2, 3), (2, 4), (4, 5), (5, 6), (2, 7), (7, 8), (8, 9), (0, 10), (10, 11),
         (11, 12), (0, 13), (13, 14), (14, 15)]
# Parent of each joint in the chain (-1 for the root) -- used by exporters (BVH).
JOINT_PARENTS = [-1, 0, 1, 2, 2, 4, 5, 2, 7, 8, 0, 10, 11, 0, 13, 14]


@dataclass(frozen=True)
class BodyDims:
    """Segment lengths and cone radii in metres. ``r1`` is the radius at a cone's start (A), ``r2`` at its end (B)."""

    name: str = "medium"
    height: float = 1.75
    pelvis_below: float = 0.06      # pelvis cone extends this far below the hip line
    pelvis_len: float = 0.10        # hip line (root) to the lumbar joint
    pelvis_r1: float = 0.15
    pelvis_r2: float = 0.14
    hip_half_width: float = 0.09
    torso_len: float = 0.45         # lumbar joint to the neck
    torso_r1: float = 0.13
    torso_r2: float = 0.16
    shoulder_half_width: float = 0.19
    shoulder_drop: float = 0.05     # shoulders sit this far below the neck
    head_len: float = 0.24          # neck to the top of the head
    head_r1: float = 0.06
    head_r2: float = 0.095
    upper_arm_len: float = 0.29
    upper_arm_r1: float = 0.05
    upper_arm_r2: float = 0.04
    lower_arm_len: float = 0.27
    lower_arm_r1: float = 0.04
    lower_arm_r2: float = 0.03
    upper_leg_len: float = 0.43
    upper_leg_r1: float = 0.08
    upper_leg_r2: float = 0.055
    lower_leg_len: float = 0.43
    lower_leg_r1: float = 0.05
    lower_leg_r2: float = 0.04
    ankle_height: float = 0.07      # ankle above the floor when standing (for the height)

    def scaled(self, factor: float, name: str | None = None) -> "BodyDims":
        vals = {f.name: getattr(self, f.name) * factor for f in fields(self) if f.name != "name"}
        return replace(self, name=name or f"{self.name}x{factor:.3f}", **vals)

    def scaled_to_height(self, height: float) -> "BodyDims":
        return self.scaled(height / self.model_height(), name=f"{self.name}@{height:.2f}m")

    def model_height(self) -> float:
        return (self.ankle_height + self.lower_leg_len + self.upper_leg_len + self.pelvis_len
                + self.torso_len + self.head_len)

    def standing_root_height(self) -> float:
        return self.ankle_height + self.lower_leg_len + self.upper_leg_len

    def radii(self) -> np.ndarray:
        """(11, 2) cone radii at A and B, in SEGMENTS order."""
        d = self
        return np.array([
            [d.pelvis_r1, d.pelvis_r2], [d.torso_r1, d.torso_r2], [d.head_r1, d.head_r2],
            [d.upper_arm_r1, d.upper_arm_r2], [d.lower_arm_r1, d.lower_arm_r2],
            [d.upper_arm_r1, d.upper_arm_r2], [d.lower_arm_r1, d.lower_arm_r2],
            [d.upper_leg_r1, d.upper_leg_r2], [d.lower_leg_r1, d.lower_leg_r2],
            [d.upper_leg_r1, d.upper_leg_r2], [d.lower_leg_r1, d.lower_leg_r2]])

    def as_vector(self) -> np.ndarray:
        """All numeric fields in declaration order (the layout the Warp FK kernel reads)."""
        return np.array([getattr(self, f.name) for f in fields(self) if f.name != "name"], dtype=np.float64)

    def to_dict(self) -> dict:
        return asdict(self)


DIM_FIELDS = [f.name for f in fields(BodyDims) if f.name != "name"]


# ----------------------------------------------------------------------------- presets
def presets_dir() -> Path:
    """The body presets shipped inside the package (trackerd/data/bodies), or $TRACKERD_BODIES."""
    env = os.environ.get("TRACKERD_BODIES")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "data" / "bodies"


def load_body(path) -> BodyDims:
    """Load a body preset YAML: ``name``, ``height`` and a ``dims`` mapping of BodyDims fields (metres)."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(path, "(file)", "an existing body preset YAML file") from None
    except yaml.YAMLError as e:
        raise ConfigError(path, "(syntax)", "valid YAML", str(e).splitlines()[0]) from None
    if not isinstance(doc, dict):
        raise ConfigError(path, "(top level)", "a mapping with name, height, dims", type(doc).__name__)
    unknown = set(doc) - {"name", "height", "dims", "description"}
    if unknown:
        raise ConfigError(path, sorted(unknown)[0], "one of name, height, dims, description")
    dims = doc.get("dims")
    if not isinstance(dims, dict):
        raise ConfigError(path, "dims", "a mapping of segment dimensions in metres", dims)
    vals = {}
    for k, v in dims.items():
        if k not in DIM_FIELDS or k == "height":
            raise ConfigError(path, f"dims.{k}", f"one of {', '.join(f for f in DIM_FIELDS if f != 'height')}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0 or v > 3:
            raise ConfigError(path, f"dims.{k}", "a positive length in metres (0 < x <= 3)", v)
        vals[k] = float(v)
    name = doc.get("name", path.stem)
    if not isinstance(name, str):
        raise ConfigError(path, "name", "a string", name)
    body = BodyDims(name=name, **vals)
    body = replace(body, height=body.model_height())
    h = doc.get("height")
    if h is not None:
        if isinstance(h, bool) or not isinstance(h, (int, float)) or not (0.5 < h < 2.6):
            raise ConfigError(path, "height", "a standing height in metres between 0.5 and 2.6", h)
        body = replace(body.scaled_to_height(float(h)), name=name)
    return body


def list_presets() -> dict[str, Path]:
    d = presets_dir()
    return {p.stem: p for p in sorted(d.glob("*.yaml"))}


def get_body(name_or_path: str = "medium", height: float | None = None) -> BodyDims:
    """A preset by name (trackerd/data/bodies/NAME.yaml), a scaled preset ("NAMExSCALE", as the automatic
    start names the body it picked) or a path, optionally scaled to ``height`` metres."""
    p = Path(name_or_path)
    scaled = re.fullmatch(r"(.+)x(\d+(?:\.\d+)?)", str(name_or_path))
    if scaled and scaled.group(1) in list_presets():
        # "mediumx1.03": a preset scaled by the automatic start (the name the tracker reports)
        body = get_body(scaled.group(1)).scaled(float(scaled.group(2)), name=name_or_path)
        return body if height is None else replace(body.scaled_to_height(height), name=body.name)
    if not p.suffix:
        presets = list_presets()
        if name_or_path not in presets:
            raise ConfigError(presets_dir(), "body", f"one of the presets {sorted(presets)}", name_or_path)
        p = presets[name_or_path]
    body = load_body(p)
    if height is not None:
        body = replace(body.scaled_to_height(height), name=body.name)
    return body


# ----------------------------------------------------------------------------- FK
def _rx(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _rvec(s):
    """Rotation matrices (N, 3, 3) of rotation vectors s (N, 3) (axis times angle, Rodrigues)."""
    th = np.linalg.norm(s, axis=-1)
    tiny = th < 1e-9
    safe = np.where(tiny, 1.0, th)
    a = np.where(tiny, 1.0, np.sin(th) / safe)                        # sin(t) / t
    b = 0.5 * np.where(tiny, 1.0, np.sin(0.5 * th) / (0.5 * safe)) ** 2  # (1 - cos t) / t^2
    z = np.zeros_like(th)
    K = np.stack([np.stack([z, -s[..., 2], s[..., 1]], -1), np.stack([s[..., 2], z, -s[..., 0]], -1),
                  np.stack([-s[..., 1], s[..., 0], z], -1)], -2)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def shoulder_rotation(flex, abd, twist, side):
    """The upper arm's rotation in the torso frame (swing-twist; docs/body-model.md).

    The swing is one rotation about a horizontal axis, the rotation vector (side·abd, −flex, 0): for
    small angles the same as the hip's ``Ry(−flex)·Rx(side·abd)``, but with no singularity short of
    the arm pointing straight up (Euler angles lock with the arm raised sideways, abduction pi/2,
    where flexion and twist turn about the same axis). Then the twist about the upper arm's axis.
    """
    flex, abd, twist = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (flex, abd, twist)))
    swing = np.stack([side * abd, -flex, np.zeros_like(flex)], -1)
    return _rvec(swing) @ _rz(side * twist)


def hip_rotation(flex, abd, twist, side):
    """The thigh's rotation in the pelvis frame: ``Ry(−flex)·Rx(side·abd)·Rz(side·twist)``. These
    Euler angles lock at abduction pi/2, outside the hip's limits."""
    return _ry(-np.asarray(flex, dtype=np.float64)) @ _rx(side * np.asarray(abd, dtype=np.float64)) \
        @ _rz(side * np.asarray(twist, dtype=np.float64))


def _mv(R, v):
    """R (N,3,3) times a constant or per-particle vector v (3,) / (N,3)."""
    return np.einsum("nij,...j->ni", R, v) if np.ndim(v) == 1 else np.einsum("nij,nj->ni", R, v)


@dataclass
class FKResult:
    A: np.ndarray        # (N, 11, 3) cone start points
    B: np.ndarray        # (N, 11, 3) cone end points
    radii: np.ndarray    # (11, 2)
    joints: np.ndarray   # (N, 16, 3)


def forward_kinematics(state, body: BodyDims = BodyDims()) -> FKResult:
    """Cones and named joints for poses ``state`` (N, 26) or (26,)."""
    x = np.asarray(state, dtype=np.float64)
    single = x.ndim == 1
    x = np.atleast_2d(x)
    n = x.shape[0]
    d = body
    e3 = np.array([0.0, 0.0, 1.0])
    p0 = x[:, 0:3]
    R0 = _rz(x[:, 3]) @ _ry(x[:, 4]) @ _rx(x[:, 5])
    lumbar = p0 + _mv(R0, e3 * d.pelvis_len)
    pel_a = p0 - _mv(R0, e3 * d.pelvis_below)
    Rt = R0 @ _ry(x[:, 6]) @ _rx(x[:, 7]) @ _rz(x[:, 8])
    neck = lumbar + _mv(Rt, e3 * d.torso_len)
    sh_l = lumbar + _mv(Rt, np.array([0.0, d.shoulder_half_width, d.torso_len - d.shoulder_drop]))
    sh_r = lumbar + _mv(Rt, np.array([0.0, -d.shoulder_half_width, d.torso_len - d.shoulder_drop]))
    Rh = Rt @ _ry(x[:, 9])
    head = neck + _mv(Rh, e3 * d.head_len)

    def limb(root, Rparent, i_flex, i_abd, i_twist, i_bend, side, upper_len, lower_len, bend_sign, rotation):
        Ru = Rparent @ rotation(x[:, i_flex], x[:, i_abd], x[:, i_twist], side)
        mid = root + _mv(Ru, -e3 * upper_len)
        Rl = Ru @ _ry(bend_sign * x[:, i_bend])
        end = mid + _mv(Rl, -e3 * lower_len)
        return mid, end

    el_l, wr_l = limb(sh_l, Rt, 10, 11, 12, 13, 1.0, d.upper_arm_len, d.lower_arm_len, -1.0, shoulder_rotation)
    el_r, wr_r = limb(sh_r, Rt, 14, 15, 16, 17, -1.0, d.upper_arm_len, d.lower_arm_len, -1.0, shoulder_rotation)
    hip_l = p0 + _mv(R0, np.array([0.0, d.hip_half_width, 0.0]))
    hip_r = p0 + _mv(R0, np.array([0.0, -d.hip_half_width, 0.0]))
    kn_l, an_l = limb(hip_l, R0, 18, 19, 20, 21, 1.0, d.upper_leg_len, d.lower_leg_len, 1.0, hip_rotation)
    kn_r, an_r = limb(hip_r, R0, 22, 23, 24, 25, -1.0, d.upper_leg_len, d.lower_leg_len, 1.0, hip_rotation)

    A = np.stack([pel_a, lumbar, neck, sh_l, el_l, sh_r, el_r, hip_l, kn_l, hip_r, kn_r], axis=1)
    B = np.stack([lumbar, neck, head, el_l, wr_l, el_r, wr_r, kn_l, an_l, kn_r, an_r], axis=1)
    joints = np.stack([p0, lumbar, neck, head, sh_l, el_l, wr_l, sh_r, el_r, wr_r,
                       hip_l, kn_l, an_l, hip_r, kn_r, an_r], axis=1)
    if single:
        return FKResult(A[0], B[0], body.radii(), joints[0])
    assert A.shape == (n, NSEG, 3)
    return FKResult(A, B, body.radii(), joints)


def joints_dict(joints: np.ndarray) -> dict[str, list[float]]:
    """{name: [x, y, z]} for one pose's (16, 3) joints."""
    return {n: [float(v) for v in joints[i]] for i, n in enumerate(JOINTS)}


def neutral_pose(body: BodyDims = BodyDims(), x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """Standing pose at ground position (x, y) facing ``yaw``, arms slightly away from the body."""
    s = np.zeros(NDOF)
    s[0], s[1], s[2] = x, y, body.standing_root_height()
    s[3] = yaw
    s[DOF_INDEX["l_shoulder_abd"]] = s[DOF_INDEX["r_shoulder_abd"]] = 0.15
    s[DOF_INDEX["l_elbow_flex"]] = s[DOF_INDEX["r_elbow_flex"]] = 0.15
    return s


def clamp_to_limits(state: np.ndarray) -> np.ndarray:
    return np.clip(state, DOF_LOWER, DOF_UPPER)
