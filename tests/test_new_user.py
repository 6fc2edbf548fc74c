"""What a new user trips on (issue 27): results that get destroyed, hints that are wrong, silences
that look like hangs. One test (or a few) per item; docs/reliability.md, "New-user pitfalls", lists
them. CPU only, tiny recordings and swarms."""
from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from tiny import FakeClock, env_for_subprocess, pipeline_doc, read_jsonl, tiny_recording, tiny_tracker
from trackerd.cli import main

ROOT = Path(__file__).resolve().parent.parent
SIZE = (120, 68)


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    return tiny_recording(tmp_path_factory.mktemp("rec") / "rec", frames=6)


def _track(rec, out, *extra) -> int:
    return main(["track", str(rec), "--out", str(out), "--quiet", "--tracker", json.dumps(tiny_tracker(1)),
                 "--size", f"{SIZE[0]}x{SIZE[1]}", *extra])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ============================================================================ data that gets lost or mixed
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stopped_track_leaves_the_earlier_result_byte_identical(rec, tmp_path, monkeypatch, capsys, sig):
    """``track --out P.jsonl --overwrite`` stopped by Ctrl-C or SIGTERM at frame 3: P.jsonl is the
    earlier complete result, byte for byte; the stopped run's 3 poses are in P.jsonl.partial; the
    command says so and exits 130 / 143."""
    from trackerd.track.tracker import Tracker

    out = tmp_path / "P.jsonl"
    assert _track(rec, out) == 0
    before = out.read_bytes()
    assert before.count(b"\n") == 6
    step = Tracker.step

    def stopping_step(self, obs, idx):
        if idx == 3:
            if sig == signal.SIGINT:
                raise KeyboardInterrupt
            os.kill(os.getpid(), signal.SIGTERM)      # the real signal, in the main thread
            time.sleep(1.0)                           # the handler raises here
        return step(self, obs, idx)

    monkeypatch.setattr(Tracker, "step", stopping_step)
    capsys.readouterr()
    rc = _track(rec, out, "--overwrite")
    err = capsys.readouterr().err
    assert rc == (130 if sig == signal.SIGINT else 143)
    assert out.read_bytes() == before
    partial = tmp_path / "P.jsonl.partial"
    assert [r["frame"] for r in read_jsonl(partial)] == [0, 1, 2]
    assert f"stopped by {signal.Signals(sig).name}" in err and str(partial) in err and "as it was" in err
    assert signal.getsignal(signal.SIGTERM) is not None      # the command's handler is taken back off


def test_track_refuses_an_existing_poses_file_and_takes_overwrite_or_append(rec, tmp_path, capsys):
    out = tmp_path / "P.jsonl"
    assert _track(rec, out, "--frames", "2") == 0
    first = out.read_bytes()
    capsys.readouterr()
    assert _track(rec, out, "--frames", "3") != 0                 # refused before anything starts
    err = capsys.readouterr().err
    assert str(out) in err and "--overwrite" in err and "--append" in err
    assert out.read_bytes() == first
    assert _track(rec, out, "--frames", "3", "--overwrite") == 0
    assert [r["frame"] for r in read_jsonl(out)] == [0, 1, 2]
    assert _track(rec, out, "--frames", "2", "--append") == 0
    assert [r["frame"] for r in read_jsonl(out)] == [0, 1, 2, 0, 1]
    assert not (tmp_path / "P.jsonl.partial").exists()


