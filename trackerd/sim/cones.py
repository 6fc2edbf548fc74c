"""The cone renderer of ``trackerd synth --body-render cones``: the tracker's own 11 truncated cones.

:class:`BodyRenderer` ray-casts the cones of a fitted pose per pixel (exact ray/cone and ray/end-cap
intersection with a z-buffer, only inside each cone's projected bounding box), so the rendered
silhouette is exactly the model's cones as the camera sees them. :class:`Palette`: clothing colours
(shirt on torso and upper arms, trousers on pelvis and legs, skin on head and forearms); Lambert
shading from an overhead key light plus a weak camera-side fill.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trackerd.model.body import SEGMENTS
from trackerd.model.camera import Camera
from trackerd.sim.room import pixel_grid

__all__ = ["KEY_LIGHT", "Palette", "BodyRenderer", "cone_points", "lambert", "projected_box", "ray_cone",
           "zbuffer_cast"]


def cone_points(A: np.ndarray, B: np.ndarray, radii: np.ndarray, n: int = 8) -> np.ndarray:
    """Points on the rims of the cones' end circles: (..., 11, 2n, 3) for A, B (..., 11, 3)."""
    axis = B - A
    L = np.linalg.norm(axis, axis=-1, keepdims=True)
    a = axis / np.maximum(L, 1e-9)
    ref = np.where(np.abs(a[..., 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    u = np.cross(a, ref)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    v = np.cross(a, u)
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.cos(ang)[:, None] * u[..., None, :] + np.sin(ang)[:, None] * v[..., None, :]   # (...,11,n,3)
    r1 = radii[:, 0][:, None, None]
    r2 = radii[:, 1][:, None, None]
    # Circumscribe the rims (polygon with n corners inside the circle) by 1/cos(pi/n).
    k = 1.0 / np.cos(np.pi / n)
    pa = A[..., None, :] + ring * r1 * k
    pb = B[..., None, :] + ring * r2 * k
    return np.concatenate([pa, pb], axis=-2)


def projected_box(cam: Camera, pts: np.ndarray) -> tuple[int, int, int, int] | None:
    """The pixel box (u0, v0, u1, v1), end exclusive, that holds the projection of ``pts`` (N, 3) with a
    2-pixel margin; the whole image where points are near the camera or far off its axis (distortion
    may fold the projection there); None where nothing is in front of the camera or in the image."""
    Xc = cam.world_to_camera(pts)
    W, H = cam.width, cam.height
    if np.all(Xc[:, 2] <= 0.05):
        return None
    r2 = (Xc[:, 0] ** 2 + Xc[:, 1] ** 2) / np.maximum(Xc[:, 2], 1e-9) ** 2
    if np.any(Xc[:, 2] <= 0.05) or np.any(r2 > 1.5 ** 2):
        return 0, 0, W, H   # near or far off-axis: distortion may fold; test every pixel
    uv = cam.project(pts)
    u0 = int(np.floor(uv[:, 0].min())) - 2
    u1 = int(np.ceil(uv[:, 0].max())) + 3
    v0 = int(np.floor(uv[:, 1].min())) - 2
    v1 = int(np.ceil(uv[:, 1].max())) + 3
    u0, v0 = max(u0, 0), max(v0, 0)
    u1, v1 = min(u1, W), min(v1, H)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, v0, u1, v1


KEY_LIGHT = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])   # overhead, a little forward-left


def lambert(nrm: np.ndarray, rays: np.ndarray, light: np.ndarray = KEY_LIGHT) -> np.ndarray:
    """(N,) shade factors of surface normals ``nrm`` (N, 3) seen along ``rays`` (N, 3): ambient, the
    overhead key ``light`` and a weak fill from the camera."""
    key = np.clip(nrm @ light, 0.0, None)
    fill = np.clip(-np.einsum("ij,ij->i", nrm, rays), 0.0, None)
    return 0.32 + 0.55 * key + 0.25 * fill


def zbuffer_cast(camera: Camera, rays: np.ndarray, items) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast solids through ``camera`` with a z-buffer: ``items`` is a sequence of (points that
    bound the solid (N, 3), ``intersect(O, D) -> (t, normal)``), each tested only inside its
    projected box (:func:`projected_box`); ``rays`` (H, W, 3) the unit pixel rays. Returns depth
    (H, W) (inf: nothing), normal (H, W, 3) and the index of the nearest item (H, W) int8 (-1: none)."""
    H, W = camera.height, camera.width
    depth = np.full((H, W), np.inf)
    normal = np.zeros((H, W, 3))
    index = np.full((H, W), -1, dtype=np.int8)
    O = camera.center
    for c, (pts, intersect) in enumerate(items):
        box = projected_box(camera, pts)
        if box is None:
            continue
        u0, v0, u1, v1 = box
        D = rays[v0:v1, u0:u1]
        t, n = intersect(O, D)
        sub = depth[v0:v1, u0:u1]
        closer = t < sub
        if not np.any(closer):
            continue
        sub[closer] = t[closer]
        normal[v0:v1, u0:u1][closer] = n[closer]
        index[v0:v1, u0:u1][closer] = c
    return depth, normal, index


@dataclass
class Palette:
    """Per-segment BGR colours (0..255) in SEGMENTS order."""

    colours: np.ndarray

    @staticmethod
    def clothing(seed: int = 0) -> "Palette":
        rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
        shirts = np.array([[40, 40, 190], [170, 70, 30], [40, 150, 40], [30, 140, 210], [140, 40, 140],
                           [30, 30, 150]], dtype=np.float64)   # red, blue, green, orange, purple, dark red
        trousers = np.array([[90, 50, 30], [40, 40, 45], [60, 100, 120], [80, 60, 60]], dtype=np.float64)
        skins = np.array([[140, 170, 225], [110, 150, 200], [80, 110, 160], [60, 80, 120]], dtype=np.float64)
        shirt = shirts[rng.integers(len(shirts))]
        trouser = trousers[rng.integers(len(trousers))]
        skin = skins[rng.integers(len(skins))]
        by_seg = {"pelvis": trouser, "torso": shirt, "head": skin, "l_upper_arm": shirt, "l_lower_arm": skin,
                  "r_upper_arm": shirt, "r_lower_arm": skin, "l_upper_leg": trouser, "l_lower_leg": trouser,
                  "r_upper_leg": trouser, "r_lower_leg": trouser}
        return Palette(np.stack([by_seg[s] for s in SEGMENTS]).astype(np.float32))


class BodyRenderer:
    """Ray-casts the body's truncated cones through one camera (per-pixel rays precomputed)."""

    def __init__(self, camera: Camera, rays: np.ndarray | None = None):
        self.camera = camera
        if rays is None:
            rays = camera.pixel_rays(pixel_grid(camera.width, camera.height, 1))
        self.rays = np.asarray(rays, dtype=np.float64)
        self.origin = camera.center
        self.light = KEY_LIGHT

    def render(self, A: np.ndarray, B: np.ndarray, radii: np.ndarray, palette: Palette):
        """Render one pose's cones (11, 3) A/B: returns (colour (H,W,3) float32, mask (H,W) bool, segment id (H,W) int8)."""
        rims = cone_points(A, B, radii)
        items = [(np.vstack([rims[c], A[c][None], B[c][None]]),
                  lambda O, D, c=c: ray_cone(O, D, A[c], B[c], radii[c, 0], radii[c, 1])) for c in range(A.shape[0])]
        _, normal, seg = zbuffer_cast(self.camera, self.rays, items)
        mask = seg >= 0
        H, W = self.camera.height, self.camera.width
        colour = np.zeros((H, W, 3), dtype=np.float32)
        if np.any(mask):
            shade = lambert(normal[mask], self.rays[mask], self.light)
            colour[mask] = (palette.colours[seg[mask]] * shade[:, None]).astype(np.float32)
        return np.clip(colour, 0, 255), mask, seg


def ray_cone(O: np.ndarray, D: np.ndarray, A: np.ndarray, B: np.ndarray, r1: float, r2: float):
    """First hit distance t (...,) (inf: miss) and unit normal (..., 3) of rays O + t D (|D| = 1) with
    the solid truncated cone from A (radius r1) to B (radius r2), end caps included."""
    axis = B - A
    L = float(np.linalg.norm(axis))
    shape = D.shape[:-1]
    inf = np.full(shape, np.inf)
    if L < 1e-9:
        return inf, np.zeros(shape + (3,))
    a = axis / L
    k = (r2 - r1) / L
    w = O - A
    s0 = float(w @ a)
    q0 = w - s0 * a                   # radial offset of the ray origin
    qq = float(q0 @ q0)
    sd = D @ a                        # (...,)
    e = D @ q0                        # q0 . qd (q0 is perpendicular to a)
    c0 = r1 + k * s0
    qa = 1.0 - sd * sd - (k * sd) ** 2
    qb = e - c0 * k * sd
    qc = qq - c0 * c0
    best = inf.copy()
    kind = np.zeros(shape, dtype=np.int8)      # 1 lateral, 2 cap A, 3 cap B
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = qb * qb - qa * qc
        ok = (disc >= 0) & (np.abs(qa) > 1e-12)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        for sign in (-1.0, 1.0):
            t = (-qb + sign * sq) / qa
            s = s0 + t * sd
            hit = ok & (t > 0) & (s >= 0) & (s <= L) & (c0 + k * sd * t >= 0) & (t < best)
            best = np.where(hit, t, best)
            kind = np.where(hit, 1, kind)
        for cap, (s_cap, r) in enumerate(((0.0, r1), (L, r2))):
            t = (s_cap - s0) / sd
            rad2 = qq + 2 * t * e + t * t * (1.0 - sd * sd)
            hit = (np.abs(sd) > 1e-12) & (t > 0) & (rad2 <= r * r) & (t < best)
            best = np.where(hit, t, best)
            kind = np.where(hit, 2 + cap, kind)
    n = np.zeros(shape + (3,))
    lat = kind == 1
    if np.any(lat):
        t = best[lat]
        q = q0 + t[:, None] * (D[lat] - sd[lat][:, None] * a)
        q /= np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
        nl = q - k * a
        n[lat] = nl / np.linalg.norm(nl, axis=-1, keepdims=True)
    n[kind == 2] = -a
    n[kind == 3] = a
    return best, n

