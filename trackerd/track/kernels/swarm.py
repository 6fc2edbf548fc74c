"""PSO phases 1 and 4: re-diversification of the swarm, random coefficients, personal and global
bests, and the velocity/position update (global-best synchronous PSO with inertia and clamping).

Random state lives in a per-particle uint32 array so that a captured CUDA graph draws new numbers
on every replay (kernel scalars are frozen into a graph). Normals come from wp.randn (Box-Muller).
"""
from __future__ import annotations

import warp as wp

from trackerd.track.kernels.common import (LIMB_ABD, LIMB_BEND, LIMB_DOF0, LIMB_DOFS, LIMB_TWIST, NDOF, ROOT_PITCH, ROOT_ROLL,
                     ROOT_YAW, TORSO_FLEX, TORSO_LATERAL, TORSO_TWIST)

KEY_NONE = wp.constant(wp.uint64(0xFFFFFFFFFFFFFFFF))
FIT_SCALE = wp.constant(1.0e6)
FIT_MAX = wp.constant(4000.0)
TWO_PI = wp.constant(6.283185307179586)


@wp.kernel
def seed_rng(seed: int, rng: wp.array(dtype=wp.uint32)):
    p = wp.tid()
    rng[p] = wp.rand_init(seed, p)


@wp.func
def spread_scale(p: int, wide_every: int, wide_scale: float) -> float:
    """Every ``wide_every``-th particle samples ``wide_scale`` times further (0 disables)."""
    scale = float(1.0)
    if wide_every > 0:
        if p % wide_every == 0:
            scale = wide_scale
    return scale


@wp.func
def coupling_of(d: int, trunk: float) -> wp.vec2:
    """(pelvis DOF q, coefficient k) of DOF d's pelvis coupling, or (-1, 0) where d has none.

    The spine's torso_flex, torso_lateral and torso_twist turn about nearly the same axes as the
    pelvis's root_pitch, root_roll and root_yaw. With coupling k the swarm samples and moves
    u = x + k x_q in place of such a DOF x, so that a step of the pelvis alone leaves the torso where
    it was, to first order."""
    q = int(-1)
    c = float(0.0)
    if d == TORSO_FLEX:
        q = ROOT_PITCH
        c = trunk
    if d == TORSO_LATERAL:
        q = ROOT_ROLL
        c = trunk
    if d == TORSO_TWIST:
        q = ROOT_YAW
        c = trunk
    return wp.vec2(float(q), c)


@wp.func
def couple_to_pelvis(p: int, trunk: float, masks: wp.array2d(dtype=float), row: int,
                     centre_q: wp.vec3, lo: wp.array(dtype=float), hi: wp.array(dtype=float),
                     x: wp.array2d(dtype=float)):
    """After a draw around a centre (its pelvis DOFs centre_q: yaw, pitch, roll): each coupled DOF
    whose pelvis DOF is drawn too takes away k times the pelvis DOF's offset, so the torso is drawn
    with its own spread (coupling_of)."""
    for d in range(TORSO_FLEX, TORSO_TWIST + 1):
        qc = coupling_of(d, trunk)
        q = int(qc[0])
        if q >= 0:
            k = qc[1] * masks[row, q] * masks[row, d]
            x[p, d] = wp.clamp(x[p, d] - k * (x[p, q] - centre_q[q - ROOT_YAW]), lo[d], hi[d])


@wp.func
def predicted(d: int, center_prev: wp.array(dtype=float), center_prev2: wp.array(dtype=float),
              motion: wp.array(dtype=float), lo: wp.array(dtype=float), hi: wp.array(dtype=float)) -> float:
    """DOF d of the motion-predicted last best: c + motion (c - c_prev), within the limits."""
    return wp.clamp(center_prev[d] + motion[d] * (center_prev[d] - center_prev2[d]), lo[d], hi[d])


