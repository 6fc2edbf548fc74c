"""The dressed subject as the capsule renderer sees it: its primitives for every frame, the
colour of any point on its surface, its points that must stay in view and its floor footprint.

The capsule renderer (:mod:`trackerd.sim.capsules`) finds, per pixel, the body part and the surface
point and normal the pixel sees; :meth:`DressedSubject.colour` turns those into a colour: the garment at that point (:class:`trackerd.sim.clothing.Clothing`, following
the part's frame) times the same Lambert shading as the cone renderer (overhead key light and a weak
camera-side fill).
"""
from __future__ import annotations

import numpy as np

from trackerd.sim.clothing import Clothing, garment_limits
from trackerd.sim.cones import lambert
from trackerd.sim.subject import Subject

__all__ = ["DressedSubject", "sphere_points"]


def sphere_points(n: int) -> np.ndarray:
    """(n, 3) points spread evenly over the unit sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


_CIRCLE = np.stack([np.cos(np.linspace(0, 2 * np.pi, 12, endpoint=False)),
                    np.sin(np.linspace(0, 2 * np.pi, 12, endpoint=False))], axis=-1)
_SPHERE = sphere_points(40)


class DressedSubject:
    """A :class:`~trackerd.sim.subject.Subject` with its primitives over all frames and its clothing."""

    def __init__(self, subject: Subject, clothing: Clothing):
        self.subject = subject
        self.clothing = clothing
        self.capsules = subject.capsules()          # A, B (F, Nc, 3), r (Nc,), part (Nc,)
        self.ellipsoids = subject.ellipsoids()      # C (F, Ne, 3), M (F, Ne, 3, 3), part (Ne,)
        o, ax, ref, s0 = subject.part_frames()
        self.frames = (o, ax, ref, np.cross(ax, ref), s0)
        self.limits = garment_limits(subject, clothing)

    @property
    def n_frames(self) -> int:
        return self.subject.n_frames

    def colour(self, i: int, part: np.ndarray, P: np.ndarray, normal: np.ndarray, rays: np.ndarray) -> np.ndarray:
        """(N, 3) float32 shaded colours of surface points ``P`` (N, 3) with unit ``normal`` on ``part``
        (N,) in frame ``i``, seen along unit ``rays`` (N, 3)."""
        o, ax, ref, cr, s0 = (f[i][part] for f in self.frames)
        d = P - o
        s = s0 + np.einsum("ij,ij->i", d, ax)
        base = self.clothing.colours(part, s, np.einsum("ij,ij->i", d, ref), np.einsum("ij,ij->i", d, cr),
                                     self.limits)
        return (base * lambert(normal, rays)[:, None]).astype(np.float32)

    def bound_points(self, every: int = 2) -> np.ndarray:
        """(K, 3) points around the body in every ``every``-th frame (they bound every primitive):
        what a camera must keep in view."""
        A, B, r, _ = self.capsules
        C, M, _ = self.ellipsoids
        pts = [A[::every], B[::every]]
        for sign in (-1.0, 1.0):
            pts += [A[::every] + sign * r[:, None] * e for e in np.eye(3)]
            pts += [B[::every] + sign * r[:, None] * e for e in np.eye(3)]
            pts += [C[::every] + sign * M[::every, :, :, k] for k in range(3)]
        return np.concatenate([p.reshape(-1, 3) for p in pts])

    def footprints(self, i: int) -> tuple[list[np.ndarray], np.ndarray]:
        """The primitives' floor footprints in frame ``i`` (each (k, 2) points whose convex hull is
        the footprint: two discs for a capsule, the outline of an ellipsoid) and their lowest points."""
        A, B, r, _ = self.capsules
        C, M, _ = self.ellipsoids
        feet = [np.vstack([A[i, c, :2] + r[c] * _CIRCLE, B[i, c, :2] + r[c] * _CIRCLE]) for c in range(len(r))]
        feet += [(C[i, e] + _SPHERE @ M[i, e].T)[:, :2] for e in range(C.shape[1])]
        low = np.concatenate([np.minimum(A[i, :, 2], B[i, :, 2]) - r,
                              C[i, :, 2] - np.linalg.norm(M[i, :, 2, :], axis=-1)])
        return feet, low
