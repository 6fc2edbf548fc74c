"""Reliability: faults injected into a running daemon, each asserting the behaviour and the counters.

Everything here is real: recordings rendered by trackerd.sim.synth (3 cameras, 120x68, 16 frames),
videos re-encoded with cv2.VideoWriter and then cut or overwritten, live cameras through
OpenCVCameraSource with only the VideoCapture replaced by a fake device that can be unplugged, a real
ZeroMQ SUB, real rerun sinks, real subprocesses and signals. CPU only, tiny swarms (16 particles x 2
iterations). docs/reliability.md lists each test with the behaviour it proves.
"""
from __future__ import annotations

import json
import math
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
import zmq

from trackerd.outputs import protocol
from trackerd.capture.acquisition import AcquisitionManager
from trackerd.config import config_from_dict
from trackerd.capture.ringbuffer import RingBuffer
from trackerd.daemon.pipeline import Pipeline
from trackerd.daemon.runner import run_pipeline
from trackerd.capture.sources import OpenCVCameraSource, SyntheticSource
from trackerd.outputs.timing import read_log, summarize

from tiny import env_for_subprocess, pipeline_doc, read_jsonl, tiny_recording, tiny_tracker

ROOT = Path(__file__).resolve().parent.parent
FRAMES = 16
SIZE = (120, 68)
TINY_TRACKER = tiny_tracker(5)
pytestmark = pytest.mark.timeout(60)


