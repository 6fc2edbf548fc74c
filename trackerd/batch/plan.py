"""The tasks of a batch, their keys and where their results lie.

A task is one (recording, configuration, seed) on one device. Its key is the recording's content id
(a hash of every file the manifest names), the configuration's hash (the tracker's and the image
processing's resolved configuration for that recording, the seed left out, with the body, the frame
range and the passes), the seed and the device. A task is finished when its folder holds a
``task.json`` with that key and the ``poses.jsonl`` it describes (size and SHA-256); a rerun skips
finished tasks and runs the others again.

Layout under the output folder (docs/batch.md)::

    DIR/runs/<recording>.<content id>/<configuration>.<config hash>/seed<N>.<device>/
        poses.jsonl    what trackerd track writes
        task.json      the key, the track's summary, fitness, accuracy (with ground truth)
        failed.json    the error of the last failed attempt (gone once the task finishes)
    DIR/summary.json, DIR/summary.md
"""
from __future__ import annotations

import argparse
import hashlib
import io
import json
import logging
import os
import re
import tarfile
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import yaml

from trackerd import schema
from trackerd.errors import ConfigError, RecordingError

log = logging.getLogger(__name__)

__all__ = ["Configuration", "BatchTask", "Plan", "parse_seeds", "load_configurations", "tracker_configurations",
           "recording_files", "content_id", "plan_batch", "finished_record", "write_atomic", "pack_recording",
           "write_result", "write_failure"]

SHIP_LIMIT = 64 * 1024 * 1024
"""Largest recording (bytes, all its files) that ``--ship auto`` sends with its tasks."""

# the TrackOptions fields a configuration may set: the seed and the device belong to the batch
CONFIG_KEYS = ("particles", "iterations", "body", "size", "background", "start", "frames", "tracker",
               "processing", "passes")
BACKGROUNDS = ("plate", "median", "mog2", "knn")


def parse_seeds(text: str) -> list[int]:
    """"1-4,9" -> [1, 2, 3, 4, 9] (argparse type: a bad list is an ArgumentTypeError)."""
    out: list[int] = []
    try:
        for part in str(text).split(","):
            part = part.strip()
            if not part:
                continue
            a, _, b = part.partition("-")
            lo, hi = int(a), int(b or a)
            if hi < lo or lo < 0:
                raise ValueError(part)
            out.extend(range(lo, hi + 1))
    except ValueError:
        out = []
    if not out:
        raise argparse.ArgumentTypeError(f"seeds like 1-10 or 1,3,5 (got {text!r})")
    return list(dict.fromkeys(out))


@dataclass(frozen=True)
class Configuration:
    """A named set of ``trackerd track`` options (TrackOptions without seed and device)."""

    label: str
    options: dict = field(default_factory=dict)
    source: str = "command line"       # where it was given, for error messages


def _label_ok(label) -> bool:
    return isinstance(label, str) and re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.+-]{0,63}", label) is not None


def _check_options(d, source: str, prefix: str) -> dict:
    """A configuration's options, checked key by key (the tracker's and the processing's own fields
    are checked against each recording by TrackOptions.configs)."""
    if not isinstance(d, dict):
        raise ConfigError(source, prefix, "a mapping of trackerd track options", d)
    out = {}
    for k, v in d.items():
        key = f"{prefix}.{k}"
        if k == "seed" or k == "device":
            raise ConfigError(source, key, f"no {k} here: the batch's --{k}{'s' if k == 'seed' else ''} sets it", v)
        if k not in CONFIG_KEYS:
            raise ConfigError(source, key, f"one of {', '.join(CONFIG_KEYS)}")
        if k in ("particles", "iterations", "passes", "start", "frames"):
            lo = 0 if k == "start" else 1
            if not (v is None and k == "frames") and (isinstance(v, bool) or not isinstance(v, int) or v < lo
                                                      or (k == "passes" and v not in (1, 2))):
                raise ConfigError(source, key, "1 or 2" if k == "passes" else f"an integer >= {lo}", v)
        elif k in ("tracker", "processing"):
            if not isinstance(v, dict):
                raise ConfigError(source, key, "a mapping of fields", v)
            if "seed" in v:
                raise ConfigError(source, f"{key}.seed", "no seed here: the batch's --seeds sets it", v["seed"])
        elif k == "size":
            if isinstance(v, str):
                try:
                    v = [int(x) for x in v.lower().split("x")]
                except ValueError:
                    v = None
            if (not isinstance(v, (list, tuple)) or len(v) != 2
                    or any(isinstance(x, bool) or not isinstance(x, int) or x < 8 for x in v)):
                raise ConfigError(source, key, "WIDTHxHEIGHT or [width, height] in pixels", d[k])
            v = tuple(v)
        elif k == "background":
            if v is not None and v not in BACKGROUNDS:
                raise ConfigError(source, key, f"one of {', '.join(BACKGROUNDS)}", v)
        elif k == "body":
            if not isinstance(v, str) or not v:
                raise ConfigError(source, key, "auto, recording, a preset name or a body YAML path", v)
        out[k] = v
    return out


