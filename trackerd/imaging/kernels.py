"""Image processing as Warp kernels: the device path of trackerd.imaging.processing.

Every kernel works on all cameras of a frame set at once (a leading camera axis), so one launch
covers the frame set. Layouts (C cameras, H x W tracking resolution, Hc x Wc input capacity):

  frames     uint8   (C, Hc, Wc, 3)   decoded BGR frames; camera c uses the top-left in_size[c]
  in_size    vec2i   (C,)             (width, height) of each camera's frame in ``frames``
  small      uint8   (C, H, W, 3)     the frame at tracking resolution (the appearance term's image)
  gray       uint8   (C, H, W)        its grey levels (Canny)
  plate      uint8   (C, H, W, 3)     the background plate at tracking resolution
  energy     float32 (C, H, W)        E.E of the plate (floored at 100, as the host path)
  masks      uint8   (C, H, W)        0/1 masks (foreground, silhouette, edges, ...)
  labels     int32   (C, H * W)       union-find parents (pixel index y * W + x; -1: not in the set)
  dist       float32 (C, H, W)        normalised edge distance in [0, 1]

The steps and how they match the host path (OpenCV):

* resize: ``INTER_AREA`` when shrinking both axes (integer factors: the block mean rounded as
  OpenCV rounds, bit for bit; other factors: OpenCV's fractional cell weights), bilinear with pixel
  centres aligned when enlarging (OpenCV's fixed-point rounding is not reproduced: +-1 grey level);
  grey levels by OpenCV's fixed-point BGR2GRAY weights (bit for bit);
* plate difference and the Horprasert shadow test in float32, the same operations as the host's;
  the floor test (trackerd.imaging.floor) over the same index maps, bit for bit;
* morphology with the host's elliptical structuring elements (outside the image is ignored);
* connected components by union-find (Playne and Hawick 2018: lock-free unions with atomic_min,
  then path compression; each pixel starts out pointing at the first pixel of its row run, so only
  the unions with the row above remain) with the host's selection rule (largest first, ``keep_fraction`` of the
  largest, ``min_component_area``, at most ``max_components``; equal areas in raster order of
  their first pixel; then the components near the largest one, ``near_fraction``); hole filling by union-find over the background inside the silhouette's
  bounding box (a region touching the box's edge is outside);
* Canny: 3x3 Sobel with replicated borders, L1 magnitude, OpenCV's integer non-maximum suppression,
  hysteresis as union-find over the candidates (a component with a strong pixel is edge);
* the distance map: the exact Euclidean distance to the nearest edge pixel, by two separable passes
  truncated at R = ceil(distance_max) (column distances capped at R + 1, then the minimum of
  dx^2 + g^2 over |dx| <= R), divided by ``distance_max`` and clipped to 1 as the host clips. The
  host's ``cv2.distanceTransform`` mask 3 is a chamfer approximation (up to 4.5 % short along
  the axes); this is the exact transform (``DIST_MASK_PRECISE``'s values).

Host orchestration (buffers, launch order, streams) is trackerd.imaging.device.
"""
from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

NONE = wp.constant(-1)
KEY_NONE = wp.constant(wp.uint64(0))
IDX_MASK = wp.constant(wp.uint64(0x7FFFFFFF))


# --------------------------------------------------------------------------- resize + grey

@wp.func
def _area_weight(d: int, scale: float, n: int, s: int) -> float:
    """OpenCV's INTER_AREA weight of source index s (0..n-1) in destination cell d (non-integer scale)."""
    fs1 = float(d) * scale
    fs2 = fs1 + scale
    s1 = int(wp.ceil(fs1))
    s2 = int(wp.floor(fs2))
    s2 = wp.min(s2, n - 1)
    s1 = wp.min(s1, s2)
    cell = wp.min(scale, float(n) - fs1)
    w = float(0.0)
    if s >= s1 and s < s2:
        w = 1.0 / cell
    elif s == s1 - 1 and float(s1) - fs1 > 1.0e-3:
        w = (float(s1) - fs1) / cell
    elif s == s2 and fs2 - float(s2) > 1.0e-3:
        w = wp.min(wp.min(fs2 - float(s2), 1.0), cell) / cell
    return w