# ============================================================================================ fixtures
@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A 3-camera 120x68 synthetic recording of FRAMES frames at 25 fps (mp4v), with plates."""
    return tiny_recording(tmp_path_factory.mktemp("rel") / "rec", FRAMES, size=SIZE)


@pytest.fixture(scope="module")
def avi_recording(recording, tmp_path_factory) -> Path:
    """The same recording re-encoded as MJPG AVI (an index and per-frame chunks that can be damaged)."""
    out = tmp_path_factory.mktemp("rel") / "avi"
    out.mkdir()
    man = yaml.safe_load((recording / "manifest.yaml").read_text())
    for cam in man["cameras"]:
        cap = cv2.VideoCapture(str(recording / cam["video"]))
        name = f"{cam['name']}.avi"
        wr = cv2.VideoWriter(str(out / name), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, SIZE)
        n = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            wr.write(img)
            n += 1
        wr.release()
        cap.release()
        assert n == FRAMES
        cam["video"] = name
        shutil.copy(recording / cam["background"], out / cam["background"])
    shutil.copy(recording / man["calibration"], out / man["calibration"])
    man.pop("ground_truth", None)
    (out / "manifest.yaml").write_text(yaml.safe_dump(man))
    return out


@pytest.fixture(scope="module")
def camera_frames(recording) -> dict[str, list[np.ndarray]]:
    """Every decoded frame of every camera of the recording (what the fake devices deliver)."""
    from trackerd.formats.recording import Recording

    rec = Recording.open(recording)
    per = {n: [] for n in rec.camera_names}
    for imgs in rec.iter_frames():
        for n, im in zip(rec.camera_names, imgs):
            per[n].append(im)
    return per


def copy_recording(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def base_doc(recording: Path, tmp: Path, **over) -> dict:
    return pipeline_doc(recording, tmp, TINY_TRACKER, SIZE, **over)


class Subscriber:
    """A SUB socket on its own thread collecting decoded messages (pose, meta, stats)."""

    def __init__(self, endpoint: str, *, read: bool = True, rcvhwm: int = 1000, rcvbuf: int | None = None,
                 curve: tuple[bytes, bytes, bytes] | None = None):
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.SUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVHWM, rcvhwm)
        if rcvbuf:
            self.sock.setsockopt(zmq.RCVBUF, rcvbuf)
        if curve is not None:
            pub, sec, server = curve
            self.sock.curve_publickey, self.sock.curve_secretkey, self.sock.curve_serverkey = pub, sec, server
        self.sock.setsockopt(zmq.SUBSCRIBE, b"")
        self.sock.connect(endpoint)
        self.poses: list[dict] = []
        self.meta = threading.Event()
        self.bad = 0
        self._read = threading.Event()
        if read:
            self._read.set()
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self):
        while not self._stop.is_set():
            if not self._read.is_set():
                self._stop.wait(0.02)
                continue
            if not self.sock.poll(20):
                continue
            try:
                m = protocol.decode(self.sock.recv_multipart())
            except Exception:
                self.bad += 1
                continue
            if m["topic"] == "pose":
                m["t_recv"] = time.monotonic()
                self.poses.append(m)
            elif m["topic"] == "meta":
                self.meta.set()

    def wait_meta(self, timeout=10.0) -> bool:
        return self.meta.wait(timeout)

    def resume(self):
        self._read.set()

    def close(self):
        self._stop.set()
        self._th.join(2.0)
        self.sock.close(linger=0)
        self.ctx.term()


# ============================================================================================ helpers
def run_with_subscriber(cfg, *, sub_kw=None, wait_meta=True, on_estimate=None, until=None, viewer=None):
    """Start a pipeline with sources held, connect a Subscriber, release, run to the end (or until
    ``until(pipe)`` is true), stop. Returns (reason, stats, subscriber, pipeline)."""
    pipe = Pipeline(cfg, on_estimate=on_estimate, viewer=viewer).start(hold_sources=True)
    sub = Subscriber(pipe.publisher.endpoint, **(sub_kw or {}))
    try:
        if wait_meta:
            assert sub.wait_meta(), "no meta from the publisher"
        pipe.release_sources()
        stop = threading.Event()
        if until is not None:
            def watch():
                while not stop.is_set():
                    if until(pipe):
                        stop.set()
                    time.sleep(0.02)
            threading.Thread(target=watch, daemon=True).start()
        reason = pipe.run_until(stop)
        stop.set()
        st = pipe.stop()
        time.sleep(0.2)          # the last messages reach the subscriber
    finally:
        pipe.stop()
        sub.close()
    return reason, st, sub, pipe


def p99(values) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), 99))


# ============================================================================================ A/B: cameras
def test_truncated_video_mid_stream_tracking_continues_with_camera_flagged(avi_recording, tmp_path):
    """One camera's file is cut at 50%: that camera ends with an error, every frame set is still
    tracked and published, and the published ``valid`` mask says which camera is missing."""
    rec = copy_recording(avi_recording, tmp_path / "rec")
    cam2 = rec / "cam2.avi"
    data = cam2.read_bytes()
    cam2.write_bytes(data[: len(data) // 2])
    cfg = config_from_dict(base_doc(rec, tmp_path, sources={"timeout_ms": 2000}), source="<test>")
    reason, st, sub, pipe = run_with_subscriber(cfg)
    assert reason == "eos", pipe.failure
    assert st.produced == st.tracked == st.published == FRAMES and st.drops_total == 0
    poses = sub.poses
    assert [p["frame"] for p in poses] == list(range(FRAMES))
    lost = [p["frame"] for p in poses if not p["valid"][1]]
    assert lost and lost == list(range(lost[0], FRAMES)), lost        # from the cut to the end
    for p in poses:
        assert p["valid"][0] and p["valid"][2]
        if not p["valid"][1]:
            assert p["t_capture_ns"][1] is None and p["camera_fitness"][1] is None
        assert np.isfinite(p["joints"]).all()
    cams = pipe.acquisition.camera_status()
    assert cams[1]["state"] == "error" and cams[1]["read_errors"] == 1 and "truncated" in cams[1]["error"]
    assert cams[1]["missing"] == len(lost) and st.incomplete_sets == len(lost)
    assert cams[0]["state"] == cams[2]["state"] == "eos"
    assert not st.errors


def test_corrupt_bytes_mid_stream(avi_recording, tmp_path):
    """6 kB of random bytes over the middle of one camera's file (frame chunks and their headers):
    the demuxer loses sync, that camera ends with 'truncated or corrupt' and is flagged; the other
    cameras carry on. Flipped bits inside one frame's JPEG data (camera 1) decode with concealment
    and keep the camera valid. (A flip that makes a frame undecodable -- e.g. its Huffman table --
    ends that camera like a cut, as trackerd.capture.sources documents.) Nothing crashes either way."""
    rec = copy_recording(avi_recording, tmp_path / "rec")
    d = bytearray((rec / "cam3.avi").read_bytes())
    a = len(d) // 2
    d[a:a + 6000] = np.random.default_rng(1).integers(0, 256, 6000, dtype=np.uint8).tobytes()
    (rec / "cam3.avi").write_bytes(bytes(d))
    d1 = bytearray((rec / "cam1.avi").read_bytes())
    for k in range(len(d1) // 2, len(d1) // 2 + 400, 7):        # inside one frame's JPEG data
        d1[k] ^= 0xFF
    (rec / "cam1.avi").write_bytes(bytes(d1))
    cfg = config_from_dict(base_doc(rec, tmp_path, sources={"timeout_ms": 2000}), source="<test>")
    reason, st, sub, pipe = run_with_subscriber(cfg)
    assert reason == "eos", pipe.failure
    assert st.tracked == FRAMES and st.drops_total == 0 and not st.errors
    assert all(p["valid"][0] and p["valid"][1] for p in sub.poses)
    bad = [p["frame"] for p in sub.poses if not p["valid"][2]]
    assert bad and bad[-1] == FRAMES - 1
    cams = pipe.acquisition.camera_status()
    assert cams[2]["state"] == "error" and "corrupt" in cams[2]["error"] and cams[2]["missing"] == len(bad)
    assert cams[0]["state"] == "eos" and cams[0]["read_errors"] == 0


class FakeDevices:
    """Fake V4L2 cameras behind OpenCVCameraSource: ``VideoCapture``'s interface (isOpened, grab,
    retrieve, get, set, release) over the recording's frames, all cameras ticking on one 25 fps clock.
    ``unplug(dev)``: grab() fails and opening fails, like a USB camera pulled out; ``plug(dev)``
    brings it back."""

    def __init__(self, frames: dict[str, list[np.ndarray]], devices: dict[str, str], fps: float = 25.0):
        self.frames = {devices[n]: f for n, f in frames.items()}
        self.fps = fps
        self.t0 = time.monotonic()
        self.unplugged: set[str] = set()
        self.opens: dict[str, int] = {d: 0 for d in self.frames}
        self.lock = threading.Lock()

    def unplug(self, dev):
        with self.lock:
            self.unplugged.add(dev)

    def plug(self, dev):
        with self.lock:
            self.unplugged.discard(dev)

    def open(self, source: OpenCVCameraSource):
        return _FakeCapture(self, str(source.device))


class _FakeCapture:
    def __init__(self, rig: FakeDevices, dev: str):
        self.rig, self.dev = rig, dev
        with rig.lock:
            self.opened = dev in rig.frames and dev not in rig.unplugged
            if self.opened:
                rig.opens[dev] += 1
        self.n = None

    def isOpened(self):
        return self.opened

    def grab(self):
        with self.rig.lock:
            gone = self.dev in self.rig.unplugged
        if not self.opened or gone:
            self.opened = False
            time.sleep(0.005)
            return False
        now = time.monotonic()
        n = math.floor((now - self.rig.t0) * self.rig.fps) + 1
        time.sleep(max(0.0, self.rig.t0 + n / self.rig.fps - now))
        self.n = n
        return True

    def retrieve(self):
        fr = self.rig.frames[self.dev]
        return True, fr[self.n % len(fr)].copy()

    def get(self, prop):
        return 0.0

    def set(self, prop, value):
        return True

    def release(self):
        self.opened = False


def live_doc(recording: Path, tmp: Path, names, plates: Path) -> dict:
    doc = base_doc(recording, tmp, sources={"cameras": [{"name": n, "device": f"/dev/video{90 + i}"}
                                                        for i, n in enumerate(names)], "fps": 25.0},
                   ring_buffer={"policy": "live", "capacity": 2}, calibration=str(recording / "calibration.toml"),
                   body={"preset": "medium"})
    doc.pop("recording")
    doc["processing"] = {**doc["processing"], "plates": str(plates)}
    return doc


@pytest.fixture
def plates(recording, tmp_path) -> Path:
    d = tmp_path / "plates"
    d.mkdir()
    for p in recording.glob("*_bg.png"):
        shutil.copy(p, d / (p.name[:-7] + ".png"))
    return d


def test_live_camera_unplugged_then_back_rejoins_with_backoff(recording, camera_frames, plates, tmp_path,
                                                              monkeypatch):
    """A live camera (OpenCVCameraSource) disappears for 1 s: poses keep coming from the two others
    with that camera flagged invalid (no stale frame republished), the source retries with capped
    exponential back-off and rejoins the solve when the device is back; nothing crashes."""
    names = list(camera_frames)
    devs = {n: f"/dev/video{90 + i}" for i, n in enumerate(names)}
    fake = FakeDevices(camera_frames, devs)
    monkeypatch.setattr(OpenCVCameraSource, "_open", lambda self: fake.open(self))
    cfg = config_from_dict(live_doc(recording, tmp_path, names, plates), source="<test>")
    marks: dict[str, float] = {}
    states: list[str] = []

    def scenario(pipe):
        el = time.monotonic() - pipe._started_at
        states.append(pipe.acquisition.camera_status()[1]["state"])
        if "unplug" not in marks and el > 1.5:
            fake.unplug(devs[names[1]])
            marks["unplug"] = time.monotonic()
        elif "unplug" in marks and "plug" not in marks and time.monotonic() - marks["unplug"] > 1.0:
            fake.plug(devs[names[1]])
            marks["plug"] = time.monotonic()
        return "plug" in marks and time.monotonic() - marks["plug"] > 2.5

    reason, st, sub, pipe = run_with_subscriber(cfg, until=scenario)
    assert reason == "stopped", pipe.failure
    src = pipe.rig.sources[1]
    assert src.open_failures >= 1 and src.reconnects >= 1 and src.read_errors >= 3
    assert fake.opens[devs[names[1]]] >= 2                  # opened again after the outage
    poses = sub.poses
    t_un, t_pl = marks["unplug"], marks["plug"]
    during = [p for p in poses if t_un + 0.3 < p["t_recv"] < t_pl]
    before = [p for p in poses if p["t_recv"] < t_un - 0.1]
    after = [p for p in poses if p["t_recv"] > t_pl]
    # tracking continues on the remaining cameras during the outage, the missing camera flagged
    assert len(during) >= 0.5 * 25 * 0.7, (len(during), len(poses))
    assert all(not p["valid"][1] and p["t_capture_ns"][1] is None for p in during)
    assert all(p["valid"][0] and p["valid"][2] for p in during)
    assert before and sum(p["valid"][1] for p in before) >= 0.8 * len(before)
    # back in the solve: within back-off (0.25 -> 0.5 -> 1 s) after the device returned
    back = [p["t_recv"] for p in after if p["valid"][1]]
    assert back, "camera never rejoined"
    assert back[0] - t_pl < 1.5, back[0] - t_pl
    assert sum(p["valid"][1] for p in after if p["t_recv"] > back[0]) >= 0.8 * len(
        [p for p in after if p["t_recv"] > back[0]])
    # reported: the camera went lagging/silent and came back ok; counters say what was missing
    assert {"lagging", "silent"} & set(states) and states[-1] == "ok"
    assert pipe.acquisition.missing[1] >= len(during) and st.incomplete_sets >= len(during)
    seqs = [p["seq"] for p in poses]
    assert seqs == sorted(seqs)
    assert not st.errors and pipe.failure is None


def test_live_camera_gone_for_good_gives_up_after_max_reconnects(recording, camera_frames, plates, tmp_path, monkeypatch):
    """A live device whose reads start failing and never recover (``max_reconnects`` exhausted) ends
    that camera with an error ('gave up'), the pipeline keeps tracking the others."""
    names = list(camera_frames)
    devs = {n: f"/dev/video{90 + i}" for i, n in enumerate(names)}
    fake = FakeDevices(camera_frames, devs)
    orig_init = OpenCVCameraSource.__init__

    def init(self, *a, **kw):
        kw.update(backoff_s=(0.05, 0.1), max_reconnects=3)
        orig_init(self, *a, **kw)

    monkeypatch.setattr(OpenCVCameraSource, "__init__", init)
    monkeypatch.setattr(OpenCVCameraSource, "_open", lambda self: fake.open(self))
    cfg = config_from_dict(live_doc(recording, tmp_path, names, plates), source="<test>")
    t = {}

    def scenario(pipe):
        now = time.monotonic()
        if "unplug" not in t and now - pipe._started_at > 1.0:
            fake.unplug(devs[names[2]])
            t["unplug"] = now
        if "unplug" not in t or now - t["unplug"] < 2.0:
            return False
        # at least 2 s after the unplug, and enough poses after the give-up window to judge (a loaded
        # machine tracks fewer per second), at most 12 s
        t.setdefault("published_at_2s", pipe._published)
        return pipe._published - t["published_at_2s"] >= 10 or now - t["unplug"] > 12.0

    reason, st, sub, pipe = run_with_subscriber(cfg, until=scenario)
    assert reason == "stopped"
    src = pipe.rig.sources[2]
    assert src.reconnects == 3 and "gave up" in src.error and src.finished
    assert pipe.acquisition.camera_status()[2]["state"] == "error"
    late = [p for p in sub.poses if p["t_recv"] > t["unplug"] + 1.0]
    assert len(late) >= 8 and all(p["valid"][:2] == [True, True] and not p["valid"][2] for p in late)


def test_camera_clock_drift_is_detected_and_sets_stay_within_tolerance():
    """Timestamp mode, camera 2's clock runs 4% slow (it delivers 96 frames while the others deliver
    100): sets pair by capture time, never by index; every camera in a set is within the tolerance of
    the others; the drifting camera is left out (incomplete set, out_of_sync / unpaired counted)
    where no frame of it is close enough; the skew is reported per set and as max/mean."""
    fps, n, tol_ms = 100.0, 100, 3.0
    base = time.time()
    img = np.zeros((8, 8, 3), np.uint8)

    def gen(period):
        return lambda i: (img, base + i * period) if base + i * period < base + n / fps else None

    periods = [1 / fps, 1 / fps, 1 / fps * 1.04]
    sources = [SyntheticSource(gen(p), c, fps=1 / p, pacing="realtime", live=True) for c, p in enumerate(periods)]
    ring = RingBuffer(256, "lossless")
    mgr = AcquisitionManager(sources, mode="timestamp", tolerance_ms=tol_ms, timeout_ms=100, ring=ring)
    mgr.start()
    sets = []
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        fs = ring.get(timeout=0.2)
        if fs is None:
            if ring.closed and len(ring) == 0:
                break
            continue
        sets.append(fs)
    st = mgr.status()
    mgr.stop()
    assert len(sets) >= 95
    for fs in sets:
        ts = [t for t, v in zip(fs.t_capture, fs.valid) if v]
        assert max(ts) - min(ts) <= tol_ms / 1000 + 1e-9          # assembled within tolerance
        assert fs.skew_ms == pytest.approx((max(ts) - min(ts)) * 1000, abs=1e-6)
    with_2 = [fs for fs in sets if fs.valid[2]]
    without_2 = [fs for fs in sets if not fs.valid[2] and fs.valid[0]]
    # the drift grows by 0.04 periods per frame: camera 2 pairs while within 3 ms of the grid
    assert len(with_2) >= 40 and len(without_2) >= 15
    errs = [abs(fs.t_capture[2] - fs.t_capture[0]) * 1000 for fs in with_2 if fs.valid[0]]
    assert max(errs) <= tol_ms and max(errs) > 1.0         # the drift is visible in the skew
    assert st["incomplete"] >= len(without_2) and st["skew_ms_max"] == pytest.approx(max(errs), abs=1e-3)
    cam2 = st["cameras"][2]
    assert cam2["missing"] >= len(without_2) and cam2["missing"] + cam2["used"] == len(sets)
    # never paired by index: the frame of camera 2 used in a set is the nearest in time, not #index
    idx_pairs = sum(1 for fs in with_2 if abs(fs.t_capture[2] - (base + fs.index * periods[2])) < 1e-9
                    and fs.index > 30)
    assert idx_pairs == 0


# ============================================================================================ E: subscribers
def _latency_run(recording, tmp, frames=120, sub_kw=None, vanish_after=None, viewer=None, hwm=100):
    """A lossless looped replay of ``frames`` sets; returns (stats, timing summary, subscriber, pipe)."""
    tmp.mkdir(parents=True, exist_ok=True)
    doc = base_doc(recording, tmp, sources={"loop": True, "max_frames": frames},
                   publisher={"hwm": hwm})
    cfg = config_from_dict(doc, source="<test>")
    pipe = Pipeline(cfg, viewer=viewer).start(hold_sources=True)
    sub = Subscriber(pipe.publisher.endpoint, **(sub_kw or {})) if sub_kw is not None else None
    try:
        if sub is not None and (sub_kw or {}).get("read", True):
            assert sub.wait_meta()
        elif sub is not None:
            time.sleep(0.3)                      # connected, subscribed, never reading
        pipe.release_sources()
        stop = threading.Event()
        if vanish_after is not None:
            def vanish():
                while len(sub.poses) < vanish_after and not stop.is_set():
                    time.sleep(0.005)
                sub.close()                      # the subscriber process goes away mid-stream
            threading.Thread(target=vanish, daemon=True).start()
        reason = pipe.run_until(stop)
        stop.set()
        st = pipe.stop()
    finally:
        pipe.stop()
    assert reason == "eos", pipe.failure
    return st, summarize(tmp / "timing.jsonl"), sub, pipe


def test_slow_stalled_and_vanished_subscribers_do_not_change_tracking_latency(recording, tmp_path, monkeypatch):
    """Estimation and publish p99 (timing log) with no subscriber, a subscriber that never reads
    (RCVHWM 1, SNDHWM 2, 4 kB kernel buffers) and one that disappears mid-stream: every frame set is tracked and published, publish never blocks, and what the
    slow client misses is counted as seq gaps at the client."""
    runs = {}
    runs["none"] = _latency_run(recording, tmp_path / "none", sub_kw=None)
    # Linux autotunes TCP send buffers up to megabytes (hundreds of poses): bound the daemon's kernel
    # buffer to 4 kB (Publisher(sndbuf=...)) so the stall reaches libzmq's HWM within the run
    import trackerd.outputs.publisher as publisher_mod
    orig_init = publisher_mod.Publisher.__init__
    monkeypatch.setattr(publisher_mod.Publisher, "__init__",
                        lambda self, *a, **kw: orig_init(self, *a, **{**kw, "sndbuf": 4096}))
    runs["stalled"] = _latency_run(recording, tmp_path / "stalled", hwm=2, frames=300,
                                   sub_kw={"read": False, "rcvhwm": 1, "rcvbuf": 2048})
    monkeypatch.setattr(publisher_mod.Publisher, "__init__", orig_init)
    runs["vanished"] = _latency_run(recording, tmp_path / "vanished", sub_kw={}, vanish_after=10)
    base = runs["none"][1]["stages"]
    figures = {}
    for name, (st, summ, sub, pipe) in runs.items():
        n = 300 if name == "stalled" else 120
        assert st.produced == st.tracked == st.published == n, (name, st.as_dict())
        assert pipe.publisher.stats().dropped_queue == 0 and pipe.publisher.stats().send_errors == 0
        s = summ["stages"]
        figures[name] = {k: round(s[k]["p99"], 3) for k in ("estimation", "publish")}
        # publishing is a non-blocking send: whatever the client does, publish and estimation p99 stay
        # within noise of the run without subscriber (2 busy cores: allow 2x + 5 ms), never a frame period
        assert s["publish"]["p99"] < 2.0 * base["publish"]["p99"] + 5.0, (name, figures)
        assert s["publish"]["max"] < 40.0, (name, s["publish"])
        assert s["estimation"]["p99"] < 2.0 * base["estimation"]["p99"] + 10.0, (name, figures)
    st, summ, sub, pipe = runs["stalled"]
    sub.resume()                                 # the stalled client wakes up: it got a fraction
    time.sleep(0.3)
    got = [p["seq"] for p in sub.poses]
    sub.close()
    assert len(got) < 300 // 2                  # SNDHWM 2 + 4 kB socket buffers: most is dropped
    gaps = sum(b - a - 1 for a, b in zip(got, got[1:])) + (got[0] if got else 0) + (299 - got[-1] if got else 300)
    assert gaps == 300 - len(got) > 0           # every missed pose is visible as a gap in seq
    print(f"stalled subscriber received {len(got)} of 300 poses; {gaps} visible as seq gaps")
    print("p99 ms by subscriber case:", figures)


def test_rerun_viewer_dead_address_or_paused_does_not_block_tracking(recording, tmp_path):
    """rerun sinks that go nowhere: a gRPC 'connect' to a port nobody listens on, and a viewer whose
    logging thread is paused (queue full). Tracking still publishes every frame set, the viewer
    drops (counted) instead of blocking, and estimation p99 stays put."""
    from trackerd.model.body import get_body
    from trackerd.formats.recording import Recording
    from trackerd.outputs.viewer import RerunViewer

    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    dead_port = s.getsockname()[1]
    s.close()                                    # nothing listens there now
    cams = Recording.open(recording).cameras
    base = _latency_run(recording, tmp_path / "base", frames=60)
    dead = RerunViewer(cams, get_body("medium"), sink="connect",
                       target=f"rerun+http://127.0.0.1:{dead_port}/proxy", queue_size=4)
    paused = RerunViewer(cams, get_body("medium"), sink="memory", queue_size=4)
    paused._running.clear()                      # the logging thread is stuck (a frozen viewer)
    out = {}
    try:
        for name, viewer in (("dead", dead), ("paused", paused)):
            t0 = time.monotonic()
            out[name] = _latency_run(recording, tmp_path / name, frames=60, viewer=viewer)
            out[name] += (time.monotonic() - t0,)
    finally:
        paused._running.set()
    b = base[1]["stages"]
    for name, (st, summ, _, pipe, wall) in out.items():
        assert st.tracked == st.published == 60, name
        s = summ["stages"]
        assert s["estimation"]["p99"] < 2.0 * b["estimation"]["p99"] + 10.0, (name, s["estimation"], b["estimation"])
        assert s["publish"]["p99"] < 2.0 * b["publish"]["p99"] + 5.0
        assert wall < 20.0
    assert paused.dropped >= 60 - 4 - 1 and paused.submitted == 60
    assert dead.submitted == 60 and dead.dropped + dead.accepted == 60


# ============================================================================================ D: devices
def _engine_patch(monkeypatch, fn):
    """Wrap SwarmEngine.run_frame of the *tracking* swarm (16 particles, not the init swarm)."""
    from trackerd.track.engine import SwarmEngine

    orig = SwarmEngine.run_frame
    calls = {"n": 0}

    def run_frame(self):
        if self.P != TINY_TRACKER["particles"]:
            return orig(self)
        calls["n"] += 1
        return fn(self, orig, calls["n"])

    monkeypatch.setattr(SwarmEngine, "run_frame", run_frame)
    return calls


def test_kernel_launch_failure_drops_the_frame_and_continues(recording, tmp_path, monkeypatch, caplog):
    """A kernel launch that fails now and then (RuntimeError from the PSO step, as Warp raises for a
    CUDA error): that frame set is dropped and counted as failed, logged with the reason, and the
    pipeline goes on."""
    def flaky(self, orig, n):
        if n % 4 == 0:
            raise RuntimeError("Warp CUDA error 719: unspecified launch failure (injected)")
        return orig(self)

    calls = _engine_patch(monkeypatch, flaky)
    cfg = config_from_dict(base_doc(recording, tmp_path), source="<test>")
    with caplog.at_level("ERROR", logger="trackerd.daemon.pipeline"):
        res = run_pipeline(cfg, notify=False)
    st = res.stats
    failed = calls["n"] // 4
    assert res.reason == "eos" and failed >= 2
    assert st.errors.get("estimation") == failed and st.drops["failed"] == failed
    assert st.tracked == FRAMES - failed and st.tracked + st.drops_total == st.produced == FRAMES
    assert len(read_jsonl(tmp_path / "poses.jsonl")) == st.tracked
    assert any("estimation of frame" in r.message and "launch failure" in (r.exc_text or "") for r in caplog.records)


_FAILING_RUN = r"""
import sys
from trackerd.track import engine as pso
def run_frame(self):
    raise RuntimeError("Warp CUDA error 999: unknown error (injected: GPU fell off the bus)")