def test_replay_poses_follows_the_same_rule(rec, tmp_path, capsys):
    """``replay --poses OUT``: an existing OUT is refused before anything starts (no port, no
    tracker), replaced with --overwrite, continued with --append."""
    out = tmp_path / "poses.jsonl"
    out.write_text('{"frame": 0}\n')
    base = ["replay", str(rec), "--speed", "max", "--frames", "3", "--tracker", json.dumps(tiny_tracker(2)),
            "--tracking-size", f"{SIZE[0]}x{SIZE[1]}", "--body", "recording", "--endpoint", "tcp://127.0.0.1:*",
            "--poses", str(out)]
    t0 = time.monotonic()
    assert main(base) != 0
    assert time.monotonic() - t0 < 5.0
    err = capsys.readouterr().err
    assert "--poses" in err and "--overwrite" in err and "--append" in err
    assert out.read_text() == '{"frame": 0}\n'
    assert main(base + ["--overwrite"]) == 0
    assert [r["frame"] for r in read_jsonl(out)] == [0, 1, 2]
    assert not (tmp_path / "poses.jsonl.partial").exists()
    assert main(base + ["--append"]) == 0
    assert [r["frame"] for r in read_jsonl(out)] == [0, 1, 2, 0, 1, 2]
    # the same rule for the poses file a -c configuration names (relative to its folder)
    (tmp_path / "c.yaml").write_text("publisher:\n  poses_jsonl: poses.jsonl\n")
    before = out.read_bytes()
    capsys.readouterr()
    assert main(base[:-2] + ["-c", str(tmp_path / "c.yaml")]) != 0
    err = capsys.readouterr().err
    assert "publisher.poses_jsonl" in err and "--overwrite" in err and str(out) in err
    assert out.read_bytes() == before


