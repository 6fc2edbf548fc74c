"""Pure numpy reference of the tracker's kernels: trapezoid projection, rasterisation and fitness.

Slow and simple on purpose; the Warp kernels in trackerd/kernels are tested against it
(tests/test_kernels.py). Arithmetic is float32 in the same order as the kernels, so pixel counts
match exactly (a pixel centre within one float32 ulp of a triangle edge could differ; random poses
essentially never hit that).
"""
from __future__ import annotations

import numpy as np

from trackerd.model.body import ALL_CONES, BodyDims
from trackerd.model.camera import Camera
from trackerd.track.geometry import (APPEAR_ACROSS, _cover, appearance_points, appearance_visible, column_outline, f32, model_mask, project_trapezoids, side_t)

def inner_edge_samples(quads, ok, depth, distance, samples: int, cone_mask: int = ALL_CONES):
    """(samples counted, distance sum) of the inner edges for one particle in one camera.

    ``samples`` points on each side of each cone (t in [0.1, 0.9] from A to B); a point counts when
    its pixel is in the image, it lies on another cone whose axis is over ``INNER_MARGIN`` farther
    from the camera, and no cone whose axis is that much nearer covers it. ``depth`` (11, 2): the
    cones' axis-end depths."""
    q = np.asarray(quads, dtype=f32)
    z = np.asarray(depth, dtype=f32)
    h, w = distance.shape
    n, dsum = 0, 0.0
    for s in range(q.shape[0]):
        if not ok[s] or not (cone_mask >> s) & 1:
            continue
        for ia, ib in ((0, 3), (1, 2)):
            a, b = q[s, ia], q[s, ib]
            for k in range(samples):
                t = side_t(samples)[k]
                pt = a + t * (b - a)
                u, v = int(np.floor(pt[0] + f32(0.5))), int(np.floor(pt[1] + f32(0.5)))
                if not (0 <= u < w and 0 <= v < h):
                    continue
                front, hidden = _cover(q, ok, z, s, pt, z[s, 0] + t * (z[s, 1] - z[s, 0]))
                if front and not hidden:
                    n += 1
                    dsum += float(distance[v, u])
    return n, dsum


def rasterize_counts(quads, ok, silhouette, distance, depth=None, inner: int = 0,
                     inner_mask: int = ALL_CONES):
    """(model, overlap, outline, distance sum) for one particle in one camera.

    The outline samples are the run ends along rows and along columns; a pixel that ends a run both
    ways is sampled twice, as in the kernel. With ``inner`` > 0 the inner-edge
    samples (:func:`inner_edge_samples`, ``depth`` the axis-end depths) are outline samples too."""
    h, w = silhouette.shape
    mask, outline = model_mask(quads, ok, w, h)
    sil = silhouette != 0
    d = distance.astype(np.float64)
    n_out, dsum = int(outline.sum()), float(d[outline].sum())
    col = column_outline(quads, ok, w, h)
    n_out += int(col.sum())
    dsum += float(d[col].sum())
    if inner > 0:
        ni, di = inner_edge_samples(quads, ok, depth, distance, inner, inner_mask)
        n_out += ni
        dsum += di
    return int(mask.sum()), int((mask & sil).sum()), n_out, dsum


def camera_fitness(model, overlap, outline, dsum, area, w1, w2):
    """1 - f1^w1 f2^w2 with f1 = (overlap/model + overlap/silhouette) / 2 (the paper's two directions
    of overlap, equally weighted) and f2 the edge term."""
    f1 = 0.5 * (overlap / model) + 0.5 * (overlap / area) if model > 0 and area > 0 else 0.0
    f2 = max(1.0 - dsum / outline, 0.0) if outline > 0 else 0.0
    return 1.0 - (f1 ** w1) * (f2 ** w2)


def fitness(state, body: BodyDims, cameras: list[Camera], silhouettes, distances, w1=1.0, w2=1.0,
            valid=None, min_depth: float = 0.05, inner: int = 0, inner_mask: int = ALL_CONES):
    """Swarm fitness F (N,) = mean over valid cameras of 1 - f1^w1 f2^w2, plus per-camera details."""
    quads, oks, depths = project_trapezoids(state, body, cameras, min_depth, return_depth=True)
    n, ncam = quads.shape[:2]
    valid = np.ones(ncam, bool) if valid is None else np.asarray(valid, bool)
    cam_fit = np.zeros((n, ncam))
    counts = np.zeros((n, ncam, 3), dtype=np.int64)
    cam_iou = np.zeros((n, ncam))
    for c in range(ncam):
        area = int((silhouettes[c] != 0).sum())
        for p in range(n):
            m, o, e, ds = rasterize_counts(quads[p, c], oks[p, c], silhouettes[c], distances[c],
                                           depths[p, c], inner, inner_mask)
            counts[p, c] = (m, o, e)
            cam_fit[p, c] = camera_fitness(m, o, e, ds, area, w1, w2)
            union = m + area - o
            cam_iou[p, c] = o / union if union > 0 else 0.0
    F = cam_fit[:, valid].mean(axis=1) if valid.any() else np.ones(n)
    return F, cam_fit, counts, cam_iou


APPEAR_HIDDEN = 0.5                # the score of a sample the camera does not see, or off the silhouette


def appearance_score(quads, ok, depth, chroma, silhouette, models, along: int, tau: float,
                     cone_mask: int = ALL_CONES):
    """f3 of one particle in one camera: over the samples of the cones in ``cone_mask``, the mean of
    exp(-|chroma - colour|^2 / tau^2) with the cone's colour where the camera sees the sample on the
    silhouette and APPEAR_HIDDEN where it does not see it or the sample is off the silhouette (1 when
    ``cone_mask`` samples no cone). ``chroma`` (H, W, 3) the camera's :func:`chromaticity`,
    ``silhouette`` (H, W) its foreground, ``models`` (11, 3) the cones' colours."""
    h, w = chroma.shape[:2]
    pts = appearance_points(quads, along)
    t = side_t(along)
    cols = np.asarray(models, dtype=f32)
    total, n = 0.0, 0
    for s in range(pts.shape[0]):
        if not (cone_mask >> s) & 1:
            continue
        for k in range(along):
            for j in range(len(APPEAR_ACROSS)):
                px = appearance_visible(quads, ok, depth, s, t[k], pts[s, k, j], w, h)
                if px is None or not silhouette[px[1], px[0]]:
                    total += APPEAR_HIDDEN
                else:
                    d = chroma[px[1], px[0]] - cols[s]
                    total += float(np.exp(-float(d @ d) / (tau * tau)))
                n += 1
    return total / n if n else 1.0
