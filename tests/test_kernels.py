"""Every PSO kernel on Warp's CPU device against the numpy reference (trackerd.track.reference, trackerd.model.body)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import warp as wp

from trackerd.track import geometry
from trackerd.track import reference as ref
from trackerd.model.body import (DOF_INDEX, DOF_LOWER, DOF_UPPER, NDOF, BodyDims, forward_kinematics, neutral_pose)
from trackerd.model.camera import Camera
from trackerd.track.kernels import fitness as kfit
from trackerd.track.kernels import project as kproj
from trackerd.track.kernels import swarm as kswarm
from trackerd.track.config import INNER_CONES, paper_config
from trackerd.track.engine import Sampling, SwarmEngine

ONE_GROUP = int(kswarm.NOCUT)   # a swarm of one particle group

DEV = "cpu"


def random_states(rng, n, body=BodyDims(), spread=0.6):
    base = neutral_pose(body)
    s = base + rng.normal(0.0, spread, (n, NDOF)) * (DOF_UPPER - DOF_LOWER) / 6.0
    s[:, :2] = rng.uniform(-0.5, 0.5, (n, 2))
    s[:, 2] = rng.uniform(0.8, 1.1, n)
    s[:, 3] = rng.uniform(-np.pi, np.pi, n)
    return np.clip(s, DOF_LOWER, DOF_UPPER)


def random_rig(rng, n=3, w=96, h=64):
    cams = []
    for i in range(n):
        a = rng.uniform(0, 2 * np.pi)
        eye = [rng.uniform(3.0, 5.0) * np.cos(a), rng.uniform(3.0, 5.0) * np.sin(a), rng.uniform(1.0, 2.8)]
        dist = [rng.uniform(-0.08, 0.08), rng.uniform(-0.02, 0.02), rng.uniform(-2e-3, 2e-3),
                rng.uniform(-2e-3, 2e-3), 0.0]
        cams.append(Camera.looking_at(f"cam{i}", eye, [rng.uniform(-.3, .3), rng.uniform(-.3, .3), 1.0], w, h,
                                      rng.uniform(45, 75), dist=dist))
    return cams


def observations_for(rng, cams, body, state, blobs=True, dmax=15.0):
    """Silhouettes = the model of ``state`` plus random blobs; distance map of the silhouette edges."""
    quads, ok = geometry.project_trapezoids(state, body, cams)
    sils, dists = [], []
    for c, cam in enumerate(cams):
        sil = geometry.model_mask(quads[0, c], ok[0, c], cam.width, cam.height)[0].astype(np.uint8)
        if blobs:
            for _ in range(3):
                cv2.circle(sil, (int(rng.integers(0, cam.width)), int(rng.integers(0, cam.height))),
                           int(rng.integers(2, 10)), 1, -1)
        edge = sil - cv2.erode(sil, np.ones((3, 3), np.uint8))
        d = cv2.distanceTransform((1 - edge).astype(np.uint8), cv2.DIST_L2, 3)
        sils.append(sil)
        dists.append(np.clip(d / dmax, 0, 1).astype(np.float32))
    return np.stack(sils), np.stack(dists)


def test_forward_kinematics_kernel_matches_numpy():
    rng = np.random.default_rng(1)
    body = BodyDims().scaled(1.07)
    states = random_states(rng, 64, body)
    x = wp.array(states.astype(np.float32), dtype=float, device=DEV)
    a = wp.zeros((64, 11), dtype=wp.vec3, device=DEV)
    b = wp.zeros((64, 11), dtype=wp.vec3, device=DEV)
    j = wp.zeros((64, 16), dtype=wp.vec3, device=DEV)
    # every particle its own body: half the particles a longer-legged, narrower one
    other = BodyDims(upper_leg_len=0.5, lower_leg_len=0.47, hip_half_width=0.07, shoulder_half_width=0.17)
    rows = np.tile(body.as_vector(), (64, 1))
    rows[32:] = other.as_vector()
    wp.launch(kproj.forward_kinematics_chains, dim=(5, 64), inputs=[x, wp.array(rows.astype(np.float32),
                                                                       dtype=float, device=DEV), a, b, j], device=DEV)
    for sl, bd in ((slice(0, 32), body), (slice(32, 64), other)):
        fk = forward_kinematics(states[sl], bd)
        assert np.abs(a.numpy()[sl] - fk.A).max() < 1e-5
        assert np.abs(b.numpy()[sl] - fk.B).max() < 1e-5
        assert np.abs(j.numpy()[sl] - fk.joints).max() < 1e-5


def test_evaluate_bodies_scores_each_pose_with_its_own_body():
    """evaluate_bodies: the end-to-end reference fitness of each (pose, body) pair; the swarm's body
    is unchanged afterwards; the true body explains the silhouettes better than a wrong one."""
    rng = np.random.default_rng(12)
    truth_body = BodyDims(upper_leg_len=0.49, lower_leg_len=0.47, upper_arm_len=0.32, lower_arm_len=0.30)
    cams = random_rig(rng, 3)
    truth = random_states(rng, 1, truth_body, spread=0.3)[0]
    sils, dists = observations_for(rng, cams, truth_body, truth)
    bodies = [truth_body, BodyDims(), BodyDims().scaled(0.9), truth_body.scaled(1.1)]
    eng = SwarmEngine(cams, BodyDims(), paper_config(8, 1), device=DEV, use_graph=False)
    eng.set_observations(sils, dists)
    before = eng.evaluate_states(np.tile(truth, (4, 1)))[0]
    F, iou = eng.evaluate_bodies(np.tile(truth, (4, 1)), np.stack([b.as_vector() for b in bodies]))
    for k, bd in enumerate(bodies):
        Fr = ref.fitness(truth[None], bd, cams, sils, dists)[0]
        assert abs(F[k] - Fr[0]) < 1e-3, (k, F[k], Fr[0])
    assert F[0] == F.min() and F[0] < F[1] - 0.01
    assert np.array_equal(eng.evaluate_states(np.tile(truth, (4, 1)))[0], before)
    with pytest.raises(ValueError, match="as many"):
        eng.evaluate_bodies(np.tile(truth, (4, 1)), np.stack([b.as_vector() for b in bodies[:3]]))


def test_projection_kernel_matches_reference():
    rng = np.random.default_rng(2)
    body = BodyDims()
    cams = random_rig(rng, 4)
    states = random_states(rng, 32, body)
    eng = SwarmEngine(cams, body, paper_config(32, 1), device=DEV, use_graph=False)
    eng.set_observations(*observations_for(rng, cams, body, states[0]))
    eng.evaluate_states(states)
    q, ok = eng.projected()
    qr, okr = geometry.project_trapezoids(states, body, cams)
    assert np.array_equal(ok, okr)
    assert np.abs(q[ok] - qr[ok]).max() < 2e-3   # pixels, float32 vs float64


@pytest.mark.parametrize("w1,w2", [(1.0, 1.0), (0.7, 0.3), (2.0, 0.5)])
def test_fitness_kernel_matches_reference_exact_counts(w1, w2):
    rng = np.random.default_rng(int(w1 * 10 + w2 * 100))
    body = BodyDims()
    cams = random_rig(rng, 3)
    truth = random_states(rng, 1, body)[0]
    sils, dists = observations_for(rng, cams, body, truth)
    states = np.concatenate([truth[None], truth + rng.normal(0, 0.05, (11, NDOF)), random_states(rng, 12, body)])
    states = np.clip(states, DOF_LOWER, DOF_UPPER)
    eng = SwarmEngine(cams, body, paper_config(len(states), 1, w1=w1, w2=w2), device=DEV, use_graph=False)
    valid = np.array([1, 1, 1])
    eng.set_observations(sils, dists, valid)
    F, cf, counts, iou = eng.evaluate_states(states)
    # the reference rasterises the kernel's own float32 corners, so pixel counts must agree exactly
    quads, ok = eng.projected()
    n = len(states)
    for p in range(n):
        for c in range(3):
            m, o, e, ds = ref.rasterize_counts(quads[p, c], ok[p, c], sils[c], dists[c])
            assert tuple(counts[p, c]) == (m, o, e), (p, c)
            area = int(sils[c].sum())
            assert cf[p, c] == pytest.approx(ref.camera_fitness(m, o, e, ds, area, w1, w2), abs=1e-5)
    # and the end-to-end reference (float64 projection) agrees on fitness
    Fr, cfr, countsr, iour = ref.fitness(states, body, cams, sils, dists, w1, w2)
    assert np.abs(F - Fr).max() < 1e-3
    assert np.abs(F - cf.mean(axis=1)).max() < 1e-6
    assert np.abs(iou - iour).max() < 1e-2
    assert F[0] < np.median(F)   # the true pose explains the silhouettes best


@pytest.mark.parametrize("samples", [5, 8])
def test_inner_edges_kernel_matches_reference_exact_counts(samples):
    mask = INNER_CONES
    rng = np.random.default_rng(40 + samples)
    body = BodyDims()
    cams = random_rig(rng, 3)
    truth = random_states(rng, 1, body)[0]
    sils, dists = observations_for(rng, cams, body, truth)
    states = np.concatenate([truth[None], random_states(rng, 31, body, spread=1.0)])
    eng = SwarmEngine(cams, body, paper_config(len(states), 1, inner_edges=samples), device=DEV, use_graph=False)
    eng.set_observations(sils, dists, np.ones(3))
    F, cf, counts, _ = eng.evaluate_states(states)
    quads, ok, depth = eng.projected(depth=True)
    inner_total = 0
    for p in range(len(states)):
        for c in range(3):
            m, o, e, ds = ref.rasterize_counts(quads[p, c], ok[p, c], sils[c], dists[c], depth=depth[p, c],
                                               inner=samples, inner_mask=mask)
            assert tuple(counts[p, c]) == (m, o, e), (p, c)
            assert cf[p, c] == pytest.approx(ref.camera_fitness(m, o, e, ds, int(sils[c].sum()), 1.0, 1.0),
                                             abs=1e-5)
            inner_total += ref.inner_edge_samples(quads[p, c], ok[p, c], depth[p, c], dists[c], samples, mask)[0]
    assert inner_total > 20          # the random poses do put arms in front of other cones
    # the depths are the cameras' z of the cone axis ends
    fk = forward_kinematics(states, body)
    for c, cam in enumerate(cams):
        assert np.abs(depth[:, c, :, 0] - cam.world_to_camera(fk.A)[..., 2]).max() < 1e-4
    # end to end against the float64 reference
    Fr = ref.fitness(states, body, cams, sils, dists, inner=samples, inner_mask=mask)[0]
    assert np.abs(F - Fr).max() < 1e-3


def _arm_across_torso(body, elbow):
    s = neutral_pose(body)
    s[3] = 0.0                                    # facing +x
    s[DOF_INDEX["l_shoulder_flex"]] = 0.5
    s[DOF_INDEX["l_elbow_flex"]] = elbow
    s[DOF_INDEX["l_shoulder_twist"]] = -1.2   # the forearm swings in front of the belly
    s[DOF_INDEX["l_shoulder_abd"]] = 0.0
    return s


def _forearm_scene():
    """One camera facing a forearm across the torso, the true elbow and a wrong one: (body, camera,
    truth, wrong, quads, ok, depths of both poses, the true pose's silhouette)."""
    body = BodyDims()
    cam = Camera.looking_at("front", [3.5, 0.3, 1.2], [0.0, 0.0, 1.0], 160, 120, 50.0)
    truth = _arm_across_torso(body, 1.6)
    wrong = _arm_across_torso(body, 2.1)
    quads, ok, depth = geometry.project_trapezoids(np.stack([truth, wrong]), body, [cam], return_depth=True)
    sil = geometry.model_mask(quads[0, 0], ok[0, 0], cam.width, cam.height)[0].astype(np.uint8)
    return body, cam, truth, wrong, quads, ok, depth, sil


def test_inner_edges_see_a_forearm_in_front_of_the_torso():
    """The silhouette cannot tell where a forearm in front of the torso is; the inner edges can.
    Observation: the silhouette of the true pose and a distance map of every cone's own outline (what
    Canny finds on clothes of different colours)."""
    body, cam, truth, wrong, quads, ok, depth, sil = _forearm_scene()
    sil_w = geometry.model_mask(quads[1, 0], ok[1, 0], cam.width, cam.height)[0].astype(np.uint8)
    assert int((sil != sil_w).sum()) <= 3         # the two poses have (almost) the same silhouette
    edges = np.zeros_like(sil)
    for s in range(11):
        one = np.zeros(11, bool)
        one[s] = True
        m = geometry.model_mask(quads[0, 0], one, cam.width, cam.height)[0].astype(np.uint8)
        edges |= m - cv2.erode(m, np.ones((3, 3), np.uint8))
    d = cv2.distanceTransform((1 - edges).astype(np.uint8), cv2.DIST_L2, 3)
    dist = np.clip(d / 15.0, 0, 1).astype(np.float32)
    fit = {}
    for inner in (0, 8):
        eng = SwarmEngine([cam], body, paper_config(2, 1, inner_edges=inner), device=DEV, use_graph=False)
        eng.set_observations(sil[None], dist[None], [1])
        fit[inner] = eng.evaluate_states(np.stack([truth, wrong]))[0]
    n_true = ref.inner_edge_samples(quads[0, 0], ok[0, 0], depth[0, 0], dist, 8)[0]
    assert n_true >= 8                            # the forearm's sides are sampled
    gap0 = fit[0][1] - fit[0][0]
    gap8 = fit[8][1] - fit[8][0]
    assert gap8 > 0.002 and gap8 > 5 * abs(gap0), (fit[0], fit[8])


def _painted(quads, ok, depth, cam, colours, background=(90, 110, 100)):
    """A BGR image of the model with cone s painted colours[s], nearer cones over farther ones."""
    img = np.zeros((cam.height, cam.width, 3), np.uint8)
    img[:] = background
    for s in np.argsort(-depth.mean(axis=1)):          # far to near
        one = np.zeros(len(ok), bool)
        one[s] = ok[s]
        img[geometry.model_mask(quads, one, cam.width, cam.height)[0]] = colours[s]
    return img


@pytest.mark.parametrize("along,tau,w3", [(3, 0.08, 1.0), (4, 0.2, 2.0)])
def test_appearance_kernel_matches_reference(along, tau, w3):
    rng = np.random.default_rng(60 + along)
    body = BodyDims()
    cams = random_rig(rng, 3)
    truth = random_states(rng, 1, body)[0]
    sils, dists = observations_for(rng, cams, body, truth)
    colours = rng.integers(20, 250, (11, 3))
    quads_t, ok_t, depth_t = geometry.project_trapezoids(truth[None], body, cams, return_depth=True)
    images = np.stack([_painted(quads_t[0, c], ok_t[0, c], depth_t[0, c], cam, colours)
                       for c, cam in enumerate(cams)])
    images = np.clip(images + rng.normal(0, 6, images.shape), 0, 255).astype(np.uint8)
    models = geometry.chromaticity(colours)
    enabled = np.ones(11, bool)
    enabled[[0, 7]] = False                               # cones without a model are not sampled
    mask = sum(1 << s for s in range(11) if enabled[s])
    states = np.concatenate([truth[None], random_states(rng, 23, body, spread=1.0)])
    base = SwarmEngine(cams, body, paper_config(len(states), 1), device=DEV, use_graph=False)
    base.set_observations(sils, dists, np.ones(3))
    cf0 = base.evaluate_states(states)[1]
    eng = SwarmEngine(cams, body, paper_config(len(states), 1, appearance=w3, appearance_samples=along,
                                               appearance_tau=tau), device=DEV, use_graph=False)
    eng.set_appearance(models, enabled)
    eng.set_observations(sils, dists, np.ones(3), images)
    F, cf, counts, _ = eng.evaluate_states(states)
    quads, ok, depth = eng.projected(depth=True)
    f3s = []
    for p in range(len(states)):
        for c in range(3):
            # the sampled cones with a colour
            f3 = ref.appearance_score(quads[p, c], ok[p, c], depth[p, c], geometry.chromaticity(images[c]),
                                      sils[c], models, along, tau, cone_mask=mask)
            f3s.append(f3)
            assert cf[p, c] == pytest.approx(1.0 - (1.0 - cf0[p, c]) * f3 ** w3, abs=2e-5), (p, c)
    f3s = np.array(f3s).reshape(len(states), 3)
    assert f3s[0].mean() > f3s[1:].mean() + 0.1           # the painted truth matches its colours best
    assert len(np.unique(np.round(f3s, 4))) > 40          # real, varied scores (not a constant)
    # no cone with a colour: the fitness is the paper's
    off = SwarmEngine(cams, body, paper_config(len(states), 1, appearance=w3), device=DEV, use_graph=False)
    off.set_appearance(models, np.zeros(11, bool))
    off.set_observations(sils, dists, np.ones(3), images)
    assert np.allclose(off.evaluate_states(states)[1], cf0, atol=1e-6)


def test_appearance_sees_a_forearm_the_silhouette_cannot():
    """A forearm in front of the torso, skin against a shirt: the silhouette and its outline can't tell
    where it is; the appearance term can, and without colour models it changes nothing."""
    body, cam, truth, wrong, quads, ok, depth, sil = _forearm_scene()
    edge = sil - cv2.erode(sil, np.ones((3, 3), np.uint8))
    dist = np.clip(cv2.distanceTransform((1 - edge).astype(np.uint8), cv2.DIST_L2, 3) / 15.0, 0, 1)
    shirt, skin, trousers = (40, 40, 190), (140, 170, 225), (60, 50, 40)
    colours = np.array([trousers, shirt, skin, shirt, skin, shirt, skin] + [trousers] * 4)
    img = _painted(quads[0, 0], ok[0, 0], depth[0, 0], cam, colours)
    eng = SwarmEngine([cam], body, paper_config(2, 1, appearance=1.0), device=DEV, use_graph=False)
    eng.set_observations(sil[None], dist[None].astype(np.float32), [1], img[None])
    plain = eng.evaluate_states(np.stack([truth, wrong]))[0]
    eng.set_appearance(geometry.chromaticity(colours), np.ones(11, bool))
    fit = eng.evaluate_states(np.stack([truth, wrong]))[0]
    base = SwarmEngine([cam], body, paper_config(2, 1), device=DEV, use_graph=False)
    base.set_observations(sil[None], dist[None].astype(np.float32), [1])
    f0 = base.evaluate_states(np.stack([truth, wrong]))[0]
    assert np.allclose(plain, f0, atol=1e-6)              # no models yet: the paper's fitness
    assert fit[1] - fit[0] > 0.02 and fit[1] - fit[0] > 10 * abs(f0[1] - f0[0]), (f0, fit)


def test_appearance_ignores_the_colours_off_the_silhouette():
    """A wall in the skin's colour (a pink wall behind a bare arm) must not pull a forearm off the
    person: the samples off the silhouette score as hidden, so the fitness of every pose is the same
    whatever colour the background has, and a forearm held out over the wall gains nothing from it."""
    rng = np.random.default_rng(61)
    body = BodyDims()
    cams = random_rig(rng, 3)
    truth = random_states(rng, 1, body)[0]
    sils, dists = observations_for(rng, cams, body, truth, blobs=False)
    shirt, skin, trousers = (40, 40, 190), (140, 170, 225), (60, 50, 40)
    colours = np.array([trousers, shirt, skin, shirt, skin, shirt, skin] + [trousers] * 4)
    quads_t, ok_t, depth_t = geometry.project_trapezoids(truth[None], body, cams, return_depth=True)
    states = np.concatenate([truth[None], random_states(rng, 15, body, spread=1.0)])
    fits = []
    for wall in (skin, (200, 90, 30)):
        images = np.stack([_painted(quads_t[0, c], ok_t[0, c], depth_t[0, c], cam, colours, background=wall)
                           for c, cam in enumerate(cams)])
        eng = SwarmEngine(cams, body, paper_config(len(states), 1, appearance=1.0), device=DEV, use_graph=False)
        eng.set_appearance(geometry.chromaticity(colours), np.ones(11, bool))
        eng.set_observations(sils, dists, np.ones(3), images)
        fits.append(eng.evaluate_states(states)[1])
    assert np.allclose(fits[0], fits[1], atol=1e-6)       # the wall's colour changes nothing
    assert fits[0][0].mean() < fits[0][1:].mean()         # the painted truth still scores best


def test_fitness_counts_pixels_once_and_uses_only_valid_cameras():
    rng = np.random.default_rng(5)
    body = BodyDims()
    cams = random_rig(rng, 2)
    state = neutral_pose(body)
    sils, dists = observations_for(rng, cams, body, state, blobs=False)
    eng = SwarmEngine(cams, body, paper_config(1, 1), device=DEV, use_graph=False)
    eng.set_observations(sils, dists, [1, 0])
    F, cf, counts, iou = eng.evaluate_states(state[None])
    # overlapping cones (pelvis/torso/thighs) counted once: model pixels == silhouette pixels == overlap
    assert counts[0, 0, 0] == counts[0, 0, 1] == int(sils[0].sum())
    assert iou[0, 0] == pytest.approx(1.0)
    assert cf[0, 0] == pytest.approx(0.0, abs=1e-6)
    assert F[0] == pytest.approx(cf[0, 0])     # camera 1 is invalid and ignored


@pytest.mark.parametrize("w", [7, 13, 16, 17, 480])
def test_prepare_observation_prefix_sums(w):
    rng = np.random.default_rng(3)
    sil = (rng.random((2, 7, w)) > 0.6).astype(np.uint8)
    pref = wp.zeros((2, 7, w + 1), dtype=wp.int32, device=DEV)
    chunks = wp.zeros((2, 7, kfit.PREFIX_CHUNKS), dtype=wp.int32, device=DEV)
    area = wp.zeros(2, dtype=wp.int32, device=DEV)
    s = wp.array(sil, dtype=wp.uint8, device=DEV)
    wp.launch(kfit.row_chunk_sums, dim=(2, 7, kfit.PREFIX_CHUNKS), inputs=[s, chunks, area], device=DEV)
    wp.launch(kfit.row_prefix, dim=(2, 7, kfit.PREFIX_CHUNKS), inputs=[s, chunks, pref], device=DEV)
    expect = np.concatenate([np.zeros((2, 7, 1), int), np.cumsum(sil, axis=2)], axis=2)
    assert np.array_equal(pref.numpy(), expect)
    assert np.array_equal(area.numpy(), sil.reshape(2, -1).sum(1))


def test_global_best_is_argmin():
    rng = np.random.default_rng(4)
    for n in (1, 7, 300, 1000):
        f = rng.permutation(n).astype(np.float32) / n + 0.01
        key = wp.zeros(1, dtype=wp.uint64, device=DEV)
        wp.launch(kswarm.reset_best, dim=1, inputs=[key], device=DEV)
        wp.launch_tiled(kswarm.global_best, dim=[n], inputs=[wp.array(f, dtype=float, device=DEV), key],
                        block_dim=1, device=DEV)
        assert int(key.numpy()[0]) & 0xFFFFFFFF == int(np.argmin(f))


def _random_swarm(rng, P, K, v_sd, pbest_sd, vmax):
    """Limits, positions, velocities, personal bests, K iterations' uniforms and the velocity clamp
    of a random swarm (float32) for the update kernel's tests."""
    lo, hi = DOF_LOWER.astype(np.float32), DOF_UPPER.astype(np.float32)
    x = np.clip(random_states(rng, P), lo, hi).astype(np.float32)
    v = rng.normal(0, v_sd, (P, NDOF)).astype(np.float32)
    pbest = np.clip(x + rng.normal(0, pbest_sd, x.shape), lo, hi).astype(np.float32)
    r = rng.random((P, K * 2 * NDOF)).astype(np.float32)
    return lo, hi, x, v, pbest, r, np.full(NDOF, vmax, np.float32)


def test_update_swarm_matches_formula_and_limits():
    rng = np.random.default_rng(6)
    P, K = 50, 3
    lo, hi, x, v, pbest, r, vmax = _random_swarm(rng, P, K, 0.3, 0.5, 0.4)
    g = 17
    key = wp.array(np.array([(123 << 32) | g], dtype=np.uint64), dtype=wp.uint64, device=DEV)
    xw, vw = wp.array(x, dtype=float, device=DEV), wp.array(v, dtype=float, device=DEV)
    k, w, c1, c2 = 1, 0.7, 1.5, 1.5
    arr = lambda a: wp.array(a, dtype=float, device=DEV)
    masks = wp.array(np.ones((1, NDOF), np.float32), dtype=float, device=DEV)
    wp.launch(kswarm.update_swarm, dim=P, inputs=[k, masks, ONE_GROUP, w, c1, c2, 0.0, arr(vmax), arr(lo), arr(hi), arr(r), key, _no_groups(),
                                                   arr(pbest), xw, vw], device=DEV)
    r1 = r[:, k * 2 * NDOF:k * 2 * NDOF + NDOF]
    r2 = r[:, k * 2 * NDOF + NDOF:(k + 1) * 2 * NDOF]
    ve = np.clip(w * v + c1 * r1 * (pbest - x) + c2 * r2 * (pbest[g] - x), -vmax, vmax)
    xe = x + ve
    out = (xe < lo) | (xe > hi)
    xe = np.clip(xe, lo, hi)
    ve[out] = 0.0
    assert np.abs(xw.numpy() - xe).max() < 1e-5
    assert np.abs(vw.numpy() - ve).max() < 1e-5
    assert np.all(xw.numpy() >= lo) and np.all(xw.numpy() <= hi)


@pytest.mark.parametrize("with_prior", [False, True])
def test_update_pbest_adds_handicap_and_pose_prior_but_fit_is_the_fitness(with_prior):
    """pbest_f = F + handicap + sum w (x - rest)^2 where that improves on pbest_f (positions and
    per-camera values copied), F the mean over the valid cameras; fit = F alone; record_history
    and finish_frame report the global best's F without the handicap or the prior."""
    rng = np.random.default_rng(14)
    P, C = 30, 3
    x = random_states(rng, P).astype(np.float32)
    cam_fit = rng.random((P, C)).astype(np.float32)
    cam_iou = rng.random((P, C)).astype(np.float32)
    valid = np.array([1, 0, 1], np.int32)
    handicap = np.where(np.arange(P) % 3 == 0, 0.01, 0.0).astype(np.float32)
    rest = neutral_pose(BodyDims()).astype(np.float32)
    prior = np.zeros(NDOF, np.float32)
    if with_prior:
        prior[[DOF_INDEX["torso_twist"], DOF_INDEX["l_hip_twist"], DOF_INDEX["r_elbow_flex"]]] = [0.2, 0.05, 0.1]
    old_f = np.where(np.arange(P) % 2 == 0, 1.0e30, 0.5).astype(np.float32)   # half have a pbest to beat
    old_pbest = random_states(rng, P).astype(np.float32)
    arr = lambda a, t=float: wp.array(a, dtype=t, device=DEV)
    pbest, pbest_f = arr(old_pbest), arr(old_f)
    fit = wp.zeros(P, dtype=float, device=DEV)
    pcf, pci = arr(np.zeros((P, C), np.float32)), arr(np.zeros((P, C), np.float32))
    wp.launch(kswarm.update_pbest, dim=P, inputs=[arr(cam_fit), arr(cam_iou), arr(valid, wp.int32), arr(x),
                                                  arr(handicap), arr(prior), arr(rest), fit, pbest, pbest_f,
                                                  pcf, pci], device=DEV)
    F = cam_fit[:, valid > 0].mean(axis=1)
    pen = ((x - rest) ** 2 * prior).sum(axis=1)
    total = F + handicap + pen
    better = total < old_f
    assert better.any() and (~better).any()
    assert np.allclose(fit.numpy(), F, atol=1e-6)
    assert np.allclose(pbest_f.numpy(), np.where(better, total, old_f), atol=1e-6)
    assert np.array_equal(pbest.numpy(), np.where(better[:, None], x, old_pbest))
    assert np.array_equal(pcf.numpy()[better], cam_fit[better]) and np.all(pcf.numpy()[~better] == 0)
    if with_prior:
        assert pen.max() > 1e-3
    g = int(np.argmin(pbest_f.numpy()))
    key = wp.array(np.array([g], dtype=np.uint64), dtype=wp.uint64, device=DEV)
    history = wp.zeros(2, dtype=float, device=DEV)
    wp.launch(kswarm.record_history, dim=1, inputs=[key, pbest, pbest_f, arr(handicap), arr(prior), arr(rest), 1,
                                                    history], device=DEV)
    out = wp.zeros(NDOF + 1 + 2 * C, dtype=float, device=DEV)
    prev, prev2 = arr(np.zeros(NDOF, np.float32)), arr(np.zeros(NDOF, np.float32))
    wp.launch(kswarm.finish_frame, dim=1, inputs=[key, pbest, pbest_f, arr(handicap), arr(prior), arr(rest), pcf, pci,
                                                  prev, prev2, out], device=DEV)
    f_g = pbest_f.numpy()[g] - handicap[g] - ((pbest.numpy()[g] - rest) ** 2 * prior).sum()
    assert abs(history.numpy()[1] - f_g) < 1e-6 and abs(out.numpy()[NDOF] - f_g) < 1e-6
    if better[g]:
        assert abs(f_g - F[g]) < 1e-6
    assert np.array_equal(out.numpy()[:NDOF], pbest.numpy()[g]) and np.array_equal(prev.numpy(), pbest.numpy()[g])


def _masked_step(x, v, pbest, social, r, k, w, c1, c2, vmax, lo, hi, mask):
    """numpy: iteration k's PSO step of the searched DOFs (mask), social pull towards ``social``
    (per particle), clamped, within the limits (velocity 0 where a limit stops it)."""
    r1 = r[:, k * 2 * NDOF:k * 2 * NDOF + NDOF]
    r2 = r[:, k * 2 * NDOF + NDOF:(k + 1) * 2 * NDOF]
    ve = mask * np.clip(w * v + c1 * r1 * (pbest - x) + c2 * r2 * (social - x), -vmax, vmax)
    xe = x + ve
    out = (xe < lo) | (xe > hi)
    ve[out] = 0.0
    return np.clip(xe, lo, hi), ve


def _group_masks():
    """Two cooperative groups as (2, NDOF) float32 that share the spine: trunk and legs; arms and spine."""
    from trackerd.track.config import cooperative_masks
    return cooperative_masks([["position", "orientation", "spine", "legs"], ["arms", "spine"]]).astype(np.float32)


def _no_groups():
    """update_swarm's group_key outside a cooperative stage (not read there)."""
    return wp.array(np.full(2, np.iinfo(np.uint64).max, np.uint64), dtype=wp.uint64, device=DEV)


def test_update_swarm_cooperative_groups_search_their_dofs_in_the_bests_context():
    """cut > 0: particles below it step their group's DOFs (row 0) by the PSO formula, the rest row
    1's, the social pull towards the group's own best; the DOFs a group does not search take the
    other group's best's values, velocity 0."""
    rng = np.random.default_rng(26)
    P, K, split = 40, 3, 15
    lo, hi, x, v, pbest, r, vmax = _random_swarm(rng, P, K, 0.3, 0.5, 0.4)
    g, g0, g1 = 31, 4, 31                    # the global best in the second group; the groups' bests
    key = wp.array(np.array([(99 << 32) | g], dtype=np.uint64), dtype=wp.uint64, device=DEV)
    gkey = wp.array(np.array([(120 << 32) | g0, (99 << 32) | g1], dtype=np.uint64), dtype=wp.uint64, device=DEV)
    xw, vw = wp.array(x, dtype=float, device=DEV), wp.array(v, dtype=float, device=DEV)
    k, w, c1, c2 = 2, 0.5, 1.0, 2.0
    arr = lambda a: wp.array(a, dtype=float, device=DEV)
    rows = _group_masks()
    wp.launch(kswarm.update_swarm, dim=P, inputs=[k, arr(rows), split, w, c1, c2, 0.0, arr(vmax), arr(lo),
                                                   arr(hi), arr(r), key, gkey, arr(pbest), xw, vw], device=DEV)
    first = np.arange(P)[:, None] < split
    mask = np.where(first, rows[0], rows[1])
    social = np.where(first, pbest[g0], pbest[g1])
    held_from = np.where(first, pbest[g1], pbest[g0])
    xe, ve = _masked_step(x, v, pbest, social, r, k, w, c1, c2, vmax, lo, hi, mask)
    held = mask == 0
    xe[held] = np.broadcast_to(held_from, xe.shape)[held]
    ve[held] = 0.0
    assert held[:split].any() and held[split:].any() and (~held[:split]).any() and (~held[split:]).any()
    assert np.abs(xw.numpy() - xe).max() < 1e-5
    assert np.abs(vw.numpy() - ve).max() < 1e-5


def test_group_best_finds_each_groups_arg_min():
    rng = np.random.default_rng(3)
    for P, split in ((40, 15), (300, 150), (7, 1)):
        f = rng.random(P).astype(np.float32)
        keys = wp.zeros(2, dtype=wp.uint64, device=DEV)
        wp.launch(kswarm.reset_keys, dim=2, inputs=[keys], device=DEV)
        wp.launch(kswarm.group_best, dim=P, inputs=[wp.array(f, dtype=float, device=DEV), split, keys], device=DEV)
        idx = keys.numpy() & 0xFFFFFFFF
        assert idx[0] == np.argmin(f[:split]) and idx[1] == split + np.argmin(f[split:])


def test_rediversify_cooperative_groups_draw_only_their_dofs():
    P, split = 400, 150
    center = neutral_pose(BodyDims()).astype(np.float32)
    center[DOF_INDEX["l_hip_flex"]] = center[DOF_INDEX["r_elbow_flex"]] = 0.5
    sigma = np.full(NDOF, 0.02, np.float32)
    arr = lambda a: wp.array(a, dtype=float, device=DEV)
    rng_state = wp.zeros(P, dtype=wp.uint32, device=DEV)
    wp.launch(kswarm.seed_rng, dim=P, inputs=[5, rng_state], device=DEV)
    x = wp.zeros((P, NDOF), dtype=float, device=DEV)
    v = wp.zeros((P, NDOF), dtype=float, device=DEV)
    pf = wp.zeros(P, dtype=float, device=DEV)
    rows = _group_masks()
    wp.launch(kswarm.rediversify, dim=P, inputs=[arr(center), arr(center), arr(np.zeros(NDOF)), arr(sigma),
                                                  arr(sigma * 0.5), arr(DOF_LOWER), arr(DOF_UPPER), 0, 1.0, 0.0,
                                                  arr(rows), split, rng_state, x, v, pf], device=DEV)
    xs, vs = x.numpy().copy(), v.numpy().copy()
    assert np.array_equal(xs[0], center)
    for group, sl in ((0, slice(1, split)), (1, slice(split, P))):
        searched = rows[group] > 0
        assert np.array_equal(xs[sl][:, ~searched], np.broadcast_to(center[~searched], xs[sl][:, ~searched].shape))
        assert np.all(vs[sl][:, ~searched] == 0.0)
        free = searched & (center - DOF_LOWER > 0.1) & (DOF_UPPER - center > 0.1)
        sd = xs[sl][:, free].std(axis=0)
        assert free.sum() >= 4 and np.all(np.abs(sd / 0.02 - 1) < 0.25)


def _coupled_pairs(kc):
    """(DOF, pelvis DOF, coefficient) of the trunk coupling: the spine's flexion, lateral bend and
    twist to the pelvis's pitch, roll and yaw."""
    return [(6, 4, kc), (7, 5, kc), (8, 3, kc)]


def _coupled_update_reference(x, v, pbest, g, r1, r2, w, c1, c2, kc, vmax, lo, hi, mask):
    """numpy: the PSO step in u = x + A x, A taking each pelvis DOF onto the DOFs coupled to it."""
    pairs = _coupled_pairs(kc)
    def to_u(a):
        u = a.copy()
        for d, q, c in pairs:
            u[..., d] = a[..., d] + c * mask[q] * mask[d] * a[..., q]
        return u
    xu, pu, gu = to_u(x), to_u(pbest), to_u(pbest[g])
    ve = mask * np.clip(w * v + c1 * r1 * (pu - xu) + c2 * r2 * (gu - xu), -vmax, vmax)
    un = xu + ve
    xe = un.copy()
    for d, q, c in pairs:
        xe[:, d] = un[:, d] - c * mask[q] * mask[d] * xe[:, q]
    out = (xe < lo) | (xe > hi)
    ve[out] = 0.0
    return np.clip(xe, lo, hi), ve


@pytest.mark.parametrize("stage_mask", ["all", "spine only"])
def test_update_swarm_with_trunk_coupling_matches_reference(stage_mask):
    rng = np.random.default_rng(16)
    P, K = 60, 2
    lo, hi, x, v, pbest, r, vmax = _random_swarm(rng, P, K, 0.2, 0.3, 0.3)
    mask = np.ones(NDOF, np.float32)
    if stage_mask == "spine only":
        mask[:6] = 0.0           # the pelvis held: the coupling changes nothing
    g, k, w, c1, c2, kc = 9, 1, 0.5, 1.0, 2.0, 0.7
    key = wp.array(np.array([(5 << 32) | g], dtype=np.uint64), dtype=wp.uint64, device=DEV)
    arr = lambda a: wp.array(a, dtype=float, device=DEV)
    xw, vw = arr(x), arr(v)
    wp.launch(kswarm.update_swarm, dim=P, inputs=[k, arr(mask[None, :]), ONE_GROUP, w, c1, c2, kc, arr(vmax), arr(lo),
                                                   arr(hi), arr(r), key, _no_groups(), arr(pbest), xw, vw], device=DEV)
    r1 = r[:, k * 2 * NDOF:k * 2 * NDOF + NDOF]
    r2 = r[:, k * 2 * NDOF + NDOF:(k + 1) * 2 * NDOF]
    xe, ve = _coupled_update_reference(x.astype(np.float64), v, pbest.astype(np.float64), g, r1, r2, w, c1, c2,
                                       kc, vmax, lo, hi, mask)
    assert np.abs(xw.numpy() - xe).max() < 1e-5
    assert np.abs(vw.numpy() - ve).max() < 1e-5
    if stage_mask == "spine only":
        xu, vu = _coupled_update_reference(x.astype(np.float64), v, pbest.astype(np.float64), g, r1, r2, w, c1,
                                           c2, 0.0, vmax, lo, hi, mask)
        assert np.abs(xe - xu).max() < 1e-6
    else:
        # coupled: pure pelvis steps (the bests differ from x in the pelvis and, to first order, in
        # nothing else) leave the torso's orientation (the u of the coupled DOFs)
        # unchanged where no limit is hit. Every particle at one pose, its bests that pose with the
        # pelvis turned and tilted and the spine compensated
        full = 1.0
        x2 = np.tile(np.clip(neutral_pose(BodyDims()), lo, hi), (P, 1)).astype(np.float32)
        x2[:, [18, 22]] = 0.3     # hips flexed a little, off their limits
        pb2 = x2.copy()
        pb2[:, 3:6] += np.array([0.2, 0.1, -0.1], np.float32)
        for d, q, c in _coupled_pairs(full):
            pb2[:, d] -= c * (pb2[:, q] - x2[:, q])
        xw2, vw2 = arr(x2), arr(np.zeros_like(v))
        wp.launch(kswarm.update_swarm, dim=P, inputs=[k, arr(mask[None, :]), ONE_GROUP, w, c1, c2, full, arr(vmax),
                                                       arr(lo), arr(hi), arr(r), key, _no_groups(), arr(pb2), xw2, vw2], device=DEV)
        xn = xw2.numpy()
        moved = [3, 4, 5] + [d for d, _, _ in _coupled_pairs(full)]
        inside = np.all((xn[:, moved] > lo[moved] + 1e-4) & (xn[:, moved] < hi[moved] - 1e-4), axis=1)
        assert inside.sum() > P // 3
        for d, q, c in _coupled_pairs(full):
            assert np.abs((xn[inside, d] + c * xn[inside, q]) - (x2[inside, d] + c * x2[inside, q])).max() < 1e-5
        assert np.abs(xn[inside, 3:6] - x2[inside, 3:6]).max() > 1e-3


def test_rediversify_with_pelvis_coupling_draws_the_torso_with_its_own_spread():
    P = 4000
    rng_state = wp.zeros(P, dtype=wp.uint32, device=DEV)
    center = neutral_pose(BodyDims()).astype(np.float32)
    center[[18, 22]] = 0.5     # hips flexed, away from their limits
    sigma = np.full(NDOF, 0.02, np.float32)
    sigma[3:6] = 0.05          # the pelvis spread larger than the others'
    arr = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device=DEV)
    ones = wp.array(np.ones((1, NDOF), np.float32), dtype=float, device=DEV)
    draws = {}
    for kc in (0.0, 1.0):
        wp.launch(kswarm.seed_rng, dim=P, inputs=[11, rng_state], device=DEV)
        x = wp.zeros((P, NDOF), dtype=float, device=DEV)
        v = wp.zeros((P, NDOF), dtype=float, device=DEV)
        pf = wp.zeros(P, dtype=float, device=DEV)
        wp.launch(kswarm.rediversify, dim=P, inputs=[arr(center), arr(center), arr(np.zeros(NDOF)), arr(sigma),
                                                      arr(sigma * 0.5), arr(DOF_LOWER), arr(DOF_UPPER), 0, 1.0, kc,
                                                      ones, ONE_GROUP, rng_state, x, v, pf], device=DEV)
        draws[kc] = x.numpy().copy()
    a, b = draws[0.0], draws[1.0]
    assert np.array_equal(b[0], center)
    pairs = _coupled_pairs(1.0)
    coupled = [d for d, _, _ in pairs]
    others = [d for d in range(NDOF) if d not in coupled]
    assert np.array_equal(a[:, others], b[:, others])     # the same draw; only the coupled DOFs move
    # free of the limits: the spine's DOFs are drawn within wide limits
    for d, q, c in pairs:
        own = b[1:, d] + c * b[1:, q] - (center[d] + c * center[q])
        assert abs(own.std() / 0.02 - 1) < 0.1, (d, own.std())       # u: its own spread
        raw = a[1:, d] + c * a[1:, q] - (center[d] + c * center[q])
        assert raw.std() > 0.05                                      # uncoupled: the spreads add up


