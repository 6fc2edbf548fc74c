"""The body model's image-space geometry in numpy: each cone's camera-facing trapezoid, its pixels,
and the points where the appearance term samples it.

The Warp kernels in trackerd/track/kernels compute the same per particle; these functions serve the
host (the automatic start, the appearance model, the benchmark's observations) and are the numpy
reference the kernels are tested against (with trackerd.track.reference). Arithmetic is float32 in
the same order as the kernels, so pixel counts match exactly.
"""
from __future__ import annotations

import numpy as np

from trackerd.model.body import BodyDims, forward_kinematics
from trackerd.model.camera import Camera

f32 = np.float32


def trapezoid_corners(A, B, radii, cam: Camera):
    """World corners (..., 11, 4, 3) of the cones' trapezoids as seen from ``cam``: A+, A-, B-, B+."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    C = cam.center
    M = 0.5 * (A + B)
    side = np.cross(B - A, M - C)
    n = np.linalg.norm(side, axis=-1, keepdims=True)
    side = side / np.maximum(n, 1e-12)
    r1 = radii[:, 0][..., None]
    r2 = radii[:, 1][..., None]
    return np.stack([A + r1 * side, A - r1 * side, B - r2 * side, B + r2 * side], axis=-2)


def project_trapezoids(state, body: BodyDims, cameras: list[Camera], min_depth: float = 0.05,
                       return_depth: bool = False):
    """(quads (N, C, 11, 4, 2) pixels, ok (N, C, 11) bool) for poses ``state`` (N, 26); with
    ``return_depth`` also the camera depth of each cone's axis ends A, B (N, C, 11, 2)."""
    fk = forward_kinematics(np.atleast_2d(state), body)
    quads, oks, depths = [], [], []
    for cam in cameras:
        corners = trapezoid_corners(fk.A, fk.B, fk.radii, cam)
        uv, z = cam.project(corners, return_depth=True)
        quads.append(uv)
        oks.append(np.all(z >= min_depth, axis=-1))
        depths.append(np.stack([cam.world_to_camera(fk.A)[..., 2], cam.world_to_camera(fk.B)[..., 2]], -1))
    out = np.stack(quads, axis=1), np.stack(oks, axis=1)
    return out + (np.stack(depths, axis=1),) if return_depth else out


def _triangle_spans(tri: np.ndarray, ys: np.ndarray):
    """[lo, hi] of the triangle (3, 2) on each row y (float32); lo > hi where the row misses it."""
    lo = np.full(ys.shape, f32(1e30), dtype=f32)
    hi = np.full(ys.shape, f32(-1e30), dtype=f32)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        xa, ya = tri[a]
        xb, yb = tri[b]
        if ya == yb:
            on = ys == ya
            lo = np.where(on, np.minimum(lo, min(xa, xb)), lo)
            hi = np.where(on, np.maximum(hi, max(xa, xb)), hi)
            continue
        inside = (ys >= min(ya, yb)) & (ys <= max(ya, yb))
        with np.errstate(all="ignore"):
            x = (xa + (ys - ya) * (xb - xa) / (yb - ya)).astype(f32)
        lo = np.where(inside, np.minimum(lo, x), lo)
        hi = np.where(inside, np.maximum(hi, x), hi)
    return lo, hi


def model_mask(quads: np.ndarray, ok: np.ndarray, width: int, height: int):
    """Rasterise one particle in one camera: (mask HxW bool, outline HxW bool).

    ``quads`` (11, 4, 2), ``ok`` (11,). The outline holds the first and last pixel of every run of
    covered pixels in a row, where the fitness samples the edge distance map.
    """
    q = quads.astype(f32)
    mask = np.zeros((height, width), dtype=bool)
    ys = np.arange(height, dtype=f32)
    cols = np.arange(width)
    for s in range(q.shape[0]):
        if not ok[s]:
            continue
        qs = q[s]
        ymin, ymax = qs[:, 1].min(), qs[:, 1].max()
        active = (ys >= ymin) & (ys <= ymax)
        for tri in (qs[[0, 1, 2]], qs[[0, 2, 3]]):
            lo, hi = _triangle_spans(tri, ys)
            hit = hi >= lo
            lo_i = np.ceil(np.where(hit, np.maximum(lo, f32(-1.0)), 0)).astype(np.int64)
            hi_i = np.floor(np.where(hit, np.minimum(hi, f32(width)), -1)).astype(np.int64)
            lo_i = np.maximum(lo_i, 0)
            hi_i = np.minimum(hi_i, width - 1)
            valid = active & hit & (lo_i <= hi_i)
            mask |= valid[:, None] & (cols[None, :] >= lo_i[:, None]) & (cols[None, :] <= hi_i[:, None])
    left = mask & ~np.pad(mask, ((0, 0), (1, 0)))[:, :-1]
    right = mask & ~np.pad(mask, ((0, 0), (0, 1)))[:, 1:]
    return mask, left | right