@wp.func
def _gray(b: int, g: int, r: int) -> wp.uint8:
    # cv2.COLOR_BGR2GRAY for 8-bit images: fixed point with 14 fractional bits
    return wp.uint8((b * 1868 + g * 9617 + r * 4899 + 8192) >> 14)


@wp.kernel
def resize_frames(frames: wp.array4d(dtype=wp.uint8), in_size: wp.array(dtype=wp.vec2i),
                  small: wp.array4d(dtype=wp.uint8), gray: wp.array3d(dtype=wp.uint8)):
    """One thread per output pixel: the frame at tracking resolution (see the module docstring) and
    its grey level."""
    c, y, x = wp.tid()
    H = small.shape[1]
    W = small.shape[2]
    iw = in_size[c][0]
    ih = in_size[c][1]
    acc = wp.vec3(0.0, 0.0, 0.0)
    out = wp.vec3i(0, 0, 0)
    if iw == W and ih == H:
        out = wp.vec3i(int(frames[c, y, x, 0]), int(frames[c, y, x, 1]), int(frames[c, y, x, 2]))
    elif W <= iw and H <= ih:
        fx = iw // W
        fy = ih // H
        if fx * W == iw and fy * H == ih:
            # integer factors: OpenCV's resizeAreaFast (an int sum; 2x2 rounds half up, else sum * (1/area)
            # rounded to nearest even)
            si = wp.vec3i(0, 0, 0)
            for j in range(fy):
                for i in range(fx):
                    sy = y * fy + j
                    sx = x * fx + i
                    si += wp.vec3i(int(frames[c, sy, sx, 0]), int(frames[c, sy, sx, 1]), int(frames[c, sy, sx, 2]))
            area = fx * fy
            if area == 4:
                out = wp.vec3i((si[0] + 2) >> 2, (si[1] + 2) >> 2, (si[2] + 2) >> 2)
            else:
                inv = 1.0 / float(area)
                out = wp.vec3i(int(wp.rint(float(si[0]) * inv)), int(wp.rint(float(si[1]) * inv)),
                               int(wp.rint(float(si[2]) * inv)))
        else:
            sxs = float(iw) / float(W)
            sys = float(ih) / float(H)
            ya = int(wp.floor(float(y) * sys))
            yb = wp.min(int(wp.ceil(float(y + 1) * sys)), ih)
            xa = int(wp.floor(float(x) * sxs))
            xb = wp.min(int(wp.ceil(float(x + 1) * sxs)), iw)
            for sy in range(ya, yb):
                wy = _area_weight(y, sys, ih, sy)
                if wy > 0.0:
                    row = wp.vec3(0.0, 0.0, 0.0)
                    for sx in range(xa, xb):
                        wx = _area_weight(x, sxs, iw, sx)
                        if wx > 0.0:
                            row += wx * wp.vec3(float(frames[c, sy, sx, 0]), float(frames[c, sy, sx, 1]),
                                                float(frames[c, sy, sx, 2]))
                    acc += wy * row
            out = wp.vec3i(int(wp.rint(acc[0])), int(wp.rint(acc[1])), int(wp.rint(acc[2])))
    else:
        # bilinear, pixel centres aligned, clamped at the border (cv2.INTER_LINEAR's geometry)
        bx = (float(x) + 0.5) * float(iw) / float(W) - 0.5
        by = (float(y) + 0.5) * float(ih) / float(H) - 0.5
        lx = int(wp.floor(bx))
        ly = int(wp.floor(by))
        ax = bx - float(lx)
        ay = by - float(ly)
        if lx < 0:
            lx = 0
            ax = 0.0
        if ly < 0:
            ly = 0
            ay = 0.0
        if lx >= iw - 1:
            lx = iw - 1
            ax = 0.0
        if ly >= ih - 1:
            ly = ih - 1
            ay = 0.0
        hx = wp.min(lx + 1, iw - 1)
        hy = wp.min(ly + 1, ih - 1)
        for k in range(3):
            v00 = float(frames[c, ly, lx, k])
            v01 = float(frames[c, ly, hx, k])
            v10 = float(frames[c, hy, lx, k])
            v11 = float(frames[c, hy, hx, k])
            acc[k] = (1.0 - ay) * ((1.0 - ax) * v00 + ax * v01) + ay * ((1.0 - ax) * v10 + ax * v11)
        out = wp.vec3i(int(wp.rint(acc[0])), int(wp.rint(acc[1])), int(wp.rint(acc[2])))
    for k in range(3):
        small[c, y, x, k] = wp.uint8(wp.clamp(out[k], 0, 255))
    gray[c, y, x] = _gray(wp.clamp(out[0], 0, 255), wp.clamp(out[1], 0, 255), wp.clamp(out[2], 0, 255))


