"""The body fit (trackerd.track.bodyfit) on Warp's CPU device: silhouettes of a subject whose
proportions differ from the start's body, the poses known; the fit must move the proportions towards
the subject's and never end worse than it began."""
from __future__ import annotations

import numpy as np
import pytest

from trackerd.model.body import DOF_INDEX, BodyDims
from trackerd.track.bodyfit import GROUPS, FitFrame, apply_scales, fit_body
from trackerd.track.config import paper_config
from trackerd.track.engine import SwarmEngine

from test_kernels import DEV, observations_for, random_rig, random_states

TRUE_SCALES = {"upper_leg": 1.12, "lower_leg": 0.92, "upper_arm": 1.10, "shoulder_width": 0.88}


def _scene(seed=3, frames=5):
    rng = np.random.default_rng(seed)
    start = BodyDims()
    truth = apply_scales(start, [TRUE_SCALES.get(g, 1.0) for g in GROUPS], name="subject")
    cams = random_rig(rng, 4, 128, 96)
    window = []
    for _ in range(frames):
        state = random_states(rng, 1, truth, spread=0.5)[0]
        state[:2] = rng.uniform(-0.2, 0.2, 2)
        state[2] = truth.standing_root_height()
        for knee in ("l_knee_flex", "r_knee_flex"):      # bent knees show where the knee is
            state[DOF_INDEX[knee]] = rng.uniform(0.5, 1.2)
        sils, dists = observations_for(rng, cams, truth, state, blobs=False)
        window.append(FitFrame(state, sils, dists, np.ones(4, np.int32), [None] * 4))
    return rng, start, truth, cams, window


def test_apply_scales_scales_only_the_groups_fields():
    b = BodyDims()
    s = np.ones(len(GROUPS))
    s[GROUPS.index("upper_leg")] = 1.2
    out = apply_scales(b, s)
    assert out.upper_leg_len == pytest.approx(1.2 * b.upper_leg_len)
    assert out.lower_leg_len == b.lower_leg_len and out.hip_half_width == b.hip_half_width
    assert out.height == pytest.approx(out.model_height())


def test_fit_moves_the_proportions_towards_the_subjects():
    rng, start, truth, cams, window = _scene()
    eng = SwarmEngine(cams, start, paper_config(48, 1), device=DEV, use_graph=False)
    fit = fit_body(eng, start, window, rng=rng, population=48, generations=12)
    assert fit.fitness_after < fit.fitness_before - 0.01
    for g, want in TRUE_SCALES.items():     # each proportion at least a quarter of the way there
        got = fit.scales[g]
        assert np.log(got) / np.log(want) > 0.25, (g, got, want)
    for g in ("upper_arm", "shoulder_width"):  # the arms' and shoulders' within 3 %
        assert abs(np.log(fit.scales[g] / TRUE_SCALES[g])) < 0.03, (g, fit.scales[g])
    leg = lambda b: b.upper_leg_len + b.lower_leg_len
    assert leg(fit.body) == pytest.approx(leg(truth), rel=0.02)
    # the swarm's own body is what it was (the fit scores candidates beside it)
    assert np.allclose(eng.body.numpy()[0], start.as_vector().astype(np.float32))


def test_fit_on_the_kept_window_equals_the_fit_on_host_arrays():
    """The tracker's window stays on the device (SwarmEngine.keep_observations after each frame it
    takes, FitFrame.slot): the fit scores the same observations as from host arrays, to the bit,
    and a frame tracked after a kept one does not change what was kept."""
    _, start, truth, cams, window = _scene(seed=7, frames=5)
    host = SwarmEngine(cams, start, paper_config(48, 1), device=DEV, use_graph=False)
    want = fit_body(host, start, window, rng=np.random.default_rng(11), population=48, generations=3)
    dev = SwarmEngine(cams, start, paper_config(48, 1), device=DEV, use_graph=False)
    assert dev.kept_slots == dev.config.advanced.body_fit_window >= len(window)
    kept = []
    for k, fr in enumerate(window):
        dev.set_observations(fr.sils, fr.dists, fr.valid, fr.images)
        dev.run_frame()
        dev.keep_observations(k)
        kept.append(FitFrame(fr.state, slot=k))
    other = window[0]
    dev.set_observations(np.zeros_like(other.sils), np.ones_like(other.dists), other.valid)
    dev.run_frame()                                      # the frame after: its own maps, not kept
    got = fit_body(dev, start, kept, rng=np.random.default_rng(11), population=48, generations=3)
    assert got.scales == want.scales and got.dz == want.dz
    assert got.fitness_before == want.fitness_before and got.fitness_after == want.fitness_after
    with pytest.raises(ValueError, match="slot"):
        dev.keep_observations(dev.kept_slots)


