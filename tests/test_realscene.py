"""Foreground extraction without a clean plate (trackerd.imaging.realscene) and the Pose2Sim demo script.

The unit tests build small synthetic scenes: a textured background, a "subject" that moves only a
little (so it sits on some pixels in most frames), "another person" in a still, and a rig of cameras
around a capture volume. The last test runs scripts/pose2sim_demo.py on a few frames when the pose2sim
wheel is already cached (it never downloads).
"""
from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from trackerd.model.camera import Camera
from trackerd.errors import ConfigError, InputError
from trackerd.imaging.processing import ProcessingConfig, StaticPlate, build_observation, observation_from_mask
from trackerd.imaging.realscene import (CaptureVolume, MaskedBackground, RealScenePlate, TrainedAdaptive, VisualHull,
                                        compose_plate, fit_still, frame_support, match_colors, register_still,
                                        temporal_spread)

H, W = 48, 64
ROOT = Path(__file__).resolve().parents[1]


def background(seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(30, 220, (6, 8, 3), dtype=np.uint8), (W, H), interpolation=cv2.INTER_NEAREST)
    return np.clip(base.astype(int) + rng.integers(-3, 4, base.shape), 0, 255).astype(np.uint8)


def scene(n=20, seed=0, still_person=True):
    """Frames with a textured red 10x16 subject that drifts 1 px every other frame from x=20 (columns 24..28 are
    covered in most frames, column 29 in all of them), and a still showing the empty scene except a
    green 'person' at x 45..55."""
    bg = background(seed)
    rng = np.random.default_rng(seed + 1)
    # the subject: reddish with a strong texture that moves with it (skin, clothes, folds)
    skin = np.clip(np.array([40, 60, 200]) + rng.integers(-40, 41, (16, 10, 3)), 0, 255).astype(np.uint8)
    frames = []
    for i in range(n):
        f = bg.copy()
        x = 20 + i // 2
        f[10:26, x:x + 10] = skin
        f = np.clip(f.astype(int) + rng.integers(-2, 3, f.shape), 0, 255).astype(np.uint8)
        frames.append(f)
    still = bg.copy()
    if still_person:
        still[5:40, 45:55] = (40, 200, 40)
    return bg, np.stack(frames), still


# ----------------------------------------------------------------------------- plate composition
def test_median_of_all_frames_keeps_a_slow_subject_but_the_confirmed_still_removes_it():
    bg, frames, still = scene()
    med = np.median(frames, axis=0).astype(np.uint8)
    core = (slice(10, 26), slice(25, 29))      # covered by the subject in most frames
    assert np.abs(med[core].astype(int) - bg[core]).max() > 60      # the plain median has the subject
    plate, info = compose_plate(frames, [still], segments=4, tol=20, confirm=0.05)
    err = np.abs(plate.astype(int) - bg).max(axis=2)
    assert err[core].max() <= 8                 # the still, confirmed where the subject moved away
    assert np.all(info.source[core] == 1)
    # the limitation: a pixel covered in every frame is never confirmed, the subject stays in the plate
    assert err[10:26, 29].min() > 60 and np.all(info.source[10:26, 29] == 0)
    # the still's green person is never confirmed by the video: the consensus is kept there
    assert np.all(info.source[5:40, 45:55] == 0)
    assert err[5:40, 45:55].max() <= 8
    assert err.mean() < 6
    assert info.segments == 4 and info.stills == 1


def test_segment_consensus_alone_beats_the_median_for_a_moving_subject():
    bg, frames, _ = scene(n=30)
    plate, info = compose_plate(frames, [], segments=6, tol=20)
    med = np.median(frames, axis=0).astype(np.uint8)
    e_plate = np.abs(plate.astype(int) - bg).max(axis=2)
    e_med = np.abs(med.astype(int) - bg).max(axis=2)
    assert (e_plate > 30).sum() < (e_med > 30).sum()
    assert info.still_fraction == 0.0