# --------------------------------------------------------------------------- segmentation

@wp.kernel
def plate_foreground(small: wp.array4d(dtype=wp.uint8), plate: wp.array4d(dtype=wp.uint8),
                     energy: wp.array3d(dtype=float), threshold: float, shadows: int,
                     alpha_min: float, alpha_max: float, chroma2_max: float,
                     fg: wp.array3d(dtype=wp.uint8), code: wp.array3d(dtype=wp.uint8)):
    """Foreground candidates (max over B, G, R of |I - E| > threshold) minus Horprasert shadows
    (alpha_min <= I.E / E.E <= alpha_max and I.I / E.E - alpha^2 <= chroma2_max). ``code``: bit 0
    foreground, bit 1 a candidate removed as shadow, bit 2 quiet (the difference at most half the
    threshold): the floor test's inputs."""
    c, y, x = wp.tid()
    d = int(0)
    ie = float(0.0)
    ii = float(0.0)
    for k in range(3):
        i = int(small[c, y, x, k])
        e = int(plate[c, y, x, k])
        d = wp.max(d, wp.abs(i - e))
        ie += float(i) * float(e)
        ii += float(i) * float(i)
    out = wp.uint8(0)
    bits = int(0)
    if float(d) > threshold:
        out = wp.uint8(1)
        bits = 1
        if shadows != 0:
            ee = energy[c, y, x]
            alpha = ie / ee
            cd2 = ii / ee - alpha * alpha
            if alpha >= alpha_min and alpha <= alpha_max and cd2 <= chroma2_max:
                out = wp.uint8(0)
                bits = 2
    elif float(d) <= 0.5 * threshold:
        bits = 4
    fg[c, y, x] = out
    code[c, y, x] = wp.uint8(bits)


@wp.kernel
def floor_restore(code: wp.array3d(dtype=wp.uint8), index: wp.array3d(dtype=wp.int32),
                  present: wp.array(dtype=wp.int32), rest: wp.array3d(dtype=wp.uint8)):
    """The floor test (trackerd.imaging.floor): rest = 1 where a shadow pixel of camera a is seen by
    a present camera b (index[a, b, pixel], -1: none) as quiet floor, together with its eight
    neighbours inside the image; rest_apply then takes the regions of rest that hold a core."""
    a, y, x = wp.tid()
    rest[a, y, x] = wp.uint8(0)
    if (int(code[a, y, x]) & 2) == 0:
        return
    C = code.shape[0]
    H = code.shape[1]
    W = code.shape[2]
    p = y * W + x
    for b in range(C):
        if b != a and present[b] != 0:
            j = index[a, b, p]
            if j >= 0:
                yb = j // W
                xb = j - yb * W
                lit = int(1)
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        yy = yb + dy
                        xx = xb + dx
                        if yy >= 0 and yy < H and xx >= 0 and xx < W:
                            if (int(code[b, yy, xx]) & 4) == 0:
                                lit = 0
                if lit != 0:
                    rest[a, y, x] = wp.uint8(1)


