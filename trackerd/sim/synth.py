"""Synthetic multi-camera recordings with ground truth, rendered from BVH motion capture.

:func:`synthesize` retargets a BVH clip onto the 26-DOF body model (:mod:`trackerd.sim.retarget`) and
renders what a ring of calibrated cameras would see:

* **Cameras** (:func:`make_rig`): evenly spaced on a ring (radius, height) around the capture volume,
  looking at its centre (1 m above the floor), with seeded jitter of azimuth, height, aim point (yaw
  and elevation) and roll, small radial distortion (k1 in +-0.05) and a focal length chosen so that
  the whole motion stays inside every image (clamped to a 45-100 degree horizontal field of view).
* **Background** (:class:`Room`): a static room ray-cast through each camera (distortion included):
  a tiled floor with per-tile shade and grout lines, four walls of different colours with skirting,
  panel seams, doors/windows/posters, and a ceiling; rendered 2x2 supersampled. The clean plate
  ``camN_bg.png`` is exactly this background (blurred like the frames) plus its own sensor noise.
* **Body** (:class:`BodyRenderer`): the 11 truncated cones of the fitted pose, ray-cast per pixel
  (exact ray/cone and ray/end-cap intersection with a z-buffer, only inside each cone's projected
  bounding box), so the rendered silhouette is exactly the model's cones as the camera sees them.
  Clothing colours (shirt on torso and upper arms, trousers on pelvis and legs, skin on head and
  forearms), Lambert shading from an overhead key light plus a weak camera-side fill.
* **Shadow** (:class:`ShadowCaster`): the cones' vertical footprints on a top-down floor raster,
  weighted by their height above the floor, blurred, and mapped into each camera through the floor
  points of its background: a soft darkening of the floor under the body (never on the body).
* **Sensor**: a slight Gaussian blur (sigma 0.6 px) and Gaussian noise (``noise`` grey levels).

Output: a recording folder (layout and manifest in docs/recordings.md; reader in
:mod:`trackerd.formats.recording`): ``calibration.toml``, ``camN.mp4`` (mp4v, verified by reading it back;
falls back to ``camN/%06d.png`` if the codec is unavailable), ``camN_bg.png``,
``ground_truth.jsonl`` (FK of the fitted states, so rendered body and ground truth agree exactly)
and ``manifest.yaml``.
"""
from __future__ import annotations

import json
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from trackerd import __version__
from trackerd.model.body import JOINTS, SEGMENTS, BodyDims, forward_kinematics, joints_dict
from trackerd.formats.calibration import load_calibration, save_calibration
from trackerd.model.camera import Camera, rodrigues
from trackerd.errors import ConfigError
from trackerd.formats.recording import MANIFEST_NAME, write_manifest
from trackerd.sim.retarget import CMU_UNIT, RetargetResult, retarget

__all__ = ["CMU_CREDIT", "make_rig", "Room", "BodyRenderer", "ShadowCaster", "Palette", "SynthResult",
           "synthesize", "render_frame"]

log = logging.getLogger(__name__)

CMU_CREDIT = ("The data used in this project was obtained from mocap.cs.cmu.edu. "
              "The database was created with funding from NSF EIA-0196217.")
VOLUME_CENTRE = np.array([0.0, 0.0, 1.0])
BLUR_SIGMA = 0.6


# ----------------------------------------------------------------------------- cameras
def _cone_points(A: np.ndarray, B: np.ndarray, radii: np.ndarray, n: int = 8) -> np.ndarray:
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