def test_stills_are_colour_matched_before_use():
    bg, frames, _ = scene()
    dim = np.clip(bg.astype(float) * 0.8 + 10, 0, 255).astype(np.uint8)   # another exposure
    back = match_colors(dim, bg)
    assert np.abs(back.astype(int) - bg).mean() < 2.0
    plate, info = compose_plate(frames, [dim], segments=4, tol=20)
    assert info.source[10:26, 25:29].all()      # still used, after matching
    assert np.abs(plate.astype(int) - bg).max(axis=2)[10:26, 25:29].max() <= 10


def test_frame_support_counts_matching_frames():
    _, frames, _ = scene(n=10)
    s = frame_support(frames, frames[0], tol=10)
    assert s.shape == (H, W) and s.dtype == np.float32
    assert s.min() >= 0.1 - 1e-6 and s.max() <= 1.0
    assert s[0, 0] == pytest.approx(1.0)         # static background pixel


def test_compose_plate_rejects_bad_inputs():
    _, frames, still = scene(n=4)
    with pytest.raises(InputError, match="frames"):
        compose_plate(frames[..., 0])
    with pytest.raises(InputError, match=r"stills\[0\]"):
        compose_plate(frames, [np.zeros((10, 64, 3), np.uint8)])
    with pytest.raises(ConfigError, match="confirm"):
        compose_plate(frames, [still], confirm=0.0)


def test_a_still_is_cut_to_its_video_and_registered_onto_it():
    big = np.zeros((1920, 1088, 3), np.uint8)
    big[:, 1080:] = 255                                   # the 8 columns a 1080 px video lacks
    assert fit_still(big, 1080, 1920).shape == (1920, 1080, 3) and fit_still(big, 1080, 1920).max() == 0
    assert fit_still(big[::2, ::2], 1088, 1920).shape == (1920, 1088, 3)        # half size: resized
    with pytest.raises(InputError, match="aspect"):
        fit_still(big, 1920, 1080)
    rng = np.random.default_rng(3)
    plate = cv2.GaussianBlur(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8), (0, 0), 2.0)
    shifted = cv2.warpAffine(plate, np.float32([[1, 0, 2.5], [0, 1, -1.5]]), (128, 96), borderMode=cv2.BORDER_REFLECT)
    err0 = np.abs(shifted.astype(int) - plate)[8:-8, 8:-8].mean()
    warped, Hw = register_still(shifted, plate)
    assert Hw is not None and np.abs(warped.astype(int) - plate)[8:-8, 8:-8].mean() < 0.2 * err0
    same, H0 = register_still(plate, plate)
    assert np.abs(same.astype(int) - plate).mean() < 0.5
    other = cv2.GaussianBlur(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8), (0, 0), 2.0)
    kept, Hn = register_still(other, plate, max_shift=0.01)
    assert Hn is None and kept is other
    with pytest.raises(InputError, match="still"):
        register_still(plate[:50], plate)


def test_a_subject_who_never_leaves_is_replaced_by_the_still_where_the_video_is_restless():
    bg = background(4)
    rng = np.random.default_rng(5)
    frames = []
    for i in range(30):
        f = bg.copy()
        x = 20 + int(round(3 * np.sin(i / 2.0)))                # sways on the spot: columns 23..26 always covered
        f[10:30, x:x + 10] = np.clip(np.array([60, 80, 190]) + rng.integers(-50, 51, (20, 10, 3)), 0, 255)
        frames.append(np.clip(f.astype(int) + rng.integers(-2, 3, f.shape), 0, 255).astype(np.uint8))
    frames = np.stack(frames)
    still = bg.copy()
    still[5:40, 50:60] = (40, 200, 40)                         # another person, away from the subject
    spread = temporal_spread(frames)
    assert spread[15:25, 23:27].min() > 10 and np.median(spread[:, 40:]) <= 2
    ghost, _ = compose_plate(frames, [still], segments=5)
    healed, info = compose_plate(frames, [still], segments=5, restless=6)
    core = (slice(10, 30), slice(23, 27))
    assert np.abs(ghost[core].astype(int) - bg[core]).max() > 30          # the consensus keeps the subject
    assert np.abs(healed[core].astype(int) - bg[core]).max() <= 10        # the still replaces it
    # where the video is calm, the still's other person is not taken
    assert np.abs(healed[5:40, 50:60].astype(int) - bg[5:40, 50:60]).max() <= 10
    assert info.source[core].min() == 1
    with pytest.raises(ConfigError, match="restless"):
        compose_plate(frames, [still], restless=0.0)


