"""The daemon's one YAML configuration, validated into nested dataclasses.

Loading happens in two steps (see docs/configuration.md for every key and its default):

1. :func:`load_config` reads the file with ``yaml.safe_load`` only (tags such as
   ``!!python/object/apply`` are refused by the safe loader) and
2. :func:`config_from_dict` validates the mapping section by section into :class:`Config`.

Nothing is opened here (no camera, no file besides the YAML itself); the service does that. Every
rejection is a :class:`~trackerd.errors.ConfigError` naming the file, the dotted key, what was
expected and what was found. Unknown keys are errors, never silently ignored. Relative paths are
resolved against the directory of the configuration file.

The ``tracker`` and ``processing`` sections are the records :class:`trackerd.track.config.TrackerConfig`
and :class:`trackerd.imaging.config.ProcessingConfig`, checked by the schema layer (trackerd.schema):
the YAML keys are those records' fields, with no second list to maintain.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from trackerd import schema
from trackerd.errors import ConfigError
from trackerd.imaging.config import ProcessingConfig
from trackerd.track.config import TrackerConfig

__all__ = [
    "Config", "CameraSourceConfig", "SourcesConfig", "CalibrationConfig", "BodyConfig", "DevicesConfig",
    "ProcessingSection", "RingBufferConfig", "CurveConfig", "PublisherConfig", "TimingConfig", "RerunConfig",
    "RecordInputConfig", "load_config", "read_config_doc", "config_from_dict", "build_processing_config",
    "build_tracker_config", "SOURCE_KINDS",
]

SOURCE_KINDS = ("video", "images", "device", "url", "synthetic")
RERUN_MODES = ("off", "save", "serve", "web", "connect", "spawn")
_DEVICE_RE = re.compile(r"^(cpu|cuda(:\d+)?)$")
_LOOPBACK_HOSTS = {"127.0.0.1", "localhost", "::1", "[::1]", "lo"}


# ============================================================================ dataclasses
@dataclass
class CameraSourceConfig:
    """One camera of ``sources.cameras``: exactly one of video / images / device / url / synthetic."""

    name: str
    kind: str                               # one of SOURCE_KINDS
    video: Path | None = None               # a video file (replayed as live)
    images: Path | None = None              # a folder of numbered images (or a glob pattern)
    device: int | str | None = None         # V4L2 index or /dev/videoN
    url: str | None = None                  # rtsp:// or http:// stream
    synthetic: dict[str, Any] | None = None  # options of trackerd.capture.sources.SyntheticSource
    width: int | None = None                # requested capture size (device/url), None = as delivered
    height: int | None = None
    fps: float | None = None                # requested rate (device) or image-folder rate
    fourcc: str | None = None               # e.g. "MJPG" for V4L2


@dataclass
class SourcesConfig:
    cameras: list[CameraSourceConfig] = field(default_factory=list)
    mode: str | None = None                 # "index" | "timestamp" (None: index for files, timestamp for live)
    tolerance_ms: float | None = None       # timestamp mode: max capture-time difference (None = half a frame)
    pacing: str = "realtime"                # "realtime" (files released on their timestamps) | "max"
    speed: float = 1.0                      # realtime pacing speed factor
    loop: bool = False                      # files: start again at the end
    fps: float | None = None                # nominal rate for sources without timestamps (None = recording's / 30)
    stall_timeout_ms: float = 1000.0        # a camera with no frame for this long is reported silent
    timeout_ms: float | None = None         # how long a frame set waits for a missing camera
                                            # (None: 200 ms live, 10 s lossless replay)
    max_frames: int | None = None           # stop after this many frame sets (None = until end / stop)


@dataclass
class CalibrationConfig:
    path: Path | None = None                # any format trackerd.formats.calibration.load_calibration reads


@dataclass
class BodyConfig:
    preset: str = "auto"                    # "auto" (the automatic start picks preset and scale),
                                            # trackerd/data/bodies/<preset>.yaml, a preset file, or "recording"
                                            # (the body in the recording's manifest)
    height: float | str | None = None       # metres, "auto" (the tracker estimates it) or None (preset's)


@dataclass
class DevicesConfig:
    use: list[str] = field(default_factory=lambda: ["cpu"])   # one evaluation thread per device
    fallback_to_cpu: bool = False           # a missing CUDA device: run on the CPU instead of exiting


@dataclass
class ProcessingSection:
    """``processing``: the fields of ProcessingConfig plus how the stage runs."""

    options: dict[str, Any] = field(default_factory=dict)   # ProcessingConfig fields by name
    workers: int | None = None              # threads of the ProcessingPool (cv2 releases the GIL);
                                            # None ("auto"): one per camera, at most the CPU count
    plates: Path | None = None              # folder of <camera name>.png background plates (trackerd plate)
    device: str = "auto"                    # where the stage runs: "host" (OpenCV threads), a Warp device
                                            # ("cuda:0", "cpu"), or "auto": the evaluation device when it is CUDA


@dataclass
class RingBufferConfig:
    capacity: int = 8                       # frame sets held between acquisition and processing
    policy: str = "live"                    # "live": overwrite the oldest | "lossless": block the producer


@dataclass
class CurveConfig:
    """ZeroMQ CURVE (encryption + client authentication) for a pose port that leaves the host."""

    server_secret_key: Path | None = None   # zmq.auth key file ("NAME.key_secret", trackerd keygen)
    authorized_keys: Path | None = None     # folder of the allowed clients' public key files (*.key)


@dataclass
class PublisherConfig:
    endpoint: str = "tcp://127.0.0.1:5555"  # ZeroMQ PUB bind address
    hwm: int = 100                          # send high-water mark (messages per subscriber)
    allow_remote: bool = False              # required to bind anything but loopback
    curve: CurveConfig | None = None
    poses_jsonl: Path | None = None         # also write every pose, one JSON line per frame set


@dataclass
class TimingConfig:
    log: Path | None = None                 # JSONL WCET log: one record per frame set + periodic summaries
    deadline_ms: float | None = None        # end-to-end budget per frame set (None = one frame period)
    fsync: bool = False                     # fsync every line (survives power loss; slower)


@dataclass
class RerunConfig:
    mode: str = "off"                       # off | save | serve | web | connect | spawn
    path: Path | None = None                # save: the .rrd file
    address: str | None = None              # connect: rerun+http://host:9876/relay
    port: int = 9876                        # serve, web: the gRPC relay's port (web: 0 = any free port)
    web_port: int = 9090                    # web: the HTTP port of the web viewer (0 = any free port)
    bind: str = "127.0.0.1"                 # serve, web: bind address (non-loopback needs allow_remote)
    allow_remote: bool = False
    memory_limit: str = "512MiB"            # serve: server-side buffer bound
    images: bool = True                     # log the camera images (decimated)
    image_every: int = 5                    # log images every N-th frame set
    linger_s: float = 0.0                   # serve, web: keep serving this long after the stream ends


@dataclass
class RecordInputConfig:
    path: Path | None = None                # folder to write the raw input into while tracking
    fourcc: str = "FFV1"                    # cv2.VideoWriter codec (FFV1: lossless, replays bit-exact)
    overwrite: bool = False                 # refuse to write into a non-empty folder unless true


@dataclass
class Config:
    """The whole configuration. ``source`` is the file it came from (for messages)."""

    source: str | None = None
    base_dir: Path = field(default_factory=Path.cwd)
    sources: SourcesConfig = field(default_factory=SourcesConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    recording: Path | None = None           # a recording folder supplying sources + calibration
    body: BodyConfig = field(default_factory=BodyConfig)
    tracker: dict[str, Any] = field(default_factory=dict)      # TrackerConfig fields by name
    devices: DevicesConfig = field(default_factory=DevicesConfig)
    processing: ProcessingSection = field(default_factory=ProcessingSection)
    ring_buffer: RingBufferConfig = field(default_factory=RingBufferConfig)
    publisher: PublisherConfig = field(default_factory=PublisherConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    record_input: RecordInputConfig = field(default_factory=RecordInputConfig)

    @property
    def lossless(self) -> bool:
        return self.ring_buffer.policy == "lossless"


# ============================================================================ loading
def load_config(path) -> Config:
    """Read and validate a YAML configuration file (``yaml.safe_load`` only)."""
    path = Path(path)
    doc = read_config_doc(path)
    return config_from_dict(doc, source=path, base_dir=path.resolve().parent)


def read_config_doc(path) -> dict:
    """The parsed YAML mapping of a configuration file, not yet validated (commands merge their
    command-line options into it before :func:`config_from_dict`)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(path, "(file)", "an existing configuration file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(path, "(file)", "a readable UTF-8 text file", str(e)) from None
    try:
        doc = yaml.safe_load(text)
    except yaml.constructor.ConstructorError as e:     # a tag the safe loader refuses (!!python/...)
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else "(syntax)"
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(path, where, "plain YAML (safe subset: no python/* tags)", str(problem)) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else "(syntax)"
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(path, where, "valid YAML syntax (a YAML syntax error)", str(problem)) from None
    except (ValueError, TypeError, IndexError, OverflowError, RecursionError) as e:
        # PyYAML's safe constructors raise these for bad typed scalars (`!!int 1e`, `!!float ''`)
        raise ConfigError(path, "(syntax)", "plain YAML with valid scalar values", f"{type(e).__name__}: {e}") from None
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise ConfigError(path, "(top level)", "a mapping of sections", type(doc).__name__)
    return doc


def config_from_dict(doc: Any, source=None, base_dir=None) -> Config:
    """Validate a plain mapping (as parsed from YAML) into :class:`Config`."""
    v = _Validator(source, Path(base_dir) if base_dir is not None else Path.cwd())
    if not isinstance(doc, dict):
        raise v.err("(top level)", "a mapping of sections", type(doc).__name__)
    sections = {"sources", "calibration", "recording", "body", "tracker", "devices", "processing",
                "ring_buffer", "publisher", "timing", "rerun", "record_input"}
    v.no_unknown(doc, "", sections)
    cfg = Config(source=None if source is None else str(source), base_dir=v.base)
    cfg.recording = _recording(v, doc.get("recording"))
    cfg.sources = _sources(v, doc.get("sources"), have_recording=cfg.recording is not None)
    cfg.calibration = _calibration(v, doc.get("calibration"))
    cfg.body = _body(v, doc.get("body"))
    cfg.tracker = _tracker(v, doc.get("tracker"))
    cfg.devices = _devices(v, doc.get("devices"))
    cfg.processing = _processing(v, doc.get("processing"))
    cfg.ring_buffer = _ring(v, doc.get("ring_buffer"))
    cfg.publisher = _publisher(v, doc.get("publisher"))
    cfg.timing = _timing(v, doc.get("timing"))
    cfg.rerun = _rerun(v, doc.get("rerun"))
    cfg.record_input = _record_input(v, doc.get("record_input"))
    if cfg.recording is None and not cfg.sources.cameras:
        raise v.err("sources.cameras", "at least one camera (or a `recording:` folder)", None)
    if cfg.sources.cameras and cfg.recording is None and cfg.calibration.path is None:
        raise v.err("calibration.path", "a calibration file for the configured cameras", None)
    return cfg


# ============================================================================ validation helpers
class _Validator:
    """Small typed getters that raise ConfigError(file, dotted.key, expected, got)."""

    def __init__(self, source, base: Path):
        self.source = source
        self.base = base

    def err(self, key: str, expected: str, got) -> ConfigError:
        return ConfigError(self.source, key or "(top level)", expected, got)

    def mapping(self, value, key: str, allow_none: bool = True) -> dict:
        if value is None and allow_none:
            return {}
        if not isinstance(value, dict):
            raise self.err(key, "a mapping", value)
        for k in value:
            if not isinstance(k, str):
                raise self.err(f"{key}.{k}" if key else str(k), "string keys", k)
        return value

    def no_unknown(self, d: dict, key: str, allowed) -> None:
        for k in d:
            if k not in allowed:
                raise self.err(_join(key, k), schema.unknown_key_text(str(k), sorted(allowed), key), k)

    def boolean(self, d, k, key, default):
        if k not in d:
            return default
        val = d[k]
        if not isinstance(val, bool):
            raise self.err(_join(key, k), "true or false", val)
        return val

    def integer(self, d, k, key, default, lo=None, hi=None, allow_none=False):
        if k not in d:
            return default
        val = d[k]
        if val is None and allow_none:
            return None
        if isinstance(val, bool) or not isinstance(val, int):
            raise self.err(_join(key, k), _range_text("an integer", lo, hi), val)
        if (lo is not None and val < lo) or (hi is not None and val > hi):
            raise self.err(_join(key, k), _range_text("an integer", lo, hi), val)
        return val

    def number(self, d, k, key, default, lo=None, hi=None, allow_none=False, lo_open=False):
        if k not in d:
            return default
        val = d[k]
        if val is None and allow_none:
            return None
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
            raise self.err(_join(key, k), _range_text("a finite number", lo, hi, lo_open), val)
        if (lo is not None and (val < lo or (lo_open and val == lo))) or (hi is not None and val > hi):
            raise self.err(_join(key, k), _range_text("a finite number", lo, hi, lo_open), val)
        return float(val)

    def string(self, d, k, key, default, choices=None, allow_none=False):
        if k not in d:
            return default
        val = d[k]
        if val is None and allow_none:
            return None
        if not isinstance(val, str) or (choices is None and not val):
            raise self.err(_join(key, k), "a non-empty string" if choices is None else
                           f"one of {', '.join(choices)}", val)
        if choices is not None and val not in choices:
            raise self.err(_join(key, k), f"one of {', '.join(choices)}", val)
        return val

    def path(self, d, k, key, default=None):
        if k not in d or d[k] is None:
            return default
        val = d[k]
        if not isinstance(val, str) or not val:
            raise self.err(_join(key, k), "a file or folder path (string)", val)
        return self.resolve(val)

    def resolve(self, val: str) -> Path:
        p = Path(val).expanduser()
        return p if p.is_absolute() else (self.base / p)


def _join(key: str, k) -> str:
    return f"{key}.{k}" if key else str(k)


def _range_text(what, lo, hi, lo_open=False) -> str:
    if lo is not None and hi is not None:
        return f"{what} in {'(' if lo_open else '['}{lo}, {hi}]"
    if lo is not None:
        return f"{what} {'>' if lo_open else '>='} {lo}"
    if hi is not None:
        return f"{what} <= {hi}"
    return what


# ============================================================================ sections
def _recording(v: _Validator, value) -> Path | None:
    if value is None:
        return None
    if isinstance(value, dict):
        v.mapping(value, "recording")
        v.no_unknown(value, "recording", {"path"})
        p = v.path(value, "path", "recording")
        if p is None:
            raise v.err("recording.path", "the path of a recording folder", None)
        return p
    if isinstance(value, str) and value:
        return v.resolve(value)
    raise v.err("recording", "the path of a recording folder (or {path: ...})", value)


def _sources(v: _Validator, value, have_recording: bool) -> SourcesConfig:
    key = "sources"
    d = v.mapping(value, key)
    v.no_unknown(d, key, {"cameras", "mode", "tolerance_ms", "pacing", "speed", "loop", "fps",
                          "stall_timeout_ms", "timeout_ms", "max_frames"})
    s = SourcesConfig()
    s.mode = v.string(d, "mode", key, s.mode, choices=("index", "timestamp"), allow_none=True)
    s.tolerance_ms = v.number(d, "tolerance_ms", key, None, lo=0.0, hi=10_000.0, allow_none=True, lo_open=True)
    s.pacing = v.string(d, "pacing", key, s.pacing, choices=("realtime", "max"))
    if "speed" in d and d["speed"] == "max":        # `speed: max` is the same as `pacing: max`
        s.pacing = "max"
    else:
        s.speed = v.number(d, "speed", key, s.speed, lo=0.0, hi=100.0, lo_open=True)
    s.loop = v.boolean(d, "loop", key, s.loop)
    s.fps = v.number(d, "fps", key, None, lo=0.0, hi=10_000.0, allow_none=True, lo_open=True)
    s.stall_timeout_ms = v.number(d, "stall_timeout_ms", key, s.stall_timeout_ms, lo=1.0, hi=600_000.0)
    s.timeout_ms = v.number(d, "timeout_ms", key, None, lo=1.0, hi=600_000.0, allow_none=True)
    s.max_frames = v.integer(d, "max_frames", key, None, lo=1, allow_none=True)
    cams = d.get("cameras")
    if cams is None:
        cams = []
    if not isinstance(cams, list):
        raise v.err("sources.cameras", "a list of cameras ({name, video|images|device|url|synthetic})", cams)
    if cams and have_recording:
        raise v.err("sources.cameras", "no cameras when `recording:` supplies them", f"{len(cams)} cameras")
    names = set()
    for i, c in enumerate(cams):
        cam = _camera(v, c, f"sources.cameras[{i}]")
        if cam.name in names:
            raise v.err(f"sources.cameras[{i}].name", "unique camera names", cam.name)
        names.add(cam.name)
        s.cameras.append(cam)
    return s


def _camera(v: _Validator, value, key: str) -> CameraSourceConfig:
    d = v.mapping(value, key, allow_none=False)
    v.no_unknown(d, key, {"name", *SOURCE_KINDS, "width", "height", "fps", "fourcc"})
    name = v.string(d, "name", key, None)
    if name is None:
        raise v.err(f"{key}.name", "a camera name (matching the calibration)", None)
    kinds = [k for k in SOURCE_KINDS if k in d]
    if len(kinds) != 1:
        raise v.err(key, "exactly one of " + ", ".join(SOURCE_KINDS), kinds or None)
    kind = kinds[0]
    cam = CameraSourceConfig(name=name, kind=kind)
    if kind == "video":
        cam.video = v.path(d, "video", key)
        if cam.video is None:
            raise v.err(f"{key}.video", "a video file path", None)
    elif kind == "images":
        cam.images = v.path(d, "images", key)
        if cam.images is None:
            raise v.err(f"{key}.images", "an image folder path", None)
    elif kind == "device":
        dev = d["device"]
        if isinstance(dev, bool) or not isinstance(dev, (int, str)) or (isinstance(dev, int) and dev < 0) \
                or (isinstance(dev, str) and not dev):
            raise v.err(f"{key}.device", "a V4L2 index (0, 1, ...) or a device path (/dev/video0)", dev)
        cam.device = dev
    elif kind == "url":
        url = d["url"]
        if not isinstance(url, str) or "://" not in url:
            raise v.err(f"{key}.url", "a stream URL (rtsp://..., http://...)", url)
        cam.url = url
    else:
        syn = d["synthetic"]
        if syn is None or syn is True:
            syn = {}
        if not isinstance(syn, dict):
            raise v.err(f"{key}.synthetic", "a mapping of SyntheticSource options (or true)", syn)
        cam.synthetic = dict(syn)
    cam.width = v.integer(d, "width", key, None, lo=1, hi=16384, allow_none=True)
    cam.height = v.integer(d, "height", key, None, lo=1, hi=16384, allow_none=True)
    cam.fps = v.number(d, "fps", key, None, lo=0.0, hi=10_000.0, allow_none=True, lo_open=True)
    cam.fourcc = v.string(d, "fourcc", key, None, allow_none=True)
    if cam.fourcc is not None and len(cam.fourcc) != 4:
        raise v.err(f"{key}.fourcc", "a four-character code such as MJPG", cam.fourcc)
    return cam


def _calibration(v: _Validator, value) -> CalibrationConfig:
    if isinstance(value, str):              # `calibration: file.toml` shorthand
        return CalibrationConfig(path=v.resolve(value))
    d = v.mapping(value, "calibration")
    v.no_unknown(d, "calibration", {"path"})
    return CalibrationConfig(path=v.path(d, "path", "calibration"))


def _body(v: _Validator, value) -> BodyConfig:
    if isinstance(value, str):              # `body: medium` shorthand
        return BodyConfig(preset=value)
    d = v.mapping(value, "body")
    v.no_unknown(d, "body", {"preset", "height"})
    b = BodyConfig()
    b.preset = v.string(d, "preset", "body", b.preset)
    if b.preset.endswith((".yaml", ".yml")):
        b.preset = str(v.resolve(b.preset))
    h = d.get("height")
    if h is None or h == "auto":
        b.height = h
    else:
        b.height = v.number(d, "height", "body", None, lo=0.5, hi=2.6)
    return b


def _devices(v: _Validator, value) -> DevicesConfig:
    if isinstance(value, (list, str)):      # `devices: [cuda:0, cuda:1]` shorthand
        value = {"use": value}
    d = v.mapping(value, "devices")
    v.no_unknown(d, "devices", {"use", "fallback_to_cpu"})
    out = DevicesConfig()
    use = d.get("use", out.use)
    if isinstance(use, str):
        use = [use]
    if not isinstance(use, list) or not use:
        raise v.err("devices.use", "a non-empty list of devices (cpu, cuda:0, cuda:1, ...)", use)
    for i, dev in enumerate(use):
        if not isinstance(dev, str) or not _DEVICE_RE.match(dev):
            raise v.err(f"devices.use[{i}]", "cpu, cuda or cuda:N", dev)
    if len(set(use)) != len(use):
        raise v.err("devices.use", "each device at most once", use)
    out.use = ["cuda:0" if u == "cuda" else u for u in use]
    out.fallback_to_cpu = v.boolean(d, "fallback_to_cpu", "devices", out.fallback_to_cpu)
    return out


def _processing(v: _Validator, value) -> ProcessingSection:
    d = dict(v.mapping(value, "processing"))
    sec = ProcessingSection()
    if d.get("workers", "auto") != "auto":
        sec.workers = v.integer(d, "workers", "processing", sec.workers, lo=1, hi=256)
    sec.plates = v.path(d, "plates", "processing")
    dev = d.get("device", sec.device)
    if not isinstance(dev, str) or not (dev in ("host", "auto") or _DEVICE_RE.match(dev)):
        raise v.err("processing.device", "host, auto, cpu, cuda or cuda:N", dev)
    sec.device = "cuda:0" if dev == "cuda" else dev
    d.pop("workers", None)
    d.pop("plates", None)
    d.pop("device", None)
    ProcessingConfig.from_dict(d, source=v.source, prefix="processing")
    sec.options = d
    return sec


def _ring(v: _Validator, value) -> RingBufferConfig:
    d = v.mapping(value, "ring_buffer")
    v.no_unknown(d, "ring_buffer", {"capacity", "policy"})
    r = RingBufferConfig()
    r.capacity = v.integer(d, "capacity", "ring_buffer", r.capacity, lo=1, hi=4096)
    r.policy = v.string(d, "policy", "ring_buffer", r.policy, choices=("live", "lossless"))
    return r


def _endpoint_host(endpoint: str) -> str | None:
    m = re.match(r"^(tcp|ipc|inproc)://(.+)$", endpoint)
    if not m:
        return None
    if m.group(1) != "tcp":
        return ""
    rest = m.group(2)
    if rest.startswith("["):                       # [::1]:5555
        return rest[: rest.find("]") + 1] if "]" in rest else None
    host, sep, _port = rest.rpartition(":")
    return host if sep else None


def _publisher(v: _Validator, value) -> PublisherConfig:
    key = "publisher"
    d = v.mapping(value, key)
    v.no_unknown(d, key, {"endpoint", "hwm", "allow_remote", "curve", "poses_jsonl"})
    p = PublisherConfig()
    p.endpoint = v.string(d, "endpoint", key, p.endpoint)
    host = _endpoint_host(p.endpoint)
    if host is None:
        raise v.err("publisher.endpoint", "a ZeroMQ endpoint such as tcp://127.0.0.1:5555 (or ipc://path)",
                    p.endpoint)
    p.hwm = v.integer(d, "hwm", key, p.hwm, lo=1, hi=1_000_000)
    p.allow_remote = v.boolean(d, "allow_remote", key, p.allow_remote)
    p.poses_jsonl = v.path(d, "poses_jsonl", key)
    if host and host not in _LOOPBACK_HOSTS and not p.allow_remote:
        raise v.err("publisher.endpoint", "a loopback address (127.0.0.1, ::1) unless publisher.allow_remote "
                    "is true", p.endpoint)
    if d.get("curve") is not None:
        cd = v.mapping(d["curve"], "publisher.curve")
        v.no_unknown(cd, "publisher.curve", {"server_secret_key", "authorized_keys"})
        c = CurveConfig(server_secret_key=v.path(cd, "server_secret_key", "publisher.curve"),
                        authorized_keys=v.path(cd, "authorized_keys", "publisher.curve"))
        if c.server_secret_key is None:
            raise v.err("publisher.curve.server_secret_key", "the daemon's secret key file (trackerd keygen)", None)
        if c.authorized_keys is None:
            raise v.err("publisher.curve.authorized_keys", "a folder of allowed client public keys (*.key)", None)
        p.curve = c
    return p


def _timing(v: _Validator, value) -> TimingConfig:
    if isinstance(value, str):
        return TimingConfig(log=v.resolve(value))
    d = v.mapping(value, "timing")
    v.no_unknown(d, "timing", {"log", "deadline_ms", "fsync"})
    t = TimingConfig()
    t.log = v.path(d, "log", "timing")
    t.deadline_ms = v.number(d, "deadline_ms", "timing", None, lo=0.0, hi=600_000.0, allow_none=True,
                             lo_open=True)
    t.fsync = v.boolean(d, "fsync", "timing", t.fsync)
    return t


def _rerun(v: _Validator, value) -> RerunConfig:
    if value is None or value is False or value == "off":
        return RerunConfig()
    if isinstance(value, str):
        value = {"mode": value}
    key = "rerun"
    d = v.mapping(value, key)
    v.no_unknown(d, key, {"mode", "path", "address", "port", "web_port", "bind", "allow_remote", "memory_limit",
                          "images", "image_every", "linger_s"})
    r = RerunConfig()
    r.mode = v.string(d, "mode", key, r.mode, choices=RERUN_MODES)
    r.path = v.path(d, "path", key)
    r.address = v.string(d, "address", key, None, allow_none=True)
    r.port = v.integer(d, "port", key, r.port, lo=0 if r.mode == "web" else 1, hi=65535)
    r.web_port = v.integer(d, "web_port", key, r.web_port, lo=0, hi=65535)
    r.bind = v.string(d, "bind", key, r.bind)
    r.allow_remote = v.boolean(d, "allow_remote", key, r.allow_remote)
    r.memory_limit = v.string(d, "memory_limit", key, r.memory_limit)
    if not re.match(r"^\d+(\.\d+)?\s*(B|KiB|MiB|GiB|KB|MB|GB|%)?$", r.memory_limit) or \
            re.match(r"^0+(\.0+)?\s*\D*$", r.memory_limit):
        raise v.err("rerun.memory_limit", "a positive size such as 512MiB or 25% (never 0)", r.memory_limit)
    r.images = v.boolean(d, "images", key, r.images)
    r.image_every = v.integer(d, "image_every", key, r.image_every, lo=1, hi=100_000)
    r.linger_s = v.number(d, "linger_s", key, r.linger_s, lo=0.0)
    if r.mode == "save" and r.path is None:
        raise v.err("rerun.path", "the .rrd file to save into (rerun.mode: save)", None)
    if r.mode == "connect" and not r.address:
        raise v.err("rerun.address", "the viewer address, e.g. rerun+http://host:9876/relay (mode: connect)",
                    None)
    if r.mode == "web" and r.port and r.port == r.web_port:
        raise v.err("rerun.web_port", "a port other than rerun.port (the relay's)", r.web_port)
    if r.mode in ("serve", "web") and r.bind not in _LOOPBACK_HOSTS and not r.allow_remote:
        raise v.err("rerun.bind", "a loopback address unless rerun.allow_remote is true", r.bind)
    return r


def _record_input(v: _Validator, value) -> RecordInputConfig:
    if value is None:
        return RecordInputConfig()
    if isinstance(value, str):
        return RecordInputConfig(path=v.resolve(value))
    d = v.mapping(value, "record_input")
    v.no_unknown(d, "record_input", {"path", "fourcc", "overwrite"})
    r = RecordInputConfig()
    r.path = v.path(d, "path", "record_input")
    r.fourcc = v.string(d, "fourcc", "record_input", r.fourcc)
    if len(r.fourcc) != 4:
        raise v.err("record_input.fourcc", "a four-character codec code such as mp4v or MJPG", r.fourcc)
    r.overwrite = v.boolean(d, "overwrite", "record_input", r.overwrite)
    return r


def _tracker(v: _Validator, value) -> dict:
    d = v.mapping(value, "tracker")
    TrackerConfig.from_dict(d, source=v.source, prefix="tracker")
    return dict(d)


# ============================================================================ building the stage configs
def build_processing_config(cfg: Config) -> ProcessingConfig:
    """``cfg.processing.options`` as a :class:`~trackerd.imaging.config.ProcessingConfig`."""
    return ProcessingConfig.from_dict(cfg.processing.options, source=cfg.source, prefix="processing")


def build_tracker_config(cfg: Config, **overrides) -> TrackerConfig:
    """``cfg.tracker`` with ``overrides`` merged in (command-line options; ``advanced`` merged key by
    key) as a :class:`~trackerd.track.config.TrackerConfig`."""
    doc = schema.merge(cfg.tracker, {k: v for k, v in overrides.items() if v is not None})
    return TrackerConfig.from_dict(doc, source=cfg.source, prefix="tracker")