def test_rediversify_statistics():
    P = 4000
    rng_state = wp.zeros(P, dtype=wp.uint32, device=DEV)
    wp.launch(kswarm.seed_rng, dim=P, inputs=[7, rng_state], device=DEV)
    center = neutral_pose(BodyDims()).astype(np.float32)
    sigma = np.full(NDOF, 0.02, np.float32)
    arr = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device=DEV)
    x = wp.zeros((P, NDOF), dtype=float, device=DEV)
    v = wp.zeros((P, NDOF), dtype=float, device=DEV)
    pf = wp.zeros(P, dtype=float, device=DEV)
    ones = wp.array(np.ones((1, NDOF), np.float32), dtype=float, device=DEV)
    wp.launch(kswarm.rediversify, dim=P, inputs=[arr(center), arr(center), arr(np.zeros(NDOF)), arr(sigma),
                                                  arr(sigma * 0.5), arr(DOF_LOWER), arr(DOF_UPPER), 0, 1.0, 0.0, ones, ONE_GROUP, rng_state,
                                                  x, v, pf], device=DEV)
    xs = x.numpy().copy()   # on the CPU device .numpy() is a view
    assert np.array_equal(xs[0], center)                  # the previous best survives
    free = (center - DOF_LOWER > 0.1) & (DOF_UPPER - center > 0.1)
    sd = xs[1:, free].std(axis=0)
    assert np.all(np.abs(sd / 0.02 - 1) < 0.1)
    assert np.all(np.abs(xs[1:, free].mean(axis=0) - center[free]) < 0.002)
    assert np.all(xs >= DOF_LOWER.astype(np.float32)) and np.all(xs <= DOF_UPPER.astype(np.float32))
    assert np.all(pf.numpy() > 1e29)
    # a second draw is different (the state advanced)
    wp.launch(kswarm.rediversify, dim=P, inputs=[arr(center), arr(center), arr(np.zeros(NDOF)), arr(sigma),
                                                  arr(sigma * 0.5), arr(DOF_LOWER), arr(DOF_UPPER), 0, 1.0, 0.0, ones, ONE_GROUP, rng_state,
                                                  x, v, pf], device=DEV)
    assert not np.allclose(x.numpy()[1:], xs[1:])