def test_observation_from_mask_is_the_rest_of_build_observation():
    bg, frames, _ = scene()
    cfg = ProcessingConfig(tracking_size=None, threshold=25.0)
    plate = StaticPlate(bg)
    a = build_observation(frames[3], plate, cfg)
    b = observation_from_mask(frames[3], plate.segment(frames[3], cfg), cfg)
    assert np.array_equal(a.silhouette, b.silhouette) and np.array_equal(a.distance, b.distance)
    assert not observation_from_mask(frames[3], None, cfg).valid
    with pytest.raises(InputError, match="mask"):
        observation_from_mask(frames[3], np.zeros((10, 10), np.uint8), cfg)


# ----------------------------------------------------------------------------- capture volume
def rig():
    cams = []
    for i, a in enumerate(np.radians([0, 90, 180, 270])):
        cams.append(Camera.looking_at(f"c{i}", [4 * np.cos(a), 4 * np.sin(a), 1.5], [0, 0, 1.0], W * 2, H * 2,
                                      fov_x_deg=60))
    return cams


def test_capture_volume_mask_contains_inside_points_and_excludes_outside_ones():
    vol = CaptureVolume((-0.5, -0.5, 0.0), (0.5, 0.5, 2.0))
    for cam in rig():
        m = vol.mask(cam)
        assert m.shape == (cam.height, cam.width) and set(np.unique(m)) <= {0, 1}
        inside = cam.project(np.array([[0, 0, 1.0], [0.4, -0.4, 0.1], [-0.4, 0.4, 1.9]]))
        for u, v in np.round(inside).astype(int):
            assert m[v, u] == 1
        # a person 1.5 m beside the box (seen beside it by every camera of this rig)
        far = cam.project(np.array([[2.0, 2.0, 1.0]]))[0]
        u, v = np.round(far).astype(int)
        if 0 <= u < cam.width and 0 <= v < cam.height:
            assert m[v, u] == 0
        assert 0.05 < m.mean() < 0.9
        grown = vol.mask(cam, margin_px=3)
        assert grown.sum() > m.sum() and np.all(grown >= m)


def test_capture_volume_behind_camera_gives_the_whole_frame_and_bad_boxes_are_rejected(caplog):
    cam = rig()[0]
    vol = CaptureVolume((-10, -10, 0), (10, 10, 3))          # encloses the camera
    assert vol.mask(cam).all()
    assert "behind the camera" in caplog.text
    with pytest.raises(ConfigError, match="capture_volume"):
        CaptureVolume((0, 0, 0), (1, -1, 1))
    with pytest.raises(ConfigError, match="capture_volume"):
        CaptureVolume((0, 0), (1, 1, 1))
    assert CaptureVolume((0, 0, 0), (1, 1, 1)).contains([[0.5, 0.5, 0.5], [2, 0, 0]]).tolist() == [True, False]


