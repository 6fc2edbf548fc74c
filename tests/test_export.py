"""Exporters: strict poses.jsonl reader, TRC / C3D / BVH / CSV written and read back, the CLI command."""
from __future__ import annotations

import importlib.util
import itertools
import json
import logging
import math
import warnings

import numpy as np
import pytest

from trackerd.model.body import DOF_INDEX, DOF_LOWER, DOF_UPPER, JOINTS, NDOF, forward_kinematics, get_body, neutral_pose
from trackerd.sim.bvh import load_bvh
from trackerd.cli import EXIT_INPUT, main
from trackerd.errors import InputError
from trackerd.outputs.export import (OPENSIM_MARKERS, ZUP_TO_YUP, bvh_frame_channels, bvh_skeleton, euler_from_matrix,
                             export_poses, marker_names, matrix_from_euler, read_c3d, read_csv, read_poses, read_trc,
                             write_bvh, yup_to_zup, zup_to_yup)
from trackerd.records import PoseEstimate


def random_states(rng, n: int) -> np.ndarray:
    """States uniformly within the joint limits, the root within a few metres of the origin."""
    s = rng.uniform(DOF_LOWER, DOF_UPPER, size=(n, NDOF))
    s[:, 0:2] = rng.uniform(-3.0, 3.0, size=(n, 2))
    s[:, 2] = rng.uniform(0.6, 1.3, size=n)
    return s


def write_poses(path, states, body_name="medium", frames=None, first_extra=None, tracking="tracking"):
    """A poses.jsonl as the tracker writes it (PoseEstimate.to_record, one line per frame)."""
    body = get_body(body_name)
    J = forward_kinematics(states, body).joints
    frames = list(range(len(states))) if frames is None else list(frames)
    with open(path, "w") as f:
        for k, (fr, s) in enumerate(zip(frames, states)):
            est = PoseEstimate(frame=fr, state=s, joints=J[k], fitness=0.1 + 0.01 * k, camera_fitness=[0.1, 0.2],
                               camera_overlap=[0.8, float("nan")], tracking_state=tracking, body=body_name,
                               iterations=10, particles=300, timings={"pso": 12.5})
            rec = est.to_record()
            if k == 0 and first_extra:
                rec.update(first_extra)
            f.write(json.dumps(rec) + "\n")
    return path


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


# ----------------------------------------------------------------------------- reader
def test_read_poses_values(tmp_path, rng):
    states = random_states(rng, 5)
    p = write_poses(tmp_path / "poses.jsonl", states)
    pf = read_poses(p)
    assert len(pf) == 5 and not pf.truncated_last_line and pf.fps is None and pf.body == "medium"
    np.testing.assert_allclose(pf.states, states, atol=1e-6)
    np.testing.assert_allclose(pf.joints, forward_kinematics(states, get_body("medium")).joints, atol=1e-6)
    assert list(pf.frames) == [0, 1, 2, 3, 4]
    assert pf[0].camera_overlap[0] == 0.8 and math.isnan(pf[0].camera_overlap[1])   # null -> NaN
    assert pf[1].timings == {"pso": 12.5} and pf[1].particles == 300


def test_truncated_last_line_is_skipped_with_warning(tmp_path, rng, caplog):
    p = write_poses(tmp_path / "poses.jsonl", random_states(rng, 4))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) - 40])      # cut inside the last record, as a killed writer leaves it
    with caplog.at_level(logging.WARNING, logger="trackerd.outputs.export"):
        pf = read_poses(p)
    assert len(pf) == 3 and pf.truncated_last_line
    assert any("line 4 is truncated" in r.getMessage() for r in caplog.records)


def test_complete_last_line_without_newline_is_kept(tmp_path, rng):
    p = write_poses(tmp_path / "poses.jsonl", random_states(rng, 3))
    p.write_bytes(p.read_bytes().rstrip(b"\n"))
    pf = read_poses(p)
    assert len(pf) == 3 and not pf.truncated_last_line