def column_outline(quads: np.ndarray, ok: np.ndarray, width: int, height: int) -> np.ndarray:
    """HxW bool: the first and last pixel of every vertical run of model pixels, rasterised along
    columns (the same span rule with x and y exchanged, as the kernel does)."""
    return model_mask(quads[..., ::-1], ok, height, width)[1].T


INNER_T0 = f32(0.1)


INNER_MARGIN = f32(0.05)


def _inside_quad(q: np.ndarray, pt: np.ndarray) -> bool:
    pos = neg = False
    for k in range(4):
        a, b = q[k], q[(k + 1) % 4]
        cr = (b[0] - a[0]) * (pt[1] - a[1]) - (b[1] - a[1]) * (pt[0] - a[0])
        pos |= bool(cr > 0)
        neg |= bool(cr < 0)
    return not (pos and neg)


def _axis_depth(q: np.ndarray, z: np.ndarray, pt: np.ndarray) -> np.float32:
    a = f32(0.5) * (q[0] + q[1])
    b = f32(0.5) * (q[2] + q[3])
    d = b - a
    l2 = d[0] * d[0] + d[1] * d[1]
    t = f32(0.5)
    if l2 > 0:
        e = pt - a
        t = f32(min(max((e[0] * d[0] + e[1] * d[1]) / l2, f32(0.0)), f32(1.0)))
    return z[0] + t * (z[1] - z[0])


def _cover(q: np.ndarray, ok, z: np.ndarray, s: int, pt: np.ndarray, zs) -> tuple[bool, bool]:
    """(front, hidden) of cone s's point ``pt`` at axis depth ``zs``: it lies on another cone whose
    axis is over INNER_MARGIN farther from the camera there; another cone whose axis is that much
    nearer covers it."""
    front = hidden = False
    for j in range(q.shape[0]):
        if j == s or not ok[j] or not (q[j, :, 1].min() <= pt[1] <= q[j, :, 1].max()):
            continue
        if _inside_quad(q[j], pt):
            zj = _axis_depth(q[j], z[j], pt)
            if zs < zj - INNER_MARGIN:
                front = True
            elif zj < zs - INNER_MARGIN:
                hidden = True
    return front, hidden


# Appearance term (kernels/fitness.py appearance_fitness): each sampled cone is sampled on a grid
# inside its trapezoid; a sample the camera sees (no nearer cone covers it) on the silhouette scores
# by how close the pixel's chromaticity is to the cone's colour, any other APPEAR_HIDDEN.
APPEAR_ACROSS = (-0.5, 0.0, 0.5)   # across the cone, in half-widths from the axis


APPEAR_EPS = f32(10.0)             # added to b + g + r before dividing: dark pixels stay near 0


def chromaticity(image) -> np.ndarray:
    """(..., 3) float32 b, g, r / (b + g + r + APPEAR_EPS) of a uint8 BGR image (or pixels)."""
    c = np.asarray(image, dtype=f32)
    return c / (c.sum(axis=-1, keepdims=True) + APPEAR_EPS)


def side_t(along: int) -> np.ndarray:
    """The axis parameters (along,) of ``along`` samples along a cone (inner edges, appearance): t in
    [0.1, 0.9] from the A end to the B end."""
    return INNER_T0 + (f32(1.0) - f32(2.0) * INNER_T0) * (np.arange(along, dtype=f32) + f32(0.5)) / f32(along)


def appearance_points(quads, along: int):
    """Image points (11, along, 3, 2) of the appearance samples of every cone: at the axis
    parameters :func:`side_t`, across at APPEAR_ACROSS half-widths (the + side is corners 0, 3)."""
    q = np.asarray(quads, dtype=f32)
    t = side_t(along)[None, :, None, None]
    plus = q[:, None, None, 0] + t * (q[:, None, None, 3] - q[:, None, None, 0])
    minus = q[:, None, None, 1] + t * (q[:, None, None, 2] - q[:, None, None, 1])
    w = np.asarray(APPEAR_ACROSS, dtype=f32)[None, None, :, None]
    return f32(0.5) * (f32(1.0) + w) * plus + f32(0.5) * (f32(1.0) - w) * minus


def appearance_visible(quads, ok, depth, s: int, t, pt, width: int, height: int):
    """(u, v), the pixel of cone s's sample at ``pt`` (axis parameter ``t``) when the camera sees
    it: the cone is in front of the camera, the pixel in the image, and no cone whose axis is over
    INNER_MARGIN nearer covers the point; else None."""
    q = np.asarray(quads, dtype=f32)
    z = np.asarray(depth, dtype=f32)
    u, v = int(np.floor(pt[0] + f32(0.5))), int(np.floor(pt[1] + f32(0.5)))
    if not ok[s] or not (0 <= u < width and 0 <= v < height):
        return None
    return None if _cover(q, ok, z, s, pt, z[s, 0] + t * (z[s, 1] - z[s, 0]))[1] else (u, v)
