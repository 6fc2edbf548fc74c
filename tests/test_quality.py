"""Quality without ground truth (trackerd.quality, ``trackerd eval --views``).

On a synthetic recording the ground truth is known: its joints projected into the cameras play the
detector (ProjectedTruth, or a fake with images and a cache id), and poses files are written from the
truth with known damage (an arm moved for a known stretch of frames). The last test runs MediaPipe
on a real Pose2Sim frame when both the wheel and mediapipe are at hand (skipped otherwise).
"""
from __future__ import annotations

import json
import os
import sys
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny import tiny_recording  # noqa: E402

from trackerd.errors import ConfigError, RecordingError
from trackerd.formats.recording import Recording
from trackerd.model.body import JOINT_INDEX, JOINTS, BodyDims, forward_kinematics, neutral_pose
from trackerd.model.camera import Camera
from trackerd.quality.keypoints import (KEYPOINT_INDEX, KEYPOINTS, KeypointCache, Keypoints, MediaPipePose,
                                        ProjectedTruth, make_detector)
from trackerd.quality.views import (LIMB_JOINTS, crop_box, evaluate_views, joint_jitter, subject_height_px,
                                    triangulate, view_metrics)

FRAMES = 14


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Recording:
    folder = tiny_recording(tmp_path_factory.mktemp("quality") / "rec", FRAMES, cameras=3, size=(160, 90))
    return Recording.open(folder)


def write_poses(path: Path, rec: Recording, joints: np.ndarray, iou=(0.8, 0.7, 0.9), states=None,
                bodies=None) -> Path:
    with open(path, "w") as f:
        for i, fr in enumerate(rec.ground_truth_frames()):
            f.write(json.dumps({
                "frame": int(fr), "joints": {n: list(map(float, joints[i, k])) for k, n in enumerate(JOINTS)},
                "state": [0.0] * 26, "fitness": 0.5, "camera_fitness": [0.5] * len(iou),
                "camera_overlap": list(iou), "tracking_state": "tracking" if states is None else states[i],
                "body": "medium" if bodies is None else bodies[i], "iterations": 1, "particles": 1, "timings": {},
            }) + "\n")
    return path


def moved(J: np.ndarray, names, frames, offset) -> np.ndarray:
    J = J.copy()
    for n in names:
        J[frames, JOINT_INDEX[n]] += offset
    return J


# ----------------------------------------------------------------------------- geometry
def test_subject_height_and_crop_box_on_a_standing_body():
    body = BodyDims()
    fk = forward_kinematics(neutral_pose(body), body)
    cam = Camera.looking_at("c", eye=(5.0, 0.0, 0.9), target=(0.0, 0.0, 0.9), width=640, height=480, fov_x_deg=50)
    h = subject_height_px(cam, fk.joints)
    # the same vertical segment (floor to the model's height) projected directly
    uv = cam.project(np.array([[0, 0, 0.0], [0, 0, body.model_height()]]))
    assert h == pytest.approx(np.linalg.norm(uv[1] - uv[0]), rel=0.02)
    box = crop_box(cam, fk.joints, h, margin=0.1, grid=32)
    x0, y0, x1, y1 = box
    pts = cam.project(fk.joints)
    assert np.all(pts[:, 0] >= x0) and np.all(pts[:, 0] < x1) and np.all(pts[:, 1] >= y0) and np.all(pts[:, 1] < y1)
    assert x0 % 32 == 0 and y0 % 32 == 0 and (x1 % 32 == 0 or x1 == 640) and (y1 % 32 == 0 or y1 == 480)
    behind = Camera.looking_at("b", eye=(5.0, 0.0, 0.9), target=(10.0, 0.0, 0.9), width=640, height=480)
    assert np.isnan(subject_height_px(behind, fk.joints)) and crop_box(behind, fk.joints, 100.0) is None