def make_rig(n: int, width: int, height: int, *, radius: float = 4.0, cam_height: float = 2.2,
             seed: int = 0, points: np.ndarray | None = None, fov_x: float | None = None,
             target: np.ndarray = VOLUME_CENTRE) -> list[Camera]:
    """``n`` cameras cam1..camN on a ring around ``target``; see the module docstring.

    ``points`` (..., 3): world points that must be in view (the motion); the focal length is the
    largest that keeps them inside the image with a 6% margin, within a 45-100 degree horizontal field
    of view. ``fov_x`` (degrees) fixes it instead.
    """
    if n < 1:
        raise ConfigError(None, "cameras", "at least 1 camera", n)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    cams = []
    f_min = 0.5 * width / np.tan(np.radians(100.0) / 2)
    f_max = 0.5 * width / np.tan(np.radians(45.0) / 2)
    for i in range(n):
        az = 2 * np.pi * i / n + np.radians(rng.uniform(-6.0, 6.0))
        eye = np.array([radius * np.cos(az), radius * np.sin(az), cam_height + rng.uniform(-0.1, 0.1)])
        aim = np.asarray(target, dtype=np.float64) + np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15),
                                                               rng.uniform(-0.1, 0.1)])
        c = Camera.looking_at(f"cam{i + 1}", eye, aim, width, height, fov_x_deg=60.0)
        roll = np.radians(rng.uniform(-1.5, 1.5))
        R = rodrigues([0.0, 0.0, roll]) @ c.R
        k1 = float(rng.uniform(-0.05, 0.05))
        cx = (width - 1) / 2.0 + rng.uniform(-0.01, 0.01) * width
        cy = (height - 1) / 2.0 + rng.uniform(-0.01, 0.01) * height
        if fov_x is not None:
            f = 0.5 * width / np.tan(np.radians(fov_x) / 2)
        elif points is not None:
            Xc = (np.asarray(points).reshape(-1, 3) - eye) @ R.T
            z = np.maximum(Xc[:, 2], 0.3)
            x = np.abs(Xc[:, 0] / z).max()
            y = np.abs(Xc[:, 1] / z).max()
            margin = 0.94
            f = min(margin * min(cx, width - 1 - cx) / max(x, 1e-6) / (1 + k1 * x * x if k1 > 0 else 1.0),
                    margin * min(cy, height - 1 - cy) / max(y, 1e-6) / (1 + k1 * y * y if k1 > 0 else 1.0))
        else:
            f = 0.5 * width / np.tan(np.radians(70.0) / 2)
        f = float(np.clip(f, f_min, f_max))
        K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        cams.append(Camera(c.name, width, height, K, [k1, 0, 0, 0, 0], R, -R @ eye).validate())
    return cams


# ----------------------------------------------------------------------------- background
def _hash01(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer cell (vectorised)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float32) / 65536.0