def adapt_spread_ref(c1, c2, sigma0, factor, cap):
    """numpy reference of kernels/swarm.py adapt_spread: the spread's scale per DOF."""
    ch = np.asarray(c1, np.float64) - np.asarray(c2, np.float64)
    yaw = DOF_INDEX["root_yaw"]
    ch[yaw] = (ch[yaw] + np.pi) % (2 * np.pi) - np.pi
    with np.errstate(invalid="ignore"):
        scale = np.clip(factor * np.abs(ch) / sigma0, 1.0, cap)
    return np.where(np.isfinite(ch), scale, 1.0)


@pytest.mark.parametrize("factor,cap", [(1.0, 3.0), (2.0, 2.5)])
def test_adapt_spread_matches_reference(factor, cap):
    """The next frame's spreads: the configured ones x clip(factor |change| / sigma, 1, cap), the
    heading's change modulo 2 pi (a turn across +-pi is a small change), a NaN change: the configured."""
    rng = np.random.default_rng(5)
    sigma0 = rng.uniform(0.01, 0.1, NDOF).astype(np.float32)
    c2 = rng.uniform(-1, 1, NDOF).astype(np.float32)
    c1 = (c2 + rng.normal(0, 1, NDOF) * sigma0 * 2).astype(np.float32)
    yaw = DOF_INDEX["root_yaw"]
    c2[yaw], c1[yaw] = 3.10, -3.10                    # 0.083 rad across the wrap, not 6.2
    c1[DOF_INDEX["l_knee_flex"]] = np.nan
    arr = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device=DEV)
    out = [wp.zeros(NDOF, dtype=float, device=DEV) for _ in range(3)]
    wp.launch(kswarm.adapt_spread, dim=NDOF, inputs=[arr(c1), arr(c2), arr(sigma0), arr(0.25 * sigma0),
                                                     arr(2 * sigma0), factor, cap, *out], device=DEV)
    want = adapt_spread_ref(c1, c2, sigma0, factor, cap)
    np.testing.assert_allclose(out[0].numpy(), sigma0 * want, rtol=1e-5)
    np.testing.assert_allclose(out[1].numpy(), 0.25 * sigma0 * want, rtol=1e-5)
    np.testing.assert_allclose(out[2].numpy(), 2 * sigma0 * want, rtol=1e-5)
    assert want[yaw] == pytest.approx(np.clip(factor * 0.0832 / sigma0[yaw], 1, cap), rel=1e-2)
    assert want[DOF_INDEX["l_knee_flex"]] == 1.0 and (want > 1).any() and (want == 1).any()


