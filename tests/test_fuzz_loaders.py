"""Property-based tests of the loaders that are not fuzzed elsewhere: the daemon configuration (YAML
text and parsed structure) and recording manifests (structure, text, and through Recording.open).

Calibration (test_calibration.py), BVH (test_bvh.py) and wire messages (test_protocol.py) have their
own fuzz tests. The property everywhere: a loader either accepts the input or raises its documented
error type (ConfigError / RecordingError, both InputError) naming the file and the key or line and
what was expected -- never another exception, never a side effect. scripts/fuzz_loaders.py runs the
same properties (and the other modules' fuzz tests) for many more examples.
"""
from __future__ import annotations

import copy
import math
import os
import shutil
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trackerd.config import config_from_dict, load_config
from trackerd.errors import CalibrationError, ConfigError, InputError, RecordingError

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE_CONFIGS = [ROOT / "config" / "trackerd.example.yaml", ROOT / "config" / "replay.example.yaml"]
N = int(os.environ.get("FUZZ_N", 60))
FUZZ = settings(max_examples=N, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.filter_too_much, HealthCheck.data_too_large])


# ============================================================================ strategies
def yaml_scalars():
    """Scalars YAML can carry, including the awkward ones (NaN, inf, huge ints, empty strings)."""
    return st.one_of(st.none(), st.booleans(), st.integers(min_value=-2 ** 70, max_value=2 ** 70),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
                     st.sampled_from(["", "0", "auto", "cpu", "cuda:7", "tcp://0.0.0.0:1", "../..", "/dev/null",
                                      "live", "lossless", "max", "%06d", "x" * 300]))


def yaml_values():
    return st.recursive(yaml_scalars(), lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=10), inner, max_size=4)), max_leaves=8)


def _paths(doc, prefix=()):
    """Every (path, value) in a nested dict/list document."""
    yield prefix, doc
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, prefix + (i,))


def _set(doc, path, value):
    cur = doc
    for p in path[:-1]:
        cur = cur[p]
    cur[path[-1]] = value


def _delete(doc, path):
    cur = doc
    for p in path[:-1]:
        cur = cur[p]
    del cur[path[-1]]


