"""Recording folders: manifest validation, media, ground truth, frame iteration (real files)."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from trackerd.model.body import JOINTS, NDOF, BodyDims, forward_kinematics, joints_dict, neutral_pose
from trackerd.formats.calibration import save_calibration
from trackerd.model.camera import Camera
from trackerd.errors import CalibrationError, InputError, RecordingError
from trackerd.formats.recording import MANIFEST_NAME, Recording, load_ground_truth, validate_manifest, write_manifest

W, H = 64, 48
N = 5


def _cams() -> list[Camera]:
    return [Camera.looking_at("cam1", [3, 0, 2], [0, 0, 1], W, H),
            Camera.looking_at("cam2", [0, 3, 2], [0, 0, 1], W, H)]


def _frame(k: int, c: int) -> np.ndarray:
    img = np.full((H, W, 3), 40 + 20 * c, np.uint8)
    cv2.rectangle(img, (5 + 4 * k, 10), (20 + 4 * k, 30), (200, 50, 50), -1)
    return img


def make_recording(root: Path, n1: int = N, n2: int = N, manifest_extra: dict | None = None,
                   write_gt: bool = True) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    save_calibration(_cams(), root / "calibration.toml")
    vw = cv2.VideoWriter(str(root / "cam1.mp4"), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (W, H))
    assert vw.isOpened()
    for k in range(n1):
        vw.write(_frame(k, 0))
    vw.release()
    (root / "cam2").mkdir(exist_ok=True)
    for k in range(n2):
        assert cv2.imwrite(str(root / "cam2" / f"{k:06d}.png"), _frame(k, 1))
    for c in (1, 2):
        cv2.imwrite(str(root / f"cam{c}_bg.png"), np.full((H, W, 3), 40 + 20 * (c - 1), np.uint8))
    if write_gt:
        body = BodyDims()
        with open(root / "ground_truth.jsonl", "w") as fh:
            for k in range(N):
                s = neutral_pose(body, x=0.1 * k)
                j = forward_kinematics(s, body).joints
                fh.write(json.dumps({"frame": k, "t": k / 25, "joints": joints_dict(j), "state": list(s)}) + "\n")
    m = {"fps": 25, "calibration": "calibration.toml",
         "cameras": [{"name": "cam1", "video": "cam1.mp4", "background": "cam1_bg.png"},
                     {"name": "cam2", "images": "cam2/%06d.png", "background": "cam2_bg.png"}],
         "ground_truth": "ground_truth.jsonl", "source": "synthetic", "size": [W, H]}
    if not write_gt:
        del m["ground_truth"]
    m.update(manifest_extra or {})
    (root / MANIFEST_NAME).write_text(yaml.safe_dump(m, sort_keys=False))
    return root


def edit_manifest(root: Path, fn) -> Path:
    p = root / MANIFEST_NAME
    m = yaml.safe_load(p.read_text())
    fn(m)
    p.write_text(yaml.safe_dump(m, sort_keys=False))
    return p


@pytest.fixture
def rec_dir(tmp_path) -> Path:
    return make_recording(tmp_path / "rec")


def test_open_a_valid_recording(rec_dir):
    rec = Recording.open(rec_dir)
    assert rec.fps == 25.0 and rec.source == "synthetic" and rec.size == (W, H)
    assert rec.camera_names == ["cam1", "cam2"]
    assert [c.name for c in rec.cameras] == ["cam1", "cam2"]
    for c, ref in zip(rec.cameras, _cams()):
        assert c.allclose(ref, atol=1e-9)
    assert rec.entries[0].video == rec_dir / "cam1.mp4"
    assert rec.entries[1].images == str(rec_dir / "cam2" / "%06d.png")
    # the manifest file itself opens too
    assert Recording.open(rec_dir / MANIFEST_NAME).camera_names == ["cam1", "cam2"]


def test_iter_frames_yields_every_camera_until_the_end(rec_dir):
    rec = Recording.open(rec_dir)
    sets = list(rec.iter_frames())
    assert len(sets) == N
    for k, imgs in enumerate(sets):
        assert len(imgs) == 2
        assert all(im.shape == (H, W, 3) and im.dtype == np.uint8 for im in imgs)
        np.testing.assert_array_equal(imgs[1], _frame(k, 1))                 # PNG: lossless
        assert np.abs(imgs[0].astype(int) - _frame(k, 0)).mean() < 6          # mp4v: lossy
    assert len(list(rec.iter_frames(start=2))) == N - 2
    assert len(list(rec.iter_frames(start=1, stop=3))) == 2


def test_end_of_stream_is_the_shortest_camera(tmp_path, caplog):
    root = make_recording(tmp_path / "r", n1=5, n2=3)
    rec = Recording.open(root)
    with caplog.at_level(logging.WARNING, logger="trackerd.formats.recording"):
        assert len(list(rec.iter_frames())) == 3
    assert "cam2" in caplog.text and "frame 3" in caplog.text


def test_frames_key_limits_and_warns_when_a_camera_is_short(tmp_path, caplog):
    root = make_recording(tmp_path / "r", manifest_extra={"frames": 4})
    assert len(list(Recording.open(root).iter_frames())) == 4
    root2 = make_recording(tmp_path / "r2", n2=2, manifest_extra={"frames": 4})
    with caplog.at_level(logging.WARNING, logger="trackerd.formats.recording"):
        assert len(list(Recording.open(root2).iter_frames())) == 2
    assert "before the manifest's 4 frames" in caplog.text


def test_backgrounds_load_lazily_and_are_checked(rec_dir):
    rec = Recording.open(rec_dir)
    assert rec._backgrounds == {}
    bg = rec.background("cam2")
    assert bg.shape == (H, W, 3) and int(bg[0, 0, 0]) == 60
    assert rec.background(1) is bg
    assert len(rec.backgrounds()) == 2
    cv2.imwrite(str(rec_dir / "cam1_bg.png"), np.zeros((10, 10, 3), np.uint8))
    rec2 = Recording.open(rec_dir)
    with pytest.raises(RecordingError) as ei:
        rec2.background(0)
    assert ei.value.field == "cameras[0].background" and "64x48" in ei.value.expected


def test_ground_truth(rec_dir):
    rec = Recording.open(rec_dir)
    g = rec.ground_truth_joints()
    assert g.shape == (N, len(JOINTS), 3)
    np.testing.assert_allclose(g[3, 0], [0.3, 0.0, BodyDims().standing_root_height()])
    assert rec.ground_truth_frames().tolist() == list(range(N))
    s = rec.ground_truth_states()
    assert s.shape == (N, NDOF)
    np.testing.assert_allclose(forward_kinematics(s).joints, g, atol=1e-12)


@pytest.mark.parametrize("mutate, field", [
    (lambda r: r.update(frame=r["frame"] - 5), "line 3.frame"),
    (lambda r: r.update(extra=1), "line 3.extra"),
    (lambda r: r["joints"].pop("l_knee"), "line 3.joints.l_knee"),
    (lambda r: r["joints"].update(l_knee=[0, 0]), "line 3.joints.l_knee"),
    (lambda r: r["joints"].update(nose=[0, 0, 0]), "line 3.joints.nose"),
    (lambda r: r.update(state=[0.0] * 3), "line 3.state"),
    (lambda r: r.update(t="now"), "line 3.t"),
])
def test_ground_truth_errors_name_the_line(rec_dir, mutate, field):
    p = rec_dir / "ground_truth.jsonl"
    lines = p.read_text().splitlines()
    r = json.loads(lines[2])
    mutate(r)
    lines[2] = json.dumps(r)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError) as ei:
        Recording.open(rec_dir).ground_truth_joints()
    assert ei.value.field == field
    assert ei.value.source == str(p)


def test_ground_truth_bad_json(rec_dir):
    p = rec_dir / "ground_truth.jsonl"
    p.write_text(p.read_text() + "{not json\n")
    with pytest.raises(RecordingError) as ei:
        load_ground_truth(p)
    assert ei.value.field == f"line {N + 1}"


@pytest.mark.parametrize("edit, field, expect", [
    (lambda m: m.update(colour="red"), "colour", "one of"),
    (lambda m: m.pop("fps"), "fps", "frame rate"),
    (lambda m: m.update(fps="fast"), "fps", "frame rate"),
    (lambda m: m.update(fps=0), "fps", "frame rate"),
    (lambda m: m.update(fps=True), "fps", "frame rate"),
    (lambda m: m.pop("calibration"), "calibration", "calibration"),
    (lambda m: m.update(cameras={}), "cameras", "non-empty list"),
    (lambda m: m.update(cameras=[]), "cameras", "non-empty list"),
    (lambda m: m["cameras"].append("cam3"), "cameras[2]", "mapping"),
    (lambda m: m["cameras"][0].update(lens="wide"), "cameras[0].lens", "one of"),
    (lambda m: m["cameras"][0].pop("name"), "cameras[0].name", "name"),
    (lambda m: m["cameras"][1].update(name="cam1"), "cameras[1].name", "not used"),
    (lambda m: m["cameras"][0].update(images="cam1/%06d.png"), "cameras[0]", "exactly one"),
    (lambda m: m["cameras"][0].pop("video"), "cameras[0]", "exactly one"),
    (lambda m: m["cameras"][1].update(images="cam2/frame.png"), "cameras[1].images", "integer field"),
    (lambda m: m["cameras"][1].update(images="cam2/%06d_%d.png"), "cameras[1].images", "integer field"),
    (lambda m: m["cameras"][0].update(start_number=1), "cameras[0].start_number", "only with images"),
    (lambda m: m["cameras"][1].update(start_number=-1), "cameras[1].start_number", ">= 0"),
    (lambda m: m["cameras"][0].update(video=""), "cameras[0].video", "video"),
    (lambda m: m["cameras"][0].update(video=3), "cameras[0].video", "video"),
    (lambda m: m.update(frames=2.5), "frames", "integer"),
    (lambda m: m.update(size=[64]), "size", "[width, height]"),
    (lambda m: m.update(size=[64, "48"]), "size", "[width, height]"),
    (lambda m: m.update(source="studio"), "source", "synthetic, real"),
    (lambda m: m.update(info=["x"]), "info", "mapping"),
    (lambda m: m.update(allow_outside="yes"), "allow_outside", "true or false"),
    (lambda m: m.update(body={"dims": {"torso_len": -1}}), "body.dims.torso_len", "positive"),
    (lambda m: m.update(body={"dims": {"nose_len": 0.1}}), "body.dims.nose_len", "BodyDims field"),
    (lambda m: m.update(body={"preset": "giant"}), "body.preset", "preset"),
    (lambda m: m.update(body={"shape": "round"}), "body.shape", "one of"),
])
def test_manifest_errors_name_the_key(rec_dir, edit, field, expect):
    p = edit_manifest(rec_dir, edit)
    with pytest.raises(RecordingError) as ei:
        Recording.open(rec_dir)
    e = ei.value
    assert e.source == str(p)
    assert e.field == field, str(e)
    assert expect in e.expected, str(e)


@pytest.mark.parametrize("edit, field", [
    (lambda m: m.update(calibration="nope.toml"), "calibration"),
    (lambda m: m["cameras"][0].update(video="nope.mp4"), "cameras[0].video"),
    (lambda m: m["cameras"][1].update(images="nope/%06d.png"), "cameras[1].images"),
    (lambda m: m["cameras"][1].update(background="nope.png"), "cameras[1].background"),
    (lambda m: m["cameras"][1].update(timestamps="nope.txt"), "cameras[1].timestamps"),
    (lambda m: m.update(ground_truth="nope.jsonl"), "ground_truth"),
    (lambda m: m["cameras"][1].update(name="cam9"), "cameras[1].name"),
])
def test_missing_files_and_cameras(rec_dir, edit, field):
    edit_manifest(rec_dir, edit)
    with pytest.raises(RecordingError) as ei:
        Recording.open(rec_dir)
    assert ei.value.field == field
    assert "exist" in ei.value.expected or "calibration.toml" in ei.value.expected


def test_missing_manifest_and_bad_yaml(tmp_path, rec_dir):
    with pytest.raises(RecordingError) as ei:
        Recording.open(tmp_path / "empty")
    assert ei.value.field == "(file)"
    (rec_dir / MANIFEST_NAME).write_text("fps: [25\n")
    with pytest.raises(RecordingError) as ei:
        Recording.open(rec_dir)
    assert ei.value.field == "(syntax)"
    (rec_dir / MANIFEST_NAME).write_text("- 1\n- 2\n")
    with pytest.raises(RecordingError) as ei:
        Recording.open(rec_dir)
    assert ei.value.field == "(top level)"


def test_hostile_yaml_is_rejected_without_side_effects(rec_dir, tmp_path):
    marker = tmp_path / "pwned"
    (rec_dir / MANIFEST_NAME).write_text(
        f"fps: !!python/object/apply:os.system ['touch {marker}']\ncalibration: calibration.toml\n")
    with pytest.raises(RecordingError) as ei:
        Recording.open(rec_dir)
    assert ei.value.field == "(syntax)"
    assert not marker.exists()


def test_paths_escaping_the_folder(tmp_path, caplog):
    root = make_recording(tmp_path / "rec")
    outside = tmp_path / "shared_calibration.toml"
    save_calibration(_cams(), outside)
    edit_manifest(root, lambda m: m.update(calibration="../shared_calibration.toml"))
    with pytest.raises(RecordingError) as ei:
        Recording.open(root)
    assert ei.value.field == "calibration" and "allow_outside" in ei.value.expected
    # sneaky: a path that goes down and back up past the root
    edit_manifest(root, lambda m: m.update(calibration="cam2/../../shared_calibration.toml"))
    with pytest.raises(RecordingError):
        Recording.open(root)
    # allowed when the manifest says so
    edit_manifest(root, lambda m: m.update(allow_outside=True))
    assert Recording.open(root).calibration_path == outside
    # going down and up inside the folder is fine
    edit_manifest(root, lambda m: m.update(calibration="cam2/../calibration.toml", allow_outside=False))
    assert Recording.open(root).calibration_path == root / "calibration.toml"
    # absolute paths are accepted and logged
    edit_manifest(root, lambda m: m.update(calibration=str(outside)))
    with caplog.at_level(logging.INFO, logger="trackerd.formats.recording"):
        assert Recording.open(root).calibration_path == outside
    assert "absolute" in caplog.text


def test_frame_size_must_match_the_calibration(tmp_path):
    root = make_recording(tmp_path / "r")
    cams = _cams()
    cams[1] = Camera.looking_at("cam2", [0, 3, 2], [0, 0, 1], 100, 100)   # another aspect ratio
    save_calibration(cams, root / "calibration.toml")
    with pytest.raises(CalibrationError) as ei:
        Recording.open(root)
    assert "cam2" in str(ei.value)
    # a uniform rescale is reconciled by scaling the camera
    cams[1] = Camera.looking_at("cam2", [0, 3, 2], [0, 0, 1], 2 * W, 2 * H)
    save_calibration(cams, root / "calibration.toml")
    rec = Recording.open(root)
    assert rec.cameras[1].size == (W, H)
    # without media checks the calibration is taken as is
    assert Recording.open(root, check_media=False).cameras[1].size == (2 * W, 2 * H)


def test_undecodable_video(tmp_path):
    root = make_recording(tmp_path / "r")
    (root / "cam1.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(RecordingError) as ei:
        Recording.open(root)
    assert ei.value.field == "cameras[0].video" and "decode" in ei.value.expected


def test_image_sequences_starting_at_one(tmp_path):
    root = make_recording(tmp_path / "r")
    for k in reversed(range(N)):
        (root / "cam2" / f"{k:06d}.png").rename(root / "cam2" / f"{k + 1:06d}.png")
    rec = Recording.open(root)
    assert rec.entries[1].start_number == 1
    assert len(list(rec.iter_frames())) == N
    edit_manifest(root, lambda m: m["cameras"][1].update(start_number=3))
    assert len(list(Recording.open(root).iter_frames())) == N - 2


def test_timestamps_file(rec_dir):
    (rec_dir / "cam2_ts.txt").write_text("# capture times\n0.0\n0.04\n\n0.08  # third\n")
    edit_manifest(rec_dir, lambda m: m["cameras"][1].update(timestamps="cam2_ts.txt"))
    rec = Recording.open(rec_dir)
    np.testing.assert_allclose(rec.timestamps("cam2"), [0.0, 0.04, 0.08])
    assert rec.timestamps("cam1") is None
    (rec_dir / "cam2_ts.txt").write_text("0.0\n0.04\n0.02\n")
    with pytest.raises(RecordingError) as ei:
        Recording.open(rec_dir).timestamps(1)
    assert ei.value.field == "line 3"


def test_body_from_the_manifest(tmp_path):
    root = make_recording(tmp_path / "r", manifest_extra={"body": {"preset": "medium", "height": 1.6}})
    assert Recording.open(root).body().model_height() == pytest.approx(1.6)
    dims = {k: v for k, v in BodyDims().to_dict().items() if k not in ("name", "height")}
    dims["torso_len"] = 0.5
    edit_manifest(root, lambda m: m.update(body={"preset": "custom", "dims": dims}))
    b = Recording.open(root).body()
    assert b.torso_len == 0.5 and b.name == "custom"
    assert b.height == pytest.approx(BodyDims().model_height() + 0.05)


def test_write_manifest_validates_and_round_trips(tmp_path):
    root = make_recording(tmp_path / "r")
    m = yaml.safe_load((root / MANIFEST_NAME).read_text())
    m["info"] = {"note": "hand-made", "credit": "CMU"}
    m["frames"] = N
    p = write_manifest(root, m)
    assert p == root / MANIFEST_NAME
    assert Recording.open(root).info["note"] == "hand-made"
    bad = dict(m, fps=-1)
    with pytest.raises(RecordingError):
        write_manifest(root, bad)
    assert Recording.open(root).fps == 25.0   # the old manifest was not touched
    with pytest.raises(RecordingError):
        validate_manifest(None, p)


def test_errors_are_input_errors(rec_dir):
    edit_manifest(rec_dir, lambda m: m.update(fps=-3))
    with pytest.raises(InputError) as ei:
        Recording.open(rec_dir)
    assert "manifest.yaml" in str(ei.value) and "fps" in str(ei.value)
