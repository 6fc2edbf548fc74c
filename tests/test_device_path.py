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


# ------------------------------------------------------------------------------------- the daemon
@pytest.fixture(scope="module")
def tiny_rec(tmp_path_factory):
    from tiny import tiny_recording

    return tiny_recording(tmp_path_factory.mktemp("tinyrec") / "tiny", 8)


def _doc(tiny_rec, tmp, **over):
    from tiny import pipeline_doc

    return pipeline_doc(tiny_rec, tmp, tiny_tracker(3), (120, 68), **over)


@pytest.mark.timeout(180)
@pytest.mark.parametrize("live", [False, True])
def test_daemon_on_the_device_path(tiny_rec, tmp_path, caplog, live):
    """processing.device: cpu runs the device path on the CPU device: every frame set is estimated
    (lossless) or estimated or dropped (live, with a slow consumer), and every slot comes back."""
    import logging
    import time

    from tiny import read_jsonl
    from trackerd.config import config_from_dict
    from trackerd.daemon.pipeline import Pipeline
    from trackerd.imaging.device import DeviceProcessor

    over = {"processing": {"tracking_size": [120, 68], "device": "cpu"}}
    if live:
        over.update(sources={"pacing": "realtime", "speed": 1.0}, ring_buffer={"policy": "live", "capacity": 2})
    cfg = config_from_dict(_doc(tiny_rec, tmp_path, **over), source="<test>")
    slow = (lambda est, fs: time.sleep(0.1)) if live else None
    with caplog.at_level(logging.INFO, logger="trackerd"):
        pipe = Pipeline(cfg, on_estimate=slow).start()
        try:
            assert pipe.run_until(__import__("threading").Event()) == "eos"
        finally:
            st = pipe.stop()
    assert isinstance(pipe.pool, DeviceProcessor)
    assert any("device path" in r.getMessage() for r in caplog.records)
    assert st.tracked + st.drops_total == st.produced == 8
    if live:
        assert st.drops["evaluation_queue"] > 0      # dropped sets gave their slots back (below)
    else:
        assert st.tracked == 8
    poses = read_jsonl(tmp_path / "poses.jsonl")
    assert len(poses) == st.tracked and poses[-1]["tracking_state"] == "tracking"
    assert pipe.pool.free_slots == len(pipe.pool.slots)


def test_processing_device_choice(tiny_rec, tmp_path):
    from trackerd.config import config_from_dict
    from trackerd.daemon.pipeline import processing_device
    from trackerd.errors import ConfigError

    pcfg = ProcessingConfig()
    assert processing_device("auto", ["cpu"], pcfg) == (None, "the tracker runs on cpu")
    assert processing_device("auto", ["cuda:0"], pcfg)[0] == "cuda:0"
    assert processing_device("auto", ["cuda:0", "cuda:1"], pcfg)[0] is None
    assert processing_device("auto", ["cuda:0"], ProcessingConfig(background="mog2"))[0] is None
    assert processing_device("host", ["cuda:0"], pcfg)[0] is None
    assert processing_device("cpu", ["cpu"], pcfg)[0] == "cpu"
    with pytest.raises(ConfigError, match="processing.device"):
        processing_device("cuda:0", ["cpu"], pcfg, "t.yaml")
    with pytest.raises(ConfigError, match="processing.device.*no device implementation"):
        processing_device("cpu", ["cpu"], ProcessingConfig(background="knn"))
    with pytest.raises(ConfigError, match="processing.device: expected host, auto, cpu, cuda or cuda:N"):
        config_from_dict(_doc(tiny_rec, tmp_path, processing={"device": "gpu"}), source="<test>")
    cfg = config_from_dict(_doc(tiny_rec, tmp_path, processing={"device": "cuda"}), source="<test>")
    assert cfg.processing.device == "cuda:0" and "device" not in cfg.processing.options


def test_replay_processing_device_option(tiny_rec, tmp_path):
    import argparse

    from trackerd.commands import replay
    from trackerd.config import config_from_dict

    p = argparse.ArgumentParser()
    replay.add_arguments(p)
    args = p.parse_args([str(tiny_rec), "--speed", "max", "--lossless", "--processing-device", "host"])
    cfg = config_from_dict(replay.replay_doc(args), source="<test>")
    assert cfg.processing.device == "host"
    from trackerd.errors import ConfigError

    args = p.parse_args([str(tiny_rec), "--processing-device", "gpu0"])
    with pytest.raises(ConfigError, match="processing.device"):
        config_from_dict(replay.replay_doc(args), source="<test>")


def test_body_fit_on_the_device_path(rec):
    """The body fit's window takes the maps of every body_fit_spacing-th tracked frame: on the device
    path they stay on the device (no tracked frame's maps are copied to the host), and the fit runs."""
    cams = tracking_cameras(rec, SIZE)
    cfg = tracker_config(tiny_tracker(3), body_fit_rounds=1, body_fit_window=2, body_fit_spacing=1,
                         body_fit_population=8, body_fit_generations=1)
    pcfg = ProcessingConfig(tracking_size=SIZE)
    dev = Tracker(cams, "medium", cfg, device="cpu")
    dp = DeviceProcessor(len(cams), pcfg, "cpu", plates=rec.backgrounds(), input_sizes=[SIZE] * len(cams))
    dev.engine.attach_maps(dp.slots)
    loaded = []
    for k, images in enumerate(rec.iter_frames()):
        od = dp.process(frameset(k, images))
        tracking = dev.initialized
        est = dev.step(od.observations, k, maps=od.maps)
        if tracking:
            loaded.append(od.observations.loaded)
            assert np.abs(est.joints - forward_kinematics(est.state, dev.body).joints).max() < 1e-5
        dp.release(od.maps)
    assert dev.fits_done == 1
    # the window's frames were kept on the device, no tracked frame went to the host
    assert len(loaded) >= 3 and not any(loaded)