@wp.kernel
def core_roots(labels: wp.array2d(dtype=wp.int32), core: wp.array3d(dtype=wp.uint8),
               flag: wp.array2d(dtype=wp.int32)):
    """Flag the components (of the restored pixels) that hold a core pixel."""
    c, y, x = wp.tid()
    if core[c, y, x] != wp.uint8(0):
        r = labels[c, y * core.shape[2] + x]
        if r != NONE:
            flag[c, r] = 1


@wp.kernel
def rest_apply(labels: wp.array2d(dtype=wp.int32), flag: wp.array2d(dtype=wp.int32),
               fg: wp.array3d(dtype=wp.uint8)):
    """The foreground gains the restored components that hold a core (trackerd.imaging.floor.with_core)."""
    c, y, x = wp.tid()
    r = labels[c, y * fg.shape[2] + x]
    if r != NONE:
        if flag[c, r] != 0:
            fg[c, y, x] = wp.uint8(1)


@wp.kernel
def morph(src: wp.array3d(dtype=wp.uint8), offsets: wp.array(dtype=wp.vec2i), dilate: int,
          dst: wp.array3d(dtype=wp.uint8)):
    """Erosion (dilate 0: every in-image pixel under the element set) or dilation (any set) of a 0/1
    mask; pixels outside the image are ignored, as OpenCV's default morphology border does."""
    c, y, x = wp.tid()
    H = src.shape[1]
    W = src.shape[2]
    hit = int(0)
    if dilate == 0:
        hit = 1
    for k in range(offsets.shape[0]):
        o = offsets[k]
        u = x + o[0]
        v = y + o[1]
        if u >= 0 and v >= 0 and u < W and v < H:
            s = int(src[c, v, u])
            if dilate != 0:
                hit = wp.max(hit, s)
            else:
                hit = wp.min(hit, s)
    dst[c, y, x] = wp.uint8(hit)


# --------------------------------------------------------------------------- union-find

@wp.func
def uf_find(labels: wp.array2d(dtype=wp.int32), c: int, i: int) -> int:
    r = int(i)
    p = labels[c, r]
    while p != r:
        r = p
        p = labels[c, r]
    return r


@wp.func
def uf_union(labels: wp.array2d(dtype=wp.int32), c: int, a: int, b: int):
    ra = int(a)
    rb = int(b)
    done = int(0)
    while done == 0:
        ra = uf_find(labels, c, ra)
        rb = uf_find(labels, c, rb)
        lo = wp.min(ra, rb)
        hi = wp.max(ra, rb)
        if lo == hi:
            done = 1
        else:
            # hang the larger root under the smaller one, unless another thread moved it meanwhile:
            # then go on from where it points now
            old = wp.atomic_min(labels, c, hi, lo)
            if old == hi:
                done = 1
            else:
                ra = lo
                rb = old


@wp.func
def in_box(box: wp.array2d(dtype=wp.int32), c: int, x: int, y: int) -> int:
    # box[c] = (x0, y0, x1, y1) inclusive; an empty box has x0 > x1
    r = int(0)
    if x >= box[c, 0] and x <= box[c, 2] and y >= box[c, 1] and y <= box[c, 3]:
        r = 1
    return r


@wp.func
def is_member(mask: wp.array3d(dtype=wp.uint8), want: int, box: wp.array2d(dtype=wp.int32), c: int, x: int,
              y: int) -> int:
    m = int(mask[c, y, x])
    r = int(0)
    if want == 2:
        if m != 0:
            r = 1
    elif m == want:
        r = 1
    if r != 0 and in_box(box, c, x, y) == 0:
        r = 0
    return r


@wp.kernel
def uf_init(mask: wp.array3d(dtype=wp.uint8), want: int, box: wp.array2d(dtype=wp.int32),
            labels: wp.array2d(dtype=wp.int32), area: wp.array2d(dtype=wp.int32),
            flag: wp.array2d(dtype=wp.int32)):
    """The set: pixels whose mask value is ``want`` (0 or 1; 2: any non-zero) inside box[c]. Each
    member's parent is the first pixel of its horizontal run (so the runs are joined from the start
    and the unions' trees stay shallow). Clears the per-root area and flag arrays."""
    c, y, x = wp.tid()
    W = mask.shape[2]
    i = y * W + x
    lab = NONE
    if is_member(mask, want, box, c, x, y) != 0:
        s = x
        while s > 0 and is_member(mask, want, box, c, s - 1, y) != 0:
            s -= 1
        lab = y * W + s
    labels[c, i] = lab
    area[c, i] = 0
    flag[c, i] = 0


