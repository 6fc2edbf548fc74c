"""Calibration from board images (trackerd.calibrate, ``trackerd calib intrinsics | extrinsics | check``):
boards rendered or projected through known cameras are recovered within tolerance; the Pose2Sim demo's
checkerboard images against its Qualisys calibration (network); bad input names file, field and what
was expected."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from trackerd import cli
from trackerd.calibrate.boards import detect_board, parse_board
from trackerd.calibrate.extrinsics import calibrate_extrinsics, rotation_angle_deg
from trackerd.calibrate.intrinsics import calibrate_intrinsics
from trackerd.calibrate.report import reprojection
from trackerd.calibrate.synthetic import (BoardPose, board_poses_for_camera, board_poses_for_rig, board_session,
                                          project_board, render_board, rig_around)
from trackerd.calibrate.views import select_views
from trackerd.errors import CalibrationError, InputError
from trackerd.formats.calibration import load_calibration, save_calibration
from trackerd.model.camera import Camera, rodrigues

from pose2sim_data import pose2sim_member_folder

def pose_errors(truth: Camera, got: Camera) -> tuple[float, float]:
    """(camera centre error in mm, orientation error in degrees) in the world frame."""
    return 1000 * float(np.linalg.norm(truth.center - got.center)), rotation_angle_deg(truth.R @ got.R.T)


# ============================================================================ board specifications
@pytest.mark.parametrize("spec, expected", [
    ("chessboard:4x7:0.06", "checkerboard:COLSxROWS:SQUARE"),
    ("checkerboard:4x7", "3 fields"),
    ("checkerboard:4by7:0.06", "COLSxROWS as two whole numbers"),
    ("checkerboard:1x7:0.06", "2..100 inner corners"),
    ("checkerboard:4x7:60", "metres, not millimetres"),
    ("charuco:5x7:0.04:0.05:4X4_50", "a marker size below the square size"),
    ("charuco:5x7:0.04:0.03:9X9_50", "an ArUco dictionary"),
])
def test_board_spec_errors_name_the_option(spec, expected):
    with pytest.raises(InputError) as e:
        parse_board(spec)
    assert e.value.field == "--board" and expected in e.value.expected


def test_board_spec_parses():
    b = parse_board("checkerboard:4x7:0.060")
    assert (b.kind, b.corner_grid, b.n_corners, b.square) == ("checkerboard", (4, 7), 28, 0.06)
    assert b.orientation_unique
    c = parse_board("charuco:5x7:0.04:0.03:DICT_4X4_50")
    assert (c.kind, c.corner_grid, c.dictionary) == ("charuco", (4, 6), "4X4_50")
    assert not parse_board("checkerboard:4x6:0.05").orientation_unique


# ============================================================================ detection on rendered boards
@pytest.mark.parametrize("spec", ["checkerboard:7x6:0.05", "charuco:6x5:0.06:0.045:4X4_50"])
def test_detected_corners_are_the_true_ones_in_board_order(spec):
    """Rendered through a distorting camera, upright and upside down: the corners found are the true
    projections, in the board's own order (corner ids agree whatever the board's roll)."""
    board = parse_board(spec)
    cam = Camera.looking_at("c", [0, -1.2, 1.0], [0, 0, 1.0], 640, 480, fov_x_deg=60, dist=[-0.15, 0.05, 0, 0, 0])
    rng = np.random.default_rng(4)
    for pose in board_poses_for_camera(cam, board, 2, rng):
        for roll in (0.0, np.pi):
            mid = pose.centre(board)
            Rz = rodrigues(pose.R[:, 2] * roll)
            p = BoardPose(Rz @ pose.R, Rz @ (pose.t - mid) + mid)
            d = detect_board(render_board(cam, board, p, rng=rng), board)
            assert d is not None
            truth = cam.project(board.object_points[d.ids] @ p.R.T + p.t)
            assert np.abs(d.corners - truth).max() < 0.5
            assert len(d) >= board.min_corners


def test_no_board_no_detection():
    board = parse_board("checkerboard:7x6:0.05")
    img = np.random.default_rng(0).integers(90, 140, (240, 320), dtype=np.uint8)
    assert detect_board(img, board) is None
    with pytest.raises(InputError, match="8-bit"):
        detect_board(img.astype(np.float32), board, source="x.png")


# ============================================================================ intrinsics
@pytest.mark.parametrize("spec, partial", [("checkerboard:7x6:0.05", 0.0), ("charuco:7x5:0.06:0.045:4X4_50", 0.3)])
def test_intrinsics_from_rendered_views(spec, partial):
    """Boards rendered through a known camera (distortion, blur, noise; ChArUco partly out of the image)
    give back the focal lengths within 0.5 %, the principal point within 3 px and the distortion."""
    board = parse_board(spec)
    rng = np.random.default_rng(11)
    cam = Camera.looking_at("c0", [0, -3, 1.5], [0, 0, 1], 640, 480, fov_x_deg=70, dist=[-0.2, 0.08, 0.001, -0.0005, 0])
    cam.K[0, 2] += 7
    cam.K[1, 2] -= 5
    poses = board_poses_for_camera(cam, board, 12, rng, partial=partial)
    dets = [detect_board(render_board(cam, board, p, rng=rng), board, key=str(k)) for k, p in enumerate(poses)]
    dets = [d for d in dets if d is not None]
    assert len(dets) >= 10
    r = calibrate_intrinsics("c0", board, dets, cam.size)
    assert r.rms < 0.2
    assert abs(r.camera.K[0, 0] / cam.K[0, 0] - 1) < 0.005 and abs(r.camera.K[1, 1] / cam.K[1, 1] - 1) < 0.005
    assert np.abs(r.camera.K[:2, 2] - cam.K[:2, 2]).max() < 3.0
    assert abs(r.camera.dist[0] - cam.dist[0]) < 0.01 and abs(r.camera.dist[1] - cam.dist[1]) < 0.03
    if partial:
        assert any(len(d) < board.n_corners for d in r.views_used)


def test_intrinsics_drop_a_bad_view():
    """A view whose corners are wrong (a mis-detection) is dropped and named; the others give the camera."""
    board = parse_board("charuco:7x5:0.06:0.045:4X4_50")
    rng = np.random.default_rng(5)
    cam = Camera.looking_at("c0", [0, -3, 1.5], [0, 0, 1], 1280, 720, fov_x_deg=65, dist=[-0.1, 0.02, 0, 0, 0])
    dets = [project_board(cam, board, p, rng=rng, noise_px=0.1, key=str(k))
            for k, p in enumerate(board_poses_for_camera(cam, board, 12, rng))]
    bad = dets[3]
    bad.corners = bad.corners + rng.normal(0, 4.0, bad.corners.shape)
    r = calibrate_intrinsics("c0", board, dets, cam.size)
    assert [v.key for v, _ in r.views_dropped] == ["3"]
    assert abs(r.camera.K[0, 0] / cam.K[0, 0] - 1) < 0.005


def test_intrinsics_too_few_views_names_the_camera():
    board = parse_board("checkerboard:7x6:0.05")
    cam = Camera.looking_at("c0", [0, -3, 1.5], [0, 0, 1], 640, 480)
    rng = np.random.default_rng(0)
    dets = [project_board(cam, board, p, key=str(k)) for k, p in enumerate(board_poses_for_camera(cam, board, 2, rng))]
    with pytest.raises(CalibrationError) as e:
        calibrate_intrinsics("c0", board, dets, cam.size)
    assert e.value.field == "camera 'c0'.views" and "at least 3 views" in e.value.expected


def test_view_selection_keeps_coverage_and_drops_blur_only_from_a_surplus():
    board = parse_board("charuco:7x5:0.06:0.045:4X4_50")
    rng = np.random.default_rng(2)
    cam = Camera.looking_at("c0", [0, -3, 1.5], [0, 0, 1], 640, 480)
    dets = [project_board(cam, board, p, key=str(k)) for k, p in enumerate(board_poses_for_camera(cam, board, 30, rng))]
    for i, d in enumerate(dets):
        d.sharpness = 1.0 if i % 10 else 0.1          # every tenth view blurred
    few, st = select_views(dets[:8], cam.size, 10)
    assert len(few) == 8 and st["blurred"] == 0
    chosen, st = select_views(dets, cam.size, 12)
    assert len(chosen) == 12 and st["blurred"] == 3 and all(d.sharpness == 1.0 for d in chosen)
    from trackerd.calibrate.views import coverage
    assert coverage(chosen, cam.size) >= 0.9 * coverage([d for d in dets if d.sharpness == 1.0], cam.size)


# ============================================================================ extrinsics: bundle adjustment
def test_bundle_adjustment_recovers_an_8_camera_rig():
    """8 cameras (distortion, their own principal points), a ChArUco board in 80 moments seen partly
    (corners outside an image are lost) with 0.1 px noise, one moment on the floor for the world frame.
    Intrinsics from close-ups of each camera start the adjustment, which refines them too: focal
    lengths within 0.5 %, camera centres within 3 mm and orientations within 0.15 degree of the truth
    (this seed: 1.8 mm and 0.085 degree; scripts/calib_synthetic.py gives the figures for others)."""
    rng = np.random.default_rng(1)
    board = parse_board("charuco:7x5:0.1:0.075:4X4_50")
    cams = rig_around(8, rng)
    session = board_session(cams, board, rng, moments=80, noise_px=0.1)
    assert sum(len(d) < board.n_corners for v in session.views.values() for d in v) > 40
    start = [calibrate_intrinsics(c.name, board, session.closeups[c.name], c.size).camera for c in cams]
    res = calibrate_extrinsics(start, board, session.views, origin="floor", floor_key=session.floor_key,
                               fix_intrinsics=False)
    for c, e in zip(cams, res.cameras):
        dc, dr = pose_errors(c, e)
        assert dc < 3.0 and dr < 0.15, (c.name, dc, dr)
        assert abs(e.K[0, 0] / c.K[0, 0] - 1) < 0.005 and abs(e.K[1, 1] / c.K[1, 1] - 1) < 0.005
        assert res.rms[c.name] < 0.2 < res.initial_rms[c.name] + 0.2
    assert len(res.edges) == 7 and not res.dropped_views


def test_first_camera_frame_and_a_wrong_view_dropped():
    """Without a floor board the world is the first camera's frame turned Z up (X = x, Y = z, Z = -y);
    a view whose corners were shifted 25 px (a board pose that does not fit) is dropped."""
    rng = np.random.default_rng(3)
    board = parse_board("charuco:7x5:0.1:0.075:4X4_50")
    cams = rig_around(4, rng)
    views = {c.name: [] for c in cams}
    for k, p in enumerate(board_poses_for_rig(cams, board, 40, rng)):
        for c in cams:
            d = project_board(c, board, p, rng=rng, noise_px=0.1, key=str(k))
            if d is not None:
                views[c.name].append(d)
    bad = views["cam2"][5]
    bad.corners = bad.corners + np.array([25.0, -10.0]) * np.linspace(0, 1, len(bad))[:, None]
    res = calibrate_extrinsics([replace(c, R=np.eye(3), t=np.zeros(3)) for c in cams], board, views,
                               fix_intrinsics=True)
    assert ("cam2", bad.key) in {(c, k) for c, k, _ in res.dropped_views}
    c0 = res.cameras[0]
    assert np.allclose(c0.center, 0, atol=1e-9)
    assert np.allclose(c0.R, np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), atol=1e-9)
    # relative poses: camera i in camera 0's frame
    for c, e in zip(cams, res.cameras):
        Rt, Re = c.R @ cams[0].R.T, e.R @ c0.R.T
        Ct, Ce = cams[0].R @ (c.center - cams[0].center), c0.R @ (e.center - c0.center)
        assert 1000 * np.linalg.norm(Ct - Ce) < 2.0 and rotation_angle_deg(Rt @ Re.T) < 0.1


def test_extrinsics_errors():
    rng = np.random.default_rng(0)
    cams = rig_around(2, rng)
    amb = parse_board("checkerboard:6x6:0.1")
    with pytest.raises(CalibrationError) as e:
        calibrate_extrinsics(cams, amb, {})
    assert e.value.field == "--board" and "one ordering" in e.value.expected
    board = parse_board("charuco:7x5:0.1:0.075:4X4_50")
    views = {cams[0].name: [project_board(cams[0], board, p, key="0")
                            for p in board_poses_for_camera(cams[0], board, 1, rng)], cams[1].name: []}
    with pytest.raises(CalibrationError) as e:
        calibrate_extrinsics(cams, board, views)
    assert e.value.field == "camera 'cam1'.views"
    with pytest.raises(CalibrationError) as e:
        calibrate_extrinsics(cams, board, views, origin="floor")
    assert e.value.field == "--floor-view"


# ============================================================================ the commands, end to end
@pytest.fixture(scope="module")
def rendered_rig(tmp_path_factory):
    """4 cameras (480 x 360), a checkerboard (7 x 6 inner corners, 10 cm) in 20 moments, rendered to one
    folder of PNGs per camera (image k of every folder = moment k); the true calibration (truth.toml) and
    its intrinsics alone (intrinsics.toml, as ``calib intrinsics`` writes them); a recording manifest
    over the images; the detections."""
    root = tmp_path_factory.mktemp("rig")
    rng = np.random.default_rng(7)
    board = parse_board("checkerboard:7x6:0.1")
    cams = rig_around(4, rng, size=(480, 360), radius=2.2)
    poses = board_poses_for_rig(cams, board, 20, rng, spread=(0.5, 0.5, 0.3))
    views = {}
    for c in cams:
        (root / c.name).mkdir()
        views[c.name] = []
        for k, p in enumerate(poses):
            img = render_board(c, board, p, rng=rng)
            cv2.imwrite(str(root / c.name / f"img{k}.png"), img)
            d = detect_board(img, board, key=str(k))
            if d is not None:
                views[c.name].append(d)
    save_calibration(cams, root / "truth.toml")
    save_calibration([replace(c, R=np.eye(3), t=np.zeros(3)) for c in cams], root / "intrinsics.toml")
    (root / "manifest.yaml").write_text(yaml.safe_dump({
        "fps": 25.0, "calibration": "truth.toml", "source": "synthetic",
        "cameras": [{"name": c.name, "images": f"{c.name}/img%d.png"} for c in cams]}))
    return root, cams, board, views


def _sources(root: Path, cams) -> list[str]:
    return [f"{c.name}={root / c.name}" for c in cams]


def test_cli_extrinsics_then_check(rendered_rig, tmp_path, capsys):
    """``calib extrinsics`` from the cameras' intrinsics recovers the rendered rig within 3 mm and 0.1
    degree; ``calib check`` on the recording finds the true calibration fitting and a camera moved by
    3 cm not."""
    root, cams, board, views = rendered_rig
    out = tmp_path / "rig.toml"
    rep = tmp_path / "rep.json"
    rc = cli.main(["calib", "extrinsics", "--board", board.spec, "--intrinsics", str(root / "intrinsics.toml"),
                   "--out", str(out), "--report", str(rep), "--figures", str(tmp_path / "figs"), *_sources(root, cams)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "camera graph" in text and "adjusted" in text and f"wrote {out}" in text
    got = {c.name: c for c in load_calibration(out)}
    c0 = got["cam0"]
    for c in cams:
        e = got[c.name]
        Rt, Re = c.R @ cams[0].R.T, e.R @ c0.R.T
        Ct, Ce = cams[0].R @ (c.center - cams[0].center), c0.R @ (e.center - c0.center)
        assert 1000 * np.linalg.norm(Ct - Ce) < 3.0 and rotation_angle_deg(Rt @ Re.T) < 0.1, c.name
        assert np.allclose(e.K, c.K) and np.allclose(e.dist, c.dist)
    report = json.loads(rep.read_text())
    assert [c["name"] for c in report["cameras"]] == [c.name for c in cams]
    assert all(c["rms_px"] < 0.3 and c["shared_views"] > 0 for c in report["cameras"])
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == [f"reprojection_{c.name}.png" for c in cams]
    assert cli.main(["calib", "check", str(root / "truth.toml"), str(root), "--board", board.spec, "--step", "2",
                     "--report", str(tmp_path / "t.json")]) == 0
    assert "reprojection error of" in capsys.readouterr().out
    good = {c["name"]: c["rms_px"] for c in json.loads((tmp_path / "t.json").read_text())["cameras"]}
    moved = [replace(c, t=c.t + np.array([0.03, 0, 0])) if c.name == "cam2" else c for c in cams]
    bad = {f.name: f.rms for f in reprojection(moved, board, views)}
    assert max(good.values()) < 0.3 and bad["cam2"] > 5 * good["cam2"] > 0


def test_cli_intrinsics_writes_a_calibration_trackerd_reads(rendered_rig, tmp_path, capsys):
    root, cams, board, _ = rendered_rig
    out = tmp_path / "intr.toml"
    assert cli.main(["calib", "intrinsics", "--board", board.spec, "--out", str(out), *_sources(root, cams[1:2])]) == 0
    text = capsys.readouterr().out
    assert "camera cam1: 480x360, board in" in text and "coverage" in text and "RMS" in text
    (e,) = load_calibration(out)
    c = cams[1]
    assert e.name == c.name and e.size == c.size and np.allclose(e.R, np.eye(3)) and np.allclose(e.t, 0)
    assert abs(e.K[0, 0] / c.K[0, 0] - 1) < 0.01 and np.abs(e.K[:2, 2] - c.K[:2, 2]).max() < 4.0
    meta = out.read_text()
    assert "adjusted = true" in meta and "error = 0.0\n" not in meta


def test_cli_intrinsics_from_a_video(tmp_path, capsys):
    """A video source: every ``--step``-th frame is examined, views are named by their frame number."""
    board = parse_board("checkerboard:7x6:0.05")
    rng = np.random.default_rng(8)
    cam = Camera.looking_at("v", [0, -3, 1.5], [0, 0, 1], 480, 360, fov_x_deg=65, dist=[-0.1, 0.02, 0, 0, 0])
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, cam.size)
    assert w.isOpened()
    for p in board_poses_for_camera(cam, board, 16, rng):
        w.write(cv2.cvtColor(render_board(cam, board, p, rng=rng), cv2.COLOR_GRAY2BGR))
    w.release()
    out = tmp_path / "v.toml"
    rep = tmp_path / "v.json"
    assert cli.main(["calib", "intrinsics", "--board", board.spec, "--out", str(out), "--step", "2", "--report",
                     str(rep), f"v={path}"]) == 0
    assert "board in 8 of 8 views" in capsys.readouterr().out
    (e,) = load_calibration(out)
    assert abs(e.K[0, 0] / cam.K[0, 0] - 1) < 0.01 and np.abs(e.K[:2, 2] - cam.K[:2, 2]).max() < 5.0
    assert json.loads(rep.read_text())["cameras"][0]["worst_view"].startswith(f"{path}#")


def test_cli_errors_name_file_field_expectation(rendered_rig, tmp_path, capsys):
    root, cams, board, _ = rendered_rig
    out = tmp_path / "x.toml"
    assert cli.main(["calib", "intrinsics", "--board", "checkerboard:7x6", "--out", str(out), f"a={root}"]) == 78
    assert "--board: expected 3 fields" in capsys.readouterr().err
    assert cli.main(["calib", "intrinsics", "--board", board.spec, "--out", str(out), "cam0"]) == 78
    assert "expected NAME=PATH" in capsys.readouterr().err
    assert cli.main(["calib", "intrinsics", "--board", board.spec, "--out", str(out), f"cam0={tmp_path / 'nope'}"]) == 78
    assert "nope: cam0: expected an existing folder of images or video file" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli.main(["calib", "intrinsics", "--board", board.spec, "--out", str(out), f"cam0={tmp_path / 'empty'}"]) == 78
    assert "empty: images: expected image files" in capsys.readouterr().err
    assert cli.main(["calib", "intrinsics", "--board", board.spec, "--out", str(out), "--step", "0",
                     *_sources(root, cams[:1])]) == 78
    assert "--step: expected a whole number >= 1, got 0" in capsys.readouterr().err
    save_calibration(cams[:1], tmp_path / "one.toml")
    assert cli.main(["calib", "extrinsics", "--board", board.spec, "--intrinsics", str(tmp_path / "one.toml"),
                     "--out", str(out), *_sources(root, cams[:2])]) == 78
    err = capsys.readouterr().err
    assert "one.toml: camera 'cam1': expected a camera of the intrinsics file" in err
    assert not out.exists()


# ============================================================================ real images: the Pose2Sim demo
P2S_INTRINSICS = "Pose2Sim/Demo_SinglePerson/calibration/"


@pytest.mark.network
@pytest.mark.parametrize("fix_pp", [False, True])
def test_pose2sim_checkerboard_intrinsics_match_qualisys(fix_pp, tmp_path, capsys):
    """The demo's checkerboard images (4 x 7 corners, 60 mm, 1088 x 1920 portrait) against the
    recording's Qualisys calibration: focal lengths within 1.5 %, principal points within 50 px with it
    free and within 40 px kept at the image centre (the views cover under half of each image)."""
    root = pose2sim_member_folder(P2S_INTRINSICS)
    ref = {c.name: c for c in load_calibration(root / "Calib.qca.txt")}
    out = tmp_path / "intr.toml"
    args = ["calib", "intrinsics", "--board", "checkerboard:4x7:0.060", "--out", str(out)]
    args += ["--fix-principal-point"] if fix_pp else []
    args += [f"cam0{i}={root / 'intrinsics' / f'int_cam0{i}_img'}" for i in range(1, 5)]
    assert cli.main(args) == 0
    got = load_calibration(out)
    assert [c.name for c in got] == ["cam01", "cam02", "cam03", "cam04"]
    for c in got:
        q = ref[c.name]
        assert c.size == q.size == (1088, 1920)
        assert abs(c.K[0, 0] / q.K[0, 0] - 1) < 0.015 and abs(c.K[1, 1] / q.K[1, 1] - 1) < 0.015, c.name
        assert np.abs(c.K[:2, 2] - q.K[:2, 2]).max() < (40.0 if fix_pp else 50.0), c.name
