"""The CUDA path against the CPU reference, in one command on a machine with a GPU:

    python -m pytest -q -m cuda tests/

(skipped without a CUDA device, tests/conftest.py). Image processing on CUDA against the same kernels
on the CPU device and against OpenCV; the PSO kernels' fitness on CUDA against the CPU device; the
device observation path (appearance learning, joints) against the numpy references; the daemon
with the device path chosen automatically; bench --pipeline."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from test_device_path import SIZE, frameset as frameset_k, rec  # noqa: F401  (fixture)
from test_imaging_device import _blobs, _canny, frameset, render  # noqa: F401  (fixture)
from tiny import tiny_recording, tiny_tracker, tracker_config
from trackerd.imaging.device import DeviceProcessor
from trackerd.imaging.processing import ProcessingConfig, build_observation

pytestmark = [pytest.mark.cuda, pytest.mark.timeout(900)]
DEV = "cuda:0"


def _process(dp, frames_list):
    return [dp.process_host(frameset(fr, seq=k)).observations for k, fr in enumerate(frames_list)]


@pytest.mark.parametrize("size", [(96, 54), (144, 81)])
def test_processing_cuda_equals_cpu(render, size):
    plates, frames = render
    cfg = ProcessingConfig(tracking_size=size, distance_max=12.0)
    cpu = DeviceProcessor(2, cfg, "cpu", plates=plates, input_sizes=[(192, 108)] * 2)
    gpu = DeviceProcessor(2, cfg, DEV, plates=plates, input_sizes=[(192, 108)] * 2)
    assert gpu.graphs is not None
    exact = size == (96, 54)
    for oc, og in zip(_process(cpu, frames), _process(gpu, frames)):
        for c, g in zip(oc, og):
            assert c.valid == g.valid
            diff = np.abs(c.image.astype(int) - g.image)
            assert diff.max() <= (0 if exact else 1)
            agree = (c.silhouette == g.silhouette).mean()
            assert agree == 1.0 if exact else agree >= 0.999
            if np.array_equal(c.edges, g.edges):
                assert np.abs(c.distance - g.distance).max() < 1e-6
            else:
                assert not exact and (c.edges == g.edges).mean() >= 0.999


def test_floor_test_cuda_equals_cpu(tmp_path):
    """The floor test and the near rule in the CUDA graph, against the CPU device, on a 4-camera
    capsule render in the room's colours."""
    from test_imaging_device import BVH
    from trackerd.formats.recording import Recording
    from trackerd.imaging.floor import rig_floor
    from trackerd.sim.synth import synthesize
    from trackerd.track.offline import tracking_cameras

    size = (192, 108)
    synthesize(BVH, tmp_path / "rec", cameras=4, size=size, frames=3, seed=7, fmt="png", body_render="capsules",
               clothing="camouflage", subject="mocap", layout="ring", noise=2.0, shadow=0.5)
    rec = Recording.open(tmp_path / "rec")
    cfg = ProcessingConfig(tracking_size=size)
    floor = rig_floor(tracking_cameras(rec, size))
    kw = dict(plates=rec.backgrounds(), input_sizes=[size] * 4, floor=floor)
    cpu, gpu = DeviceProcessor(4, cfg, "cpu", **kw), DeviceProcessor(4, cfg, DEV, **kw)
    assert gpu.graphs is not None and gpu.floor_index is not None
    frames = list(rec.iter_frames())
    for oc, og in zip(_process(cpu, frames), _process(gpu, frames)):
        for c, g in zip(oc, og):
            assert np.array_equal(c.silhouette, g.silhouette)


