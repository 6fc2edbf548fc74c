"""Synthetic recordings: retargeting, rendering, ground truth agreement, and the ``trackerd synth`` command."""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from trackerd.model.body import DOF_LOWER, DOF_UPPER, JOINT_INDEX, JOINTS, forward_kinematics, get_body
from trackerd.sim.bvh import load_bvh
from trackerd.formats.calibration import load_calibration
from trackerd.cli import EXIT_INPUT, main
from trackerd.errors import BVHError, ConfigError
from trackerd.formats.recording import Recording
from trackerd.sim.retarget import bvh_joint_positions, fit_body, resample_positions, retarget
from trackerd.sim.cones import BodyRenderer, Palette, ray_cone
from trackerd.sim.rig import make_rig
from trackerd.sim.synth import synthesize

CLIP = Path(__file__).resolve().parent.parent / "trackerd" / "data" / "cmu_131_01.bvh"
SIZE = (256, 144)
FRAMES = 10
START = 2.0


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "rec"
    t0 = time.perf_counter()
    res = synthesize(CLIP, out, cameras=3, size=SIZE, fps=25, frames=FRAMES, start=START, seed=3)
    res.wall = time.perf_counter() - t0
    return res


@pytest.fixture(scope="module")
def lossless(tmp_path_factory):
    """PNG frames, no shadow: the plate must equal the frame wherever the body is not."""
    out = tmp_path_factory.mktemp("synth_png") / "rec"
    return synthesize(CLIP, out, cameras=2, size=SIZE, fps=25, frames=4, start=START, seed=5, fmt="png",
                      shadow=0.0, noise=2.0)


def silhouettes(rec: Recording, threshold: int = 15):
    """(frame, camera) -> |frame - plate| > threshold (noise sigma 2: the difference has sigma 2.8)."""
    bgs = [b.astype(np.int16) for b in rec.backgrounds()]
    out = []
    for imgs in rec.iter_frames():
        out.append([np.abs(im.astype(np.int16) - bg).max(axis=2) > threshold for im, bg in zip(imgs, bgs)])
    return out


