"""BVH reader: the CMU clips, kinematics by hand, and strict, line-numbered errors for malformed input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trackerd.sim.bvh import BVH, load_bvh, parse_bvh, rotation_matrix
from trackerd.errors import BVHError
from trackerd.sim.retarget import CMU_UNIT

DATA = Path(__file__).resolve().parent.parent / "trackerd" / "data"
SHARED = Path("/work/shared/data/mocap")
CLIPS = [("cmu_131_01.bvh", 994), ("cmu_131_02.bvh", 1247), ("cmu_131_03.bvh", 1102)]


def clip_path(name: str) -> Path:
    for d in (DATA, SHARED):
        if (d / name).is_file():
            return d / name
    pytest.skip(f"{name} is not available (only cmu_131_01.bvh is bundled)")


SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 0.0 0.0 0.0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Spine
  {
    OFFSET 0.0 2.0 0.0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0.0 1.0 0.0
    }
  }
  JOINT Leg
  {
    OFFSET 1.0 -1.0 0.0
    CHANNELS 1 Xrotation
    JOINT Foot
    {
      OFFSET 0.0 -3.0 0.0
      CHANNELS 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
0 1 2 0 0 0 0 0 0 0
1.5 1 2 90 0 0 0 90 0 45
-1 0 0 0 90 0 30 0 0 -90
"""


@pytest.mark.parametrize("name, frames", CLIPS)
def test_parses_the_cmu_clips(name, frames):
    b = load_bvh(clip_path(name))
    assert b.n_frames == frames
    assert b.frame_time == pytest.approx(1 / 120, rel=1e-4)
    assert b.fps == pytest.approx(120.0, rel=1e-4)
    # 31 ROOT/JOINTs with 3 channels each (root 6) + 7 End Sites
    assert len([j for j in b.joints if not j.is_end]) == 31
    assert len([j for j in b.joints if j.is_end]) == 7
    assert len(b.joints) == 38
    assert b.n_channels == 96 == sum(len(j.channels) for j in b.joints)
    assert b.joints[0].name == "Hips" and b.joints[0].parent == -1
    assert b.joints[0].channels == ["Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"]
    # channel order per joint as written (the CMU arms use Z X Y)
    assert b.joints[b.index("LeftShoulder")].channels == ["Zrotation", "Xrotation", "Yrotation"]
    assert b.joints[b.index("LeftKnee")].channels == ["Zrotation", "Yrotation", "Xrotation"]
    assert b.find("head_end") == b.index("Head_End")
    rest = b.rest_positions() * CMU_UNIT
    for side in ("Left", "Right"):
        leg = (np.linalg.norm(rest[b.index(f"{side}Hip")] - rest[b.index(f"{side}Knee")])
               + np.linalg.norm(rest[b.index(f"{side}Knee")] - rest[b.index(f"{side}Ankle")]))
        assert 0.8 <= leg <= 0.9, (side, leg)
    P = b.forward_kinematics(scale=CMU_UNIT)
    assert P.shape == (frames, 38, 3) and np.all(np.isfinite(P))
    # bone lengths stay constant through the motion (rotations only below the root)
    k, a = b.index("LeftKnee"), b.index("LeftAnkle")
    d = np.linalg.norm(P[:, k] - P[:, a], axis=-1)
    assert np.ptp(d) < 1e-9
    # Y is up: the head is above the ankles in every frame
    assert np.all(P[:, b.index("Head_End"), 1] > P[:, a, 1] + 0.5)


def test_small_file_structure():
    b = parse_bvh(SMALL, "small.bvh")
    assert b.names == ["Hips", "Spine", "Spine_End", "Leg", "Foot"]
    assert [j.parent for j in b.joints] == [-1, 0, 1, 0, 3]
    assert [j.channel_start for j in b.joints] == [0, 6, 9, 9, 10]
    assert b.n_channels == 10 and b.n_frames == 3
    assert b.duration == pytest.approx(2 * 0.0333333)
    assert b.children(0) == [1, 3]


def _R(axis, deg):
    return rotation_matrix("xyz".index(axis), np.radians(deg))


