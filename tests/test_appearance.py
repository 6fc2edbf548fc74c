"""The appearance model (trackerd/appearance.py) on a rendered recording, and the tracker's use of it."""
from __future__ import annotations

import numpy as np
import pytest

from trackerd.track import appearance as appear
from trackerd.model.body import NSEG, SEGMENTS
from trackerd.errors import ConfigError
from trackerd.track.geometry import chromaticity
from trackerd.track.offline import recording_observations, tracking_cameras
from trackerd.imaging.processing import ProcessingConfig
from trackerd.formats.recording import Recording
from trackerd.sim.synth import Palette
from trackerd.track.config import TrackerConfig
from trackerd.track.tracker import Tracker

from tiny import tiny_recording, tiny_tracker, tracker_config


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tiny_recording(tmp_path_factory.mktemp("appear") / "rec", frames=3, cameras=4, size=(240, 135))
    rec = Recording.open(folder)
    proc = ProcessingConfig(tracking_size=(240, 135))
    obs = [o for _, _, o, _ in recording_observations(rec, proc, 0, 3)]
    return rec, tracking_cameras(rec, proc.tracking_size), obs


def test_learn_recovers_the_clothing_colours(scene):
    rec, cams, obs = scene
    truth = rec.ground_truth_states()
    model = appear.learn(truth[0], rec.body_dims, cams, [o.image for o in obs[0]],
                         [o.silhouette for o in obs[0]])
    palette = chromaticity(Palette.clothing(0).colours)      # the renderer's colours, before shading
    assert model.enabled.sum() >= 9, model.samples
    err = np.abs(model.colours - palette).max(axis=1)
    assert err[model.enabled].max() < 0.05, dict(zip(SEGMENTS, err.round(3)))
    torso, forearm = SEGMENTS.index("torso"), SEGMENTS.index("r_lower_arm")
    assert model.enabled[forearm] and model.enabled[torso]
    # skin against the shirt: the cue the silhouette lacks
    gap = np.linalg.norm(palette[forearm] - palette[torso])
    assert gap > 0.15 and np.linalg.norm(model.colours[forearm] - model.colours[torso]) > 0.8 * gap
    # a pose 0.3 m to the side samples the background instead: other colours
    off = truth[0].copy()
    off[0] += 0.3
    wrong = appear.learn(off, rec.body_dims, cams, [o.image for o in obs[0]], [o.silhouette for o in obs[0]])
    assert wrong.samples.sum() < model.samples.sum()


def test_learn_leaves_out_cones_without_samples(scene):
    rec, cams, obs = scene
    truth = rec.ground_truth_states()
    images, sils = [o.image for o in obs[0]], [o.silhouette for o in obs[0]]
    some = appear.learn(truth[0], rec.body_dims, cams, images, sils, cones=("l_lower_arm", "r_lower_arm"))
    assert [SEGMENTS[s] for s in range(NSEG) if some.enabled[s]] == ["l_lower_arm", "r_lower_arm"]
    none = appear.learn(truth[0], rec.body_dims, cams, images, sils, min_samples=10_000)
    assert not none.enabled.any() and none.samples.sum() > 100
    # a camera without an image (or not valid) adds no samples
    fewer = appear.learn(truth[0], rec.body_dims, cams, [None] + images[1:], sils)
    assert fewer.samples.sum() < some.samples.sum() or fewer.samples.sum() < none.samples.sum()
    with pytest.raises(ValueError, match="along"):
        appear.learn(truth[0], rec.body_dims, cams, images, sils, along=0)


def test_follow_moves_towards_later_colours():
    a = appear.AppearanceModel(colours=np.full((NSEG, 3), 0.2, np.float32), enabled=np.arange(NSEG) < 5,
                               samples=np.full(NSEG, 10))
    b = appear.AppearanceModel(colours=np.full((NSEG, 3), 0.4, np.float32), enabled=np.arange(NSEG) >= 3,
                               samples=np.full(NSEG, 12))
    f = appear.follow(a, b, 0.25)
    assert np.allclose(f.colours[:3], 0.2)            # not seen now: kept
    assert np.allclose(f.colours[3:5], 0.25)          # seen in both: moved a quarter of the way
    assert np.allclose(f.colours[5:], 0.4)            # first seen now: taken
    assert f.enabled.all()


def test_vectorised_cone_samples_match_the_point_by_point_reference(scene):
    """appearance.cone_samples (all of a camera's samples at once, run in every frame by a track
    that follows the colours) gives exactly the samples of the reference's point-by-point visibility
    test, on the true poses and on poses off the truth (other occlusions, cones partly off the image)."""
    rec, cams, obs = scene
    truth = rec.ground_truth_states()
    rng = np.random.default_rng(3)
    from trackerd.model.body import clamp_to_limits
    total = 0
    for f in range(3):
        for trial in range(3):
            state = truth[f].copy()
            if trial:
                state = clamp_to_limits(state + rng.normal(0.0, 0.4, state.shape))
                state[:3] = truth[f][:3] + rng.normal(0.0, 0.15 * trial, 3)
            images = [o.image for o in obs[f]]
            sils = [o.silhouette for o in obs[f]]
            if trial == 2:
                images[1] = None                       # a camera without a colour image
            got = appear.cone_samples(state, rec.body_dims, cams, images, sils, 5)
            want = appear.cone_samples_reference(state, rec.body_dims, cams, images, sils, 5)
            for s in range(NSEG):
                assert len(got[s]) == len(want[s]), (f, trial, SEGMENTS[s])
                if want[s]:
                    np.testing.assert_array_equal(np.asarray(got[s]), np.asarray(want[s]))
                total += len(want[s])
    assert total > 500


