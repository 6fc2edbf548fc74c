"""The tracker end to end on model-rendered observations: automatic start, tracking, lost track."""
import numpy as np
import pytest

from trackerd.model.body import DOF_INDEX, forward_kinematics, get_body
from trackerd.errors import ConfigError
from trackerd.track.engine import cut_vector
from trackerd.track.tracker import Tracker, TrackerConfig, extent_scale, silhouette_center
from trackerd.records import Observation

from synthrig import model_observations, rig, walking_pose

ONE_GROUP = cut_vector(())   # a stage that is not cooperative

# the model-rendered observations (synthrig) have the silhouette's boundary as their only edges: no
# inner edges to sample (TrackerConfig.inner_edges 0, as edge_cue_warning asks)
FAST = dict(particles=120, iterations=8, init_particles=120, init_iterations=8, init_rounds=1, init_headings=4,
            init_bodies=("medium", "large"), init_scale="fitness", init_scales=(), fps=25, inner_edges=0)


def joint_error_mm(est, state, body):
    return float(np.linalg.norm(est.joints - forward_kinematics(state, body).joints, axis=1).mean() * 1000)


def test_silhouette_center_locates_the_person():
    body = get_body("medium")
    cams = rig()
    s = walking_pose(body, 0.0, x0=0.4, y0=-0.3)
    c = silhouette_center(cams, model_observations(s, body, cams))
    assert np.linalg.norm(c[:2] - s[:2]) < 0.1
    assert 0.6 < c[2] < 1.4


def test_automatic_start_then_tracking():
    """Three seeds (a 10-frame run is chaotic in the seed): each starts, then tracks; the median
    heading and joint errors are small and the right body preset wins."""
    body = get_body("medium")
    cams = rig()
    obs = [model_observations(walking_pose(body, f / 25), body, cams) for f in range(10)]
    yaw_errs, mean_errs, bodies = [], [], []
    for seed in (0, 1, 2):
        trk = Tracker(cams, "auto", TrackerConfig(**{**FAST, "init_bodies": ("medium", "large"), "seed": seed}))
        errs, states = [], []
        for f in range(10):
            est = trk.step(obs[f], f)
            states.append(est.tracking_state)
            errs.append(joint_error_mm(est, walking_pose(body, f / 25), body))
            assert np.all(np.isfinite(est.joints))
            assert est.frame == f and len(est.camera_fitness) == 4
        assert states[0] == "initializing" and set(states[1:]) == {"tracking"}
        yaw_errs.append(abs((trk.last_state[DOF_INDEX["root_yaw"]] - 0.8 + np.pi) % (2 * np.pi) - np.pi))
        mean_errs.append(np.mean(errs))
        bodies.append(trk.body.name)
        assert est.fitness < 0.25 and min(est.camera_overlap) > 0.6
    assert np.median(yaw_errs) < 0.3, yaw_errs
    assert np.median(mean_errs) < 60.0, mean_errs
    assert sum(b.startswith("medium") for b in bodies) >= 2, bodies   # the right preset among medium / large


def test_extent_scale_reads_the_body_scale_off_the_silhouettes():
    """The silhouettes of a body rendered 6 % larger than the model ask for a scale of 1.06 (to a
    pixel's worth of the person's height), of the same body for 1; a camera where the person is cut
    off at the image border gives no height."""
    body = get_body("medium")
    cams = rig()
    s = walking_pose(body, 0.2)
    big = s.copy()
    big[DOF_INDEX["root_z"]] *= 1.06
    obs = model_observations(big, body.scaled(1.06), cams)
    height_px = min(np.ptp(np.nonzero(o.silhouette)[0]) for o in obs)
    tol = 1.5 / height_px
    assert abs(extent_scale(cams, model_observations(s, body, cams), s, body) - 1.0) < tol
    assert abs(extent_scale(cams, obs, s, body) - 1.06) < tol
    # the same person, but three cameras see the head cut off by the image's top edge
    cut = [Observation(o.silhouette.copy(), o.edges, o.distance) for o in obs]
    for o in cut[1:]:
        top = np.nonzero(o.silhouette)[0].min()
        o.silhouette[:top + 5] = 0
        o.silhouette[0, np.nonzero(o.silhouette[top + 5])[0]] = 1     # ... and touching the border
    assert extent_scale(cams, cut, s, body, min_cameras=2) is None
    assert abs(extent_scale(cams, cut, s, body, min_cameras=1) - 1.06) < tol


def test_the_automatic_start_scales_the_body_to_the_silhouettes():
    """A person 10 % larger than the only preset: the start's extent scale finds the height to
    within 3 % (the fitness's variants, init_scale "fitness", reach 1.06 at most)."""
    body = get_body("medium").scaled(1.10)
    cams = rig(4, 480, 270)
    s = walking_pose(body, 0.0)
    obs = model_observations(s, body, cams)
    trk = Tracker(cams, "auto", TrackerConfig(**{**FAST, "init_bodies": ("medium",), "init_scale": "extent"}))
    est = trk.step(obs, 0)
    assert trk.initialized and trk.body.name.startswith("mediumx") and np.all(np.isfinite(est.joints))
    assert abs(trk.body.height / body.height - 1.0) < 0.03, trk.body.name


def test_no_person_keeps_initializing():
    body = get_body("medium")
    cams = rig(3, 120, 68)
    trk = Tracker(cams, body, TrackerConfig(**FAST))
    empty = [Observation(np.zeros((68, 120), np.uint8), np.zeros((68, 120), np.uint8), np.ones((68, 120), np.float32))
             for _ in cams]
    est = trk.step(empty, 0)
    assert est.tracking_state == "initializing" and not trk.initialized


