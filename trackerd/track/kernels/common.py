"""Shared Warp definitions for the PSO kernels: sizes, local vector types, rotations.

Layouts (device arrays, one set per swarm; P particles, C cameras, H x W tracking resolution):
  x, v, pbest          float32 (P, 26)       particle positions, velocities, personal bests
  pbest_f              float32 (P,)          personal best fitness (lower is better)
  cones_a, cones_b     vec3    (P, 11)       cone axis end points (forward kinematics)
  quads                vec2    (P, C, 11, 4) projected trapezoid corners A+, A-, B-, B+ (pixels)
  quad_ok              int32   (P, C, 11)    1 where all four corners are in front of the camera
  quad_y, quad_x       vec2    (P, C, 11)    vertical / horizontal extent of each trapezoid
  quad_z               vec2    (P, C, 11)    camera depth (m) of each cone's axis ends A, B
  pref                 int32   (C, H, W+1)   per-row prefix sums of the silhouette
  dist                 float32 (C, H, W)     normalised edge distance map in [0, 1]
"""
from __future__ import annotations

import warp as wp

from trackerd.model.body import DOF_INDEX as _DOF_INDEX

wp.config.enable_backward = False

NDOF = 26
NSEG = 11

# the limbs' DOFs in the body's table (trackerd/model/body.py): four per limb (flex, abduction, twist,
# elbow/knee), left arm, right arm, left leg, right leg in a row from l_shoulder_flex on
LIMB_DOF0 = wp.constant(_DOF_INDEX["l_shoulder_flex"])
LIMB_DOFS = wp.constant(_DOF_INDEX["r_shoulder_flex"] - _DOF_INDEX["l_shoulder_flex"])
LIMB_ABD = wp.constant(_DOF_INDEX["l_shoulder_abd"] - _DOF_INDEX["l_shoulder_flex"])
LIMB_TWIST = wp.constant(_DOF_INDEX["l_shoulder_twist"] - _DOF_INDEX["l_shoulder_flex"])
LIMB_BEND = wp.constant(_DOF_INDEX["l_elbow_flex"] - _DOF_INDEX["l_shoulder_flex"])

# the pelvis's orientation (yaw, pitch, roll in a row) and the spine's (flex, lateral, twist in a
# row), for the trunk coupling (kernels/swarm.py coupling_of)
ROOT_YAW = wp.constant(_DOF_INDEX["root_yaw"])
ROOT_PITCH = wp.constant(_DOF_INDEX["root_pitch"])
ROOT_ROLL = wp.constant(_DOF_INDEX["root_roll"])
TORSO_FLEX = wp.constant(_DOF_INDEX["torso_flex"])
TORSO_LATERAL = wp.constant(_DOF_INDEX["torso_lateral"])
TORSO_TWIST = wp.constant(_DOF_INDEX["torso_twist"])
assert (_DOF_INDEX["root_pitch"], _DOF_INDEX["root_roll"]) == (_DOF_INDEX["root_yaw"] + 1, _DOF_INDEX["root_yaw"] + 2)
assert _DOF_INDEX["torso_twist"] == _DOF_INDEX["torso_flex"] + 2 and _DOF_INDEX["torso_flex"] > _DOF_INDEX["root_roll"]

vec11i = wp.types.vector(length=NSEG, dtype=wp.int32)


@wp.func
def rot_x(a: float) -> wp.mat33:
    c = wp.cos(a)
    s = wp.sin(a)
    return wp.mat33(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)


@wp.func
def rot_y(a: float) -> wp.mat33:
    c = wp.cos(a)
    s = wp.sin(a)
    return wp.mat33(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)


@wp.func
def rot_z(a: float) -> wp.mat33:
    c = wp.cos(a)
    s = wp.sin(a)
    return wp.mat33(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)


@wp.func
def shoulder_rot(flex: float, abd: float, twist: float, side: float) -> wp.mat33:
    """trackerd.model.body.shoulder_rotation: the swing about the horizontal axis (side·abd, −flex, 0)
    (Rodrigues), then the twist about the upper arm's axis."""
    sx = side * abd
    sy = -flex
    th = wp.sqrt(sx * sx + sy * sy)
    a = float(1.0)
    b = float(0.5)
    if th > 1.0e-6:
        a = wp.sin(th) / th
        h = wp.sin(0.5 * th) / (0.5 * th)
        b = 0.5 * h * h
    # K = skew(sx, sy, 0); K^2 = s s^T - |s|^2 I
    swing = wp.mat33(1.0 + b * (sx * sx - th * th), b * sx * sy, a * sy,
                     b * sx * sy, 1.0 + b * (sy * sy - th * th), -a * sx,
                     -a * sy, a * sx, 1.0 - b * th * th)
    return swing * rot_z(side * twist)