pso.SwarmEngine.run_frame = run_frame
from trackerd.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_persistent_kernel_failure_exits_nonzero_with_the_reason(recording, tmp_path):
    """Every PSO step fails: the daemon stops after 25 failures in a row and exits 1 (systemd
    restarts it) with the reason on its output -- it never hangs."""
    cfgfile = tmp_path / "c.yaml"
    cfgfile.write_text(yaml.safe_dump(base_doc(recording, tmp_path, sources={"loop": True})))
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", _FAILING_RUN, "run", "-c", str(cfgfile)], env=env_for_subprocess(),
                       capture_output=True, text=True, timeout=45)
    elapsed = time.monotonic() - t0
    out = r.stdout + r.stderr
    assert r.returncode == 1, out[-3000:]
    assert "estimations in a row failed" in out and "GPU fell off the bus" in out
    assert elapsed < 30
    assert not read_jsonl(tmp_path / "poses.jsonl") if (tmp_path / "poses.jsonl").exists() else True


def test_gpu_missing_subprocess_fallback_or_clear_exit(recording, tmp_path):
    """CUDA_VISIBLE_DEVICES='' (no GPU visible): with --fallback-to-cpu the replay runs on the CPU and
    says so; without it the daemon exits 1 naming the device and the option, in seconds."""
    env = env_for_subprocess(CUDA_VISIBLE_DEVICES="")
    cfgfile = tmp_path / "c.yaml"
    cfgfile.write_text(yaml.safe_dump({"tracker": TINY_TRACKER, "body": {"preset": "recording"},
                                       "processing": {"tracking_size": list(SIZE)}}))
    cmd = [sys.executable, "-m", "trackerd", "replay", str(recording), "-c", str(cfgfile), "--speed", "max",
           "--frames", "4", "--device", "cuda:0", "--endpoint", "tcp://127.0.0.1:*"]
    r = subprocess.run(cmd + ["--fallback-to-cpu"], env=env, capture_output=True, text=True, timeout=45)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "GPU MISSING" in r.stdout and "4 tracked" in r.stdout
    t0 = time.monotonic()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=45)
    assert r.returncode == 1 and "cuda:0" in r.stderr and "fallback_to_cpu" in r.stderr, r.stderr[-2000:]
    assert time.monotonic() - t0 < 20