def test_joint_jitter_of_a_spike_and_of_a_gap():
    J = np.zeros((7, len(JOINTS), 3))
    J[:, :, 0] = np.arange(7)[:, None] * 0.01          # constant velocity: no jitter
    base = joint_jitter(J, np.ones(7, bool), fps=50.0)
    assert base["jitter_mm"] == pytest.approx(0.0, abs=1e-9) and base["frames"] == 5
    J[3, 0, 2] += 0.010                                  # a 10 mm spike on the pelvis at frame 3
    jit = joint_jitter(J, np.ones(7, bool), fps=50.0)
    # second differences 10, 20, 10 mm at frames 2..4 of 5 triples, for 1 of 16 joints
    assert jit["per_joint_mm"]["pelvis"] == pytest.approx(40.0 / 5)
    assert jit["jitter_mm"] == pytest.approx(40.0 / 5 / len(JOINTS))
    gap = joint_jitter(J, np.ones(7, bool), fps=50.0, frames=np.array([0, 1, 2, 3, 10, 11, 12]))
    assert gap["frames"] == 3          # (0, 1, 2), (1, 2, 3), (10, 11, 12)


# ----------------------------------------------------------------------------- the measures, truth as detector
def test_the_truth_agrees_with_itself(rec, tmp_path):
    gt = rec.ground_truth_joints()
    q = evaluate_views(rec, write_poses(tmp_path / "p.jsonl", rec, gt), ProjectedTruth(rec))
    s = q.summary()
    assert s["tracked_frames"] == FRAMES
    assert s["median_px"] == pytest.approx(0.0, abs=1e-3) and s["pck"] == 1.0 and s["pck_limbs"] == 1.0
    assert s["longest_limb_lost"] == 0 and s["lr_swapped_views"] == 0.0
    assert s["triangulated_mean_mm"] == pytest.approx(0.0, abs=0.5)
    assert q.per_camera()[rec.camera_names[1]]["iou_mean"] == pytest.approx(0.7)
    assert s["iou_min_camera_mean"] == pytest.approx(0.7)
    assert q.bones["tracked"]["max_std_mm"] < 0.01 and q.bones["body_changes"] == 0
    assert q.bones["triangulated"]["max_std_mm"] < 0.5
    text = q.table()
    assert f"| {rec.camera_names[0]} |" in text and "l_wrist" in text and "l_arm" in text


def test_a_moved_arm_is_lost_for_exactly_its_frames_and_a_short_slip_is_not(rec, tmp_path):
    gt = rec.ground_truth_joints()
    J = moved(gt, ("l_elbow", "l_wrist"), slice(3, 10), (0.0, 0.0, 0.4))     # 7 frames
    J = moved(J, ("r_wrist",), slice(1, 4), (0.0, 0.0, 0.4))                 # 3 frames
    q = evaluate_views(rec, write_poses(tmp_path / "p.jsonl", rec, J), ProjectedTruth(rec))
    frames = list(rec.ground_truth_frames())
    assert q.limbs["l_arm"]["lost"] == [[frames[3], frames[9]]] and q.limbs["l_arm"]["longest_lost"] == 7
    assert q.limbs["r_arm"]["flagged_frames"] == 3 and q.limbs["r_arm"]["lost"] == []
    assert q.limbs["l_leg"]["flagged_frames"] == 0 and q.limbs["r_leg"]["flagged_frames"] == 0
    # PCK over the 8 limb points: 2 points x 7 frames + 1 point x 3 frames miss, in every camera
    n = FRAMES * len(LIMB_JOINTS)
    assert q.summary()["pck_limbs"] == pytest.approx((n - 14 - 3) / n)
    pj = q.per_joint()
    assert pj["l_wrist"]["pck"] == pytest.approx((FRAMES - 7) / FRAMES) and pj["l_knee"]["pck"] == 1.0
    assert pj["l_wrist"]["triangulated_mm"] == pytest.approx(400.0 * 7 / FRAMES, rel=0.02)
    # moving elbow and wrist together stretches the upper arm: the bone-length check sees it
    per = q.bones["tracked"]["per_bone"]
    upper = np.linalg.norm(J[:, JOINT_INDEX["l_shoulder"]] - J[:, JOINT_INDEX["l_elbow"]], axis=1) * 1000
    assert per["l_shoulder-l_elbow"]["std_mm"] == pytest.approx(upper.std()) and upper.std() > 5
    assert per["l_elbow-l_wrist"]["std_mm"] < 0.01 and per["r_hip-r_knee"]["std_mm"] < 0.01