def test_listen_refuses_an_existing_jsonl_and_ends_on_sigterm_with_its_summary(tmp_path):
    """``listen --jsonl`` follows the poses-file rule; SIGTERM ends it as Ctrl-C does: the summary,
    exit status 0 (not 143 without a word)."""
    f = tmp_path / "l.jsonl"
    f.write_text("")
    ep = f"tcp://127.0.0.1:{_free_port()}"
    r = subprocess.run([sys.executable, "-m", "trackerd", "listen", ep, "--jsonl", str(f), "--timeout", "1"],
                       env=env_for_subprocess(), capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "--overwrite" in r.stderr
    proc = subprocess.Popen([sys.executable, "-m", "trackerd", "listen", ep, "--jsonl", str(f), "--append"],
                            env=env_for_subprocess(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "listening on" in proc.stdout.readline()
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=15)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "received 0 poses" in out


def test_a_failed_start_leaves_the_timing_log_and_the_poses_as_they_were(rec, tmp_path, capsys):
    """``replay --timing LOG --poses OUT --overwrite`` onto files of an earlier run, on a port that
    another program holds: the start fails naming the option to change, LOG gets no empty run
    header (``timing`` still reports 1 run), OUT is as it was."""
    import zmq

    from trackerd.outputs.timing import TimingLog, read_log, summarize

    log, out = tmp_path / "timing.jsonl", tmp_path / "poses.jsonl"
    with TimingLog(log, 40.0) as tl:
        tl.record(frame=0, seq=0, spans={"estimation": (0.0, 1.0)})
    out.write_text('{"frame": 0}\n')
    log_before, out_before = log.read_bytes(), out.read_bytes()
    ctx = zmq.Context()
    holder = ctx.socket(zmq.PUB)
    port = holder.bind_to_random_port("tcp://127.0.0.1")
    try:
        rc = main(["replay", str(rec), "--speed", "max", "--frames", "3", "--tracker", json.dumps(tiny_tracker(3)),
                   "--tracking-size", f"{SIZE[0]}x{SIZE[1]}", "--body", "recording",
                   "--endpoint", f"tcp://127.0.0.1:{port}", "--timing", str(log), "--poses", str(out), "--overwrite"])
    finally:
        holder.close(0)
        ctx.term()
    captured = capsys.readouterr()
    text = captured.out + captured.err
    assert rc != 0
    assert "--endpoint" in text and "publisher.endpoint" in text
    assert log.read_bytes() == log_before and len(read_log(log).headers) == 1 and summarize(log)["runs"] == 1
    assert out.read_bytes() == out_before


def test_a_timing_log_without_frames_adds_no_run(tmp_path):
    from trackerd.outputs.timing import TimingLog

    p = tmp_path / "t.jsonl"
    TimingLog(p, 40.0).close()
    assert not p.exists()


# ============================================================================ wrong or stale hints
def test_keygen_hint_is_a_valid_daemon_configuration(tmp_path, capsys, rec):
    from trackerd.config import config_from_dict

    assert main(["keygen", str(tmp_path / "keys"), "--name", "server"]) == 0
    out = capsys.readouterr().out
    assert "publish.curve" not in out
    block = re.search(r"^publisher:\n(?:  .*\n)+", out, re.M)
    assert block, out
    piece = yaml.safe_load(block.group(0))
    cur = piece["publisher"]["curve"]
    Path(cur["authorized_keys"]).mkdir(parents=True, exist_ok=True)
    assert main(["keygen", cur["authorized_keys"], "--name", "client"]) == 0
    (Path(cur["authorized_keys"]) / "client.key_secret").unlink()
    doc = pipeline_doc(rec, tmp_path, tiny_tracker(1), SIZE)
    doc["publisher"].update(piece["publisher"])
    cfg = config_from_dict(doc, source="<keygen hint>")
    assert Path(cfg.publisher.curve.server_secret_key) == tmp_path / "keys" / "server.key_secret"


def test_rerun_urls_say_relay_in_help_and_docs(capsys):
    from trackerd.outputs.viewer import DEFAULT_CONNECT_URL

    assert DEFAULT_CONNECT_URL.endswith("/relay")
    for cmd in ("view", "replay", "track"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        text = capsys.readouterr().out
        assert "/relay" in text and "/proxy" not in text, cmd
    for f in [*(ROOT / "docs").glob("*.md"), *(ROOT / "config").glob("*.yaml"), ROOT / "README.md",
              ROOT / "trackerd" / "config.py"]:
        assert "/proxy" not in f.read_text(encoding="utf-8"), f


@pytest.mark.parametrize("text", ["just some words\n", "title: my notes\n- a list: [not closed\n"])
def test_a_text_file_named_yaml_as_an_opencv_calibration_is_a_clear_error(tmp_path, capsys, text):
    from trackerd.errors import CalibrationError
    from trackerd.formats.calibration import load_calibration

    f = tmp_path / "rig.yaml"
    f.write_text(text)
    with pytest.raises(CalibrationError) as ei:
        load_calibration(f)
    msg = str(ei.value)
    assert str(f) in msg and "OpenCV" in msg and "line" in msg
    assert "FileStorage'> returned a result" not in msg and "exception set" not in msg
    assert main(["calib", "show", str(f)]) != 0
    assert "exception set" not in capsys.readouterr().err


# ============================================================================ silences and noise
def test_a_live_replay_that_cannot_keep_the_pace_says_so_once(monkeypatch, caplog):
    """The pace check: 25 frame sets/s arriving, one estimate every 0.5 s: one warning with both
    rates and what to do; a tracker fast enough: no warning."""
    from trackerd.commands import replay

    clock = FakeClock()
    monkeypatch.setattr(replay.time, "monotonic", clock)
    check = replay.PaceCheck(25.0, "300 particles x 10 iterations on cpu", window=4)
    check.t_ready = clock.t
    est = SimpleNamespace(tracking_state="initializing")
    with caplog.at_level("WARNING", logger="trackerd.replay"):
        clock.t += 20.0
        check(est)                                       # the automatic start: 20 s, 500 frame sets
        est.tracking_state = "tracking"
        for _ in range(12):
            clock.t += 0.5
            check(est)
    warns = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warns) == 2
    assert "automatic start took 20.0 s" in warns[0] and "500 frame periods" in warns[0] and "--lossless" in warns[0]
    assert "2.0 frame sets/s" in warns[1] and "25.0/s" in warns[1]
    assert "--lossless" in warns[1] and "particles" in warns[1] and "GPU" in warns[1]
    caplog.clear()
    fast = replay.PaceCheck(25.0, "x", window=4)
    fast.t_ready = clock.t
    with caplog.at_level("WARNING", logger="trackerd.replay"):
        for _ in range(6):
            clock.t += 0.03
            fast(est)
    assert fast.rate is not None and fast.start_s is not None and not caplog.records
    # said while the start is still running: the timer armed when the sources start
    caplog.clear()
    monkeypatch.undo()
    early = replay.PaceCheck(25.0, "x", start_sets=5)
    with caplog.at_level("WARNING", logger="trackerd.replay"):
        early.arm(lambda: (3, 37))
        time.sleep(1.5)
        early(SimpleNamespace(tracking_state="initializing"))       # the start ends later: no second word
    warns = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warns) == 1 and "has been running for" in warns[0] and "search 3 of 37" in warns[0]
    # armed for live real-time replays only
    cfg = SimpleNamespace(lossless=False, sources=SimpleNamespace(pacing="realtime", speed=1.0))
    assert replay.pace_check_for(cfg)[0] is not None
    assert replay.pace_check_for(SimpleNamespace(lossless=True, sources=cfg.sources)) == (None, None)


def test_the_status_line_shows_the_automatic_start(rec):
    """While the automatic start runs (many frame times on a CPU) the status line says so, with its
    progress, instead of "0.0 fps, latency -"."""
    from trackerd.daemon.pipeline import Pipeline
    from trackerd.formats.recording import Recording
    from trackerd.imaging.processing import ProcessingConfig
    from trackerd.track.offline import recording_observations, tracking_cameras
    from trackerd.track.config import TrackerConfig
    from trackerd.track.tracker import Tracker

    r = Recording.open(rec)
    proc = ProcessingConfig(tracking_size=SIZE)
    t = tiny_tracker(1)
    cfg = TrackerConfig.from_dict({**t, "advanced": {**t["advanced"], "init_slice": 3}})
    trk = Tracker(tracking_cameras(r, SIZE), "auto", cfg, device="cpu")
    assert trk.start_progress is None
    seen = []
    for idx, _, obs, _ in recording_observations(r, proc):
        trk.step(obs, idx)
        seen.append(trk.start_progress)
        if trk.initialized:
            break
    started = [p for p in seen if p is not None]
    assert started and started[0][0] >= 1 and all(done <= total for done, total in started)
    assert [p[0] for p in started] == sorted(p[0] for p in started)
    assert trk.start_progress is None                   # done: the usual line again
    stats = SimpleNamespace(latency_ms_last=None, latency_ms_p50=None, fps=0.0, published=0, drops_total=0)
    trk._start_total, trk.initialized, trk.start.done = 12, False, 3
    fake = SimpleNamespace(stats=lambda: stats, rig=SimpleNamespace(cameras=[0, 1, 2]), devices=["cpu"],
                           trackers=[trk])
    line = Pipeline.status_line(fake)
    assert "automatic start" in line and "3 of 12" in line and "latency -" not in line


def test_a_camera_held_back_by_a_busy_pipeline_is_not_silent(tmp_path):
    """On-demand reading (``--speed max``): a source waiting for the pipeline to take a frame is
    held, not silent."""
    from test_acquisition import videos
    from trackerd.capture.acquisition import AcquisitionManager
    from trackerd.capture.ringbuffer import RingBuffer
    from trackerd.capture.sources import VideoFileSource

    paths = videos(tmp_path, n_cams=2, n=10, fps=50.0)
    sources = [VideoFileSource(p, c, pacing="max") for c, p in enumerate(paths)]
    for s in sources:
        s.gate = threading.Semaphore(1)               # one frame, then the pipeline is busy
    mgr = AcquisitionManager(sources, mode="index", timeout_ms=50, silent_after_ms=200, ring=RingBuffer(4, "lossless"))
    mgr.start()
    try:
        assert mgr.ring.get(timeout=5.0) is not None
        time.sleep(0.6)
        states = [c["state"] for c in mgr.camera_status()]
    finally:
        mgr.stop(timeout=1.0)
    assert "silent" not in states, states


def test_warp_is_quiet_by_default_and_shown_with_verbose():
    code = ("import sys; from trackerd.warp_setup import set_verbose; set_verbose(len(sys.argv) > 1); "
            "from trackerd.track.engine import resolve_device; resolve_device('cpu'); print('done')")
    env = env_for_subprocess(CUDA_VISIBLE_DEVICES="")
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                           cwd=ROOT)
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stdout == "done\n", quiet.stdout
    assert "CUDA" not in quiet.stderr and "Warp" not in quiet.stderr, quiet.stderr
    loud = subprocess.run([sys.executable, "-c", code, "-v"], capture_output=True, text=True, env=env, timeout=120,
                          cwd=ROOT)
    assert "Warp " in loud.stdout, loud.stdout