def test_draw_uniforms_in_unit_interval():
    P, n = 64, 3 * 2 * NDOF
    st = wp.zeros(P, dtype=wp.uint32, device=DEV)
    wp.launch(kswarm.seed_rng, dim=P, inputs=[3, st], device=DEV)
    r = wp.zeros((P, n), dtype=float, device=DEV)
    wp.launch(kswarm.draw_uniforms, dim=(P, n), inputs=[st, r], device=DEV)
    a = r.numpy()
    assert a.min() >= 0.0 and a.max() < 1.0 and abs(a.mean() - 0.5) < 0.02


def _rig_and_obs(seed=8, w=96, h=64):
    rng = np.random.default_rng(seed)
    body = BodyDims()
    cams = random_rig(rng, 4, w, h)
    truth = neutral_pose(body, 0.1, -0.2, 0.4)
    truth[10], truth[14], truth[18], truth[21] = 0.5, -0.3, 0.3, 0.4
    return rng, body, cams, truth, observations_for(rng, cams, body, truth, blobs=False)


def test_graph_replay_equals_direct_launches():
    rng, body, cams, truth, (sils, dists) = _rig_and_obs()
    results = []
    for use_graph in (True, False):
        eng = SwarmEngine(cams, body, paper_config(24, 3), device=DEV, seed=11, use_graph=use_graph)
        eng.set_observations(sils, dists)
        eng.set_center(truth + 0.03)
        results.append([eng.run_frame() for _ in range(2)])
    assert results[0][0].fitness == results[1][0].fitness
    assert np.array_equal(results[0][1].state, results[1][1].state)