@wp.func
def sample_dof(p: int, c: float, m: float, scale: float, sd: float, sd_v: float, nx: float, nv: float,
               lo: float, hi: float) -> wp.vec2:
    """(position, velocity) of one DOF around c with spread m * scale * sd; particle 0 keeps c."""
    xd = c
    if p > 0:
        xd = wp.clamp(c + m * scale * sd * nx, lo, hi)
    return wp.vec2(xd, m * scale * sd_v * nv)


NOCUT = wp.constant(1 << 30)   # a cut no particle reaches: one particle group (the flat schedule)


@wp.func
def mask_row(p: int, cut: int) -> int:
    """The row of ``masks`` that particle ``p`` searches: 0 below the groups' cut, 1 from it on (the
    cooperative schedule's two particle groups); with ``cut`` NOCUT every particle searches row 0."""
    row = int(0)
    if p >= cut:
        row = 1
    return row


@wp.func
def cooperative(cut: int) -> bool:
    """The swarm is split into two particle groups."""
    return cut < NOCUT


@wp.kernel
def rediversify(center_prev: wp.array(dtype=float), center_prev2: wp.array(dtype=float),
                motion: wp.array(dtype=float), sigma: wp.array(dtype=float),
                sigma_v: wp.array(dtype=float), lo: wp.array(dtype=float), hi: wp.array(dtype=float),
                wide_every: int, wide_scale: float, trunk_coupling: float,
                masks: wp.array2d(dtype=float), cut: int,
                rng: wp.array(dtype=wp.uint32), x: wp.array2d(dtype=float), v: wp.array2d(dtype=float),
                pbest_f: wp.array(dtype=float)):
    """x ~ N(c, diag(sigma^2)) around the motion-predicted last best c; particle 0 keeps c exactly.
    Every ``wide_every``-th particle samples with ``wide_scale`` times the spread, so a limb the
    track has lost can be found again (0 disables). Only the DOFs of the particle's group's row of
    ``masks`` (mask_row) are sampled; the others stay at c. With the trunk coupling the spine is drawn
    relative to the pelvis's draw (couple_to_pelvis)."""
    p = wp.tid()
    state = rng[p]
    scale = spread_scale(p, wide_every, wide_scale)
    row = mask_row(p, cut)
    for d in range(NDOF):
        c = predicted(d, center_prev, center_prev2, motion, lo, hi)
        # draw unconditionally: a random call inside a branch would not advance the stored state
        nx = wp.randn(state)
        nv = wp.randn(state)
        xv = sample_dof(p, c, masks[row, d], scale, sigma[d], sigma_v[d], nx, nv, lo[d], hi[d])
        x[p, d] = xv[0]
        v[p, d] = xv[1]
    if trunk_coupling != 0.0:
        cq = wp.vec3(predicted(ROOT_YAW, center_prev, center_prev2, motion, lo, hi),
                     predicted(ROOT_PITCH, center_prev, center_prev2, motion, lo, hi),
                     predicted(ROOT_ROLL, center_prev, center_prev2, motion, lo, hi))
        couple_to_pelvis(p, trunk_coupling, masks, row, cq, lo, hi, x)
    rng[p] = state
    pbest_f[p] = 1.0e30


@wp.kernel
def draw_uniforms(rng: wp.array(dtype=wp.uint32), r: wp.array2d(dtype=float)):
    """All r1, r2 of the frame's iterations at once: r[p] holds K x 2 x D uniforms (the paper).
    One thread per number, each from a stream keyed by the particle's state (advanced every frame by
    the re-diversification) and the number's index."""
    p, i = wp.tid()
    state = wp.rand_init(int(rng[p]), i)
    r[p, i] = wp.randf(state)


@wp.func
def prior_penalty(x: wp.array2d(dtype=float), p: int, prior_w: wp.array(dtype=float),
                  rest: wp.array(dtype=float)) -> float:
    """The pose prior of row p of x: sum over the DOFs of prior_w (x - rest)^2 (0 where every weight is 0)."""
    pen = float(0.0)
    for d in range(NDOF):
        e = x[p, d] - rest[d]
        pen += prior_w[d] * e * e
    return pen