def test_processing_graph_equals_direct_launches(render):
    plates, frames = render
    cfg = ProcessingConfig(tracking_size=(96, 54))
    a = DeviceProcessor(2, cfg, DEV, plates=plates, input_sizes=[(192, 108)] * 2, use_graph=True)
    b = DeviceProcessor(2, cfg, DEV, plates=plates, input_sizes=[(192, 108)] * 2, use_graph=False)
    assert a.graphs is not None and b.graphs is None
    for oa, ob in zip(_process(a, frames * 2), _process(b, frames * 2)):    # every slot's graph
        for x, y in zip(oa, ob):
            assert np.array_equal(x.silhouette, y.silhouette) and np.array_equal(x.edges, y.edges)
            assert np.array_equal(x.distance, y.distance) and np.array_equal(x.image, y.image)


def test_cleanup_cuda_bit_for_bit_at_full_size():
    """Union-find under real concurrency (thousands of threads uniting at once), 480x270, 4 cameras,
    several rounds: the host's components, selection and holes, bit for bit."""
    rng = np.random.default_rng(7)
    h, w = 270, 480
    plate = np.zeros((h, w, 3), np.uint8)
    for options in ({}, {"max_components": 0, "keep_fraction": 0.0, "min_component_area": 0, "fill_holes_max": 1.0},
                    {"max_components": 3, "keep_fraction": 0.05}):
        cfg = ProcessingConfig(tracking_size=None, **options)
        dp = DeviceProcessor(4, cfg, DEV, plates=[plate] * 4, input_sizes=[(w, h)] * 4)
        for _ in range(3):
            frames = [np.dstack([cv2.resize(_blobs(rng, 60, 90), (w, h), interpolation=cv2.INTER_NEAREST)] * 3)
                      for _ in range(4)]
            for f, d in zip(frames, dp.process_host(frameset(frames)).observations):
                hst = build_observation(f, plate, cfg)
                assert np.array_equal(hst.silhouette, d.silhouette)
                assert np.array_equal(hst.edges, d.edges)


def test_canny_cuda_bit_for_bit():
    rng = np.random.default_rng(3)
    for blur in (False, True):
        img = rng.integers(0, 256, (270, 480)).astype(np.uint8)
        if blur:
            img = cv2.GaussianBlur(img, (5, 5), 1.5)
        want = (cv2.Canny(img, 50, 150) > 0).astype(np.uint8)
        assert np.array_equal(_canny(img, 50, 150, DEV), want)


@pytest.mark.parametrize("config", ["paper", "defaults"])
def test_fitness_kernels_cuda_match_cpu(config):
    """The PSO's evaluation (FK, projection, rasterisation, edge and appearance terms) of the same
    poses on the same observations: CUDA against the CPU device."""
    from trackerd.bench.pso import SHIRT_BGR, bench_observations, bench_pose, bench_rig
    from trackerd.model.body import BodyDims
    from trackerd.track.config import TrackerConfig, paper_config
    from trackerd.track.engine import SwarmEngine
    from trackerd.track.geometry import chromaticity

    body = BodyDims()
    cams = bench_rig(4, 480, 270)
    pose = bench_pose(body)
    sils, dists = bench_observations(cams, body, pose)
    cfg = paper_config(64, 2) if config == "paper" else TrackerConfig(particles=64, iterations=2)
    images = None
    if config == "defaults":
        images = np.zeros(sils.shape + (3,), np.uint8)
        images[sils > 0] = SHIRT_BGR
    rng = np.random.default_rng(0)
    states = pose[None] + rng.normal(0, 0.05, (64, pose.size))
    out = []
    for dev in ("cpu", DEV):
        eng = SwarmEngine(cams, body, cfg, device=dev, use_graph=False)
        if images is not None:
            eng.set_appearance(np.tile(chromaticity(np.array(SHIRT_BGR, np.uint8)), (11, 1)), np.ones(11, bool))
        eng.set_observations(sils, dists, images=images)
        out.append(eng.evaluate_states(states))
    (fc, cc, nc, ic), (fg, cg, ng, ig) = out
    assert np.abs(fc - fg).max() < 1e-3 and np.abs(cc - cg).max() < 1e-3
    # pixel counts: equal but for pixel centres on a trapezoid's edge (float rounding, FMA)
    assert np.abs(nc - ng).max() <= max(3, int(0.01 * nc.max()))


