"""The capsule renderer of ``trackerd synth --body-render capsules``: the mocap skeleton's own body,
ground truth from the skeleton (not the model), camera layouts, clothing, determinism and bad options."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from trackerd.cli import EXIT_INPUT, main
from trackerd.errors import ConfigError
from trackerd.formats.recording import Recording
from trackerd.model.body import JOINT_INDEX, JOINTS
from trackerd.sim.bvh import load_bvh
from trackerd.sim.capsules import ray_capsule, ray_ellipsoid
from trackerd.sim.clothing import STYLES, Clothing
from trackerd.sim.retarget import CMU_UNIT, bvh_joint_positions, resample_positions
from trackerd.sim.rig import LAYOUTS, make_layout
from trackerd.sim.room import Room
from trackerd.sim.subject import SUBJECTS, build_subject, scale_skeleton
from trackerd.sim.synth import synthesize

CLIP = Path(__file__).resolve().parent.parent / "trackerd" / "data" / "cmu_131_01.bvh"
SIZE = (192, 108)
FRAMES = 6
START = 2.0


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """No shadow, plain clothing: |frame - plate| is the body."""
    out = tmp_path_factory.mktemp("caps") / "rec"
    return synthesize(CLIP, out, cameras=3, size=SIZE, fps=25, frames=FRAMES, start=START, seed=3, fmt="png",
                      shadow=0.0, body_render="capsules", subject="average", clothing="plain", layout="arc")


def foreground(rec: Recording, threshold: int = 12):
    bgs = [b.astype(np.int16) for b in rec.backgrounds()]
    return [[np.abs(im.astype(np.int16) - bg).max(axis=2) > threshold for im, bg in zip(imgs, bgs)]
            for imgs in rec.iter_frames()]


def test_capsule_recording_reads_like_any_other(plain):
    rec = Recording.open(plain.folder)
    assert rec.frames == FRAMES and rec.source == "synthetic" and len(rec.cameras) == 3
    assert rec.body() is None and rec.ground_truth_states() is None       # no model behind it
    assert rec.info["body_render"] == "capsules" and rec.info["rig"]["layout"] == "arc"
    assert rec.info["subject"]["preset"] == "average" and rec.info["subject"]["stature_m"] == pytest.approx(1.70)
    assert rec.info["clothing"]["style"] == "plain"
    assert rec.ground_truth_joints().shape == (FRAMES, len(JOINTS), 3)
    assert set(rec.info["subject"]["measurements_m"]) >= {"thigh", "shank", "hip_width", "shoulder_width"}


def test_silhouettes_hold_the_joints_and_nothing_far_away(plain):
    rec = Recording.open(plain.folder)
    fg = foreground(rec)
    g = rec.ground_truth_joints()
    inside = total = 0
    body_px = box_px = 0
    for f in range(FRAMES):
        for c, cam in enumerate(rec.cameras):
            uv = cam.project(g[f])
            ij = np.round(uv).astype(int)
            for u, v in ij:
                if 0 <= u < cam.width and 0 <= v < cam.height:
                    total += 1
                    # a joint lies inside the body: its pixel or a neighbour is foreground
                    inside += bool(fg[f][c][max(v - 1, 0):v + 2, max(u - 1, 0):u + 2].any())
            # hands, feet and the head reach past the joints: a box around them a quarter larger
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            pad = 0.25 * (hi - lo).max() + 3
            u0, v0 = np.floor(lo - pad).astype(int)
            u1, v1 = np.ceil(hi + pad).astype(int)
            m = fg[f][c]
            body_px += int(m.sum())
            box_px += int(m[max(v0, 0):v1, max(u0, 0):u1].sum())
    assert total == FRAMES * 3 * len(JOINTS)          # the layout keeps everything in view
    assert inside / total >= 0.97, (inside, total)
    assert body_px > 0 and box_px / body_px >= 0.99, (box_px, body_px)
    # the body is not the model's cones: it is wider at the hips than the joints alone
    assert body_px / (FRAMES * 3) > 100


def test_ground_truth_is_the_skeletons_joints_not_a_model(plain, tmp_path):
    """Scaled subject: GT = the scaled skeleton's FK mapped to trackerd's joints; the mocap subject:
    the BVH's own FK, bone lengths those of the file's OFFSETs."""
    bvh = load_bvh(CLIP)
    rec = Recording.open(plain.folder)
    spec = SUBJECTS["average"].spec
    scaled, factors = scale_skeleton(bvh, spec, seed=3)
    _, T = resample_positions(bvh_joint_positions(scaled), 25.0, START, FRAMES)
    off = np.array(rec.info["placement_offset_m"])
    np.testing.assert_allclose(rec.ground_truth_joints(), T + off, atol=1e-9)
    assert factors["legs"] != factors["arms"]          # proportions drawn, not one scale

    res = synthesize(CLIP, tmp_path / "m", cameras=1, size=(64, 36), fps=25, frames=3, start=START, fmt="png",
                     body_render="capsules", subject="mocap", clothing="plain")
    r2 = Recording.open(res.folder)
    _, T = resample_positions(bvh_joint_positions(bvh), 25.0, START, 3)
    g = r2.ground_truth_joints()
    np.testing.assert_allclose(g, T + np.array(r2.info["placement_offset_m"]), atol=1e-9)
    knee = bvh.joints[bvh.index("LeftKnee")].offset
    thigh = np.linalg.norm(g[:, JOINT_INDEX["l_hip"]] - g[:, JOINT_INDEX["l_knee"]], axis=-1)
    # linear resampling between the BVH frames shortens a bone by a hair
    np.testing.assert_allclose(thigh, np.linalg.norm(knee) * CMU_UNIT, rtol=1e-3)
    assert r2.info["subject"]["measurements_m"]["l_thigh"] == pytest.approx(np.linalg.norm(knee) * CMU_UNIT, rel=1e-3)
    # the subject stands on the floor: its lowest point over the clip is at z = 0
    assert build_subject(bvh, 25.0, start=START, frames=3).lowest_point().min() == pytest.approx(0.0, abs=1e-9)


def test_same_seed_same_recording_other_seed_another(tmp_path):
    kw = dict(cameras=2, size=(64, 36), fps=25, frames=2, start=START, fmt="png", body_render="capsules",
              subject="heavy", clothing="random", layout="mixed")
    a = synthesize(CLIP, tmp_path / "a", seed=7, **kw)
    b = synthesize(CLIP, tmp_path / "b", seed=7, **kw)
    c = synthesize(CLIP, tmp_path / "c", seed=8, **kw)
    files = sorted(p.relative_to(a.folder) for p in a.folder.rglob("*") if p.is_file())
    assert len(files) == 2 + 2 * 2 + 3
    for p in files:
        if p.name == "manifest.yaml":
            continue
        assert (a.folder / p).read_bytes() == (b.folder / p).read_bytes(), p
    ra, rc = Recording.open(a.folder), Recording.open(c.folder)
    assert ra.info["clothing"] != rc.info["clothing"]
    assert not np.allclose(ra.cameras[0].R, rc.cameras[0].R)
    assert ra.info["subject"]["segment_factors"] != rc.info["subject"]["segment_factors"]


def test_shadow_only_darkens_the_floor_near_the_feet(tmp_path):
    kw = dict(cameras=1, size=(160, 90), frames=1, start=START, fmt="png", noise=0.0, seed=1, body_render="capsules",
              clothing="plain")
    a = synthesize(CLIP, tmp_path / "a", shadow=0.0, **kw)
    b = synthesize(CLIP, tmp_path / "b", shadow=0.6, **kw)
    ia = cv2.imread(str(a.folder / "cam1" / "000000.png")).astype(int)
    ib = cv2.imread(str(b.folder / "cam1" / "000000.png")).astype(int)
    darker = (ia - ib).max(axis=2) > 3
    assert darker.sum() > 20 and np.all(ib <= ia + 1)
    j = Recording.open(a.folder).ground_truth_joints()[0]
    feet = a.cameras[0].project(j[[JOINT_INDEX["l_ankle"], JOINT_INDEX["r_ankle"]]])
    ys, _ = np.nonzero(darker)
    assert np.median(ys) > feet[:, 1].min() - 10


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_layouts_keep_the_motion_in_view(layout):
    pts = np.random.default_rng(0).uniform([-1, -1, 0], [1, 1, 1.8], (200, 3))
    cams = make_layout(layout, 6, 160, 90, seed=2, points=pts)
    assert [c.name for c in cams] == [f"cam{i}" for i in range(1, 7)]
    centres = np.array([c.center for c in cams])
    assert np.min(np.linalg.norm(centres[:, None] - centres[None], axis=-1) + 9 * np.eye(6)) > 0.5
    for cam in cams:
        uv, z = cam.project(pts, return_depth=True)
        assert np.all(z > 0)
        assert np.all((uv >= 0).all(axis=1) & (uv[:, 0] < 160) & (uv[:, 1] < 90))
    az = np.degrees(np.arctan2(centres[:, 1], centres[:, 0]))
    if layout == "arc":
        assert np.all(np.abs(az) <= 86)                   # none behind the volume
    if layout == "corners":
        assert np.all(centres[:, 2] > 2.5)                # high up
    if layout == "mixed":
        assert centres[:, 2].min() < 1.1 and centres[:, 2].max() > 2.4


def test_clothing_styles():
    room = Room(seed=4)
    colours = [room.floor_colour, *room.wall_colours]
    for style in STYLES:
        a, b = Clothing.draw(style, 5, colours), Clothing.draw(style, 5, colours)
        assert a == b
    cam = Clothing.draw("camouflage", 5, colours)
    near = min(np.abs(np.array(cam.shirt) - c).max() for c in colours)
    assert near < 40 and set(cam.near_background) == {"shirt", "trousers"}
    summer = Clothing.draw("summer", 5, colours)
    assert summer.sleeves == "short" and summer.legs == "shorts"
    with pytest.raises(ConfigError):
        Clothing.draw("tuxedo", 5, colours)


def test_ray_capsule_and_ellipsoid():
    A, B = np.zeros(3), np.array([0.0, 0.0, 1.0])
    D = np.array([[-1.0, 0.0, 0.0]])
    t, n = ray_capsule(np.array([5.0, 0.0, 0.5]), D, A, B, 0.2)
    assert t[0] == pytest.approx(4.8) and np.allclose(n[0], [1, 0, 0])
    t, n = ray_capsule(np.array([0.0, 0.0, 5.0]), np.array([[0.0, 0.0, -1.0]]), A, B, 0.2)
    assert t[0] == pytest.approx(3.8) and np.allclose(n[0], [0, 0, 1])     # the round end
    t, _ = ray_capsule(np.array([5.0, 0.0, 1.3]), D, A, B, 0.2)
    assert np.isinf(t[0])
    M = np.diag([0.1, 0.2, 0.3])
    t, n = ray_ellipsoid(np.array([0.0, 5.0, 0.0]), np.array([[0.0, -1.0, 0.0]]), np.zeros(3), M)
    assert t[0] == pytest.approx(4.8) and np.allclose(n[0], [0, 1, 0])
    t, _ = ray_ellipsoid(np.array([0.15, 5.0, 0.0]), np.array([[0.0, -1.0, 0.0]]), np.zeros(3), M)
    assert np.isinf(t[0])


def test_cli_capsules(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["synth", "--motion", str(CLIP), "--cameras", "4", "--size", "96x54", "--frames", "2", "--start", "1",
               "--out", str(out), "--body-render", "capsules", "--subject", "tall", "--build", "1.1",
               "--clothing", "summer", "--layout", "corners"])
    assert rc == 0
    assert "capsule body: stature 1.880 m, build 1.1" in capsys.readouterr().out
    rec = Recording.open(out)
    assert rec.info["subject"]["build"] == 1.1 and rec.info["rig"]["layout"] == "corners"
    # cones take a subject preset too: its nearest body preset at its height
    rc = main(["synth", "--motion", str(CLIP), "--cameras", "2", "--size", "96x54", "--frames", "2",
               "--out", str(tmp_path / "cones"), "--subject", "tall", "--layout", "arc"])
    assert rc == 0
    assert Recording.open(tmp_path / "cones").body().model_height() == pytest.approx(1.88, abs=1e-4)


@pytest.mark.parametrize("args, option", [
    (["--body-render", "mesh"], "body-render"),
    (["--layout", "circle"], "layout"),
    (["--clothing", "plain"], "clothing"),                                  # cones have no clothing styles
    (["--body-render", "capsules", "--clothing", "tuxedo"], "clothing"),
    (["--body-render", "capsules", "--subject", "giant"], "subject"),
    (["--body-render", "capsules", "--build", "3"], "build"),
    (["--body-render", "capsules", "--subject-height", "0.5"], "subject height"),
    (["--build", "1.2"], "--build"),                                        # a capsule option with cones
    (["--body-render", "capsules", "--body", "large"], "body"),
    (["--subject", "tall", "--body-height", "1.7"], "subject"),
    (["--layout", "corners", "--cameras", "9"], "cameras"),
])
def test_cli_bad_options_exit_78_naming_the_option(tmp_path, args, option, capsys):
    rc = main(["synth", "--motion", str(CLIP), "--frames", "2", "--size", "96x54", "--out", str(tmp_path / "x"), *args])
    assert rc == EXIT_INPUT
    err = capsys.readouterr().err
    assert f"{option}: expected" in err, err
    assert not (tmp_path / "x" / "manifest.yaml").exists()