@wp.kernel
def update_pbest(cam_fit: wp.array2d(dtype=float), cam_iou: wp.array2d(dtype=float),
                 cam_valid: wp.array(dtype=wp.int32), x: wp.array2d(dtype=float),
                 handicap: wp.array(dtype=float), prior_w: wp.array(dtype=float), rest: wp.array(dtype=float),
                 fit: wp.array(dtype=float), pbest: wp.array2d(dtype=float),
                 pbest_f: wp.array(dtype=float), pbest_cam_fit: wp.array2d(dtype=float),
                 pbest_cam_iou: wp.array2d(dtype=float)):
    """F = mean fitness over the valid cameras; keep the particle's best position. pbest_f holds F
    plus the particle's handicap (:func:`reset_forearms`) and its pose prior (:func:`prior_penalty`),
    so that the global best is chosen with them; ``fit`` holds F alone."""
    p = wp.tid()
    ncam = cam_fit.shape[1]
    acc = float(0.0)
    nv = int(0)
    for c in range(ncam):
        if cam_valid[c] != 0:
            acc += cam_fit[p, c]
            nv += 1
    f = float(1.0)
    if nv > 0:
        f = acc / float(nv)
    if not wp.isfinite(f):
        f = FIT_MAX
    fit[p] = f
    f += handicap[p] + prior_penalty(x, p, prior_w, rest)
    if f < pbest_f[p]:
        pbest_f[p] = f
        for d in range(NDOF):
            pbest[p, d] = x[p, d]
        for c in range(ncam):
            pbest_cam_fit[p, c] = cam_fit[p, c]
            pbest_cam_iou[p, c] = cam_iou[p, c]


@wp.kernel
def reset_best(best_key: wp.array(dtype=wp.uint64)):
    best_key[0] = KEY_NONE


@wp.func
def fitness_key(f: float, p: int) -> wp.uint64:
    q = wp.uint64(wp.uint32(wp.clamp(f, 0.0, FIT_MAX) * FIT_SCALE))
    return (q << wp.uint64(32)) | wp.uint64(p)


@wp.kernel
def global_best(pbest_f: wp.array(dtype=float), best_key: wp.array(dtype=wp.uint64)):
    """Parallel arg-min: a tile minimum per block of particles, then one atomic per block."""
    i, lane = wp.tid()
    p = i * wp.block_dim() + lane
    key = KEY_NONE
    if p < pbest_f.shape[0]:
        key = fitness_key(pbest_f[p], p)
    m = wp.tile_min(wp.tile(key))
    if lane == 0:
        wp.atomic_min(best_key, 0, m[0])


@wp.func
def best_index(best_key: wp.array(dtype=wp.uint64)) -> int:
    return int(best_key[0] & wp.uint64(0xFFFFFFFF))


@wp.kernel
def reset_keys(keys: wp.array(dtype=wp.uint64)):
    keys[wp.tid()] = KEY_NONE


@wp.kernel
def group_best(pbest_f: wp.array(dtype=float), cut: int, keys: wp.array(dtype=wp.uint64)):
    """Arg-min of pbest_f within each of the two particle groups (mask_row): keys[i] over group i."""
    p = wp.tid()
    wp.atomic_min(keys, mask_row(p, cut), fitness_key(pbest_f[p], p))


@wp.kernel
def record_history(best_key: wp.array(dtype=wp.uint64), pbest: wp.array2d(dtype=float),
                   pbest_f: wp.array(dtype=float), handicap: wp.array(dtype=float),
                   prior_w: wp.array(dtype=float), rest: wp.array(dtype=float), k: int,
                   history: wp.array(dtype=float)):
    g = best_index(best_key)
    history[k] = pbest_f[g] - handicap[g] - prior_penalty(pbest, g, prior_w, rest)


