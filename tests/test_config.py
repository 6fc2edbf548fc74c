"""The daemon's YAML configuration: defaults, path resolution, and rejection of bad input
(unknown keys, wrong types, out-of-range values, hostile YAML) naming the file and the dotted key."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from trackerd.config import (Config, build_processing_config, config_from_dict, load_config)
from trackerd.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent

MINIMAL = """
sources:
  cameras:
    - {name: cam0, video: videos/cam0.mp4}
    - {name: cam1, images: frames/cam1}
calibration: calib.toml
"""


def write(tmp_path: Path, text: str, name: str = "trackerd.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def rejects(tmp_path, text, key_fragment, expected_fragment=None) -> ConfigError:
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    e = ei.value
    assert e.source == str(p), e
    assert key_fragment in e.field, (e.field, str(e))
    if expected_fragment:
        assert expected_fragment in e.expected, str(e)
    return e


def test_minimal_defaults_and_relative_paths(tmp_path):
    cfg = load_config(write(tmp_path, MINIMAL))
    assert isinstance(cfg, Config)
    cams = cfg.sources.cameras
    assert [c.name for c in cams] == ["cam0", "cam1"]
    assert cams[0].kind == "video" and cams[0].video == tmp_path / "videos/cam0.mp4"
    assert cams[1].kind == "images" and cams[1].images == tmp_path / "frames/cam1"
    assert cfg.calibration.path == tmp_path / "calib.toml"
    # documented defaults (docs/configuration.md)
    assert cfg.sources.mode is None and cfg.sources.pacing == "realtime" and cfg.sources.speed == 1.0
    assert cfg.sources.loop is False
    assert cfg.ring_buffer.capacity == 8 and cfg.ring_buffer.policy == "live" and not cfg.lossless
    assert cfg.publisher.endpoint == "tcp://127.0.0.1:5555" and cfg.publisher.hwm == 100
    assert cfg.publisher.allow_remote is False and cfg.publisher.poses_jsonl is None
    assert cfg.devices.use == ["cpu"] and cfg.devices.fallback_to_cpu is False
    assert cfg.rerun.mode == "off" and cfg.record_input.path is None
    assert cfg.body.preset == "auto" and cfg.body.height is None
    assert cfg.timing.log is None and cfg.timing.fsync is False and cfg.timing.deadline_ms is None
    assert build_processing_config(cfg).tracking_size == (480, 270)


def test_full_example_config_loads():
    cfg = load_config(ROOT / "config" / "trackerd.example.yaml")
    assert cfg.sources.cameras, "the example configures cameras"
    assert cfg.publisher.endpoint.startswith("tcp://127.0.0.1")
    cfg = load_config(ROOT / "config" / "replay.example.yaml")
    assert cfg.recording is not None and cfg.lossless


def test_all_sections(tmp_path):
    cfg = load_config(write(tmp_path, MINIMAL + """
body: {preset: slim, height: 1.62}
devices: {use: [cuda:0, cpu], fallback_to_cpu: true}
processing: {tracking_size: [120, 68], threshold: 25, workers: 1, plates: plates}
ring_buffer: {capacity: 3, policy: lossless}
publisher: {endpoint: "tcp://127.0.0.1:0", hwm: 10, poses_jsonl: out/poses.jsonl}
timing: {log: out/timing.jsonl, deadline_ms: 33.3}
rerun: {mode: save, path: out/run.rrd}
record_input: {path: out/rec, fourcc: MJPG}
"""))
    assert cfg.body.preset == "slim" and cfg.body.height == 1.62
    assert cfg.devices.use == ["cuda:0", "cpu"] and cfg.devices.fallback_to_cpu
    pc = build_processing_config(cfg)
    assert pc.tracking_size == (120, 68) and pc.threshold == 25.0
    assert cfg.processing.workers == 1 and cfg.processing.plates == tmp_path / "plates"
    assert cfg.ring_buffer.policy == "lossless" and cfg.lossless
    assert cfg.publisher.poses_jsonl == tmp_path / "out/poses.jsonl"
    assert cfg.timing.log == tmp_path / "out/timing.jsonl" and cfg.timing.deadline_ms == pytest.approx(33.3)
    assert cfg.rerun.mode == "save" and cfg.rerun.path == tmp_path / "out/run.rrd"
    assert cfg.record_input.path == tmp_path / "out/rec" and cfg.record_input.fourcc == "MJPG"


def test_shorthands(tmp_path):
    cfg = load_config(write(tmp_path, MINIMAL + """