def test_forward_kinematics_by_hand():
    b = parse_bvh(SMALL, "small.bvh")
    P, R = b.forward_kinematics(return_rotations=True)
    # frame 0: only a translation
    np.testing.assert_allclose(P[0, 0], [0, 1, 2])
    np.testing.assert_allclose(P[0, 2], [0, 4, 2])
    np.testing.assert_allclose(P[0, 4], [1, -3, 2])
    # frame 1: root Zrot 90 -> the spine (offset +y) points to -x; spine Z 0, X 90, Y 0; leg X 45
    R0 = _R("z", 90) @ _R("y", 0) @ _R("x", 0)
    np.testing.assert_allclose(P[1, 1], [1.5, 1, 2] + R0 @ [0, 2, 0], atol=1e-12)
    np.testing.assert_allclose(P[1, 1], [-0.5, 1, 2], atol=1e-12)
    Rs = R0 @ _R("z", 0) @ _R("x", 90) @ _R("y", 0)
    np.testing.assert_allclose(R[1, 1], Rs, atol=1e-12)
    np.testing.assert_allclose(P[1, 2], P[1, 1] + Rs @ [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R[1, 3], R0 @ _R("x", 45), atol=1e-12)
    # frame 2: root Y 90, spine Z 30; the leg X -90 swings the foot
    R0 = _R("z", 0) @ _R("y", 90) @ _R("x", 0)
    Rs = R0 @ _R("z", 30)
    np.testing.assert_allclose(P[2, 2], [-1, 0, 0] + R0 @ [0, 2, 0] + Rs @ [0, 1, 0], atol=1e-12)
    Rl = R0 @ _R("x", -90)
    np.testing.assert_allclose(P[2, 4], [-1, 0, 0] + R0 @ [1, -1, 0] + Rl @ [0, -3, 0], atol=1e-12)


ORDER = """HIERARCHY
ROOT A
{
  OFFSET 0 0 0
  CHANNELS 2 %s %s
  End Site
  {
    OFFSET 0 1 0
  }
}
MOTION
Frames: 1
Frame Time: 0.01
%s %s
"""


def test_rotation_order_follows_the_channel_order():
    # Z 90 then X 90 (R = Rz Rx) versus X 90 then Z 90 (R = Rx Rz): same angles, other order.
    zx = parse_bvh(ORDER % ("Zrotation", "Xrotation", "90", "90")).forward_kinematics()[0, 1]
    xz = parse_bvh(ORDER % ("Xrotation", "Zrotation", "90", "90")).forward_kinematics()[0, 1]
    np.testing.assert_allclose(zx, _R("z", 90) @ _R("x", 90) @ [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(xz, _R("x", 90) @ _R("z", 90) @ [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(zx, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(xz, [-1, 0, 0], atol=1e-12)
    assert not np.allclose(zx, xz)
    # case-insensitive channel names are accepted and canonicalised
    b = parse_bvh(ORDER % ("zROTATION", "xrotation", "0", "0"))
    assert b.joints[0].channels == ["Zrotation", "Xrotation"]


def test_position_channels_on_a_joint_add_to_the_offset():
    text = SMALL.replace("CHANNELS 1 Xrotation", "CHANNELS 2 Xrotation Yposition")
    text = text.replace("0 1 2 0 0 0 0 0 0 0\n", "0 1 2 0 0 0 0 0 0 0 0.5\n")
    text = text.replace("1.5 1 2 90 0 0 0 90 0 45\n", "1.5 1 2 90 0 0 0 90 0 45 0\n")
    text = text.replace("-1 0 0 0 90 0 30 0 0 -90\n", "-1 0 0 0 90 0 30 0 0 -90 0\n")
    b = parse_bvh(text)
    P = b.forward_kinematics()
    np.testing.assert_allclose(P[0, 3], [1, 0.5, 2])


def _err(text: str) -> BVHError:
    with pytest.raises(BVHError) as ei:
        parse_bvh(text, "bad.bvh")
    assert ei.value.source == "bad.bvh"
    return ei.value


def _line_of(text: str, needle: str) -> int:
    return next(i for i, ln in enumerate(text.splitlines(), 1) if needle in ln)


def test_truncated_motion_names_the_missing_line():
    text = "\n".join(SMALL.splitlines()[:-1]) + "\n"
    e = _err(text)
    assert e.field == f"line {len(SMALL.splitlines())}"
    assert "truncated" in str(e.got)


def test_truncated_hierarchy():
    text = SMALL[: SMALL.index("JOINT Leg")]
    e = _err(text)
    assert e.field.startswith("line ")
    assert "end of the HIERARCHY" in str(e.got)


def test_bad_number_in_a_frame_line():
    text = SMALL.replace("1.5 1 2 90", "1.5 1 2 9O")
    e = _err(text)
    assert e.field == f"line {_line_of(SMALL, '1.5 1 2 90')}"
    for bad in ("1.2.3", "nan", "inf", "1_0", "--1", "1e"):
        e = _err(SMALL.replace("1.5 1 2 90", f"1.5 1 2 {bad}"))
        assert e.field == f"line {_line_of(SMALL, '1.5 1 2 90')}", bad


def test_bad_number_in_an_offset():
    e = _err(SMALL.replace("OFFSET 1.0 -1.0 0.0", "OFFSET 1.0 x 0.0"))
    assert e.field == f"line {_line_of(SMALL, 'OFFSET 1.0 -1.0 0.0')}"
    assert e.got == "x"


def test_wrong_channel_count_per_frame_line():
    e = _err(SMALL.replace("-1 0 0 0 90 0 30 0 0 -90", "-1 0 0 0 90 0 30 0 0"))
    assert e.field == f"line {_line_of(SMALL, '-1 0 0 0 90')}"
    assert "10 channel values" in e.expected and e.got == "9 values"
    e = _err(SMALL.replace("0 1 2 0 0 0 0 0 0 0\n", "0 1 2 0 0 0 0 0 0 0 7\n"))
    assert e.got == "11 values"


def test_missing_motion():
    text = SMALL[: SMALL.index("MOTION")]
    e = _err(text)
    assert "MOTION" in e.expected
    assert e.field == f"line {len(text.splitlines()) + 1}"


def test_more_frame_lines_than_frames_says():
    e = _err(SMALL.replace("Frames: 3", "Frames: 2"))
    assert e.field == f"line {_line_of(SMALL, '-1 0 0 0 90')}"


@pytest.mark.parametrize("old, new, needle", [
    ("Frames: 3", "Frames: three", "Frames:"),
    ("Frames: 3", "Frames: -3", "Frames:"),
    ("Frame Time: 0.0333333", "Frame Time: 0", "Frame Time"),
    ("Frame Time: 0.0333333", "Frame Rate: 30", "Frame Time"),
    ("CHANNELS 1 Xrotation", "CHANNELS 1 Wrotation", "CHANNELS 1"),
    ("CHANNELS 1 Xrotation", "CHANNELS 2 Xrotation Xrotation", "CHANNELS 1"),
    ("CHANNELS 1 Xrotation", "CHANNELS 9 Xrotation", "CHANNELS 1"),
    ("JOINT Leg", "JOINT Spine", "JOINT Leg"),
    ("JOINT Leg", "JIONT Leg", "JOINT Leg"),
    ("End Site", "End Sight", "End Site"),
    ("ROOT Hips", "ROOT", "ROOT Hips"),
])
def test_malformed_files_name_the_line(old, new, needle):
    text = SMALL.replace(old, new, 1)
    e = _err(text)
    n = _line_of(SMALL, needle)
    assert e.field in (f"line {n}", f"line {n + 1}"), (e.field, n, str(e))


def test_hierarchy_keyword_and_single_root():
    e = _err(SMALL.replace("HIERARCHY", "HIERARCH"))
    assert e.field == "line 1"
    two = SMALL.replace("MOTION", "ROOT Other\n{\n OFFSET 0 0 0\n CHANNELS 0\n}\nMOTION")
    e = _err(two)
    assert "single ROOT" in e.expected
    e = _err("")
    assert e.field == "line 1"


def test_load_errors(tmp_path):
    with pytest.raises(BVHError) as ei:
        load_bvh(tmp_path / "missing.bvh")
    assert ei.value.field == "(file)"
    p = tmp_path / "bin.bvh"
    p.write_bytes(b"HIERARCHY\0\x01\x02")
    with pytest.raises(BVHError):
        load_bvh(p)
    p = tmp_path / "ok.bvh"
    p.write_text(SMALL.replace("\n", "\r\n"), newline="")
    assert load_bvh(p).n_frames == 3
    with pytest.raises(BVHError) as ei:
        load_bvh(tmp_path)
    assert ei.value.field == "(file)"


# --------------------------------------------------------------------------- fuzz
_FRAGMENTS = ["{", "}", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "MOTION", "Frames:", "Frame Time:",
              "ROOT", "HIERARCHY", "Xrotation", "Yposition", "3", "-1.5e3", "nan", "\n", " ", "\t", ".", "1e",
              "9999999999999999999999", "\x00", "é", "0", "6", "Frames: 1000000"]


@st.composite
def mutated(draw):
    text = SMALL
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["delete", "insert", "replace", "dup_line", "drop_line", "swap"]))
        n = len(text)
        i = draw(st.integers(0, max(n - 1, 0)))
        if op == "delete":
            j = draw(st.integers(i, min(n, i + 40)))
            text = text[:i] + text[j:]
        elif op == "insert":
            frag = draw(st.one_of(st.sampled_from(_FRAGMENTS), st.text(max_size=6)))
            text = text[:i] + frag + text[i:]
        elif op == "replace":
            frag = draw(st.one_of(st.sampled_from(_FRAGMENTS), st.text(max_size=3)))
            text = text[:i] + frag + text[i + 1:]
        else:
            lines = text.split("\n")
            k = draw(st.integers(0, len(lines) - 1))
            if op == "dup_line":
                lines.insert(k, lines[k])
            elif op == "drop_line":
                del lines[k]
            else:
                m = draw(st.integers(0, len(lines) - 1))
                lines[k], lines[m] = lines[m], lines[k]
            text = "\n".join(lines)
    return text


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_fuzz_mutated_text_raises_only_bvherror(text):
    try:
        b = parse_bvh(text, "fuzz.bvh")
    except BVHError as e:
        assert e.field.startswith("line ") or e.field in ("(file)",), e.field
        return
    assert isinstance(b, BVH)
    assert b.motion.shape == (b.n_frames, b.n_channels)
    assert np.all(np.isfinite(b.motion))
    P = b.forward_kinematics()
    assert P.shape == (b.n_frames, len(b.joints), 3)
