"""PSO phase 3: rasterisation of the projected model and the fitness of each (particle, camera).

Observation preparation (once per frame): per-row prefix sums of the silhouette (two passes over
row chunks, so no thread walks a whole row) and its area, so a rasterised span's overlap with the
silhouette costs two reads.

Rasterisation (per iteration): one thread block per (particle, camera); its threads take image
rows in turn. For a row, each trapezoid (two triangles sharing a diagonal; convex, so the union of
the two triangles' spans is the span between the crossings of the trapezoid's four edges) gives at
most one span of pixel centres; the spans are sorted and merged so pixels covered by several cones
count once.
Per merged run [l, r]: model pixels r - l + 1, overlap pref[r + 1] - pref[l], and the run's two end
pixels are outline pixels of the model, where the edge distance map is sampled. The block reduces
its threads' counts with a tile sum (no atomics), and thread 0 writes the camera's fitness

    f1 = (overlap / model + overlap / silhouette) / 2   (the paper's two directions of overlap),
    f2 = 1 - mean(distance at model outline)
    f  = 1 - f1^w1 * f2^w2.

A pixel (u, v) is covered by a triangle when its centre (u, v) lies inside it: on row v the span
is [ceil(x_min), floor(x_max)] of the triangle's intersection with the line y = v. The numpy
reference is :func:`trackerd.track.reference.rasterize_counts`.
"""
from __future__ import annotations

import warp as wp

from trackerd.track.kernels.common import NSEG, vec11i

# Loops over the 11 cones are NOT unrolled (Warp unrolls constant-bound loops of up to 16 trips by
# default): unrolled, every row's span search is 11 inlined copies of the crossing and insertion
# code, a kernel too large for the instruction cache.
wp.set_module_options({"max_unroll": 1})


PREFIX_CHUNKS = wp.constant(16)


@wp.kernel
def clear_counts(a: wp.array(dtype=wp.int32)):
    """A kernel, not array.zero_(): it is a node of the captured graph on every device."""
    a[wp.tid()] = 0


@wp.kernel
def row_chunk_sums(sil: wp.array3d(dtype=wp.uint8), chunk_sum: wp.array3d(dtype=wp.int32),
                   sil_area: wp.array(dtype=wp.int32)):
    """Per-row prefix sums, pass 1: one thread per (camera, row, chunk of the row) sums its chunk."""
    c, v, k = wp.tid()
    w = sil.shape[2]
    n = (w + PREFIX_CHUNKS - 1) // PREFIX_CHUNKS
    acc = int(0)
    for u in range(k * n, wp.min((k + 1) * n, w)):
        acc += int(sil[c, v, u] != wp.uint8(0))
    chunk_sum[c, v, k] = acc
    wp.atomic_add(sil_area, c, acc)


@wp.kernel
def row_prefix(sil: wp.array3d(dtype=wp.uint8), chunk_sum: wp.array3d(dtype=wp.int32),
               pref: wp.array3d(dtype=wp.int32)):
    """Pass 2: each chunk starts from the sum of the chunks before it; pref[c, v, u] = pixels < u."""
    c, v, k = wp.tid()
    w = sil.shape[2]
    n = (w + PREFIX_CHUNKS - 1) // PREFIX_CHUNKS
    acc = int(0)
    for j in range(k):
        acc += chunk_sum[c, v, j]
    if k == 0:
        pref[c, v, 0] = 0
    for u in range(k * n, wp.min((k + 1) * n, w)):
        acc += int(sil[c, v, u] != wp.uint8(0))
        pref[c, v, u + 1] = acc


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
def model_extent(ext: wp.array3d(dtype=wp.vec2), p: int, c: int, limit: int) -> wp.vec2i:
    """First and last image row (``ext``: the quads' row extents, ``limit`` the height) or column
    (column extents, the width) the particle's model can cover in camera c (empty: first > last)."""
    lo = float(1.0e30)
    hi = float(-1.0e30)
    for s in range(NSEG):
        e = ext[p, c, s]
        lo = wp.min(lo, e[0])
        hi = wp.max(hi, e[1])
    r0 = int(0)
    r1 = int(-1)
    if hi >= lo:
        r0 = wp.max(int(wp.ceil(wp.max(lo, -1.0))), 0)
        r1 = wp.min(int(wp.floor(wp.min(hi, float(limit)))), limit - 1)
    return wp.vec2i(r0, r1)