def test_small_synth_runs_fast_and_writes_a_recording(small):
    assert small.wall < 30.0
    folder = small.folder
    names = sorted(p.name for p in folder.iterdir())
    assert names == sorted(["manifest.yaml", "calibration.toml", "ground_truth.jsonl"]
                           + [f"cam{i}.mp4" for i in (1, 2, 3)] + [f"cam{i}_bg.png" for i in (1, 2, 3)])
    rec = Recording.open(folder)
    assert rec.fps == 25.0 and rec.frames == FRAMES and rec.source == "synthetic"
    assert [c.size for c in rec.cameras] == [SIZE] * 3
    assert len(list(rec.iter_frames())) == FRAMES
    cams = load_calibration(folder / "calibration.toml")
    for a, b in zip(cams, small.cameras):
        assert a.allclose(b, atol=1e-12)
    assert all(abs(c.dist[0]) <= 0.05 for c in cams)
    assert rec.info["motion"] == "cmu_131_01.bvh" and "mocap.cs.cmu.edu" in rec.info["credit"]
    g = rec.ground_truth_joints()
    assert g.shape == (FRAMES, len(JOINTS), 3)
    # ground truth = FK of the recorded states with the recorded body
    s = rec.ground_truth_states()
    np.testing.assert_allclose(forward_kinematics(s, rec.body()).joints, g, atol=1e-12)
    assert np.all(s >= DOF_LOWER) and np.all(s <= DOF_UPPER)
    # video frame count read back
    cap = cv2.VideoCapture(str(folder / "cam1.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == FRAMES


def test_ground_truth_joints_project_inside_the_silhouettes(small):
    rec = Recording.open(small.folder)
    sil = silhouettes(rec)
    g = rec.ground_truth_joints()
    inside = total = 0
    for f in range(FRAMES):
        for c, cam in enumerate(rec.cameras):
            uv = np.round(cam.project(g[f])).astype(int)
            for u, v in uv:
                if 0 <= u < cam.width and 0 <= v < cam.height:
                    total += 1
                    inside += bool(sil[f][c][v, u])
    assert total > 0.9 * FRAMES * 3 * len(JOINTS)
    assert inside / total >= 0.95, (inside, total)
    # and far from the body there is no silhouette: the projected model's bounding box holds >= 95%
    # of the foreground pixels
    fg = box_fg = 0
    for f in range(FRAMES):
        for c, cam in enumerate(rec.cameras):
            uv = cam.project(g[f])
            u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 8
            u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 8
            m = sil[f][c]
            fg += int(m.sum())
            box_fg += int(m[max(v0, 0):v1, max(u0, 0):u1].sum())
    assert fg > 0 and box_fg / fg >= 0.95


def test_rendered_silhouette_is_the_models_cones(small):
    """Re-render the recorded states with the recorded body and calibration: the mask must match the
    foreground of the video (IoU), so the tracker's cones and the pictures agree."""
    rec = Recording.open(small.folder)
    sil = silhouettes(rec, threshold=25)
    states = rec.ground_truth_states()
    body = rec.body()
    ious = []
    for c, cam in enumerate(rec.cameras):
        r = BodyRenderer(cam)
        for f in range(0, FRAMES, 3):
            fk = forward_kinematics(states[f], body)
            _, mask, _ = r.render(fk.A, fk.B, fk.radii, Palette.clothing(0))
            obs = sil[f][c]
            ious.append((mask & obs).sum() / max((mask | obs).sum(), 1))
    assert np.mean(ious) > 0.7, ious
    # a wrong pose does not match
    fk = forward_kinematics(states[0] + np.r_[0.3, 0, 0, np.zeros(23)], body)
    _, mask, _ = BodyRenderer(rec.cameras[0]).render(fk.A, fk.B, fk.radii, Palette.clothing(0))
    obs = sil[0][0]
    assert (mask & obs).sum() / max((mask | obs).sum(), 1) < 0.5


def test_plate_equals_frame_where_the_body_is_not(lossless):
    rec = Recording.open(lossless.folder)
    assert rec.entries[0].images is not None and rec.info["media"].startswith("png")
    states, body = rec.ground_truth_states(), rec.body()
    for f, imgs in enumerate(rec.iter_frames()):
        for c, (im, cam) in enumerate(zip(imgs, rec.cameras)):
            fk = forward_kinematics(states[f], body)
            _, mask, _ = BodyRenderer(cam).render(fk.A, fk.B, fk.radii, Palette.clothing(0))
            near = cv2.dilate(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
            d = im.astype(np.float64) - rec.background(c).astype(np.float64)
            far = d[~near]
            # two independent noise draws of sigma 2: the difference has sigma 2 * sqrt(2)
            assert abs(far.mean()) < 0.3
            assert 2.0 < far.std() < 3.6, far.std()
            assert np.abs(far).max() <= 20
            # where the body is, the frame differs clearly
            assert np.abs(d[mask]).max(axis=-1).mean() > 30


def test_noise_zero_gives_an_exact_plate(tmp_path):
    res = synthesize(CLIP, tmp_path / "r", cameras=1, size=(96, 54), frames=2, start=START, fmt="png",
                     shadow=0.0, noise=0.0)
    rec = Recording.open(res.folder)
    img = next(rec.iter_frames())[0]
    s = rec.ground_truth_states()[0]
    fk = forward_kinematics(s, rec.body())
    _, mask, _ = BodyRenderer(rec.cameras[0]).render(fk.A, fk.B, fk.radii, Palette.clothing(0))
    near = cv2.dilate(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    np.testing.assert_array_equal(img[~near], rec.background(0)[~near])


def test_shadow_darkens_the_floor_only_near_the_feet(tmp_path):
    kw = dict(cameras=1, size=(160, 90), frames=1, start=START, fmt="png", noise=0.0, seed=1)
    a = synthesize(CLIP, tmp_path / "a", shadow=0.0, **kw)
    b = synthesize(CLIP, tmp_path / "b", shadow=0.6, **kw)
    ia = cv2.imread(str(a.folder / "cam1" / "000000.png")).astype(int)
    ib = cv2.imread(str(b.folder / "cam1" / "000000.png")).astype(int)
    darker = (ia - ib).max(axis=2) > 3
    assert darker.sum() > 20                       # a visible shadow
    assert np.all(ib <= ia + 1)                    # only ever darker
    cam = a.cameras[0]
    j = Recording.open(a.folder).ground_truth_joints()[0]
    feet = cam.project(j[[JOINT_INDEX["l_ankle"], JOINT_INDEX["r_ankle"]]])
    ys, xs = np.nonzero(darker)
    assert np.median(ys) > feet[:, 1].min() - 10   # under the body, not on the walls


def test_seed_changes_the_rig_and_the_room(tmp_path):
    r1 = make_rig(3, 160, 90, seed=0)
    r2 = make_rig(3, 160, 90, seed=1)
    assert not np.allclose(r1[0].R, r2[0].R)
    r1b = make_rig(3, 160, 90, seed=0)
    assert all(a.allclose(b) for a, b in zip(r1, r1b))
    # evenly spaced on the ring, at the requested radius and height, looking at the volume centre
    for cam in make_rig(4, 160, 90, radius=5.0, cam_height=2.5, seed=2):
        c = cam.center
        assert np.hypot(c[0], c[1]) == pytest.approx(5.0)
        assert abs(c[2] - 2.5) <= 0.1
        uv = cam.project(np.array([0.0, 0.0, 1.0]))
        assert abs(uv[0] - 80) < 30 and abs(uv[1] - 45) < 25


def test_rig_keeps_the_motion_in_view(small):
    g = small.retarget.joints
    for cam in small.cameras:
        uv, z = cam.project(g.reshape(-1, 3), return_depth=True)
        assert np.all(z > 0)
        assert np.all((uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height))


def test_ray_cone_intersection():
    A, B = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    O = np.array([5.0, 0.0, 0.5])
    D = np.array([[-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    t, n = ray_cone(O, D, A, B, 0.2, 0.1)
    assert t[0] == pytest.approx(5.0 - 0.15)      # radius at mid-height is 0.15
    # from below the cap is hit first
    t, n = ray_cone(np.array([0.0, 0.05, -3.0]), np.array([[0.0, 0.0, 1.0]]), A, B, 0.2, 0.1)
    assert t[0] == pytest.approx(3.0) and np.allclose(n[0], [0, 0, -1])
    # a miss above the narrow end
    t, _ = ray_cone(np.array([5.0, 0.0, 1.05]), np.array([[-1.0, 0.0, 0.0]]), A, B, 0.2, 0.1)
    assert np.isinf(t[0])


def test_retarget_residual_is_small():
    r = retarget(CLIP, 25, start=START, frames=12)
    assert r.states.shape == (12, 26) and r.joints.shape == (12, 16, 3)
    assert r.residual_mm < 45.0, r.residual_mm
    assert max(r.per_joint_mm().values()) < 80.0
    ra = retarget(CLIP, 25, start=START, frames=12, adapt=True)
    assert ra.residual_mm < 0.7 * r.residual_mm
    # ground truth = model FK of the states; standing on the floor; centred
    np.testing.assert_allclose(forward_kinematics(r.states, r.body).joints, r.joints, atol=1e-12)
    ank = r.joints[:, [JOINT_INDEX["l_ankle"], JOINT_INDEX["r_ankle"]], 2]
    assert ank.min() == pytest.approx(r.body.ankle_height)
    pel = r.joints[:, 0, :2]
    assert np.all(np.abs(0.5 * (pel.min(0) + pel.max(0))) < 0.05)
    # the yaw is continuous
    assert np.all(np.abs(np.diff(r.states[:, 3])) < 0.5)
    # body: the medium preset scaled to the subject (CMU 131 is short)
    assert 1.3 < r.body.model_height() < 1.7


def test_retarget_axes_and_resampling():
    b = load_bvh(CLIP)
    pos = bvh_joint_positions(b)
    J = JOINT_INDEX
    # Z is up: head above pelvis above ankles; left hip on the subject's left (+y in the pelvis frame)
    assert np.all(pos.joints[:, J["head_top"], 2] > pos.joints[:, J["pelvis"], 2])
    assert np.all(pos.joints[:, J["pelvis"], 2] > pos.joints[:, J["l_ankle"], 2])
    t, T = resample_positions(pos, 25.0, start=1.0, frames=5)
    np.testing.assert_allclose(t, 1.0 + np.arange(5) / 25)
    k = int(round(1.0 * b.fps))
    np.testing.assert_allclose(T[0], pos.joints[k], atol=2e-3)
    with pytest.raises(ConfigError):
        resample_positions(pos, 25.0, start=100.0)
    with pytest.raises(ConfigError):
        resample_positions(pos, 25.0, frames=10_000)
    body = fit_body(T, "medium", height=1.8)
    assert body.model_height() == pytest.approx(1.8)


def test_retarget_rejects_a_wrong_unit_scale():
    with pytest.raises(BVHError) as ei:
        retarget(CLIP, 25, frames=2, unit_scale=0.01)
    assert "unit" in ei.value.field


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["synth", "--motion", str(CLIP), "--cameras", "2", "--size", "96x54", "--fps", "10",
               "--frames", "3", "--start", "1", "--out", str(out), "--noise", "1", "--seed", "4"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "retarget residual" in text and "3 frames x 2 cameras" in text
    rec = Recording.open(out)
    assert rec.fps == 10 and len(rec.cameras) == 2 and rec.frames == 3
    assert rec.info["seed"] == 4 and rec.info["noise"] == 1.0
    # a second run into the same folder is refused (the recording is kept), --overwrite replaces it
    rc = main(["synth", "--motion", str(CLIP), "--frames", "2", "--size", "96x54", "--out", str(out)])
    assert rc == EXIT_INPUT
    assert Recording.open(out).frames == 3
    rc = main(["synth", "--motion", str(CLIP), "--frames", "2", "--size", "96x54", "--cameras", "2",
               "--out", str(out), "--overwrite"])
    assert rc == 0 and Recording.open(out).frames == 2


@pytest.mark.parametrize("args", [
    ["--size", "big"],
    ["--size", "8x8"],
    ["--noise", "-1"],
    ["--cameras", "0"],
    ["--motion", "/nonexistent.bvh"],
    ["--start", "999"],
])
def test_cli_synth_bad_arguments_exit_78(tmp_path, args, capsys):
    rc = main(["synth", "--frames", "2", "--size", "96x54", "--out", str(tmp_path / "x"), *args])
    assert rc == EXIT_INPUT
    assert "error" in capsys.readouterr().err


def test_body_option_is_used(tmp_path):
    res = synthesize(CLIP, tmp_path / "r", cameras=1, size=(96, 54), frames=2, start=START, fmt="png",
                     body="large", body_height=1.9)
    b = Recording.open(res.folder).body()
    assert b.model_height() == pytest.approx(1.9, abs=1e-4)
    assert b.torso_r1 / b.upper_leg_len == pytest.approx(get_body("large").torso_r1 / get_body("large").upper_leg_len,
                                                         rel=1e-4)


def test_masks_are_the_body_pixels_and_score_the_silhouettes(tmp_path):
    """``trackerd synth --masks``: masks.npz holds each camera's body mask per frame; on a render
    without noise and shadow they are where the image differs from the plate (up to the lens blur's
    rim), and scripts/foreground_truth.py scores the silhouettes against them."""
    import subprocess
    import sys

    from tiny import env_for_subprocess
    from trackerd.sim.synth import read_masks

    out = tmp_path / "rec"
    assert main(["synth", "--out", str(out), "--cameras", "2", "--size", "160x90", "--frames", "3",
                 "--body-render", "capsules", "--clothing", "plain", "--noise", "0", "--shadow", "0",
                 "--format", "png", "--masks"]) == 0
    rec = Recording.open(out)
    masks = read_masks(out)
    assert sorted(masks) == sorted(rec.camera_names)
    plates = rec.backgrounds()
    for k, frames in enumerate(rec.iter_frames()):
        for name, frame, plate in zip(rec.camera_names, frames, plates):
            m = masks[name][k]
            assert m.shape == (90, 160) and m.sum() > 100
            changed = cv2.absdiff(frame, plate).max(axis=2) > 3
            rim = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            assert (m & changed).sum() >= 0.95 * m.sum()            # the body's pixels changed ...
            assert (changed & rim).sum() >= 0.95 * changed.sum()    # ... and nothing else, but the blur's rim
    res = subprocess.run([sys.executable, "scripts/foreground_truth.py", str(out), "--every", "1",
                          "--json", str(tmp_path / "fg.json")],
                         cwd=Path(__file__).resolve().parent.parent, env=env_for_subprocess(),
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    row = __import__("json").loads((tmp_path / "fg.json").read_text())[0]
    assert row["views"] == 6 and row["iou"] >= 0.7 and row["precision"] >= 0.8
    with pytest.raises(Exception, match="masks"):
        read_masks(tmp_path)