def test_visual_hull_drops_what_only_one_view_sees():
    cams = rig()
    vol = CaptureVolume((-0.6, -0.6, 0.0), (0.6, 0.6, 2.0))
    body = np.array([[0.0, 0.0, z] for z in np.linspace(0.2, 1.7, 40)])     # a vertical pole of 0.15 m radius
    ring = np.array([[0.15 * np.cos(t), 0.15 * np.sin(t), 0.0] for t in np.linspace(0, 2 * np.pi, 24)])
    masks = []
    for cam in cams:
        m = np.zeros((cam.height, cam.width), np.uint8)
        for c in body:
            uv = cam.project(c + ring)
            cv2.fillConvexPoly(m, cv2.convexHull(np.round(uv).astype(np.int32)), 255)
        masks.append(m)
    pole = [m.copy() for m in masks]
    masks[0][5:25, 5:25] = 255                                   # a blob that camera 0 alone sees
    hull = VisualHull(cams, vol, voxel=0.04)
    assert hull.min_views == 3
    out = hull.apply(masks)
    assert out[0][5:25, 5:25].sum() == 0
    for o, m in zip(out, pole):
        assert (o > 0).sum() >= 0.9 * (m > 0).sum() and not np.any((o > 0) & (m == 0))
    # a camera without a mask (not ready) counts as agreeing
    out2 = hull.apply([None] + pole[1:])
    assert out2[0] is None and (out2[1] > 0).sum() >= 0.9 * (pole[1] > 0).sum()
    # something all views agree on apart from the subject, but smaller: only the largest 3D body stays
    centre = np.array([0.35, -0.2, 1.9])                         # above the pole's top: no phantom joins them
    extra = []
    for cam, m in zip(cams, pole):
        e = m.copy()
        for z in np.linspace(-0.06, 0.06, 4):
            uv = cam.project(centre + (0, 0, z) + ring)
            cv2.fillConvexPoly(e, cv2.convexHull(np.round(uv).astype(np.int32)), 255)
        extra.append(e)
    both = VisualHull(cams, vol, voxel=0.04, keep_fraction=None).apply(extra)
    largest = VisualHull(cams, vol, voxel=0.04, keep_fraction=0.5).apply(extra)
    checked = 0
    for cam, b, l, m in zip(cams, both, largest, pole):
        u, v = np.round(cam.project(centre)).astype(int)
        if m[v, u]:
            continue                                              # the pole hides the small body here
        assert b[v, u] > 0                                        # the small body is consistent in 3D
        assert l[v, u] == 0                                       # and dropped as not the largest
        checked += 1
    assert checked == len(cams)
    with pytest.raises(ConfigError, match="keep_fraction"):
        VisualHull(cams, vol, keep_fraction=2.0)
    with pytest.raises(ConfigError, match="min_views"):
        VisualHull(cams, vol, min_views=5)
    with pytest.raises(ConfigError, match="voxel"):
        VisualHull(cams, vol, voxel=2.0)
    with pytest.raises(InputError, match="masks"):
        hull.apply(masks[:2])


# ----------------------------------------------------------------------------- background models
def test_real_scene_plate_segments_the_subject_and_nothing_outside_the_roi():
    bg, frames, still = scene()
    roi = np.zeros((H, W), np.uint8)
    roi[:, :40] = 1
    model = RealScenePlate.build(frames, [still], roi, segments=4)
    frame = frames[5].copy()
    frame[30:40, 50:60] = (250, 250, 250)      # "another person" outside the ROI
    cfg = ProcessingConfig(tracking_size=None, max_components=0, min_component_area=5, open_size=0, close_size=0)
    obs = build_observation(frame, model, cfg)
    sil = obs.silhouette
    x = 20 + 5 // 2
    truth = np.zeros((H, W), np.uint8)
    truth[10:26, x:x + 10] = 1
    inter, union = np.logical_and(sil, truth).sum(), np.logical_or(sil, truth).sum()
    assert inter / union > 0.85            # column 29 (never uncovered) is missed
    assert sil[:, 40:].sum() == 0
    # without the ROI the outside blob is foreground
    free = RealScenePlate(model.plate, None)
    assert build_observation(frame, free, cfg).silhouette[30:40, 50:60].sum() > 50


def test_real_scene_plate_resizes_roi_and_plate_for_another_tracking_size():
    bg, frames, still = scene()
    roi = np.ones((H, W), np.uint8)
    roi[:, 48:] = 0
    model = RealScenePlate.build(frames, [still], roi, segments=4)
    big = cv2.resize(frames[3], (W * 2, H * 2), interpolation=cv2.INTER_NEAREST)
    cfg = ProcessingConfig(tracking_size=(W * 2, H * 2), max_components=0, min_component_area=5)
    obs = build_observation(big, model, cfg)
    assert obs.silhouette.shape == (H * 2, W * 2) and obs.silhouette.sum() > 200
    with pytest.raises(InputError, match="roi"):
        RealScenePlate(model.plate, np.ones((H + 1, W), np.uint8))