@wp.func
def line_spans(quads: wp.array4d(dtype=wp.vec2), ext: wp.array3d(dtype=wp.vec2), p: int, c: int,
               t: float, axis: int, limit: int):
    """The sorted pixel-centre spans of the trapezoids on one image line: the row y = t (``axis`` 1,
    ``ext`` the quads' row extents) or the column x = t (``axis`` 0, their column extents). Returns
    (spans packed as l * 65536 + r, sorted by l; their number).

    The trapezoid is convex, so the union of its two triangles' spans on a line is the span between
    the crossings of its four edges (the shared diagonal is interior). The spans are kept sorted by
    insertion into one packed array (half the local-memory traffic of two; a sorting network with
    constant indices, all in registers, is slower on the H200 at 1000 and 10,000 particles)."""
    a = 1 - axis                # the coordinate along the line
    spans = vec11i()
    n = int(0)
    for s in range(NSEG):
        e = ext[p, c, s]        # empty for a cone behind the camera
        if t >= e[0] and t <= e[1]:
            q0 = quads[p, c, s, 0]
            q1 = quads[p, c, s, 1]
            q2 = quads[p, c, s, 2]
            q3 = quads[p, c, s, 3]
            sp = wp.vec2(1.0e30, -1.0e30)
            sp = edge_cross(q0[axis], q0[a], q1[axis], q1[a], t, sp[0], sp[1])
            sp = edge_cross(q1[axis], q1[a], q2[axis], q2[a], t, sp[0], sp[1])
            sp = edge_cross(q2[axis], q2[a], q3[axis], q3[a], t, sp[0], sp[1])
            sp = edge_cross(q3[axis], q3[a], q0[axis], q0[a], t, sp[0], sp[1])
            if sp[1] >= sp[0]:
                l = wp.max(int(wp.ceil(wp.max(sp[0], -1.0))), 0)
                r = wp.min(int(wp.floor(wp.min(sp[1], float(limit)))), limit - 1)
                if l <= r:
                    key = l * 65536 + r
                    j = n
                    while j > 0 and spans[j - 1] > key:
                        spans[j] = spans[j - 1]
                        j -= 1
                    spans[j] = key
                    n += 1
    return spans, n


@wp.func
def raster_row(quads: wp.array4d(dtype=wp.vec2), quad_y: wp.array3d(dtype=wp.vec2),
               pref: wp.array3d(dtype=wp.int32), dist: wp.array3d(dtype=float),
               p: int, c: int, v: int, width: int) -> wp.vec4:
    """(model pixels, overlap pixels, outline pixels, summed distance at the outline) for one row:
    its spans merged into runs (pixels covered by several cones count once)."""
    spans, n = line_spans(quads, quad_y, p, c, float(v), 1, width)
    model = int(0)
    overlap = int(0)
    outline = int(0)
    dsum = float(0.0)
    if n > 0:
        cl = spans[0] // 65536
        cr = spans[0] - cl * 65536
        for j in range(1, n + 1):
            merge = False
            lj = int(0)
            rj = int(0)
            if j < n:
                lj = spans[j] // 65536
                rj = spans[j] - lj * 65536
                if lj <= cr + 1:
                    merge = True
            if merge:
                cr = wp.max(cr, rj)
            else:
                model += cr - cl + 1
                overlap += pref[c, v, cr + 1] - pref[c, v, cl]
                dsum += dist[c, v, cl]
                outline += 1
                if cr != cl:
                    dsum += dist[c, v, cr]
                    outline += 1
                if j < n:
                    cl = lj
                    cr = rj
    return wp.vec4(float(model), float(overlap), float(outline), dsum)


@wp.func
def col_outline(quads: wp.array4d(dtype=wp.vec2), quad_x: wp.array3d(dtype=wp.vec2),
                dist: wp.array3d(dtype=float), p: int, c: int, u: int, height: int) -> wp.vec2:
    """(outline pixels, summed distance) of column u: the first and last pixel of every vertical run
    of model pixels, so horizontal parts of the model's outline (a raised arm, the head, the feet)
    are sampled too. Same spans as the rows with x and y exchanged."""
    spans, n = line_spans(quads, quad_x, p, c, float(u), 0, height)
    outline = int(0)
    dsum = float(0.0)
    if n > 0:
        cl = spans[0] // 65536
        cr = spans[0] - cl * 65536
        for j in range(1, n + 1):
            merge = False
            lj = int(0)
            rj = int(0)
            if j < n:
                lj = spans[j] // 65536
                rj = spans[j] - lj * 65536
                if lj <= cr + 1:
                    merge = True
            if merge:
                cr = wp.max(cr, rj)
            else:
                dsum += dist[c, cl, u]
                outline += 1
                if cr != cl:
                    dsum += dist[c, cr, u]
                    outline += 1
                if j < n:
                    cl = lj
                    cr = rj
    return wp.vec2(float(outline), dsum)