def test_lost_needs_two_views_and_untracked_frames_are_not_compared(rec, tmp_path):
    gt = rec.ground_truth_joints()
    cams = rec.cameras
    det = ProjectedTruth(rec)
    F, C = len(gt), len(cams)
    xy = np.zeros((F, C, len(KEYPOINTS), 2))
    sc = np.ones((F, C, len(KEYPOINTS)))
    for i, fr in enumerate(rec.ground_truth_frames()):
        for c in range(C):
            kp = det.detect(None, None, camera=c, frame=int(fr))
            xy[i, c], sc[i, c] = kp.xy, kp.score
    bad = xy.copy()
    wrist = KEYPOINTS.index("l_wrist")
    bad[:, 0, wrist] += 500.0                                  # the detector is wrong in one view only
    tracking = np.ones(F, bool)
    tracking[5] = False
    q = view_metrics(cams, rec.camera_names, rec.ground_truth_frames(), gt, tracking, np.full((F, C), 0.5), bad, sc,
                     fps=rec.fps)
    assert q.limbs["l_arm"]["flagged_frames"] == 0 and q.limbs["l_arm"]["views_disagreeing"] == F - 1
    assert len(q.frames) == F - 1
    q1 = view_metrics(cams, rec.camera_names, rec.ground_truth_frames(), gt, tracking, np.full((F, C), 0.5), bad, sc,
                      fps=rec.fps, lost_views=1)
    # one view suffices now; the untracked frame 5 splits the run in two
    assert q1.limbs["l_arm"]["flagged_frames"] == F - 1 and len(q1.limbs["l_arm"]["lost"]) == 2
    # a triangulation with three views drops the view that is off
    tri = triangulate(cams, bad, sc, np.full((F, C), 50.0))
    assert np.nanmax(np.abs(tri[:, wrist] - gt[:, JOINT_INDEX["l_wrist"]])) < 1e-3
    # left and right exchanged by the detector in camera 0 are recognised as such
    swap = xy.copy()
    swap[:, 0] = xy[:, 0][:, [KEYPOINTS.index(n.replace("l_", "#").replace("r_", "l_").replace("#", "r_"))
                              for n in KEYPOINTS]]
    qs = view_metrics(cams, rec.camera_names, rec.ground_truth_frames(), gt, np.ones(F, bool),
                      np.full((F, C), 0.5), swap, sc, fps=rec.fps)
    pc = qs.per_camera()
    assert pc[rec.camera_names[0]]["lr_swapped_views"] == 1.0 and pc[rec.camera_names[1]]["lr_swapped_views"] == 0.0
    with pytest.raises(ConfigError):
        view_metrics(cams, rec.camera_names, rec.ground_truth_frames(), gt, tracking, np.zeros((F, C)), xy, sc,
                     fps=rec.fps, pck=0.0)


