"""PSO phases 1 and 4: re-diversification of the swarm, random coefficients, personal and global
bests, and the velocity/position update (global-best synchronous PSO with inertia and clamping).

Random state lives in a per-particle uint32 array so that a captured CUDA graph draws new numbers
on every replay (kernel scalars are frozen into a graph). Normals come from wp.randn (Box-Muller).
"""
from __future__ import annotations

import warp as wp

from trackerd.track.kernels.common import (LEG_DOF0, LIMB_ABD, LIMB_BEND, LIMB_DOF0, LIMB_DOFS, LIMB_TWIST, NDOF, ROOT_PITCH, ROOT_ROLL,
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
def coupling_of(d: int, trunk: float, hip: float) -> wp.vec2:
    """(pelvis DOF q, coefficient k s) of DOF d's pelvis coupling, or (-1, 0) where d has none.

    The spine's torso_flex, torso_lateral and torso_twist turn about nearly the same axes as the
    pelvis's root_pitch, root_roll and root_yaw, and so do each hip's flexion, abduction and twist
    (the thigh's rotation is Ry(-flex) Rx(side abd) Rz(side twist) in the pelvis frame). With
    coupling k the swarm samples and moves u = x + k s x_q in place of such a DOF x, so that a step of
    the pelvis alone leaves the torso (``trunk``) and the thighs (``hip``) where they were, to first
    order (docs/accuracy.md, Session 10)."""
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
    if d >= LEG_DOF0:
        j = (d - LEG_DOF0) % LIMB_DOFS
        side = float(1.0)
        if d >= LEG_DOF0 + LIMB_DOFS:
            side = -1.0
        if j == 0:                 # thigh pitch = pitch - flex: u = flex - k pitch
            q = ROOT_PITCH
            c = -hip
        if j == LIMB_ABD:          # thigh roll = roll + side abd: u = abd + k side roll
            q = ROOT_ROLL
            c = side * hip
        if j == LIMB_TWIST:        # thigh yaw = yaw + side twist: u = twist + k side yaw
            q = ROOT_YAW
            c = side * hip
    return wp.vec2(float(q), c)


@wp.func
def couple_to_pelvis(p: int, trunk: float, hip: float, masks: wp.array2d(dtype=float), stage: int,
                     centre_q: wp.vec3, lo: wp.array(dtype=float), hi: wp.array(dtype=float),
                     x: wp.array2d(dtype=float)):
    """After a draw around a centre (its pelvis DOFs centre_q: yaw, pitch, roll): each coupled DOF
    whose pelvis DOF is drawn too takes away k s times the pelvis DOF's offset, so the torso and the
    thighs are drawn with their own spread (coupling_of)."""
    for d in range(TORSO_FLEX, NDOF):
        qc = coupling_of(d, trunk, hip)
        q = int(qc[0])
        if q >= 0:
            k = qc[1] * masks[stage, q] * masks[stage, d]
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


NOCUT = wp.constant(1 << 30)   # a cut no particle reaches: the group after it is empty


@wp.func
def mask_row(p: int, stage: int, cut: wp.vec3i) -> int:
    """The row of ``masks`` that particle ``p`` searches: the stage's first, plus, in a cooperative
    stage (the masks hold one row per particle group), the number of the stage's group cuts at or
    below ``p``: the groups are the particles below cut[0], from cut[0] below cut[1], and so on (an
    absent group's cut is NOCUT; all three NOCUT: not cooperative, one group)."""
    row = stage
    for i in range(3):
        if p >= cut[i]:
            row += 1
    return row


@wp.func
def cooperative(cut: wp.vec3i) -> bool:
    """The stage has more than one particle group."""
    return cut[0] < NOCUT


@wp.func
def group_count(cut: wp.vec3i) -> int:
    n = int(1)
    for i in range(3):
        if cut[i] < NOCUT:
            n += 1
    return n


@wp.kernel
def rediversify(center_prev: wp.array(dtype=float), center_prev2: wp.array(dtype=float),
                motion: wp.array(dtype=float), sigma: wp.array(dtype=float),
                sigma_v: wp.array(dtype=float), lo: wp.array(dtype=float), hi: wp.array(dtype=float),
                wide_every: int, wide_scale: float, trunk_coupling: float, hip_coupling: float,
                masks: wp.array2d(dtype=float), cut: wp.vec3i,
                rng: wp.array(dtype=wp.uint32), x: wp.array2d(dtype=float), v: wp.array2d(dtype=float),
                pbest_f: wp.array(dtype=float)):
    """x ~ N(c, diag(sigma^2)) around the motion-predicted last best c; particle 0 keeps c exactly.
    Every ``wide_every``-th particle samples with ``wide_scale`` times the spread, so a limb the
    track has lost can be found again (0 disables). Only the DOFs of the first stage's mask
    (``masks[0]``; in a cooperative stage the particle's group's row, mask_row) are sampled; the others
    stay at c. With the pelvis couplings the spine and the hips are drawn relative to the pelvis's draw
    (couple_to_pelvis)."""
    p = wp.tid()
    state = rng[p]
    scale = spread_scale(p, wide_every, wide_scale)
    row = mask_row(p, 0, cut)
    for d in range(NDOF):
        c = predicted(d, center_prev, center_prev2, motion, lo, hi)
        # draw unconditionally: a random call inside a branch would not advance the stored state
        nx = wp.randn(state)
        nv = wp.randn(state)
        xv = sample_dof(p, c, masks[row, d], scale, sigma[d], sigma_v[d], nx, nv, lo[d], hi[d])
        x[p, d] = xv[0]
        v[p, d] = xv[1]
    if trunk_coupling != 0.0 or hip_coupling != 0.0:
        cq = wp.vec3(predicted(ROOT_YAW, center_prev, center_prev2, motion, lo, hi),
                     predicted(ROOT_PITCH, center_prev, center_prev2, motion, lo, hi),
                     predicted(ROOT_ROLL, center_prev, center_prev2, motion, lo, hi))
        couple_to_pelvis(p, trunk_coupling, hip_coupling, masks, row, cq, lo, hi, x)
    rng[p] = state
    pbest_f[p] = 1.0e30


@wp.kernel
def restage(stage: int, masks: wp.array2d(dtype=float), cut: wp.vec3i, sigma: wp.array(dtype=float),
            sigma_v: wp.array(dtype=float), lo: wp.array(dtype=float), hi: wp.array(dtype=float),
            wide_every: int, wide_scale: float, trunk_coupling: float, hip_coupling: float,
            best_key: wp.array(dtype=wp.uint64),
            pbest: wp.array2d(dtype=float), rng: wp.array(dtype=wp.uint32), x: wp.array2d(dtype=float),
            v: wp.array2d(dtype=float), pbest_f: wp.array(dtype=float)):
    """Start a stage of a hierarchical schedule: the swarm re-diversifies around the global best on
    the stage's DOFs (``masks[stage]``, ``stage`` being the stage's first mask row; in a cooperative
    stage the particle's group's row, mask_row); the other DOFs take the global best's values."""
    p = wp.tid()
    g = best_index(best_key)
    row = mask_row(p, stage, cut)
    state = rng[p]
    scale = spread_scale(p, wide_every, wide_scale)
    for d in range(NDOF):
        nx = wp.randn(state)
        nv = wp.randn(state)
        xv = sample_dof(p, pbest[g, d], masks[row, d], scale, sigma[d], sigma_v[d], nx, nv, lo[d], hi[d])
        x[p, d] = xv[0]
        v[p, d] = xv[1]
    if trunk_coupling != 0.0 or hip_coupling != 0.0:
        cq = wp.vec3(pbest[g, ROOT_YAW], pbest[g, ROOT_PITCH], pbest[g, ROOT_ROLL])
        couple_to_pelvis(p, trunk_coupling, hip_coupling, masks, row, cq, lo, hi, x)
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
def group_best(pbest_f: wp.array(dtype=float), cut: wp.vec3i, keys: wp.array(dtype=wp.uint64)):
    """Arg-min of pbest_f within each particle group of a cooperative stage (mask_row): keys[i] over
    group i (one atomic per particle into at most four words: 4 x a few hundred)."""
    p = wp.tid()
    wp.atomic_min(keys, mask_row(p, 0, cut), fitness_key(pbest_f[p], p))


@wp.kernel
def record_history(best_key: wp.array(dtype=wp.uint64), pbest: wp.array2d(dtype=float),
                   pbest_f: wp.array(dtype=float), handicap: wp.array(dtype=float),
                   prior_w: wp.array(dtype=float), rest: wp.array(dtype=float), k: int,
                   history: wp.array(dtype=float)):
    g = best_index(best_key)
    history[k] = pbest_f[g] - handicap[g] - prior_penalty(pbest, g, prior_w, rest)


@wp.kernel
def update_swarm(k: int, stage: int, masks: wp.array2d(dtype=float), cut: wp.vec3i, w: float, c1: float, c2: float,
                 trunk_coupling: float, hip_coupling: float, vmax: wp.array(dtype=float),
                 lo: wp.array(dtype=float), hi: wp.array(dtype=float), r: wp.array2d(dtype=float),
                 best_key: wp.array(dtype=wp.uint64), group_key: wp.array(dtype=wp.uint64), context: int,
                 pbest: wp.array2d(dtype=float),
                 x: wp.array2d(dtype=float), v: wp.array2d(dtype=float)):
    """v <- w v + c1 r1 (pbest - x) + c2 r2 (gbest - x), clamped per DOF; x <- x + v within limits.
    DOFs outside the stage's mask keep their values; in a cooperative stage (``cut``, mask_row)
    they take the global best's (``context`` 0), or (``context`` 1, cooperative coevolution) the
    best's of the group that searches them (``group_key``, group_best: the first group after the
    particle's own, in turn, whose mask has the DOF; the next group where none has it), the social
    term pulling towards the particle's own group's best: each group searches its DOFs in the
    context of the best the others have found.
    A DOF coupled to a pelvis DOF that moves in this stage (coupling_of) moves as u = x + k s pelvis:
    its velocity is u's, and its new value is u's new value less k s times the pelvis's new value."""
    p = wp.tid()
    g = best_index(best_key)
    row = mask_row(p, stage, cut)
    coop = cooperative(cut)
    own = row - stage
    ng = group_count(cut)
    gc = g                      # whose values the held DOFs take (context 0)
    if coop and context == 1:
        g = int(group_key[own] & wp.uint64(0xFFFFFFFF))
    base = k * 2 * NDOF
    coupled = trunk_coupling != 0.0 or hip_coupling != 0.0
    xq = wp.vec3(x[p, ROOT_YAW], x[p, ROOT_PITCH], x[p, ROOT_ROLL])   # the pelvis DOFs before the step
    for d in range(NDOF):
        xd = x[p, d]
        dp = pbest[p, d] - xd
        dg = pbest[g, d] - xd
        kc = float(0.0)
        q = int(-1)
        if coupled:
            qc = coupling_of(d, trunk_coupling, hip_coupling)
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
            src = gc
            if context == 1:
                j = (own + 1) % ng
                found = int(0)
                for jj in range(1, ng):
                    jg = (own + jj) % ng
                    if found == 0 and masks[stage + jg, d] > 0.0:
                        j = jg
                        found = 1
                src = int(group_key[j] & wp.uint64(0xFFFFFFFF))
            xd = pbest[src, d]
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
    at the defaults they do not meet: wide p % 4 == 0, limb resets 1, leg swaps 2, forearm resets 3."""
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


@wp.kernel
def reset_limbs(stage: int, masks: wp.array2d(dtype=float), cut: wp.vec3i, rest: wp.array(dtype=float),
                reset_every: int, reset_scale: float, reset_uniform: int, reset_fraction: float,
                sigma: wp.array(dtype=float),
                sigma_v: wp.array(dtype=float), lo: wp.array(dtype=float), hi: wp.array(dtype=float),
                rng: wp.array(dtype=wp.uint32), x: wp.array2d(dtype=float), v: wp.array2d(dtype=float)):
    """Launched right after :func:`rediversify` (stage 0) or :func:`restage`: the limb-reset
    particles (:func:`reset_limb`) re-sample their limb's DOFs of this stage around ``rest`` with
    ``reset_scale`` x sigma, or (``reset_uniform`` != 0) uniformly within the DOF limits (the
    abduction from 0, so that no limb is drawn across the body's midline). A limb the
    track has lost (folded to a joint limit, a shoulder at an equivalent but twisted angle, an arm
    still down when it was raised sideways) is too far from the truth for any spread around the
    centre, and the fitness has a barrier between (a limb moved off the body into the background
    costs before it meets the observed limb). A global hypothesis lets the swarm jump there. The
    other particles and DOFs are untouched. With ``reset_fraction`` < 1 each of the limb's DOFs is
    re-drawn only with that probability and otherwise kept: a limb that is wrong in one or two of its
    angles (an elbow folded while the shoulder is right) is found far more often than by drawing all
    four at once."""
    p = wp.tid()
    limb = reset_limb(p, reset_every)
    row = mask_row(p, stage, cut)
    if limb >= 0:
        state = rng[p]
        for d in range(NDOF):
            nx = wp.randn(state)
            nv = wp.randn(state)
            u = wp.randf(state)
            m = masks[row, d]
            redraw = limb_of(d) == limb and m > 0.0
            if reset_fraction < 1.0:
                # one more draw only in this mode, so that reset_fraction 1 keeps the random stream
                if wp.randf(state) >= reset_fraction:
                    redraw = False
            if redraw:
                xd = rest[d] + m * reset_scale * sigma[d] * nx
                if reset_uniform != 0:
                    # abduction (each limb's second DOF) not below 0: an arm or leg drawn across the
                    # body's midline lands on the other limb's silhouette, and the swap then holds
                    a = lo[d]
                    if (d - LIMB_DOF0) % LIMB_DOFS == LIMB_ABD:
                        a = wp.max(a, 0.0)
                    xd = a + u * (hi[d] - a)
                x[p, d] = wp.clamp(xd, lo[d], hi[d])
                v[p, d] = m * reset_scale * sigma_v[d] * nv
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
def reset_forearms(stage: int, masks: wp.array2d(dtype=float), cut: wp.vec3i, forearm_every: int, margin: float,
                   sigma_v: wp.array(dtype=float), lo: wp.array(dtype=float), hi: wp.array(dtype=float),
                   rng: wp.array(dtype=wp.uint32), x: wp.array2d(dtype=float), v: wp.array2d(dtype=float),
                   handicap: wp.array(dtype=float)):
    """Launched after the limb resets of a stage that searches the arms: each chosen particle
    (:func:`forearm_arm`) becomes the stage's centre (particle 0, which the (re-)diversification
    keeps there) with one forearm re-drawn: its arm's shoulder twist and elbow flexion uniform within
    the limits, the shoulder's swing kept, so the upper arm stays where the track has it and only the
    forearm's direction changes, over every direction it can take. A forearm the track has folded
    onto its upper arm (the elbow at its limit) or turned the wrong way about it is two large steps
    of these DOFs from the truth: no spread around the centre reaches it, a limb reset that re-draws
    the shoulder too loses the upper arm, and a hypothesis whose other DOFs are spread as well fits
    worse than the folded centre even where its forearm is right (docs/accuracy.md, Session 7).
    The copied DOFs start at rest (velocity 0); the other particles are untouched. Each re-drawn
    particle carries ``margin`` as its handicap through the stage (:func:`update_pbest`): it becomes
    the global best only where it fits better than the rest by that much, so that where two forearm
    poses fit about equally (real silhouettes) the track does not hop between them from frame to
    frame (docs/accuracy.md, Session 11); every other particle's handicap is 0."""
    p = wp.tid()
    arm = forearm_arm(p, forearm_every)
    row = mask_row(p, stage, cut)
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


@wp.func
def swap_particle(p: int, swap_every: int) -> bool:
    """Particle ``p`` takes the left/right-swapped hypothesis (:func:`swap_legs`): every
    ``swap_every``-th particle, offset 2 (:func:`every_nth`; 0: none)."""
    return every_nth(p, swap_every, 2)


@wp.kernel
def swap_legs(stage: int, masks: wp.array2d(dtype=float), cut: wp.vec3i, swap_every: int,
              x: wp.array2d(dtype=float), v: wp.array2d(dtype=float)):
    """Launched after the limb resets of a stage that searches the legs: the chosen particles
    (:func:`swap_particle`) exchange the left and right legs' DOFs (flexion, abduction, twist, knee;
    the side factor of the body model makes the same values mirror images), positions and
    velocities. Seen from the side, two legs crossing in a walk cast one silhouette, and the track
    can come out of it with the legs swapped; no small step of the swarm leads back, but this
    discrete one does, and it is taken only where it fits better. Each swapped particle is a sample
    around the swapped centre, because the sampling is the same for both legs."""
    p = wp.tid()
    row = mask_row(p, stage, cut)
    if swap_particle(p, swap_every):
        l0 = LIMB_DOF0 + 2 * LIMB_DOFS
        r0 = LIMB_DOF0 + 3 * LIMB_DOFS
        for j in range(LIMB_DOFS):
            if masks[row, l0 + j] > 0.0 and masks[row, r0 + j] > 0.0:
                xl = x[p, l0 + j]
                vl = v[p, l0 + j]
                x[p, l0 + j] = x[p, r0 + j]
                v[p, l0 + j] = v[p, r0 + j]
                x[p, r0 + j] = xl
                v[p, r0 + j] = vl