def test_masked_and_trained_adaptive_models():
    bg, frames, _ = scene(n=30)
    cfg = ProcessingConfig(tracking_size=None, max_components=0, min_component_area=5)
    roi = np.zeros((H, W), np.uint8)
    roi[:, :30] = 1
    plain = StaticPlate(bg)
    m = MaskedBackground(plain, roi)
    s = build_observation(frames[10], m, cfg).silhouette
    assert s.sum() > 0 and s[:, 30:].sum() == 0
    with pytest.raises(InputError):
        MaskedBackground("not a model", roi)
    # MOG2 learnt over the frames (subject present but moving) is ready at once and finds the subject
    mog = TrainedAdaptive(frames, "mog2")
    new = bg.copy()
    new[20:40, 45:58] = (200, 60, 60)          # something where the training frames had background
    fg = build_observation(new, mog, cfg)
    assert fg.valid and fg.silhouette[20:40, 45:58].mean() > 0.8
    assert fg.silhouette.sum() < 1.3 * 20 * 13
    with pytest.raises(ConfigError):
        TrainedAdaptive(frames, "gmm")


# ----------------------------------------------------------------------------- the demo, if cached
def _cached_wheel() -> Path:
    cache = Path(os.environ.get("TRACKERD_CACHE", Path.home() / ".cache" / "trackerd")) / "pose2sim"
    wheels = sorted(cache.glob("pose2sim-0.10.49-*.whl"))
    if not wheels:
        pytest.skip(f"the pose2sim 0.10.49 wheel is not cached in {cache} (run scripts/pose2sim_demo.py once "
                    "to fetch it); this test does not download")
    return wheels[0]


@pytest.fixture
def demo_script():
    _cached_wheel()
    spec = importlib.util.spec_from_file_location("pose2sim_demo", ROOT / "scripts" / "pose2sim_demo.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["pose2sim_demo"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_every_trial_unpacks_with_the_borrowed_stills(demo_script, tmp_path):
    wheel = demo_script.fetch_wheel()
    roots = {}
    for name, trial in demo_script.TRIALS.items():
        root = roots[name] = demo_script.extract_trial(wheel, tmp_path / "x", name)
        assert root.name == trial.name
        assert all((root / "videos" / f"{c}.mp4").is_file() and (root / "stills" / f"{c}_ext.png").is_file()
                   for c in demo_script.CAMERAS)
        manifest = demo_script.write_recording(root, tmp_path / name, None, name)
        assert yaml.safe_load(manifest.read_text())["info"]["trial"] == trial.what
    calib = {n: (r / "Calib.qca.txt").read_bytes() for n, r in roots.items()}
    assert calib["single"] == calib["batch1"] == calib["batch2"]
    # batch1 is Demo_SinglePerson's clip (the same bytes)
    assert (roots["single"] / "videos" / "cam01.mp4").read_bytes() == \
        (roots["batch1"] / "videos" / "cam01.mp4").read_bytes()


def test_demo_runs_on_a_few_frames(demo_script, tmp_path):
    out = tmp_path / "demo"
    rc = demo_script.main(["--trial", "batch2", "--out", str(out), "--frames", "6", "--particles", "128",
                           "--iterations", "6", "--pictures", "0,5", "--no-rrd"])
    assert rc == 0
    lines = (out / "poses.jsonl").read_text().splitlines()
    assert len(lines) == 6
    recs = [json.loads(x) for x in lines]
    assert [r["frame"] for r in recs] == list(range(6))
    assert all(len(r["camera_overlap"]) == 4 for r in recs)
    fig = json.loads((out / "figures.json").read_text())
    assert fig["frames"] == 6 and set(fig["iou_per_camera"]) == {"cam01", "cam02", "cam03", "cam04"}
    assert fig["trial"] == "batch2" and fig["foreground"]["hull_views"] == 3
    tracked = [r for r in recs if r["tracking_state"] == "tracking"]
    assert tracked, "the automatic start found nobody"
    # even a tiny swarm overlaps the person: the ROI and the visual hull keep the other people out
    assert np.mean([np.mean(r["camera_overlap"]) for r in tracked]) > 0.3
    for name in ("overlay.png", "silhouettes.png", "plates.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.size > 0
    info = yaml.safe_load((out / "recording" / "manifest.yaml").read_text())["info"]
    assert "Demo_Batch/Trial_2" in info["origin"] and info["capture_volume"]["hi"][0] == pytest.approx(-0.2)
