"""The device image-processing path (trackerd.imaging.kernels / device) against the host path
(trackerd.imaging.processing, OpenCV), on Warp's CPU device with small images."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import warp as wp

from trackerd.errors import ConfigError
from trackerd.imaging import kernels as K
from trackerd.imaging.device import DeviceProcessor, device_supported
from trackerd.imaging.processing import ProcessingConfig, StaticPlate, build_observation
from trackerd.records import FrameSet

BVH = Path(__file__).resolve().parent.parent / "trackerd" / "data" / "cmu_131_01.bvh"


def frameset(images, seq=0, valid=None):
    n = len(images)
    return FrameSet(seq=seq, index=seq, images=list(images), t_capture=[0.0] * n,
                    valid=list(valid) if valid is not None else [True] * n)


@pytest.fixture(scope="module")
def render(tmp_path_factory):
    """A synthetic 2-camera recording (textured room, cast shadows, sensor noise) at 192x108."""
    from trackerd.formats.recording import Recording
    from trackerd.sim.synth import synthesize

    out = tmp_path_factory.mktemp("render") / "rec"
    synthesize(BVH, out, cameras=2, size=(192, 108), fps=25.0, frames=3, noise=2.0, shadow=0.5)
    rec = Recording.open(out)
    return rec.backgrounds(), list(rec.iter_frames())


def host_and_device(plates, frames_list, cfg, input_size):
    dp = DeviceProcessor(len(plates), cfg, "cpu", plates=plates, input_sizes=[input_size] * len(plates))
    bgs = [StaticPlate(p) for p in plates]
    for k, frames in enumerate(frames_list):
        dev = dp.process_host(frameset(frames, seq=k)).observations
        host = [build_observation(f, bg, cfg) for f, bg in zip(frames, bgs)]
        yield host, dev


@pytest.mark.parametrize("size", [(96, 54), (192, 108)])
def test_render_agrees_with_host_path(render, size):
    """Integer resize factors and the shipped options: the frame bit for bit, silhouettes >= 99.5 %
    of pixels (here: all), the distance map within the chamfer's error of the host's."""
    plates, frames = render
    cfg = ProcessingConfig(tracking_size=size, distance_max=12.0)
    n = 0
    for host, dev in host_and_device(plates, frames, cfg, (192, 108)):
        for h, d in zip(host, dev):
            n += 1
            assert d.valid and d.silhouette.shape == (size[1], size[0]) and d.silhouette.dtype == np.uint8
            assert np.array_equal(h.image, d.image)
            assert h.silhouette.sum() > 100                       # a subject is there
            assert (h.silhouette == d.silhouette).mean() >= 0.995
            assert (h.edges == d.edges).mean() >= 0.995
            # host: cv2 chamfer (mask 3), up to 4.5 % short along the axes; device: exact
            ex = np.minimum(cv2.distanceTransform((d.edges == 0).astype(np.uint8), cv2.DIST_L2,
                                                  cv2.DIST_MASK_PRECISE) / cfg.distance_max, 1.0)
            assert np.abs(d.distance - ex).max() * cfg.distance_max < 1e-3
            diff_px = np.abs(h.distance - d.distance) * cfg.distance_max
            assert diff_px.max() <= 0.046 * cfg.distance_max + 1e-3
            assert (diff_px <= 1.0).mean() >= 0.99
    assert n == 2 * len(frames)


def test_render_other_factors_agree(render):
    """A non-integer shrink and an enlargement: the resize is within one grey level of OpenCV's
    (its fixed-point rounding is not reproduced), the silhouettes still agree on >= 99.5 %."""
    plates, frames = render
    for size in [(144, 81), (256, 144)]:
        cfg = ProcessingConfig(tracking_size=size, distance_max=12.0)
        for host, dev in host_and_device(plates, frames[:1], cfg, (192, 108)):
            for h, d in zip(host, dev):
                diff = np.abs(h.image.astype(int) - d.image)
                assert diff.max() <= 1 and (diff == 0).mean() > 0.85
                assert (h.silhouette == d.silhouette).mean() >= 0.995
                assert (h.edges == d.edges).mean() >= 0.99


def _blobs(rng, h, w):
    m = np.zeros((h, w), np.uint8)
    for _ in range(rng.integers(1, 6)):
        cv2.ellipse(m, (int(rng.integers(0, w)), int(rng.integers(0, h))),
                    (int(rng.integers(2, 20)), int(rng.integers(2, 15))), float(rng.uniform(0, 180)), 0, 360, 255, -1)
    for _ in range(rng.integers(0, 4)):
        cv2.circle(m, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(1, 4)), 0, -1)
    m[rng.random((h, w)) < 0.02] = 255
    m[rng.random((h, w)) < 0.02] = 0
    return m


@pytest.mark.parametrize("options", [
    {},
    {"max_components": 2},
    {"max_components": 0},
    {"max_components": 3, "keep_fraction": 0.05, "min_component_area": 5},
    {"open_size": 0, "close_size": 0, "fill_holes_max": 1.0, "max_components": 0, "keep_fraction": 0.0,
     "min_component_area": 0},
    {"fill_holes_max": 0.0, "close_size": 3, "open_size": 5},
    {"near_fraction": 0.0},
    {"near_fraction": 0.6, "max_components": 2, "min_component_area": 5},
    {"near_fraction": 1.5, "max_components": 0, "keep_fraction": 0.5},
])
def test_cleanup_matches_host_bit_for_bit(options):
    """Random blobs with holes and speckle (a white-on-black frame against a black plate: the raw
    mask is the blobs): morphology, component selection and hole filling as the host does."""
    rng = np.random.default_rng(len(str(options)))
    h, w = 60, 90
    frames = [np.dstack([_blobs(rng, h, w)] * 3) for _ in range(3)]
    plate = np.zeros((h, w, 3), np.uint8)
    cfg = ProcessingConfig(tracking_size=None, **options)
    dp = DeviceProcessor(3, cfg, "cpu", plates=[plate] * 3, input_sizes=[(w, h)] * 3)
    dev = dp.process_host(frameset(frames)).observations
    for f, d in zip(frames, dev):
        hst = build_observation(f, plate, cfg)
        assert hst.silhouette.any()
        assert np.array_equal(hst.silhouette, d.silhouette)
        assert np.array_equal(hst.edges, d.edges)


def test_floor_test_matches_host_bit_for_bit(tmp_path):
    """The floor test and the near rule on a 4-camera capsule render with cast shadows and clothes in
    the room's colours (where the test restores the most): the device's silhouettes are the
    host's, camera for camera, also with a camera missing."""
    from trackerd.formats.recording import Recording
    from trackerd.imaging.floor import rig_floor
    from trackerd.imaging.processing import build_observations
    from trackerd.sim.synth import synthesize
    from trackerd.track.offline import tracking_cameras

    size = (192, 108)
    synthesize(BVH, tmp_path / "rec", cameras=4, size=size, frames=3, seed=7, fmt="png", body_render="capsules",
               clothing="camouflage", subject="mocap", layout="ring", noise=2.0, shadow=0.5)
    rec = Recording.open(tmp_path / "rec")
    plates = rec.backgrounds()
    cfg = ProcessingConfig(tracking_size=size)
    floor = rig_floor(tracking_cameras(rec, size))
    dp = DeviceProcessor(4, cfg, "cpu", plates=plates, input_sizes=[size] * 4, floor=floor)
    bgs = [StaticPlate(p) for p in plates]
    restored = 0
    for k, frames in enumerate(rec.iter_frames()):
        for missing in (None, 2):
            imgs = [None if c == missing else f for c, f in enumerate(frames)]
            valid = [c != missing for c in range(4)]
            dev = dp.process_host(frameset([f if f is not None else frames[0] for f in imgs], seq=k,
                                           valid=valid)).observations
            host = build_observations(imgs, bgs, cfg, floor, [(size[1], size[0])] * 4)
            plain = build_observations(imgs, bgs, cfg, None, [(size[1], size[0])] * 4)
            for c in range(4):
                if c == missing:
                    assert not dev[c].valid
                    continue
                assert np.array_equal(host[c].silhouette, dev[c].silhouette), (k, missing, c)
                restored += int(host[c].silhouette.sum()) - int(plain[c].silhouette.sum())
    assert restored > 500          # the test does restore pixels here


