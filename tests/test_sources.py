"""Frame sources with real threads and real files: pacing, timestamps, end of stream, errors, stop."""
from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from trackerd.errors import ConfigError, RecordingError
from trackerd.capture.sources import ImageFolderSource, OpenCVCameraSource, SyntheticSource, VideoFileSource

W, H = 64, 48


def write_video(path, n=30, fps=30.0, fourcc="FFV1"):
    """Grey frames whose value encodes the frame number (value = 8 * i)."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (W, H))
    assert w.isOpened()
    for i in range(n):
        w.write(np.full((H, W, 3), (8 * i) % 256, np.uint8))
    w.release()
    return path


def frame_number(img) -> int:
    return int(round(float(img[8:40, 8:56].mean()) / 8.0))


def drain(src, timeout=5.0):
    """All frames of a source until it ends (fails the test if it does not within timeout)."""
    out = []
    deadline = time.monotonic() + timeout
    while not src.eos:
        assert time.monotonic() < deadline, "source did not end"
        f = src.get(0.05)
        if f is not None:
            out.append(f)
    return out


def test_video_file_max_pacing_frames_timestamps_and_eos(tmp_path):
    p = write_video(tmp_path / "cam0.avi")
    src = VideoFileSource(p, 0, pacing="max")
    t = time.monotonic()
    wall0 = time.time()
    src.start()
    frames = drain(src)
    wall1 = time.time()
    assert time.monotonic() - t < 2.0
    assert [f.index for f in frames] == list(range(30))
    assert [frame_number(f.image) for f in frames] == list(range(30))
    assert all(f.camera == 0 and f.image.shape == (H, W, 3) for f in frames)
    # "max" pacing: a replayed frame is "captured" when it is decoded (wall clock)
    ts = [f.t_capture for f in frames]
    assert wall0 <= ts[0] and ts[-1] <= wall1 and ts == sorted(ts)
    assert all(b.t_received >= a.t_received for a, b in zip(frames, frames[1:]))
    st = src.stats()
    assert st["frames"] == 30 and st["read_errors"] == 0 and st["eos"] and st["error"] is None
    assert src.stop() is True


def test_video_file_realtime_pacing(tmp_path):
    p = write_video(tmp_path / "cam0.avi", n=20, fps=50.0)
    src = VideoFileSource(p, 0, pacing="realtime")
    t = time.monotonic()
    src.start(t0=t)
    frames = drain(src)
    elapsed = time.monotonic() - t
    assert len(frames) == 20
    assert 19 / 50 - 0.01 <= elapsed < 19 / 50 + 0.5
    # frame i released at t0 + i / fps
    rel = np.array([f.t_received - t for f in frames])
    assert np.all(rel >= np.arange(20) / 50 - 1e-3)
    assert np.all(rel < np.arange(20) / 50 + 0.1)
    assert 40 < src.fps < 60
    # realtime: t_capture = replay epoch + PTS / speed (when it is released, as if live)
    np.testing.assert_allclose([f.t_capture - src.epoch for f in frames], np.arange(20) / 50, atol=1e-4)
    fast = VideoFileSource(p, 0, pacing="realtime", speed=4.0)
    t = time.monotonic()
    fast.start(t0=t)
    ff = drain(fast)
    assert len(ff) == 20
    assert time.monotonic() - t < 19 / 50 / 2
    np.testing.assert_allclose([f.t_capture - fast.epoch for f in ff], np.arange(20) / 200, atol=1e-4)


def test_video_file_loop_reopens_and_keeps_counting(tmp_path):
    p = write_video(tmp_path / "cam0.avi", n=10)
    src = VideoFileSource(p, 0, pacing="max", loop=True, queue_size=4)
    src.start()
    frames = []
    while len(frames) < 25:
        f = src.get(1.0)
        assert f is not None
        frames.append(f)
    t = time.monotonic()
    assert src.stop() is True
    assert time.monotonic() - t < 1.0
    assert [f.index for f in frames] == list(range(25))
    assert [frame_number(f.image) for f in frames] == [i % 10 for i in range(25)]
    ts = [f.t_capture for f in frames]
    assert all(b > a for a, b in zip(ts, ts[1:]))       # PTS carries on across passes
    assert src.passes >= 2


@pytest.mark.parametrize("fourcc", ["MJPG", "FFV1"])
def test_truncated_video_ends_with_error(tmp_path, fourcc):
    p = write_video(tmp_path / "cam0.avi", n=30, fourcc=fourcc)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    src = VideoFileSource(p, 0, pacing="max")
    src.start()
    frames = drain(src)
    assert len(frames) < 30
    st = src.stats()
    assert st["read_errors"] == 1 and st["error"] and "cam0.avi" in st["error"]
    assert st["finished"] and not st["alive"]              # thread ended: no busy loop


def test_zero_length_and_missing_files(tmp_path):
    z = tmp_path / "empty.avi"
    z.write_bytes(b"")
    src = VideoFileSource(z, 0, pacing="max")
    src.start()
    assert drain(src) == []
    assert src.read_errors == 1 and "cannot open" in src.error
    with pytest.raises(RecordingError, match=r"nothere.avi: video file: expected an existing video file"):
        VideoFileSource(tmp_path / "nothere.avi", 0)
    with pytest.raises(ConfigError, match="pacing"):
        VideoFileSource(z, 0, pacing="fast")
    with pytest.raises(ConfigError, match="speed"):
        VideoFileSource(z, 0, speed=0)


def test_image_folder_source_with_corrupt_image(tmp_path):
    d = tmp_path / "cam1"
    d.mkdir()
    for i in range(8):
        cv2.imwrite(str(d / f"{i:06d}.png"), np.full((H, W, 3), 8 * i, np.uint8))
    (d / "000003.png").write_bytes(b"not a png")
    src = ImageFolderSource(str(d / "%06d.png"), 1, fps=100.0, pacing="realtime")
    src.start()
    frames = drain(src)
    assert [f.index for f in frames] == list(range(8))
    assert frames[3].image is None and src.read_errors == 1
    assert [frame_number(f.image) for f in frames if f.image is not None] == [0, 1, 2, 4, 5, 6, 7]
    np.testing.assert_allclose([f.t_capture - src.epoch for f in frames], np.arange(8) / 100.0, atol=1e-6)
    folder = ImageFolderSource(str(d), 1, fps=100.0, pacing="max")
    folder.start()
    assert len(drain(folder)) == 8
    with pytest.raises(RecordingError, match="image pattern"):
        ImageFolderSource(str(tmp_path / "none" / "%06d.png"), 0)
    with pytest.raises(RecordingError, match="image folder"):
        ImageFolderSource(str(tmp_path / "empty_dir_missing"), 0)


def test_synthetic_duplicates_are_counted_and_dropped():
    stamps = [0.0, 0.02, 0.02, 0.04, 0.04, 0.04, 0.06]
    img = np.zeros((4, 4, 3), np.uint8)
    src = SyntheticSource(lambda i: (img, stamps[i]) if i < len(stamps) else None, 0, pacing="max")
    src.start()
    frames = drain(src)
    assert [f.t_capture for f in frames] == [0.0, 0.02, 0.04, 0.06]
    assert src.duplicates == 3 and src.frames == 4


def test_synthetic_fps_measured_and_generator_error():
    img = np.zeros((4, 4, 3), np.uint8)
    src = SyntheticSource(lambda i: img if i < 25 else None, 0, fps=50.0, pacing="realtime")
    src.start()
    frames = drain(src)
    assert len(frames) == 25 and 45 < src.fps < 55

    def boom(i):
        if i == 3:
            raise OSError("sensor unplugged")
        return img

    bad = SyntheticSource(boom, 0, pacing="max")
    bad.start()
    assert len(drain(bad)) == 3
    assert bad.read_errors == 1 and "sensor unplugged" in bad.error


def test_blocked_source_is_abandoned_within_a_second():
    release = threading.Event()
    img = np.zeros((4, 4, 3), np.uint8)

    def gen(i):
        if i == 2:
            release.wait(30)          # a read that never returns (dead RTSP server, stalled driver)
        return img

    src = SyntheticSource(gen, 0, pacing="max")
    src.start()
    time.sleep(0.1)
    t = time.monotonic()
    assert src.stop(timeout=0.5) is False
    assert time.monotonic() - t < 1.0
    assert src.abandoned and src.finished and not src.alive
    n = src.frames
    release.set()                     # the thread wakes later: its frame is discarded
    time.sleep(0.1)
    assert src.frames == n == 2


def test_camera_source_reconnects_with_bounded_backoff(tmp_path):
    src = OpenCVCameraSource(str(tmp_path / "no_such_camera.avi"), 0, backoff_s=(0.05, 0.2))
    src.start()
    time.sleep(1.0)
    t = time.monotonic()
    assert src.stop() is True
    assert time.monotonic() - t < 1.0
    # waits 0.05, 0.1, 0.2, 0.2, 0.2 ... : 4 to 7 attempts in one second, never a busy loop
    assert 3 <= src.reconnects <= 8 and src.open_failures == src.reconnects + 1
    assert src.frames == 0 and not src.connected
    capped = OpenCVCameraSource(str(tmp_path / "no_such_camera.avi"), 0, backoff_s=(0.01, 0.02),
                                max_reconnects=3)
    capped.start()
    assert drain(capped, timeout=2.0) == []
    assert capped.reconnects == 3 and "gave up" in capped.error


def test_camera_source_live_timestamps_and_reopen_at_end(tmp_path):
    # A file opened as a "camera": live timestamps, and the end of the file is a lost camera,
    # so it is reopened and frames continue.
    p = write_video(tmp_path / "cam.avi", n=10)
    src = OpenCVCameraSource(str(p), 2, backoff_s=(0.01, 0.05), queue_size=64)
    t = time.time()
    src.start()
    frames = []
    deadline = time.monotonic() + 5
    while len(frames) < 25 and time.monotonic() < deadline:
        f = src.get(0.1)
        if f is not None:
            frames.append(f)
    src.stop()
    assert len(frames) >= 25 and src.reconnects >= 2
    assert all(f.camera == 2 for f in frames)
    assert all(t - 0.01 <= f.t_capture <= time.time() for f in frames)
    assert [frame_number(f.image) for f in frames[:12]] == list(range(10)) + [0, 1]
    assert src.read_errors >= 2


def test_camera_source_rejects_bad_config():
    with pytest.raises(ConfigError, match=r"cameras\[0\].fourcc"):
        OpenCVCameraSource(0, 0, fourcc="MJPEG")
    with pytest.raises(ConfigError, match="backoff_s"):
        OpenCVCameraSource(0, 0, backoff_s=(1.0, 0.5))
    with pytest.raises(ConfigError, match="camera_index"):
        SyntheticSource(lambda i: None, -1)