def test_a_closed_pipe_ends_a_command_without_a_traceback(tmp_path):
    """``trackerd calib show F | head -1``: the reader is gone before the command writes."""
    from trackerd.formats.calibration import save_calibration
    from trackerd.formats.recording import Recording

    cal = save_calibration(Recording.open(tiny_recording(tmp_path / "r", frames=1, cameras=2)).cameras,
                           tmp_path / "rig.toml")
    for args in (["calib", "show", str(cal)], ["--help"], ["calib", "show", "--help"]):
        proc = subprocess.Popen([sys.executable, "-m", "trackerd", *args], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, env=env_for_subprocess())
        proc.stdout.close()                            # as `head` does once it has its line
        err = proc.stderr.read().decode()
        proc.wait(60)
        assert "Traceback" not in err and "BrokenPipe" not in err, err
        assert proc.returncode in (0, 141), (args, proc.returncode, err)


def test_view_serve_on_another_address_is_refused_before_anything_starts(capsys):
    t0 = time.monotonic()
    rc = main(["view", f"tcp://127.0.0.1:{_free_port()}", "--serve", f"0.0.0.0:{_free_port()}", "--count", "1"])
    assert rc != 0 and time.monotonic() - t0 < 5.0
    assert "--allow-remote" in capsys.readouterr().err