def load_configurations(path: str | Path) -> list[Configuration]:
    """The configurations of a batch YAML file::

        configurations:
          default: {}
          fast: {tracker: {particles: 100, iterations: 5}, passes: 2}
    """
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(path, "(file)", "a readable batch configuration YAML", str(e)) from None
    except yaml.YAMLError as e:
        raise ConfigError(path, "(yaml)", "valid YAML", str(e)) from None
    if not isinstance(doc, dict) or set(doc) != {"configurations"}:
        raise ConfigError(path, "(top level)", "a mapping with the one key configurations",
                          sorted(doc) if isinstance(doc, dict) else doc)
    confs = doc["configurations"]
    if not isinstance(confs, dict) or not confs:
        raise ConfigError(path, "configurations", "a non-empty mapping of label: options", confs)
    out = []
    for label, opts in confs.items():
        if not _label_ok(label):
            raise ConfigError(path, f"configurations.{label}", "a label of letters, digits, _ . + - (64 at most)")
        out.append(Configuration(label, _check_options(opts or {}, str(path), f"configurations.{label}"), str(path)))
    return out


def tracker_configurations(texts: list[str]) -> list[Configuration]:
    """``--tracker JSON`` or ``--tracker LABEL=JSON`` (tracker settings, as ``trackerd
    track --tracker``), one configuration each, labelled tracker1, tracker2, ... when unnamed."""
    out = []
    for k, text in enumerate(texts, 1):
        label, js = f"tracker{k}", text.strip()
        if not js.startswith("{"):
            label, eq, js = js.partition("=")
            if not eq or not _label_ok(label):
                raise ConfigError("--tracker", "(value)", "a JSON object or LABEL=JSON", text)
        try:
            d = json.loads(js)
        except json.JSONDecodeError as e:
            raise ConfigError("--tracker", label, "a JSON object of tracker settings", str(e)) from None
        if not isinstance(d, dict):
            raise ConfigError("--tracker", label, "a JSON object of tracker settings", d)
        out.append(Configuration(label, _check_options({"tracker": d}, "--tracker", label), "--tracker"))
    return out