# ============================================================================================ pose sanity
@pytest.mark.parametrize("fault", ["nan", "outside"])
def test_nan_or_out_of_volume_pose_is_flagged_and_reinitialised(recording, tmp_path, monkeypatch, fault):
    """The swarm returns a NaN pose (or one 40 m away, outside the capture volume) for one frame:
    that frame is published as ``lost`` holding the last good pose (finite, never NaN), the next
    frame re-initialises, tracking resumes; no encode error, no crash."""
    hit = {}

    def poison(self, orig, n):
        r = orig(self)
        if n == 4:
            r.state = r.state.copy()
            if fault == "nan":
                r.state[5] = np.nan
                r.fitness = float("nan")
            else:
                r.state[0] = 40.0
            hit["n"] = n
        return r

    _engine_patch(monkeypatch, poison)
    cfg = config_from_dict(base_doc(recording, tmp_path), source="<test>")
    reason, st, sub, pipe = run_with_subscriber(cfg)
    assert reason == "eos" and hit and st.tracked == st.published == FRAMES
    assert pipe.publisher.stats().encode_errors == 0
    poses = sub.poses
    states = [p["tracking_state"] for p in poses]
    k = states.index("lost")
    assert states.count("lost") == 1 and k > 0
    assert states[k + 1] == "initializing" and "tracking" in states[k + 2:]
    lost, prev = poses[k], poses[k - 1]
    assert np.isfinite(lost["state"]).all() and np.isfinite(lost["joints"]).all()
    np.testing.assert_allclose(lost["state"], prev["state"], atol=1e-5)   # the last good pose, held
    assert abs(float(lost["state"][0])) < 10.0
    recs = read_jsonl(tmp_path / "poses.jsonl")
    assert [r["tracking_state"] for r in recs] == states


