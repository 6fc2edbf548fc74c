"""The appearance model: each cone's colour, learned from the frames once the pose is known.

The silhouette and its outline hold a forearm in front of the torso, or turned about its upper arm,
only weakly; its colour against the shirt (skin, a sleeve of another
colour) does. When the automatic start has found the pose, every cone is sampled at the points the
fitness kernel scores (:func:`trackerd.track.geometry.appearance_points`: a grid inside its projected
trapezoid) in every camera; the samples another cone hides, or that fall outside the silhouette, are
left out, and the median chromaticity (b, g, r / (b + g + r + 10): shading changes the brightness,
not the hue) of the rest is the cone's colour. A cone with fewer than ``min_samples`` usable samples
(hidden in every view, out of the image) gets no model and is not scored. The kernel
(kernels/fitness.py appearance_fitness) then scores each particle's samples against these colours.

Nothing is learned offline and no weights ship: the model is the person's own clothes, learned in
the first frame of each track and, with ``update`` > 0 (``tracker.advanced.appearance_update``, 0.05
by default), followed from frame to frame: the start's pose often has a forearm wrong, and colours
learned there alone would hold it wrong for the whole track (docs/accuracy.md, Known limits).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trackerd.model.body import NSEG, SEGMENTS, BodyDims
from trackerd.model.camera import Camera
from trackerd.track.geometry import (APPEAR_ACROSS, INNER_MARGIN, appearance_points, appearance_visible, chromaticity,
                          f32, side_t, project_trapezoids)


@dataclass
class AppearanceModel:
    """Per cone (trackerd.model.body.SEGMENTS order): the colour (11, 3) chromaticity, whether it has one
    (11,) bool, and how many samples it was learned from (11,)."""

    colours: np.ndarray
    enabled: np.ndarray
    samples: np.ndarray

    def describe(self) -> str:
        on = [SEGMENTS[s] for s in range(NSEG) if self.enabled[s]]
        return f"{len(on)} of {NSEG} cones ({', '.join(on) or 'none'})"


def _imaged_views(state, body: BodyDims, cameras: list[Camera], images):
    """(camera index, its trapezoids (11, 4, 2), in front (11,), axis-end depths (11, 2)) of the pose
    ``state``, for each camera with an image."""
    quads, oks, depth = project_trapezoids(np.asarray(state, np.float64)[None], body, cameras,
                                           return_depth=True)
    for c in range(len(cameras)):
        if images[c] is not None:
            yield c, quads[0, c], oks[0, c], depth[0, c]


def cone_samples(state, body: BodyDims, cameras: list[Camera], images, silhouettes,
                 along: int) -> list[list[np.ndarray]]:
    """Per cone, the chromaticities of its visible samples that lie on the silhouette, over all
    cameras with an image (``images`` BGR uint8 at tracking resolution, None for a camera without
    one or not valid in this frame). The same samples, in the same order, as
    :func:`cone_samples_reference`, all of a camera's at once (numpy): a track that follows the
    colours (``tracker.advanced.appearance_update``) learns them in every frame."""
    t = side_t(along)
    out: list[list[np.ndarray]] = [[] for _ in range(NSEG)]
    for c, quads, oks, depth in _imaged_views(state, body, cameras, images):
        sil = silhouettes[c]
        h, w = sil.shape
        q = np.asarray(quads, dtype=f32)                       # (11, 4, 2)
        ok = np.asarray(oks, dtype=bool)
        z = np.asarray(depth, dtype=f32)                       # (11, 2)
        pts = appearance_points(q, along)                      # (11, along, 3, 2)
        finite = np.isfinite(pts).all(axis=-1)
        u = np.floor(np.where(finite, pts[..., 0], f32(-1.0)) + f32(0.5)).astype(np.int64)
        v = np.floor(np.where(finite, pts[..., 1], f32(-1.0)) + f32(0.5)).astype(np.int64)
        keep = ok[:, None, None] & finite & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        zs = z[:, 0, None] + t[None, :] * (z[:, 1] - z[:, 0])[:, None]          # (11, along)
        keep &= ~_hidden(q, ok, z, pts, zs)
        uu, vv = np.where(keep, u, 0), np.where(keep, v, 0)
        keep &= sil[vv, uu] > 0
        chroma = chromaticity(images[c][vv, uu])                # (11, along, 3, 3)
        for s_ in range(NSEG):
            out[s_].extend(chroma[s_][keep[s_]])
    return out


def _hidden(q: np.ndarray, ok: np.ndarray, z: np.ndarray, pts: np.ndarray, zs: np.ndarray) -> np.ndarray:
    """(11, along, 3) whether another cone whose axis is over INNER_MARGIN nearer covers each sample
    point of ``pts`` (11, along, 3, 2) at its cone's axis depth ``zs`` (11, along): the hidden half
    of trackerd.track.geometry._cover for every point and every other cone at once."""
    n = q.shape[0]
    p = pts[:, :, :, None, :]                                  # (11, A, 3, 1, 2) against cone j
    qy = q[:, :, 1]
    within = (qy.min(axis=1) <= p[..., 1]) & (p[..., 1] <= qy.max(axis=1))      # (11, A, 3, 11)
    pos = np.zeros(within.shape, bool)
    neg = np.zeros(within.shape, bool)
    for k in range(4):
        a, b = q[:, k], q[:, (k + 1) % 4]                      # (11, 2)
        cr = (b[:, 0] - a[:, 0]) * (p[..., 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (p[..., 0] - a[:, 0])
        pos |= cr > 0
        neg |= cr < 0
    inside = within & ~(pos & neg)
    a = f32(0.5) * (q[:, 0] + q[:, 1])
    d = f32(0.5) * (q[:, 2] + q[:, 3]) - a
    l2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
    e = p - a
    with np.errstate(divide="ignore", invalid="ignore"):
        tj = np.clip((e[..., 0] * d[:, 0] + e[..., 1] * d[:, 1]) / l2, f32(0.0), f32(1.0))
    tj = np.where(l2 > 0, tj, f32(0.5)).astype(f32)
    zj = z[:, 0] + tj * (z[:, 1] - z[:, 0])
    other = ok[None, None, None, :] & ~np.eye(n, dtype=bool)[:, None, None, :]
    return np.any(other & inside & (zj < zs[:, :, None, None] - INNER_MARGIN), axis=-1)


def cone_samples_reference(state, body: BodyDims, cameras: list[Camera], images, silhouettes,
                           along: int) -> list[list[np.ndarray]]:
    """:func:`cone_samples` point by point, through the fitness reference's own visibility test
    (trackerd.track.geometry.appearance_visible): the oracle the vectorised version is tested against."""
    t = side_t(along)
    out: list[list[np.ndarray]] = [[] for _ in range(NSEG)]
    for c, quads, oks, depth in _imaged_views(state, body, cameras, images):
        chroma = chromaticity(images[c])
        sil = silhouettes[c]
        h, w = sil.shape
        pts = appearance_points(quads, along)
        for s in range(NSEG):
            for k in range(along):
                for j in range(len(APPEAR_ACROSS)):
                    px = appearance_visible(quads, oks, depth, s, t[k], pts[s, k, j], w, h)
                    if px is not None and sil[px[1], px[0]]:
                        out[s].append(chroma[px[1], px[0]])
    return out


def learn(state, body: BodyDims, cameras: list[Camera], images, silhouettes, along: int = 4,
          cones=SEGMENTS, min_samples: int = 8) -> AppearanceModel:
    """The cones' colours seen with the pose ``state`` (see the module docstring)."""
    if along < 1:
        raise ValueError(f"appearance samples along a cone must be >= 1 (got {along})")
    samples = cone_samples(state, body, cameras, images, silhouettes, along)
    colours = np.zeros((NSEG, 3), np.float32)
    counts = np.array([len(x) for x in samples])
    wanted = np.array([SEGMENTS[s] in set(cones) for s in range(NSEG)])
    for s in range(NSEG):
        if counts[s]:
            colours[s] = np.median(np.asarray(samples[s]), axis=0)
    return AppearanceModel(colours=colours, enabled=wanted & (counts >= max(1, min_samples)), samples=counts)


def follow(model: AppearanceModel, seen: AppearanceModel, rate: float) -> AppearanceModel:
    """``model`` moved by ``rate`` towards the colours ``seen`` in a later frame (cones seen there
    only; a cone first seen now gets its colour)."""
    colours = model.colours.copy()
    both = model.enabled & seen.enabled
    colours[both] = (1.0 - rate) * model.colours[both] + rate * seen.colours[both]
    new = seen.enabled & ~model.enabled
    colours[new] = seen.colours[new]
    return AppearanceModel(colours=colours, enabled=model.enabled | seen.enabled,
                           samples=np.maximum(model.samples, seen.samples))