def _lines(tmp_path, rng, n=3):
    p = write_poses(tmp_path / "poses.jsonl", random_states(rng, n))
    return p, [json.loads(x) for x in p.read_text().splitlines()]


def _mutate(rec, how):
    if how == "missing_joint":
        del rec["joints"]["l_knee"]
    elif how == "unknown_joint":
        rec["joints"]["tail"] = [0, 0, 0]
    elif how == "short_state":
        rec["state"] = rec["state"][:25]
    elif how == "string_in_state":
        rec["state"][3] = "0.5"
    elif how == "joint_two_values":
        rec["joints"]["head_top"] = [0.0, 1.0]
    elif how == "frame_float":
        rec["frame"] = 1.5
    elif how == "no_state":
        del rec["state"]
    elif how == "bad_tracking_state":
        rec["tracking_state"] = 3
    elif how == "bad_fps":
        rec["fps"] = -25
    elif how == "bad_timings":
        rec["timings"] = [1, 2]
    return rec


@pytest.mark.parametrize("how,field", [
    ("missing_joint", "joints"), ("unknown_joint", "joints"), ("short_state", "state"),
    ("string_in_state", "state[3]"), ("joint_two_values", "joints.head"), ("frame_float", "frame"),
    ("no_state", "state"), ("bad_tracking_state", "tracking_state"), ("bad_fps", "fps"), ("bad_timings", "timings"),
])
def test_bad_record_names_file_line_and_field(tmp_path, rng, how, field):
    p, recs = _lines(tmp_path, rng)
    recs[1] = _mutate(recs[1], how)
    p.write_text("".join(json.dumps(r) + "\n" for r in recs))
    with pytest.raises(InputError) as ei:
        read_poses(p)
    msg = str(ei.value)
    assert str(p) in msg and "line 2" in msg and field in msg


def test_bad_json_in_the_middle_is_an_error(tmp_path, rng):
    p, recs = _lines(tmp_path, rng, 4)
    text = p.read_text().splitlines()
    text[2] = text[2][:50]                      # cut line 3 of 4: not the last line -> corruption
    p.write_text("\n".join(text) + "\n")
    with pytest.raises(InputError, match="line 3: expected one JSON object per line"):
        read_poses(p)


def test_cut_last_line_with_newline_is_an_error(tmp_path, rng):
    p, recs = _lines(tmp_path, rng, 3)
    text = p.read_text().splitlines()
    p.write_text("\n".join(text[:2] + [text[2][:30]]) + "\n")   # terminated but broken: not a killed writer
    with pytest.raises(InputError, match="line 3"):
        read_poses(p)


def test_frames_must_increase(tmp_path, rng):
    p = write_poses(tmp_path / "poses.jsonl", random_states(rng, 3), frames=[0, 5, 5])
    with pytest.raises(InputError, match="line 3: frame: expected a frame index greater than the previous"):
        read_poses(p)


def test_empty_and_missing_files(tmp_path):
    (tmp_path / "e.jsonl").write_text("\n\n")
    with pytest.raises(InputError, match="at least one pose record"):
        read_poses(tmp_path / "e.jsonl")
    with pytest.raises(InputError, match="an existing poses.jsonl"):
        read_poses(tmp_path / "missing.jsonl")
    (tmp_path / "a.jsonl").write_text("[1, 2]\n")
    with pytest.raises(InputError, match="line 1: expected a JSON object"):
        read_poses(tmp_path / "a.jsonl")


# ----------------------------------------------------------------------------- axes
def test_zup_to_yup_is_a_rotation_matching_pose2sim():
    P = ZUP_TO_YUP
    np.testing.assert_allclose(P @ P.T, np.eye(3))
    assert np.linalg.det(P) == pytest.approx(1.0)
    # Pose2Sim's zup2yup reorders columns (x, y, z) -> (y, z, x)
    p = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(zup_to_yup(p), [2.0, 3.0, 1.0])
    np.testing.assert_array_equal(yup_to_zup(zup_to_yup(p)), p)


