"""Pose stream wire format v1: round trip, strict validation, fuzzing (trackerd.outputs.protocol)."""
from __future__ import annotations

import json
import math
import time

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trackerd.model.body import DOF_NAMES, JOINTS, forward_kinematics, neutral_pose
from trackerd.errors import DecodeError
from trackerd.outputs.protocol import (SCHEMA_VERSION, TOPIC_META, TOPIC_POSE, TOPIC_STATS, FrameInfo, decode,
                               encode_meta, encode_pose, encode_stats, meta_message, pose_record)
from trackerd.records import FrameSet, PoseEstimate


def make_estimate(frame=7, ncam=3, seed=0, f32_exact=False) -> PoseEstimate:
    rng = np.random.default_rng(seed)
    state = neutral_pose(x=0.3, y=-0.2, yaw=0.4)
    state[10] = 0.7          # l_shoulder_flex
    state[21] = 0.5          # l_knee_flex
    joints = forward_kinematics(state[None]).joints[0]
    if f32_exact:            # values a float32 transport carries exactly
        joints = joints.astype(np.float32).astype(np.float64)
        state = state.astype(np.float32).astype(np.float64)
    cf = list(rng.uniform(0, 1, ncam))
    co = list(rng.uniform(0, 1, ncam))
    cf[-1] = float("nan")    # a missing camera
    co[-1] = float("nan")
    return PoseEstimate(frame=frame, state=state, joints=joints, fitness=0.1234, camera_fitness=cf,
                        camera_overlap=co, tracking_state="tracking", body="medium", iterations=10,
                        particles=300, gbest_history=[0.5, 0.2], timings={"pso": 8.25, "upload": 0.5})


def make_info(frame=7, ncam=3, source="replay") -> FrameInfo:
    t = 1_700_000_000.0
    tc = [t + 0.001 * i for i in range(ncam)]
    tc[-1] = float("nan")
    return FrameInfo(index=frame, t_capture=tc, valid=[True] * (ncam - 1) + [False], source=source,
                     timings={"acquisition": 1.5, "processing": 3.25})


def valid_frames() -> list[bytes]:
    return encode_pose(make_estimate(), make_info(), seq=41, t_publish_ns=1_700_000_000_020_000_000)


# ---------------------------------------------------------------------------------------------------
# round trip
# ---------------------------------------------------------------------------------------------------