def _canny(gray: np.ndarray, low: float, high: float, d: str = "cpu") -> np.ndarray:
    """The device Canny alone on one grey image (every pixel in the region)."""
    H, W = gray.shape
    g = wp.array(gray[None], dtype=wp.uint8, device=d)
    grad = wp.zeros((1, H, W), dtype=wp.vec3i, device=d)
    cand = wp.zeros((1, H, W), dtype=wp.uint8, device=d)
    labels = wp.zeros((1, H * W), dtype=wp.int32, device=d)
    area, flag = wp.zeros_like(labels), wp.zeros_like(labels)
    box = wp.array(np.array([[0, 0, W - 1, H - 1]], np.int32), dtype=wp.int32, device=d)
    region = wp.array(np.ones((1, H, W), np.uint8), dtype=wp.uint8, device=d)
    edges = wp.full((1, H, W), 7, dtype=wp.uint8, device=d)       # poisoned: every pixel must be written
    lo, hi = int(np.floor(low)), int(np.floor(high))
    wp.launch(K.sobel, (1, H, W), [g, grad], device=d)
    wp.launch(K.canny_nms, (1, H, W), [grad, lo, hi, cand], device=d)
    wp.launch(K.uf_init, (1, H, W), [cand, 2, box, labels, area, flag], device=d)
    wp.launch(K.uf_merge, (1, H, W), [labels, H, W, 1], device=d)
    wp.launch(K.uf_compress, (1, H * W), [labels, 0, area], device=d)
    wp.launch(K.strong_roots, (1, H, W), [labels, cand, flag], device=d)
    wp.launch(K.combine_edges, (1, H, W), [labels, flag, region, 0, edges], device=d)
    wp.synchronize_device(d)
    return edges.numpy()[0]