@wp.kernel
def uf_merge(labels: wp.array2d(dtype=wp.int32), height: int, width: int, conn8: int):
    """Unite every member with its members in the row above (up; with conn8 also up-left and
    up-right); members of one row run share their parent already (uf_init)."""
    c, y, x = wp.tid()
    i = y * width + x
    if labels[c, i] == NONE or y == 0:
        return
    j = i - width
    if labels[c, j] != NONE:
        uf_union(labels, c, i, j)
    if conn8 != 0:
        if x > 0 and labels[c, j - 1] != NONE:
            uf_union(labels, c, i, j - 1)
        if x + 1 < width and labels[c, j + 1] != NONE:
            uf_union(labels, c, i, j + 1)


@wp.kernel
def uf_compress(labels: wp.array2d(dtype=wp.int32), with_area: int, area: wp.array2d(dtype=wp.int32)):
    """Each member points at its root (the component's first pixel in raster order); with_area 1:
    the roots' areas too."""
    c, i = wp.tid()
    if labels[c, i] != NONE:
        r = uf_find(labels, c, i)
        labels[c, i] = r
        if with_area != 0:
            wp.atomic_add(area, c, r, 1)


# --------------------------------------------------------------------------- component selection

@wp.kernel
def reset_cameras(box: wp.array2d(dtype=wp.int32), width: int, height: int,
                  largest: wp.array(dtype=wp.uint64), best: wp.array(dtype=wp.uint64),
                  count: wp.array(dtype=wp.int32), fg_count: wp.array(dtype=wp.int32),
                  nbox: wp.array2d(dtype=wp.int32)):
    """Per camera: empty bounding boxes (grown by atomics), no component keys, zero counts."""
    c = wp.tid()
    box[c, 0] = width
    box[c, 1] = height
    box[c, 2] = -1
    box[c, 3] = -1
    nbox[c, 0] = width
    nbox[c, 1] = height
    nbox[c, 2] = -1
    nbox[c, 3] = -1
    largest[c] = KEY_NONE
    best[c] = KEY_NONE
    count[c] = 0
    fg_count[c] = 0


@wp.func
def comp_key(area: int, root: int) -> wp.uint64:
    # larger area first; equal areas: the smaller root (earlier in raster order) first
    return (wp.uint64(area) << wp.uint64(32)) | (IDX_MASK - wp.uint64(root))


@wp.func
def key_root(k: wp.uint64) -> int:
    return int(IDX_MASK - (k & IDX_MASK))


@wp.func
def key_area(k: wp.uint64) -> int:
    return int(k >> wp.uint64(32))


@wp.kernel
def comp_largest(labels: wp.array2d(dtype=wp.int32), area: wp.array2d(dtype=wp.int32),
                 largest: wp.array(dtype=wp.uint64)):
    c, i = wp.tid()
    if labels[c, i] == i:
        wp.atomic_max(largest, c, comp_key(area[c, i], i))


@wp.func
def comp_passes(a: int, largest: wp.uint64, min_area: int, keep_fraction: wp.float64) -> int:
    r = int(0)
    if a >= min_area and wp.float64(a) >= keep_fraction * wp.float64(key_area(largest)):
        r = 1
    return r


@wp.kernel
def comp_keep_all(labels: wp.array2d(dtype=wp.int32), area: wp.array2d(dtype=wp.int32),
                  largest: wp.array(dtype=wp.uint64), min_area: int, keep_fraction: wp.float64,
                  flag: wp.array2d(dtype=wp.int32)):
    """max_components 0: every component that passes the area tests is kept (flag[root] = 1)."""
    c, i = wp.tid()
    if labels[c, i] == i and largest[c] != KEY_NONE:
        if comp_passes(area[c, i], largest[c], min_area, keep_fraction) != 0:
            flag[c, i] = 1


