"""The static room around a synthetic capture volume, ray-cast through each camera (the background).

:class:`Room`: a box room, textured procedurally (deterministic for a seed): a tiled floor with
per-tile shade and grout lines, four walls of different colours with skirting, panel seams,
doors/windows/posters, and a ceiling. :func:`render_background` ray-casts it through a camera
(distortion included), 2x2 supersampled, and returns the floor points at the pixel centres (where
floor shadows are drawn).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from trackerd.model.camera import Camera

__all__ = ["Room", "pixel_grid", "render_background"]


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


def pixel_grid(width: int, height: int, ss: int = 1) -> np.ndarray:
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
    img, _ = room.render(camera.center, camera.pixel_rays(pixel_grid(camera.width, camera.height, ss)))
    if ss > 1:
        img = cv2.resize(img, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    if centre_rays is None:
        centre_rays = camera.pixel_rays(pixel_grid(camera.width, camera.height, 1))
    _, floor_xy = room.render(camera.center, centre_rays)
    return img.astype(np.float32), floor_xy

