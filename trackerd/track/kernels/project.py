"""PSO phase 2: forward kinematics of every particle, and projection of the 11 cones into every camera.

Each truncated cone (axis A-B, radii r1 at A, r2 at B) is drawn as the paper's trapezoid: the plane
through the axis and the camera centre gives the side direction s = normalise((B - A) x (M - C)),
M the axis midpoint, C the camera centre; the corners A + r1 s, A - r1 s, B - r2 s, B + r2 s are
projected through the full camera model (OpenCV distortion). The numpy reference is
:func:`trackerd.track.reference.project_trapezoids` and :func:`trackerd.model.body.forward_kinematics`.
"""
from __future__ import annotations

import warp as wp

from trackerd.model.body import DIM_FIELDS
from trackerd.track.kernels.common import rot_x, rot_y, rot_z, shoulder_rot

# Indices of body dimensions in the `body` array (trackerd.model.body.BodyDims.as_vector order).
_I = {n: i for i, n in enumerate(DIM_FIELDS)}
B_PELVIS_BELOW = wp.constant(_I["pelvis_below"])
B_PELVIS_LEN = wp.constant(_I["pelvis_len"])
B_HIP_HALF = wp.constant(_I["hip_half_width"])
B_TORSO_LEN = wp.constant(_I["torso_len"])
B_SHOULDER_HALF = wp.constant(_I["shoulder_half_width"])
B_SHOULDER_DROP = wp.constant(_I["shoulder_drop"])
B_HEAD_LEN = wp.constant(_I["head_len"])
B_UARM = wp.constant(_I["upper_arm_len"])
B_LARM = wp.constant(_I["lower_arm_len"])
B_ULEG = wp.constant(_I["upper_leg_len"])
B_LLEG = wp.constant(_I["lower_leg_len"])
B_PELVIS_R1 = wp.constant(_I["pelvis_r1"])
B_TORSO_R1 = wp.constant(_I["torso_r1"])
B_HEAD_R1 = wp.constant(_I["head_r1"])
B_UARM_R1 = wp.constant(_I["upper_arm_r1"])
B_LARM_R1 = wp.constant(_I["lower_arm_r1"])
B_ULEG_R1 = wp.constant(_I["upper_leg_r1"])
B_LLEG_R1 = wp.constant(_I["lower_leg_r1"])


@wp.func
def limb_mid(root: wp.vec3, Ru: wp.mat33, length: float) -> wp.vec3:
    return root + Ru * wp.vec3(0.0, 0.0, -length)


@wp.kernel
def forward_kinematics_chains(x: wp.array2d(dtype=float), body: wp.array2d(dtype=float),
                              cones_a: wp.array2d(dtype=wp.vec3), cones_b: wp.array2d(dtype=wp.vec3),
                              joints: wp.array2d(dtype=wp.vec3)):
    """The kinematic chain of trackerd.model.body.forward_kinematics, one thread per (branch, particle):
    branch 0 the trunk (pelvis, torso, head), 1-2 the arms, 3-4 the legs. Each thread's serial chain
    is a third of the whole (a single serial chain per particle is latency-bound, about 40 us per
    launch on an H100); consecutive threads share the branch, so warps do not diverge. Each particle has
    its own body dimensions (row p of ``body``, BodyDims.as_vector), so one launch can compare bodies."""
    chain, p = wp.tid()
    e3 = wp.vec3(0.0, 0.0, 1.0)
    p0 = wp.vec3(x[p, 0], x[p, 1], x[p, 2])
    R0 = rot_z(x[p, 3]) * rot_y(x[p, 4]) * rot_x(x[p, 5])
    if chain >= 3:
        side = float(1.0)
        i0 = 18
        cone = 7
        jnt = 10
        if chain == 4:
            side = -1.0
            i0 = 22
            cone = 9
            jnt = 13
        hip = p0 + R0 * wp.vec3(0.0, side * body[p, B_HIP_HALF], 0.0)
        Ru = R0 * rot_y(-x[p, i0]) * rot_x(side * x[p, i0 + 1]) * rot_z(side * x[p, i0 + 2])
        kn = limb_mid(hip, Ru, body[p, B_ULEG])
        an = limb_mid(kn, Ru * rot_y(x[p, i0 + 3]), body[p, B_LLEG])
        cones_a[p, cone] = hip
        cones_b[p, cone] = kn
        cones_a[p, cone + 1] = kn
        cones_b[p, cone + 1] = an
        joints[p, jnt] = hip
        joints[p, jnt + 1] = kn
        joints[p, jnt + 2] = an
    else:
        lumbar = p0 + R0 * (e3 * body[p, B_PELVIS_LEN])
        Rt = R0 * rot_y(x[p, 6]) * rot_x(x[p, 7]) * rot_z(x[p, 8])
        tl = body[p, B_TORSO_LEN]
        if chain == 0:
            neck = lumbar + Rt * (e3 * tl)
            head = neck + (Rt * rot_y(x[p, 9])) * (e3 * body[p, B_HEAD_LEN])
            cones_a[p, 0] = p0 - R0 * (e3 * body[p, B_PELVIS_BELOW])
            cones_b[p, 0] = lumbar
            cones_a[p, 1] = lumbar
            cones_b[p, 1] = neck
            cones_a[p, 2] = neck
            cones_b[p, 2] = head
            joints[p, 0] = p0
            joints[p, 1] = lumbar
            joints[p, 2] = neck
            joints[p, 3] = head
        else:
            side = float(1.0)
            i0 = 10
            cone = 3
            jnt = 4
            if chain == 2:
                side = -1.0
                i0 = 14
                cone = 5
                jnt = 7
            sh = lumbar + Rt * wp.vec3(0.0, side * body[p, B_SHOULDER_HALF], tl - body[p, B_SHOULDER_DROP])
            Ru = Rt * shoulder_rot(x[p, i0], x[p, i0 + 1], x[p, i0 + 2], side)
            el = limb_mid(sh, Ru, body[p, B_UARM])
            wr = limb_mid(el, Ru * rot_y(-x[p, i0 + 3]), body[p, B_LARM])
            cones_a[p, cone] = sh
            cones_b[p, cone] = el
            cones_a[p, cone + 1] = el
            cones_b[p, cone + 1] = wr
            joints[p, jnt] = sh
            joints[p, jnt + 1] = el
            joints[p, jnt + 2] = wr