def test_exported_files_follow_the_umask(tmp_path):
    from test_export import random_states, write_poses

    poses = tmp_path / "p.jsonl"
    write_poses(poses, random_states(np.random.default_rng(0), 3))
    old = os.umask(0o022)
    try:
        assert main(["export", str(poses), "--to", "csv", str(tmp_path / "p.csv")]) == 0
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "p.csv").stat().st_mode) == 0o644


def test_a_busy_default_port_names_the_option_to_change():
    import zmq

    from trackerd.outputs.publisher import BindError, Publisher

    ctx = zmq.Context()
    holder = ctx.socket(zmq.PUB)
    port = holder.bind_to_random_port("tcp://127.0.0.1")
    try:
        with pytest.raises(BindError) as ei:
            Publisher(f"tcp://127.0.0.1:{port}").start()
    finally:
        holder.close(0)
        ctx.term()
    assert "--endpoint" in str(ei.value) and "publisher.endpoint" in str(ei.value)


def test_the_demo_runs_the_tracker_as_meant_and_the_readme_says_what_it_prints(tmp_path, monkeypatch):
    """The demo tracks the whole bundled clip with the tracker's defaults (the README's figures are
    for those), into ./trackerd-demo, and the README says what it prints."""
    import trackerd.commands.replay as replay
    import trackerd.sim.synth as synth
    from trackerd.commands.demo import clip_frames
    from trackerd.config import build_tracker_config
    from trackerd.track.config import TrackerConfig

    asked = {}
    real = synth.synthesize

    def small_synth(bvh, folder, **kw):
        asked.update(kw)
        return real(bvh, folder, **{**kw, "size": (96, 54), "frames": 2})

    class Stop(Exception):
        pass

    def no_run(cfg, target, viewer_options=None):
        asked["tracker"] = build_tracker_config(cfg)
        raise Stop

    monkeypatch.setattr(synth, "synthesize", small_synth)
    monkeypatch.setattr(replay, "run_replay", no_run)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(Stop):
        from trackerd.commands import demo
        import argparse
        p = argparse.ArgumentParser()
        demo.add_arguments(p)
        demo.run(p.parse_args([]))
    assert asked["frames"] == clip_frames(25.0) == 207
    defaults = TrackerConfig()
    assert (asked["tracker"].particles, asked["tracker"].iterations) == (defaults.particles, defaults.iterations)
    assert asked["tracker"] == defaults
    assert (tmp_path / "trackerd-demo" / "recording").is_dir()
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "./trackerd-demo" in readme and "mean joint error" in readme


