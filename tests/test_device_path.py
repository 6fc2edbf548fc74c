"""The device observation path end to end on Warp's CPU device: DeviceProcessor -> SwarmEngine
(device maps, the frame's tail in kernels/output.py) -> Tracker, against the host path and the numpy
references (trackerd.track.appearance.learn/follow, trackerd.model.body.forward_kinematics)."""
from __future__ import annotations

import numpy as np
import pytest

from tiny import BVH, tiny_tracker, tracker_config
from trackerd.imaging.device import DeviceProcessor
from trackerd.imaging.processing import ProcessingConfig, ProcessingPool
from trackerd.model.body import DOF_INDEX, forward_kinematics
from trackerd.records import FrameSet
from trackerd.track import appearance as appear
from trackerd.track.offline import tracking_cameras
from trackerd.track.tracker import Tracker

SIZE = (128, 72)


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    from trackerd.formats.recording import Recording
    from trackerd.sim.synth import synthesize

    out = tmp_path_factory.mktemp("devpath") / "rec"
    synthesize(BVH, out, cameras=3, size=SIZE, fps=25.0, frames=5, noise=1.0)
    return Recording.open(out)


def frameset(k, images):
    return FrameSet(seq=k, index=k, images=list(images), t_capture=[0.0] * len(images), valid=[True] * len(images))


def setup(rec, **over):
    cams = tracking_cameras(rec, SIZE)
    cfg = tracker_config(tiny_tracker(3), **over)
    pcfg = ProcessingConfig(tracking_size=SIZE)
    host = Tracker(cams, rec.body_dims, cfg, device="cpu")
    dev = Tracker(cams, rec.body_dims, cfg, device="cpu")
    dp = DeviceProcessor(len(cams), pcfg, "cpu", plates=rec.backgrounds(), input_sizes=[SIZE] * len(cams))
    dev.engine.attach_maps(dp.slots)
    pool = ProcessingPool(len(cams), pcfg, workers=1, plates=rec.backgrounds())
    return cams, cfg, host, dev, dp, pool


def test_device_path_tracks_like_the_host_path(rec):
    cams, cfg, host, dev, dp, pool = setup(rec)
    a = cfg.advanced
    assert a.appearance > 0 and a.appearance_update > 0        # the shipped defaults follow the colours
    followed = 0
    for k, images in enumerate(rec.iter_frames()):
        fs = frameset(k, images)
        oh = pool.process_serial(fs)
        od = dp.process(fs)
        before = dev.appearance
        tracking = dev.initialized
        eh = host.step(oh.observations, k)
        ed = dev.step(od.observations, k, maps=od.maps)
        # the steady-state frame never copies the maps to the host
        assert od.observations.loaded == (not tracking)
        assert eh.tracking_state == ed.tracking_state
        assert abs(eh.fitness - ed.fitness) < 0.05          # other maps, so other particles: close, not equal
        assert np.isfinite(ed.state).all()
        # the graph's joints are the numpy forward kinematics of the output pose
        assert np.abs(ed.joints - forward_kinematics(ed.state, dev.body).joints).max() < 1e-5
        if tracking and before is not None:
            obs = list(od.observations)                           # host copies, for the reference
            seen = appear.learn(ed.state, dev.body, cams, [o.image for o in obs], [o.silhouette for o in obs],
                                a.appearance_samples, min_samples=a.appearance_min_samples)
            want = appear.follow(before, seen, a.appearance_update)
            got = dev.appearance
            assert np.array_equal(got.enabled, want.enabled)
            assert np.abs(got.colours - want.colours).max() < 1e-5
            assert np.array_equal(got.samples, want.samples)
            followed += 1
        dp.release(od.maps)
    assert followed >= 3


def test_heading_wraps_on_the_device(rec):
    cams, cfg, host, dev, dp, pool = setup(rec, appearance=0.0)
    frames = list(rec.iter_frames())
    fs = frameset(0, frames[0])
    # start both tracks from the ground truth turned by a full turn: the output heading is beyond pi
    truth = np.asarray(rec.ground_truth_states()[0], dtype=np.float64)
    turned = truth.copy()
    turned[DOF_INDEX["root_yaw"]] += 2 * np.pi if truth[DOF_INDEX["root_yaw"]] <= 0 else -2 * np.pi
    assert abs(turned[DOF_INDEX["root_yaw"]]) > np.pi
    for t in (host, dev):
        t.start_at(turned, rec.body_dims)
    eh = host.step(pool.process_serial(fs).observations, 0)
    od = dp.process(fs)
    ed = dev.step(od.observations, 0, maps=od.maps)
    dp.release(od.maps)
    for e in (eh, ed):
        assert -np.pi <= e.state[DOF_INDEX["root_yaw"]] <= np.pi
    assert abs(eh.state[DOF_INDEX["root_yaw"]] - ed.state[DOF_INDEX["root_yaw"]]) < 0.2
    # the wrapped pose is both motion-model centres, as the host's set_center(wrapped) makes it
    cp, cp2 = dev.engine.center_prev.numpy(), dev.engine.center_prev2.numpy()
    assert np.allclose(cp, ed.state, atol=1e-6) and np.allclose(cp2, ed.state, atol=1e-6)


def test_maps_for_another_shape_are_refused(rec):
    cams, cfg, host, dev, dp, pool = setup(rec)
    other = DeviceProcessor(len(cams), ProcessingConfig(tracking_size=(64, 36)), "cpu", plates=rec.backgrounds(),
                            input_sizes=[SIZE] * len(cams))
    od = other.process(frameset(0, next(rec.iter_frames())))
    assert not dev.engine.accepts(od.maps)
    with pytest.raises(ValueError, match="tracking size"):
        dev.engine.set_device_observations(od.maps)
