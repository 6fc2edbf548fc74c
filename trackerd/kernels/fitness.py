"""PSO phase 3: rasterisation of the projected model and the fitness of each (particle, camera).

Observation preparation (once per frame): per-row prefix sums of the silhouette and its area, so a
rasterised span's overlap with the silhouette costs two reads.

Rasterisation (per iteration): one thread block per (particle, camera); its threads take image
rows in turn. For a row, each of the 22 triangles (two per trapezoid) gives at most one span of
pixel centres; the spans are sorted and merged so pixels covered by several cones count once.
Per merged run [l, r]: model pixels r - l + 1, overlap pref[r + 1] - pref[l], and the run's two end
pixels are outline pixels of the model, where the edge distance map is sampled. The block reduces
its threads' counts with a tile sum (no atomics), and thread 0 writes the camera's fitness

    f1 = (overlap / model + overlap / silhouette) / 2,   f2 = 1 - mean(distance at model outline)
    f  = 1 - f1^w1 * f2^w2.

A pixel (u, v) is covered by a triangle when its centre (u, v) lies inside it: on row v the span
is [ceil(x_min), floor(x_max)] of the triangle's intersection with the line y = v. The numpy
reference is :func:`trackerd.fitness_ref.rasterize_counts`.
"""
from __future__ import annotations

import warp as wp

from .common import NSEG, NTRI, vec22i


@wp.kernel
def prepare_observation(sil: wp.array3d(dtype=wp.uint8), pref: wp.array3d(dtype=wp.int32),
                        sil_area: wp.array(dtype=wp.int32)):
    """One thread per (camera, row): prefix sums of the silhouette row; the area by one add per row."""
    c, v = wp.tid()
    w = sil.shape[2]
    acc = int(0)
    pref[c, v, 0] = 0
    for u in range(w):
        acc += int(sil[c, v, u] != wp.uint8(0))
        pref[c, v, u + 1] = acc
    wp.atomic_add(sil_area, c, acc)


@wp.func
def edge_cross(ya: float, xa: float, yb: float, xb: float, y: float, lo: float, hi: float) -> wp.vec2:
    """Extend [lo, hi] by the crossing of edge a-b with the line at height y."""
    if ya == yb:
        if ya == y:
            lo = wp.min(lo, wp.min(xa, xb))
            hi = wp.max(hi, wp.max(xa, xb))
    elif (y >= wp.min(ya, yb)) and (y <= wp.max(ya, yb)):
        x = xa + (y - ya) * (xb - xa) / (yb - ya)
        lo = wp.min(lo, x)
        hi = wp.max(hi, x)
    return wp.vec2(lo, hi)


@wp.func
def triangle_span(a: wp.vec2, b: wp.vec2, c: wp.vec2, y: float) -> wp.vec2:
    s = wp.vec2(1.0e30, -1.0e30)
    s = edge_cross(a[1], a[0], b[1], b[0], y, s[0], s[1])
    s = edge_cross(b[1], b[0], c[1], c[0], y, s[0], s[1])
    s = edge_cross(c[1], c[0], a[1], a[0], y, s[0], s[1])
    return s


@wp.func
def model_rows(quads: wp.array4d(dtype=wp.vec2), quad_ok: wp.array3d(dtype=wp.int32), p: int, c: int,
               height: int) -> wp.vec2i:
    """First and last image row the particle's model can cover in camera c (empty: first > last)."""
    ymin = float(1.0e30)
    ymax = float(-1.0e30)
    for s in range(NSEG):
        if quad_ok[p, c, s] != 0:
            for k in range(4):
                y = quads[p, c, s, k][1]
                ymin = wp.min(ymin, y)
                ymax = wp.max(ymax, y)
    r0 = int(0)
    r1 = int(-1)
    if ymax >= ymin:
        r0 = wp.max(int(wp.ceil(wp.max(ymin, -1.0))), 0)
        r1 = wp.min(int(wp.floor(wp.min(ymax, float(height)))), height - 1)
    return wp.vec2i(r0, r1)