@wp.kernel
def comp_round(labels: wp.array2d(dtype=wp.int32), area: wp.array2d(dtype=wp.int32),
               largest: wp.array(dtype=wp.uint64), min_area: int, keep_fraction: wp.float64,
               flag: wp.array2d(dtype=wp.int32), best: wp.array(dtype=wp.uint64)):
    """One selection round: the largest component that passes the area tests and is not kept yet."""
    c, i = wp.tid()
    if labels[c, i] == i and flag[c, i] == 0 and largest[c] != KEY_NONE:
        a = area[c, i]
        if comp_passes(a, largest[c], min_area, keep_fraction) != 0:
            wp.atomic_max(best, c, comp_key(a, i))


@wp.kernel
def comp_mark(best: wp.array(dtype=wp.uint64), flag: wp.array2d(dtype=wp.int32)):
    c = wp.tid()
    k = best[c]
    if k != KEY_NONE:
        flag[c, key_root(k)] = 1
    best[c] = KEY_NONE


@wp.kernel
def comp_largest_box(labels: wp.array2d(dtype=wp.int32), largest: wp.array(dtype=wp.uint64), width: int,
                     nbox: wp.array2d(dtype=wp.int32)):
    """The bounding box (x0, y0, x1, y1 inclusive) of each camera's largest component."""
    c, i = wp.tid()
    k = largest[c]
    if k != KEY_NONE:
        if labels[c, i] == key_root(k):
            y = i // width
            x = i - y * width
            wp.atomic_min(nbox, c, 0, x)
            wp.atomic_min(nbox, c, 1, y)
            wp.atomic_max(nbox, c, 2, x)
            wp.atomic_max(nbox, c, 3, y)


@wp.kernel
def comp_near(labels: wp.array2d(dtype=wp.int32), area: wp.array2d(dtype=wp.int32),
              nbox: wp.array2d(dtype=wp.int32), width: int, near: wp.float64, min_area: int,
              flag: wp.array2d(dtype=wp.int32)):
    """near_fraction: every component of at least min_area pixels with a pixel inside the largest
    one's box grown by ``near`` of its height is kept too."""
    c, i = wp.tid()
    r = labels[c, i]
    if r == NONE or nbox[c, 2] < nbox[c, 0]:
        return
    if area[c, r] < min_area:
        return
    g = int(near * wp.float64(nbox[c, 3] - nbox[c, 1] + 1))
    y = i // width
    x = i - y * width
    if x >= nbox[c, 0] - g and x <= nbox[c, 2] + g and y >= nbox[c, 1] - g and y <= nbox[c, 3] + g:
        flag[c, r] = 1


@wp.kernel
def comp_apply(labels: wp.array2d(dtype=wp.int32), flag: wp.array2d(dtype=wp.int32),
               sil: wp.array3d(dtype=wp.uint8), box: wp.array2d(dtype=wp.int32),
               count: wp.array(dtype=wp.int32)):
    """The silhouette: members of kept components; grows its bounding box and counts its pixels."""
    c, y, x = wp.tid()
    W = sil.shape[2]
    i = y * W + x
    r = labels[c, i]
    s = wp.uint8(0)
    if r != NONE:
        if flag[c, r] != 0:
            s = wp.uint8(1)
    sil[c, y, x] = s
    if s != wp.uint8(0):
        wp.atomic_min(box, c, 0, x)
        wp.atomic_min(box, c, 1, y)
        wp.atomic_max(box, c, 2, x)
        wp.atomic_max(box, c, 3, y)
        wp.atomic_add(count, c, 1)


@wp.kernel
def hole_flags(labels: wp.array2d(dtype=wp.int32), box: wp.array2d(dtype=wp.int32), width: int,
               flag: wp.array2d(dtype=wp.int32)):
    """A background region with a pixel on the bounding box's edge is outside (flag[root] = 1)."""
    c, y, x = wp.tid()
    i = y * width + x
    r = labels[c, i]
    if r != NONE:
        if x == box[c, 0] or x == box[c, 2] or y == box[c, 1] or y == box[c, 3]:
            flag[c, r] = 1


