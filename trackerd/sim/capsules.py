"""The capsule renderer of ``trackerd synth --body-render capsules``: the mocap subject's own body
(:mod:`trackerd.sim.subject`) as capsules and ellipsoids, ray-cast per pixel.

Each primitive is tested only inside its projected bounding box, with exact ray/capsule and
ray/ellipsoid intersections and a z-buffer (:func:`trackerd.sim.cones.zbuffer_cast`), through the
camera's own distorted pixel rays; the colour of each pixel is the garment at the surface point it
sees, shaded (:meth:`trackerd.sim.surface.DressedSubject.colour`).
"""
from __future__ import annotations

import numpy as np

from trackerd.model.camera import Camera
from trackerd.sim.cones import zbuffer_cast
from trackerd.sim.room import pixel_grid
from trackerd.sim.surface import DressedSubject

__all__ = ["CapsuleRenderer", "ray_capsule", "ray_ellipsoid"]

_CUBE = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])


def ray_capsule(O: np.ndarray, D: np.ndarray, A: np.ndarray, B: np.ndarray, r: float):
    """First hit distance t (...,) (inf: miss) and unit normal (..., 3) of rays O + t D (|D| = 1)
    with the capsule of radius ``r`` around the segment A-B (a cylinder with hemispherical ends)."""
    ba = B - A
    oa = O - A
    baba = float(ba @ ba)
    baoa = float(ba @ oa)
    oaoa = float(oa @ oa)
    bard = D @ ba
    rdoa = D @ oa
    shape = D.shape[:-1]
    best = np.full(shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        if baba > 1e-18:
            a = baba - bard * bard
            b = baba * rdoa - baoa * bard
            c = baba * oaoa - baoa * baoa - r * r * baba
            h = b * b - a * c
            t = (-b - np.sqrt(np.where(h >= 0, h, 0.0))) / a
            y = baoa + t * bard
            side = (h >= 0) & (np.abs(a) > 1e-18) & (t > 0) & (y > 0) & (y < baba)
            best = np.where(side, t, best)
        for end in (A, B):
            oc = O - end
            b = D @ oc
            c = float(oc @ oc) - r * r
            h = b * b - c
            t = -b - np.sqrt(np.where(h >= 0, h, 0.0))
            best = np.where((h >= 0) & (t > 0) & (t < best), t, best)
    hit = np.isfinite(best)
    P = O + np.where(hit, best, 0.0)[..., None] * D
    u = np.clip(((P - A) @ ba) / max(baba, 1e-18), 0.0, 1.0)
    n = P - (A + u[..., None] * ba)
    n = np.where(hit[..., None], n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12), 0.0)
    return best, n


def ray_ellipsoid(O: np.ndarray, D: np.ndarray, C: np.ndarray, M: np.ndarray):
    """First hit distance t (...,) and unit normal (..., 3) of rays O + t D with the ellipsoid
    {C + M u : |u| <= 1} (M (3, 3): its semi-axes as columns)."""
    Minv = np.linalg.inv(M)
    o = Minv @ (O - C)
    d = D @ Minv.T
    a = np.einsum("...i,...i->...", d, d)
    b = d @ o
    c = float(o @ o) - 1.0
    h = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b - np.sqrt(np.where(h >= 0, h, 0.0))) / a
    hit = (h >= 0) & (t > 0)
    t = np.where(hit, t, np.inf)
    q = o + np.where(hit, t, 0.0)[..., None] * d           # the hit in the unit sphere's frame
    n = q @ Minv                                             # Minv^T q, the normal's direction
    n = np.where(hit[..., None], n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12), 0.0)
    return t, n


class CapsuleRenderer:
    """Ray-casts the dressed subject's capsules and ellipsoids through one camera."""

    def __init__(self, camera: Camera, rays: np.ndarray | None = None):
        self.camera = camera
        if rays is None:
            rays = camera.pixel_rays(pixel_grid(camera.width, camera.height, 1))
        self.rays = np.asarray(rays, dtype=np.float64)

    def render(self, body: DressedSubject, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame ``i``: colour (H, W, 3) float32, mask (H, W) bool, part (H, W) int8 (-1: background)."""
        A, B, r, cpart = body.capsules
        C, M, epart = body.ellipsoids
        A, B, C, M = A[i], B[i], C[i], M[i]
        items = []
        for c in range(len(r)):
            # the capsule lies inside the hull of the cubes of half-size r around its two ends
            items.append((np.vstack([A[c] + r[c] * _CUBE, B[c] + r[c] * _CUBE]),
                          lambda O, D, c=c: ray_capsule(O, D, A[c], B[c], float(r[c]))))
        for e in range(len(epart)):
            items.append((C[e] + _CUBE @ M[e].T, lambda O, D, e=e: ray_ellipsoid(O, D, C[e], M[e])))
        depth, normal, index = zbuffer_cast(self.camera, self.rays, items)
        mask = index >= 0
        part = np.full(mask.shape, -1, dtype=np.int8)
        colour = np.zeros(mask.shape + (3,), dtype=np.float32)
        if np.any(mask):
            parts = np.concatenate([cpart, epart]).astype(np.int8)
            part[mask] = parts[index[mask]]
            rays = self.rays[mask]
            P = self.camera.center + depth[mask][:, None] * rays
            colour[mask] = body.colour(i, part[mask].astype(np.int64), P, normal[mask], rays)
        return np.clip(colour, 0, 255), mask, part