@wp.func
def raster_row(quads: wp.array4d(dtype=wp.vec2), quad_ok: wp.array3d(dtype=wp.int32),
               pref: wp.array3d(dtype=wp.int32), dist: wp.array3d(dtype=float),
               p: int, c: int, v: int, width: int) -> wp.vec4:
    """(model pixels, overlap pixels, outline pixels, summed distance at the outline) for one row."""
    y = float(v)
    ls = vec22i()
    rs = vec22i()
    n = int(0)
    for s in range(NSEG):
        if quad_ok[p, c, s] != 0:
            q0 = quads[p, c, s, 0]
            q1 = quads[p, c, s, 1]
            q2 = quads[p, c, s, 2]
            q3 = quads[p, c, s, 3]
            ymin = wp.min(wp.min(q0[1], q1[1]), wp.min(q2[1], q3[1]))
            ymax = wp.max(wp.max(q0[1], q1[1]), wp.max(q2[1], q3[1]))
            if y >= ymin and y <= ymax:
                for tri in range(2):
                    sp = wp.vec2()
                    if tri == 0:
                        sp = triangle_span(q0, q1, q2, y)
                    else:
                        sp = triangle_span(q0, q2, q3, y)
                    if sp[1] >= sp[0]:
                        l = int(wp.ceil(wp.max(sp[0], -1.0)))
                        r = int(wp.floor(wp.min(sp[1], float(width))))
                        l = wp.max(l, 0)
                        r = wp.min(r, width - 1)
                        if l <= r:
                            # insertion into the sorted list of spans
                            j = n
                            while j > 0 and ls[j - 1] > l:
                                ls[j] = ls[j - 1]
                                rs[j] = rs[j - 1]
                                j -= 1
                            ls[j] = l
                            rs[j] = r
                            n += 1
    model = int(0)
    overlap = int(0)
    outline = int(0)
    dsum = float(0.0)
    if n > 0:
        cl = ls[0]
        cr = rs[0]
        for j in range(1, n + 1):
            merge = False
            if j < n:
                if ls[j] <= cr + 1:
                    merge = True
            if merge:
                cr = wp.max(cr, rs[j])
            else:
                model += cr - cl + 1
                overlap += pref[c, v, cr + 1] - pref[c, v, cl]
                dsum += dist[c, v, cl]
                outline += 1
                if cr != cl:
                    dsum += dist[c, v, cr]
                    outline += 1
                if j < n:
                    cl = ls[j]
                    cr = rs[j]
    return wp.vec4(float(model), float(overlap), float(outline), dsum)


@wp.func
def camera_fitness(model: float, overlap: float, outline: float, dsum: float, area: float,
                   w1: float, w2: float) -> float:
    f1 = float(0.0)
    if model > 0.0 and area > 0.0:
        f1 = 0.5 * (overlap / model + overlap / area)
    f2 = float(0.0)
    if outline > 0.0:
        f2 = wp.max(1.0 - dsum / outline, 0.0)
    return 1.0 - wp.pow(f1, w1) * wp.pow(f2, w2)


@wp.kernel
def rasterize_fitness(quads: wp.array4d(dtype=wp.vec2), quad_ok: wp.array3d(dtype=wp.int32),
                      pref: wp.array3d(dtype=wp.int32), dist: wp.array3d(dtype=float),
                      sil_area: wp.array(dtype=wp.int32), w1: float, w2: float,
                      counts: wp.array3d(dtype=wp.int32), cam_fit: wp.array2d(dtype=float),
                      cam_iou: wp.array2d(dtype=float)):
    """A block per (particle, camera) (launch_tiled); its threads stride over the model's rows."""
    p, c, lane = wp.tid()
    height = dist.shape[1]
    width = dist.shape[2]
    rows = model_rows(quads, quad_ok, p, c, height)
    model = int(0)
    overlap = int(0)
    outline = int(0)
    dsum = float(0.0)
    for v in range(rows[0] + lane, rows[1] + 1, wp.block_dim()):
        r = raster_row(quads, quad_ok, pref, dist, p, c, v, width)
        model += int(r[0])
        overlap += int(r[1])
        outline += int(r[2])
        dsum += r[3]
    t_model = wp.tile_sum(wp.tile(model))
    t_overlap = wp.tile_sum(wp.tile(overlap))
    t_outline = wp.tile_sum(wp.tile(outline))
    t_dsum = wp.tile_sum(wp.tile(dsum))
    if lane == 0:
        m = t_model[0]
        o = t_overlap[0]
        e = t_outline[0]
        area = sil_area[c]
        counts[p, c, 0] = m
        counts[p, c, 1] = o
        counts[p, c, 2] = e
        cam_fit[p, c] = camera_fitness(float(m), float(o), float(e), t_dsum[0], float(area), w1, w2)
        union = m + area - o
        iou = float(0.0)
        if union > 0:
            iou = float(o) / float(union)
        cam_iou[p, c] = iou
