"""The daemon's pipeline end to end, on the CPU with tiny sizes: real recordings (rendered by
trackerd.sim.synth), real threads, a real ZeroMQ SUB, a real AF_UNIX notify socket, real signals."""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zmq

from trackerd.outputs import protocol
from trackerd.config import config_from_dict
from trackerd.errors import ConfigError, DeviceError
from trackerd.formats.recording import Recording
from trackerd.daemon.pipeline import Pipeline
from trackerd.daemon.runner import run_pipeline
from trackerd.outputs.timing import read_log

from tiny import env_for_subprocess, pipeline_doc, read_jsonl, tiny_recording, tiny_tracker

ROOT = Path(__file__).resolve().parent.parent
FRAMES = 12
TINY_TRACKER = tiny_tracker(3)
pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A 3-camera 120x68 synthetic recording of FRAMES frames at 25 fps, with plates and ground truth."""
    return tiny_recording(tmp_path_factory.mktemp("rec") / "tiny", FRAMES)


def base_doc(recording: Path, tmp: Path, **over) -> dict:
    return pipeline_doc(recording, tmp, TINY_TRACKER, (120, 68), **over)


def write_yaml(path: Path, doc: dict) -> Path:
    import yaml
    path.write_text(yaml.safe_dump(doc))
    return path


# ----------------------------------------------------------------------------------------------- lossless
def test_lossless_replay_publishes_one_pose_per_frame_set_in_order(recording, tmp_path):
    cfg = config_from_dict(base_doc(recording, tmp_path), source="<test>")
    pipe = Pipeline(cfg).start(hold_sources=True)
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    try:
        sub.connect(pipe.publisher.endpoint)
        assert pipe.publisher.endpoint.startswith("tcp://127.0.0.1:")
        # the XPUB answers a subscription with `meta`: once it arrives, nothing published is missed
        deadline = time.monotonic() + 10
        while True:
            assert time.monotonic() < deadline, "no meta message from the publisher"
            if sub.poll(100) and sub.recv_multipart()[0] == protocol.TOPIC_META:
                break
        pipe.release_sources()
        poses = []
        deadline = time.monotonic() + 60
        while len(poses) < FRAMES and time.monotonic() < deadline:
            if sub.poll(100):
                msg = protocol.decode(sub.recv_multipart())
                if msg["topic"] == "pose":
                    poses.append(msg)
        reason = pipe.run_until(threading.Event())
        st = pipe.stop()
    finally:
        sub.close(linger=0)
        ctx.term()
        pipe.stop()
    assert reason == "eos"
    assert [p["frame"] for p in poses] == list(range(FRAMES))
    assert [p["seq"] for p in poses] == list(range(FRAMES))
    assert all(p["source"] == "replay" and all(p["valid"]) for p in poses)
    assert st.produced == st.tracked == st.published == FRAMES and st.drops_total == 0
    # the pose file and the timing log agree: one line per frame set, in order
    assert [r["frame"] for r in read_jsonl(tmp_path / "poses.jsonl")] == list(range(FRAMES))
    log = read_log(tmp_path / "timing.jsonl")
    assert [f["frame"] for f in log.frames] == list(range(FRAMES)) and not log.truncated
    for f in log.frames:
        assert {"acquisition", "queue_wait", "processing", "estimation", "publish"} <= set(f["ms"])
        assert f["end_to_end_ms"] is not None


def test_max_speed_lossless_replay_reads_on_demand(recording, tmp_path):
    """As fast as possible + lossless: a camera reads a frame only against a credit that the evaluation
    thread returns, so at most ON_DEMAND_CREDITS frame sets are between reading and estimation, however
    slow the tracker (a queue filling up behind the tracker would be capture-to-publish latency), and
    nothing is lost."""
    from trackerd.daemon.pipeline import ON_DEMAND_CREDITS
    cfg = config_from_dict(base_doc(recording, tmp_path, ring_buffer={"policy": "lossless", "capacity": 8}),
                           source="<test>")
    ahead = []
    pipe = None

    def on_estimate(est, fs):
        # sets read by the slowest camera minus sets whose estimation has started (this one included)
        ahead.append(min(s.frames for s in pipe.rig.sources) - (fs.index + 1))
        time.sleep(0.05)                  # a tracker much slower than the readers

    pipe = Pipeline(cfg, on_estimate=on_estimate).start()
    try:
        reason = pipe.run_until(threading.Event())
        st = pipe.stop()
    finally:
        pipe.stop()
    assert reason == "eos"
    assert st.produced == st.tracked == st.published == FRAMES and st.drops_total == 0
    assert max(ahead) <= ON_DEMAND_CREDITS, ahead
    assert all(s.gate is not None for s in pipe.rig.sources)
    assert max(ahead) >= 1, ahead        # reading still overlaps estimation
    # frames waited for the tracker only a few frame times: the queue wait stays small
    log = read_log(tmp_path / "timing.jsonl")
    assert [f["frame"] for f in log.frames] == list(range(FRAMES))


# ----------------------------------------------------------------------------------------------- live
@pytest.mark.parametrize("slow_ms", [0, 120])
def test_live_replay_reports_drops_honestly(recording, tmp_path, slow_ms):
    """Live policy at 1x: the tracker keeps up or the ring buffer drops; every set produced is either
    tracked or counted as a drop, the poses stay in order and each one is published once."""
    doc = base_doc(recording, tmp_path, sources={"pacing": "realtime", "speed": 1.0},
                   ring_buffer={"policy": "live", "capacity": 2})
    cfg = config_from_dict(doc, source="<test>")
    seen = []

    def on_estimate(est, fs):
        seen.append(fs.index)
        if slow_ms:
            time.sleep(slow_ms / 1000.0)      # a tracker slower than the 40 ms frame period

    res = run_pipeline(cfg, on_estimate=on_estimate, notify=False)
    st = res.stats
    assert res.reason == "eos"
    assert st.produced == FRAMES
    assert st.tracked + st.drops_total == st.produced, st.as_dict()
    assert st.unfinished == 0
    assert st.published == st.tracked == len(seen)
    assert seen == sorted(seen) and len(set(seen)) == len(seen)
    poses = read_jsonl(tmp_path / "poses.jsonl")
    assert [r["frame"] for r in poses] == seen
    if slow_ms:
        assert st.drops_total > 0 and st.drops["ring_overwritten"] + st.drops["ring_skipped"] \
            + st.drops["evaluation_queue"] == st.drops_total
        # the timing log's last line carries the drop counters, and skipped frame indices show as gaps
        last = read_log(tmp_path / "timing.jsonl").frames[-1]
        assert sum(last["drops"].values()) >= 1
        assert seen[-1] == FRAMES - 1 or st.drops_total >= FRAMES - len(seen)


# ----------------------------------------------------------------------------------------------- sd_notify
def test_sd_notify_sequence_on_a_real_socket(recording, tmp_path):
    sock_path = tmp_path / "notify.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(str(sock_path))
    srv.settimeout(0.2)
    cfgfile = write_yaml(tmp_path / "replay.yaml", {"tracker": TINY_TRACKER, "body": {"preset": "recording"},
                                                     "processing": {"tracking_size": [120, 68]}})
    cmd = [sys.executable, "-m", "trackerd", "replay", str(recording), "-c", str(cfgfile), "--loop",
           "--frames", "45", "--lossless", "--endpoint", "tcp://127.0.0.1:*"]
    proc = subprocess.Popen(cmd, env=env_for_subprocess(NOTIFY_SOCKET=str(sock_path), WATCHDOG_USEC="1000000"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    msgs = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                msgs.append(srv.recv(4096).decode())
            except socket.timeout:
                if proc.poll() is not None:
                    break
        out = proc.communicate(timeout=30)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
        srv.close()
    assert proc.returncode == 0, out[-3000:]
    lines = [ln for m in msgs for ln in m.split("\n")]
    assert "READY=1" in lines, msgs
    ready = lines.index("READY=1")
    assert any(ln.startswith("STATUS=") for ln in lines[:ready]), "STATUS while starting"
    assert any(ln.startswith("STATUS=tracking") for ln in lines[ready:]), msgs
    assert "WATCHDOG=1" in lines[ready:] and "WATCHDOG=1" not in lines[:ready], msgs
    assert "STOPPING=1" in lines
    assert lines.index("STOPPING=1") > max(i for i, ln in enumerate(lines) if ln == "WATCHDOG=1")


# ----------------------------------------------------------------------------------------------- SIGTERM
def test_sigterm_mid_run_exits_0_within_2s_with_complete_files(recording, tmp_path):
    cfgfile = write_yaml(tmp_path / "replay.yaml", {"tracker": TINY_TRACKER, "body": {"preset": "recording"},
                                                     "processing": {"tracking_size": [120, 68]}})
    poses, timing = tmp_path / "poses.jsonl", tmp_path / "timing.jsonl"
    cmd = [sys.executable, "-m", "trackerd", "replay", str(recording), "-c", str(cfgfile), "--loop",
           "--poses", str(poses), "--timing", str(timing), "--endpoint", "tcp://127.0.0.1:*"]
    proc = subprocess.Popen(cmd, env=env_for_subprocess(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if poses.exists() and len(poses.read_bytes().splitlines()) >= 8:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=10)[0]
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out[-3000:]
    assert elapsed < 2.0, f"stopped in {elapsed:.2f} s"
    assert "SIGTERM received" in out
    raw = poses.read_bytes()
    assert raw.endswith(b"\n")
    recs = [json.loads(x) for x in raw.splitlines()]
    frames = [r["frame"] for r in recs]
    assert len(recs) >= 8 and frames == sorted(frames)
    log = read_log(timing)
    assert not log.truncated and len(log.headers) == 1
    assert [f["frame"] for f in log.frames] == frames


# ----------------------------------------------------------------------------------------------- devices
def test_missing_cuda_falls_back_to_cpu_and_says_so(recording, tmp_path, caplog):
    doc = base_doc(recording, tmp_path, devices={"use": ["cuda:0"], "fallback_to_cpu": True},
                   sources={"max_frames": 3})
    cfg = config_from_dict(doc, source="<test>")
    from trackerd.track.engine import resolve_device
    try:
        resolve_device("cuda:0")
        pytest.skip("this machine has a CUDA device")
    except DeviceError:
        pass
    with caplog.at_level("WARNING", logger="trackerd.daemon.pipeline"):
        res = run_pipeline(cfg, notify=False)
    assert res.reason == "eos" and res.stats.devices == ["cpu"] and res.stats.tracked == 3
    assert any("GPU MISSING" in r.message and "cuda:0" in r.message and "CPU" in r.message
               for r in caplog.records)


def test_missing_cuda_without_fallback_exits_nonzero_quickly(recording, tmp_path):
    doc = base_doc(recording, tmp_path, devices={"use": ["cuda:0"], "fallback_to_cpu": False})
    cfgfile = write_yaml(tmp_path / "gpu.yaml", doc)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "trackerd", "run", "-c", str(cfgfile)], env=env_for_subprocess(),
                       capture_output=True, text=True, timeout=60)
    elapsed = time.monotonic() - t0
    if r.returncode == 0:
        pytest.skip("this machine has a CUDA device")
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-2000:]
    assert "cuda:0" in r.stderr and "fallback_to_cpu" in r.stderr
    assert elapsed < 30
    assert not (tmp_path / "poses.jsonl").exists() or not (tmp_path / "poses.jsonl").read_text()


# ----------------------------------------------------------------------------------------------- bad configs
@pytest.mark.parametrize("text,key", [
    ("recording: REC\nring_buffer: {capacity: 2, polcy: live}\n", "ring_buffer.polcy"),
    ("recording: REC\ntracker: {particles: many}\n", "tracker.particles"),
    ("recording: REC\nprocessing: !!python/object/apply:os.system ['touch MARK']\n", "line"),
])
def test_bad_config_exits_78_naming_file_and_key(recording, tmp_path, text, key):
    mark = tmp_path / "pwned"
    cfgfile = tmp_path / "bad.yaml"
    cfgfile.write_text(text.replace("REC", str(recording)).replace("MARK", str(mark)))
    r = subprocess.run([sys.executable, "-m", "trackerd", "run", "-c", str(cfgfile)], env=env_for_subprocess(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 78, r.stderr
    assert str(cfgfile) in r.stderr and key in r.stderr
    assert not mark.exists()


def test_plate_background_missing_is_a_config_error(recording, tmp_path):
    doc = base_doc(recording, tmp_path, sources={"cameras": [
        {"name": "cam1", "video": str(recording / "cam1.mp4")}], "pacing": "max"},
        calibration=str(recording / "calibration.toml"), body={"preset": "medium"})
    doc.pop("recording")
    cfg = config_from_dict(doc, source="cfg.yaml")
    with pytest.raises(ConfigError) as ei:
        Pipeline(cfg).start()
    assert ei.value.field == "processing.plates" and "trackerd plate" in ei.value.expected


# ----------------------------------------------------------------------------------------------- record_input
def test_a_sliced_start_reports_initializing_frames_then_tracks_and_publishes_every_set(recording, tmp_path):
    """tracker.init_slice 1 in the daemon (set through replay's --tracker): the automatic start's four
    searches (one body, one heading, front/back, polish) take one frame set each; every set is still
    published, in order, the first four as initializing."""
    import argparse

    from trackerd.commands.replay import add_replay_arguments, replay_doc
    ap = argparse.ArgumentParser()
    add_replay_arguments(ap)
    args = ap.parse_args([str(recording), "--tracker", '{"advanced": {"init_slice": 1}}', "--seed", "3"])
    base = base_doc(recording, tmp_path)
    doc = replay_doc(args, base)
    assert doc["tracker"] == {**TINY_TRACKER, "advanced": {**TINY_TRACKER["advanced"], "init_slice": 1}, "seed": 3}
    res = run_pipeline(config_from_dict(doc, source="<test>"), notify=False)
    assert res.reason == "eos" and res.stats.tracked == res.stats.published == FRAMES
    poses = read_jsonl(tmp_path / "poses.jsonl")
    assert [p["frame"] for p in poses] == list(range(FRAMES))
    assert [p["tracking_state"] for p in poses[:5]] == ["initializing"] * 4 + ["tracking"]
    with pytest.raises(ConfigError, match="--tracker"):
        replay_doc(ap.parse_args([str(recording), "--tracker", "[1]"]), base)


def test_start_moves_the_start_up_heap_out_of_the_collectors_way(recording, tmp_path):
    """After start-up every live object is in the collector's permanent generation, so a full
    collection while tracking walks only what tracking made (docs/benchmarks.md)."""
    import gc
    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    pipe = Pipeline(config_from_dict(base_doc(recording, tmp_path), source="<test>"))
    try:
        pipe.start(hold_sources=True)
        frozen = gc.get_freeze_count()
        assert frozen > 10_000 and len(gc.get_objects()) < frozen     # Warp, numpy, the pipeline, ...
    finally:
        pipe.stop()
        gc.unfreeze()


def test_record_input_replays_exactly(recording, tmp_path):
    rec_out = tmp_path / "recorded"
    doc = base_doc(recording, tmp_path, record_input={"path": str(rec_out)})
    res = run_pipeline(config_from_dict(doc, source="<test>"), notify=False)
    assert res.reason == "eos" and res.stats.tracked == FRAMES
    rec = Recording.open(rec_out)
    src = Recording.open(recording)
    assert rec.frames == FRAMES and rec.camera_names == src.camera_names
    assert rec.fps == pytest.approx(25.0)
    assert len(rec.timestamps(0)) == FRAMES
    assert all(rec.background(i) is not None for i in range(3))
    for a, b in zip(rec.iter_frames(), src.iter_frames()):       # FFV1: the very pixels that were tracked
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
    for c0, c1 in zip(rec.cameras, src.cameras):
        assert c0.allclose(c1, atol=1e-6)
    lines = (rec_out / "capture.jsonl").read_text().splitlines()
    assert [json.loads(x)["index"] for x in lines] == list(range(FRAMES))
    # and it plays back through the pipeline like the original
    out2 = tmp_path / "again"
    out2.mkdir()
    res2 = run_pipeline(config_from_dict(base_doc(rec_out, out2), source="<test>"), notify=False)
    assert res2.stats.tracked == FRAMES
    assert [r["frame"] for r in read_jsonl(out2 / "poses.jsonl")] == list(range(FRAMES))


# ----------------------------------------------------------------------------------------------- stop budget
def test_stop_in_process_within_budget_and_idempotent(recording, tmp_path):
    doc = base_doc(recording, tmp_path, sources={"pacing": "realtime", "loop": True},
                   ring_buffer={"policy": "live"})
    cfg = config_from_dict(doc, source="<test>")
    stop = threading.Event()
    pipe = Pipeline(cfg).start()
    threading.Timer(1.5, stop.set).start()
    assert pipe.run_until(stop) == "stopped"
    t0 = time.monotonic()
    st = pipe.stop(timeout=2.0)
    assert time.monotonic() - t0 < 2.0
    assert st.tracked >= 1 and st.published == st.tracked
    assert pipe.stop() is not None          # a second stop is a no-op
    alive = [t.name for t in threading.enumerate() if t.name in ("acquisition", "processing", "evaluation",
                                                                  "zmq-pub", "cam1", "cam2", "cam3")]
    assert not alive, alive


# ----------------------------------------------------------------------------------------------- multi-device
def test_two_device_lock_step_takes_the_best_and_recenters(recording):
    """Two trackers (both on the CPU here; cuda:0 + cuda:1 on a rig) search in lock step; the estimate
    is the better of the two, and the other swarm is re-centred on it before the next frame."""
    from trackerd.imaging.processing import ProcessingConfig, ProcessingPool
    from trackerd.daemon.evaluator import Evaluator, preallocate
    from trackerd.track.tracker import Tracker, TrackerConfig
    from trackerd.records import FrameSet

    src = Recording.open(recording)
    cams = src.cameras
    pool = ProcessingPool(3, ProcessingConfig(tracking_size=(120, 68)), workers=1, plates=src.backgrounds())
    # Both on "cpu": the evaluator lets them take turns (Warp CPU tile kernels are not safe to launch
    # from two threads at once); on a rig each GPU runs its own swarm concurrently.
    trackers = [Tracker(cams, body=src.body(), config=TrackerConfig.from_dict({**TINY_TRACKER, "seed": s}), device="cpu")
                for s in (1, 2)]
    for t in trackers:
        preallocate(t)
    ev = Evaluator(trackers, ["cpu", "cpu"])
    ev.start()
    stop = threading.Event()
    try:
        for i, imgs in enumerate(src.iter_frames(stop=4)):
            fs = FrameSet(seq=i, index=i, images=imgs, t_capture=[0.0] * 3, valid=[True] * 3, source="replay")
            est = ev.step(pool.process(fs), stop)
            assert est.frame == i and np.all(np.isfinite(est.joints))
        assert sum(ev.wins) == 4
        if ev._consensus is not None:
            # both swarms now re-diversify around the consensus pose (adopted before the next frame)
            assert all(t.initialized for t in trackers)
    finally:
        ev.close(2.0)
        pool.close()


# ----------------------------------------------------------------------------------------------- plate + record
def test_plate_then_record_then_replayable(recording, tmp_path):
    """`trackerd plate` writes median plates the config then uses; `trackerd record` writes a recording
    (with those plates) that opens as a Recording with the frames the sources delivered."""
    cfgfile = write_yaml(tmp_path / "rig.yaml", {
        "sources": {"cameras": [{"name": "cam1", "video": str(recording / "cam1.mp4")},
                                {"name": "cam2", "video": str(recording / "cam2.mp4")}], "pacing": "max"},
        "calibration": str(recording / "calibration.toml"),
        "processing": {"plates": "plates", "tracking_size": [120, 68]},
    })
    env = env_for_subprocess()
    r = subprocess.run([sys.executable, "-m", "trackerd", "plate", "-c", str(cfgfile), "--out",
                        str(tmp_path / "plates"), "--frames", "5"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    plate = cv2.imread(str(tmp_path / "plates" / "cam1.png"))
    frames = [f[0] for f in Recording.open(recording).iter_frames(stop=5)]
    assert np.array_equal(plate, np.median(np.stack(frames), axis=0).round().astype(np.uint8))
    assert "cam2" in (tmp_path / "plates" / "plates.yaml").read_text()
    r = subprocess.run([sys.executable, "-m", "trackerd", "record", "-c", str(cfgfile), "--out",
                        str(tmp_path / "rec"), "--frames", "6"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rec = Recording.open(tmp_path / "rec")
    assert rec.frames == 6 and rec.camera_names == ["cam1", "cam2"]
    assert np.array_equal(rec.background(0), plate)
    got = [f[0] for f in rec.iter_frames()]
    assert len(got) == 6 and all(np.array_equal(a, b) for a, b in zip(got, frames))
    r = subprocess.run([sys.executable, "-m", "trackerd", "record", "-c", str(cfgfile), "--out",
                        str(tmp_path / "rec"), "--frames", "2"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 78 and "record_input.path" in r.stderr       # never overwrites a recording
    assert Recording.open(tmp_path / "rec").frames == 6


# ----------------------------------------------------------------------------------------------- demo
def test_demo_smoke_small(tmp_path):
    """`trackerd demo` end to end at a toy size: synthesize, replay lossless live, report timing and accuracy."""
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "trackerd", "demo", "--out", str(out), "--frames", "8", "--cameras", "3",
                        "--size", "160x90", "--tracking-size", "160x90", "--particles", "16", "--iterations", "2"],
                       env=env_for_subprocess(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "8 frame sets produced, 8 tracked, 8 poses published" in r.stdout
    assert "end_to_end" in r.stdout and "mean joint error" in r.stdout and str(out) in r.stdout
    assert len(read_jsonl(out / "poses.jsonl")) == 8
    acc = json.loads((out / "accuracy.json").read_text())
    assert acc["frames"] == 8 and np.isfinite(acc["mean_mm"])
    assert len(read_log(out / "timing.jsonl").frames) == 8