def test_pose_round_trip_equals_input():
    est, info = make_estimate(), make_info()
    t_pub = 1_700_000_000_020_000_000
    frames = encode_pose(est, info, seq=41, t_publish_ns=t_pub)
    assert frames[0] == TOPIC_POSE and len(frames) == 2
    m = decode(frames)
    assert m["topic"] == "pose" and m["v"] == SCHEMA_VERSION
    assert m["seq"] == 41 and m["frame"] == 7 and m["source"] == "replay"
    np.testing.assert_allclose(m["joints"], est.joints, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(m["state"], est.state, rtol=1e-6, atol=1e-6)
    assert m["joints"].dtype == np.float32 and m["joints"].shape == (16, 3)
    assert m["state"].shape == (26,)
    assert m["fitness"] == pytest.approx(0.1234)
    assert m["camera_fitness"][:2] == pytest.approx(est.camera_fitness[:2]) and m["camera_fitness"][2] is None
    assert m["camera_overlap"][2] is None
    assert m["valid"] == [True, True, False]
    assert m["t_capture_ns"][0] == 1_700_000_000_000_000_000
    assert m["t_capture_ns"][2] is None
    assert m["skew_ms"] == pytest.approx(1.0, abs=1e-3)
    assert m["t_publish_ns"] == t_pub
    # latency from the oldest valid capture: 20 ms
    assert m["latency_ms"] == pytest.approx(20.0, abs=1e-3)
    assert m["tracking_state"] == "tracking" and m["body"] == "medium"
    assert m["particles"] == 300 and m["iterations"] == 10
    assert m["timings"] == {"acquisition": 1.5, "processing": 3.25, "pso": 8.25, "upload": 0.5}


def test_pose_record_matches_to_record():
    est = make_estimate(f32_exact=True)
    est.timings = {"pso": 8.25}
    m = decode(encode_pose(est, FrameInfo(7, [time.time()] * 3, [True, True, True]), seq=0))
    rec = pose_record(m)
    ref = est.to_record()
    # to_record keeps NaN for a missing camera; the wire and pose_record use None (valid JSON)
    ref["camera_fitness"] = [None if v is None or (isinstance(v, float) and math.isnan(v)) else v
                             for v in ref["camera_fitness"]]
    assert rec == ref
    assert list(rec["joints"]) == JOINTS
    json.dumps(rec, allow_nan=False)


def test_encode_from_frameset_and_none():
    est = make_estimate(ncam=2)
    fs = FrameSet(seq=3, index=12, images=[None, None], t_capture=[100.0, float("nan")], valid=[True, False],
                  source="live", timings={"acquisition": 2.0})
    m = decode(encode_pose(est, fs, seq=5, t_publish_ns=100_010_000_000))
    assert m["frame"] == 12 and m["valid"] == [True, False] and m["source"] == "live"
    assert m["latency_ms"] == pytest.approx(10.0)
    m2 = decode(encode_pose(est, None, seq=6))
    assert m2["frame"] == est.frame and m2["latency_ms"] is None and m2["valid"] == [False, False]


def test_message_size_is_small():
    frames = valid_frames()
    assert len(frames[1]) < 1500


def test_encode_rejects_nan_joints_and_bad_shapes():
    est = make_estimate()
    est.joints = est.joints.copy()
    est.joints[3, 1] = np.nan
    with pytest.raises(ValueError, match="joints"):
        encode_pose(est, None, seq=0)
    est = make_estimate()
    est.state = est.state[:20]
    with pytest.raises(ValueError, match="state"):
        encode_pose(est, None, seq=0)
    est = make_estimate(ncam=3)
    with pytest.raises(ValueError, match="camera_fitness"):
        encode_pose(est, make_info(ncam=2), seq=0)
    est = make_estimate()
    est.tracking_state = "happy"
    with pytest.raises(ValueError, match="tracking_state"):
        encode_pose(est, None, seq=0)


def test_meta_and_stats_round_trip():
    meta = meta_message(["cam0", "cam1"], body="slim", source="replay")
    m = decode(encode_meta(meta))
    assert m["topic"] == "meta" and m["joint_names"] == JOINTS and m["dof_names"] == DOF_NAMES
    assert m["cameras"] == ["cam0", "cam1"] and m["source"] == "replay" and m["body"] == "slim"
    assert len(m["bones"]) == 15 and m["dof_units"][0] == "m" and m["dof_units"][3] == "rad"
    assert "Z up" in m["world_frame"]
    s = decode(encode_stats({"fps": 59.9, "drops": {"publish_queue": 2}, "connections": 1, "state": "running"}))
    assert s["topic"] == "stats" and s["fps"] == pytest.approx(59.9) and s["drops"] == {"publish_queue": 2}
    assert s["connections"] == 1 and s["state"] == "running"


def test_unknown_extra_keys_are_ignored():
    m = msgpack.unpackb(valid_frames()[1])
    m["future_field"] = {"x": 1}
    assert decode([TOPIC_POSE, msgpack.packb(m)])["seq"] == 41


# ---------------------------------------------------------------------------------------------------
# strict rejections
# ---------------------------------------------------------------------------------------------------

def _mutated(**changes) -> list[bytes]:
    m = msgpack.unpackb(valid_frames()[1])
    for k, v in changes.items():
        if v is _DELETE:
            del m[k]
        else:
            m[k] = v
    return [TOPIC_POSE, msgpack.packb(m, use_bin_type=True)]


_DELETE = object()


@pytest.mark.parametrize("changes, field", [
    ({"v": 2}, "pose.v"),
    ({"v": True}, "pose.v"),
    ({"seq": -1}, "pose.seq"),
    ({"seq": 1.5}, "pose.seq"),
    ({"seq": _DELETE}, "pose.seq"),
    ({"frame": True}, "pose.frame"),
    ({"source": "live-ish"}, "pose.source"),
    ({"t_capture_ns": []}, "pose.t_capture_ns"),
    ({"t_capture_ns": [1, 2, "x"]}, "pose.t_capture_ns[2]"),
    ({"valid": [True, True]}, "pose.valid"),
    ({"valid": [True, True, True]}, "pose.t_capture_ns[2]"),
    ({"valid": [1, True, False]}, "pose.valid[0]"),
    ({"skew_ms": float("nan")}, "pose.skew_ms"),
    ({"skew_ms": -1.0}, "pose.skew_ms"),
    ({"latency_ms": float("inf")}, "pose.latency_ms"),
    ({"joints": {"dtype": "<f8", "shape": [16, 3], "data": b"\0" * 384}}, "pose.joints.dtype"),
    ({"joints": {"dtype": "<f4", "shape": [15, 3], "data": b"\0" * 180}}, "pose.joints.shape"),
    ({"joints": {"dtype": "<f4", "shape": [16, 3], "data": b"\0" * 191}}, "pose.joints.data"),
    ({"joints": {"dtype": "<f4", "shape": [16, 3], "data": np.full(48, np.nan, "<f4").tobytes()}},
     "pose.joints.data"),
    ({"joints": [0.0] * 48}, "pose.joints"),
    ({"state": {"dtype": "<f4", "shape": [26], "data": "text"}}, "pose.state.data"),
    ({"fitness": "good"}, "pose.fitness"),
    ({"camera_fitness": [0.1, 0.2]}, "pose.camera_fitness"),
    ({"camera_overlap": [0.1, float("nan"), None]}, "pose.camera_overlap[1]"),
    ({"tracking_state": "ok"}, "pose.tracking_state"),
    ({"body": 3}, "pose.body"),
    ({"particles": -5}, "pose.particles"),
    ({"timings": {"pso": "fast"}}, "pose.timings['pso']"),
    ({"timings": [1, 2]}, "pose.timings"),
])
def test_decode_rejects_malformed_fields(changes, field):
    with pytest.raises(DecodeError) as ei:
        decode(_mutated(**changes))
    assert ei.value.field == field
    assert ei.value.source == "zmq"
    assert field in str(ei.value) and "expected" in str(ei.value)


def test_decode_rejects_framing_problems():
    frames = valid_frames()
    for bad, field in [
        (frames[:1], "frames"),
        (frames + [b"x"], "frames"),
        ([b"posex", frames[1]], "topic"),
        ([b"pose", frames[1][:-5]], "pose.payload"),           # truncated msgpack
        ([b"pose", frames[1] + b"\x00"], "pose.payload"),      # trailing bytes
        ([b"pose", msgpack.packb([1, 2, 3])], "pose.payload"),  # not a map
        ([b"pose", b""], "pose.payload"),
        ([b"meta", frames[1]], "meta.schema"),                 # a pose on the meta topic
        ([b"stats", msgpack.packb({"v": 1})], "stats.t_publish_ns"),
        ("not frames", "frames"),
    ]:
        with pytest.raises(DecodeError) as ei:
            decode(bad)
        assert ei.value.field == field, (bad, ei.value)


def test_decode_rejects_huge_payload():
    with pytest.raises(DecodeError) as ei:
        decode([TOPIC_POSE, b"\x00" * (2 << 20)])
    assert ei.value.field == "pose.payload"


# ---------------------------------------------------------------------------------------------------
# fuzzing: random bytes and mutations of a valid message raise DecodeError and nothing else
# ---------------------------------------------------------------------------------------------------

_VALID = valid_frames()
_VALID_META = encode_meta(meta_message(["a", "b", "c"]))
_VALID_STATS = encode_stats({"fps": 30.0, "drops": {}, "connections": None})
_BASES = [_VALID, _VALID_META, _VALID_STATS]


def _decode_or_decodeerror(frames):
    try:
        out = decode(frames)
    except DecodeError:
        return None
    assert isinstance(out, dict) and out["topic"] in ("pose", "meta", "stats")
    return out


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(topic=st.sampled_from([TOPIC_POSE, TOPIC_META, TOPIC_STATS, b"", b"junk"]), payload=st.binary(max_size=600))
def test_fuzz_random_bytes(topic, payload):
    _decode_or_decodeerror([topic, payload])


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(base=st.sampled_from(range(3)), data=st.data())
def test_fuzz_byte_mutations(base, data):
    topic, payload = _BASES[base]
    buf = bytearray(payload)
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["flip", "set", "cut", "insert", "delete"]))
        if not buf:
            break
        i = data.draw(st.integers(0, len(buf) - 1))
        if op == "flip":
            buf[i] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "set":
            buf[i] = data.draw(st.integers(0, 255))
        elif op == "cut":
            del buf[i:]
        elif op == "insert":
            buf[i:i] = data.draw(st.binary(min_size=1, max_size=8))
        else:
            del buf[i:i + data.draw(st.integers(1, 16))]
    _decode_or_decodeerror([topic, bytes(buf)])


_ANY = st.recursive(st.none() | st.booleans() | st.integers(-2 ** 63, 2 ** 64 - 1)
                    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8) | st.binary(max_size=8),
                    lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=6), ch, max_size=4),
                    max_leaves=12)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(base=st.sampled_from(range(3)), data=st.data())
def test_fuzz_structural_mutations(base, data):
    topic, payload = _BASES[base]
    m = msgpack.unpackb(payload)
    keys = sorted(m)
    for _ in range(data.draw(st.integers(1, 3))):
        k = data.draw(st.sampled_from(keys))
        if data.draw(st.booleans()):
            m[k] = data.draw(_ANY)
        elif k in m:
            del m[k]
    _decode_or_decodeerror([topic, msgpack.packb(m, use_bin_type=True)])
