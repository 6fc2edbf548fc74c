"""Calibration files: round trips in every format, the Pose2Sim demo's Qualisys file, malformed input,
the video size check and the ``trackerd calib`` command."""
from __future__ import annotations

import logging
import os
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trackerd import cli
from trackerd.formats.calibration import (FORMATS, check_image_size, detect_format, load_calibration, natural_key,
                                  save_calibration)
from trackerd.model.camera import Camera, rodrigues
from trackerd.errors import CalibrationError

from pose2sim_data import P2S_VERSION, pose2sim_member_folder, pose2sim_wheel

SUFFIX = {"toml": "toml", "yaml": "yaml", "json": "json", "xml": "xml", "qca": "qca.txt"}


def random_camera(rng: np.random.Generator, name: str) -> Camera:
    w = int(rng.integers(64, 4000))
    h = int(rng.integers(64, 4000))
    f = rng.uniform(0.5, 3.0) * max(w, h)
    K = np.array([[f, 0.0, rng.uniform(0, w)], [0.0, f * rng.uniform(0.9, 1.1), rng.uniform(0, h)], [0, 0, 1.0]])
    dist = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.1), rng.uniform(-0.01, 0.01),
                     rng.uniform(-0.01, 0.01), rng.choice([0.0, rng.uniform(-0.05, 0.05)])])
    axis = rng.normal(size=3)
    R = rodrigues(axis / np.linalg.norm(axis) * rng.uniform(0, np.pi * 0.999))
    return Camera(name=name, width=w, height=h, K=K, dist=dist, R=R, t=rng.uniform(-8, 8, 3))


def random_rig(seed: int, n: int = 4) -> list[Camera]:
    rng = np.random.default_rng(seed)
    return [random_camera(rng, f"cam{i + 1:02d}") for i in range(n)]


def assert_same_rig(a: list[Camera], b: list[Camera], atol: float = 1e-9) -> None:
    assert [c.name for c in a] == [c.name for c in b]
    for x, y in zip(a, b):
        assert x.size == y.size, x.name
        np.testing.assert_allclose(y.K, x.K, rtol=1e-12, atol=atol)
        np.testing.assert_allclose(y.dist, x.dist, rtol=0, atol=atol)
        np.testing.assert_allclose(y.R, x.R, rtol=0, atol=atol)
        np.testing.assert_allclose(y.t, x.t, rtol=0, atol=atol)


# ============================================================================ round trips
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("seed", range(3))
def test_every_format_round_trips(tmp_path, fmt, seed):
    cams = random_rig(seed, n=3 + seed)
    p = tmp_path / f"rig.{SUFFIX[fmt]}"
    assert save_calibration(cams, p) == p
    assert detect_format(p) == fmt
    back = load_calibration(p)
    assert_same_rig(cams, back)
    # the same cameras project the same points to the same pixels
    X = np.random.default_rng(seed).uniform(-1, 1, (20, 3))
    for a, b in zip(cams, back):
        np.testing.assert_allclose(b.project(X), a.project(X), atol=1e-6)


@pytest.mark.parametrize("fmt", ["yaml", "json", "xml", "qca"])
def test_explicit_format_overrides_suffix(tmp_path, fmt):
    cams = random_rig(5, 2)
    p = tmp_path / "rig.txt"
    save_calibration(cams, p, format=fmt)
    assert_same_rig(cams, load_calibration(p))  # .txt: the loader sniffs the content


def test_toml_is_pose2sim_layout(tmp_path):
    import tomllib

    cams = random_rig(1, 2)
    cams[0].dist[4] = 0.0
    cams[1].dist[4] = 0.02
    p = save_calibration(cams, tmp_path / "Calib.toml")
    doc = tomllib.loads(p.read_text())
    assert list(doc) == ["cam01", "cam02", "metadata"]
    t = doc["cam01"]
    assert t["name"] == "cam01" and t["size"] == [cams[0].width, cams[0].height]
    assert len(t["distortions"]) == 4 and len(doc["cam02"]["distortions"]) == 5  # k3 only if nonzero
    assert t["fisheye"] is False
    np.testing.assert_allclose(rodrigues(t["rotation"]), cams[0].R, atol=1e-12)
    np.testing.assert_allclose(t["translation"], cams[0].t)
    assert doc["metadata"]["units"] == "m"


def test_opencv_yaml_is_readable_by_cv2_filestorage(tmp_path):
    cams = random_rig(2, 3)
    p = save_calibration(cams, tmp_path / "rig.yaml")
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    seq = fs.getNode("cameras")
    assert seq.size() == 3 and fs.getNode("camera_count").real() == 3
    node = seq.at(1)
    assert node.getNode("name").string() == "cam02"
    np.testing.assert_allclose(node.getNode("camera_matrix").mat(), cams[1].K)
    np.testing.assert_allclose(node.getNode("R").mat(), cams[1].R)
    np.testing.assert_allclose(cv2.Rodrigues(node.getNode("rvec").mat())[0], cams[1].R, atol=1e-12)
    np.testing.assert_allclose(node.getNode("tvec").mat().ravel(), cams[1].t)
    assert int(node.getNode("image_width").real()) == cams[1].width
    fs.release()