@wp.kernel
def update_swarm(k: int, masks: wp.array2d(dtype=float), cut: int, w: float, c1: float, c2: float,
                 trunk_coupling: float, vmax: wp.array(dtype=float),
                 lo: wp.array(dtype=float), hi: wp.array(dtype=float), r: wp.array2d(dtype=float),
                 best_key: wp.array(dtype=wp.uint64), group_key: wp.array(dtype=wp.uint64),
                 pbest: wp.array2d(dtype=float),
                 x: wp.array2d(dtype=float), v: wp.array2d(dtype=float)):
    """v <- w v + c1 r1 (pbest - x) + c2 r2 (gbest - x), clamped per DOF; x <- x + v within limits.
    DOFs outside the particle's group's mask keep their values; with two particle groups (``cut``,
    mask_row: cooperative coevolution) they take the best's of the other group, which searches
    them (``group_key``, group_best), and the social term pulls towards the particle's own group's
    best: each group searches its DOFs in the context of the best the other has found.
    A DOF coupled to a pelvis DOF that moves with it (coupling_of) moves as u = x + k pelvis: its
    velocity is u's, and its new value is u's new value less k times the pelvis's new value."""
    p = wp.tid()
    g = best_index(best_key)
    row = mask_row(p, cut)
    coop = cooperative(cut)
    if coop:
        g = int(group_key[row] & wp.uint64(0xFFFFFFFF))
    base = k * 2 * NDOF
    coupled = trunk_coupling != 0.0
    xq = wp.vec3(x[p, ROOT_YAW], x[p, ROOT_PITCH], x[p, ROOT_ROLL])   # the pelvis DOFs before the step
    for d in range(NDOF):
        xd = x[p, d]
        dp = pbest[p, d] - xd
        dg = pbest[g, d] - xd
        kc = float(0.0)
        q = int(-1)
        if coupled:
            qc = coupling_of(d, trunk_coupling)
            q = int(qc[0])
            if q >= 0:
                kc = qc[1] * masks[row, q] * masks[row, d]
                dp = dp + kc * (pbest[p, q] - xq[q - ROOT_YAW])
                dg = dg + kc * (pbest[g, q] - xq[q - ROOT_YAW])
        vd = w * v[p, d] + c1 * r[p, base + d] * dp + c2 * r[p, base + NDOF + d] * dg
        vd = masks[row, d] * wp.clamp(vd, -vmax[d], vmax[d])
        xd = xd + vd
        if q >= 0:
            xd = xd - kc * (x[p, q] - xq[q - ROOT_YAW])
        if xd < lo[d]:
            xd = lo[d]
            vd = 0.0
        if xd > hi[d]:
            xd = hi[d]
            vd = 0.0
        if coop and masks[row, d] == 0.0:
            xd = pbest[int(group_key[1 - row] & wp.uint64(0xFFFFFFFF)), d]
            vd = 0.0
        x[p, d] = xd
        v[p, d] = vd


@wp.kernel
def finish_frame(best_key: wp.array(dtype=wp.uint64), pbest: wp.array2d(dtype=float),
                 pbest_f: wp.array(dtype=float), handicap: wp.array(dtype=float),
                 prior_w: wp.array(dtype=float), rest: wp.array(dtype=float),
                 pbest_cam_fit: wp.array2d(dtype=float), pbest_cam_iou: wp.array2d(dtype=float),
                 center_prev: wp.array(dtype=float), center_prev2: wp.array(dtype=float),
                 out: wp.array(dtype=float)):
    """out = [state (26), fitness, per-camera fitness (C), per-camera IoU (C)]; shift the motion history."""
    g = best_index(best_key)
    ncam = pbest_cam_fit.shape[1]
    for d in range(NDOF):
        center_prev2[d] = center_prev[d]
        center_prev[d] = pbest[g, d]
        out[d] = pbest[g, d]
    out[NDOF] = pbest_f[g] - handicap[g] - prior_penalty(pbest, g, prior_w, rest)
    for c in range(ncam):
        out[NDOF + 1 + c] = pbest_cam_fit[g, c]
        out[NDOF + 1 + ncam + c] = pbest_cam_iou[g, c]