@dataclass
class Room:
    """A box room around the capture volume, textured procedurally (deterministic for a seed)."""

    half_x: float = 5.5
    half_y: float = 5.0
    wall_height: float = 3.0
    tile: float = 0.5
    seed: int = 0
    floor_colour: np.ndarray = field(default_factory=lambda: np.array([150.0, 160.0, 165.0]))
    wall_colours: list = field(default_factory=list)
    features: list = field(default_factory=list)   # (wall index, u0, u1, z0, z1, BGR colour)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 2]))
        # Muted colours: the body's clothes are more saturated, as in a real lab.
        self.floor_colour = rng.choice(np.array([[150, 160, 165], [120, 135, 150], [165, 165, 160],
                                                 [110, 120, 125]], dtype=np.float64)) * rng.uniform(0.9, 1.1)
        base = np.array([[200, 205, 210], [180, 195, 200], [205, 200, 185], [190, 190, 190], [170, 185, 195]],
                        dtype=np.float64)
        self.wall_colours = [base[i] * rng.uniform(0.85, 1.05) for i in rng.permutation(len(base))[:4]]
        self.features = []
        for w in range(4):
            length = 2 * (self.half_y if w < 2 else self.half_x)
            for _ in range(int(rng.integers(2, 5))):
                width = rng.uniform(0.5, 1.6)
                u0 = rng.uniform(-length / 2 + 0.2, length / 2 - 0.2 - width)
                kind = rng.integers(0, 3)
                if kind == 0:        # door
                    z0, z1 = 0.0, 2.05
                    col = rng.uniform(60, 140, 3)
                elif kind == 1:      # window (bright)
                    z0 = rng.uniform(0.8, 1.1)
                    z1 = z0 + rng.uniform(0.8, 1.3)
                    col = np.array([235.0, 225.0, 215.0]) * rng.uniform(0.9, 1.0)
                else:                # poster / board
                    z0 = rng.uniform(0.9, 1.4)
                    z1 = z0 + rng.uniform(0.4, 0.9)
                    col = rng.uniform(40, 220, 3)
                self.features.append((w, u0, u0 + width, z0, min(z1, self.wall_height - 0.1), col))

    def render(self, origin: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Colours (..., 3) float32 BGR 0..255 and floor hit points (..., 2) (NaN where not floor)."""
        o = np.asarray(origin, dtype=np.float64)
        d = rays.astype(np.float64)
        big = 1e9
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(d[..., 2] < 0, -o[2] / d[..., 2], big)
            t_ceil = np.where(d[..., 2] > 0, (self.wall_height - o[2]) / d[..., 2], big)
            t_wx = np.where(d[..., 0] != 0, (np.sign(d[..., 0]) * self.half_x - o[0]) / d[..., 0], big)
            t_wy = np.where(d[..., 1] != 0, (np.sign(d[..., 1]) * self.half_y - o[1]) / d[..., 1], big)
        t_all = np.stack([t_floor, t_ceil, t_wx, t_wy], axis=-1)
        t_all = np.where(np.isfinite(t_all) & (t_all > 0), t_all, big)
        which = np.argmin(t_all, axis=-1)
        t = np.take_along_axis(t_all, which[..., None], axis=-1)[..., 0]
        P = o + d * t[..., None]
        out = np.zeros(d.shape[:-1] + (3,), dtype=np.float32)
        floor_xy = np.full(d.shape[:-1] + (2,), np.nan, dtype=np.float32)

        # Floor: tiles with per-tile shade, 1 cm grout, a faint fine texture.
        m = which == 0
        if np.any(m):
            x, y = P[m, 0], P[m, 1]
            ix, iy = np.floor(x / self.tile), np.floor(y / self.tile)
            shade = 0.88 + 0.2 * _hash01(ix, iy, self.seed)
            fx, fy = x / self.tile - ix, y / self.tile - iy
            g = 0.01 / self.tile
            grout = (fx < g) | (fx > 1 - g) | (fy < g) | (fy > 1 - g)
            fine = 0.96 + 0.08 * _hash01(np.floor(x / 0.04), np.floor(y / 0.04), self.seed + 7)
            col = self.floor_colour[None, :] * (shade * fine)[:, None]
            col[grout] *= 0.6
            # Light falls off towards the walls.
            r2 = (x / self.half_x) ** 2 + (y / self.half_y) ** 2
            col *= (1.05 - 0.25 * np.clip(r2, 0, 1))[:, None]
            out[m] = col
            floor_xy[m] = np.stack([x, y], axis=-1)

        # Ceiling: flat light grey with light panels.
        m = which == 1
        if np.any(m):
            x, y = P[m, 0], P[m, 1]
            panel = ((np.floor(x / 1.2) + np.floor(y / 1.2)) % 3 == 0)
            col = np.where(panel[:, None], np.array([245.0, 245.0, 240.0]), np.array([200.0, 200.0, 205.0]))
            out[m] = col

        # Walls: x = -/+ half_x are walls 0/1 (u along y), y = -/+ half_y walls 2/3 (u along x).
        for wall_axis, code in ((0, 2), (1, 3)):
            m = which == code
            if not np.any(m):
                continue
            side = (P[m, wall_axis] > 0).astype(int)
            wi = wall_axis * 2 + side
            u = P[m, 1 - wall_axis]
            z = P[m, 2]
            col = np.stack([np.asarray(self.wall_colours)[k] for k in range(4)])[wi].copy()
            # Vertical panel seams every 1.2 m, a skirting board, a picture rail.
            seam = np.abs(((u + 10.0) / 1.2) % 1.0 - 0.5) > 0.49
            col[seam] *= 0.8
            col[z < 0.12] = np.array([70.0, 70.0, 80.0])
            col[np.abs(z - 2.3) < 0.025] *= 0.75
            for (w, u0, u1, z0, z1, fc) in self.features:
                inside = (wi == w) & (u >= u0) & (u <= u1) & (z >= z0) & (z <= z1)
                frame = inside & ((u - u0 < 0.04) | (u1 - u < 0.04) | (z - z0 < 0.04) | (z1 - z < 0.04))
                col[inside] = fc
                col[frame] = fc * 0.55
            # A little vertical shading: darker near the floor and the corners.
            col *= (0.85 + 0.15 * np.clip(z / self.wall_height, 0, 1))[:, None]
            out[m] = col
        return np.clip(out, 0, 255), floor_xy


def _pixel_grid(width: int, height: int, ss: int = 1) -> np.ndarray:
    """Pixel coordinates (H*ss, W*ss, 2) of ss x ss subpixel sample centres (pixel centres integer)."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(width)[:, None] + off[None, :]).reshape(-1)
    v = (np.arange(height)[:, None] + off[None, :]).reshape(-1)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def render_background(camera: Camera, room: Room, ss: int = 2,
                      centre_rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The room through ``camera``: (H, W, 3) float32 image (``ss`` x ``ss`` supersampled) and (H, W, 2)
    floor points at the pixel centres (NaN: not floor). ``centre_rays``: precomputed pixel-centre rays."""
    img, _ = room.render(camera.center, camera.pixel_rays(_pixel_grid(camera.width, camera.height, ss)))
    if ss > 1:
        img = cv2.resize(img, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    if centre_rays is None:
        centre_rays = camera.pixel_rays(_pixel_grid(camera.width, camera.height, 1))
    _, floor_xy = room.render(camera.center, centre_rays)
    return img.astype(np.float32), floor_xy


# ----------------------------------------------------------------------------- body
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
            rays = camera.pixel_rays(_pixel_grid(camera.width, camera.height, 1))
        self.rays = np.asarray(rays, dtype=np.float64)
        self.origin = camera.center
        self.light = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])

    def _bbox(self, pts: np.ndarray) -> tuple[int, int, int, int] | None:
        cam = self.camera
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

    def render(self, A: np.ndarray, B: np.ndarray, radii: np.ndarray, palette: Palette):
        """Render one pose's cones (11, 3) A/B: returns (colour (H,W,3) float32, mask (H,W) bool, segment id (H,W) int8)."""
        H, W = self.camera.height, self.camera.width
        depth = np.full((H, W), np.inf)
        normal = np.zeros((H, W, 3))
        seg = np.full((H, W), -1, dtype=np.int8)
        rims = _cone_points(A, B, radii)
        O = self.origin
        for c in range(A.shape[0]):
            box = self._bbox(np.vstack([rims[c], A[c][None], B[c][None]]))
            if box is None:
                continue
            u0, v0, u1, v1 = box
            D = self.rays[v0:v1, u0:u1]
            t, n = _ray_cone(O, D, A[c], B[c], radii[c, 0], radii[c, 1])
            sub = depth[v0:v1, u0:u1]
            closer = t < sub
            if not np.any(closer):
                continue
            sub[closer] = t[closer]
            normal[v0:v1, u0:u1][closer] = n[closer]
            seg[v0:v1, u0:u1][closer] = c
        mask = seg >= 0
        colour = np.zeros((H, W, 3), dtype=np.float32)
        if np.any(mask):
            nrm = normal[mask]
            key = np.clip(nrm @ self.light, 0.0, None)
            fill = np.clip(-np.einsum("ij,ij->i", nrm, self.rays[mask]), 0.0, None)
            shade = 0.32 + 0.55 * key + 0.25 * fill
            colour[mask] = (palette.colours[seg[mask]] * shade[:, None]).astype(np.float32)
        return np.clip(colour, 0, 255), mask, seg


def _ray_cone(O: np.ndarray, D: np.ndarray, A: np.ndarray, B: np.ndarray, r1: float, r2: float):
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


# ----------------------------------------------------------------------------- shadow
class ShadowCaster:
    """Soft floor shadow: the cones' vertical footprints on a top-down raster, blurred."""

    def __init__(self, x0: float, y0: float, x1: float, y1: float, cell: float = 0.02,
                 strength: float = 0.35, falloff: float = 0.45, blur: float = 0.06):
        self.x0, self.y0, self.cell = x0, y0, cell
        self.w = int(np.ceil((x1 - x0) / cell))
        self.h = int(np.ceil((y1 - y0) / cell))
        self.strength, self.falloff, self.blur = strength, falloff, blur

    def raster(self, A: np.ndarray, B: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(h, w) float32 shadow alpha in [0, strength]."""
        img = np.zeros((self.h, self.w), dtype=np.float32)
        if self.strength <= 0:
            return img
        rims = _cone_points(A, B, radii, n=12)
        z = np.minimum(A[:, 2], B[:, 2])
        alpha = self.strength * np.exp(-np.maximum(z, 0.0) / self.falloff)
        for c in np.argsort(alpha):     # strongest last: fillConvexPoly overwrites
            pts = (rims[c, :, :2] - [self.x0, self.y0]) / self.cell
            hull = cv2.convexHull(np.round(pts * 16).astype(np.int32))
            cv2.fillConvexPoly(img, hull, float(alpha[c]), lineType=cv2.LINE_AA, shift=4)
        return cv2.GaussianBlur(img, (0, 0), self.blur / self.cell)

    def maps(self, floor_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap maps from a camera's floor points (H, W, 2) into the raster (-1: no floor)."""
        mx = (floor_xy[..., 0] - self.x0) / self.cell - 0.5
        my = (floor_xy[..., 1] - self.y0) / self.cell - 0.5
        bad = ~np.isfinite(mx) | ~np.isfinite(my)
        mx[bad] = -10
        my[bad] = -10
        return mx.astype(np.float32), my.astype(np.float32)


# ----------------------------------------------------------------------------- frames
@dataclass
class _CameraScene:
    camera: Camera
    background: np.ndarray          # (H, W, 3) float32, sharp
    background_blur: np.ndarray     # (H, W, 3) float32, as the sensor sees it (no noise)
    renderer: BodyRenderer
    shadow_maps: tuple[np.ndarray, np.ndarray]


def render_frame(scene: _CameraScene, A, B, radii, palette: Palette, shadow: np.ndarray | None,
                 noise: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One camera image (H, W, 3) uint8 BGR and the body mask (H, W) bool."""
    colour, mask, _ = scene.renderer.render(A, B, radii, palette)
    img = scene.background.copy()
    if shadow is not None:
        alpha = cv2.remap(shadow, scene.shadow_maps[0], scene.shadow_maps[1], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        img *= (1.0 - alpha)[..., None]
    img[mask] = colour[mask]
    img = cv2.GaussianBlur(img, (0, 0), BLUR_SIGMA)
    return _add_noise(img, noise, rng), mask


def _add_noise(img: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    if noise > 0:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


class _Sink:
    """Writes one camera's frames: an mp4v video, or a PNG image sequence ``NAME/%06d.png``."""

    def __init__(self, folder: Path, name: str, fps: float, size: tuple[int, int], fmt: str):
        self.folder, self.name, self.size, self.fmt = folder, name, size, fmt
        self.count = 0
        self.writer = None
        self.path = folder / f"{name}.mp4"
        if fmt == "mp4":
            self.writer = cv2.VideoWriter(str(self.path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"),
                                          float(fps), size)
            if not self.writer.isOpened():
                raise OSError(f"{self.path}: cannot open an mp4v VideoWriter")
        else:
            d = folder / name
            d.mkdir(parents=True, exist_ok=True)
            for old in d.glob("[0-9][0-9][0-9][0-9][0-9][0-9].png"):   # frames of an overwritten recording
                old.unlink()

    def write(self, img: np.ndarray) -> None:
        if self.writer is not None:
            self.writer.write(img)
        else:
            p = self.folder / self.name / f"{self.count:06d}.png"
            if not cv2.imwrite(str(p), img):
                raise OSError(f"cannot write {p}")
        self.count += 1

    def close(self) -> dict:
        """Finish, verify that the video reads back with every frame; returns the manifest media key."""
        if self.fmt == "png":
            return {"images": f"{self.name}/%06d.png"}
        if self.writer is not None:
            self.writer.release()
            self.writer = None
        n = _count_video_frames(self.path, self.size)
        if n != self.count:
            raise OSError(f"{self.path}: reads back {n} of {self.count} frames (try --format png)")
        return {"video": self.path.name}


def mp4v_works(folder: Path, size: tuple[int, int], fps: float) -> bool:
    """Whether this OpenCV build writes mp4v videos that read back frame-exactly (a 3-frame probe)."""
    probe = folder / ".mp4v-probe.mp4"
    try:
        w = cv2.VideoWriter(str(probe), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
        if not w.isOpened():
            return False
        for k in range(3):
            w.write(np.full((size[1], size[0], 3), 60 * k, np.uint8))
        w.release()
        return _count_video_frames(probe, size) == 3
    except cv2.error:
        return False
    finally:
        if probe.exists():
            probe.unlink()


def _count_video_frames(path: Path, size: tuple[int, int]) -> int:
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        return -1
    n = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if frame.shape[1] != size[0] or frame.shape[0] != size[1]:
                return -1
            n += 1
    finally:
        cap.release()
    return n


@dataclass
class SynthResult:
    """What :func:`synthesize` wrote."""

    folder: Path
    manifest: Path
    cameras: list[Camera]
    retarget: RetargetResult
    frames: int
    seconds: float                      # wall time of the whole run
    timings: dict[str, float] = field(default_factory=dict)
    media: dict[str, str] = field(default_factory=dict)   # camera -> "video"/"images"


def synthesize(motion: str | Path, out: str | Path, *, cameras: int = 4, size: tuple[int, int] = (480, 270),
               fps: float = 25.0, seconds: float | None = None, frames: int | None = None, start: float = 0.0,
               radius: float = 4.0, cam_height: float = 2.2, noise: float = 2.0, seed: int = 0,
               body: str | BodyDims = "medium", body_height: float | None = None, adapt_body: bool = False,
               shadow: float = 0.35, fmt: str = "mp4", unit_scale: float = CMU_UNIT,
               overwrite: bool = False) -> SynthResult:
    """Render a synthetic recording of ``motion`` (a BVH file) into the folder ``out``."""
    t_start = time.perf_counter()
    out = Path(out)
    width, height = int(size[0]), int(size[1])
    if not (16 <= width <= 8192 and 16 <= height <= 8192):
        raise ConfigError(None, "size", "a width and height of 16..8192 pixels", size)
    if fmt not in ("mp4", "png"):
        raise ConfigError(None, "format", "mp4 or png", fmt)
    if not (0 <= noise <= 50):
        raise ConfigError(None, "noise", "a noise level of 0..50 grey levels", noise)
    if not (0 <= shadow <= 1):
        raise ConfigError(None, "shadow", "a shadow strength of 0..1", shadow)
    if not (1.0 <= radius <= 50):
        raise ConfigError(None, "radius", "a ring radius of 1..50 m", radius)
    if not (0.2 <= cam_height <= 10):
        raise ConfigError(None, "height", "a camera height of 0.2..10 m", cam_height)
    if out.exists() and not out.is_dir():
        raise ConfigError(out, "out", "a folder for the recording", "an existing file")
    if out.exists() and any(out.iterdir()):
        if not overwrite and (out / MANIFEST_NAME).exists():
            raise ConfigError(out, "out", "an empty or new folder (or --overwrite)", "an existing recording")
        if not overwrite:
            raise ConfigError(out, "out", "an empty or new folder", "a non-empty folder")
    out.mkdir(parents=True, exist_ok=True)
    if (out / MANIFEST_NAME).exists():
        (out / MANIFEST_NAME).unlink()   # --overwrite: never leave an old manifest over new files
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    rt = retarget(motion, fps, start=start, frames=frames, seconds=seconds, body=body, height=body_height,
                  adapt=adapt_body, unit_scale=unit_scale)
    timings["retarget_s"] = time.perf_counter() - t0
    dims = rt.body
    fk = forward_kinematics(rt.states, dims)
    radii = fk.radii
    n = rt.n_frames

    t0 = time.perf_counter()
    rims = _cone_points(fk.A[::2], fk.B[::2], radii)
    rig = make_rig(cameras, width, height, radius=radius, cam_height=cam_height, seed=seed, points=rims)
    # The room always encloses the ring (cameras stand inside it, 1-1.5 m from the walls).
    room = Room(half_x=max(5.5, radius + 1.5), half_y=max(5.0, radius + 1.0), seed=seed)
    cal_path = save_calibration(rig, out / "calibration.toml")
    # Render with exactly what the file holds, so the recording is self-consistent.
    loaded = {c.name: c for c in load_calibration(cal_path)}
    rig = [loaded[c.name] for c in rig]
    xs = np.concatenate([fk.A[..., 0].ravel(), fk.B[..., 0].ravel()])
    ys = np.concatenate([fk.A[..., 1].ravel(), fk.B[..., 1].ravel()])
    caster = ShadowCaster(xs.min() - 1.0, ys.min() - 1.0, xs.max() + 1.0, ys.max() + 1.0, strength=shadow)
    cam_rngs = [np.random.default_rng(s) for s in np.random.SeedSequence([seed, 5]).spawn(len(rig))]
    palette = Palette.clothing(seed)
    # Cameras are independent (own RNG, own writer): render them in parallel; numpy and cv2 release the GIL.
    workers = max(1, min(len(rig), os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="synth") as pool:
        def setup(k: int) -> _CameraScene:
            cam = rig[k]
            rays = cam.pixel_rays(_pixel_grid(cam.width, cam.height, 1))
            bg, floor_xy = render_background(cam, room, centre_rays=rays)
            bg_blur = cv2.GaussianBlur(bg, (0, 0), BLUR_SIGMA)
            plate = _add_noise(bg_blur, noise, cam_rngs[k])
            if not cv2.imwrite(str(out / f"{cam.name}_bg.png"), plate):
                raise OSError(f"cannot write {out / f'{cam.name}_bg.png'}")
            return _CameraScene(cam, bg, bg_blur, BodyRenderer(cam, rays), caster.maps(floor_xy))

        scenes = list(pool.map(setup, range(len(rig))))
        entries = [{"name": cam.name, "background": f"{cam.name}_bg.png"} for cam in rig]
        timings["setup_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        if fmt == "mp4" and not mp4v_works(out, (width, height), fps):
            log.warning("%s: this OpenCV build cannot write mp4v videos at %dx%d; writing PNG image sequences",
                        out, width, height)
            fmt = "png"
        shadows = [caster.raster(fk.A[i], fk.B[i], radii) if shadow > 0 else None for i in range(n)]
        sinks = [_Sink(out, cam.name, fps, (width, height), fmt) for cam in rig]
        gt_tmp = out / "ground_truth.jsonl.tmp"

        def render_camera(k: int) -> dict:
            for i in range(n):
                img, _ = render_frame(scenes[k], fk.A[i], fk.B[i], radii, palette, shadows[i], noise, cam_rngs[k])
                sinks[k].write(img)
            return sinks[k].close()

        try:
            with open(gt_tmp, "w", encoding="utf-8") as gt:
                for i in range(n):
                    gt.write(json.dumps({"frame": i, "t": round(i / fps, 6), "joints": joints_dict(fk.joints[i]),
                                         "state": [float(v) for v in rt.states[i]]}) + "\n")
            media = {}
            for entry, m in zip(entries, pool.map(render_camera, range(len(rig)))):
                entry.update(m)
                media[entry["name"]] = next(iter(m))
            os.replace(gt_tmp, out / "ground_truth.jsonl")
        finally:
            for sk in sinks:
                if sk.writer is not None:
                    sk.writer.release()
            if gt_tmp.exists():
                gt_tmp.unlink()
    timings["render_s"] = time.perf_counter() - t0
    entries = [{"name": e["name"], **{k: e[k] for k in ("video", "images") if k in e}, "background": e["background"]}
               for e in entries]

    motion_name = Path(motion).name
    manifest = {
        "fps": float(fps) if not float(fps).is_integer() else int(fps),
        "frames": n,
        "size": [width, height],
        "source": "synthetic",
        "calibration": "calibration.toml",
        "cameras": entries,
        "ground_truth": "ground_truth.jsonl",
        "body": {"preset": dims.name,
                 "height": float(dims.model_height()),
                 # full precision (YAML floats round-trip exactly): FK from these dims = the ground truth
                 "dims": {k: float(v) for k, v in dims.to_dict().items() if k not in ("name", "height")}},
        "info": {
            "generator": f"trackerd synth {__version__}",
            "motion": motion_name,
            "motion_start_s": float(start),
            "motion_fps": round(rt.source_fps, 6),
            "credit": CMU_CREDIT if "cmu" in motion_name.lower() else "",
            "media": "mp4v video" if fmt == "mp4" else "png images (mp4v unavailable or --format png)",
            "seed": int(seed),
            "noise": float(noise),
            "shadow": float(shadow),
            "rig": {"radius": float(radius), "height": float(cam_height)},
            "placement_offset_m": [round(float(v), 6) for v in rt.offset],
            "retarget_residual_mm": round(float(rt.residual_mm), 2),
            "joints": list(JOINTS),
        },
    }
    mpath = write_manifest(out, manifest)
    total = time.perf_counter() - t_start
    timings["total_s"] = total
    log.info("synth: %d frames x %d cameras at %dx%d in %.1f s (retarget %.1f s, render %.1f s); residual %.1f mm",
             n, len(rig), width, height, total, timings["retarget_s"], timings["render_s"], rt.residual_mm)
    return SynthResult(out, mpath, rig, rt, n, total, timings, media)