def _calibration_for(names, size, path: Path) -> Path:
    from trackerd.formats.calibration import save_calibration
    from trackerd.formats.recording import Recording

    rec = Recording.open(tiny_recording(path.parent / "calrec", frames=1, cameras=len(names), size=size))
    cams = [dataclasses.replace(c, name=n) for c, n in zip(rec.cameras, names)]
    return save_calibration(cams, path)


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "config").glob("*.yaml")))
def test_every_example_config_passes_check(tmp_path, name):
    """``trackerd run -c FILE --check`` on each shipped example, with what it names created: the
    replay example's recording where it points (the one ``trackerd demo`` writes), the daemon
    example's calibration file."""
    text = (ROOT / "config" / name).read_text(encoding="utf-8")
    doc = yaml.safe_load(text)
    cfg_dir = tmp_path / "config"
    cfg_dir.mkdir()
    if doc.get("recording"):
        # a recording the user has: the one `trackerd demo` writes, run from the repository root
        assert (ROOT / "config" / doc["recording"]).resolve() == ROOT / "trackerd-demo" / "recording"
        tiny_recording((cfg_dir / doc["recording"]).resolve(), frames=2, cameras=2)
    cal = (doc.get("calibration") or {}).get("path")
    if cal:
        names = [c["name"] for c in doc["sources"]["cameras"]]
        local = tmp_path / "calibration.toml"
        _calibration_for(names, SIZE, local)
        text = text.replace(cal, str(local))
    (cfg_dir / name).write_text(text, encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "trackerd", "run", "-c", str(cfg_dir / name), "--check"],
                       capture_output=True, text=True, env=env_for_subprocess(), timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "OK" in r.stdout


def test_track_goes_on_until_the_last_camera_ends(tmp_path):
    """A camera that ends early: ``track`` goes on with the others until the last camera ends (as
    ``replay`` does), the ended camera marked invalid."""
    import shutil

    from trackerd.formats.recording import Recording
    from trackerd.track.offline import recording_observations
    from trackerd.imaging.processing import ProcessingConfig

    folder = tiny_recording(tmp_path / "rec", frames=6)
    r = Recording.open(folder)
    media = Path(r.entries[1].media)
    if media.is_dir():
        for f in sorted(media.iterdir())[4:]:
            f.unlink()
    else:
        import cv2
        cap = cv2.VideoCapture(str(media))
        frames = [cap.read()[1] for _ in range(4)]
        cap.release()
        tmp = media.with_name("short" + media.suffix)
        h, w = frames[0].shape[:2]
        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"FFV1"), 25.0, (w, h))
        for f in frames:
            vw.write(f)
        vw.release()
        shutil.move(tmp, media)
    r = Recording.open(folder)
    got = [(idx, [im is not None for im in images], [o.valid for o in obs])
           for idx, images, obs, _ in recording_observations(r, ProcessingConfig(tracking_size=SIZE))]
    assert [g[0] for g in got] == list(range(6))
    assert [g[1][1] for g in got] == [True] * 4 + [False] * 2
    out = tmp_path / "p.jsonl"
    assert _track(folder, out) == 0
    assert [x["frame"] for x in read_jsonl(out)] == list(range(6))