@st.composite
def mutated_doc(draw, base: dict, max_mutations: int = 3):
    """``base`` with 1..n structural mutations: a value replaced, a key deleted, an unknown key added,
    a mapping replaced by a list or scalar."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, max_mutations))):
        paths = [p for p, _ in _paths(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["replace", "replace", "delete", "add", "retype"]))
        try:
            if op == "replace":
                _set(doc, path, draw(yaml_values()))
            elif op == "delete":
                _delete(doc, path)
            elif op == "add":
                cur = doc
                for p in path[:-1]:
                    cur = cur[p]
                if isinstance(cur, dict):
                    cur[draw(st.text(min_size=1, max_size=12))] = draw(yaml_values())
                elif isinstance(cur, list):
                    cur.append(draw(yaml_values()))
            else:
                _set(doc, path, draw(st.sampled_from([[], {}, "", 0, None, [1, 2], {"x": 1}])))
        except (KeyError, IndexError, TypeError):
            pass
    return doc


@st.composite
def mutated_text(draw, text: str):
    """Line- and byte-level damage to a YAML file: lines dropped, duplicated or swapped, characters
    replaced/inserted (including YAML syntax characters and tags), cut at a random point."""
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["drop", "dup", "swap", "chars", "insert", "indent", "tag"]))
        if op == "drop":
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "swap" and len(lines) > 1:
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "chars" and lines[i]:
            k = draw(st.integers(0, len(lines[i]) - 1))
            lines[i] = lines[i][:k] + draw(st.sampled_from(list(":-[]{}&*!|>'\"%@`#,?\t\x00\u00e9") + ["", "  "])) \
                + lines[i][k + 1:]
        elif op == "insert":
            lines.insert(i, draw(st.text(max_size=30)))
        elif op == "indent":
            lines[i] = " " * draw(st.integers(1, 6)) + lines[i]
        else:
            lines[i] = lines[i] + " " + draw(st.sampled_from(["!!python/object:os.system", "!!binary x", "&a", "*a",
                                                               "!!float nan", "!!int 1e400", "!!str"]))
    out = "\n".join(lines)
    if draw(st.booleans()):
        out = out[: draw(st.integers(0, len(out)))]
    return out


def _check_error(e: InputError, source):
    """The rejection names the file (when there is one), a key/line and what was expected."""
    if source is not None:
        assert e.source == str(source), (e.source, source)
    assert isinstance(e.field, str) and e.field, e
    assert isinstance(e.expected, str) and e.expected, e
    str(e)                                     # the message formats (repr of odd values included)


# ============================================================================ configuration
def _example_docs() -> list[dict]:
    return [yaml.safe_load(p.read_text()) for p in EXAMPLE_CONFIGS]


@pytest.mark.parametrize("path", EXAMPLE_CONFIGS, ids=lambda p: p.name)
def test_example_configs_are_valid_bases(path):
    assert isinstance(load_config(path), object)


@FUZZ
@given(data=st.data())
def test_config_structure_fuzz_only_config_error(data):
    base = data.draw(st.sampled_from(_example_docs()))
    doc = data.draw(mutated_doc(base))
    try:
        cfg = config_from_dict(doc, source="fuzz.yaml", base_dir="/tmp")
    except ConfigError as e:
        _check_error(e, "fuzz.yaml")
        return
    # accepted: what came out is validated (finite numbers, known devices, loopback unless allowed)
    assert cfg.ring_buffer.policy in ("live", "lossless") and cfg.ring_buffer.capacity >= 1
    for d in cfg.devices.use:
        assert d == "cpu" or d.startswith("cuda")
    if cfg.sources.tolerance_ms is not None:
        assert math.isfinite(cfg.sources.tolerance_ms)
    if not cfg.publisher.allow_remote:
        host = cfg.publisher.endpoint.split("://", 1)[1].rsplit(":", 1)[0]
        assert cfg.publisher.endpoint.startswith(("ipc://", "inproc://")) or host in (
            "127.0.0.1", "localhost", "::1", "[::1]", "lo")


@FUZZ
@given(data=st.data())
def test_config_file_text_fuzz_only_config_error(tmp_path, data):
    text = data.draw(st.one_of(mutated_text(EXAMPLE_CONFIGS[0].read_text()),
                               mutated_text(EXAMPLE_CONFIGS[1].read_text()),
                               st.text(max_size=200)))
    f = tmp_path / "fuzz.yaml"
    f.write_text(text, encoding="utf-8", errors="surrogatepass") if "\ud800" not in text else f.write_bytes(
        text.encode("utf-8", "surrogatepass"))
    before = set(os.listdir(tmp_path))
    try:
        load_config(f)
    except ConfigError as e:
        _check_error(e, f)
    assert set(os.listdir(tmp_path)) == before      # loading never creates anything


@FUZZ
@given(raw=st.binary(max_size=300))
def test_config_random_bytes_only_config_error(tmp_path, raw):
    f = tmp_path / "fuzz.yaml"
    f.write_bytes(raw)
    try:
        load_config(f)
    except ConfigError as e:
        _check_error(e, f)


# ============================================================================ manifests
@pytest.fixture(scope="module")
def rec_dir(tmp_path_factory) -> Path:
    """A small valid recording (2 cameras, image sequences: cheap to open) to mutate."""
    return make_rec_dir(tmp_path_factory.mktemp("man") / "rec")


def make_rec_dir(d: Path) -> Path:
    """Write the base recording into the new folder ``d`` (also used by scripts/fuzz_loaders.py)."""
    import cv2
    import numpy as np

    from trackerd.formats.calibration import save_calibration
    from trackerd.model.camera import Camera
    from trackerd.formats.recording import write_manifest

    d.mkdir(parents=True)
    cams = [Camera.looking_at(f"cam{i}", [3 * (-1) ** i, 1, 1.6], [0, 0, 1], 32, 24) for i in range(2)]
    save_calibration(cams, d / "calibration.toml")
    for c in cams:
        (d / c.name).mkdir()
        for k in range(3):
            cv2.imwrite(str(d / c.name / f"{k:06d}.png"), np.full((24, 32, 3), 40 * k, np.uint8))
        cv2.imwrite(str(d / f"{c.name}_bg.png"), np.zeros((24, 32, 3), np.uint8))
    (d / "cam0_ts.txt").write_text("0.0\n0.04\n0.08\n")
    write_manifest(d, {"fps": 25, "frames": 3, "calibration": "calibration.toml", "source": "real",
                       "cameras": [{"name": "cam0", "images": "cam0/%06d.png", "background": "cam0_bg.png",
                                    "timestamps": "cam0_ts.txt"},
                                   {"name": "cam1", "images": "cam1/%06d.png", "background": "cam1_bg.png"}],
                       "size": [32, 24], "info": {"note": "fuzz base"}})
    return d


def test_manifest_base_is_valid(rec_dir):
    from trackerd.formats.recording import Recording

    rec = Recording.open(rec_dir)
    assert rec.camera_names == ["cam0", "cam1"] and len(list(rec.iter_frames())) == 3


@FUZZ
@given(data=st.data())
def test_manifest_structure_fuzz_only_recording_error(rec_dir, data):
    from trackerd.formats.recording import MANIFEST_NAME, validate_manifest

    base = yaml.safe_load((rec_dir / MANIFEST_NAME).read_text())
    doc = data.draw(st.one_of(mutated_doc(base), yaml_values()))
    path = rec_dir / MANIFEST_NAME
    try:
        out = validate_manifest(doc, path)
    except RecordingError as e:
        _check_error(e, path)
        return
    assert math.isfinite(out["fps"]) and out["fps"] > 0 and out["cameras"]
    for c in out["cameras"]:
        for k in ("video", "background", "timestamps"):
            if k in c and not out["allow_outside"] and not Path(str(doc["cameras"][out["cameras"].index(c)][k])).is_absolute():
                # relative paths stay inside the recording folder unless allow_outside says otherwise
                Path(os.path.normpath(c[k])).relative_to(os.path.normpath(rec_dir))


@FUZZ
@given(data=st.data())
def test_recording_open_fuzz_only_input_errors(rec_dir, tmp_path, data):
    """Recording.open on a damaged manifest in a real folder (files present): RecordingError, or a
    CalibrationError naming the calibration file when the manifest points at another file."""
    from trackerd.formats.recording import MANIFEST_NAME, Recording

    work = tmp_path / "rec"
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(rec_dir, work)
    text = (rec_dir / MANIFEST_NAME).read_text()
    if data.draw(st.booleans()):
        new = data.draw(mutated_text(text))
    else:
        new = yaml.safe_dump(data.draw(mutated_doc(yaml.safe_load(text))))
    (work / MANIFEST_NAME).write_bytes(new.encode("utf-8", "surrogatepass"))
    try:
        rec = Recording.open(work)
    except RecordingError as e:
        _check_error(e, None)
        assert e.source and Path(e.source).is_relative_to(tmp_path) or e.source.startswith(str(tmp_path)) \
            or Path(e.source).is_absolute()
        return
    except CalibrationError as e:
        _check_error(e, None)
        return
    # accepted: frames are readable or the stream ends; ground truth / timestamps load or say why
    try:
        for _ in rec.iter_frames(stop=3):
            pass
        for i in range(len(rec.entries)):
            rec.timestamps(i)
            rec.background(i)
    except RecordingError as e:
        _check_error(e, None)


# ============================================================================ regressions found by the campaign
@pytest.mark.parametrize("text", ["recording: /x\nsources: {fps: !!int 1e}\n", "recording: !!float ''\n",
                                  "recording: /x\ntracker: {seed: !!int 0x}\n"])
def test_bad_typed_scalars_are_config_errors(tmp_path, text):
    """PyYAML's safe constructors raise ValueError/IndexError (not YAMLError) for `!!int 1e` or
    `!!float ''`: found by scripts/fuzz_loaders.py, now a ConfigError naming the file."""
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_config(f)
    _check_error(ei.value, f)


def test_manifest_with_too_long_file_name_is_a_recording_error(rec_dir, tmp_path):
    """A 300-character file name made is_file() raise OSError(ENAMETOOLONG) out of Recording.open."""
    from trackerd.formats.recording import MANIFEST_NAME, Recording

    work = tmp_path / "rec"
    shutil.copytree(rec_dir, work)
    man = yaml.safe_load((work / MANIFEST_NAME).read_text())
    man["calibration"] = "x" * 300
    (work / MANIFEST_NAME).write_text(yaml.safe_dump(man))
    with pytest.raises(RecordingError) as ei:
        Recording.open(work)
    assert ei.value.field == "calibration" and "255 bytes" in ei.value.expected
    (work / MANIFEST_NAME).write_text((work / MANIFEST_NAME).read_text().replace("x" * 300, "!!int 1e"))
    with pytest.raises(RecordingError):
        Recording.open(work)