@wp.func
def camera_fitness(model: float, overlap: float, outline: float, dsum: float, area: float,
                   w1: float, w2: float) -> float:
    f1 = float(0.0)
    if model > 0.0 and area > 0.0:
        f1 = 0.5 * (overlap / model) + 0.5 * (overlap / area)
    f2 = float(0.0)
    if outline > 0.0:
        f2 = wp.max(1.0 - dsum / outline, 0.0)
    return 1.0 - wp.pow(f1, w1) * wp.pow(f2, w2)


# Inner edges: a cone's side in front of another cone (an arm across the torso, a leg before the
# other) is an edge of the image that the outline of the union of the cones does not show.
INNER_T0 = wp.constant(0.1)       # samples on t in [0.1, 0.9] of each side (not at the joints)
INNER_MARGIN = wp.constant(0.05)  # m: a cone is in front of another when its axis is this much nearer


@wp.func
def inside_quad(quads: wp.array4d(dtype=wp.vec2), p: int, c: int, j: int, pt: wp.vec2) -> int:
    """1 when pt lies in the convex trapezoid j (either winding; on an edge counts as inside)."""
    pos = int(0)
    neg = int(0)
    for k in range(4):
        a = quads[p, c, j, k]
        b = quads[p, c, j, (k + 1) % 4]
        cr = (b[0] - a[0]) * (pt[1] - a[1]) - (b[1] - a[1]) * (pt[0] - a[0])
        if cr > 0.0:
            pos = 1
        elif cr < 0.0:
            neg = 1
    inside = int(1)
    if pos == 1 and neg == 1:
        inside = 0
    return inside


@wp.func
def axis_depth(quads: wp.array4d(dtype=wp.vec2), quad_z: wp.array3d(dtype=wp.vec2), p: int, c: int,
               j: int, pt: wp.vec2) -> float:
    """Depth of cone j's axis at the image point pt: pt projected on the axis's image A-B (clamped)."""
    a = 0.5 * (quads[p, c, j, 0] + quads[p, c, j, 1])
    b = 0.5 * (quads[p, c, j, 2] + quads[p, c, j, 3])
    d = b - a
    l2 = wp.dot(d, d)
    t = float(0.5)
    if l2 > 0.0:
        t = wp.clamp(wp.dot(pt - a, d) / l2, 0.0, 1.0)
    z = quad_z[p, c, j]
    return z[0] + t * (z[1] - z[0])


@wp.func
def side_t(k: int, n: int) -> float:
    """Axis parameter of sample k of n along a cone: t in [INNER_T0, 1 - INNER_T0] from A to B."""
    return INNER_T0 + (1.0 - 2.0 * INNER_T0) * (float(k) + 0.5) / float(n)


@wp.func
def cover(quads: wp.array4d(dtype=wp.vec2), quad_y: wp.array3d(dtype=wp.vec2), quad_z: wp.array3d(dtype=wp.vec2),
          p: int, c: int, s: int, t: float, pt: wp.vec2) -> wp.vec2i:
    """(front, hidden) of the point ``pt`` of cone s at axis parameter t: it lies on another cone
    whose axis is over INNER_MARGIN farther from the camera there; another cone whose axis is that
    much nearer covers it. Numpy reference: trackerd.track.geometry._cover."""
    zs = quad_z[p, c, s]
    z = zs[0] + t * (zs[1] - zs[0])
    front = int(0)
    hidden = int(0)
    for j in range(NSEG):
        ej = quad_y[p, c, j]
        if j != s and ej[0] <= ej[1] and pt[1] >= ej[0] and pt[1] <= ej[1]:
            if inside_quad(quads, p, c, j, pt) == 1:
                zj = axis_depth(quads, quad_z, p, c, j, pt)
                if z < zj - INNER_MARGIN:
                    front = 1
                elif zj < z - INNER_MARGIN:
                    hidden = 1
    return wp.vec2i(front, hidden)


