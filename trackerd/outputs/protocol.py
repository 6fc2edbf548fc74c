"""Wire format of the pose stream, schema version 1 (see docs/protocol.md).

Every message is a ZeroMQ multipart message of exactly two frames, ``[topic, payload]``:

* ``topic`` is one of :data:`TOPIC_POSE` (``b"pose"``), :data:`TOPIC_META` (``b"meta"``) or
  :data:`TOPIC_STATS` (``b"stats"``). A SUB socket filters on this first frame (prefix match).
* ``payload`` is one msgpack map. Numeric arrays travel as a map ``{"dtype": "<f4", "shape": [..],
  "data": <bin>}`` (little-endian float32, C order): small (a pose is about 0.9 kB), cheap to encode
  and self-describing, and msgpack readers exist for every language.

The decoder is strict, because a client must never turn a corrupted or foreign message into a pose:
types, shapes, lengths, enumerations, finiteness and the schema version are checked, and anything
wrong raises :class:`~trackerd.errors.DecodeError` naming the field, what was expected and what
arrived. Unknown *extra* keys are ignored, so a publisher may add optional fields without breaking
v1 clients (the versioning rule; removing or changing a field bumps ``v``).

The module holds no state: the publisher (:mod:`trackerd.outputs.publisher`) assigns sequence numbers and
publish times and passes them in.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from trackerd.model.body import BONES, DOF_GROUPS, DOF_NAMES, JOINT_PARENTS, JOINTS, NDOF, NJOINT
from trackerd.errors import DecodeError
from trackerd.records import FrameSet, PoseEstimate

__all__ = ["SCHEMA_VERSION", "TOPIC_POSE", "TOPIC_META", "TOPIC_STATS", "TOPICS", "TRACKING_STATES",
           "SOURCES", "MAX_PAYLOAD", "FrameInfo", "encode_pose", "encode_meta", "encode_stats",
           "meta_message", "decode", "pose_record", "latency_ms"]

SCHEMA_VERSION = 1
TOPIC_POSE = b"pose"
TOPIC_META = b"meta"
TOPIC_STATS = b"stats"
TOPICS = {TOPIC_POSE: "pose", TOPIC_META: "meta", TOPIC_STATS: "stats"}
TRACKING_STATES = ("initializing", "tracking", "lost")
SOURCES = ("live", "replay")
# A v1 pose is < 2 kB even with 16 cameras; anything far larger is not ours (and decoding it would
# only cost memory). Clients also set ZMQ_MAXMSGSIZE to this.
MAX_PAYLOAD = 1 << 20
_ARRAY_DTYPE = "<f4"
_SOURCE = "zmq"      # DecodeError.source for everything decoded off the wire


# --------------------------------------------------------------------------------------------------
# encoding
# --------------------------------------------------------------------------------------------------

@dataclass
class FrameInfo:
    """What the publisher needs to know about the frame set an estimate came from.

    ``t_capture`` holds per-camera capture times in seconds on the wall clock (CLOCK_REALTIME; for a
    replay: replay epoch + PTS), NaN where a camera delivered nothing; ``valid`` says which cameras
    contributed. ``source`` is ``"live"`` or ``"replay"``.
    """

    index: int
    t_capture: list[float]
    valid: list[bool]
    source: str = "live"
    timings: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_frameset(cls, fs: FrameSet) -> "FrameInfo":
        return cls(index=int(fs.index), t_capture=[float(t) for t in fs.t_capture],
                   valid=[bool(v) for v in fs.valid], source=fs.source, timings=dict(fs.timings))

    @property
    def skew_ms(self) -> float:
        ts = [t for t, v in zip(self.t_capture, self.valid) if v and math.isfinite(t)]
        return 0.0 if len(ts) < 2 else (max(ts) - min(ts)) * 1000.0

    @property
    def t_capture_oldest(self) -> float | None:
        """The oldest valid capture time (s): end-to-end latency is measured from it (worst case)."""
        ts = [t for t, v in zip(self.t_capture, self.valid) if v and math.isfinite(t)]
        return min(ts) if ts else None


def _array(a: np.ndarray, shape: tuple[int, ...], name: str) -> dict:
    arr = np.ascontiguousarray(np.asarray(a, dtype=np.float32))
    if arr.shape != shape:
        raise ValueError(f"PoseEstimate.{name}: expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"PoseEstimate.{name}: contains NaN or inf; v1 poses carry finite values only")
    return {"dtype": _ARRAY_DTYPE, "shape": list(shape), "data": arr.astype("<f4", copy=False).tobytes()}


def _opt_float(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _ns(t: float) -> int | None:
    return int(round(t * 1e9)) if t is not None and math.isfinite(t) else None


def latency_ms(t_capture_ns: list[int | None], valid: list[bool], t_publish_ns: int) -> float | None:
    """Capture -> publish latency from the oldest valid capture time, in ms (None: no valid camera)."""
    ts = [t for t, v in zip(t_capture_ns, valid) if v and t is not None]
    return None if not ts else (t_publish_ns - min(ts)) / 1e6


def encode_pose(est: PoseEstimate, info: FrameInfo | FrameSet | None = None, *, seq: int,
                t_publish_ns: int | None = None, timings: dict[str, float] | None = None) -> list[bytes]:
    """Encode one estimate as ``[b"pose", payload]``.

    ``info`` describes the frame set (``None``: one camera per ``est.camera_fitness`` entry, no capture
    times, source ``live``). ``seq`` is the publisher's message counter. ``timings`` (stage -> ms) are
    merged over the frame set's and the estimate's own timings. Raises ``ValueError`` for an estimate
    that cannot be a v1 pose (wrong shapes, NaN joints): that is a programming error upstream, not bad
    wire data.
    """
    if isinstance(info, FrameSet):
        info = FrameInfo.from_frameset(info)
    ncam = len(est.camera_fitness)
    if info is None:
        info = FrameInfo(index=int(est.frame), t_capture=[math.nan] * ncam, valid=[True] * ncam)
    if info.source not in SOURCES:
        raise ValueError(f"FrameInfo.source: expected one of {SOURCES}, got {info.source!r}")
    if len(info.t_capture) != len(info.valid):
        raise ValueError("FrameInfo: t_capture and valid differ in length")
    if est.tracking_state not in TRACKING_STATES:
        raise ValueError(f"PoseEstimate.tracking_state: expected one of {TRACKING_STATES}, got {est.tracking_state!r}")
    t_pub = time.time_ns() if t_publish_ns is None else int(t_publish_ns)
    t_cap = [_ns(t) if v else None for t, v in zip(info.t_capture, info.valid)]
    valid = [bool(v) and t is not None for v, t in zip(info.valid, t_cap)]
    n = len(valid)

    def per_cam(vals, name) -> list:
        if len(vals) != n:
            raise ValueError(f"PoseEstimate.{name}: {len(vals)} values for {n} cameras")
        return [_opt_float(v) for v in vals]

    tim: dict[str, float] = {}
    for src in (info.timings, est.timings, timings or {}):
        for k, v in src.items():
            v = _opt_float(v)
            if v is not None:
                tim[str(k)] = v
    msg = {
        "v": SCHEMA_VERSION,
        "seq": int(seq),
        "frame": int(info.index),
        "source": info.source,
        "t_capture_ns": t_cap,
        "valid": valid,
        "skew_ms": float(info.skew_ms),
        "t_publish_ns": t_pub,
        "latency_ms": latency_ms(t_cap, valid, t_pub),
        "joints": _array(est.joints, (NJOINT, 3), "joints"),
        "state": _array(est.state, (NDOF,), "state"),
        "fitness": _opt_float(est.fitness),
        "camera_fitness": per_cam(est.camera_fitness, "camera_fitness"),
        "camera_overlap": per_cam(est.camera_overlap, "camera_overlap"),
        "tracking_state": est.tracking_state,
        "body": str(est.body),
        "particles": int(est.particles),
        "iterations": int(est.iterations),
        "timings": tim,
    }
    return [TOPIC_POSE, msgpack.packb(msg, use_bin_type=True)]


_DOF_UNITS = ["m" if g == "position" else "rad" for g in DOF_GROUPS]


def meta_message(cameras: list[str], *, body: str = "", source: str = "live",
                 t_publish_ns: int | None = None, extra: dict | None = None) -> dict:
    """The schema description a late joiner needs (published on ``b"meta"`` at 1 Hz and on subscribe)."""
    msg = {
        "v": SCHEMA_VERSION,
        "schema": "trackerd.pose",
        "joint_names": list(JOINTS),
        "bones": [list(b) for b in BONES],
        "joint_parents": list(JOINT_PARENTS),
        "dof_names": list(DOF_NAMES),
        "dof_units": list(_DOF_UNITS),
        "units": {"joints": "m", "state": "m|rad (see dof_units)", "time": "ns since the Unix epoch",
                  "latency": "ms", "timings": "ms"},
        "world_frame": "world, right-handed, Z up, metres",
        "clock": "CLOCK_REALTIME",
        "cameras": [str(c) for c in cameras],
        "body": str(body),
        "source": source,
        "t_publish_ns": time.time_ns() if t_publish_ns is None else int(t_publish_ns),
    }
    if extra:
        msg.update({k: v for k, v in extra.items() if k not in msg})
    return msg


def encode_meta(meta: dict) -> list[bytes]:
    return [TOPIC_META, msgpack.packb(meta, use_bin_type=True)]


def encode_stats(stats: dict) -> list[bytes]:
    """``stats`` must hold at least fps (float), drops (stage -> count), connections (int or None)."""
    msg = {"v": SCHEMA_VERSION, "t_publish_ns": time.time_ns()}
    msg.update(stats)
    return [TOPIC_STATS, msgpack.packb(msg, use_bin_type=True)]


# --------------------------------------------------------------------------------------------------
# decoding (strict)
# --------------------------------------------------------------------------------------------------

def _fail(field: str, expected: str, got: Any) -> DecodeError:
    return DecodeError(_SOURCE, field, expected, got)


def _req(msg: dict, key: str, topic: str) -> Any:
    if key not in msg:
        raise _fail(f"{topic}.{key}", "a required field", "missing")
    return msg[key]


def _int(msg, key, topic, lo=0, hi=2 ** 64 - 1) -> int:
    x = _req(msg, key, topic)
    if type(x) is not int or not lo <= x <= hi:
        raise _fail(f"{topic}.{key}", f"an integer in [{lo}, {hi}]", x)
    return x


def _is_num(x) -> bool:
    return type(x) in (int, float) and math.isfinite(x)


def _num(msg, key, topic, *, optional=False, lo=-math.inf) -> float | None:
    x = _req(msg, key, topic)
    if x is None and optional:
        return None
    if not _is_num(x) or x < lo:
        what = "a finite number" + (f" >= {lo}" if lo > -math.inf else "") + (" or nil" if optional else "")
        raise _fail(f"{topic}.{key}", what, x)
    return float(x)


def _str(msg, key, topic, choices=None) -> str:
    x = _req(msg, key, topic)
    if type(x) is not str or (choices is not None and x not in choices):
        raise _fail(f"{topic}.{key}", f"one of {list(choices)}" if choices else "a string", x)
    return x


def _list(msg, key, topic, n=None) -> list:
    x = _req(msg, key, topic)
    if type(x) is not list or (n is not None and len(x) != n):
        raise _fail(f"{topic}.{key}", "an array" + (f" of {n} items" if n is not None else ""),
                    x if type(x) is not list else f"{len(x)} items")
    return x


def _str_list(msg, key, topic, n=None) -> list[str]:
    xs = _list(msg, key, topic, n)
    for i, s in enumerate(xs):
        if type(s) is not str:
            raise _fail(f"{topic}.{key}[{i}]", "a string", s)
    return xs


def _array_field(msg, key, topic, shape: tuple[int, ...]) -> np.ndarray:
    a = _req(msg, key, topic)
    f = f"{topic}.{key}"
    if type(a) is not dict:
        raise _fail(f, 'a map {"dtype", "shape", "data"}', a)
    if a.get("dtype") != _ARRAY_DTYPE:
        raise _fail(f + ".dtype", repr(_ARRAY_DTYPE), a.get("dtype"))
    if a.get("shape") != list(shape):
        raise _fail(f + ".shape", str(list(shape)), a.get("shape"))
    data = a.get("data")
    nbytes = 4 * int(np.prod(shape))
    if type(data) is not bytes or len(data) != nbytes:
        raise _fail(f + ".data", f"{nbytes} bytes (bin)",
                    f"{len(data)} bytes" if type(data) is bytes else data)
    arr = np.frombuffer(data, dtype="<f4").reshape(shape).astype(np.float32)
    if not np.isfinite(arr).all():
        raise _fail(f + ".data", "finite float32 values", "NaN or inf")
    return arr


def _per_camera(msg, key, topic, n) -> list[float | None]:
    xs = _list(msg, key, topic, n)
    out = []
    for i, x in enumerate(xs):
        if x is not None and not _is_num(x):
            raise _fail(f"{topic}.{key}[{i}]", "a finite number or nil", x)
        out.append(None if x is None else float(x))
    return out


def _decode_pose(m: dict) -> dict:
    t = "pose"
    out: dict[str, Any] = {"topic": t, "v": SCHEMA_VERSION}
    out["seq"] = _int(m, "seq", t)
    out["frame"] = _int(m, "frame", t, hi=2 ** 63 - 1)
    out["source"] = _str(m, "source", t, SOURCES)
    tc = _list(m, "t_capture_ns", t)
    if not 1 <= len(tc) <= 256:
        raise _fail("pose.t_capture_ns", "1 to 256 cameras", f"{len(tc)} items")
    n = len(tc)
    for i, x in enumerate(tc):
        if x is not None and (type(x) is not int or not 0 <= x < 2 ** 63):
            raise _fail(f"pose.t_capture_ns[{i}]", "nil or an integer in [0, 2^63)", x)
    valid = _list(m, "valid", t, n)
    for i, x in enumerate(valid):
        if type(x) is not bool:
            raise _fail(f"pose.valid[{i}]", "a boolean", x)
        if x and tc[i] is None:
            raise _fail(f"pose.t_capture_ns[{i}]", "a capture time for a valid camera", None)
    out["t_capture_ns"] = tc
    out["valid"] = valid
    out["skew_ms"] = _num(m, "skew_ms", t, lo=0.0)
    out["t_publish_ns"] = _int(m, "t_publish_ns", t, hi=2 ** 63 - 1)
    out["latency_ms"] = _num(m, "latency_ms", t, optional=True)
    out["joints"] = _array_field(m, "joints", t, (NJOINT, 3))
    out["state"] = _array_field(m, "state", t, (NDOF,))
    out["fitness"] = _num(m, "fitness", t, optional=True)
    out["camera_fitness"] = _per_camera(m, "camera_fitness", t, n)
    out["camera_overlap"] = _per_camera(m, "camera_overlap", t, n)
    out["tracking_state"] = _str(m, "tracking_state", t, TRACKING_STATES)
    out["body"] = _str(m, "body", t)
    out["particles"] = _int(m, "particles", t, hi=2 ** 31 - 1)
    out["iterations"] = _int(m, "iterations", t, hi=2 ** 31 - 1)
    tim = _req(m, "timings", t)
    if type(tim) is not dict:
        raise _fail("pose.timings", "a map of stage name -> ms", tim)
    for k, v in tim.items():
        if type(k) is not str or not _is_num(v):
            raise _fail(f"pose.timings[{k!r}]", "a string key with a finite number (ms)", v)
    out["timings"] = {k: float(v) for k, v in tim.items()}
    return out


def _decode_meta(m: dict) -> dict:
    t = "meta"
    out: dict[str, Any] = {"topic": t, "v": SCHEMA_VERSION}
    out["schema"] = _str(m, "schema", t, ("trackerd.pose",))
    out["joint_names"] = _str_list(m, "joint_names", t)
    nj = len(out["joint_names"])
    bones = _list(m, "bones", t)
    for i, b in enumerate(bones):
        if type(b) is not list or len(b) != 2 or not all(type(j) is int and 0 <= j < nj for j in b):
            raise _fail(f"meta.bones[{i}]", f"a pair of joint indices in [0, {nj})", b)
    out["bones"] = [tuple(b) for b in bones]
    out["dof_names"] = _str_list(m, "dof_names", t)
    out["dof_units"] = _str_list(m, "dof_units", t, len(out["dof_names"]))
    units = _req(m, "units", t)
    if type(units) is not dict or not all(type(k) is str and type(v) is str for k, v in units.items()):
        raise _fail("meta.units", "a map of string -> string", units)
    out["units"] = units
    out["world_frame"] = _str(m, "world_frame", t)
    out["cameras"] = _str_list(m, "cameras", t)
    out["body"] = _str(m, "body", t)
    out["source"] = _str(m, "source", t, SOURCES)
    out["t_publish_ns"] = _int(m, "t_publish_ns", t, hi=2 ** 63 - 1)
    for k, v in m.items():          # optional extras (joint_parents, clock, publisher info) pass through
        out.setdefault(k, v)
    return out


def _decode_stats(m: dict) -> dict:
    t = "stats"
    out: dict[str, Any] = {"topic": t, "v": SCHEMA_VERSION}
    out["t_publish_ns"] = _int(m, "t_publish_ns", t, hi=2 ** 63 - 1)
    out["fps"] = _num(m, "fps", t, lo=0.0)
    drops = _req(m, "drops", t)
    if type(drops) is not dict or not all(type(k) is str and type(v) is int and v >= 0 for k, v in drops.items()):
        raise _fail("stats.drops", "a map of stage name -> count (integer >= 0)", drops)
    out["drops"] = drops
    c = _req(m, "connections", t)
    if c is not None and (type(c) is not int or c < 0):
        raise _fail("stats.connections", "nil or an integer >= 0", c)
    out["connections"] = c
    for k, v in m.items():
        out.setdefault(k, v)
    return out


_DECODERS = {"pose": _decode_pose, "meta": _decode_meta, "stats": _decode_stats}


def decode(frames: list[bytes]) -> dict:
    """Decode and validate one multipart message; returns a dict with ``"topic"`` and the fields.

    Arrays come back as float32 numpy arrays (``joints`` (16, 3), ``state`` (26,)). Anything malformed
    raises :class:`DecodeError` (``source="zmq"``) and nothing else.
    """
    if not isinstance(frames, (list, tuple)) or len(frames) != 2:
        raise _fail("frames", "2 message frames [topic, payload]",
                    f"{len(frames)} frames" if isinstance(frames, (list, tuple)) else type(frames).__name__)
    topic, payload = frames
    if isinstance(topic, memoryview):
        topic = topic.tobytes()
    if not isinstance(topic, (bytes, bytearray)) or bytes(topic) not in TOPICS:
        raise _fail("topic", "one of " + ", ".join(repr(k) for k in TOPICS), topic)
    name = TOPICS[bytes(topic)]
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise _fail(f"{name}.payload", "bytes", type(payload).__name__)
    if len(payload) > MAX_PAYLOAD:
        raise _fail(f"{name}.payload", f"at most {MAX_PAYLOAD} bytes", f"{len(payload)} bytes")
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:          # truncated, extra bytes, bad UTF-8, too deep, bad ext ...
        raise _fail(f"{name}.payload", "one complete msgpack map",
                    f"{type(e).__name__}: {e}") from None
    if type(m) is not dict:
        raise _fail(f"{name}.payload", "a msgpack map", type(m).__name__)
    v = m.get("v")
    if type(v) is not int or v != SCHEMA_VERSION:
        raise _fail(f"{name}.v", f"schema version {SCHEMA_VERSION}", v)
    return _DECODERS[name](m)


def pose_record(decoded: dict) -> dict:
    """A decoded pose as the record ``PoseEstimate.to_record()`` writes (poses.jsonl lines).

    Values equal the tracker's up to float32 precision of joints and state (about 1e-7 relative).
    """
    if decoded.get("topic") != "pose":
        raise ValueError("pose_record needs a decoded pose message")
    joints = decoded["joints"]
    return {
        "frame": int(decoded["frame"]),
        "joints": {n: [round(float(v), 6) for v in joints[i]] for i, n in enumerate(JOINTS)},
        "state": [round(float(v), 6) for v in decoded["state"]],
        "fitness": decoded["fitness"],
        "camera_fitness": list(decoded["camera_fitness"]),
        "camera_overlap": list(decoded["camera_overlap"]),
        "tracking_state": decoded["tracking_state"],
        "body": decoded["body"],
        "iterations": decoded["iterations"],
        "particles": decoded["particles"],
        "timings": {k: round(float(v), 3) for k, v in decoded["timings"].items()},
    }