def test_fit_of_the_right_body_stays_put():
    rng, start, truth, cams, window = _scene(seed=5, frames=3)
    eng = SwarmEngine(cams, truth, paper_config(32, 1), device=DEV, use_graph=False)
    fit = fit_body(eng, truth, window, rng=rng, population=32, generations=4)
    assert fit.fitness_after <= fit.fitness_before
    assert all(abs(np.log(v)) < 0.05 for v in fit.scales.values()), fit.scales


def test_fit_needs_frames():
    rng, start, truth, cams, window = _scene(frames=1)
    eng = SwarmEngine(cams, start, paper_config(8, 1), device=DEV, use_graph=False)
    with pytest.raises(ValueError, match="no frames"):
        fit_body(eng, start, [], rng=rng)


def test_a_fit_spread_over_frames_equals_the_fit_in_one_go():
    """fit_steps with the swarm tracking between its steps (as the tracker runs it, a few launches a
    frame) gives the same body as fit_body on the same window and seed."""
    from trackerd.track.bodyfit import fit_steps
    rng, start, truth, cams, window = _scene(seed=7, frames=3)
    eng = SwarmEngine(cams, start, paper_config(32, 2), device=DEV, use_graph=False)
    whole = fit_body(eng, start, window, rng=np.random.default_rng(1), population=32, generations=3)
    steps = fit_steps(eng, start, window, rng=np.random.default_rng(1), population=32, generations=3)
    n = 0
    while True:
        try:
            next(steps)
        except StopIteration as done:
            sliced = done.value
            break
        n += 1
        eng.set_observations(window[0].sils, window[0].dists)   # a tracked frame between the steps
        eng.set_center(window[0].state)
        eng.run_frame()
    assert n == 3 * (1 + 3)                  # one step per window frame: the start's score, then each generation's
    assert sliced.scales == whole.scales and sliced.dz == whole.dz
    assert sliced.fitness_after == pytest.approx(whole.fitness_after, abs=1e-6)


def test_the_tracker_fits_the_body_beside_the_tracking_and_reports_it(tmp_path):
    """A track of a synthetic recording: the window fills, the fit runs a launch a frame, the frame
    that takes the fitted body reports its dimensions, and a fixed body is never fitted."""
    from tiny import tiny_recording, tiny_tracker, tracker_config
    from trackerd.formats.recording import Recording
    from trackerd.imaging.config import ProcessingConfig
    from trackerd.track.offline import recording_observations, tracking_cameras
    from trackerd.track.tracker import Tracker
    rec = Recording.open(tiny_recording(tmp_path / "rec", 14))
    proc = ProcessingConfig.from_dict({"tracking_size": [120, 68]})
    cams = tracking_cameras(rec, proc.tracking_size)
    obs = [o for _, _, o, _ in recording_observations(rec, proc, 0, 14)]
    cfg = tracker_config(tiny_tracker(4), body_fit_rounds=1, body_fit_window=3, body_fit_spacing=1,
                         body_fit_slice=1, body_fit_generations=2, body_fit_population=16)
    trk = Tracker(cams, "auto", cfg)
    ests = [trk.step(o, i) for i, o in enumerate(obs)]
    reported = [e.frame for e in ests if e.body_dims is not None]
    assert reported[0] == 0                              # the start's body
    assert trk.fits_done == 1
    # window frames 1-3, then (1 + 2 generations) x 3 launches, one a frame: done on frame 12
    assert trk.body.name.endswith("+fit")              # this window's fit beats the start's body
    assert reported[1:] == [12] and ests[12].body_dims["upper_leg_len"] == pytest.approx(trk.body.upper_leg_len)
    fixed = Tracker(cams, rec.body_dims, cfg)
    assert all(fixed.step(o, i).body_dims is None or i == 0 for i, o in enumerate(obs[:6])) and fixed.fits_done == 0