@wp.func
def inner_sample(quads: wp.array4d(dtype=wp.vec2), quad_y: wp.array3d(dtype=wp.vec2),
                 quad_z: wp.array3d(dtype=wp.vec2), dist: wp.array3d(dtype=float), p: int, c: int,
                 i: int, samples: int, cone_mask: int) -> wp.vec2:
    """(1, distance) when inner-edge sample i of this (particle, camera) counts, else (0, 0).

    Sample i is point k of side h (A+ B+ or A- B-) of cone s, i = (s * 2 + h) * samples + k. It counts
    when its pixel is in the image, it lies on another cone that it is in front of, and no cone in
    front of it covers it."""
    per = 2 * samples
    s = i // per
    h = (i - s * per) // samples
    k = i - s * per - h * samples
    out = wp.vec2(0.0, 0.0)
    ey = quad_y[p, c, s]
    if ((cone_mask >> s) & 1) != 0 and ey[0] <= ey[1]:
        t = side_t(k, samples)
        a = quads[p, c, s, 0]
        b = quads[p, c, s, 3]
        if h == 1:
            a = quads[p, c, s, 1]
            b = quads[p, c, s, 2]
        pt = a + t * (b - a)
        u = int(wp.floor(pt[0] + 0.5))
        v = int(wp.floor(pt[1] + 0.5))
        if u >= 0 and v >= 0 and u < dist.shape[2] and v < dist.shape[1]:
            fh = cover(quads, quad_y, quad_z, p, c, s, t, pt)
            if fh[0] == 1 and fh[1] == 0:
                out = wp.vec2(1.0, dist[c, v, u])
    return out


@wp.func
def camera_counts(quads: wp.array4d(dtype=wp.vec2), quad_y: wp.array3d(dtype=wp.vec2),
                  quad_x: wp.array3d(dtype=wp.vec2), pref: wp.array3d(dtype=wp.int32),
                  quad_z: wp.array3d(dtype=wp.vec2), dist: wp.array3d(dtype=float),
                  inner: int, inner_mask: int, p: int, c: int, sub: int, lanes: int) -> wp.vec4:
    """This thread's share (rows sub, sub + lanes, ...) of (model, overlap, outline, distance sum)."""
    height = dist.shape[1]
    width = dist.shape[2]
    rows = model_extent(quad_y, p, c, height)
    model = int(0)
    overlap = int(0)
    outline = int(0)
    dsum = float(0.0)
    for v in range(rows[0] + sub, rows[1] + 1, lanes):
        r = raster_row(quads, quad_y, pref, dist, p, c, v, width)
        model += int(r[0])
        overlap += int(r[1])
        outline += int(r[2])
        dsum += r[3]
    cols = model_extent(quad_x, p, c, width)
    for u in range(cols[0] + sub, cols[1] + 1, lanes):
        q = col_outline(quads, quad_x, dist, p, c, u, height)
        outline += int(q[0])
        dsum += q[1]
    if inner > 0:
        for i in range(sub, NSEG * 2 * inner, lanes):
            e = inner_sample(quads, quad_y, quad_z, dist, p, c, i, inner, inner_mask)
            outline += int(e[0])
            dsum += e[1]
    # counts are < 2^24, so they are exact as floats: one vector reduction serves all four sums
    return wp.vec4(float(model), float(overlap), float(outline), dsum)


@wp.kernel
def rasterize_fitness(quads: wp.array4d(dtype=wp.vec2), quad_y: wp.array3d(dtype=wp.vec2),
                      quad_x: wp.array3d(dtype=wp.vec2), quad_z: wp.array3d(dtype=wp.vec2),
                      pref: wp.array3d(dtype=wp.int32), dist: wp.array3d(dtype=float),
                      sil_area: wp.array(dtype=wp.int32), w1: float, w2: float,
                      inner: int, inner_mask: int,
                      counts: wp.array3d(dtype=wp.int32), cam_fit: wp.array2d(dtype=float),
                      cam_iou: wp.array2d(dtype=float)):
    """A block per (particle, camera) (launch_tiled, dim [P, C]): its threads stride over the model's
    rows, then its columns for the outline samples of the edge term, then the inner-edge samples."""
    p, c, lane = wp.tid()
    lanes = wp.block_dim()
    acc = camera_counts(quads, quad_y, quad_x, pref, quad_z, dist, inner, inner_mask, p, c, lane, lanes)
    total = wp.tile_sum(wp.tile(acc, preserve_type=True))
    if lane == 0:
        t = total[0]
        m = int(t[0])
        o = int(t[1])
        e = int(t[2])
        area = sil_area[c]
        counts[p, c, 0] = m
        counts[p, c, 1] = o
        counts[p, c, 2] = e
        cam_fit[p, c] = camera_fitness(float(m), float(o), float(e), t[3], float(area), w1, w2)
        union = m + area - o
        iou = float(0.0)
        if union > 0:
            iou = float(o) / float(union)
        cam_iou[p, c] = iou