# ----------------------------------------------------------------------------- TRC
def test_trc_round_trip(tmp_path, rng):
    states = random_states(rng, 7)
    frames = [10, 11, 12, 14, 15, 16, 20]       # gaps: times follow the frame numbers
    p = write_poses(tmp_path / "poses.jsonl", states, frames=frames)
    out = tmp_path / "out.trc"
    s = export_poses(p, "trc", out, fps=60.0)
    assert s.frames == 7 and s.fps == 60.0
    lines = out.read_text().split("\n")
    assert lines[0] == "PathFileType\t4\t(X/Y/Z)\tout.trc"
    assert lines[1] == "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames"
    assert lines[2] == "60\t60\t7\t16\tm\t60\t11\t7"
    assert lines[3].startswith("Frame#\tTime\tpelvis\t\t\tlumbar\t\t\t")
    assert lines[4].startswith("\t\tX1\tY1\tZ1\tX2\tY2\tZ2")
    trc = read_trc(out)
    assert trc.markers == JOINTS and trc.units == "m" and trc.data_rate == 60.0
    np.testing.assert_array_equal(trc.frame_numbers, np.array(frames) + 1)
    np.testing.assert_allclose(trc.times, np.array(frames) / 60.0, atol=1e-6)
    J = forward_kinematics(states, get_body("medium")).joints
    np.testing.assert_allclose(yup_to_zup(trc.positions), J, atol=2e-6)


def test_trc_is_y_up(tmp_path):
    body = get_body("medium")
    s = neutral_pose(body, x=1.0, y=2.0)[None]
    p = write_poses(tmp_path / "poses.jsonl", s)
    export_poses(p, "trc", tmp_path / "o.trc")
    pos = read_trc(tmp_path / "o.trc").positions[0]
    head, ankle = pos[JOINTS.index("head_top")], pos[JOINTS.index("l_ankle")]
    assert head[1] - ankle[1] == pytest.approx(body.model_height() - body.ankle_height, abs=1e-5)  # Y is up
    assert pos[0][2] == pytest.approx(1.0) and pos[0][0] == pytest.approx(2.0)      # world x -> Z, y -> X


def test_trc_missing_values_are_empty_cells(tmp_path, rng):
    p, recs = _lines(tmp_path, rng, 2)
    recs[1]["joints"]["head_top"] = [None, None, None]
    p.write_text("".join(json.dumps(r) + "\n" for r in recs))
    export_poses(p, "trc", tmp_path / "o.trc")
    last = (tmp_path / "o.trc").read_text().split("\n")[6].split("\t")
    i = 2 + 3 * JOINTS.index("head_top")
    assert last[i:i + 3] == ["", "", ""]
    assert np.isnan(read_trc(tmp_path / "o.trc").positions[1, JOINTS.index("head_top")]).all()


def test_trc_opensim_convention_names_pose2sims_markers(tmp_path, rng):
    """``--convention opensim``: the markers carry the names of Pose2Sim's OpenSim marker sets (HALPE_26,
    BODY_25B), in Pose2Sim's layout and axes; only the names differ from the default export."""
    p = write_poses(tmp_path / "poses.jsonl", random_states(rng, 3))
    export_poses(p, "trc", tmp_path / "a.trc")
    export_poses(p, "trc", tmp_path / "o.trc", convention="opensim")
    a, o = read_trc(tmp_path / "a.trc"), read_trc(tmp_path / "o.trc")
    assert o.markers == [OPENSIM_MARKERS[j] for j in JOINTS]
    halpe26 = {"Hip", "Neck", "Head", "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist", "LHip",
               "LKnee", "LAnkle", "RHip", "RKnee", "RAnkle"}
    assert set(o.markers) - halpe26 == {"lumbar"} and len(set(o.markers)) == 16
    np.testing.assert_array_equal(o.positions, a.positions)
    assert (tmp_path / "o.trc").read_text().split("\n")[3].startswith("Frame#\tTime\tHip\t\t\tlumbar\t\t\tNeck")
    with pytest.raises(InputError, match="--convention"):
        marker_names("vicon")