def test_lost_track_is_detected_and_reinitialised():
    body = get_body("medium")
    cams = rig(4, 160, 90)
    cfg = TrackerConfig(**{**FAST, "lost_frames": 2, "lost_fitness": 0.5})
    trk = Tracker(cams, body, cfg)
    s = walking_pose(body, 0.0)
    trk.step(model_observations(s, body, cams), 0)
    assert trk.initialized
    # the person jumps 1.5 m away: the swarm can't follow, fitness is bad -> lost -> re-initialised
    far = walking_pose(body, 0.0, x0=-1.5, y0=1.2)
    states = [trk.step(model_observations(far, body, cams), f).tracking_state for f in range(1, 5)]
    assert "lost" in states
    assert states[-1] in ("initializing", "tracking")
    est = trk.step(model_observations(far, body, cams), 5)
    assert np.linalg.norm(est.state[:2] - far[:2]) < 0.15


def test_config_rejects_bad_values_naming_the_key():
    with pytest.raises(ConfigError, match="tracker.particles"):
        TrackerConfig.from_dict({"particles": 0}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.nonsense"):
        TrackerConfig.from_dict({"nonsense": 1}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.speed.arms"):
        TrackerConfig.from_dict({"speed": {"arms": -1}}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.init_scale: expected extent or fitness"):
        TrackerConfig.from_dict({"init_scale": "height"}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.init_scale_range"):
        TrackerConfig.from_dict({"init_scale_range": 1.5}, source="x.yaml")


def test_custom_schedule_stages_and_their_validation():
    from trackerd.model.body import DOF_NAMES
    from trackerd.track.tracker import schedule_stages
    st = schedule_stages([[3, ["position", "orientation", "spine"]], [4, ["legs"]], [2, ["l_arm", "spine"]],
                          [1, ["r_arm"]]], 10)
    assert [n for n, _ in st] == [3, 4, 2, 1]
    names = [{DOF_NAMES[i] for i in np.nonzero(m)[0]} for _, m in st]
    assert names[0] == set(DOF_NAMES[:10])
    assert names[1] == {d for d in DOF_NAMES if d[2:5] in ("hip", "kne")}
    assert names[2] == set(DOF_NAMES[6:10]) | {"l_shoulder_flex", "l_shoulder_abd", "l_shoulder_twist", "l_elbow_flex"}
    assert names[3] == {"r_shoulder_flex", "r_shoulder_abd", "r_shoulder_twist", "r_elbow_flex"}
    assert all(set(np.unique(m)) <= {0.0, 1.0} for _, m in st)
    # the stages must spend exactly the frame's iterations, and name known groups
    with pytest.raises(ConfigError, match="tracker.schedule.*sum to 10"):
        TrackerConfig.from_dict({"schedule": [[3, ["legs"]], [3, ["arms"]]]}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.schedule.*l_arm"):
        TrackerConfig.from_dict({"schedule": [[5, ["legs"]], [5, ["left_arm"]]]}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.schedule"):
        TrackerConfig.from_dict({"schedule": "staged"}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.limb_reset_every"):
        TrackerConfig.from_dict({"limb_reset_every": -1}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.forearm_reset_every"):
        TrackerConfig.from_dict({"forearm_reset_every": -2}, source="x.yaml")
    assert TrackerConfig.from_dict({"forearm_reset_every": 8}).forearm_reset_every == 8
    with pytest.raises(ConfigError, match="tracker.leg_swap_every.*>= 0"):
        TrackerConfig.from_dict({"leg_swap_every": 1.5}, source="x.yaml")
    assert Tracker(rig(), "medium", TrackerConfig(**{**FAST, "leg_swap_every": 16})).params.swap_every == 16
    for key in ("trunk_coupling", "hip_coupling"):
        with pytest.raises(ConfigError, match=f"tracker.{key}.*a number in \\[0, 1\\]"):
            TrackerConfig.from_dict({key: 1.5}, source="x.yaml")
    p = Tracker(rig(), "medium", TrackerConfig(**{**FAST, "trunk_coupling": 1.0, "hip_coupling": 0.5})).params
    assert (p.trunk_coupling, p.hip_coupling) == (1.0, 0.5)


def test_reset_limbs_resamples_one_limb_per_chosen_particle_around_the_rest_pose():
    import warp as wp

    from trackerd.model.body import DOF_LOWER, DOF_UPPER, NDOF, neutral_pose
    from trackerd.track.kernels import swarm as kswarm
    from trackerd.track.tracker import group_mask
    P, every, scale = 4 * 8 * 50, 8, 2.0
    arr = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device="cpu")
    rest = neutral_pose(get_body("medium")).astype(np.float32)
    # a centre with every limb folded to its limits: far from the rest pose
    centre = rest.copy()
    centre[10:] = np.where(np.arange(10, NDOF) % 4 == 3, DOF_UPPER[10:], DOF_LOWER[10:])
    sigma = np.full(NDOF, 0.05, np.float32)
    masks = np.stack([np.ones(NDOF), group_mask(["legs"])]).astype(np.float32)
    for stage in (0, 1):
        rng = wp.zeros(P, dtype=wp.uint32, device="cpu")
        wp.launch(kswarm.seed_rng, dim=P, inputs=[3, rng], device="cpu")
        x = wp.array(np.tile(centre, (P, 1)), dtype=float, device="cpu")
        v = wp.zeros((P, NDOF), dtype=float, device="cpu")
        wp.launch(kswarm.reset_limbs, dim=P,
                  inputs=[stage, wp.array(masks, dtype=float, device="cpu"), ONE_GROUP, arr(rest), every, scale, 0, 1.0, arr(sigma),
                          arr(sigma * 0.5), arr(DOF_LOWER), arr(DOF_UPPER), rng, x, v], device="cpu")
        xs, vs = x.numpy().copy(), v.numpy().copy()
        chosen = np.arange(P) % every == 1
        assert np.array_equal(xs[~chosen], np.tile(centre, ((~chosen).sum(), 1)))   # the others untouched
        assert not vs[~chosen].any()
        for limb in range(4):
            ps = np.nonzero(chosen & ((np.arange(P) // every) % 4 == limb))[0]
            dofs = np.arange(10 + 4 * limb, 14 + 4 * limb)
            active = masks[stage, dofs] > 0
            other = np.setdiff1d(np.arange(NDOF), dofs[active])
            assert np.array_equal(xs[np.ix_(ps, other)], np.tile(centre[other], (len(ps), 1)))
            if active.any():
                d = dofs[active]
                inside = (rest[d] - DOF_LOWER[d] > 0.2) & (DOF_UPPER[d] - rest[d] > 0.2)   # not clipped
                got = xs[np.ix_(ps, d[inside])]
                assert np.all(np.abs(got.mean(axis=0) - rest[d[inside]]) < 0.03)
                assert np.all(np.abs(got.std(axis=0) / (scale * 0.05) - 1) < 0.3)
                assert np.all((xs[ps] >= DOF_LOWER - 1e-6) & (xs[ps] <= DOF_UPPER + 1e-6))
            else:
                assert stage == 1 and limb < 2       # arms are not in the legs stage


def swap_legs_reference(x, v, masks, stage, every):
    """numpy reference of kernels/swarm.py swap_legs."""
    from trackerd.model.body import DOF_INDEX as D
    x, v = x.copy(), v.copy()
    chosen = (np.arange(len(x)) > 0) & (np.arange(len(x)) % every == 2 % every) if every > 0 else np.zeros(len(x), bool)
    left = np.arange(D["l_hip_flex"], D["l_hip_flex"] + 4)
    right = np.arange(D["r_hip_flex"], D["r_hip_flex"] + 4)
    on = (masks[stage, left] > 0) & (masks[stage, right] > 0)
    lo, ro = left[on], right[on]
    for a in (x, v):
        a[np.ix_(chosen, np.concatenate([lo, ro]))] = a[np.ix_(chosen, np.concatenate([ro, lo]))]
    return x, v


@pytest.mark.parametrize("every", [1, 3, 16])
def test_swap_legs_kernel_matches_reference(every):
    """The chosen particles exchange the legs' DOFs (positions and velocities) in a stage that
    searches the legs, and nothing else changes; in a stage without the legs nothing changes."""
    import warp as wp

    from trackerd.model.body import NDOF
    from trackerd.track.kernels import swarm as kswarm
    from trackerd.track.tracker import group_mask
    rng = np.random.default_rng(every)
    P = 64
    x0 = rng.normal(size=(P, NDOF)).astype(np.float32)
    v0 = rng.normal(size=(P, NDOF)).astype(np.float32)
    masks = np.stack([np.ones(NDOF), group_mask(["arms", "spine"]), group_mask(["l_leg", "r_leg"])]).astype(np.float32)
    for stage in range(3):
        x = wp.array(x0, dtype=float, device="cpu")
        v = wp.array(v0, dtype=float, device="cpu")
        wp.launch(kswarm.swap_legs, dim=P, inputs=[stage, wp.array(masks, dtype=float, device="cpu"), ONE_GROUP, every, x, v],
                  device="cpu")
        xr, vr = swap_legs_reference(x0, v0, masks, stage, every)
        assert np.array_equal(x.numpy(), xr) and np.array_equal(v.numpy(), vr)
        changed = np.any(x.numpy() != x0, axis=1)
        if stage == 1:
            assert not changed.any()
        else:
            assert changed.sum() == len(range(2 % every if every > 1 else 1, P, every)) and not changed[0]
    # the swapped pose is the mirror image of the legs: the left knee goes where the right one was,
    # mirrored about the pelvis's sagittal plane
    body = get_body("medium")
    s = np.zeros(NDOF)
    s[2] = 1.0
    s[DOF_INDEX["l_hip_flex"]], s[DOF_INDEX["r_hip_flex"]] = 0.5, -0.3
    s[DOF_INDEX["l_knee_flex"]], s[DOF_INDEX["r_knee_flex"]] = 0.1, 0.9
    sw, _ = swap_legs_reference(np.tile(s, (3, 1)), np.zeros((3, NDOF)), masks, 0, 2)
    j0, j1 = forward_kinematics(s, body).joints, forward_kinematics(sw[2], body).joints
    from trackerd.model.body import JOINT_INDEX as J
    for a, b in (("l_knee", "r_knee"), ("l_ankle", "r_ankle")):
        np.testing.assert_allclose(j1[J[a]] * [1, -1, 1], j0[J[b]], atol=1e-9)


def test_reset_limbs_uniform_mode_covers_the_joint_range():
    import warp as wp

    from trackerd.model.body import DOF_LOWER, DOF_UPPER, NDOF, neutral_pose
    from trackerd.track.kernels import swarm as kswarm
    P, every = 8 * 4 * 200, 8
    arr = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device="cpu")
    rest = neutral_pose(get_body("medium")).astype(np.float32)
    rng = wp.zeros(P, dtype=wp.uint32, device="cpu")
    wp.launch(kswarm.seed_rng, dim=P, inputs=[5, rng], device="cpu")
    x = wp.array(np.tile(rest, (P, 1)), dtype=float, device="cpu")
    v = wp.zeros((P, NDOF), dtype=float, device="cpu")
    sigma = np.full(NDOF, 0.05, np.float32)
    wp.launch(kswarm.reset_limbs, dim=P,
              inputs=[0, wp.array(np.ones((1, NDOF), np.float32), dtype=float, device="cpu"), ONE_GROUP, arr(rest), every, 3.0, 1, 1.0,
                      arr(sigma), arr(sigma), arr(DOF_LOWER), arr(DOF_UPPER), rng, x, v], device="cpu")
    xs = x.numpy().copy()
    ps = np.nonzero((np.arange(P) % every == 1) & ((np.arange(P) // every) % 4 == 3))[0]   # right leg
    # the abduction (DOF 23) is drawn from 0, never across the midline; the others over their limits
    lo = DOF_LOWER[22:26].copy()
    lo[1] = 0.0
    got = (xs[ps][:, 22:26] - lo) / (DOF_UPPER[22:26] - lo)                               # in [0, 1]
    assert np.all(got >= 0) and np.all(got <= 1)
    assert np.all(np.abs(got.mean(axis=0) - 0.5) < 0.06) and np.all(np.abs(got.std(axis=0) - 12 ** -0.5) < 0.04)
    assert np.array_equal(xs[ps][:, :22], np.tile(rest[:22], (len(ps), 1)))



def test_reset_limbs_fraction_redraws_only_some_of_the_limbs_dofs():
    """limb_reset_fraction q: each DOF of the reset limb is re-drawn with probability q, else kept."""
    import warp as wp

    from trackerd.model.body import DOF_LOWER, DOF_UPPER, NDOF, neutral_pose
    from trackerd.track.kernels import swarm as kswarm
    P, every, q = 8 * 4 * 1500, 8, 0.5
    arr = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device="cpu")
    rest = neutral_pose(get_body("medium")).astype(np.float32)
    sigma = np.full(NDOF, 0.05, np.float32)

    def run(fraction):
        rng = wp.zeros(P, dtype=wp.uint32, device="cpu")
        wp.launch(kswarm.seed_rng, dim=P, inputs=[9, rng], device="cpu")
        x = wp.array(np.tile(rest, (P, 1)), dtype=float, device="cpu")
        v = wp.zeros((P, NDOF), dtype=float, device="cpu")
        wp.launch(kswarm.reset_limbs, dim=P,
                  inputs=[0, wp.array(np.ones((1, NDOF), np.float32), dtype=float, device="cpu"), ONE_GROUP, arr(rest), every,
                          3.0, 1, fraction, arr(sigma), arr(sigma), arr(DOF_LOWER), arr(DOF_UPPER), rng, x, v],
                  device="cpu")
        return x.numpy().copy()

    full, part = run(1.0), run(q)
    singles = []
    for limb in range(4):
        ps = np.nonzero((np.arange(P) % every == 1) & ((np.arange(P) // every) % 4 == limb))[0]
        dofs = np.arange(10 + 4 * limb, 14 + 4 * limb)
        kept_full = (full[np.ix_(ps, dofs)] == rest[dofs]).mean(axis=0)
        kept_part = (part[np.ix_(ps, dofs)] == rest[dofs]).mean(axis=0)
        assert np.all(kept_full < 0.01)                     # fraction 1: every DOF of the limb is re-drawn
        assert np.all(np.abs(kept_part - (1 - q)) < 0.05)   # fraction q: each kept with probability 1 - q
        singles.append(((part[np.ix_(ps, dofs)] != rest[dofs]).sum(axis=1) == 1).mean())
        others = np.setdiff1d(np.arange(NDOF), dofs)
        assert np.array_equal(part[np.ix_(ps, others)], np.tile(rest[others], (len(ps), 1)))
    # one DOF alone re-drawn in 4 q (1 - q)^3 = 25 % of the resets (1500 resets per limb)
    assert abs(np.mean(singles) - 4 * q * (1 - q) ** 3) < 0.03


def test_track_command_takes_processing_and_inner_edge_options(tmp_path, capsys):
    """trackerd track --processing JSON sets image-processing keys (here Canny edges inside the
    silhouette, which the inner-edge term needs); bad keys or values name the option and the field."""
    import json

    from tiny import tiny_recording, tiny_tracker
    from trackerd.cli import main

    rec = tiny_recording(tmp_path / "rec", frames=3)
    out = tmp_path / "p.jsonl"
    tracker = json.dumps({**tiny_tracker(1), "inner_edges": 4, "inner_cones": ["l_lower_arm", "r_lower_arm"]})
    assert main(["track", str(rec), "--out", str(out), "--quiet", "--tracker", tracker,
                 "--processing", '{"edge_method": "silhouette+canny", "canny_dilate": 3}']) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["frame"] for r in rows] == [0, 1, 2] and all(np.isfinite(r["fitness"]) for r in rows)
    # --passes 2: the same three frames, each from the pass that fitted it better
    assert main(["track", str(rec), "--out", str(out), "--quiet", "--tracker", tracker, "--passes", "2",
                 "--processing", '{"edge_method": "silhouette+canny", "canny_dilate": 3}']) == 0
    two = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["frame"] for r in two] == [0, 1, 2] and {r["pass"] for r in two} <= {"forward", "backward"}
    assert all(b["fitness"] <= a["fitness"] + 1e-9 for a, b in zip(rows, two) if a["tracking_state"] == "tracking")
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["track", str(rec), "--out", str(out), "--quiet", "--passes", "3"])
    assert "--passes" in capsys.readouterr().err
    assert main(["track", str(rec), "--out", str(out), "--quiet", "--processing", '{"edge_method": "sobel"}']) != 0
    err = capsys.readouterr().err
    assert "--processing" in err and "edge_method" in err and "sobel" in err
    assert main(["track", str(rec), "--out", str(out), "--quiet", "--processing", '["x"]']) != 0
    assert "--processing" in capsys.readouterr().err
    assert main(["track", str(rec), "--out", str(out), "--quiet", "--tracker", '{"inner_cones": ["tail"]}']) != 0
    assert "tracker.inner_cones" in capsys.readouterr().err


@pytest.mark.parametrize("scale", ["fitness", "extent"])
def test_a_sliced_start_spreads_the_searches_over_frames_and_ends_where_the_whole_start_does(scale):
    """init_slice k: each frame runs at most k of the automatic start's searches and reports
    "initializing" with the best pose so far; on the same observations the sliced start ends with
    exactly the pose and body of the start made in one frame (either way of scaling the body)."""
    body = get_body("medium").scaled(1.04)
    cams = rig()
    s = walking_pose(body, 0.0)
    obs = model_observations(s, body, cams)
    def counted(trk):
        """The tracker, and a list that grows by one at each of its start's searches."""
        calls, search = [], trk._search
        trk._search = lambda *a, **k: calls.append(1) or search(*a, **k)
        return trk, calls

    whole, wcalls = counted(Tracker(cams, "auto", TrackerConfig(**{**FAST, "init_scale": scale})))
    first = whole.step(obs, 0)
    sliced, calls = counted(Tracker(cams, "auto", TrackerConfig(**{**FAST, "init_scale": scale, "init_slice": 3})))
    searches = len(FAST["init_bodies"]) * FAST["init_headings"] + 3     # + flip, keep, polish
    if scale == "fitness":
        assert len(wcalls) == searches                                   # (no init_scales)
    else:
        assert searches < len(wcalls) <= searches + 2 and whole.body.name != "medium"   # + up to 2 rescales
        searches = len(wcalls)
    per_frame, f = [], 0
    while not sliced.initialized:
        n0 = len(calls)
        est = sliced.step(obs, f)
        per_frame.append(len(calls) - n0)
        assert est.tracking_state == "initializing" and np.all(np.isfinite(est.joints))
        f += 1
    assert per_frame == [3] * (searches // 3) + ([searches % 3] if searches % 3 else [])
    assert np.array_equal(sliced.last_state, whole.last_state) and sliced.body.name == whole.body.name
    assert est.fitness == first.fitness
    # then it tracks like the other
    nxt = walking_pose(body, 1 / 25)
    a, b = whole.step(model_observations(nxt, body, cams), f), sliced.step(model_observations(nxt, body, cams), f)
    assert a.tracking_state == b.tracking_state == "tracking"
    assert joint_error_mm(b, nxt, body) < 60


def test_a_sliced_start_begins_again_when_the_person_is_gone():
    body = get_body("medium")
    cams = rig()
    obs = model_observations(walking_pose(body, 0.0), body, cams)
    trk = Tracker(cams, "auto", TrackerConfig(**{**FAST, "init_slice": 2}))
    trk.step(obs, 0)
    assert trk._start is not None
    empty = [Observation(np.zeros_like(o.silhouette), np.zeros_like(o.edges), np.ones_like(o.distance)) for o in obs]
    est = trk.step(empty, 1)
    assert est.tracking_state == "initializing" and trk._start is None and not trk.initialized


def test_adaptive_spread_widens_the_sampling_of_the_dofs_that_moved():
    """tracker.adaptive_spread: after each frame the engine samples each DOF with
    sigma x clip(k |change| / sigma, 1, adaptive_max); off, it keeps the configured sigma."""
    body = get_body("medium")
    cams = rig(3, 160, 90)
    cfg = TrackerConfig(**{**FAST, "init_bodies": ("medium",), "adaptive_spread": 2.0, "adaptive_max": 2.5})
    trk = Tracker(cams, body, cfg)
    base = cfg.sigma()
    prev, widened = None, 0
    for f in range(6):
        s = walking_pose(body, f / 8)          # a fast walk: legs and arms swing quickly
        est = trk.step(model_observations(s, body, cams), f)
        sig = trk.engine.sigma.numpy()
        if prev is None:
            np.testing.assert_allclose(sig, base, rtol=1e-6)   # the start: the configured spread
        else:
            change = np.abs(est.state - prev)
            want = base * np.clip(2.0 * change / base, 1.0, 2.5)
            np.testing.assert_allclose(sig, want, rtol=1e-4)
            widened += int((want > base * 1.01).sum())
            np.testing.assert_allclose(trk.engine.vmax.numpy(), cfg.velocity_clamp * want, rtol=1e-4)
        prev = est.state
    assert widened > 0 and np.all(sig <= base * 2.5 * (1 + 1e-6))
    # the defaults (since session 12): half the old spread, widened by the adaptive spread at factor 1
    dflt = TrackerConfig(**{**FAST, "init_bodies": ("medium",)})
    assert dflt.adaptive_spread == 1.0 and dflt.adaptive_max == 3.0
    old = TrackerConfig(**{**FAST, "speed": {"position": 0.5, "orientation": 1.2, "spine": 1.0, "arms": 4.0,
                                             "legs": 3.0}})
    np.testing.assert_allclose(dflt.sigma(), 0.5 * old.sigma())
    trk = Tracker(cams, body, dflt)
    prev = None
    for f in range(3):
        est = trk.step(model_observations(walking_pose(body, f / 8), body, cams), f)
        if prev is not None:
            want = dflt.sigma() * np.clip(np.abs(est.state - prev) / dflt.sigma(), 1.0, 3.0)
            np.testing.assert_allclose(trk.engine.sigma.numpy(), want, rtol=1e-4)
        prev = est.state
    assert np.any(trk.engine.sigma.numpy() > dflt.sigma() * 1.01)
    trk.adopt(prev)                            # a pose found elsewhere: the spread starts again
    np.testing.assert_allclose(trk.engine.sigma.numpy(), dflt.sigma(), rtol=1e-6)
    off = Tracker(cams, body, TrackerConfig(**{**FAST, "init_bodies": ("medium",), "adaptive_spread": 0.0}))
    for f in range(3):
        off.step(model_observations(walking_pose(body, f / 8), body, cams), f)
    np.testing.assert_allclose(off.engine.sigma.numpy(), base, rtol=1e-6)
    with pytest.raises(ConfigError, match="tracker.adaptive_max"):
        TrackerConfig.from_dict({"adaptive_max": 0.5}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.adaptive_spread"):
        TrackerConfig.from_dict({"adaptive_spread": -1}, source="x.yaml")


def test_cooperative_schedule_searches_each_groups_dofs_all_iterations_long():
    """schedule "cooperative": the first cooperative_share of the particles search the first group's
    DOFs, the rest the second's, side by side in every iteration. A walk tracked from the true first
    pose keeps legs and arms with the default groups (pelvis and legs; arms and spine); groups that
    leave the legs out lose them."""
    from trackerd.model.body import JOINT_INDEX as J
    body = get_body("medium")
    cams = rig()
    truths = [walking_pose(body, f / 25) for f in range(12)]
    obs = [model_observations(t, body, cams) for t in truths]
    arms = [J[k] for k in ("l_elbow", "l_wrist", "r_elbow", "r_wrist")]
    legs = [J[k] for k in ("l_knee", "l_ankle", "r_knee", "r_ankle")]

    def errors(seed, **extra):
        trk = Tracker(cams, body, TrackerConfig(**{**FAST, "schedule": "cooperative", "seed": seed, **extra}))
        assert trk.engine.split == round(trk.config.cooperative_share * FAST["particles"])
        trk.start_at(truths[0], body)
        ea, el = [], []
        for f in range(1, 12):
            est = trk.step(obs[f], f)
            tj = forward_kinematics(truths[f], body).joints
            ea.append(np.linalg.norm(est.joints[arms] - tj[arms], axis=1).mean() * 1000)
            el.append(np.linalg.norm(est.joints[legs] - tj[legs], axis=1).mean() * 1000)
        return float(np.mean(ea)), float(np.mean(el))

    both = [errors(seed) for seed in (0, 1)]                # arms 39 / 41 mm, legs 29 / 22 (120 x 8)
    assert np.mean([a for a, _ in both]) < 65.0 and max(l for _, l in both) < 50.0, both
    _, no_legs = errors(0, cooperative_groups=[["position", "orientation", "spine"], ["arms"]])
    assert no_legs > 120.0, no_legs                         # 158 mm
    # validation names the key
    with pytest.raises(ConfigError, match="tracker.cooperative_groups.*left_leg"):
        TrackerConfig.from_dict({"schedule": "cooperative", "cooperative_groups": [["legs"], ["left_leg"]]},
                                source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.cooperative_groups.*two to 4 non-empty lists"):
        TrackerConfig.from_dict({"cooperative_groups": [["legs"]]}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.cooperative_share.*\\(0, 1\\)"):
        TrackerConfig.from_dict({"cooperative_share": 1.0}, source="x.yaml")
    # a cooperative stage within a list of stages: [n, [[groups], [groups]]]
    mixed = [[5, [["position", "orientation", "spine", "legs"], ["arms", "spine"]]], [3, ["arms", "spine"]]]
    from trackerd.track.tracker import schedule_stages
    assert [np.shape(m) for _, m in schedule_stages(mixed, 8)] == [(2, 26), (26,)]
    trk = Tracker(cams, body, TrackerConfig(**{**FAST, "schedule": mixed}))
    assert trk.engine.stage_rows == [(0, (round(0.4 * FAST["particles"]),)), (2, ())] and trk.engine.masks.shape == (3, 26)
    with pytest.raises(ConfigError, match="tracker.schedule.*two to 4 non-empty lists"):
        TrackerConfig.from_dict({"schedule": [[4, [["legs"], ["arms"], ["spine"], ["l_arm"], ["r_arm"]]],
                                              [4, ["arms"]]]}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.cooperative_share.*2 share\\(s\\) for a cooperative stage of 3"):
        TrackerConfig.from_dict({"schedule": [[6, [["legs"], ["arms"], ["spine"]]], [4, ["arms"]]]}, source="x.yaml")
    from trackerd.track.engine import PSOParams
    with pytest.raises(ValueError, match="shape"):
        PSOParams(stages=[(8, np.ones((5, 26)))]).stage_plan(8)


def test_cooperative_schedule_of_three_groups_and_its_shares():
    """Three cooperative groups (the legs with the pelvis; the spine with the left arm; the right
    arm) split the swarm by cooperative_share's list, and track the walk from its true first pose
    as two groups do; the shares' and groups' validation names the key."""
    from trackerd.model.body import JOINT_INDEX as J
    from trackerd.track.engine import group_cuts
    assert group_cuts(0.4, 2, 300) == (120,) and group_cuts([0.4, 0.35], 3, 300) == (120, 225)
    assert group_cuts([0.5, 0.5], 3, 10) == (5, 9) and group_cuts([0.1, 0.1, 0.1], 4, 4) == (1, 2, 3)
    assert group_cuts(0.5, 2, 1) == ()
    with pytest.raises(ValueError, match="3 cooperative groups take 2 shares"):
        group_cuts(0.4, 3, 300)
    body = get_body("medium")
    cams = rig()
    truths = [walking_pose(body, f / 25) for f in range(12)]
    obs = [model_observations(t, body, cams) for t in truths]
    joints = [J[k] for k in ("l_elbow", "l_wrist", "r_elbow", "r_wrist", "l_knee", "l_ankle", "r_knee", "r_ankle")]
    groups = [["position", "orientation", "legs"], ["spine", "l_arm"], ["r_arm"]]
    trk = Tracker(cams, body, TrackerConfig(**{**FAST, "schedule": "cooperative", "cooperative_groups": groups,
                                                "cooperative_share": [0.4, 0.35]}))
    P = FAST["particles"]
    assert trk.engine.stage_rows == [(0, (round(0.4 * P), round(0.75 * P)))] and trk.engine.masks.shape == (3, 26)
    trk.start_at(truths[0], body)
    err = []
    for f in range(1, 12):
        est = trk.step(obs[f], f)
        tj = forward_kinematics(truths[f], body).joints
        err.append(np.linalg.norm(est.joints[joints] - tj[joints], axis=1).mean() * 1000)
    assert np.mean(err) < 60.0, err
    with pytest.raises(ConfigError, match="tracker.cooperative_share.*2 share\\(s\\) for a cooperative stage of 3"):
        TrackerConfig.from_dict({"cooperative_groups": groups, "cooperative_share": 0.4}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.cooperative_share.*sum to less than 1"):
        TrackerConfig.from_dict({"cooperative_groups": groups, "cooperative_share": [0.6, 0.4]}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.cooperative_groups.*two to 4 non-empty lists"):
        TrackerConfig.from_dict({"cooperative_groups": [["legs"], ["arms"], ["spine"], ["l_arm"], ["r_arm"]]},
                                source="x.yaml")


def test_pose_prior_holds_the_twists_the_silhouettes_hardly_see():
    """tracker.pose_prior: a walk without twist tracked from its true first pose; the twists of the
    torso and the thighs (about the cones' own axes) wander without the prior (0.10 / 0.08 rad on
    average over seeds 0 and 1) and stay near rest with it (0.04 / 0.02); its validation names the key."""
    body = get_body("medium")
    cams = rig()
    truths = [walking_pose(body, f / 25) for f in range(12)]
    obs = [model_observations(t, body, cams) for t in truths]
    twists = [DOF_INDEX[n] for n in ("torso_twist", "l_hip_twist", "r_hip_twist")]

    def mean_twist(prior):
        out = []
        for seed in (0, 1):
            trk = Tracker(cams, body, TrackerConfig(**{**FAST, "seed": seed, "pose_prior": prior}))
            trk.start_at(truths[0], body)
            out += [np.abs(trk.step(obs[f], f).state[twists]).mean() for f in range(1, 12)]
        return float(np.mean(out))

    free, held = mean_twist({}), mean_twist({"torso_twist": 0.5, "l_hip_twist": 0.5, "r_hip_twist": 0.5})
    # (the default's weight, 0.05, holds them less: 0.07 / 0.07)
    assert held < 0.05 and held < 0.5 * free, (free, held)
    p = Tracker(rig(), "medium", TrackerConfig(**{**FAST, "pose_prior": {"torso_twist": 0.2}})).params
    assert p.prior[DOF_INDEX["torso_twist"]] == 0.2 and p.prior.sum() == 0.2
    assert Tracker(rig(), "medium", TrackerConfig(**{**FAST, "pose_prior": {}})).params.prior is None
    default = Tracker(rig(), "medium", TrackerConfig(**FAST)).params.prior      # the twists' (Session 14)
    assert {i for i in np.nonzero(default)[0]} == set(twists) and np.allclose(default[twists], 0.05)
    with pytest.raises(ConfigError, match="tracker.pose_prior.root_yaw.*other than root_x"):
        TrackerConfig.from_dict({"pose_prior": {"root_yaw": 0.1}}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.pose_prior.torso_twist.*a weight >= 0"):
        TrackerConfig.from_dict({"pose_prior": {"torso_twist": -1}}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.pose_prior.*a mapping"):
        TrackerConfig.from_dict({"pose_prior": [0.1]}, source="x.yaml")


def test_leg_swaps_bring_back_a_track_with_the_legs_exchanged():
    """A track that holds the legs swapped (one thigh forward where the other is) finds the right
    legs within a few frames with leg swaps; without them the swarm's small steps keep it swapped."""
    from trackerd.model.body import JOINT_INDEX as J
    body = get_body("medium")
    cams = rig()
    truth = walking_pose(body, 0.25)             # left thigh 0.4 rad forward, right 0.4 back
    obs = model_observations(truth, body, cams)
    swapped = truth.copy()
    swapped[18:22], swapped[22:26] = truth[22:26], truth[18:22]
    legs = [J[k] for k in ("l_knee", "l_ankle", "r_knee", "r_ankle")]

    def leg_error(every):
        trk = Tracker(cams, body, TrackerConfig(**{**FAST, "limb_reset_every": 0, "leg_swap_every": every}))
        trk.start_at(swapped, body)
        for f in range(4):
            est = trk.step(obs, f)
        err = np.linalg.norm(est.joints[legs] - forward_kinematics(truth, body).joints[legs], axis=1)
        return float(err.mean() * 1000)

    start = np.linalg.norm(forward_kinematics(swapped, body).joints[legs]
                           - forward_kinematics(truth, body).joints[legs], axis=1).mean() * 1000
    assert start > 150.0
    with_swaps, without = leg_error(16), leg_error(0)
    assert with_swaps < 70.0, with_swaps             # 31-51 mm here (seeds 0, 1; 120 particles at 240x135)
    assert without > 150.0 and without > 4 * with_swaps, without


def test_inner_edges_without_image_edges_are_warned_about():
    from trackerd.track.tracker import edge_cue_warning
    default = TrackerConfig()
    assert default.inner_edges > 0
    assert edge_cue_warning(default, "silhouette+canny") is None       # the defaults fit together
    assert edge_cue_warning(default, "canny") is None
    msg = edge_cue_warning(default, "silhouette")
    assert "inner_edges is 8" in msg and "silhouette+canny" in msg
    assert edge_cue_warning(TrackerConfig(inner_edges=0), "silhouette") is None


def test_reset_forearms_redraws_twist_and_elbow_of_one_arm_per_chosen_particle():
    """Chosen particles (every n-th, offset 3, the arms in turn) become particle 0 (the stage's
    centre) with their arm's shoulder twist and elbow drawn uniformly within the limits; the other
    particles are untouched; a stage without the arms changes nothing."""
    import warp as wp

    from trackerd.model.body import DOF_INDEX, DOF_LOWER, DOF_UPPER, NDOF, neutral_pose
    from trackerd.track.kernels import swarm as kswarm
    from trackerd.track.tracker import group_mask
    P, every = 8 * 2 * 400, 8
    arr = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device="cpu")
    centre = neutral_pose(get_body("medium")).astype(np.float32)
    centre[DOF_INDEX["r_elbow_flex"]] = DOF_UPPER[DOF_INDEX["r_elbow_flex"]]      # a folded forearm
    # a swarm spread around the centre, particle 0 at it (as the re-diversification leaves them)
    spread = np.tile(centre, (P, 1)) + np.random.default_rng(0).normal(0, 0.02, (P, NDOF)).astype(np.float32)
    spread[0] = centre
    v0 = np.random.default_rng(1).normal(0, 0.01, (P, NDOF)).astype(np.float32)
    sigma_v = np.full(NDOF, 0.01, np.float32)
    masks = np.stack([group_mask(["arms", "spine"]), group_mask(["legs"])]).astype(np.float32)
    for stage in (0, 1):
        rng = wp.zeros(P, dtype=wp.uint32, device="cpu")
        wp.launch(kswarm.seed_rng, dim=P, inputs=[5, rng], device="cpu")
        rng0 = rng.numpy().copy()
        x = wp.array(spread, dtype=float, device="cpu")
        v = wp.array(v0, dtype=float, device="cpu")
        handicap = wp.array(np.full(P, 7.0, np.float32), dtype=float, device="cpu")
        wp.launch(kswarm.reset_forearms, dim=P,
                  inputs=[stage, wp.array(masks, dtype=float, device="cpu"), ONE_GROUP, every, 0.01, arr(sigma_v), arr(DOF_LOWER),
                          arr(DOF_UPPER), rng, x, v, handicap], device="cpu")
        xs, vs = x.numpy(), v.numpy()
        chosen = (np.arange(P) % every == 3)
        # the re-drawn particles carry the margin as their handicap, every other particle none
        np.testing.assert_array_equal(handicap.numpy(), np.where(chosen & (stage == 0), 0.01, 0.0).astype(np.float32))
        assert np.array_equal(xs[~chosen], spread[~chosen]) and np.array_equal(vs[~chosen], v0[~chosen])
        assert np.array_equal(rng.numpy()[~chosen], rng0[~chosen])
        if stage == 1:
            assert np.array_equal(xs, spread) and np.array_equal(vs, v0)
            continue
        for arm, side in enumerate("lr"):
            ps = np.nonzero(chosen & ((np.arange(P) // every) % 2 == arm))[0]
            d = [DOF_INDEX[f"{side}_shoulder_twist"], DOF_INDEX[f"{side}_elbow_flex"]]
            other = np.setdiff1d(np.arange(NDOF), d)
            assert np.array_equal(xs[np.ix_(ps, other)], np.tile(centre[other], (len(ps), 1)))   # the centre's
            assert not vs[np.ix_(ps, other)].any()
            got = xs[np.ix_(ps, d)]
            lo, hi = DOF_LOWER[d], DOF_UPPER[d]
            assert np.all((got >= lo - 1e-6) & (got <= hi + 1e-6))
            frac = (got - lo) / (hi - lo)                    # uniform on [0, 1]: mean 1/2, sd 0.289
            assert np.all(np.abs(frac.mean(axis=0) - 0.5) < 0.05) and np.all(np.abs(frac.std(axis=0) - 0.289) < 0.03)
            assert frac.min() < 0.02 and frac.max() > 0.98
            assert np.all(np.abs(vs[np.ix_(ps, d)].std(axis=0) / 0.01 - 1) < 0.2)


def test_forearm_resets_unfold_a_forearm_folded_onto_its_upper_arm():
    """A track that holds the right forearm folded onto the upper arm (the elbow at its limit) while
    the truth has it nearly straight and turned: with forearm resets the wrist comes back within a
    few frames; without them (and without limb resets) the swarm's small steps keep it folded."""
    from trackerd.model.body import DOF_INDEX as D, DOF_UPPER, JOINT_INDEX as J
    body = get_body("medium")
    cams = rig()
    truth = walking_pose(body, 0.25)
    truth[D["r_shoulder_abd"]] = 0.6                  # the arm out to the side, where every camera sees it
    truth[D["r_elbow_flex"]] = 0.3
    obs = model_observations(truth, body, cams)
    folded = truth.copy()
    folded[D["r_elbow_flex"]] = DOF_UPPER[D["r_elbow_flex"]]
    folded[D["r_shoulder_twist"]] = -1.2
    wrist = J["r_wrist"]

    def wrist_error(every, seed, margin=0.0):
        trk = Tracker(cams, body, TrackerConfig(**{**FAST, "limb_reset_every": 0, "forearm_reset_every": every,
                                                   "forearm_margin": margin, "seed": seed}))
        trk.start_at(folded, body)
        for f in range(4):
            est = trk.step(obs, f)
        # the reported fitness is the pose's own, without a winning hypothesis's handicap
        assert abs(est.fitness - trk.engine.evaluate_states(est.state[None])[0][0]) < 1e-5
        return float(np.linalg.norm(est.joints[wrist] - forward_kinematics(truth, body).joints[wrist]) * 1000)

    start = np.linalg.norm(forward_kinematics(folded, body).joints[wrist]
                           - forward_kinematics(truth, body).joints[wrist]) * 1000
    assert start > 250.0
    for seed in (0, 1):
        with_resets, without = wrist_error(8, seed), wrist_error(0, seed)
        assert with_resets < 60.0, (seed, with_resets)
        assert without > 150.0, (seed, without)
    # a margin the unfolded forearm clears (it fits far better) is no obstacle; one no hypothesis can
    # clear keeps the forearm folded, as without resets
    assert wrist_error(8, 0, margin=0.002) < 60.0
    assert wrist_error(8, 0, margin=1.0) > 150.0