# ------------------------------------------------------------------------------------- recordings
def recording_files(rec) -> list[Path]:
    """Every file of ``rec`` (a :class:`~trackerd.formats.recording.Recording`) that tracking
    reads: the manifest, the calibration, the ground truth, and per camera its video or images,
    its background plate and its timestamps."""
    files = [rec.manifest_path, rec.calibration_path]
    if rec.ground_truth_path is not None:
        files.append(rec.ground_truth_path)
    for e in rec.entries:
        if e.video is not None:
            files.append(e.video)
        elif e.images is not None:
            i = 0
            while rec.frames is None or i < rec.frames:
                p = Path(e.image_path(i))
                if not p.is_file():
                    break
                files.append(p)
                i += 1
        files += [p for p in (e.background, e.timestamps) if p is not None]
    return [Path(os.path.abspath(p)) for p in dict.fromkeys(files)]


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def content_id(rec, cache: Path | None = None) -> str:
    """SHA-256 over the recording's files (their names relative to its folder and their contents):
    the same recording copied elsewhere keeps its id, a changed frame or calibration changes it.
    ``cache``: a JSON file of ids by manifest path with each file's size and modification time, so
    that an unchanged recording is not read again."""
    files = recording_files(rec)
    root = Path(os.path.abspath(rec.root))
    stamp = []
    for p in files:
        st = p.stat()
        stamp.append([str(p), st.st_size, st.st_mtime_ns])
    known = {}
    if cache is not None and cache.exists():
        try:
            known = json.loads(cache.read_text())
        except (OSError, ValueError):
            known = {}
    key = str(Path(os.path.abspath(rec.manifest_path)))
    if known.get(key, {}).get("files") == stamp:
        return known[key]["id"]
    h = hashlib.sha256()
    for p in files:
        name = os.path.relpath(p, root) if p.is_relative_to(root) else str(p)
        h.update(f"{name}\0{_digest(p)}\n".encode())
    cid = h.hexdigest()
    if cache is not None:
        known[key] = {"files": stamp, "id": cid}
        cache.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(cache, json.dumps(known).encode())
    return cid


def pack_recording(rec) -> bytes:
    """The recording's files as an uncompressed tar (names relative to its folder), to ship with its
    tasks to workers that cannot read the folder; RecordingError if a file lies outside it."""
    root = Path(os.path.abspath(rec.root))
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for p in recording_files(rec):
            if not p.is_relative_to(root):
                raise RecordingError(rec.manifest_path, "allow_outside",
                                     f"every file inside {root} to ship the recording (outside: {p})")
            tar.add(p, arcname=os.path.relpath(p, root), recursive=False)
    return buf.getvalue()


# ------------------------------------------------------------------------------------------ tasks
@dataclass
class RecordingInfo:
    path: str
    name: str
    content_id: str
    has_ground_truth: bool
    bytes: int
    ship: bool


@dataclass
class BatchTask:
    """One (recording, configuration, seed) on one device."""

    id: str                 # hash of the key
    key: dict               # recording (content id), configuration (hash), seed, device
    recording: str          # the folder as given
    recording_name: str
    configuration: str      # its label
    options: dict           # TrackOptions fields, seed and device included
    folder: Path
    ship: bool = False
    record: dict | None = None      # task.json of a finished task

    @property
    def label(self) -> str:
        return f"{self.recording_name} {self.configuration} seed {self.key['seed']}"


@dataclass
class Plan:
    out: Path
    tasks: list[BatchTask]
    recordings: dict[str, RecordingInfo]        # by content id
    configurations: list[Configuration]
    seeds: list[int]
    device: str

    @property
    def todo(self) -> list[BatchTask]:
        return [t for t in self.tasks if t.record is None]


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]+", "", name) or "x"


