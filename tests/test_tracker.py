"""The tracker end to end on model-rendered observations: automatic start, tracking, lost track."""
import numpy as np
import pytest

from trackerd.model.body import DOF_INDEX, forward_kinematics, get_body
from trackerd.errors import ConfigError
from trackerd.track.config import TrackerConfig, group_mask
from trackerd.track.kernels import swarm as kswarm
from trackerd.track.start import extent_scale, silhouette_center
from trackerd.track.tracker import Tracker
from trackerd.records import Observation

from synthrig import model_observations, rig, walking_pose
from tiny import tracker_config

ONE_GROUP = int(kswarm.NOCUT)   # a swarm of one particle group

# the model-rendered observations (synthrig) have the silhouette's boundary as their only edges: no
# inner edges to sample (advanced.inner_edges 0, as edge_cue_warning asks)
FAST = dict(particles=120, iterations=8, init_particles=120, init_iterations=8, init_rounds=1, init_headings=4,
            init_bodies=("medium", "large"), fps=25, inner_edges=0)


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
        trk = Tracker(cams, "auto", tracker_config(FAST, init_bodies=("medium", "large"), seed=seed))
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
    within 3 %."""
    body = get_body("medium").scaled(1.10)
    cams = rig(4, 480, 270)
    s = walking_pose(body, 0.0)
    obs = model_observations(s, body, cams)
    trk = Tracker(cams, "auto", tracker_config(FAST, init_bodies=("medium",)))
    est = trk.step(obs, 0)
    assert trk.initialized and trk.body.name.startswith("mediumx") and np.all(np.isfinite(est.joints))
    assert abs(trk.body.height / body.height - 1.0) < 0.03, trk.body.name


def test_no_person_keeps_initializing():
    body = get_body("medium")
    cams = rig(3, 120, 68)
    trk = Tracker(cams, body, tracker_config(FAST))
    empty = [Observation(np.zeros((68, 120), np.uint8), np.zeros((68, 120), np.uint8), np.ones((68, 120), np.float32))
             for _ in cams]
    est = trk.step(empty, 0)
    assert est.tracking_state == "initializing" and not trk.initialized


def test_lost_track_is_detected_and_reinitialised():
    body = get_body("medium")
    cams = rig(4, 160, 90)
    cfg = tracker_config(FAST, lost_frames=2, lost_fitness=0.5)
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
    with pytest.raises(ConfigError, match="tracker.advanced.speed.arms"):
        TrackerConfig.from_dict({"advanced": {"speed": {"arms": -1}}}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.advanced.init_scale_range"):
        TrackerConfig.from_dict({"advanced": {"init_scale_range": 1.5}}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.schedule: expected one of cooperative, flat"):
        TrackerConfig.from_dict({"schedule": "hierarchical"}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.advanced.limb_reset_every"):
        TrackerConfig.from_dict({"advanced": {"limb_reset_every": -1}}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.advanced.trunk_coupling"):
        TrackerConfig.from_dict({"advanced": {"trunk_coupling": 1.5}}, source="x.yaml")
    with pytest.raises(ConfigError, match=r"tracker.advanced.cooperative_groups\[1\]\[0\]: expected one of position"):
        TrackerConfig.from_dict({"advanced": {"cooperative_groups": [["legs"], ["left_arm"]]}}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.advanced.cooperative_groups: expected a list of at most 2"):
        TrackerConfig.from_dict({"advanced": {"cooperative_groups": [["legs"], ["arms"], ["spine"]]}}, source="x.yaml")
    assert TrackerConfig.from_dict({"advanced": {"forearm_reset_every": 8}}).advanced.forearm_reset_every == 8


def test_unknown_keys_name_the_closest_known_one():
    with pytest.raises(ConfigError, match="did you mean 'particles'") as e:
        TrackerConfig.from_dict({"particels": 300}, source="x.yaml")
    assert e.value.field == "tracker.particels" and len(str(e.value)) < 200
    with pytest.raises(ConfigError, match="did you mean 'appearance'"):
        TrackerConfig.from_dict({"advanced": {"appearence": 0.3}}, source="x.yaml")


def test_reset_limbs_cover_the_joint_range_of_one_limb_per_chosen_particle():
    import warp as wp

    from trackerd.model.body import DOF_LOWER, DOF_UPPER, NDOF, neutral_pose
    P, every = 8 * 4 * 200, 8
    arr = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device="cpu")
    rest = neutral_pose(get_body("medium")).astype(np.float32)
    rng = wp.zeros(P, dtype=wp.uint32, device="cpu")
    wp.launch(kswarm.seed_rng, dim=P, inputs=[5, rng], device="cpu")
    x = wp.array(np.tile(rest, (P, 1)), dtype=float, device="cpu")
    v = wp.zeros((P, NDOF), dtype=float, device="cpu")
    sigma = np.full(NDOF, 0.05, np.float32)
    wp.launch(kswarm.reset_limbs, dim=P,
              inputs=[wp.array(np.ones((1, NDOF), np.float32), dtype=float, device="cpu"), ONE_GROUP, every,
                      arr(sigma), arr(DOF_LOWER), arr(DOF_UPPER), rng, x, v], device="cpu")
    xs = x.numpy().copy()
    chosen = np.arange(P) % every == 1
    assert np.array_equal(xs[~chosen], np.tile(rest, ((~chosen).sum(), 1)))   # the others untouched
    ps = np.nonzero((np.arange(P) % every == 1) & ((np.arange(P) // every) % 4 == 3))[0]   # right leg
    # the abduction (DOF 23) is drawn from 0, never across the midline; the others over their limits
    lo = DOF_LOWER[22:26].copy()
    lo[1] = 0.0
    got = (xs[ps][:, 22:26] - lo) / (DOF_UPPER[22:26] - lo)                               # in [0, 1]
    assert np.all(got >= 0) and np.all(got <= 1)
    assert np.all(np.abs(got.mean(axis=0) - 0.5) < 0.06) and np.all(np.abs(got.std(axis=0) - 12 ** -0.5) < 0.04)
    assert np.array_equal(xs[ps][:, :22], np.tile(rest[:22], (len(ps), 1)))
    # in a group whose mask holds the legs only, an arm's reset leaves the arm where it was
    masks = np.stack([group_mask(["legs"]), np.ones(NDOF)]).astype(np.float32)
    x2 = wp.array(np.tile(rest, (P, 1)), dtype=float, device="cpu")
    wp.launch(kswarm.reset_limbs, dim=P, inputs=[wp.array(masks, dtype=float, device="cpu"), P, every, arr(sigma),
                                                 arr(DOF_LOWER), arr(DOF_UPPER), rng, x2, v], device="cpu")
    arm = np.nonzero(chosen & ((np.arange(P) // every) % 4 == 0))[0]
    assert np.array_equal(x2.numpy()[arm], np.tile(rest, (len(arm), 1)))


def test_track_command_takes_processing_and_inner_edge_options(tmp_path, capsys):
    """trackerd track --processing JSON sets image-processing keys (here Canny edges inside the
    silhouette, which the inner-edge term needs); bad keys or values name the option and the field."""
    import json

    from tiny import tiny_recording, tiny_tracker
    from trackerd.cli import main

    rec = tiny_recording(tmp_path / "rec", frames=3)
    out = tmp_path / "p.jsonl"
    t = tiny_tracker(1)
    tracker = json.dumps({**t, "advanced": {**t["advanced"], "inner_edges": 4}})
    assert main(["track", str(rec), "--out", str(out), "--quiet", "--tracker", tracker,
                 "--processing", '{"edge_method": "silhouette+canny", "canny_dilate": 3}']) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["frame"] for r in rows] == [0, 1, 2] and all(np.isfinite(r["fitness"]) for r in rows)
    # --passes 2: the same three frames, each from the pass that fitted it better
    assert main(["track", str(rec), "--out", str(out), "--quiet", "--overwrite", "--tracker", tracker, "--passes", "2",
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
    assert main(["track", str(rec), "--out", str(out), "--quiet", "--tracker", '{"advanced": {"inner_edges": -1}}']) != 0
    assert "tracker.advanced.inner_edges" in capsys.readouterr().err


def test_a_sliced_start_spreads_the_searches_over_frames_and_ends_where_the_whole_start_does():
    """init_slice k: each frame runs at most k of the automatic start's searches and reports
    "initializing" with the best pose so far; on the same observations the sliced start ends with
    exactly the pose and body of the start made in one frame."""
    body = get_body("medium").scaled(1.04)
    cams = rig()
    s = walking_pose(body, 0.0)
    obs = model_observations(s, body, cams)
    def counted(trk):
        """The tracker, and a list that grows by one at each of its start's searches."""
        calls, search = [], trk.start._search
        trk.start._search = lambda *a, **k: calls.append(1) or search(*a, **k)
        return trk, calls

    whole, wcalls = counted(Tracker(cams, "auto", tracker_config(FAST)))
    first = whole.step(obs, 0)
    sliced, calls = counted(Tracker(cams, "auto", tracker_config(FAST, init_slice=3)))
    searches = len(FAST["init_bodies"]) * FAST["init_headings"] + 3     # + flip, keep, polish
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
    trk = Tracker(cams, "auto", tracker_config(FAST, init_slice=2))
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
    cfg = tracker_config(FAST, init_bodies=("medium",), adaptive_spread=2.0, adaptive_max=2.5)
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
            np.testing.assert_allclose(trk.engine.vmax.numpy(), cfg.advanced.velocity_clamp * want, rtol=1e-4)
        prev = est.state
    assert widened > 0 and np.all(sig <= base * 2.5 * (1 + 1e-6))
    # the defaults: the adaptive spread at factor 1, up to 3 sigma
    dflt = tracker_config(FAST, init_bodies=("medium",))
    assert dflt.advanced.adaptive_spread == 1.0 and dflt.advanced.adaptive_max == 3.0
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
    off = Tracker(cams, body, tracker_config(FAST, init_bodies=("medium",), adaptive_spread=0.0))
    for f in range(3):
        off.step(model_observations(walking_pose(body, f / 8), body, cams), f)
    np.testing.assert_allclose(off.engine.sigma.numpy(), base, rtol=1e-6)
    with pytest.raises(ConfigError, match="tracker.advanced.adaptive_max"):
        TrackerConfig.from_dict({"advanced": {"adaptive_max": 0.5}}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.advanced.adaptive_spread"):
        TrackerConfig.from_dict({"advanced": {"adaptive_spread": -1}}, source="x.yaml")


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
        trk = Tracker(cams, body, tracker_config(FAST, schedule="cooperative", seed=seed, **extra))
        assert trk.engine.split == round(trk.config.advanced.cooperative_share * FAST["particles"])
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
    # the flat schedule: one group over every DOF
    flat = Tracker(cams, body, tracker_config(FAST, schedule="flat"))
    assert flat.engine.split == 0 and flat.engine.masks.shape == (1, 26) and flat.engine.masks.numpy().all()
    with pytest.raises(ConfigError, match="tracker.advanced.cooperative_share"):
        TrackerConfig.from_dict({"advanced": {"cooperative_share": 1.0}}, source="x.yaml")
    from trackerd.track.engine import group_cut
    assert group_cut(0.4, 300) == 120 and group_cut(0.01, 10) == 1 and group_cut(0.99, 10) == 9
    assert group_cut(0.5, 1) == int(kswarm.NOCUT)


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
            trk = Tracker(cams, body, tracker_config(FAST, seed=seed, pose_prior=prior))
            trk.start_at(truths[0], body)
            out += [np.abs(trk.step(obs[f], f).state[twists]).mean() for f in range(1, 12)]
        return float(np.mean(out))

    free, held = mean_twist({}), mean_twist({"torso_twist": 0.5, "l_hip_twist": 0.5, "r_hip_twist": 0.5})
    # (the default's weight, 0.05, holds them less: 0.07 / 0.07)
    assert held < 0.05 and held < 0.5 * free, (free, held)
    p = Tracker(rig(), "medium", tracker_config(FAST, pose_prior={"torso_twist": 0.2})).engine.prior_w.numpy()
    assert p[DOF_INDEX["torso_twist"]] == np.float32(0.2) and np.count_nonzero(p) == 1
    assert not Tracker(rig(), "medium", tracker_config(FAST, pose_prior={})).engine.prior_w.numpy().any()
    default = Tracker(rig(), "medium", tracker_config(FAST)).engine.prior_w.numpy()    # the twists'
    assert {i for i in np.nonzero(default)[0]} == set(twists) and np.allclose(default[twists], 0.05)
    with pytest.raises(ConfigError, match="tracker.advanced.pose_prior.root_yaw: expected a key among root_pitch"):
        TrackerConfig.from_dict({"advanced": {"pose_prior": {"root_yaw": 0.1}}}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.advanced.pose_prior: expected a number >= 0"):
        TrackerConfig.from_dict({"advanced": {"pose_prior": {"torso_twist": -1}}}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.advanced.pose_prior: expected a mapping"):
        TrackerConfig.from_dict({"advanced": {"pose_prior": [0.1]}}, source="x.yaml")


def test_inner_edges_without_image_edges_are_warned_about():
    from trackerd.track.config import edge_cue_warning
    default = TrackerConfig()
    assert default.advanced.inner_edges > 0
    assert edge_cue_warning(default, "silhouette+canny") is None       # the defaults fit together
    assert edge_cue_warning(default, "canny") is None
    msg = edge_cue_warning(default, "silhouette")
    assert "inner_edges is 8" in msg and "silhouette+canny" in msg
    assert edge_cue_warning(tracker_config(inner_edges=0), "silhouette") is None


def test_reset_forearms_redraws_twist_and_elbow_of_one_arm_per_chosen_particle():
    """Chosen particles (every n-th, offset 3, the arms in turn) become particle 0 (the frame's
    centre) with their arm's shoulder twist and elbow drawn uniformly within the limits; the other
    particles are untouched; a particle group that does not search the arms changes nothing."""
    import warp as wp

    from trackerd.model.body import DOF_INDEX, DOF_LOWER, DOF_UPPER, NDOF, neutral_pose
    P, every = 8 * 2 * 400, 8
    arr = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device="cpu")
    centre = neutral_pose(get_body("medium")).astype(np.float32)
    centre[DOF_INDEX["r_elbow_flex"]] = DOF_UPPER[DOF_INDEX["r_elbow_flex"]]      # a folded forearm
    # a swarm spread around the centre, particle 0 at it (as the re-diversification leaves them)
    spread = np.tile(centre, (P, 1)) + np.random.default_rng(0).normal(0, 0.02, (P, NDOF)).astype(np.float32)
    spread[0] = centre
    v0 = np.random.default_rng(1).normal(0, 0.01, (P, NDOF)).astype(np.float32)
    sigma_v = np.full(NDOF, 0.01, np.float32)
    for stage in (0, 1):      # the arms' group, the legs' group
        masks = np.stack([group_mask(["arms", "spine"] if stage == 0 else ["legs"])]).astype(np.float32)
        rng = wp.zeros(P, dtype=wp.uint32, device="cpu")
        wp.launch(kswarm.seed_rng, dim=P, inputs=[5, rng], device="cpu")
        rng0 = rng.numpy().copy()
        x = wp.array(spread, dtype=float, device="cpu")
        v = wp.array(v0, dtype=float, device="cpu")
        handicap = wp.array(np.full(P, 7.0, np.float32), dtype=float, device="cpu")
        wp.launch(kswarm.reset_forearms, dim=P,
                  inputs=[wp.array(masks, dtype=float, device="cpu"), ONE_GROUP, every, 0.01, arr(sigma_v), arr(DOF_LOWER),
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
        trk = Tracker(cams, body, tracker_config(FAST, limb_reset_every=0, forearm_reset_every=every,
                                                 forearm_margin=margin, seed=seed))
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