devices: [cuda]
body: large
rerun: serve
timing: t.jsonl
record_input: rec
"""))
    assert cfg.devices.use == ["cuda:0"]
    assert cfg.body.preset == "large"
    assert cfg.rerun.mode == "serve"
    assert cfg.timing.log == tmp_path / "t.jsonl"
    assert cfg.record_input.path == tmp_path / "rec"


def test_rerun_web_section(tmp_path):
    cfg = load_config(write(tmp_path, MINIMAL + "rerun: {mode: web, web_port: 0, port: 0, linger_s: 30}\n"))
    r = cfg.rerun
    assert (r.mode, r.bind, r.web_port, r.port, r.linger_s) == ("web", "127.0.0.1", 0, 0, 30.0)
    r = load_config(write(tmp_path, MINIMAL + "rerun: web\n")).rerun
    assert (r.web_port, r.port, r.linger_s, r.allow_remote) == (9090, 9876, 0.0, False)


def test_recording_supplies_sources(tmp_path):
    cfg = load_config(write(tmp_path, "recording: rec\nsources: {pacing: max}\n"))
    assert cfg.recording == tmp_path / "rec" and cfg.sources.pacing == "max"
    cfg = load_config(write(tmp_path, "recording: {path: /abs/rec}\nsources: {speed: max}\n"))
    assert cfg.recording == Path("/abs/rec") and cfg.sources.pacing == "max"


@pytest.mark.parametrize("text,key,expected", [
    (MINIMAL + "publsher: {}\n", "publsher", "a key of"),
    (MINIMAL + "ring_buffer: {capacity: 4, polcy: live}\n", "ring_buffer.polcy", "a key of"),
    (MINIMAL + "ring_buffer: {capacity: four}\n", "ring_buffer.capacity", "integer"),
    (MINIMAL + "ring_buffer: {capacity: 0}\n", "ring_buffer.capacity", "integer"),
    (MINIMAL + "ring_buffer: {policy: newest}\n", "ring_buffer.policy", "live, lossless"),
    (MINIMAL + "sources: {mode: fuzzy}\n", "sources", "a key of"),   # duplicate section: YAML keeps the last
    (MINIMAL.replace("calibration: calib.toml", "calibration: {path: c.toml, units: mm}"),
     "calibration.units", "a key of"),
    (MINIMAL + "devices: {use: [gpu0]}\n", "devices.use[0]", "cuda"),
    (MINIMAL + "devices: {fallback_to_cpu: yes please}\n", "devices.fallback_to_cpu", "true or false"),
    (MINIMAL + "publisher: {endpoint: 'tcp://0.0.0.0:5555'}\n", "publisher.endpoint", "loopback"),
    (MINIMAL + "publisher: {endpoint: 'udp://x'}\n", "publisher.endpoint", "ZeroMQ endpoint"),
    (MINIMAL + "publisher: {hwm: -1}\n", "publisher.hwm", "integer"),
    (MINIMAL + "timing: {deadline_ms: .nan}\n", "timing.deadline_ms", "finite"),
    (MINIMAL + "rerun: {mode: save}\n", "rerun.path", ".rrd"),
    (MINIMAL + "rerun: {mode: serve, memory_limit: '0'}\n", "rerun.memory_limit", "never 0"),
    (MINIMAL + "rerun: {mode: serve, bind: 0.0.0.0}\n", "rerun.bind", "loopback"),
    (MINIMAL + "rerun: {mode: web, bind: 0.0.0.0}\n", "rerun.bind", "loopback"),
    (MINIMAL + "rerun: {mode: web, port: 9000, web_port: 9000}\n", "rerun.web_port", "other than rerun.port"),
    (MINIMAL + "rerun: {mode: web, linger_s: -1}\n", "rerun.linger_s", "number"),
    (MINIMAL + "rerun: {mode: serve, port: 0}\n", "rerun.port", "integer"),
    (MINIMAL + "body: {height: 7}\n", "body.height", "number"),
    (MINIMAL + "processing: {threshold: 300}\n", "processing.threshold", "[0, 255]"),
    (MINIMAL + "processing: {thresold: 30}\n", "processing.thresold", "a key of"),
    (MINIMAL + "processing: {tracking_size: [120]}\n", "processing.tracking_size", "width, height"),
    (MINIMAL + "record_input: {path: r, fourcc: H264X}\n", "record_input.fourcc", "four-character"),
    (MINIMAL + "tracker: {particles: 0}\n", "tracker.particles", ">= 1"),
    (MINIMAL + "tracker: {particles: 10.5}\n", "tracker.particles", "integer"),
    (MINIMAL + "tracker: {partcles: 10}\n", "tracker.partcles", "a key of"),
    (MINIMAL + "tracker: {advanced: {speed: {arms: fast}}}\n", "tracker.advanced.speed.arms", "number"),
    (MINIMAL + "tracker: {advanced: {speed: {wings: 1.0}}}\n", "tracker.advanced.speed.wings", "a key of"),
])
def test_bad_values_name_the_key(tmp_path, text, key, expected):
    if key == "sources":
        text = MINIMAL.replace("sources:\n", "sources:\n  mode: fuzzy\n")
        key = "sources.mode"
        expected = "index, timestamp"
    rejects(tmp_path, text, key, expected)


@pytest.mark.parametrize("cams,key,expected", [
    ("- {name: a}", "sources.cameras[0]", "exactly one of"),
    ("- {name: a, video: a.mp4, images: b}", "sources.cameras[0]", "exactly one of"),
    ("- {video: a.mp4}", "sources.cameras[0].name", "camera name"),
    ("- {name: a, video: a.mp4}\n    - {name: a, video: b.mp4}", "sources.cameras[1].name", "unique"),
    ("- {name: a, device: -1}", "sources.cameras[0].device", "V4L2"),
    ("- {name: a, url: not-a-url}", "sources.cameras[0].url", "URL"),
    ("- {name: a, video: a.mp4, width: 0}", "sources.cameras[0].width", "integer"),
    ("- {name: a, video: a.mp4, colour: red}", "sources.cameras[0].colour", "a key of"),
    ("- [a, b]", "sources.cameras[0]", "mapping"),
])
def test_bad_cameras(tmp_path, cams, key, expected):
    rejects(tmp_path, f"sources:\n  cameras:\n    {cams}\ncalibration: c.toml\n", key, expected)


def test_missing_pieces(tmp_path):
    rejects(tmp_path, "ring_buffer: {capacity: 2}\n", "sources.cameras", "at least one camera")
    rejects(tmp_path, "sources:\n  cameras:\n    - {name: a, video: a.mp4}\n", "calibration.path")
    rejects(tmp_path, "recording: r\nsources:\n  cameras:\n    - {name: a, video: a.mp4}\n",
            "sources.cameras", "no cameras")
    rejects(tmp_path, "- just\n- a list\n", "(top level)", "mapping")


def test_missing_file_and_syntax_error(tmp_path):
    with pytest.raises(ConfigError) as ei:
        load_config(tmp_path / "nope.yaml")
    assert "nope.yaml" in str(ei.value) and "existing configuration file" in str(ei.value)
    p = write(tmp_path, "sources: {cameras: [\n")
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert str(p) in str(ei.value) and "line" in ei.value.field


def test_hostile_yaml_is_refused_without_side_effect(tmp_path):
    marker = tmp_path / "pwned"
    p = write(tmp_path, MINIMAL + f"tracker: !!python/object/apply:os.system ['touch {marker}']\n")
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert str(p) in str(ei.value) and "python" in str(ei.value)
    p2 = write(tmp_path, f"!!python/object/new:os.system ['touch {marker}']\n", "two.yaml")
    with pytest.raises(ConfigError):
        load_config(p2)
    assert not marker.exists()


def test_run_command_exits_78_naming_file_and_key(tmp_path):
    p = write(tmp_path, MINIMAL + "ring_buffer: {capacity: 4, polcy: live}\n")
    r = subprocess.run([sys.executable, "-m", "trackerd", "run", "-c", str(p)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 78, r.stderr
    assert str(p) in r.stderr and "ring_buffer.polcy" in r.stderr


def test_config_from_dict_without_file():
    cfg = config_from_dict({"recording": "/data/rec", "ring_buffer": {"policy": "lossless"}}, source="<args>",
                           base_dir="/")
    assert cfg.recording == Path("/data/rec") and cfg.lossless and cfg.source == "<args>"
    with pytest.raises(ConfigError) as ei:
        config_from_dict({"recording": 5}, source="<args>")
    assert ei.value.source == "<args>" and ei.value.field == "recording"


def test_processing_workers_auto(tmp_path):
    from trackerd.daemon.rig import processing_workers
    assert load_config(write(tmp_path, MINIMAL + "processing: {workers: auto}\n")).processing.workers is None
    assert load_config(write(tmp_path, MINIMAL)).processing.workers is None
    assert load_config(write(tmp_path, MINIMAL + "processing: {workers: 3}\n")).processing.workers == 3
    with pytest.raises(ConfigError, match="workers"):
        load_config(write(tmp_path, MINIMAL + "processing: {workers: many}\n"))
    assert processing_workers(4) == min(4, len(os.sched_getaffinity(0)))
    assert processing_workers(1) == 1


