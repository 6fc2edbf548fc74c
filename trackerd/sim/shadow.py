"""Soft floor shadows of synthetic recordings: the body's vertical footprint on a top-down raster.

Each body part (a cone, a capsule, an ellipsoid) casts the convex hull of its points
projected straight down, darker the nearer the part is to the floor; the raster is blurred and mapped
into each camera through the floor points of its background (:meth:`ShadowCaster.maps`), so it
darkens the floor under the body and never the body.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from trackerd.sim.cones import cone_points

__all__ = ["ShadowCaster"]


class ShadowCaster:
    """Soft floor shadow on a top-down raster of ``cell`` metres over [x0, x1] x [y0, y1]."""

    def __init__(self, x0: float, y0: float, x1: float, y1: float, cell: float = 0.02,
                 strength: float = 0.35, falloff: float = 0.45, blur: float = 0.06):
        self.x0, self.y0, self.cell = x0, y0, cell
        self.w = int(np.ceil((x1 - x0) / cell))
        self.h = int(np.ceil((y1 - y0) / cell))
        self.strength, self.falloff, self.blur = strength, falloff, blur

    def raster(self, A: np.ndarray, B: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(h, w) float32 shadow alpha in [0, strength] of the cones A -> B (11, 3) with ``radii`` (11, 2)."""
        if self.strength <= 0:
            return np.zeros((self.h, self.w), dtype=np.float32)
        rims = cone_points(A, B, radii, n=12)
        return self.raster_parts(rims[..., :2], np.minimum(A[:, 2], B[:, 2]))

    def raster_parts(self, footprints: Sequence[np.ndarray], heights: np.ndarray) -> np.ndarray:
        """(h, w) float32 shadow alpha of parts whose floor footprints are the convex hulls of
        ``footprints`` (each (k, 2) x, y in metres) and whose lowest points are ``heights`` (m)."""
        img = np.zeros((self.h, self.w), dtype=np.float32)
        if self.strength <= 0:
            return img
        alpha = self.strength * np.exp(-np.maximum(np.asarray(heights), 0.0) / self.falloff)
        for c in np.argsort(alpha):     # strongest last: fillConvexPoly overwrites
            pts = (footprints[c] - [self.x0, self.y0]) / self.cell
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