@pytest.mark.parametrize("low,high", [(50, 150), (20.5, 60.7)])
def test_canny_bit_for_bit(low, high):
    rng = np.random.default_rng(int(low))
    for blur in (False, True):
        img = rng.integers(0, 256, (50, 70)).astype(np.uint8)
        if blur:
            img = cv2.GaussianBlur(img, (5, 5), 1.5)
        got = _canny(img, low, high)
        want = (cv2.Canny(img, low, high) > 0).astype(np.uint8)
        assert want.sum() > 50
        assert np.array_equal(got, want)


def test_missing_camera_and_min_foreground(render):
    plates, frames = render
    cfg = ProcessingConfig(tracking_size=(96, 54), min_foreground_px=10)
    dp = DeviceProcessor(2, cfg, "cpu", plates=plates, input_sizes=[(192, 108)] * 2)
    obs = dp.process_host(frameset([frames[0][0], None], valid=[True, False])).observations
    assert obs[0].valid and not obs[1].valid
    assert not obs[1].silhouette.any() and obs[1].silhouette.shape == (54, 96)
    # the plate itself as the frame: no silhouette pixel, below min_foreground_px
    obs = dp.process_host(frameset([plates[0], frames[0][1]])).observations
    assert not obs[0].valid and not obs[0].silhouette.any() and obs[1].valid
    assert np.all(obs[0].distance == 1.0)


def test_median_background(render):
    """median: the first median_frames frames are collected on the host (invalid), then its plate goes
    up and the device path agrees with the host's median model."""
    from trackerd.imaging.processing import MedianBackground

    plates, frames = render
    cfg = ProcessingConfig(tracking_size=(96, 54), background="median", median_frames=2)
    dp = DeviceProcessor(2, cfg, "cpu", input_sizes=[(192, 108)] * 2)
    host_bg = [MedianBackground(2) for _ in range(2)]
    for k, fr in enumerate(frames):
        dev = dp.process_host(frameset(fr, seq=k)).observations
        host = [build_observation(f, bg, cfg) for f, bg in zip(fr, host_bg)]
        for h, d in zip(host, dev):
            assert h.valid == d.valid == (k >= 1)
            if d.valid:
                assert (h.silhouette == d.silhouette).mean() >= 0.995


def test_slots_go_round_and_lazy_copies(render):
    plates, frames = render
    cfg = ProcessingConfig(tracking_size=(96, 54))
    dp = DeviceProcessor(2, cfg, "cpu", plates=plates, input_sizes=[(192, 108)] * 2, slots=2)
    a = dp.process(frameset(frames[0], seq=0))
    b = dp.process(frameset(frames[1], seq=1))
    assert dp.free_slots == 0 and a.maps.slot != b.maps.slot
    assert dp.acquire(timeout=0.05) is None                 # both busy
    assert not a.observations.loaded and len(a.observations) == 2
    sil_a = a.observations[0].silhouette                     # the first access downloads
    assert a.observations.loaded and sil_a.any()
    dp.release(b.maps)
    with pytest.raises(RuntimeError, match="released"):
        b.observations[0]
    c = dp.process(frameset(frames[2], seq=2))               # reuses b's slot
    assert c.maps.slot == b.maps.slot and c.maps.seq == 2
    assert np.array_equal(a.observations[0].silhouette, sil_a)   # a's host copy stays
    dp.release(a.maps)
    dp.release(a.maps)                                       # idempotent
    dp.release(c.maps)
    assert dp.free_slots == 2


@pytest.mark.parametrize("threads", [False, True])
def test_larger_frame_grows_the_buffers(render, monkeypatch, threads):
    """Staged serially or on a thread per camera (large frame sets), into buffers that grow."""
    from trackerd.imaging import device

    if threads:
        monkeypatch.setattr(device, "PARALLEL_COPY_BYTES", 0)
    plates, frames = render
    cfg = ProcessingConfig(tracking_size=(96, 54))
    dp = DeviceProcessor(2, cfg, "cpu", plates=plates, input_sizes=[(96, 54)] * 2)
    obs = dp.process_host(frameset(frames[0])).observations
    assert (dp.cap_w, dp.cap_h) == (192, 108)
    assert (dp._copy_pool is not None) == threads
    for c in range(2):
        host = build_observation(frames[0][c], plates[c], cfg)
        assert np.array_equal(obs[c].silhouette, host.silhouette) and np.array_equal(obs[c].image, host.image)
    dp.close()


def test_unsupported_background_is_a_config_error():
    cfg = ProcessingConfig(background="mog2")
    assert "mog2" in device_supported(cfg)
    assert device_supported(ProcessingConfig()) is None
    with pytest.raises(ConfigError, match="processing.device"):
        DeviceProcessor(1, cfg, "cpu")