def test_tracker_learns_the_colours_at_the_start_and_forgets_them_on_reset(scene):
    rec, cams, obs = scene
    cfg = tracker_config(tiny_tracker(3), appearance=1.0)
    trk = Tracker(cams, rec.body_dims, cfg)
    assert trk.appearance is None
    est = trk.step(obs[0], 0)
    assert trk.initialized and trk.appearance is not None and trk.appearance.enabled.sum() >= 6
    e1 = trk.step(obs[1], 1)
    # the fitness now holds the appearance term: a track on the same frames without it scores lower
    plain = Tracker(cams, rec.body_dims, tracker_config(tiny_tracker(3)))
    plain.step(obs[0], 0)
    plain.engine.set_observations(*plain._obs_arrays(obs[1]))
    f_plain = plain.engine.evaluate_states(e1.state[None])[0][0]
    assert e1.fitness > f_plain + 0.05, (e1.fitness, f_plain)
    assert est.tracking_state == "initializing" and e1.tracking_state == "tracking"
    trk.reset()
    trk.start_at(e1.state, rec.body_dims)
    assert trk.appearance is None                      # a new track learns its own colours


@pytest.mark.parametrize("key,value,expected", [
    ("appearance", -1.0, "a number >= 0"),
    ("appearance_samples", 0, "an integer >= 1"),
    ("appearance_tau", 0.0, "a number in (0, 1]"),
    ("appearance_update", 1.5, "a number in [0, 1]"),
])
def test_appearance_config_errors_name_the_key(key, value, expected):
    with pytest.raises(ConfigError) as e:
        TrackerConfig.from_dict({"advanced": {key: value}}, source="trackerd.yaml")
    assert f"tracker.advanced.{key}" in str(e.value) and expected in str(e.value)


def test_two_passes_keep_the_forward_colours(scene, tmp_path, monkeypatch):
    from trackerd.track.offline import backward_pass, track_observations, track_recording
    rec, cams, obs = scene
    # colours learned once per track: the backward pass scores the forward track's very colours
    cfg = tracker_config(tiny_tracker(2), appearance=0.5, appearance_update=0.0, fps=25.0)
    seq = list(enumerate(obs))
    fwd_tracker = Tracker(cams, rec.body_dims, cfg)
    fwd = track_observations(fwd_tracker, seq)
    back_tracker = Tracker(cams, rec.body_dims, cfg)
    back, _ = backward_pass(back_tracker, fwd, seq[::-1], body=fwd_tracker.body, appearance=fwd_tracker.appearance)
    assert back_tracker.appearance is fwd_tracker.appearance and back[-1].tracking_state == "tracking"
    # followed (the default): the backward pass goes on from the forward's colours (its first
    # update moves them), it does not learn a fresh model from its own first frame
    cfg = tracker_config(tiny_tracker(2), appearance=0.5, appearance_update=0.5, fps=25.0)
    fwd_tracker = Tracker(cams, rec.body_dims, cfg)
    fwd = track_observations(fwd_tracker, seq)
    start = fwd_tracker.appearance
    followed = []
    real_follow = appear.follow
    monkeypatch.setattr(appear, "follow", lambda m, seen, rate: followed.append(m) or real_follow(m, seen, rate))
    back_tracker = Tracker(cams, rec.body_dims, cfg)
    back, _ = backward_pass(back_tracker, fwd, seq[::-1], body=fwd_tracker.body, appearance=start)
    assert len(followed) == len(seq) and followed[0] is start and back_tracker.appearance is not start
    # the same through trackerd track --passes 2 (the colour images kept for the backward pass)
    cfg = tracker_config(tiny_tracker(2), appearance=0.5, fps=25.0)
    out = tmp_path / "poses.jsonl"
    got = track_recording(rec, out, cfg, ProcessingConfig(tracking_size=(240, 135)), body="recording",
                          progress=False, passes=2)
    rows = [r for r in map(__import__("json").loads, out.read_text().splitlines())]
    assert got["frames"] == 3 and len(rows) == 3
    assert {r["pass"] for r in rows} <= {"forward", "backward"} and "from_backward" in got["states"]
    assert all(np.isfinite(r["fitness"]) and r["fitness"] < 0.9 for r in rows)


def test_input_errors_survive_a_worker_process():
    """An error raised in a sweep worker reaches the parent with its fields (it used to break the
    pool's result queue: the exception could not be unpickled)."""
    import pickle
    e = ConfigError("trackerd.yaml", "tracker.appearance", "a finite number >= 0", -1)
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is ConfigError and str(back) == str(e) and back.field == "tracker.appearance"


def test_colours_follow_the_frames_at_the_update_rate(scene):
    rec, cams, obs = scene
    trk = Tracker(cams, rec.body_dims, tracker_config(tiny_tracker(3), appearance=0.5,
                                                        appearance_update=0.5))
    trk.step(obs[0], 0)
    first = trk.appearance
    est = trk.step(obs[1], 1)
    seen = appear.learn(est.state, trk.body, cams, [o.image for o in obs[1]], [o.silhouette for o in obs[1]],
                        along=trk.config.advanced.appearance_samples)
    both = first.enabled & seen.enabled
    assert both.sum() >= 6 and trk.appearance is not first
    np.testing.assert_allclose(trk.appearance.colours[both], 0.5 * (first.colours[both] + seen.colours[both]),
                               atol=1e-6)