def test_device_path_tracker_on_cuda(rec):  # noqa: F811
    from trackerd.imaging.processing import ProcessingPool  # noqa: F401
    from trackerd.model.body import forward_kinematics
    from trackerd.track import appearance as appear
    from trackerd.track.offline import tracking_cameras
    from trackerd.track.tracker import Tracker

    cams = tracking_cameras(rec, SIZE)
    cfg = tracker_config(tiny_tracker(3))
    a = cfg.advanced
    dp = DeviceProcessor(len(cams), ProcessingConfig(tracking_size=SIZE), DEV, plates=rec.backgrounds(),
                         input_sizes=[SIZE] * len(cams))
    trk = Tracker(cams, rec.body_dims, cfg, device=DEV)
    trk.engine.attach_maps(dp.slots)
    followed = 0
    for k, images in enumerate(rec.iter_frames()):
        od = dp.process(frameset_k(k, images))
        before = trk.appearance
        tracking = trk.initialized
        est = trk.step(od.observations, k, maps=od.maps)
        assert od.observations.loaded == (not tracking)
        assert np.isfinite(est.state).all() and np.isfinite(est.fitness)
        assert np.abs(est.joints - forward_kinematics(est.state, trk.body).joints).max() < 1e-4
        if tracking and before is not None:
            obs = list(od.observations)
            seen = appear.learn(est.state, trk.body, cams, [o.image for o in obs], [o.silhouette for o in obs],
                                a.appearance_samples, min_samples=a.appearance_min_samples)
            want = appear.follow(before, seen, a.appearance_update)
            got = trk.appearance
            assert np.array_equal(got.enabled, want.enabled)
            assert np.abs(got.colours - want.colours).max() < 5e-3      # a sample on a pixel border may flip
            assert np.abs(got.samples - want.samples).max() <= 2
            followed += 1
        dp.release(od.maps)
    assert followed >= 3 and est.tracking_state == "tracking"


@pytest.fixture(scope="module")
def tiny_rec(tmp_path_factory):
    return tiny_recording(tmp_path_factory.mktemp("cudarec") / "tiny", 8)


@pytest.mark.parametrize("setting", ["auto", "host"])
def test_daemon_on_cuda(tiny_rec, tmp_path, setting):
    import threading

    from tiny import pipeline_doc, read_jsonl
    from trackerd.config import config_from_dict
    from trackerd.daemon.pipeline import Pipeline

    doc = pipeline_doc(tiny_rec, tmp_path, tiny_tracker(3), (120, 68), devices={"use": [DEV]},
                       processing={"tracking_size": [120, 68], "device": setting})
    pipe = Pipeline(config_from_dict(doc, source="<test>")).start()
    try:
        assert pipe.run_until(threading.Event()) == "eos"
    finally:
        st = pipe.stop()
    assert isinstance(pipe.pool, DeviceProcessor) == (setting == "auto")
    assert st.tracked == st.produced == 8
    assert len(read_jsonl(tmp_path / "poses.jsonl")) == 8
    if setting == "auto":
        assert pipe.pool.free_slots == len(pipe.pool.slots)


def test_bench_pipeline_on_cuda(tmp_path, capsys):
    import yaml

    from trackerd.cli import main

    cfg = tmp_path / "tracker.yaml"
    cfg.write_text(yaml.safe_dump({"tracker": tiny_tracker(3)}))
    out = tmp_path / "b.json"
    assert main(["bench", "--pipeline", "--device", DEV, "--cameras", "2", "--input-size", "128x72",
                 "--tracking-size", "64x36", "--pipeline-frames", "8", "--stage-sets", "6", "--warmup", "2",
                 "--tracker-config", str(cfg), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [r["path"] for r in doc["daemon"]] == ["host", "device"]
    assert all(r["tracked"] == 8 for r in doc["daemon"])