def test_the_subject_is_the_person_whose_hips_triangulate_inside_the_volume():
    from trackerd.imaging.realscene import CaptureVolume
    from trackerd.quality.views import pick_subject
    cams = [Camera.looking_at(f"c{i}", [4 * np.cos(a), 4 * np.sin(a), 1.5], [0, 0, 1.0], 640, 480)
            for i, a in enumerate(np.radians([0, 90, 180, 270]))]

    def person(cam, hip):
        lm = np.zeros((33, 2))
        lm[[23, 24]] = cam.project(np.array([hip + (0, 0.1, 0), hip - (0, 0.1, 0)]))
        return (lm, np.ones(33), None)

    subject, other = np.array([0.0, 0.0, 1.0]), np.array([1.2, -1.0, 1.0])
    people = [[person(c, other), person(c, subject)] if i % 2 else [person(c, subject), person(c, other)]
              for i, c in enumerate(cams)]
    people[3] = [person(cams[3], other)]                      # camera 3 found only the other person
    pick = pick_subject(cams, people, CaptureVolume((-0.5, -0.5, 0.0), (0.5, 0.5, 2.0)))
    assert pick == [0, 1, 0, None]
    assert pick_subject(cams, [[], [], [], []], CaptureVolume((-0.5, -0.5, 0.0), (0.5, 0.5, 2.0))) == [None] * 4


# ----------------------------------------------------------------------------- cache and command line
class CountingTruth(ProjectedTruth):
    """The projected truth behind the interface of an image detector (decodes frames, cached)."""

    needs_images = True
    cache_id = "counting-truth"

    def __init__(self, rec):
        super().__init__(rec)
        self.calls = 0

    def detect(self, image, box=None, *, camera, frame):
        assert image is not None and image.ndim == 3
        self.calls += 1
        return super().detect(image, box, camera=camera, frame=frame)


def test_detections_are_cached_per_recording(rec, tmp_path, caplog):
    poses = write_poses(tmp_path / "p.jsonl", rec, rec.ground_truth_joints())
    cache = tmp_path / "cache"
    d1 = CountingTruth(rec)
    q1 = evaluate_views(rec, poses, d1, cache_dir=cache)
    assert d1.calls == FRAMES * 3 and q1.settings["detected"] == FRAMES * 3
    assert (cache / "counting-truth.npz").is_file()
    d2 = CountingTruth(rec)
    q2 = evaluate_views(rec, poses, d2, cache_dir=cache)
    assert d2.calls == 0 and q2.settings["from_cache"] == FRAMES * 3
    assert q2.summary()["pck"] == q1.summary()["pck"] == 1.0
    # another track (another crop box) needs new detections only where the box changed
    J = rec.ground_truth_joints().copy()
    J[:, :, 0] += 0.3
    d3 = CountingTruth(rec)
    evaluate_views(rec, write_poses(tmp_path / "q.jsonl", rec, J), d3, cache_dir=cache)
    assert 0 < d3.calls
    # a damaged cache is detected afresh, with a warning
    (cache / "counting-truth.npz").write_bytes(b"not a zip")
    d4 = CountingTruth(rec)
    evaluate_views(rec, poses, d4, cache_dir=cache, frames=4)
    assert d4.calls == 4 * 3 and "unreadable keypoint cache" in caplog.text
    c = KeypointCache(cache, "counting-truth")
    assert len(c) == 4 * 3
    with pytest.raises(ConfigError):
        KeypointCache(cache, "../x")