# Appearance term (optional, tracker.advanced.appearance > 0): each sampled cone (models[s][3] > 0) is
# sampled on a grid inside its trapezoid, ``along`` points on the axis parameter t in [0.1, 0.9]
# times three across it. A sample the camera sees (in the image, no cone whose axis is over
# INNER_MARGIN nearer covers it) on the silhouette scores exp(-|chromaticity - colour|^2 / tau^2)
# with the cone's colour; one it does not see, or one off the silhouette, APPEAR_HIDDEN: the colour
# judges only the person's pixels, so a wall of the cone's colour (skin against a pink wall) does
# not pull the cone off the person, where the silhouette terms alone judge it. f3 is their mean (a
# stage that samples no cone: no change) and the camera's fitness becomes 1 - f1^w1 f2^w2 f3^w3. A
# cone shown over pixels of another colour scores low, and so does a cone that hides another where
# the image shows that one's colour. Numpy reference: trackerd.track.reference.appearance_score.
APPEAR_EPS = wp.constant(10.0)
APPEAR_HIDDEN = wp.constant(0.5)


@wp.func
def appearance_score(b: float, g: float, r: float, m: wp.vec4, tau: float) -> float:
    tot = b + g + r + APPEAR_EPS
    d = wp.vec3(b / tot - m[0], g / tot - m[1], r / tot - m[2])
    return wp.exp(-wp.dot(d, d) / (tau * tau))


@wp.func
def model_sample(quads: wp.array4d(dtype=wp.vec2), quad_y: wp.array3d(dtype=wp.vec2),
                 quad_z: wp.array3d(dtype=wp.vec2), image: wp.array4d(dtype=wp.uint8),
                 sil: wp.array3d(dtype=wp.uint8), models: wp.array(dtype=wp.vec4), p: int, c: int, i: int,
                 along: int, tau: float) -> wp.vec2:
    """(1, score) for sample i = (s * along + k) * 3 + j of a sampled cone s (score APPEAR_HIDDEN
    where the camera does not see it or it is off the silhouette), (0, 0) for a cone not sampled."""
    per = along * 3
    s = i // per
    k = (i - s * per) // 3
    j = i - s * per - k * 3
    out = wp.vec2(0.0, 0.0)
    m = models[s]
    if m[3] > 0.0:
        out = wp.vec2(1.0, APPEAR_HIDDEN)
        ey = quad_y[p, c, s]
        if ey[0] <= ey[1]:
            t = side_t(k, along)
            w = 0.5 * float(j - 1)
            q0 = quads[p, c, s, 0]
            q1 = quads[p, c, s, 1]
            q2 = quads[p, c, s, 2]
            q3 = quads[p, c, s, 3]
            plus = q0 + t * (q3 - q0)
            minus = q1 + t * (q2 - q1)
            pt = 0.5 * (1.0 + w) * plus + 0.5 * (1.0 - w) * minus
            u = int(wp.floor(pt[0] + 0.5))
            v = int(wp.floor(pt[1] + 0.5))
            if u >= 0 and v >= 0 and u < image.shape[2] and v < image.shape[1]:
                if cover(quads, quad_y, quad_z, p, c, s, t, pt)[1] == 0:
                    if sil[c, v, u] != wp.uint8(0):
                        out = wp.vec2(1.0, appearance_score(float(image[c, v, u, 0]), float(image[c, v, u, 1]),
                                                            float(image[c, v, u, 2]), m, tau))
    return out


@wp.kernel
def appearance_fitness(quads: wp.array4d(dtype=wp.vec2), quad_y: wp.array3d(dtype=wp.vec2),
                       quad_z: wp.array3d(dtype=wp.vec2), image: wp.array4d(dtype=wp.uint8),
                       sil: wp.array3d(dtype=wp.uint8), models: wp.array(dtype=wp.vec4), along: int, tau: float,
                       w3: float, cam_fit: wp.array2d(dtype=float)):
    """A block per (particle, camera) (launch_tiled, dim [P, C]): its threads take the samples in
    turn, a tile sum reduces them, and thread 0 folds f3^w3 into the camera's fitness (run after
    rasterize_fitness; a stage that samples no cone leaves it as it is)."""
    p, c, lane = wp.tid()
    acc = wp.vec2(0.0, 0.0)
    for i in range(lane, NSEG * along * 3, wp.block_dim()):
        acc += model_sample(quads, quad_y, quad_z, image, sil, models, p, c, i, along, tau)
    total = wp.tile_sum(wp.tile(acc, preserve_type=True))
    if lane == 0:
        t = total[0]
        if t[0] > 0.0:
            cam_fit[p, c] = 1.0 - (1.0 - cam_fit[p, c]) * wp.pow(t[1] / t[0], w3)