def test_pso_improves_on_the_start_pose():
    rng, body, cams, truth, (sils, dists) = _rig_and_obs(9)
    start = truth.copy()
    start[:3] += [0.06, -0.05, 0.03]
    start[10:18] += 0.25
    eng = SwarmEngine(cams, body, paper_config(64, 8), device=DEV, seed=1,
                      sampling=Sampling(sigma=np.full(NDOF, 0.05), sigma_v=np.full(NDOF, 0.01),
                                        vmax=np.full(NDOF, 0.05), motion=np.zeros(NDOF)))
    eng.set_observations(sils, dists)
    f0 = eng.evaluate_states(start[None])[0][0]
    eng.set_center(start)
    res = [eng.run_frame() for _ in range(6)]
    assert all(np.diff([r.fitness for r in res]) <= 1e-7)        # elitism: never worse
    assert all(np.diff(r.history).max() <= 1e-7 for r in res)      # gbest per iteration never worse
    assert res[-1].fitness < 0.6 * f0
    err0 = np.linalg.norm(forward_kinematics(start, body).joints - forward_kinematics(truth, body).joints, axis=1)
    err = np.linalg.norm(forward_kinematics(res[-1].state, body).joints - forward_kinematics(truth, body).joints,
                         axis=1)
    assert err.mean() < 0.6 * err0.mean()