@wp.kernel
def hole_fill(labels: wp.array2d(dtype=wp.int32), area: wp.array2d(dtype=wp.int32),
              flag: wp.array2d(dtype=wp.int32), count: wp.array(dtype=wp.int32),
              max_fraction: wp.float64, sil: wp.array3d(dtype=wp.uint8)):
    """Fill enclosed background regions of at most max_fraction of the silhouette's area."""
    c, y, x = wp.tid()
    W = sil.shape[2]
    i = y * W + x
    r = labels[c, i]
    if r != NONE:
        if flag[c, r] == 0 and wp.float64(area[c, r]) <= max_fraction * wp.float64(count[c]):
            sil[c, y, x] = wp.uint8(1)


@wp.kernel
def count_mask(mask: wp.array3d(dtype=wp.uint8), count: wp.array(dtype=wp.int32)):
    c, y, x = wp.tid()
    if mask[c, y, x] != wp.uint8(0):
        wp.atomic_add(count, c, 1)


# --------------------------------------------------------------------------- edges

@wp.kernel
def boundary(sil: wp.array3d(dtype=wp.uint8), edges: wp.array3d(dtype=wp.uint8)):
    """Silhouette pixels with a background 4-neighbour (outside the image counts as background)."""
    c, y, x = wp.tid()
    H = sil.shape[1]
    W = sil.shape[2]
    e = wp.uint8(0)
    if sil[c, y, x] != wp.uint8(0):
        if x == 0 or y == 0 or x == W - 1 or y == H - 1:
            e = wp.uint8(1)
        elif sil[c, y, x - 1] == wp.uint8(0) or sil[c, y, x + 1] == wp.uint8(0) or \
                sil[c, y - 1, x] == wp.uint8(0) or sil[c, y + 1, x] == wp.uint8(0):
            e = wp.uint8(1)
    edges[c, y, x] = e


@wp.func
def _g(gray: wp.array3d(dtype=wp.uint8), c: int, y: int, x: int) -> int:
    # BORDER_REPLICATE
    H = gray.shape[1]
    W = gray.shape[2]
    return int(gray[c, wp.clamp(y, 0, H - 1), wp.clamp(x, 0, W - 1)])


@wp.kernel
def sobel(gray: wp.array3d(dtype=wp.uint8), grad: wp.array3d(dtype=wp.vec3i)):
    """3x3 Sobel (replicated border): (dx, dy, |dx| + |dy|) per pixel."""
    c, y, x = wp.tid()
    a = _g(gray, c, y - 1, x - 1)
    b = _g(gray, c, y - 1, x)
    d = _g(gray, c, y - 1, x + 1)
    e = _g(gray, c, y, x - 1)
    f = _g(gray, c, y, x + 1)
    g = _g(gray, c, y + 1, x - 1)
    h = _g(gray, c, y + 1, x)
    k = _g(gray, c, y + 1, x + 1)
    dx = (d + 2 * f + k) - (a + 2 * e + g)
    dy = (g + 2 * h + k) - (a + 2 * b + d)
    grad[c, y, x] = wp.vec3i(dx, dy, wp.abs(dx) + wp.abs(dy))


@wp.func
def _mag(grad: wp.array3d(dtype=wp.vec3i), c: int, y: int, x: int) -> int:
    r = int(0)
    if y >= 0 and x >= 0 and y < grad.shape[1] and x < grad.shape[2]:
        r = grad[c, y, x][2]
    return r


TG22 = wp.constant(13573)      # int(tan(22.5 deg) * 2^15 + 0.5), OpenCV's CANNY_SHIFT 15