@wp.kernel
def adapt_spread(center_prev: wp.array(dtype=float), center_prev2: wp.array(dtype=float),
                 sigma0: wp.array(dtype=float), sigma_v0: wp.array(dtype=float), vmax0: wp.array(dtype=float),
                 factor: float, cap: float, sigma: wp.array(dtype=float), sigma_v: wp.array(dtype=float),
                 vmax: wp.array(dtype=float)):
    """The adaptive spread (after finish_frame, so center_prev - center_prev2 is this frame's change):
    each DOF's next spread, initial-velocity spread and velocity clamp are the configured ones
    (sigma0, sigma_v0, vmax0) times clip(factor |change| / sigma0, 1, cap); the heading's change is
    taken modulo 2 pi. A change that is not finite gives the configured spread."""
    d = wp.tid()
    ch = center_prev[d] - center_prev2[d]
    if d == ROOT_YAW:
        ch = ch - TWO_PI * wp.floor((ch + wp.pi) / TWO_PI)
    scale = float(1.0)
    if wp.isfinite(ch) and sigma0[d] > 0.0:
        scale = wp.clamp(factor * wp.abs(ch) / sigma0[d], 1.0, cap)
    sigma[d] = sigma0[d] * scale
    sigma_v[d] = sigma_v0[d] * scale
    vmax[d] = vmax0[d] * scale


@wp.func
def every_nth(p: int, every: int, offset: int) -> bool:
    """Particle ``p`` is one of every ``every``-th, from ``offset`` (mod ``every``) on; never particle
    0, which keeps the centre; ``every`` 0: none. The particle roles take different offsets so that
    at the defaults they do not meet: wide p % 4 == 0, limb resets 1, forearm resets 3."""
    chosen = False
    if every > 0:
        if p > 0 and p % every == offset % every:
            chosen = True
    return chosen


