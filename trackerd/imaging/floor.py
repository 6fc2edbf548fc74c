"""The floor test: a shadow is on the floor, so every camera that sees that floor point sees it dark.

The plate test (:func:`~trackerd.imaging.processing.foreground_from_plate`) removes a candidate pixel
as shadow when it is a darker copy of the plate's colour. A garment of the background's colour in
shade passes that test too, and the silhouette loses it. With calibrated cameras the two differ in
3D: a shadow pixel images a point on the floor, and the other cameras that see that point see it
changed (dark, or hidden behind the subject); a body pixel's ray meets the floor *behind* the
body, at a point that the other cameras usually see unchanged.

:class:`FloorCheck` maps, once, every pixel of every camera through the floor plane (z =
``height``, world frame) into every other camera (nearest pixel; points outside ``region`` or
behind a camera have no image). Per frame set, a shadow pixel of camera *a* is restored as
foreground when some other camera *b* sees its floor point *lit*: that pixel and its eight
neighbours within ``quiet`` of b's plate (the max-channel difference at most half the foreground
threshold; the neighbours absorb the calibration's error and the nearest-pixel rounding). A camera
that is missing from the set says nothing. Of the pixels so restored only the regions at least
three pixels thick somewhere come back (:func:`with_core`): the one- and two-pixel seam along the
silhouette's edge, where the lens blur mixes body and background into a shadow-like colour, stays
out, as without the test.

The device path (:mod:`trackerd.imaging.kernels`, ``floor_restore``) reads the same index maps and
gives the same result bit for bit.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from trackerd.errors import ConfigError, InputError
from trackerd.model.camera import Camera

__all__ = ["FloorCheck", "floor_index", "rig_floor", "with_core"]

_RECT3 = np.ones((3, 3), np.uint8)
_CROSS3 = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def floor_index(src: Camera, dst: Camera, region: tuple[float, float, float, float], height: float = 0.0) -> np.ndarray:
    """(src.height * src.width,) int32: for each pixel centre of ``src``, the linear index (v * W + u)
    of the nearest ``dst`` pixel that sees the same floor point (the plane z = ``height``), or -1
    where the ray misses the floor, the point lies outside ``region`` (x0, y0, x1, y1, metres) or
    ``dst`` does not see it."""
    W, H = src.width, src.height
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = src.pixel_rays(np.stack([u, v], -1)).reshape(-1, 3)
    o = np.asarray(src.center, np.float64)
    dz = rays[:, 2]
    down = dz < -1e-9
    t = np.where(down, (height - o[2]) / np.where(down, dz, -1.0), -1.0)
    P = o + t[:, None] * rays
    x0, y0, x1, y1 = region
    ok = down & (t > 0) & (P[:, 0] >= x0) & (P[:, 0] <= x1) & (P[:, 1] >= y0) & (P[:, 1] <= y1)
    P[:, 2] = height
    uv, z = dst.project(P, return_depth=True)
    ub = np.floor(uv[:, 0] + 0.5)
    vb = np.floor(uv[:, 1] + 0.5)
    ok &= np.isfinite(ub) & np.isfinite(vb) & (z > 0.05)
    ok &= (ub >= 0) & (ub < dst.width) & (vb >= 0) & (vb < dst.height)
    idx = np.where(ok, vb * dst.width + ub, -1.0)
    return idx.astype(np.int32)


class FloorCheck:
    """The floor test for a rig of ``cameras`` (at tracking resolution, all of one size).

    ``region``: (x0, y0, x1, y1) in metres, the part of the floor where the subject's shadows can lie
    (the tracker's volume); ``height``: the floor's z in the world frame."""

    def __init__(self, cameras: Sequence[Camera], region: tuple[float, float, float, float],
                 height: float = 0.0):
        cams = list(cameras)
        if len(cams) < 2:
            raise ConfigError(None, "processing.floor_shadows", "at least two cameras for the floor test", len(cams))
        sizes = {(c.width, c.height) for c in cams}
        if len(sizes) != 1:
            raise InputError(None, "cameras", "cameras of one tracking size for the floor test", sorted(sizes))
        region = tuple(float(r) for r in region)
        if len(region) != 4 or not (region[0] < region[2] and region[1] < region[3]):
            raise ConfigError(None, "floor region", "x0, y0, x1, y1 with x0 < x1 and y0 < y1 (metres)", region)
        self.width, self.height = next(iter(sizes))
        self.region, self.floor_height = region, float(height)
        C = len(cams)
        self.n_cameras = C
        self.index = np.full((C, C, self.width * self.height), -1, np.int32)
        for a in range(C):
            for b in range(C):
                if a != b:
                    self.index[a, b] = floor_index(cams[a], cams[b], region, height)

    def restore(self, masks: list[np.ndarray | None], shadows: list[np.ndarray | None],
                quiet: list[np.ndarray | None]) -> list[np.ndarray | None]:
        """The raw foreground masks (0/255) with the shadow pixels that another camera sees lit set
        back to 255 (in place). ``shadows[c]``: 0/255 candidates that the plate test removed as
        shadow; ``quiet[c]``: 0/255 pixels within half the threshold of the plate (None where a
        camera has no plate test or no frame)."""
        C = self.n_cameras
        if not (len(masks) == len(shadows) == len(quiet) == C):
            raise InputError(None, "masks", f"{C} masks, shadow and quiet maps (one per camera)", len(masks))
        pixels = [None if m is None or s is None else np.flatnonzero(s.reshape(-1)) for m, s in zip(masks, shadows)]
        if not any(px is not None and px.size for px in pixels):
            return masks
        lit = [None if q is None else cv2.erode(q, _RECT3).reshape(-1) for q in quiet]
        for a, px in enumerate(pixels):
            if px is None or px.size == 0:
                continue
            back = np.zeros(px.size, bool)
            for b in range(C):
                if b == a or lit[b] is None:
                    continue
                j = self.index[a, b, px]
                seen = j >= 0
                back[seen] |= lit[b][j[seen]] != 0
            if back.any():
                restored = np.zeros(masks[a].size, np.uint8)
                restored[px[back]] = 255
                cv2.bitwise_or(masks[a], with_core(restored.reshape(masks[a].shape)), dst=masks[a])
        return masks


def with_core(restored: np.ndarray) -> np.ndarray:
    """The 8-connected regions of ``restored`` (0/255) that hold a core pixel (one whose 3x3 cross
    lies in ``restored``; outside the image does not count against it): a garment comes back
    whole, a thin seam along the silhouette's edge (the blur's mixed pixels, which the shadow test
    takes for shadow) does not."""
    core = cv2.erode(restored, _CROSS3)
    if not core.any():
        return np.zeros_like(restored)
    n, labels = cv2.connectedComponents(restored, connectivity=8)
    keep = np.zeros(n, np.uint8)
    keep[np.unique(labels[core > 0])] = 255
    keep[0] = 0
    return keep[labels]


def rig_floor(cameras: Sequence[Camera], volume_min=None, volume_max=None, config=None) -> FloorCheck | None:
    """The floor test for a rig at tracking resolution over the tracker's volume (its x and y
    extent; the defaults of :class:`~trackerd.track.config.TrackerConfig` when not given), or None
    where it cannot run (one camera, cameras of several tracking sizes) or where ``config`` (a
    ProcessingConfig) does not ask for it."""
    from trackerd.imaging.processing import floor_wanted
    cams = list(cameras)
    if config is not None and not floor_wanted(config):
        return None
    if len(cams) < 2 or len({(c.width, c.height) for c in cams}) != 1:
        return None
    if volume_min is None or volume_max is None:
        from trackerd.track.config import TrackerConfig
        d = TrackerConfig()
        volume_min = d.volume_min if volume_min is None else volume_min
        volume_max = d.volume_max if volume_max is None else volume_max
    return FloorCheck(cams, (volume_min[0], volume_min[1], volume_max[0], volume_max[1]))