def _c3d_case(tmp_path, rng):
    states = random_states(rng, 6)
    frames = [5, 6, 7, 9, 10, 11]                 # frame 8 missing: an invalid frame in the C3D
    p = write_poses(tmp_path / "poses.jsonl", states, frames=frames)
    recs = [json.loads(x) for x in p.read_text().splitlines()]
    recs[2]["joints"]["l_wrist"] = [None, None, None]
    p.write_text("".join(json.dumps(r) + "\n" for r in recs))
    return p, read_poses(p).joints, frames


def test_c3d_reads_back_with_ezc3d(tmp_path, rng):
    pytest.importorskip("ezc3d")
    p, J, frames = _c3d_case(tmp_path, rng)
    s = export_poses(p, "c3d", tmp_path / "o.c3d", fps=120.0)
    assert s.frames == 7 and s.fps == 120.0
    c = read_c3d(tmp_path / "o.c3d")
    assert c.rate == 120.0 and c.units == "mm" and c.labels == JOINTS and c.first_frame == 6
    assert c.positions.shape == (7, 16, 3)
    idx = np.array(frames) - frames[0]
    np.testing.assert_allclose(c.positions[idx], J * 1000.0, atol=0.01)      # NaN where missing, in both
    assert np.all(c.residuals[3] == -1) and np.isnan(c.positions[3]).all()    # frame 8: not in poses.jsonl
    assert c.residuals[2, JOINTS.index("l_wrist")] == -1 and (c.residuals[0] == 0).all()