@wp.kernel
def canny_nms(grad: wp.array3d(dtype=wp.vec3i), low: int, high: int, cand: wp.array3d(dtype=wp.uint8)):
    """OpenCV's non-maximum suppression: 0 not an edge, 1 a weak candidate (magnitude > low), 2 strong
    (> high)."""
    c, y, x = wp.tid()
    q = grad[c, y, x]
    m = q[2]
    out = wp.uint8(0)
    if m > low:
        xs = q[0]
        ys = q[1]
        ax = wp.abs(xs)
        ay = wp.abs(ys) << 15
        tg22x = ax * TG22
        keep = int(0)
        if ay < tg22x:
            if m > _mag(grad, c, y, x - 1) and m >= _mag(grad, c, y, x + 1):
                keep = 1
        else:
            tg67x = tg22x + (ax << 16)
            if ay > tg67x:
                if m > _mag(grad, c, y - 1, x) and m >= _mag(grad, c, y + 1, x):
                    keep = 1
            else:
                s = int(1)
                if (xs < 0) != (ys < 0):
                    s = -1
                if m > _mag(grad, c, y - 1, x - s) and m > _mag(grad, c, y + 1, x + s):
                    keep = 1
        if keep != 0:
            out = wp.uint8(1)
            if m > high:
                out = wp.uint8(2)
    cand[c, y, x] = out


@wp.kernel
def strong_roots(labels: wp.array2d(dtype=wp.int32), cand: wp.array3d(dtype=wp.uint8),
                 flag: wp.array2d(dtype=wp.int32)):
    c, y, x = wp.tid()
    W = cand.shape[2]
    i = y * W + x
    if cand[c, y, x] == wp.uint8(2):
        flag[c, labels[c, i]] = 1


@wp.kernel
def combine_edges(labels: wp.array2d(dtype=wp.int32), flag: wp.array2d(dtype=wp.int32),
                  region: wp.array3d(dtype=wp.uint8), with_boundary: int,
                  edges: wp.array3d(dtype=wp.uint8)):
    """Canny edges (candidates whose component has a strong pixel) inside ``region``, or-ed with the
    silhouette boundary already in ``edges`` (with_boundary 1) or alone (0)."""
    c, y, x = wp.tid()
    W = region.shape[2]
    i = y * W + x
    e = int(0)
    if with_boundary != 0:
        e = int(edges[c, y, x])
    r = labels[c, i]
    if r != NONE and region[c, y, x] != wp.uint8(0):
        if flag[c, r] != 0:
            e = 1
    edges[c, y, x] = wp.uint8(e)


# --------------------------------------------------------------------------- distance

@wp.kernel
def edt_columns(edges: wp.array3d(dtype=wp.uint8), reach: int, g: wp.array3d(dtype=wp.int32)):
    """Vertical distance to the nearest edge pixel of the column, capped at reach + 1."""
    c, y, x = wp.tid()
    H = edges.shape[1]
    best = reach + 1
    for d in range(reach + 1):
        if best > reach:
            if (y - d >= 0 and edges[c, y - d, x] != wp.uint8(0)) or \
                    (y + d < H and edges[c, y + d, x] != wp.uint8(0)):
                best = d
    g[c, y, x] = best


@wp.kernel
def edt_rows(g: wp.array3d(dtype=wp.int32), reach: int, inv_max: float,
             dist: wp.array3d(dtype=float)):
    """min over |dx| <= reach of dx^2 + g^2: the squared Euclidean distance to the nearest edge
    wherever it is at most ``reach``; normalised and clipped to [0, 1]."""
    c, y, x = wp.tid()
    W = g.shape[2]
    cap = reach + 1
    best = cap * cap
    for d in range(reach + 1):
        if d * d < best:
            if x - d >= 0:
                gv = g[c, y, x - d]
                best = wp.min(best, d * d + gv * gv)
            if x + d < W:
                gv = g[c, y, x + d]
                best = wp.min(best, d * d + gv * gv)
    dist[c, y, x] = wp.min(wp.sqrt(float(best)) * inv_max, 1.0)


@wp.kernel
def camera_valid(present: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), min_px: int,
                 valid: wp.array(dtype=wp.int32)):
    c = wp.tid()
    v = present[c]
    if min_px > 0 and count[c] < min_px:
        v = 0
    valid[c] = v
