"""Acquisition manager with real source threads and real video files: index and timestamp assembly,
truncated files, stalled cameras, ring-buffer policies, clean stop."""
from __future__ import annotations

import math
import threading
import time

import cv2
import numpy as np
import pytest

from trackerd.capture.acquisition import AcquisitionManager
from trackerd.errors import ConfigError
from trackerd.capture.ringbuffer import RingBuffer
from trackerd.capture.sources import SyntheticSource, VideoFileSource

W, H = 64, 48


def write_video(path, n=30, fps=30.0, fourcc="MJPG"):
    """Grey frames whose value encodes the frame number (value = 8 * i)."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (W, H))
    assert w.isOpened()
    for i in range(n):
        w.write(np.full((H, W, 3), (8 * i) % 256, np.uint8))
    w.release()
    return path


def frame_number(img) -> int:
    return int(round(float(img[8:40, 8:56].mean()) / 8.0))


def videos(tmp_path, n_cams=4, **kw):
    return [write_video(tmp_path / f"cam{c}.avi", **kw) for c in range(n_cams)]


def collect(ring, timeout=10.0, delay=0.0):
    """Every frame set from the ring until it is closed and drained."""
    out = []
    deadline = time.monotonic() + timeout
    while True:
        assert time.monotonic() < deadline, "ring was never closed"
        fs = ring.get(timeout=0.2)
        if fs is None:
            if ring.closed and len(ring) == 0:
                return out
            continue
        out.append(fs)
        if delay:
            time.sleep(delay)


def test_index_mode_all_cameras_same_frame(tmp_path):
    paths = videos(tmp_path)
    sources = [VideoFileSource(p, c, pacing="max") for c, p in enumerate(paths)]
    mgr = AcquisitionManager(sources, mode="index", timeout_ms=500)
    assert mgr.ring.policy == "lossless"             # "max" replay: nothing may be dropped
    mgr.start()
    sets = collect(mgr.ring)
    assert mgr.done.is_set()
    mgr.stop()
    assert [fs.index for fs in sets] == list(range(30))
    assert [fs.seq for fs in sets] == list(range(30))
    for fs in sets:
        assert fs.valid == [True] * 4 and fs.source == "replay"
        assert [frame_number(im) for im in fs.images] == [fs.index] * 4
        assert fs.timings["acquisition"] >= 0.0
    st = mgr.status()
    assert st["sets"] == st["complete"] == 30 and st["incomplete"] == 0
    assert st["ring"]["drops"] == 0
    assert all(c["state"] == "eos" and c["used"] == 30 for c in st["cameras"])


def test_index_mode_realtime_pacing_takes_n_over_fps(tmp_path):
    paths = videos(tmp_path, n_cams=3, n=20, fps=50.0)
    sources = [VideoFileSource(p, c, pacing="realtime") for c, p in enumerate(paths)]
    ring = RingBuffer(64, "lossless")
    t = time.monotonic()
    with AcquisitionManager(sources, mode="index", ring=ring) as mgr:
        sets = collect(ring)
    elapsed = time.monotonic() - t
    assert len(sets) == 20 and all(all(fs.valid) for fs in sets)
    assert 19 / 50 <= elapsed < 19 / 50 + 1.0
    gaps = np.diff([fs.t_assembled for fs in sets])
    assert np.median(gaps) == pytest.approx(0.02, abs=0.008)
    assert mgr.status()["skew_ms_max"] < 1e-3


def test_truncated_camera_is_invalid_others_continue(tmp_path):
    paths = videos(tmp_path)
    data = paths[2].read_bytes()
    paths[2].write_bytes(data[: len(data) // 2])         # MJPG AVI cut in half: opens, dies early
    sources = [VideoFileSource(p, c, pacing="max") for c, p in enumerate(paths)]
    t = time.monotonic()
    mgr = AcquisitionManager(sources, mode="index", timeout_ms=2000)
    mgr.start()
    sets = collect(mgr.ring)
    mgr.stop()
    # an ended camera is not waited for: well under one timeout in total
    assert time.monotonic() - t < 2.0
    assert [fs.index for fs in sets] == list(range(30))
    good = sum(fs.valid[2] for fs in sets)
    assert good < 30
    for fs in sets:
        assert fs.valid[0] and fs.valid[1] and fs.valid[3]
        assert [frame_number(fs.images[c]) for c in (0, 1, 3)] == [fs.index] * 3
        if not fs.valid[2]:
            assert fs.images[2] is None and math.isnan(fs.t_capture[2])
    cam2 = mgr.camera_status()[2]
    assert cam2["state"] == "error" and cam2["read_errors"] == 1 and "truncated" in cam2["error"]
    assert cam2["missing"] == 30 - good
    assert mgr.status()["incomplete"] == 30 - good


def test_unopenable_camera_is_invalid_in_every_set(tmp_path):
    paths = videos(tmp_path, n_cams=3, n=10, fourcc="FFV1")
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[: len(data) // 2])         # FFV1 AVI cut in half: cannot be opened
    sources = [VideoFileSource(p, c, pacing="max") for c, p in enumerate(paths)]
    mgr = AcquisitionManager(sources, mode="index")
    mgr.start()
    sets = collect(mgr.ring)
    mgr.stop()
    assert len(sets) == 10 and all(fs.valid == [True, False, True] for fs in sets)
    assert mgr.camera_status()[1]["state"] == "error"


def test_stalled_camera_is_reported_and_sets_go_on_without_it(tmp_path, caplog):
    paths = videos(tmp_path, n_cams=3, n=25, fps=50.0)
    release = threading.Event()

    def stalls(i):
        if i >= 5:
            release.wait(30)           # the 4th camera stops delivering after 5 frames
            return None
        return np.full((H, W, 3), 8 * i, np.uint8)

    sources = [VideoFileSource(p, c, pacing="realtime") for c, p in enumerate(paths)]
    sources.append(SyntheticSource(stalls, 3, fps=50.0, pacing="realtime", live=False))
    ring = RingBuffer(64, "lossless")
    mgr = AcquisitionManager(sources, mode="index", timeout_ms=100, silent_after_ms=300, ring=ring)
    t = time.monotonic()
    mgr.start()
    sets = []
    states = set()
    while len(sets) < 25:
        fs = ring.get(timeout=2.0)
        assert fs is not None, "sets stopped coming while a camera was stalled"
        sets.append(fs)
        states.add(mgr.camera_status()[3]["state"])
    elapsed = time.monotonic() - t
    time.sleep(0.35)
    assert mgr.camera_status()[3]["state"] == "silent"
    t_stop = time.monotonic()
    mgr.stop(timeout=1.0)
    assert time.monotonic() - t_stop < 1.5              # the blocked thread does not hold shutdown
    release.set()
    assert [fs.index for fs in sets] == list(range(25))
    assert all(fs.valid[3] for fs in sets[:5]) and not any(fs.valid[3] for fs in sets[5:])
    assert all(fs.valid[:3] == [True] * 3 for fs in sets)
    # one timeout is paid once, not per set
    assert elapsed < 24 / 50 + 0.1 + 0.3
    assert "lagging" in states
    cam3 = mgr.camera_status()[3]
    assert cam3["timeouts"] == 1 and cam3["missing"] == 20
    assert any("camera 3" in r.message and "lagging" in r.message for r in caplog.records)


def _ts_sources(offsets_ms, n=40, fps=100.0):
    base = time.time()
    img = np.zeros((8, 8, 3), np.uint8)

    def gen_for(off):
        return lambda i: (img, base + i / fps + off / 1000.0) if i < n else None

    return [SyntheticSource(gen_for(o), c, fps=fps, pacing="realtime", live=True)
            for c, o in enumerate(offsets_ms)]


def test_timestamp_mode_pairs_within_tolerance():
    ring = RingBuffer(128, "lossless")
    with AcquisitionManager(_ts_sources([0.0, 0.0, 3.0]), mode="timestamp", tolerance_ms=5.0,
                            timeout_ms=100, ring=ring) as mgr:
        sets = collect(ring)
    st = mgr.status()
    assert st["source"] == "live" and st["out_of_sync"] == 0
    assert len(sets) >= 38 and sum(all(fs.valid) for fs in sets) >= 38
    for fs in sets:
        if all(fs.valid):
            assert fs.skew_ms == pytest.approx(3.0, abs=0.01)
            t = fs.t_capture
            assert abs(t[0] - t[1]) < 1e-6                 # the same instant, not a neighbour
    assert st["skew_ms_max"] == pytest.approx(3.0, abs=0.01)


def test_timestamp_mode_flags_sets_beyond_tolerance():
    ring = RingBuffer(128, "lossless")
    # camera 2 is 5 ms off at a 10 ms period: its nearest frame is always 5 ms away
    with AcquisitionManager(_ts_sources([0.0, 1.0, 5.0]), mode="timestamp", tolerance_ms=2.0,
                            timeout_ms=100, ring=ring) as mgr:
        sets = collect(ring)
    st = mgr.status()
    assert len(sets) >= 38
    assert all(fs.valid[0] and fs.valid[1] for fs in sets[:-1])
    # (the very last set may be camera 2's leftover frame alone, after the others ended)
    assert sum(fs.valid[2] for fs in sets[:-1]) == 0
    assert st["out_of_sync"] >= len(sets) - 2
    assert all(fs.skew_ms == pytest.approx(1.0, abs=0.01) for fs in sets if fs.valid[0] and fs.valid[1])
    assert mgr.camera_status()[2]["missing"] >= len(sets) - 1


def test_live_ring_counts_drops_under_slow_consumer():
    img = np.zeros((8, 8, 3), np.uint8)
    n = 60
    sources = [SyntheticSource(lambda i: img if i < n else None, c, fps=200.0, live=False)
               for c in range(2)]
    ring = RingBuffer(2, "live")
    with AcquisitionManager(sources, mode="index", ring=ring) as mgr:
        sets = collect(ring, delay=0.02)              # 50 sets/s consumer, 200 sets/s producer
    st = ring.stats()
    assert mgr.sets == n == st.puts
    assert st.gets == len(sets) < n
    assert st.drops == n - len(sets)
    assert sets[-1].index == n - 1                     # latest wins: the last set is delivered
    assert [fs.seq for fs in sets] == sorted(fs.seq for fs in sets)


def test_stop_is_prompt_mid_stream(tmp_path):
    paths = videos(tmp_path, n_cams=2, n=30, fps=5.0)       # 6 s of video
    sources = [VideoFileSource(p, c, pacing="realtime") for c, p in enumerate(paths)]
    mgr = AcquisitionManager(sources, mode="index")
    mgr.start()
    first = mgr.ring.get(timeout=2.0)
    assert first is not None and first.index == 0
    t = time.monotonic()
    mgr.stop()
    assert time.monotonic() - t < 1.0
    assert mgr.ring.closed and not any(s.alive for s in sources)
    assert not mgr.done.is_set()                             # stopped, not ended


def test_manager_rejects_bad_config(tmp_path):
    img = np.zeros((4, 4, 3), np.uint8)
    s0 = SyntheticSource(lambda i: img, 0)
    s1 = SyntheticSource(lambda i: img, 5)
    with pytest.raises(ConfigError, match="acquisition.mode"):
        AcquisitionManager([s0], mode="nearest")
    with pytest.raises(ConfigError, match=r"cameras\[1\].camera_index"):
        AcquisitionManager([s0, s1])
    with pytest.raises(ConfigError, match="cameras"):
        AcquisitionManager([])
    with pytest.raises(ConfigError, match="timeout_ms"):
        AcquisitionManager([s0], timeout_ms=0)