def test_toml_names_with_special_characters_round_trip(tmp_path):
    rng = np.random.default_rng(9)
    names = ['left "A"', "back\\slash", "tab\there", "ünïcødé 📷", "metadata", "with space", "del\x7f"]
    cams = [random_camera(rng, n) for n in names]
    back = load_calibration(save_calibration(cams, tmp_path / "odd.toml"))
    assert sorted(c.name for c in back) == sorted(names)


def test_save_validates_and_keeps_the_existing_file(tmp_path):
    p = save_calibration(random_rig(3, 2), tmp_path / "rig.toml")
    before = p.read_bytes()
    bad = random_rig(4, 2)
    bad[1].K[0, 0] = np.nan
    with pytest.raises(CalibrationError, match=r"camera 'cam02'\.K"):
        save_calibration(bad, p)
    dup = random_rig(4, 2)
    dup[1].name = "cam01"
    with pytest.raises(CalibrationError, match="unique camera names"):
        save_calibration(dup, p)
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["rig.toml"]  # no temporary left behind


@pytest.mark.parametrize("name", ["true", "null", "'quoted'", "trailing "])
def test_save_refuses_names_the_format_cannot_store(tmp_path, name):
    cams = [Camera.looking_at(name, [3, 0, 1.5], [0, 0, 1], 64, 48)]
    with pytest.raises(CalibrationError) as ei:
        save_calibration(cams, tmp_path / "rig.yaml")
    assert "name" in ei.value.field and "yaml" in str(ei.value)
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary left
    assert load_calibration(save_calibration(cams, tmp_path / "rig.toml"))[0].name == name


def test_save_unknown_suffix_or_format(tmp_path):
    with pytest.raises(CalibrationError, match="file name"):
        save_calibration(random_rig(0, 1), tmp_path / "rig.bin")
    with pytest.raises(CalibrationError, match="format"):
        save_calibration(random_rig(0, 1), tmp_path / "rig.toml", format="c3d")


def test_qca_writer_refuses_skew(tmp_path):
    cams = random_rig(0, 1)
    cams[0].K[0, 1] = 0.5
    with pytest.raises(CalibrationError, match=r"K\[0\]\[1\]"):
        save_calibration(cams, tmp_path / "x.qca.txt")


# hypothesis: any valid camera survives every format
_finite = dict(allow_nan=False, allow_infinity=False)


