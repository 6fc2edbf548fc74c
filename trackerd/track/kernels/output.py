"""PSO phase 5 (the device observation path): the frame's output and the appearance model, inside
the captured graph, so the steady-state frame needs no host numpy.

After finish_frame (and adapt_spread):

* :func:`take_best` -- the heading kept inside (-pi, pi] (the host tracker's wrap: the wrapped pose
  also becomes both motion-model centres), and the best pose copied to a one-particle state for
  the forward kinematics (project.forward_kinematics_chains gives the output joints) and the
  projection into every camera (project.project_trapezoids);
* :func:`learn_samples`, :func:`sample_ranks`, :func:`learn_models` -- the appearance model's learning and following
  (trackerd.track.appearance.learn and follow, which stay the numpy reference): every cone is
  sampled at the fitness kernel's points inside its projected trapezoid; samples another cone hides,
  outside the image or the silhouette, or in a camera without a valid observation are left out; the
  per-channel median chromaticity of the rest is the cone's colour when at least ``min_samples``
  were kept, and the model moves ``rate`` towards it (a cone seen for the first time takes it).
"""
from __future__ import annotations

import warp as wp

from trackerd.track.kernels.common import NDOF, NSEG, ROOT_YAW
from trackerd.track.kernels.fitness import APPEAR_EPS, cover, side_t

wp.set_module_options({"max_unroll": 1})

PI64 = wp.constant(wp.float64(3.141592653589793))
TWO_PI64 = wp.constant(wp.float64(6.283185307179586))


@wp.kernel
def take_best(out: wp.array(dtype=float), wrap: int, center_prev: wp.array(dtype=float),
              center_prev2: wp.array(dtype=float), state: wp.array2d(dtype=float),
              ok: wp.array(dtype=wp.int32)):
    """One thread. out[ROOT_YAW] wrapped as the host's ``(yaw + pi) % (2 pi) - pi`` (float64) when
    |yaw| > pi; then state[0] = out[:NDOF] and ok[0] = 1 when every DOF is finite."""
    yaw = wp.float64(out[ROOT_YAW])
    if wrap != 0 and wp.isfinite(yaw) and wp.abs(yaw) > PI64:
        r = wp.mod(yaw + PI64, TWO_PI64)
        if r < wp.float64(0.0):
            r = r + TWO_PI64
        out[ROOT_YAW] = float(r - PI64)
        for d in range(NDOF):
            center_prev[d] = out[d]
            center_prev2[d] = out[d]
    finite = int(1)
    for d in range(NDOF):
        v = out[d]
        if not wp.isfinite(v):
            finite = 0
        state[0, d] = v
    ok[0] = finite


@wp.kernel
def clear_samples(counts: wp.array(dtype=wp.int32)):
    counts[wp.tid()] = 0


@wp.kernel
def learn_samples(quads: wp.array4d(dtype=wp.vec2), quad_y: wp.array3d(dtype=wp.vec2),
                  quad_z: wp.array3d(dtype=wp.vec2), image: wp.array4d(dtype=wp.uint8),
                  sil: wp.array3d(dtype=wp.uint8), cam_valid: wp.array(dtype=wp.int32),
                  ok: wp.array(dtype=wp.int32), along: int, counts: wp.array(dtype=wp.int32),
                  samples: wp.array2d(dtype=wp.vec3)):
    """One thread per (camera, cone, sample): the chromaticity of a usable sample is appended to its
    cone's list (the order does not matter: only the median is taken)."""
    c, s, i = wp.tid()
    if ok[0] == 0 or cam_valid[c] == 0:
        return
    ey = quad_y[0, c, s]
    if ey[0] > ey[1]:
        return
    k = i // 3
    j = i - k * 3
    t = side_t(k, along)
    w = 0.5 * float(j - 1)
    q0 = quads[0, c, s, 0]
    q1 = quads[0, c, s, 1]
    q2 = quads[0, c, s, 2]
    q3 = quads[0, c, s, 3]
    plus = q0 + t * (q3 - q0)
    minus = q1 + t * (q2 - q1)
    pt = 0.5 * (1.0 + w) * plus + 0.5 * (1.0 - w) * minus
    if not (wp.isfinite(pt[0]) and wp.isfinite(pt[1])):
        return
    u = int(wp.floor(pt[0] + 0.5))
    v = int(wp.floor(pt[1] + 0.5))
    if u < 0 or v < 0 or u >= sil.shape[2] or v >= sil.shape[1]:
        return
    if cover(quads, quad_y, quad_z, 0, c, s, t, pt)[1] != 0 or sil[c, v, u] == wp.uint8(0):
        return
    b = float(image[c, v, u, 0])
    g = float(image[c, v, u, 1])
    r = float(image[c, v, u, 2])
    tot = b + g + r + APPEAR_EPS
    n = wp.atomic_add(counts, s, 1)
    if n < samples.shape[1]:
        samples[s, n] = wp.vec3(b / tot, g / tot, r / tot)


@wp.kernel
def sample_ranks(counts: wp.array(dtype=wp.int32), samples: wp.array2d(dtype=wp.vec3),
                 med_lo: wp.array2d(dtype=float), med_hi: wp.array2d(dtype=float)):
    """One thread per (cone, channel, sample): a sample whose rank among its cone's n samples is
    (n - 1) // 2 or n // 2 writes its value there (equal values write the same value), so that
    med_lo and med_hi hold the two middle order statistics np.median averages."""
    s, ch, a = wp.tid()
    n = wp.min(counts[s], samples.shape[1])
    if a >= n:
        return
    x = samples[s, a][ch]
    below = int(0)
    same = int(0)
    for b in range(n):
        y = samples[s, b][ch]
        if y < x:
            below += 1
        elif y == x:
            same += 1
    lo_rank = (n - 1) // 2
    hi_rank = n // 2
    if lo_rank >= below and lo_rank < below + same:
        med_lo[s, ch] = x
    if hi_rank >= below and hi_rank < below + same:
        med_hi[s, ch] = x


@wp.kernel
def learn_models(counts: wp.array(dtype=wp.int32), med_lo: wp.array2d(dtype=float), med_hi: wp.array2d(dtype=float),
                 min_samples: int, keep: float, rate: float, models: wp.array(dtype=wp.vec4),
                 model_samples: wp.array(dtype=wp.int32)):
    """One thread per cone: the seen colour (the median) and the follow step (``keep`` = 1 - rate)."""
    s = wp.tid()
    n = counts[s]
    if n >= wp.max(1, min_samples):
        seen = wp.vec3((med_lo[s, 0] + med_hi[s, 0]) / 2.0, (med_lo[s, 1] + med_hi[s, 1]) / 2.0,
                       (med_lo[s, 2] + med_hi[s, 2]) / 2.0)
        m = models[s]
        col = seen
        if m[3] > 0.0:
            col = keep * wp.vec3(m[0], m[1], m[2]) + rate * seen
        models[s] = wp.vec4(col[0], col[1], col[2], 1.0)
    model_samples[s] = wp.max(model_samples[s], n)