@wp.func
def reset_limb(p: int, reset_every: int) -> int:
    """The limb (0 left arm, 1 right arm, 2 left leg, 3 right leg) that particle ``p`` re-samples
    (:func:`reset_limbs`), or -1: every ``reset_every``-th particle, offset 1 (so neither particle 0,
    which keeps the centre, nor the wide particles p % wide_every == 0 are among them), the four
    limbs in turn (``reset_every`` 0: none; 1: every particle but 0)."""
    limb = int(-1)
    if every_nth(p, reset_every, 1):
        limb = (p // reset_every) % 4
    return limb


@wp.func
def limb_of(d: int) -> int:
    """The limb of DOF ``d`` in the body's DOF table (LIMB_DOFS DOFs per limb from LIMB_DOF0 on), or -1."""
    limb = int(-1)
    if d >= LIMB_DOF0:
        limb = (d - LIMB_DOF0) // LIMB_DOFS
    return limb


RESET_VELOCITY_SCALE = wp.constant(3.0)   # a reset limb's initial velocity spread, in sigma_v


@wp.kernel
def reset_limbs(masks: wp.array2d(dtype=float), cut: int, reset_every: int,
                sigma_v: wp.array(dtype=float), lo: wp.array(dtype=float), hi: wp.array(dtype=float),
                rng: wp.array(dtype=wp.uint32), x: wp.array2d(dtype=float), v: wp.array2d(dtype=float)):
    """Launched right after :func:`rediversify`: the limb-reset particles (:func:`reset_limb`)
    re-draw their limb's DOFs uniformly within the DOF limits (the abduction from 0, so that no limb
    is drawn across the body's midline). A limb the track has lost (folded to a joint limit, a
    shoulder at an equivalent but twisted angle, an arm still down when it was raised sideways) is too
    far from the truth for any spread around the centre, and the fitness has a barrier between (a limb
    moved off the body into the background costs before it meets the observed limb). A global
    hypothesis lets the swarm jump there. The other particles and DOFs are untouched. Every DOF
    takes three numbers from the particle's stream, re-drawn or not, so the stream advances alike
    for every chosen particle."""
    p = wp.tid()
    limb = reset_limb(p, reset_every)
    row = mask_row(p, cut)
    if limb >= 0:
        state = rng[p]
        for d in range(NDOF):
            wp.randn(state)   # the stream's third number per DOF (see the docstring)
            nv = wp.randn(state)
            u = wp.randf(state)
            m = masks[row, d]
            if limb_of(d) == limb and m > 0.0:
                # abduction (each limb's second DOF) not below 0: an arm or leg drawn across the
                # body's midline lands on the other limb's silhouette, and the swap then holds
                a = lo[d]
                if (d - LIMB_DOF0) % LIMB_DOFS == LIMB_ABD:
                    a = wp.max(a, 0.0)
                x[p, d] = wp.clamp(a + u * (hi[d] - a), lo[d], hi[d])
                v[p, d] = m * RESET_VELOCITY_SCALE * sigma_v[d] * nv
        rng[p] = state


@wp.func
def forearm_arm(p: int, forearm_every: int) -> int:
    """The arm (0 left, 1 right) whose forearm particle ``p`` re-draws (:func:`reset_forearms`), or
    -1: every ``forearm_every``-th particle, offset 3, the two arms in turn (0: none)."""
    arm = int(-1)
    if every_nth(p, forearm_every, 3):
        arm = (p // forearm_every) % 2
    return arm


@wp.kernel
def reset_forearms(masks: wp.array2d(dtype=float), cut: int, forearm_every: int, margin: float,
                   sigma_v: wp.array(dtype=float), lo: wp.array(dtype=float), hi: wp.array(dtype=float),
                   rng: wp.array(dtype=wp.uint32), x: wp.array2d(dtype=float), v: wp.array2d(dtype=float),
                   handicap: wp.array(dtype=float)):
    """Launched after the limb resets: each chosen particle whose group searches the arms
    (:func:`forearm_arm`) becomes the frame's centre (particle 0, which the re-diversification
    keeps there) with one forearm re-drawn: its arm's shoulder twist and elbow flexion uniform within
    the limits, the shoulder's swing kept, so the upper arm stays where the track has it and only the
    forearm's direction changes, over every direction it can take. A forearm the track has folded
    onto its upper arm (the elbow at its limit) or turned the wrong way about it is two large steps
    of these DOFs from the truth: no spread around the centre reaches it, a limb reset that re-draws
    the shoulder too loses the upper arm, and a hypothesis whose other DOFs are spread as well fits
    worse than the folded centre even where its forearm is right.
    The copied DOFs start at rest (velocity 0); the other particles are untouched. Each re-drawn
    particle carries ``margin`` as its handicap through the frame (:func:`update_pbest`): it becomes
    the global best only where it fits better than the rest by that much, so that where two forearm
    poses fit about equally (real silhouettes) the track does not hop between them from frame to
    frame; every other particle's handicap is 0."""
    p = wp.tid()
    arm = forearm_arm(p, forearm_every)
    row = mask_row(p, cut)
    handicap[p] = 0.0
    if arm >= 0 and masks[row, LIMB_DOF0 + arm * LIMB_DOFS + LIMB_BEND] > 0.0:
        handicap[p] = margin
        state = rng[p]
        for d in range(NDOF):
            x[p, d] = x[0, d]
            v[p, d] = 0.0
        d0 = LIMB_DOF0 + arm * LIMB_DOFS
        for j in range(2):
            d = d0 + LIMB_TWIST
            if j == 1:
                d = d0 + LIMB_BEND
            u = wp.randf(state)
            nv = wp.randn(state)
            m = masks[row, d]
            if m > 0.0:
                x[p, d] = lo[d] + u * (hi[d] - lo[d])
                v[p, d] = m * sigma_v[d] * nv
        rng[p] = state