# ============================================================================================ H: signals
def _replay_proc(recording, tmp, extra=()):
    cfgfile = tmp / "replay.yaml"
    if not cfgfile.exists():
        cfgfile.write_text(yaml.safe_dump({"tracker": TINY_TRACKER, "body": {"preset": "recording"},
                                           "processing": {"tracking_size": list(SIZE)}}))
    cmd = [sys.executable, "-m", "trackerd", "replay", str(recording), "-c", str(cfgfile),
           "--poses", str(tmp / "poses.jsonl"), "--timing", str(tmp / "timing.jsonl"),
           "--endpoint", "tcp://127.0.0.1:*", *extra]
    return subprocess.Popen(cmd, env=env_for_subprocess(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _wait_lines(path: Path, n: int, proc, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if path.exists() and path.read_bytes().count(b"\n") >= n:
            return True
        time.sleep(0.02)
    return False


def _all_lines_json(path: Path) -> list[dict]:
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    if lines and lines[-1] == b"":
        lines = lines[:-1]
    return [json.loads(x) for x in lines]          # raises on any partial or corrupt line


@pytest.mark.parametrize("sig,seed", [(signal.SIGTERM, 1), (signal.SIGTERM, 2), (signal.SIGINT, 3)])
def test_sigterm_sigint_at_a_random_point_leave_complete_files(recording, tmp_path, sig, seed):
    proc = _replay_proc(recording, tmp_path, ["--loop"])
    try:
        assert _wait_lines(tmp_path / "poses.jsonl", 1, proc), proc.communicate(timeout=5)[0][-3000:]
        time.sleep(random.Random(seed).uniform(0.0, 1.5))
        t0 = time.monotonic()
        proc.send_signal(sig)
        out = proc.communicate(timeout=15)[0]
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out[-3000:]
    assert elapsed < 3.0
    assert f"{signal.Signals(sig).name} received" in out
    poses = tmp_path / "poses.jsonl"
    assert poses.read_bytes().endswith(b"\n")
    recs = _all_lines_json(poses)
    log = read_log(tmp_path / "timing.jsonl")
    assert not log.truncated and len(log.headers) == 1
    assert [f["frame"] for f in log.frames] == [r["frame"] for r in recs]
    assert len(recs) >= 1


@pytest.mark.parametrize("seed", [11, 12])
def test_sigkill_at_a_random_point_leaves_valid_lines_and_restart_works(recording, tmp_path, seed):
    proc = _replay_proc(recording, tmp_path, ["--loop"])
    try:
        assert _wait_lines(tmp_path / "poses.jsonl", 1, proc), proc.communicate(timeout=5)[0][-3000:]
        time.sleep(random.Random(seed).uniform(0.0, 1.5))
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    n1 = len(_all_lines_json(tmp_path / "poses.jsonl"))     # every line written is valid JSON
    first = read_log(tmp_path / "timing.jsonl")
    assert n1 >= 1 and len(first.frames) >= n1 - 1
    # restart on the same files with --append: appends (a new timing-log run), every line still valid
    proc = _replay_proc(recording, tmp_path, ["--frames", "6", "--speed", "max", "--append"])
    out = proc.communicate(timeout=45)[0]
    assert proc.returncode == 0, out[-3000:]
    recs = _all_lines_json(tmp_path / "poses.jsonl")
    assert len(recs) == n1 + 6 and [r["frame"] for r in recs[n1:]] == list(range(6))
    log = read_log(tmp_path / "timing.jsonl")
    assert len(log.headers) == 2 and [f["frame"] for f in log.frames if f["_run"] == 1] == list(range(6))


def test_sigterm_during_startup_exits_promptly(recording, tmp_path):
    """SIGTERM while the pipeline is still starting (kernels compiling, cameras opening): the daemon
    finishes starting, sees the stop at once and exits 0 without publishing anything half-done."""
    proc = _replay_proc(recording, tmp_path, ["--loop"])
    try:
        deadline = time.monotonic() + 20
        out_lines = []
        while time.monotonic() < deadline:       # wait until the handlers are installed
            line = proc.stdout.readline()
            out_lines.append(line)
            if "tracker on cpu" in line or "ready in" in line or not line:
                break
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=15)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, "".join(out_lines) + out[-2000:]
    if (tmp_path / "poses.jsonl").exists():
        _all_lines_json(tmp_path / "poses.jsonl")
    if (tmp_path / "timing.jsonl").exists():
        assert not read_log(tmp_path / "timing.jsonl").truncated


# ============================================================================================ G: soak smoke
def test_soak_script_short_run(tmp_path):
    """scripts/soak.py end to end at a toy length: samples RSS and latency percentiles, writes JSON."""
    out = tmp_path / "soak.json"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak.py"), "--frames", "300", "--every", "100",
                        "--warmup", "100", "--work", str(tmp_path / "work"), "--json", str(out)],
                       env=env_for_subprocess(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["frames"] >= 300 and len(res["samples"]) >= 3
    for smp in res["samples"]:
        assert smp["rss_mb"] > 10 and smp["p50_ms"] > 0 and smp["p99_ms"] >= smp["p50_ms"]
    assert res["drops_total"] == 0 and res["tracked"] == res["frames"]