def test_eval_views_command_and_its_errors(rec, tmp_path, monkeypatch, capsys):
    from trackerd.cli import main
    poses = write_poses(tmp_path / "p.jsonl", rec, rec.ground_truth_joints())
    out = tmp_path / "views.json"
    assert main(["eval", str(rec.root), str(poses), "--views", "--detector", "truth", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["summary"]["pck"] == 1.0 and list(doc["per_camera"]) == rec.camera_names
    assert "quality without ground truth" in capsys.readouterr().out
    # a poses file for another rig (2 cameras) is rejected, naming the file and the field
    bad = write_poses(tmp_path / "bad.jsonl", rec, rec.ground_truth_joints(), iou=(0.5, 0.5))
    assert main(["eval", str(rec.root), str(bad), "--views", "--detector", "truth"]) == 78
    assert "camera_overlap" in capsys.readouterr().err
    with pytest.raises(RecordingError, match="camera_overlap"):
        evaluate_views(rec, bad, ProjectedTruth(rec))
    with pytest.raises(ConfigError, match="crop"):
        evaluate_views(rec, poses, ProjectedTruth(rec), crop="tight")
    with pytest.raises(ConfigError, match="detector"):
        make_detector("openpose", rec)
    monkeypatch.setitem(sys.modules, "mediapipe", None)        # not installed
    with pytest.raises(ConfigError, match=r"trackerd\[keypoints\]"):
        MediaPipePose()


def test_truth_detector_needs_ground_truth(tmp_path, rec):
    import shutil
    folder = tmp_path / "nogt"
    shutil.copytree(rec.root, folder)
    man = (folder / "manifest.yaml").read_text().splitlines()
    (folder / "manifest.yaml").write_text("\n".join(l for l in man if not l.startswith("ground_truth")) + "\n")
    with pytest.raises(RecordingError, match="ground truth"):
        ProjectedTruth(Recording.open(folder))


# ----------------------------------------------------------------------------- MediaPipe on a real frame
def test_mediapipe_on_a_real_pose2sim_frame_triangulates_a_plausible_body(tmp_path):
    pytest.importorskip("mediapipe", reason="mediapipe is the optional extra trackerd[keypoints]")
    cache = Path(os.environ.get("TRACKERD_CACHE", Path.home() / ".cache" / "trackerd")) / "pose2sim"
    wheels = sorted(cache.glob("pose2sim-0.10.49-*.whl"))
    if not wheels:
        pytest.skip(f"the pose2sim 0.10.49 wheel is not cached in {cache}; this test does not download")
    from trackerd.formats.calibration import check_image_size, load_calibration
    demo = "Pose2Sim/Demo_SinglePerson"
    with zipfile.ZipFile(wheels[0]) as z:
        (tmp_path / "Calib.qca.txt").write_bytes(z.read(f"{demo}/calibration/Calib.qca.txt"))
        imgs = []
        for c in ("cam01", "cam02", "cam03", "cam04"):
            (tmp_path / f"{c}.mp4").write_bytes(z.read(f"{demo}/videos/{c}.mp4"))
            cap = cv2.VideoCapture(str(tmp_path / f"{c}.mp4"))
            ok, im = cap.read()
            cap.release()
            assert ok
            imgs.append(im)
    cams = {c.name: c for c in load_calibration(tmp_path / "Calib.qca.txt")}
    cams = [check_image_size(cams[n], im.shape[1], im.shape[0], n) for n, im in
            zip(("cam01", "cam02", "cam03", "cam04"), imgs)]
    det = MediaPipePose()
    kps = [det.detect(im, None, camera=c, frame=0) for c, im in enumerate(imgs)]
    det.close()
    xy = np.stack([k.xy for k in kps])[None]
    sc = np.stack([k.score for k in kps])[None]
    assert (sc >= 0.5).mean() > 0.7
    tri = triangulate(cams, xy, sc, np.full((1, 4), 1000.0))[0]
    P = {n: tri[k] for k, n in enumerate(KEYPOINTS)}
    assert np.isfinite(tri).all(axis=1).sum() >= 11
    # the man balancing on the treadmill (docs/real-recording.md: his keypoints span x -1.58..-0.41 m)
    assert -1.6 < P["pelvis"][0] < -0.3 and -0.6 < P["pelvis"][1] < 0.4 and 0.6 < P["pelvis"][2] < 1.3
    assert 0.25 < np.linalg.norm(P["l_shoulder"] - P["r_shoulder"]) < 0.55
    for a, b in (("l_hip", "l_knee"), ("r_hip", "r_knee"), ("l_knee", "l_ankle"), ("r_knee", "r_ankle")):
        if np.isfinite(P[a]).all() and np.isfinite(P[b]).all():
            assert 0.28 < np.linalg.norm(P[a] - P[b]) < 0.6, (a, b)
    assert P["l_shoulder"][2] > P["pelvis"][2] + 0.3 and P["l_ankle"][2] < P["pelvis"][2] - 0.5