def config_hash(rec, conf: Configuration, options) -> str:
    """Hash of what the configuration resolves to on ``rec`` (seed and device left out): the same
    options under another label hash alike; a changed default of the tracker changes it."""
    cfg, proc = options.configs(rec, source=f"{conf.source} ({conf.label})")
    tracker = {k: v for k, v in cfg.to_dict().items() if k != "seed"}
    body = options.body
    if body not in ("auto", "recording") and Path(body).is_file():
        body = {"file": body, "sha256": _digest(Path(body))}
    doc = {"tracker": tracker, "processing": schema.to_builtins(proc), "body": body, "start": options.start,
           "frames": options.frames, "passes": options.passes}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def plan_batch(recordings, configurations: list[Configuration], seeds: list[int], device: str, out: str | Path,
               *, frames: int | None = None, ship: str = "never", force: bool = False) -> Plan:
    """Every (recording, configuration, seed) task, each recording opened and each configuration
    resolved first (a bad input fails here, naming the file and key, before anything runs).

    ``frames``: the number of frames for configurations that do not set theirs. ``ship``: "never"
    (workers read the folders where they are), "always" (each recording goes with its tasks), or
    "small" (those of at most SHIP_LIMIT bytes). ``force``: run finished tasks again."""
    from trackerd.formats.recording import Recording
    from trackerd.track.offline import TrackOptions
    if ship not in ("never", "always", "small"):
        raise ValueError(f"ship must be never, always or small, not {ship!r}")
    out = Path(out)
    names = {f.name for f in fields(TrackOptions)}
    infos: dict[str, RecordingInfo] = {}
    tasks = []
    for r in recordings:
        rec = Recording.open(r)
        cid = content_id(rec, out / ".cache" / "content-ids.json")
        if cid in infos:
            log.warning("%s: the same recording as %s (content %s); tracked once", r, infos[cid].path, cid[:10])
            continue
        files = recording_files(rec)
        size = sum(p.stat().st_size for p in files)
        root = Path(os.path.abspath(rec.root))
        inside = all(p.is_relative_to(root) for p in files)
        if ship == "always" and not inside:
            pack_recording(rec)          # raises, naming the file outside the folder
        send = ship == "always" or (ship == "small" and inside and size <= SHIP_LIMIT)
        info = RecordingInfo(str(r), Path(os.path.abspath(rec.root)).name, cid, rec.has_ground_truth, size, send)
        infos[cid] = info
        for conf in configurations:
            opts = {**conf.options}
            if frames is not None:
                opts.setdefault("frames", frames)
            unknown = set(opts) - names
            if unknown:
                raise ConfigError(conf.source, conf.label, f"options among {', '.join(CONFIG_KEYS)}", sorted(unknown))
            base = TrackOptions(**opts, seed=0, device=device)
            chash = config_hash(rec, conf, base)
            for seed in seeds:
                key = {"recording": cid, "configuration": chash, "seed": int(seed), "device": device}
                tid = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
                folder = (out / "runs" / f"{_safe(info.name)}.{cid[:10]}" / f"{_safe(conf.label)}.{chash[:10]}"
                          / f"seed{seed}.{_safe(device)}")
                options = asdict(replace(base, seed=int(seed)))
                task = BatchTask(tid, key, str(r), info.name, conf.label, options, folder, send)
                task.record = None if force else finished_record(task)
                tasks.append(task)
    return Plan(out, tasks, infos, list(configurations), list(seeds), device)


def finished_record(task: BatchTask) -> dict | None:
    """The task's task.json when the task is finished: its key matches and its poses file is the
    one it describes (size and SHA-256); None otherwise."""
    meta = task.folder / "task.json"
    poses = task.folder / "poses.jsonl"
    try:
        rec = json.loads(meta.read_text())
    except (OSError, ValueError):
        return None
    if rec.get("key") != task.key:
        return None
    try:
        if poses.stat().st_size != rec.get("poses_bytes") or _digest(poses) != rec.get("poses_sha256"):
            log.warning("%s: the poses file does not match task.json; tracked again", poses)
            return None
    except OSError:
        return None
    return rec


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file beside it, renamed in one step: a stop at
    any moment leaves the old file or the new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_result(task: BatchTask, record: dict, poses: bytes) -> dict:
    """Store a finished task: the poses, then task.json (which marks it finished), each atomically."""
    write_atomic(task.folder / "poses.jsonl", poses)
    record = {**record, "key": task.key, "id": task.id, "recording": task.recording,
              "recording_name": task.recording_name, "configuration": task.configuration, "options": task.options,
              "poses": "poses.jsonl", "poses_bytes": len(poses), "poses_sha256": hashlib.sha256(poses).hexdigest()}
    write_atomic(task.folder / "task.json", json.dumps(record, indent=1).encode())
    failed = task.folder / "failed.json"
    if failed.exists():
        failed.unlink()
    task.record = record
    return record


def write_failure(task: BatchTask, error: str, detail: str, attempts: int | None) -> dict:
    """Store a failed task's error (``error`` one line, ``detail`` the traceback) as failed.json."""
    doc = {"key": task.key, "id": task.id, "recording": task.recording, "recording_name": task.recording_name,
           "configuration": task.configuration, "seed": task.key["seed"], "device": task.key["device"],
           "attempts": attempts, "error": error, "detail": detail}
    write_atomic(task.folder / "failed.json", json.dumps(doc, indent=1).encode())
    return doc