@wp.func
def cone_radius(body: wp.array2d(dtype=float), p: int, s: int, end: int) -> float:
    # radii pairs (r1, r2) in trackerd.model.body.SEGMENTS order; left/right limbs share dimensions
    base = B_PELVIS_R1
    if s == 1:
        base = B_TORSO_R1
    elif s == 2:
        base = B_HEAD_R1
    elif s == 3 or s == 5:
        base = B_UARM_R1
    elif s == 4 or s == 6:
        base = B_LARM_R1
    elif s == 7 or s == 9:
        base = B_ULEG_R1
    elif s == 8 or s == 10:
        base = B_LLEG_R1
    return body[p, base + end]


@wp.func
def project_point(X: wp.vec3, R: wp.mat33, t: wp.vec3, K: wp.mat33, k1: float, k2: float, p1: float,
                  p2: float, k3: float) -> wp.vec3:
    """World point to (u, v, depth) through the OpenCV camera model."""
    Xc = R * X + t
    z = Xc[2]
    zs = wp.where(wp.abs(z) < 1.0e-12, 1.0e-12, z)
    xn = Xc[0] / zs
    yn = Xc[1] / zs
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return wp.vec3(u, v, z)


@wp.kernel
def project_trapezoids(cones_a: wp.array2d(dtype=wp.vec3), cones_b: wp.array2d(dtype=wp.vec3),
                       body: wp.array2d(dtype=float), cam_R: wp.array(dtype=wp.mat33),
                       cam_t: wp.array(dtype=wp.vec3), cam_K: wp.array(dtype=wp.mat33),
                       cam_dist: wp.array2d(dtype=float), cam_center: wp.array(dtype=wp.vec3),
                       min_depth: float,
                       quads: wp.array4d(dtype=wp.vec2), quad_ok: wp.array3d(dtype=wp.int32),
                       quad_y: wp.array3d(dtype=wp.vec2), quad_x: wp.array3d(dtype=wp.vec2),
                       quad_z: wp.array3d(dtype=wp.vec2)):
    """One thread per (particle, camera, cone): the four trapezoid corners in pixels, whether they are
    usable, their vertical and horizontal extents (empty where unusable) for the rasteriser, and the
    camera depth of the axis ends A and B (for the occlusion test of the inner edges)."""
    p, c, s = wp.tid()
    A = cones_a[p, s]
    B = cones_b[p, s]
    r1 = cone_radius(body, p, s, 0)
    r2 = cone_radius(body, p, s, 1)
    C = cam_center[c]
    M = 0.5 * (A + B)
    side = wp.cross(B - A, M - C)
    n = wp.length(side)
    if n < 1.0e-9:
        # looking straight along the axis: any perpendicular side direction
        side = wp.cross(B - A, wp.vec3(0.0, 0.0, 1.0))
        n = wp.length(side)
        if n < 1.0e-9:
            side = wp.vec3(1.0, 0.0, 0.0)
            n = 1.0
    side = side / n
    R = cam_R[c]
    t = cam_t[c]
    K = cam_K[c]
    k1 = cam_dist[c, 0]
    k2 = cam_dist[c, 1]
    p1 = cam_dist[c, 2]
    p2 = cam_dist[c, 3]
    k3 = cam_dist[c, 4]
    q0 = project_point(A + r1 * side, R, t, K, k1, k2, p1, p2, k3)
    q1 = project_point(A - r1 * side, R, t, K, k1, k2, p1, p2, k3)
    q2 = project_point(B - r2 * side, R, t, K, k1, k2, p1, p2, k3)
    q3 = project_point(B + r2 * side, R, t, K, k1, k2, p1, p2, k3)
    ok = int(1)
    if q0[2] < min_depth or q1[2] < min_depth or q2[2] < min_depth or q3[2] < min_depth:
        ok = 0
    quads[p, c, s, 0] = wp.vec2(q0[0], q0[1])
    quads[p, c, s, 1] = wp.vec2(q1[0], q1[1])
    quads[p, c, s, 2] = wp.vec2(q2[0], q2[1])
    quads[p, c, s, 3] = wp.vec2(q3[0], q3[1])
    quad_ok[p, c, s] = ok
    ext = wp.vec2(1.0e30, -1.0e30)
    if ok != 0:
        ext = wp.vec2(wp.min(wp.min(q0[1], q1[1]), wp.min(q2[1], q3[1])),
                      wp.max(wp.max(q0[1], q1[1]), wp.max(q2[1], q3[1])))
    quad_y[p, c, s] = ext
    ext_x = wp.vec2(1.0e30, -1.0e30)
    if ok != 0:
        ext_x = wp.vec2(wp.min(wp.min(q0[0], q1[0]), wp.min(q2[0], q3[0])),
                        wp.max(wp.max(q0[0], q1[0]), wp.max(q2[0], q3[0])))
    quad_x[p, c, s] = ext_x
    ca = R * A + t
    cb = R * B + t
    quad_z[p, c, s] = wp.vec2(ca[2], cb[2])