@st.composite
def valid_cameras(draw):
    w = draw(st.integers(1, 20000))
    h = draw(st.integers(1, 20000))
    fx = draw(st.floats(1.0, 1e5, **_finite))
    fy = draw(st.floats(1.0, 1e5, **_finite))
    cx = draw(st.floats(-1e4, 3e4, **_finite))
    cy = draw(st.floats(-1e4, 3e4, **_finite))
    dist = draw(st.lists(st.floats(-1.0, 1.0, **_finite), min_size=5, max_size=5))
    axis = np.array(draw(st.lists(st.floats(-1, 1, **_finite), min_size=3, max_size=3)))
    angle = draw(st.floats(0.0, np.pi, **_finite))
    n = np.linalg.norm(axis)
    rvec = axis / n * angle if n > 1e-3 else np.zeros(3)
    t = draw(st.lists(st.floats(-50, 50, **_finite), min_size=3, max_size=3))
    # (OpenCV's YAML writer cannot store the names true/false/null: see the test below)
    name = draw(st.text(st.characters(whitelist_categories=("L", "N"), whitelist_characters="_-"),
                        min_size=1, max_size=12).filter(lambda n: n not in ("true", "false", "null")))
    return Camera(name=name, width=w, height=h, K=[[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dist=dist,
                  R=rodrigues(rvec), t=t)


@settings(max_examples=int(os.environ.get("PROP_N", 50)), deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(cams=st.lists(valid_cameras(), min_size=1, max_size=3, unique_by=lambda c: c.name))
def test_property_round_trip_all_formats(tmp_path, cams):
    for fmt in FORMATS:
        p = tmp_path / f"prop.{SUFFIX[fmt]}"
        save_calibration(cams, p)
        back = load_calibration(p, units="m") if fmt in ("toml", "yaml", "json", "xml") else load_calibration(p)
        by_name = {c.name: c for c in back}
        assert sorted(by_name) == sorted(c.name for c in cams)
        for c in cams:
            b = by_name[c.name]
            assert b.size == c.size
            np.testing.assert_allclose(b.K, c.K, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(b.dist, c.dist, atol=1e-12)
            np.testing.assert_allclose(b.R, c.R, atol=1e-9)
            np.testing.assert_allclose(b.t, c.t, atol=1e-9)


# ============================================================================ reading other writers' files
ANIPOSE = """\
[cam_0]
name = "A"
size = [ 1280, 720,]
matrix = [ [ 900.0, 0.0, 640.0,], [ 0.0, 900.0, 360.0,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.1, 0.01, 0.0, 0.0, 0.0,]
rotation = [ 0.1, 0.2, 0.3,]
translation = [ {t0},]
{extra}
[cam_10]
name = "K"
size = [ 1280, 720,]
matrix = [ [ 900.0, 0.0, 640.0,], [ 0.0, 900.0, 360.0,], [ 0.0, 0.0, 1.0,],]
distortions = [ 0.0, 0.0, 0.0, 0.0, 0.0,]
rotation = [ 0.0, 0.0, 0.0,]
translation = [ {t1},]

[cam_2]
name = "C"
size = [ 1280, 720,]
matrix = [ [ 900.0, 0.0, 640.0,], [ 0.0, 900.0, 360.0,], [ 0.0, 0.0, 1.0,],]
distortions = [ 0.0, 0.0, 0.0, 0.0, 0.0,]
rotation = [ 0.0, 0.0, 0.1,]
translation = [ {t1},]

[metadata]
adjusted = false
error = 0.0
{meta}
"""


def test_anipose_toml_natural_order_and_names(tmp_path):
    p = tmp_path / "calibration.toml"
    p.write_text(ANIPOSE.format(t0="100.0, 200.0, 3000.0", t1="-50.0, 0.0, 2500.0", extra="", meta=""))
    cams = load_calibration(p, units="mm")
    assert [c.name for c in cams] == ["A", "C", "K"]  # cam_0, cam_2, cam_10
    np.testing.assert_allclose(cams[0].t, [0.1, 0.2, 3.0])
    np.testing.assert_allclose(cams[0].R, rodrigues([0.1, 0.2, 0.3]))
    assert cams[0].size == (1280, 720)


def test_anipose_millimetres_heuristic_and_metadata_units(tmp_path, caplog):
    p = tmp_path / "calibration.toml"
    p.write_text(ANIPOSE.format(t0="100.0, 200.0, 3000.0", t1="-50.0, 0.0, 2500.0", extra="", meta=""))
    with caplog.at_level(logging.WARNING, logger="trackerd.formats.calibration"):
        cams = load_calibration(p)
    assert "millimetres" in caplog.text
    np.testing.assert_allclose(cams[0].t, [0.1, 0.2, 3.0])
    # said explicitly: no guess
    p.write_text(ANIPOSE.format(t0="1.0, 2.0, 3.0", t1="-0.05, 0.0, 2.5", extra="", meta='units = "mm"'))
    np.testing.assert_allclose(load_calibration(p)[0].t, [0.001, 0.002, 0.003])
    # metres (plausible distances): unchanged
    p.write_text(ANIPOSE.format(t0="0.1, 0.2, 3.0", t1="-0.05, 0.0, 2.5", extra="", meta=""))
    np.testing.assert_allclose(load_calibration(p)[0].t, [0.1, 0.2, 3.0])
    p.write_text(ANIPOSE.format(t0="0.1, 0.2, 3.0", t1="-0.05, 0.0, 2.5", extra="", meta='units = "inch"'))
    with pytest.raises(CalibrationError, match=r"metadata\.units"):
        load_calibration(p)


def test_fisheye_is_rejected(tmp_path):
    p = tmp_path / "fish.toml"
    p.write_text(ANIPOSE.format(t0="0.1, 0.2, 3.0", t1="0.0, 0.0, 2.5", extra="fisheye = true", meta=""))
    with pytest.raises(CalibrationError) as ei:
        load_calibration(p)
    assert ei.value.field == "cam_0.fisheye" and "not supported" in str(ei.value) and str(p) in str(ei.value)


def test_pose2sim_float_sizes_and_4_distortions(tmp_path):
    p = tmp_path / "Calib_board.toml"
    p.write_text("""[cam01]
name = "cam01"
size = [ 1088.0, 1920.0]
matrix = [ [ 1681.24, 0.0, 532.97], [ 0.0, 1681.07, 948.13], [ 0.0, 0.0, 1.0]]
distortions = [ -0.0007, 0.0021, 0.0, 0.0]
rotation = [ 1.68, 1.04, -0.41]
translation = [ 0.32, 0.95, 2.89]
fisheye = false

[metadata]
adjusted = false
error = 0.0
""")
    (cam,) = load_calibration(p)
    assert cam.size == (1088, 1920) and cam.dist.tolist() == [-0.0007, 0.0021, 0.0, 0.0, 0.0]


def test_opencv_single_camera_with_R_and_T(tmp_path):
    R = rodrigues([0.2, -0.1, 0.3])
    fs = cv2.FileStorage(str(tmp_path / "left.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1920)
    fs.write("image_height", 1080)
    fs.write("camera_matrix", np.array([[1000.0, 0, 960], [0, 1000, 540], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[0.1, -0.02, 0.001, 0.0, 0.003]]))
    fs.write("R", R)
    fs.write("T", np.array([[0.5], [0.1], [3.0]]))
    fs.release()
    (cam,) = load_calibration(tmp_path / "left.yml")
    assert cam.name == "left" and cam.size == (1920, 1080)
    np.testing.assert_allclose(cam.R, R)
    np.testing.assert_allclose(cam.t, [0.5, 0.1, 3.0])
    np.testing.assert_allclose(cam.dist, [0.1, -0.02, 0.001, 0.0, 0.003])


def test_opencv_rvec_and_R_must_agree(tmp_path):
    cams = random_rig(0, 1)
    p = save_calibration(cams, tmp_path / "rig.yaml")
    text = p.read_text()
    # change R's first element but not rvec
    i = text.index("R: !!opencv-matrix")
    j = text.index("data: [", i) + len("data: [")
    p.write_text(text[:j] + " 0.123456," + text[text.index(",", j) + 1:])
    with pytest.raises(CalibrationError) as ei:
        load_calibration(p)
    assert "cameras[0].rvec" in str(ei.value) and "same rotation" in str(ei.value)


# ============================================================================ Qualisys: the Pose2Sim demo
P2S_MEMBER = "Pose2Sim/Demo_SinglePerson/calibration/Calib.qca.txt"


@pytest.fixture(scope="session")
def pose2sim_qca() -> Path:
    """Calib.qca.txt of the Pose2Sim demo, from the pose2sim wheel on PyPI (cached; skipped offline)."""
    return pose2sim_member_folder(P2S_MEMBER.rsplit("/", 1)[0] + "/") / "Calib.qca.txt"


@pytest.mark.network
def test_pose2sim_demo_qca_matches_pose2sim(pose2sim_qca):
    cams = load_calibration(pose2sim_qca)
    assert [c.name for c in cams] == ["cam01", "cam02", "cam03", "cam04"]
    assert all(c.size == (1088, 1920) for c in cams)
    c = cams[0]
    # Pose2Sim's own converter (calib_qca_fun) gives these for cam01, OpenCV convention
    np.testing.assert_allclose([c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]],
                               [1681.2449, 1681.0754, 532.9737, 948.1374], atol=1e-3)
    np.testing.assert_allclose(c.rvec, [1.68828, 1.04832, -0.41956], atol=1e-3)
    np.testing.assert_allclose(c.t, [0.32110, 0.95633, 2.89071], atol=1e-3)
    np.testing.assert_allclose(c.dist, np.array([-0.046183, 0.139983, 0.000608, 0.00069, 0.0]) / 64, atol=1e-12)
    # all four look at the capture volume: the origin is in front of each and inside its image
    for cam in cams:
        (u, v), z = cam.project(np.zeros(3), return_depth=True)
        assert z > 2.0 and 0 <= u < cam.width and 0 <= v < cam.height, cam.name
        assert 1.5 < cam.center[2] < 2.2  # on tripods about 1.7-2.1 m high (Z up)


def _pose2sim_converter():
    """Pose2Sim's own calib_qca_fun, taken from the cached wheel's source (its imports are heavy:
    only the functions it needs are compiled, with xml.etree standing in for lxml.etree)."""
    import ast
    import logging as _logging
    import re as _re
    import xml.etree.ElementTree as ET

    wheel = pose2sim_wheel(download=False)
    ns = {"np": np, "cv2": cv2, "etree": ET, "re": _re, "logging": _logging}
    wanted = {"calib_qca_fun", "read_qca", "world_to_camera_persp", "rotate_cam", "natural_sort_key"}
    with zipfile.ZipFile(wheel) as z:
        for member in ("Pose2Sim/common.py", "Pose2Sim/calibration.py"):
            tree = ast.parse(z.read(member).decode("utf-8"))
            funcs = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name in wanted]
            exec(compile(ast.Module(body=funcs, type_ignores=[]), member, "exec"), ns)
    missing = wanted - set(ns)
    if missing:
        pytest.skip(f"pose2sim {P2S_VERSION} source lacks {missing}")
    return ns["calib_qca_fun"]


@pytest.mark.network
def test_pose2sim_demo_qca_equals_pose2sims_own_converter(pose2sim_qca):
    ret, C, S, D, K, R, T = _pose2sim_converter()(str(pose2sim_qca))
    cams = load_calibration(pose2sim_qca)
    assert [c.name for c in cams] == list(C)
    for cam, s, d, k, r, t in zip(cams, S, D, K, R, T):
        assert cam.size == (int(s[0]), int(s[1]))
        np.testing.assert_allclose(cam.K, k, atol=1e-9)
        np.testing.assert_allclose(cam.dist[:4], d, atol=1e-12)
        np.testing.assert_allclose(cam.rvec, r, atol=1e-9)
        np.testing.assert_allclose(cam.t, t, atol=1e-9)


@pytest.mark.network
def test_pose2sim_reads_our_qca_files_back(pose2sim_qca, tmp_path):
    convert = _pose2sim_converter()
    cams = random_rig(21, 5)
    for c in cams:
        c.dist[4] = 0.0  # Pose2Sim reads k1 k2 p1 p2 only
    p = save_calibration(cams, tmp_path / "ours.qca.txt")
    ret, C, S, D, K, R, T = convert(str(p))
    assert list(C) == [c.name for c in cams]
    for cam, s, d, k, r, t in zip(cams, S, D, K, R, T):
        assert (int(s[0]), int(s[1])) == cam.size
        np.testing.assert_allclose(k, cam.K, atol=1e-9)
        np.testing.assert_allclose(d, cam.dist[:4], atol=1e-12)
        np.testing.assert_allclose(rodrigues(r), cam.R, atol=1e-9)
        np.testing.assert_allclose(t, cam.t, atol=1e-9)


@pytest.mark.network
def test_pose2sim_demo_qca_converts_and_round_trips(pose2sim_qca, tmp_path):
    cams = load_calibration(pose2sim_qca)
    for fmt in FORMATS:
        p = save_calibration(cams, tmp_path / f"demo.{SUFFIX[fmt]}")
        assert_same_rig(cams, load_calibration(p), atol=1e-9)


@pytest.mark.network
def test_pose2sim_demo_video_size_check(pose2sim_qca, caplog):
    cam = load_calibration(pose2sim_qca)[0]
    with caplog.at_level(logging.WARNING, logger="trackerd.formats.calibration"):
        fixed = check_image_size(cam, 1080, 1920, "cam01.mp4")
    assert fixed.size == (1080, 1920) and fixed.width == 1080
    np.testing.assert_array_equal(fixed.K, cam.K)  # principal point measured from the top-left
    rec = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert rec and "cam01" in rec[0].getMessage() and "cam01.mp4" in rec[0].getMessage()
    assert "1080x1920" in rec[0].getMessage() and "1088x1920" in rec[0].getMessage()
    with pytest.raises(CalibrationError) as ei:
        check_image_size(cam, 960, 1920, "cam01.mp4")
    msg = str(ei.value)
    assert "cam01" in msg and "960x1920" in msg and "1088x1920" in msg and "cam01.mp4" in msg


QCA_CAMERA = """<camera active="1" avg-residual="0.4" model="{model}" point-count="9" serial="{serial}" viewrotation="0">
      <fov_video bottom="1919" left="{left}" right="{right}" top="{top}"/>
      <transform r11="1" r12="0" r13="0" r21="0" r22="1" r23="0" r31="0" r32="0" r33="1" x="0" y="0" z="{z}"/>
      <intrinsic centerPointU="{cu}" centerPointV="61440" focalLengthU="64000" focalLengthV="64000" radialDistortion1="0" radialDistortion2="0" radialDistortion3="0" tangentalDistortion1="0" tangentalDistortion2="0" skew="0"/>
    </camera>"""


def qca_doc(*cams: dict) -> str:
    body = "\n    ".join(QCA_CAMERA.format(**{"model": "Miqus Video", "left": 0, "right": 1087, "top": 0,
                                             "z": 3000, "cu": 34816, **c}) for c in cams)
    return f"<?xml version='1.0'?>\n<calibration>\n  <cameras>\n    {body}\n  </cameras>\n</calibration>\n"


def test_qca_conventions_on_a_synthetic_file(tmp_path):
    """Identity Qualisys rotation at z = +3 m: the camera looks straight down (-z) on the origin."""
    p = tmp_path / "c.qca.txt"
    p.write_text(qca_doc({"serial": "cam10"}, {"serial": "cam2", "left": 100, "right": 1187, "top": 20},
                         {"serial": "marker1", "model": "Oqus 7+"}, {"serial": "hyb", "model": "Miqus Hybrid"}))
    cams = load_calibration(p)
    assert [c.name for c in cams] == ["cam2", "cam10", "hyb"]  # natural order; marker camera skipped
    c10 = cams[1]
    np.testing.assert_allclose(c10.center, [0, 0, 3.0])
    np.testing.assert_allclose(c10.R[2], [0, 0, -1.0])  # viewing direction: down
    np.testing.assert_allclose(c10.K[:2, :2], np.eye(2) * 1000.0)
    np.testing.assert_allclose(c10.project(np.zeros(3)), [544.0, 960.0])
    # the centre is relative to the fov_video window
    np.testing.assert_allclose(cams[0].K[:2, 2], [544.0 - 100, 960.0 - 20])
    assert cams[0].size == (1088, 1900)


def test_xml_suffix_sniffs_qualisys_content(tmp_path):
    p = tmp_path / "c.xml"
    p.write_text(qca_doc({"serial": "a"}))
    assert detect_format(p) == "qca" and load_calibration(p)[0].name == "a"


# ============================================================================ malformed input
GOOD_TOML = """[cam_1]
name = "cam_1"
size = [ 640, 480]
matrix = [ [ 500.0, 0.0, 320.0], [ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]
distortions = [ 0.0, 0.0, 0.0, 0.0]
rotation = [ 0.0, 0.0, 0.0]
translation = [ 0.0, 0.0, 3.0]

[cam_2]
name = "cam_2"
size = [ 640, 480]
matrix = [ [ 500.0, 0.0, 320.0], [ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]
distortions = [ 0.0, 0.0, 0.0, 0.0]
rotation = [ 0.0, 0.0, 0.0]
translation = [ 1.0, 0.0, 3.0]
"""

# (description, replace this in cam_2, by this, field named in the error)
TOML_BREAKAGES = [
    ("missing key", "distortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation", "rotation", "cam_2.distortions"),
    ("matrix 2x3", "matrix = [ [ 500.0, 0.0, 320.0], [ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]\ndistortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0",
     "matrix = [ [ 500.0, 0.0, 320.0], [ 0.0, 500.0, 240.0]]\ndistortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0", "cam_2.matrix"),
    ("text in number", "translation = [ 1.0, 0.0, 3.0]", 'translation = [ 1.0, "zero", 3.0]', "cam_2.translation[1]"),
    ("nan", "translation = [ 1.0, 0.0, 3.0]", "translation = [ 1.0, nan, 3.0]", "cam_2.translation"),
    ("inf focal", "[ [ 500.0, 0.0, 320.0], [ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]\ndistortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0",
     "[ [ inf, 0.0, 320.0], [ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]\ndistortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0", "cam_2.matrix"),
    ("zero focal", "[ [ 500.0, 0.0, 320.0], [ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]\ndistortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0",
     "[ [ 0.0, 0.0, 320.0], [ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]\ndistortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0", "cam_2.matrix"),
    ("negative focal", "[ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]\ndistortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0",
     "[ 0.0, -500.0, 240.0], [ 0.0, 0.0, 1.0]]\ndistortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0", "cam_2.matrix"),
    ("non-orthonormal R", "rotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0",
     "rotation = [ [1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\ntranslation = [ 1.0", "cam_2.rotation"),
    ("reflection", "rotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0",
     "rotation = [ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]\ntranslation = [ 1.0", "cam_2.rotation"),
    ("zero width", 'name = "cam_2"\nsize = [ 640, 480]', 'name = "cam_2"\nsize = [ 0, 480]', "cam_2.size"),
    ("fractional size", 'name = "cam_2"\nsize = [ 640, 480]', 'name = "cam_2"\nsize = [ 640.5, 480]', "cam_2.size"),
    ("rotation of 2", "rotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0", "rotation = [ 0.0, 0.0]\ntranslation = [ 1.0",
     "cam_2.rotation"),
    ("7 distortions", "distortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0",
     "distortions = [ 0.1, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0",
     "cam_2.distortions"),
    ("duplicate name", 'name = "cam_2"', 'name = "cam_1"', "'cam_1'.name"),
    ("bool as number", "translation = [ 1.0, 0.0, 3.0]", "translation = [ 1.0, true, 3.0]", "cam_2.translation[1]"),
    ("syntax", "size = [ 640, 480]\nmatrix = [ [ 500.0, 0.0, 320.0], [ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]\ndistortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0",
     "size = [ 640, 480\nmatrix = [ [ 500.0, 0.0, 320.0], [ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]\ndistortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 0.0, 0.0, 0.0]\ntranslation = [ 1.0", "TOML syntax"),
]


def _break_cam2(text: str, old: str, new: str) -> str:
    i = text.index("[cam_2]")
    head, tail = text[:i], text[i:]
    assert old in tail, old
    return head + tail.replace(old, new, 1)


def test_good_toml_fixture_loads(tmp_path):
    p = tmp_path / "good.toml"
    p.write_text(GOOD_TOML)
    assert [c.name for c in load_calibration(p)] == ["cam_1", "cam_2"]


@pytest.mark.parametrize("desc, old, new, field", TOML_BREAKAGES, ids=[b[0] for b in TOML_BREAKAGES])
def test_malformed_toml_names_file_and_field(tmp_path, desc, old, new, field):
    p = tmp_path / "bad.toml"
    p.write_text(_break_cam2(GOOD_TOML, old, new))
    with pytest.raises(CalibrationError) as ei:
        load_calibration(p)
    msg = str(ei.value)
    assert str(p) in msg and field in msg and "expected" in msg, msg


def test_top_level_value_that_is_not_a_table(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("cam_0 = 5\n" + GOOD_TOML)
    with pytest.raises(CalibrationError) as ei:
        load_calibration(p)
    assert ei.value.field == "cam_0" and "camera table" in str(ei.value)


def test_empty_and_missing_and_binary_files(tmp_path):
    for name in ("empty.toml", "empty.yaml", "empty.json", "empty.qca.txt", "empty.xml"):
        p = tmp_path / name
        p.write_bytes(b"")
        with pytest.raises(CalibrationError) as ei:
            load_calibration(p)
        assert str(p) in str(ei.value)
    with pytest.raises(CalibrationError, match="readable"):
        load_calibration(tmp_path / "nope.toml")
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(CalibrationError, match="UTF-8"):
        load_calibration(p)
    p = tmp_path / "rig.bin"
    p.write_bytes(b"\x00\x01\x02")
    with pytest.raises(CalibrationError) as ei:
        load_calibration(p)
    assert ei.value.field == "file name" and "rig.bin" in str(ei.value)


def _good_qca(tmp_path) -> str:
    return qca_doc({"serial": "cam1"}, {"serial": "cam2", "z": 2500})


QCA_BREAKAGES = [
    ("truncated", lambda s: s[: len(s) // 2], "line"),
    ("text in number", lambda s: s.replace('focalLengthU="64000"', 'focalLengthU="sixty"', 1), "cam1.intrinsic.focalLengthU"),
    ("missing attribute", lambda s: s.replace('r23="0" ', "", 1), "cam1.transform.r23"),
    ("missing intrinsic", lambda s: s.replace("<intrinsic ", "<intrinsix ", 1), "cam1.intrinsic"),
    ("missing fov", lambda s: s.replace("<fov_video ", "<fov_other ", 1), "cam1.fov_video"),
    ("nan", lambda s: s.replace('x="0"', 'x="nan"', 1), "cam1.transform.x"),
    ("negative focal", lambda s: s.replace('focalLengthV="64000"', 'focalLengthV="-64000"', 1), "cam1.intrinsic"),
    ("non-orthonormal", lambda s: s.replace('r12="0"', 'r12="0.3"', 1), "cam1.transform"),
    ("reflection", lambda s: s.replace('r33="1"', 'r33="-1"', 1), "cam1.transform"),
    ("empty window", lambda s: s.replace('right="1087"', 'right="-5"', 1), "cam1.fov_video"),
    ("duplicate serial", lambda s: s.replace('serial="cam2"', 'serial="cam1"', 1), "'cam1'.name"),
    ("no cameras", lambda s: s.replace("<camera ", "<kamera ").replace("</camera>", "</kamera>"), "calibration.cameras"),
    ("only marker cameras", lambda s: s.replace("Miqus Video", "Oqus 7+"), "calibration.cameras"),
    ("wrong root", lambda s: s.replace("<calibration>", "<calib>").replace("</calibration>", "</calib>"), "<calibration>"),
    ("no serial", lambda s: s.replace('serial="cam1"', "", 1), "camera[0].serial"),
]


@pytest.mark.parametrize("desc, breakit, field", QCA_BREAKAGES, ids=[b[0] for b in QCA_BREAKAGES])
def test_malformed_qca_names_file_and_field(tmp_path, desc, breakit, field):
    good = _good_qca(tmp_path)
    p = tmp_path / "ok.qca.txt"
    p.write_text(good)
    assert len(load_calibration(p)) == 2
    p = tmp_path / "bad.qca.txt"
    p.write_text(breakit(good))
    with pytest.raises(CalibrationError) as ei:
        load_calibration(p)
    msg = str(ei.value)
    assert str(p) in msg and field in msg and "expected" in msg, msg


OPENCV_BREAKAGES = [
    ("missing matrix", lambda s: s.replace("camera_matrix:", "kamera_matrix:", 1), "cameras[0].camera_matrix"),
    ("missing tvec", lambda s: s.replace("tvec:", "tfoo:", 1), "cameras[0].tvec"),
    ("missing size", lambda s: s.replace("image_height:", "image_h:", 1), "cameras[0].image_width"),
    ("text size", lambda s: s.replace("image_width: 640", "image_width: wide", 1), "cameras[0].image_width"),
    ("truncated", lambda s: s[: s.index("data: [") + 12], "file"),
    ("truncated at a key", lambda s: s[: len(s) // 3], "cameras[0]"),
    ("not a sequence", lambda s: s[: s.index("cameras:")] + "cameras: 3\n", "cameras"),
    ("no cameras", lambda s: s[: s.index("cameras:")], "cameras"),
]


@pytest.mark.parametrize("desc, breakit, field", OPENCV_BREAKAGES, ids=[b[0] for b in OPENCV_BREAKAGES])
def test_malformed_opencv_names_file_and_field(tmp_path, desc, breakit, field):
    cams = [Camera.looking_at("a", [3, 0, 1.5], [0, 0, 1], 640, 480),
            Camera.looking_at("b", [0, 3, 1.5], [0, 0, 1], 640, 480)]
    good = save_calibration(cams, tmp_path / "ok.yaml").read_text()
    p = tmp_path / "bad.yaml"
    p.write_text(breakit(good))
    with pytest.raises(CalibrationError) as ei:
        load_calibration(p)
    msg = str(ei.value)
    assert str(p) in msg and field in msg, msg


def test_opencv_wrong_matrix_shape(tmp_path):
    fs = cv2.FileStorage(str(tmp_path / "c.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.eye(2))
    fs.write("rvec", np.zeros((3, 1)))
    fs.write("tvec", np.zeros((3, 1)))
    fs.release()
    with pytest.raises(CalibrationError, match=r"c\.camera_matrix: expected a 3x3 matrix"):
        load_calibration(tmp_path / "c.yaml")


def test_opencv_matrix_fields_are_checked_before_opencv_reads_them(tmp_path):
    """A matrix without ``cols`` made OpenCV's FileNode.mat() abort the process (found by the fuzz
    test below); now each field is read and checked, and the error names it."""
    base = _opencv_base()
    cases = {"no cols": (base.replace("cols: 1", "colz: 1", 1), r"tvec\.cols|\.cols: expected"),
             "short data": (base.replace("rows: 3", "rows: 4", 1), r"\.data: expected rows x cols"),
             "huge": (base.replace("rows: 3", "rows: 100000", 1), r"\.rows: expected a whole number from 0 to 64")}
    for name, (text, pattern) in cases.items():
        assert text != base, name
        path = tmp_path / f"{name.replace(' ', '_')}.yaml"
        path.write_text(text)
        with pytest.raises(CalibrationError, match=pattern):
            load_calibration(path)
    good = tmp_path / "good.yaml"
    good.write_text(base)
    assert len(load_calibration(good)) == 2


# fuzzing: whatever the bytes, the loaders raise CalibrationError or return validated cameras
@st.composite
def mutated(draw, base: str):
    text = base
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(text)))
        j = draw(st.integers(i, min(len(text), i + 40)))
        ins = draw(st.one_of(st.just(""), st.text(max_size=12),
                             st.sampled_from(['"', "[", "]", "=", "nan", "-1e400", "<", ">", "/>", "'", "\n",
                                              "&amp;", "&bogus;", "\x00", "1e999", "[[", "]]", "{", "}"])))
        text = text[:i] + ins + text[j:]
    return text


def _only_calibration_errors(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    try:
        cams = load_calibration(path)
    except CalibrationError as e:
        assert str(path) in str(e)
        return
    for c in cams:
        c.validate()


_FUZZ = settings(max_examples=200, deadline=None, database=None,
                 suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@_FUZZ
@given(data=st.one_of(st.binary(max_size=300), st.text(max_size=300).map(str.encode),
                      mutated(GOOD_TOML).map(str.encode)))
def test_fuzz_toml_loader_raises_only_calibration_error(tmp_path, data):
    _only_calibration_errors(tmp_path / "fuzz.toml", data)


@_FUZZ
@given(data=st.one_of(st.binary(max_size=300), st.text(max_size=300).map(str.encode),
                      mutated(qca_doc({"serial": "cam1"}, {"serial": "cam2"})).map(str.encode)))
def test_fuzz_qca_loader_raises_only_calibration_error(tmp_path, data):
    _only_calibration_errors(tmp_path / "fuzz.qca.txt", data)


def _opencv_base() -> str:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        cams = [Camera.looking_at("a", [3, 0, 1.5], [0, 0, 1], 64, 48), Camera.looking_at("b", [0, 3, 1.5], [0, 0, 1], 64, 48)]
        return save_calibration(cams, Path(d) / "b.yaml").read_text()


@settings(max_examples=100, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.one_of(st.binary(max_size=300), mutated(_opencv_base()).map(str.encode)))
def test_fuzz_opencv_loader_raises_only_calibration_error(tmp_path, data):
    _only_calibration_errors(tmp_path / "fuzz.yaml", data)


# ============================================================================ the video size check
def test_check_image_size_rules(caplog):
    cam = Camera.looking_at("c0", [3, 0, 1.5], [0, 0, 1], 1920, 1080, dist=[0.1, 0, 0, 0, 0])
    assert check_image_size(cam, 1920, 1080, "v.mp4") is cam
    with caplog.at_level(logging.INFO, logger="trackerd.formats.calibration"):
        half = check_image_size(cam, 960, 540, "v.mp4")
    assert half.size == (960, 540)
    np.testing.assert_allclose(half.K, cam.scaled(960, 540).K)
    assert any(r.levelno == logging.INFO and "rescaling" in r.getMessage() for r in caplog.records)
    # padding to 16-pixel macroblocks: 1920x1088
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="trackerd.formats.calibration"):
        padded = check_image_size(cam, 1920, 1088, "v.mp4")
    assert padded.size == (1920, 1088) and np.array_equal(padded.K, cam.K)
    assert "padding" in caplog.text and "c0" in caplog.text
    # downscaled and padded: 960x544
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="trackerd.formats.calibration"):
        both = check_image_size(cam, 960, 544, "v.mp4")
    assert both.size == (960, 544)
    np.testing.assert_allclose(both.K, cam.scaled(960, 540).K)
    # other aspect ratios, or more than padding: errors naming camera, file and both sizes
    for w, h in [(1440, 1080), (1920, 1000), (1080, 1920), (1900, 1060), (640, 400)]:
        with pytest.raises(CalibrationError) as ei:
            check_image_size(cam, w, h, "v.mp4")
        msg = str(ei.value)
        assert "c0" in msg and f"{w}x{h}" in msg and "1920x1080" in msg and "v.mp4" in msg
    with pytest.raises(CalibrationError):
        check_image_size(cam, 0, 0, "v.mp4")


def test_check_image_size_padding_threshold():
    cam = Camera.looking_at("c", [3, 0, 1.5], [0, 0, 1], 640, 480)
    assert check_image_size(cam, 640, 488).size == (640, 488)  # 8 px, 1.7 %
    with pytest.raises(CalibrationError):
        check_image_size(cam, 640, 496)  # 16 px but 3.3 % of 480


# ============================================================================ CLI
def test_cli_convert_and_show(tmp_path, capsys):
    cams = random_rig(7, 3)
    a = save_calibration(cams, tmp_path / "a.toml")
    b = tmp_path / "b.yaml"
    assert cli.main(["calib", "convert", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "3 cameras" in out and "yaml" in out
    assert_same_rig(cams, load_calibration(b))
    c = tmp_path / "c.out"
    assert cli.main(["calib", "convert", str(b), str(c), "--format", "qca"]) == 0
    assert_same_rig(cams, load_calibration(c))

    assert cli.main(["calib", "show", str(b)]) == 0
    out = capsys.readouterr().out
    for cam in cams:
        assert f"camera {cam.name}" in out
        assert f"{cam.width} x {cam.height} px" in out
        assert f"{cam.K[0, 0]:.3f}, {cam.K[1, 1]:.3f} px" in out
        ctr = cam.center
        assert f"[{ctr[0]:.4f}, {ctr[1]:.4f}, {ctr[2]:.4f}] m" in out
        assert f"{np.linalg.norm(ctr):.4f} m" in out
        v = cam.R[2]
        assert f"[{v[0]:.4f}, {v[1]:.4f}, {v[2]:.4f}]" in out


def test_cli_units_flag_has_an_effect(tmp_path, capsys):
    p = tmp_path / "anipose.toml"
    p.write_text(ANIPOSE.format(t0="0.1, 0.2, 3.0", t1="-0.05, 0.0, 2.5", extra="", meta=""))
    out = tmp_path / "m.toml"
    assert cli.main(["calib", "convert", str(p), str(out), "--units", "mm"]) == 0
    np.testing.assert_allclose(load_calibration(out)[0].t, [0.0001, 0.0002, 0.003])


def test_cli_bad_file_exits_78(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text(_break_cam2(GOOD_TOML, "translation = [ 1.0, 0.0, 3.0]", 'translation = [ 1.0, "x", 3.0]'))
    assert cli.main(["calib", "show", str(p)]) == 78
    err = capsys.readouterr().err
    assert str(p) in err and "cam_2.translation[1]" in err
    assert cli.main(["calib", "convert", str(p), str(tmp_path / "o.yaml")]) == 78
    assert not (tmp_path / "o.yaml").exists()
    assert cli.main(["calib", "show", str(tmp_path / "missing.toml")]) == 78


def test_natural_key():
    names = ["cam_10", "cam_2", "Cam_1", "cam_1a", "cam_01b", "x", "10", "cam²", "cam_٣"]
    assert sorted(names, key=natural_key) == ["10", "Cam_1", "cam_1a", "cam_01b", "cam_2", "cam_10", "cam_٣",
                                              "cam²", "x"]