def test_c3d_reads_back_with_a_second_reader(tmp_path, rng):
    """The ``c3d`` package (pure Python, its own parser) reads what ezc3d wrote: frame numbers, rate,
    labels, coordinates within 0.01 mm, invalid points."""
    pytest.importorskip("ezc3d")
    c3d = pytest.importorskip("c3d")
    p, J, frames = _c3d_case(tmp_path, rng)
    export_poses(p, "c3d", tmp_path / "o.c3d", fps=60.0, convention="opensim")
    with open(tmp_path / "o.c3d", "rb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)           # "No analog data found in file."
        r = c3d.Reader(fh)
        assert r.point_rate == 60.0 and (r.first_frame, r.last_frame) == (6, 12)
        assert [x.strip() for x in r.point_labels] == marker_names("opensim")
        rows = {n: pts.copy() for n, pts, _ in r.read_frames()}
    assert sorted(rows) == list(range(6, 13))
    for k, fr in enumerate(frames):
        pts = rows[fr + 1]
        ok = np.isfinite(J[k, :, 0])
        np.testing.assert_allclose(pts[ok, :3], J[k, ok] * 1000.0, atol=0.01)
        assert np.all(pts[~ok, 3] < 0) and np.all(pts[ok, 3] >= 0)
    assert np.all(rows[9][:, 3] < 0)


def test_c3d_errors(tmp_path, rng):
    pytest.importorskip("ezc3d")
    with pytest.raises(InputError, match="an existing C3D file"):
        read_c3d(tmp_path / "none.c3d")
    (tmp_path / "bad.c3d").write_bytes(b"not a c3d file at all" * 10)
    with pytest.raises(InputError, match="a readable C3D file"):
        read_c3d(tmp_path / "bad.c3d")
    p = write_poses(tmp_path / "poses.jsonl", random_states(rng, 2))
    with pytest.raises(InputError, match="existing directory"):
        export_poses(p, "c3d", tmp_path / "nodir" / "o.c3d")


def test_fps_from_the_first_record_and_override(tmp_path, rng):
    p = write_poses(tmp_path / "poses.jsonl", random_states(rng, 3), first_extra={"fps": 50})
    assert read_poses(p).fps == 50.0
    export_poses(p, "trc", tmp_path / "a.trc")
    assert read_trc(tmp_path / "a.trc").data_rate == 50.0
    export_poses(p, "trc", tmp_path / "b.trc", fps=30.0)
    assert read_trc(tmp_path / "b.trc").data_rate == 30.0
    p2 = write_poses(tmp_path / "p2.jsonl", random_states(rng, 3))
    export_poses(p2, "trc", tmp_path / "c.trc")
    assert read_trc(tmp_path / "c.trc").data_rate == 25.0


# ----------------------------------------------------------------------------- Euler
@pytest.mark.parametrize("order", ["".join(o) for o in itertools.permutations("XYZ")])
def test_euler_decomposition_all_orders(order, rng):
    for _ in range(300):
        a = rng.uniform(-math.pi, math.pi, 3)
        R = matrix_from_euler(order, a)
        e = euler_from_matrix(R, order)
        np.testing.assert_allclose(matrix_from_euler(order, e), R, atol=1e-12)
        assert abs(e[1]) <= math.pi / 2 + 1e-12
        near = euler_from_matrix(R, order, ref=a + rng.normal(0, 0.05, 3))
        np.testing.assert_allclose(near, a, atol=1e-9)       # the branch nearest the reference
    for b in (math.pi / 2, -math.pi / 2):                     # gimbal lock
        R = matrix_from_euler(order, [0.3, b, -0.7])
        e = euler_from_matrix(R, order)
        np.testing.assert_allclose(matrix_from_euler(order, e), R, atol=1e-9)


# ----------------------------------------------------------------------------- BVH
@pytest.mark.parametrize("body_name", ["medium", "slim", "large"])
def test_bvh_fk_equals_model_fk(tmp_path, rng, body_name):
    """BVH written, parsed by trackerd.sim.bvh, its FK (Y up) equals trackerd's FK of the states (< 1 mm)."""
    body = get_body(body_name)
    states = random_states(rng, 40)
    p = write_poses(tmp_path / "poses.jsonl", states, body_name=body_name)
    s = export_poses(p, "bvh", tmp_path / "o.bvh", fps=30.0)
    assert s.body == body_name and s.frames == 40 and s.filled_frames == 0 and s.max_joint_error_m < 1e-5
    bvh = load_bvh(tmp_path / "o.bvh")
    assert bvh.n_frames == 40 and bvh.frame_time == pytest.approx(1 / 30.0, abs=1e-8)
    assert bvh.joints[0].name == "pelvis" and len(bvh.joints[0].channels) == 6
    idx = [bvh.index(n) for n in JOINTS]
    world = yup_to_zup(bvh.forward_kinematics()[:, idx])
    J = forward_kinematics(states, body).joints
    err = np.abs(world - J).max()
    assert err < 1e-3, err
    assert err < 1e-5        # in fact limited by the 6 decimals of the text


def test_bvh_channel_values_track_the_dofs(tmp_path):
    """With the declared orders the Euler channels reproduce the DOFs (degrees), e.g. knee = X."""
    body = get_body("medium")
    s = neutral_pose(body)
    s[DOF_INDEX["l_knee_flex"]] = 0.7
    s[DOF_INDEX["root_yaw"]] = 0.4
    sk = bvh_skeleton(body)
    ch = bvh_frame_channels(s, sk)
    col = {j.name: 3 + 3 * k for k, j in enumerate(sk)}
    assert sk[0].channels[3:] == ["Yrotation", "Xrotation", "Zrotation"]
    assert ch[col["pelvis"]] == pytest.approx(math.degrees(0.4))                   # yaw about Y (up)
    knee = [j for j in sk if j.name == "l_knee"][0]
    assert knee.channels[0] == "Xrotation"
    assert ch[col["l_knee"]] == pytest.approx(math.degrees(0.7))
    np.testing.assert_allclose(ch[col["l_knee"] + 1:col["l_knee"] + 3], 0.0, atol=1e-9)


def test_bvh_angles_stay_continuous(tmp_path):
    """An arm raised sideways past 90 degrees: no 180/360-degree jumps between frames."""
    body = get_body("medium")
    n = 60
    states = np.repeat(neutral_pose(body)[None], n, 0)
    states[:, DOF_INDEX["l_shoulder_abd"]] = np.linspace(0.0, 2.9, n)
    states[:, DOF_INDEX["l_shoulder_flex"]] = np.linspace(-0.5, 2.5, n)
    states[:, DOF_INDEX["root_yaw"]] = np.linspace(0, 6.0, n)      # full turn
    p = write_poses(tmp_path / "poses.jsonl", states)
    export_poses(p, "bvh", tmp_path / "o.bvh")
    m = load_bvh(tmp_path / "o.bvh").motion
    assert np.abs(np.diff(m[:, 3:], axis=0)).max() < 10.0


def test_bvh_gaps_hold_the_previous_pose(tmp_path, rng):
    states = random_states(rng, 3)
    p = write_poses(tmp_path / "poses.jsonl", states, frames=[4, 5, 8])
    s = export_poses(p, "bvh", tmp_path / "o.bvh")
    assert s.frames == 5 and s.filled_frames == 2
    bvh = load_bvh(tmp_path / "o.bvh")
    np.testing.assert_allclose(bvh.motion[2], bvh.motion[1])
    np.testing.assert_allclose(bvh.motion[3], bvh.motion[1])
    idx = [bvh.index(n) for n in JOINTS]
    world = yup_to_zup(bvh.forward_kinematics()[:, idx])
    np.testing.assert_allclose(world[4], forward_kinematics(states[2], get_body("medium")).joints, atol=1e-5)


def test_bvh_body_override_and_mismatch_warning(tmp_path, rng, caplog):
    states = random_states(rng, 3)
    p = write_poses(tmp_path / "poses.jsonl", states, body_name="medium")
    with caplog.at_level(logging.WARNING, logger="trackerd.outputs.export"):
        s = export_poses(p, "bvh", tmp_path / "o.bvh", body="large")
    assert s.body == "large" and s.max_joint_error_m > 5e-3
    assert any("does not reproduce the recorded joints" in r.getMessage() for r in caplog.records)
    bvh = load_bvh(tmp_path / "o.bvh")
    large = get_body("large")
    assert bvh.joints[bvh.index("l_knee")].offset[1] == pytest.approx(-large.upper_leg_len, abs=1e-6)


def test_bvh_rest_pose_is_y_up_facing_z(tmp_path):
    bvh_text_body = get_body("medium")
    s = neutral_pose(bvh_text_body)[None]
    p = write_poses(tmp_path / "poses.jsonl", s)
    export_poses(p, "bvh", tmp_path / "o.bvh")
    bvh = load_bvh(tmp_path / "o.bvh")
    rest = bvh.rest_positions()
    assert rest[bvh.index("head_top")][1] > rest[bvh.index("neck")][1] > rest[bvh.index("lumbar")][1] > 0  # +Y up
    assert rest[bvh.index("l_hip")][0] > 0 > rest[bvh.index("r_hip")][0]                           # left = +X
    assert rest[bvh.index("l_ankle_End")][2] > rest[bvh.index("l_ankle")][2]                        # toes to +Z


def test_bvh_unknown_body_preset(tmp_path, rng):
    p = write_poses(tmp_path / "poses.jsonl", random_states(rng, 2))
    with pytest.raises(InputError, match="body"):
        export_poses(p, "bvh", tmp_path / "o.bvh", body="giant")


# ----------------------------------------------------------------------------- CSV
def test_csv_round_trip(tmp_path, rng):
    states = random_states(rng, 6)
    p = write_poses(tmp_path / "poses.jsonl", states, frames=[0, 2, 3, 4, 7, 9])
    export_poses(p, "csv", tmp_path / "o.csv", fps=20.0)
    c = read_csv(tmp_path / "o.csv")
    pf = read_poses(p)
    np.testing.assert_array_equal(c.frames, pf.frames)
    np.testing.assert_allclose(c.times, pf.frames / 20.0, atol=1e-6)
    np.testing.assert_allclose(c.joints, pf.joints, atol=1e-6)          # Z up, as poses.jsonl
    np.testing.assert_allclose(c.states, pf.states, atol=1e-6)
    np.testing.assert_allclose(c.fitness, [e.fitness for e in pf], atol=1e-9)
    assert c.tracking_state == ["tracking"] * 6
    header = (tmp_path / "o.csv").read_text().split("\n")[0].split(",")
    assert header[:7] == ["frame", "time", "tracking_state", "fitness", "pelvis_x", "pelvis_y", "pelvis_z"]
    assert header[-1] == "r_knee_flex"


# ----------------------------------------------------------------------------- CLI
def test_cli_export_all_formats(tmp_path, rng, capsys):
    states = random_states(rng, 4)
    p = write_poses(tmp_path / "poses.jsonl", states, body_name="slim")
    assert main(["export", str(p), "--to", "bvh", str(tmp_path / "o.bvh"), "--fps", "50"]) == 0
    bvh = load_bvh(tmp_path / "o.bvh")
    assert bvh.frame_time == pytest.approx(0.02)
    slim = get_body("slim")
    assert bvh.joints[bvh.index("l_elbow")].offset[1] == pytest.approx(-slim.upper_arm_len, abs=1e-6)
    assert "4 frames at 50 Hz" in capsys.readouterr().out
    assert main(["export", str(p), "--to", "bvh", str(tmp_path / "m.bvh"), "--body", "medium"]) == 0
    medium = get_body("medium")
    b2 = load_bvh(tmp_path / "m.bvh")
    assert b2.joints[b2.index("l_elbow")].offset[1] == pytest.approx(-medium.upper_arm_len, abs=1e-6)
    assert main(["export", str(p), "--to", "trc", str(tmp_path / "o.trc")]) == 0
    assert read_trc(tmp_path / "o.trc").positions.shape == (4, 16, 3)
    assert main(["export", str(p), "--to", "csv", str(tmp_path / "o.csv")]) == 0
    assert read_csv(tmp_path / "o.csv").states.shape == (4, 26)
    assert main(["export", str(p), "--to", "trc", str(tmp_path / "os.trc"), "--convention", "opensim"]) == 0
    assert read_trc(tmp_path / "os.trc").markers[:4] == ["Hip", "lumbar", "Neck", "Head"]
    if importlib.util.find_spec("ezc3d") is not None:
        assert main(["export", str(p), "--to", "c3d", str(tmp_path / "o.c3d")]) == 0
        assert read_c3d(tmp_path / "o.c3d").positions.shape == (4, 16, 3)


def test_cli_bad_input_exits_78_and_keeps_the_old_output(tmp_path, capsys):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"frame": 0}\n')
    out = tmp_path / "o.trc"
    out.write_text("previous export\n")
    assert main(["export", str(bad), "--to", "trc", str(out)]) == EXIT_INPUT
    err = capsys.readouterr().err
    assert str(bad) in err and "line 1" in err and "joints" in err
    assert out.read_text() == "previous export\n"
    assert main(["export", str(bad), "--to", "trc", str(tmp_path / "nodir" / "o.trc")]) == EXIT_INPUT


def test_write_bvh_needs_one_complete_state(tmp_path, rng):
    p, recs = _lines(tmp_path, rng, 2)
    for r in recs:
        r["state"][5] = None
    p.write_text("".join(json.dumps(r) + "\n" for r in recs))
    with pytest.raises(InputError, match="complete 26-value state"):
        write_bvh(read_poses(p), tmp_path / "o.bvh", 25.0, get_body("medium"))
