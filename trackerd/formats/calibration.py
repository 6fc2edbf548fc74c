"""Calibration files: read and write camera rigs as lists of :class:`~trackerd.model.camera.Camera`.

Formats (see docs/calibration.md for the details and the conventions):

* **TOML**, Pose2Sim / anipose style (``.toml``): one table per camera. Read with :mod:`tomllib`,
  written by hand in Pose2Sim's layout.
* **OpenCV FileStorage** (``.yaml``, ``.yml``, ``.json``, ``.xml``): read and written with
  ``cv2.FileStorage`` (PyYAML cannot read ``!!opencv-matrix``). One file holds the whole rig as a
  sequence ``cameras`` of maps; single-camera files with top-level ``camera_matrix`` also load.
* **Qualisys** ``.qca.txt`` (XML exported by QTM), converted the way Pose2Sim's ``calib_qca_fun`` does.
  Written too, so that the conversion can be round-trip tested.

Every camera that leaves :func:`load_calibration` has passed :meth:`Camera.validate`; every rejection is
a :class:`~trackerd.errors.CalibrationError` naming the file and the field (``cam_2.matrix``).
"""
from __future__ import annotations

import logging
import math
import re
import tomllib
from dataclasses import replace
from fractions import Fraction
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from trackerd import __version__
from trackerd.model.camera import Camera, rodrigues
from trackerd.errors import CalibrationError

__all__ = ["load_calibration", "save_calibration", "check_image_size", "natural_key", "FORMATS",
           "detect_format"]

log = logging.getLogger(__name__)

#: Format names accepted by :func:`save_calibration` (``format=``) and ``trackerd calib convert --format``.
FORMATS = ("toml", "yaml", "json", "xml", "qca")

#: TOML tables that are not cameras (Pose2Sim and anipose readers skip them too).
TOML_SKIP_TABLES = ("metadata", "capture_volume", "charuco", "checkerboard")

#: Magnitude limits: anything beyond them is a broken file, not a camera.
MAX_PIXELS = 1e7
MAX_DISTORTION = 1e4
MAX_TRANSLATION = 1e7
MAX_RODRIGUES_RAD = 1e3

#: anipose translations are in the calibration board's units (often mm). A rig whose cameras are
#: all further than this from the origin cannot be in metres in a room-sized capture volume.
MM_HEURISTIC_M = 100.0


def natural_key(s: str) -> list:
    """Sort key putting ``cam_2`` before ``cam_10`` (digit runs compare as numbers)."""
    # ASCII digits only: str.isdigit() is also true of '²', which int() refuses
    return [(0, int(p), "") if p[0] in "0123456789" else (1, 0, p.lower())
            for p in re.split(r"([0-9]+)", str(s)) if p]


# ============================================================================ value checking helpers
def _num(v: Any, source, fieldname: str) -> float:
    """One finite-or-not real number (validate() rejects NaN/inf later, naming the field)."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise CalibrationError(source, fieldname, "a number", v)
    try:
        return float(v)
    except OverflowError:  # a TOML integer with hundreds of digits
        raise CalibrationError(source, fieldname, "a number of sensible size", f"{str(v)[:20]}...") from None


def _vec(v: Any, n: int | Iterable[int], source, fieldname: str, want: str | None = None) -> np.ndarray:
    """A flat list of numbers of length n (or one of the lengths in n)."""
    ns = (n,) if isinstance(n, int) else tuple(n)
    want = want or " or ".join(str(k) for k in ns)
    if not isinstance(v, (list, tuple)) or len(v) not in ns:
        raise CalibrationError(source, fieldname, f"a list of {want} numbers", v)
    return np.array([_num(x, source, f"{fieldname}[{i}]") for i, x in enumerate(v)], dtype=np.float64)


def _mat(v: Any, rows: int, cols: int, source, fieldname: str) -> np.ndarray:
    """A rows x cols nested list of numbers."""
    if (not isinstance(v, (list, tuple)) or len(v) != rows
            or not all(isinstance(r, (list, tuple)) and len(r) == cols for r in v)):
        raise CalibrationError(source, fieldname, f"a {rows}x{cols} matrix (list of {rows} lists of {cols} numbers)", v)
    return np.array([[_num(x, source, f"{fieldname}[{i}][{j}]") for j, x in enumerate(r)]
                     for i, r in enumerate(v)], dtype=np.float64)


def _size(v: Any, source, fieldname: str) -> tuple[int, int]:
    """[width, height] as integers; Pose2Sim writes them as floats (1920.0), which is accepted."""
    wh = _vec(v, 2, source, fieldname)
    if not np.all(np.isfinite(wh)) or np.any(wh != np.round(wh)):
        raise CalibrationError(source, fieldname, "whole numbers [width, height] in pixels", v)
    if np.any(wh <= 0):
        raise CalibrationError(source, fieldname, "a positive width and height in pixels", v)
    if np.any(wh > 1_000_000):
        raise CalibrationError(source, fieldname, "an image size below 1,000,000 pixels per side", v)
    return int(wh[0]), int(wh[1])


def _dist(d: np.ndarray, source, fieldname: str) -> np.ndarray:
    """4 or 5 OpenCV coefficients; longer vectors (rational/thin-prism models) only if the rest is 0."""
    if d.size < 4:
        raise CalibrationError(source, fieldname, "4 or 5 distortion coefficients (k1, k2, p1, p2[, k3])",
                               d.tolist())
    if d.size > 5 and np.any(d[5:] != 0):
        raise CalibrationError(source, fieldname,
                               "at most 5 non-zero coefficients k1, k2, p1, p2, k3 (the rational and thin-prism "
                               "models are not supported)", d.tolist())
    out = np.zeros(5)
    out[: min(5, d.size)] = d[:5]
    return out


def _bounded_matrix(R: np.ndarray, source, fieldname: str) -> np.ndarray:
    """Entries of a rotation matrix lie in [-1, 1]; far outside, later arithmetic would overflow."""
    if not np.all(np.isfinite(R)) or np.abs(R).max() > 1.5:
        raise CalibrationError(source, fieldname, "a rotation matrix (finite entries within [-1, 1])", R.tolist())
    return R


def _rotation(v: Any, source, fieldname: str) -> np.ndarray:
    """A Rodrigues vector (3 numbers) or a 3x3 matrix, returned as a matrix."""
    if isinstance(v, (list, tuple)) and len(v) == 3 and all(isinstance(r, (list, tuple)) for r in v):
        return _bounded_matrix(_mat(v, 3, 3, source, fieldname), source, fieldname)
    r = _vec(v, 3, source, fieldname)
    if not np.all(np.isfinite(r)) or np.abs(r).max() > MAX_RODRIGUES_RAD:
        raise CalibrationError(source, fieldname, f"a Rodrigues vector (axis * angle, finite, components within "
                                                  f"+-{MAX_RODRIGUES_RAD:g} rad)", r.tolist())
    return rodrigues(r)


def _check_rig(cams: list[Camera], source) -> list[Camera]:
    """Validate each camera and the rig: at least one camera, unique names."""
    if not cams:
        raise CalibrationError(source, "cameras", "at least one camera", "none")
    seen: dict[str, int] = {}
    for i, c in enumerate(cams):
        c.validate(None if source is None else str(source))
        _check_magnitudes(c, source)
        if c.name in seen:
            raise CalibrationError(source, f"camera {c.name!r}.name", "unique camera names",
                                   f"{c.name!r} used by cameras {seen[c.name]} and {i}")
        seen[c.name] = i
    return cams


# ============================================================================ TOML
def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise CalibrationError(path, "file", "a readable calibration file", f"{type(e).__name__}: {e}") from None


def _load_toml(path: Path, units: str | None = None) -> list[Camera]:
    raw = _read_bytes(path)
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise CalibrationError(path, f"byte {e.start}", "UTF-8 text (TOML)", "undecodable bytes") from None
    except tomllib.TOMLDecodeError as e:
        raise CalibrationError(path, "TOML syntax", "valid TOML", str(e)) from None
    except (ValueError, RecursionError, OverflowError) as e:  # tomllib internals on pathological input
        raise CalibrationError(path, "TOML syntax", "valid TOML", f"{type(e).__name__}: {e}") from None

    meta = doc.get("metadata", {})
    if units is None and isinstance(meta, dict) and "units" in meta:
        units = meta["units"]
        if units not in ("m", "mm"):
            raise CalibrationError(path, "metadata.units", "'m' or 'mm'", units)

    keys = sorted((k for k in doc if k not in TOML_SKIP_TABLES), key=natural_key)
    cams: list[Camera] = []
    for key in keys:
        tab = doc[key]
        if not isinstance(tab, dict):
            raise CalibrationError(path, key, f"a camera table [{key}] (or one of {', '.join(TOML_SKIP_TABLES)})",
                                   tab)
        for req in ("size", "matrix", "distortions", "rotation", "translation"):
            if req not in tab:
                raise CalibrationError(path, f"{key}.{req}", f"key '{req}' in camera table [{key}]", "missing")
        name = tab.get("name", key)
        if not isinstance(name, str) or not name.strip():
            raise CalibrationError(path, f"{key}.name", "a non-empty string", name)
        fisheye = tab.get("fisheye", False)
        if not isinstance(fisheye, bool):
            raise CalibrationError(path, f"{key}.fisheye", "true or false", fisheye)
        if fisheye:
            raise CalibrationError(path, f"{key}.fisheye",
                                   "fisheye = false (the fisheye lens model is not supported; recalibrate with "
                                   "the pinhole + k1,k2,p1,p2,k3 model)", True)
        w, h = _size(tab["size"], path, f"{key}.size")
        K = _mat(tab["matrix"], 3, 3, path, f"{key}.matrix")
        d = _vec(tab["distortions"], range(4, 15), path, f"{key}.distortions", want="4 or 5")
        dist = _dist(d, path, f"{key}.distortions")
        R = _rotation(tab["rotation"], path, f"{key}.rotation")
        t = _vec(tab["translation"], 3, path, f"{key}.translation")
        cams.append(Camera(name=name, width=w, height=h, K=K, dist=dist, R=R, t=t))
        # validate per table so that the error names the table key as written in the file
        _validate_named(cams[-1], path, key)

    return _check_rig(_apply_units(cams, units, path, "metadata.units"), path)


_TOML_FIELDS = {"K": "matrix", "dist": "distortions", "R": "rotation", "t": "translation", "size": "size"}


def _validate_named(cam: Camera, source, key: str, fields: dict[str, str] = _TOML_FIELDS) -> None:
    """Camera.validate plus magnitude limits, with the field named as in the file (``cam_2.matrix``).

    The limits keep absurd but finite values (1e308) from overflowing later arithmetic.
    """
    try:
        cam.validate(str(source))
        _check_magnitudes(cam, source)
    except CalibrationError as e:
        sub = e.field.rsplit(".", 1)[-1]
        raise CalibrationError(source, f"{key}.{fields.get(sub, sub)}", e.expected, e.got) from None


def _check_magnitudes(cam: Camera, source) -> None:
    where = f"camera {cam.name!r}"
    if np.abs(cam.K).max() > MAX_PIXELS:
        raise CalibrationError(source, f"{where}.K", f"focal length and principal point within {MAX_PIXELS:g} px",
                               cam.K.tolist())
    if np.abs(cam.dist).max() > MAX_DISTORTION:
        raise CalibrationError(source, f"{where}.dist", f"distortion coefficients within +-{MAX_DISTORTION:g}",
                               cam.dist.tolist())
    if np.abs(cam.t).max() > MAX_TRANSLATION:
        raise CalibrationError(source, f"{where}.t", f"a translation within +-{MAX_TRANSLATION:g} (m, or mm "
                                                     "before conversion)", cam.t.tolist())


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_str(s: str) -> str:
    """A TOML basic string (escapes quotes, backslashes and every control character)."""
    out = ['"']
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04X}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_key(s: str) -> str:
    return s if _BARE_KEY.match(s) else _toml_str(s)


def _toml_float(x: float) -> str:
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    r = repr(x)
    return r if any(c in r for c in ".en") else r + ".0"


def _toml_list(v) -> str:
    return "[ " + ", ".join(_toml_float(x) for x in np.asarray(v, dtype=np.float64).reshape(-1)) + "]"


def _dump_toml(cams: list[Camera]) -> str:
    """Pose2Sim's layout: ``[name]`` tables, distortions k1,k2,p1,p2 (+k3 if nonzero), metres."""
    lines: list[str] = []
    used: set[str] = set()
    for i, c in enumerate(cams):
        key = c.name
        if key in TOML_SKIP_TABLES or key in used or not key:
            key = f"cam_{i}"
            while key in used:
                key += "_"
        used.add(key)
        d = c.dist if c.dist[4] != 0 else c.dist[:4]
        lines += [
            f"[{_toml_key(key)}]",
            f"name = {_toml_str(c.name)}",
            f"size = [ {c.width}, {c.height}]",
            "matrix = [ " + ", ".join(_toml_list(row) for row in c.K) + "]",
            f"distortions = {_toml_list(d)}",
            f"rotation = {_toml_list(c.rvec)}",
            f"translation = {_toml_list(c.t)}",
            "fisheye = false",
            "",
        ]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", 'units = "m"',
              f"writer = {_toml_str('trackerd ' + __version__)}", ""]
    return "\n".join(lines)


# ============================================================================ units (TOML, OpenCV)
def _apply_units(cams: list[Camera], units: str | None, source, field: str) -> list[Camera]:
    """Convert translations to metres. ``units`` None: metres unless every camera is > 100 m away."""
    if units is None and cams:
        nearest = min(float(np.linalg.norm(c.center)) for c in cams)
        if np.isfinite(nearest) and nearest > MM_HEURISTIC_M:
            log.warning("%s: every camera is more than %.0f m from the origin (nearest %.0f): assuming the "
                        "translations are in millimetres (as anipose writes them) and converting to metres; "
                        "say units = \"m\" or \"mm\" in the file to make this explicit",
                        source, MM_HEURISTIC_M, nearest)
            units = "mm"
    if units in (None, "m"):
        return cams
    if units == "mm":
        return [replace(c, t=c.t / 1000.0) for c in cams]
    raise CalibrationError(source, field, "'m' or 'mm'", units)


# ============================================================================ OpenCV FileStorage
_CV_ALIASES = {
    "K": ("camera_matrix", "K", "cameraMatrix", "intrinsic_matrix"),
    "dist": ("dist_coeffs", "distortion_coefficients", "D", "dist", "distCoeffs"),
    "rvec": ("rvec", "rotation_vector"),
    "R": ("R", "rotation_matrix", "Rot"),
    "t": ("tvec", "T", "translation", "translation_vector"),
}


def _cv_open(text: str, source):
    import cv2

    if not text.strip():
        raise CalibrationError(source, "file", "an OpenCV FileStorage document (YAML, JSON or XML)", "empty file")
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        ok = fs.isOpened() and fs.root().isMap()
    except Exception as e:  # cv2.error, or SystemError wrapping it on parse errors
        raise CalibrationError(source, "file", "a well-formed OpenCV FileStorage document (YAML, JSON or XML)",
                               str(e).strip().splitlines()[-1][:200] if str(e).strip() else type(e).__name__) \
            from None
    if not ok:
        raise CalibrationError(source, "file", "an OpenCV FileStorage document whose top level is a map",
                               "something else")
    return fs


def _cv_child(node, keys: tuple[str, ...]):
    """The first of ``keys`` present in map ``node`` as (key, child), else (None, None)."""
    for k in keys:
        ch = node.getNode(k)
        if not ch.empty() and not ch.isNone():
            return k, ch
    return None, None


_CV_MATRIX = "an opencv-matrix (rows, cols, dt, data) or a list of numbers"


def _cv_matrix(node, source, fieldname: str) -> np.ndarray:
    """An ``!!opencv-matrix`` map, read field by field. OpenCV's own ``FileNode.mat()`` aborts the whole
    process on some malformed matrices (a missing ``cols``, found by the fuzz test), so it is never
    called: rows and cols must be whole numbers, dt a one-channel type, data rows x cols numbers."""
    dims = []
    for key in ("rows", "cols"):
        ch = node.getNode(key)
        if ch.empty() or ch.isNone() or not (ch.isInt() or ch.isReal()):
            raise CalibrationError(source, f"{fieldname}.{key}", f"{_CV_MATRIX}: a whole number", "missing or not a number")
        v = float(ch.real())
        if not np.isfinite(v) or v != round(v) or not 0 <= v <= 64:
            raise CalibrationError(source, f"{fieldname}.{key}", "a whole number from 0 to 64", v)
        dims.append(int(v))
    dt = node.getNode("dt")
    if not dt.empty() and not dt.isNone() and (not dt.isString() or dt.string() not in ("u", "c", "w", "s", "i", "f", "d")):
        raise CalibrationError(source, f"{fieldname}.dt", "a one-channel element type (u, c, w, s, i, f or d)",
                               dt.string() if dt.isString() else f"node type {dt.type()}")
    data = node.getNode("data")
    if data.empty() or data.isNone() or not data.isSeq():
        raise CalibrationError(source, f"{fieldname}.data", f"{_CV_MATRIX}: a list of numbers", "missing")
    vals = _cv_numbers(data, source, f"{fieldname}.data").reshape(-1)
    if vals.size != dims[0] * dims[1]:
        raise CalibrationError(source, f"{fieldname}.data", f"rows x cols = {dims[0] * dims[1]} numbers", vals.size)
    return vals.reshape(dims)


def _cv_numbers(node, source, fieldname: str) -> np.ndarray:
    """A matrix (``!!opencv-matrix``) or a plain sequence of numbers, as a float array (matrix shape kept)."""
    if node.isMap():
        return _cv_matrix(node, source, fieldname)
    if node.isSeq():
        vals = []
        for i in range(node.size()):
            ch = node.at(i)
            if ch.isSeq():  # nested list [[...], [...]]
                vals.append(_cv_numbers(ch, source, f"{fieldname}[{i}]").reshape(-1))
                continue
            if not (ch.isReal() or ch.isInt()):
                raise CalibrationError(source, f"{fieldname}[{i}]", "a number",
                                       ch.string() if ch.isString() else f"node type {ch.type()}")
            vals.append(float(ch.real()))
        if vals and all(isinstance(v, np.ndarray) for v in vals):
            if len({v.size for v in vals}) != 1:
                raise CalibrationError(source, fieldname, "rows of equal length", [v.tolist() for v in vals])
            return np.stack(vals)
        if any(isinstance(v, np.ndarray) for v in vals):
            raise CalibrationError(source, fieldname, "a list of numbers or a list of rows", "a mixture")
        return np.asarray(vals, dtype=np.float64)
    if node.isReal() or node.isInt():
        return np.asarray([float(node.real())])
    raise CalibrationError(source, fieldname, "numbers (an opencv-matrix or a list)",
                           node.string() if node.isString() else f"node type {node.type()}")


def _cv_int(node, source, fieldname: str) -> int:
    if not (node.isInt() or node.isReal()):
        raise CalibrationError(source, fieldname, "a whole number of pixels",
                               node.string() if node.isString() else f"node type {node.type()}")
    v = float(node.real())
    if not np.isfinite(v) or v != round(v):
        raise CalibrationError(source, fieldname, "a whole number of pixels", v)
    if v <= 0 or v > 1_000_000:
        raise CalibrationError(source, fieldname, "a positive image size (pixels)", v)
    return int(v)


def _cv_camera(node, source, prefix: str, default_name: str) -> Camera:
    """One camera from a FileStorage map; ``prefix`` names it in errors (``cameras[2]``)."""
    name = default_name
    nn = node.getNode("name")
    if not nn.empty() and not nn.isNone():
        if not nn.isString() or not nn.string().strip():
            raise CalibrationError(source, f"{prefix}.name", "a non-empty string", f"node type {nn.type()}")
        name = nn.string()
    where = f"{prefix}" if prefix else name

    def need(kind: str):
        k, ch = _cv_child(node, _CV_ALIASES[kind])
        if ch is None:
            raise CalibrationError(source, f"{where}.{_CV_ALIASES[kind][0]}",
                                   f"one of the keys {', '.join(_CV_ALIASES[kind])}", "missing")
        return k, ch

    # size
    wn, hn = node.getNode("image_width"), node.getNode("image_height")
    if not wn.empty() and not hn.empty():
        w = _cv_int(wn, source, f"{where}.image_width")
        h = _cv_int(hn, source, f"{where}.image_height")
    else:
        _, sn = _cv_child(node, ("image_size", "size"))
        if sn is None:
            raise CalibrationError(source, f"{where}.image_width", "image_width and image_height (or image_size "
                                                                   "[w, h])", "missing")
        wh = _cv_numbers(sn, source, f"{where}.image_size").reshape(-1)
        w, h = _size(wh.tolist(), source, f"{where}.image_size")

    kk, kn = need("K")
    K = _cv_numbers(kn, source, f"{where}.{kk}")
    if K.size != 9:
        raise CalibrationError(source, f"{where}.{kk}", "a 3x3 matrix", f"{K.size} numbers, shape {K.shape}")
    K = K.reshape(3, 3)

    kd, dn = _cv_child(node, _CV_ALIASES["dist"])
    if dn is None:
        dist = np.zeros(5)
    else:
        d = _cv_numbers(dn, source, f"{where}.{kd}").reshape(-1)
        dist = _dist(d, source, f"{where}.{kd}")

    kr, rn = _cv_child(node, _CV_ALIASES["R"])
    kv, vn = _cv_child(node, _CV_ALIASES["rvec"])
    if rn is None and vn is None:
        raise CalibrationError(source, f"{where}.rvec", "rvec (Rodrigues, 3 numbers) or R (3x3)", "missing")
    R = None
    if rn is not None:
        Rm = _cv_numbers(rn, source, f"{where}.{kr}")
        if Rm.size == 3:  # EasyMocap's R_<cam> is a Rodrigues vector: accept a 3-vector under R too
            if not np.all(np.isfinite(Rm)) or np.abs(Rm).max() > MAX_RODRIGUES_RAD:
                raise CalibrationError(source, f"{where}.{kr}", "a rotation matrix or a Rodrigues vector",
                                       Rm.tolist())
            Rm = rodrigues(Rm)
        if Rm.size != 9:
            raise CalibrationError(source, f"{where}.{kr}", "a 3x3 rotation matrix", f"shape {Rm.shape}")
        R = _bounded_matrix(Rm.reshape(3, 3), source, f"{where}.{kr}")
    if vn is not None:
        rv = _cv_numbers(vn, source, f"{where}.{kv}").reshape(-1)
        if rv.size != 3:
            raise CalibrationError(source, f"{where}.{kv}", "a Rodrigues vector of 3 numbers", f"{rv.size} numbers")
        if not np.all(np.isfinite(rv)) or np.abs(rv).max() > MAX_RODRIGUES_RAD:
            raise CalibrationError(source, f"{where}.{kv}", f"a Rodrigues vector (finite, components within "
                                                            f"+-{MAX_RODRIGUES_RAD:g} rad)", rv.tolist())
        Rv = rodrigues(rv)
        if R is None:
            R = Rv
        elif np.all(np.isfinite(R)) and np.abs(R - Rv).max() > 1e-6:
            raise CalibrationError(source, f"{where}.{kv}", f"the same rotation as {where}.{kr}",
                                   f"rotations differ by {np.abs(R - Rv).max():.3g}")
    kt, tn = need("t")
    t = _cv_numbers(tn, source, f"{where}.{kt}").reshape(-1)
    if t.size != 3:
        raise CalibrationError(source, f"{where}.{kt}", "a translation of 3 numbers", f"{t.size} numbers")
    cam = Camera(name=name, width=w, height=h, K=K, dist=dist, R=R, t=t)
    _validate_named(cam, source, where, {"K": kk, "dist": kd or "dist_coeffs", "R": kr or kv, "t": kt,
                                         "size": "image_width"})
    return cam


def _load_opencv(path: Path, units: str | None = None) -> list[Camera]:
    raw = _read_bytes(path)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise CalibrationError(path, f"byte {e.start}", "UTF-8 text (OpenCV FileStorage)", "undecodable bytes") \
            from None
    if "\x00" in text:
        raise CalibrationError(path, "file", "text (OpenCV FileStorage)", "NUL bytes")
    fs = _cv_open(text, path)
    try:
        root = fs.root()
        un = root.getNode("units")
        if units is None and not un.empty() and not un.isNone():
            units = un.string() if un.isString() else f"node type {un.type()}"
            if units not in ("m", "mm"):
                raise CalibrationError(path, "units", "'m' or 'mm'", units)
        seq = root.getNode("cameras")
        if not seq.empty() and not seq.isNone():
            if not seq.isSeq():
                raise CalibrationError(path, "cameras", "a sequence of camera maps", f"node type {seq.type()}")
            cams = []
            for i in range(seq.size()):
                node = seq.at(i)
                if not node.isMap():
                    raise CalibrationError(path, f"cameras[{i}]", "a map of camera parameters",
                                           f"node type {node.type()}")
                cams.append(_cv_camera(node, path, f"cameras[{i}]", f"cam_{i}"))
        elif not root.getNode("camera_matrix").empty() or not root.getNode("K").empty():
            stem = path.name.split(".")[0] or "cam_0"
            cams = [_cv_camera(root, path, "", stem)]
        else:
            raise CalibrationError(path, "cameras", "a 'cameras' sequence (or a single camera's camera_matrix "
                                                    "at the top level)", "missing")
    except CalibrationError:
        raise
    except Exception as e:  # cv2.error from a node of an unexpected type
        raise CalibrationError(path, "file", "a well-formed calibration document", f"{type(e).__name__}: {e}") \
            from None
    finally:
        fs.release()
    return _check_rig(_apply_units(cams, units, path, "units"), path)


def _dump_opencv(cams: list[Camera], fmt: str) -> str:
    """All cameras in one FileStorage document: ``units``, ``camera_count`` and a ``cameras`` sequence."""
    import cv2

    fs = cv2.FileStorage({"yaml": ".yaml", "json": ".json", "xml": ".xml"}[fmt],
                         cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("writer", f"trackerd {__version__}")
    fs.write("units", "m")
    fs.write("camera_count", len(cams))
    fs.startWriteStruct("cameras", cv2.FileNode_SEQ)
    for c in cams:
        fs.startWriteStruct("", cv2.FileNode_MAP)
        fs.write("name", c.name)
        fs.write("image_width", c.width)
        fs.write("image_height", c.height)
        fs.write("camera_matrix", c.K)
        fs.write("dist_coeffs", c.dist.reshape(1, 5))
        fs.write("rvec", c.rvec.reshape(3, 1))
        fs.write("R", c.R)
        fs.write("tvec", c.t.reshape(3, 1))
        fs.endWriteStruct()
    fs.endWriteStruct()
    return fs.releaseAndGetString()


# ============================================================================ Qualisys .qca.txt
#: Qualisys camera models kept (substring of the ``model`` attribute, lower case). Pose2Sim 0.10.49 keeps
#: "video" and "none"; "hybrid" (Miqus Hybrid) cameras record video too.
QCA_VIDEO_MODELS = ("video", "hybrid", "none")

#: Half turn about the camera x axis: Qualisys cameras look along -z, OpenCV ones along +z.
_FLIP = np.diag([1.0, -1.0, -1.0])


def _xml_float(el, attr: str, source, fieldname: str) -> float:
    v = el.get(attr)
    if v is None:
        raise CalibrationError(source, f"{fieldname}.{attr}", f"attribute {attr} on <{el.tag}>", "missing")
    try:
        x = float(v)
    except ValueError:
        raise CalibrationError(source, f"{fieldname}.{attr}", "a number", v) from None
    if not math.isfinite(x):
        raise CalibrationError(source, f"{fieldname}.{attr}", "a finite number", v)
    return x


def _load_qca(path: Path) -> list[Camera]:
    """Qualisys QTM calibration export, converted as Pose2Sim's ``calib_qca_fun`` (binning factor 1)."""
    import xml.etree.ElementTree as ET

    raw = _read_bytes(path)
    if not raw.strip():
        raise CalibrationError(path, "file", "a Qualisys calibration XML document", "empty file")
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as e:
        raise CalibrationError(path, f"line {e.position[0]}" if getattr(e, "position", None) else "XML",
                               "well-formed XML (Qualisys .qca.txt)", str(e)) from None
    except (ValueError, RecursionError) as e:
        raise CalibrationError(path, "XML", "well-formed XML (Qualisys .qca.txt)", f"{type(e).__name__}: {e}") \
            from None
    if root.tag != "calibration":
        raise CalibrationError(path, "<calibration>", "a <calibration> root element", f"<{root.tag}>")
    tags = root.findall("cameras/camera")
    if not tags:
        raise CalibrationError(path, "calibration.cameras", "<cameras> with at least one <camera>", "none")

    cams: list[tuple[str, Camera]] = []
    for i, tag in enumerate(tags):
        serial = tag.get("serial")
        where = f"camera[{i}]" if not serial else str(serial)
        if not serial or not serial.strip():
            raise CalibrationError(path, f"{where}.serial", "a camera serial (attribute serial)", serial)
        model = tag.get("model", "").lower()
        if not any(m in model for m in QCA_VIDEO_MODELS):
            log.info("%s: skipping camera %s of model %r (not a video camera)", path, serial, tag.get("model"))
            continue
        fov = tag.find("fov_video")
        if fov is None:
            raise CalibrationError(path, f"{where}.fov_video", "a <fov_video> element", "missing")
        left, top, right, bottom = (_xml_float(fov, a, path, f"{where}.fov_video")
                                    for a in ("left", "top", "right", "bottom"))
        w, h = right - left + 1, bottom - top + 1
        if w != round(w) or h != round(h) or w <= 0 or h <= 0 or w > 1e6 or h > 1e6:
            raise CalibrationError(path, f"{where}.fov_video", "a window with right >= left and bottom >= top, in "
                                                               "whole pixels, under 1,000,000 px a side",
                                   {"left": left, "top": top, "right": right, "bottom": bottom})
        intr = tag.find("intrinsic")
        if intr is None:
            raise CalibrationError(path, f"{where}.intrinsic", "an <intrinsic> element", "missing")
        f = {a: _xml_float(intr, a, path, f"{where}.intrinsic")
             for a in ("focalLengthU", "focalLengthV", "centerPointU", "centerPointV",
                       "radialDistortion1", "radialDistortion2", "tangentalDistortion1", "tangentalDistortion2")}
        rad3 = _xml_float(intr, "radialDistortion3", path, f"{where}.intrinsic") \
            if intr.get("radialDistortion3") is not None else 0.0
        skew = _xml_float(intr, "skew", path, f"{where}.intrinsic") if intr.get("skew") is not None else 0.0
        if skew != 0.0:
            log.warning("%s: camera %s has skew %g; ignored, as Pose2Sim does", path, serial, skew)
        # Focal length and centre are in 1/64 pixel sensor units; the centre is relative to the sensor,
        # the image is the fov_video window.
        K = np.array([[f["focalLengthU"] / 64.0, 0.0, f["centerPointU"] / 64.0 - left],
                      [0.0, f["focalLengthV"] / 64.0, f["centerPointV"] / 64.0 - top],
                      [0.0, 0.0, 1.0]])
        dist = np.array([f["radialDistortion1"], f["radialDistortion2"], f["tangentalDistortion1"],
                         f["tangentalDistortion2"], rad3]) / 64.0
        tr = tag.find("transform")
        if tr is None:
            raise CalibrationError(path, f"{where}.transform", "a <transform> element", "missing")
        C = np.array([_xml_float(tr, a, path, f"{where}.transform") for a in "xyz"]) / 1000.0  # mm -> m
        M = np.array([_xml_float(tr, f"r{r}{c}", path, f"{where}.transform")
                      for r in "123" for c in "123"]).reshape(3, 3)
        _bounded_matrix(M, path, f"{where}.transform")
        if np.abs(C).max() > MAX_TRANSLATION:
            raise CalibrationError(path, f"{where}.transform", f"a camera position within +-{MAX_TRANSLATION:g} m",
                                   (C * 1000).tolist())
        # Pose2Sim reads M "by column" (M.T, camera->world) and inverts it: world->Qualisys-camera is M.
        # The half turn about x then maps Qualisys's -z viewing axis onto OpenCV's +z.
        R = _FLIP @ M
        cam = Camera(name=str(serial), width=int(w), height=int(h), K=K, dist=dist, R=R, t=-R @ C)
        _validate_named(cam, path, where, {"K": "intrinsic", "dist": "intrinsic", "R": "transform",
                                           "t": "transform", "size": "fov_video"})
        cams.append((str(serial), cam))
    if not cams:
        raise CalibrationError(path, "calibration.cameras", f"a camera whose model contains one of "
                                                            f"{', '.join(QCA_VIDEO_MODELS)}",
                               [t.get("model") for t in tags])
    cams.sort(key=lambda sc: natural_key(sc[0]))
    return _check_rig([c for _, c in cams], path)


def _dump_qca(cams: list[Camera]) -> str:
    """Qualisys-style XML that :func:`_load_qca` (and Pose2Sim) read back to the same cameras.

    The fov_video window is the whole image (left = top = 0). Skew cannot be stored (Pose2Sim ignores it).
    """
    import xml.etree.ElementTree as ET

    root = ET.Element("calibration", {"created": f"trackerd {__version__}", "type": "regular",
                                      "source": "trackerd"})
    ET.SubElement(root, "results", {"min-max-diff": "0.", "std-dev": "0."})
    cams_el = ET.SubElement(root, "cameras")
    for c in cams:
        if c.K[0, 1] != 0.0:
            raise CalibrationError(None, f"camera {c.name!r}.K[0][1]", "zero skew (a .qca.txt file cannot "
                                                                      "store skew)", float(c.K[0, 1]))
        cam_el = ET.SubElement(cams_el, "camera", {"active": "1", "avg-residual": "0.0", "model": "none",
                                                   "point-count": "0", "serial": c.name, "viewrotation": "0"})
        win = {"left": "0", "top": "0", "right": str(c.width - 1), "bottom": str(c.height - 1)}
        for tagname in ("fov_marker", "fov_marker_max", "fov_video", "fov_video_max"):
            ET.SubElement(cam_el, tagname, win)
        M = _FLIP @ c.R
        C = c.center * 1000.0
        tr = {f"r{r + 1}{k + 1}": repr(float(M[r, k])) for r in range(3) for k in range(3)}
        tr.update({"x": repr(float(C[0])), "y": repr(float(C[1])), "z": repr(float(C[2]))})
        ET.SubElement(cam_el, "transform", tr)
        k1, k2, p1, p2, k3 = (float(x) * 64.0 for x in c.dist)
        ET.SubElement(cam_el, "intrinsic", {
            "focalLengthU": repr(float(c.K[0, 0]) * 64.0), "focalLengthV": repr(float(c.K[1, 1]) * 64.0),
            "centerPointU": repr(float(c.K[0, 2]) * 64.0), "centerPointV": repr(float(c.K[1, 2]) * 64.0),
            "radialDistortion1": repr(k1), "radialDistortion2": repr(k2), "radialDistortion3": repr(k3),
            "tangentalDistortion1": repr(p1), "tangentalDistortion2": repr(p2), "skew": "0.0",
            "sensorMinU": "0.0", "sensorMinV": "0.0",
            "sensorMaxU": repr(c.width * 64.0), "sensorMaxV": repr(c.height * 64.0)})
    ET.indent(root)
    return "<?xml version='1.0' encoding='UTF-8'?>\n" + ET.tostring(root, encoding="unicode") + "\n"


# ============================================================================ video size check
#: Largest size difference taken for encoder padding (H.264 pads to 16-pixel macroblocks) ...
PAD_MAX_PX = 16
#: ... provided it is also below this fraction of the calibrated size.
PAD_MAX_FRACTION = 0.02
#: Rescales accepted are ratios p/q of whole numbers up to this (1/2, 2/3, 3/4, 1/8, 2 ...).
MAX_SCALE_TERM = 8


def _is_padding(cw: int, ch: int, w: int, h: int) -> bool:
    dw, dh = abs(w - cw), abs(h - ch)
    return dw <= PAD_MAX_PX and dh <= PAD_MAX_PX and dw < PAD_MAX_FRACTION * cw and dh < PAD_MAX_FRACTION * ch


def check_image_size(camera: Camera, width: int, height: int, source=None) -> Camera:
    """Reconcile a camera's calibrated size with the size of the video frames it delivers.

    * Same size: the camera is returned unchanged.
    * A few pixels off (at most 16 px and under 2 % in each dimension): encoder padding or cropping at
      the right/bottom edge. A warning is logged and a copy with the video's size is returned; K is
      unchanged because pixel coordinates are measured from the top-left corner.
    * A uniform rescale (1920x1080 -> 960x540), possibly plus such padding: logged at info level and
      ``camera.scaled(...)`` is returned (then resized to the video's size if padding remains).
    * Anything else (another aspect ratio, another camera): :class:`CalibrationError` naming the camera,
      the source and both sizes.

    Args:
        camera: the calibrated camera.
        width, height: the video's frame size in pixels.
        source: the video file (or stream) name, for messages.
    """
    w, h = int(width), int(height)
    cw, ch = camera.width, camera.height
    src = "" if source is None else f"{source}: "
    if (w, h) == (cw, ch):
        return camera
    if w <= 0 or h <= 0:
        raise CalibrationError(source, f"camera {camera.name!r}.size", "a video frame size of positive width "
                                                                      "and height", [w, h])
    if _is_padding(cw, ch, w, h):
        log.warning("%scamera %s: video frames are %dx%d but the calibration says %dx%d; taking the difference "
                    "for encoder padding/cropping at the right/bottom edge (principal point unchanged)",
                    src, camera.name, w, h, cw, ch)
        return replace(camera, width=w, height=h)
    # a uniform rescale by a simple ratio (1/2, 2/3, 3/4, 2 ...), judged from each dimension, possibly
    # with padding left over; keep the candidate leaving the smallest residual
    best = None
    for ratio in (w / cw, h / ch):
        frac = Fraction(ratio).limit_denominator(MAX_SCALE_TERM)
        if frac == 1 or frac.numerator > MAX_SCALE_TERM or abs(float(frac) - ratio) > PAD_MAX_FRACTION * ratio:
            continue
        s = float(frac)
        sw, sh = max(1, round(cw * s)), max(1, round(ch * s))
        if (sw, sh) == (w, h) or _is_padding(sw, sh, w, h):
            resid = max(abs(sw - w), abs(sh - h))
            if best is None or resid < best[0]:
                best = (resid, sw, sh, frac)
    if best is not None:
        _, sw, sh, s = best
        scaled = camera.scaled(sw, sh)
        log.info("%scamera %s: video frames are %dx%d, the calibration %dx%d: rescaling the camera by %s",
                 src, camera.name, w, h, cw, ch, s)
        if (sw, sh) != (w, h):
            log.warning("%scamera %s: after rescaling to %dx%d, %dx%d remains; taking the difference for "
                        "encoder padding", src, camera.name, sw, sh, w, h)
            scaled = replace(scaled, width=w, height=h)
        return scaled
    raise CalibrationError(source, f"camera {camera.name!r}.size",
                           f"video frames of the calibrated size {cw}x{ch} (or a uniform rescale of it, "
                           f"allowing {PAD_MAX_PX} px of encoder padding)", f"{w}x{h}")


# ============================================================================ dispatch
def detect_format(path, head: bytes | None = None) -> str:
    """Format name (one of :data:`FORMATS`) of a calibration file.

    The suffix decides (``.qca.txt`` before ``.txt``). ``.xml`` is OpenCV FileStorage unless the content is
    a Qualisys ``<calibration>`` document; other suffixes (``.txt``, none) are sniffed from the content.
    ``head`` is the start of the content (read from ``path`` when None; ``b""`` when writing).
    """
    p = Path(path)
    name = p.name.lower()
    if name.endswith((".qca.txt", ".qca")):
        return "qca"
    suf = p.suffix.lower()
    known = {".toml": "toml", ".yaml": "yaml", ".yml": "yaml", ".json": "json"}
    if suf in known:
        return known[suf]
    if head is None:
        head = _read_bytes(p)[:4096]
    text = head.decode("utf-8", errors="replace").lstrip("\ufeff \t\r\n")
    if suf == ".xml":
        return "qca" if "<calibration" in text and "<opencv_storage" not in text else "xml"
    if text.startswith("<"):
        return "xml" if "<opencv_storage" in text else "qca"
    if text.startswith("%YAML"):
        return "yaml"
    if text.startswith("{"):
        return "json"
    if text.startswith("["):
        return "toml"
    raise CalibrationError(path, "file name", "a calibration file ending in .toml, .yaml, .yml, .json, .xml or "
                                              ".qca.txt (or content recognisable as one of them)", p.name)


def load_calibration(path, *, units: str | None = None) -> list[Camera]:
    """Load a calibration file as validated cameras (OpenCV convention, metres).

    Args:
        path: a ``.toml``, ``.yaml``/``.yml``/``.json``/``.xml`` (OpenCV FileStorage) or ``.qca.txt`` file.
        units: TOML and OpenCV files: ``"m"`` or ``"mm"`` for the translations. None reads the file's
            own ``units`` (TOML ``[metadata] units``, OpenCV top-level ``units``) and otherwise assumes
            metres unless every camera is more than 100 m from the origin (then mm, with a warning:
            anipose writes the board's units). Qualisys files are always in mm and ignore it.

    Raises:
        CalibrationError: naming the file and the field, for malformed or physically impossible input.
    """
    p = Path(path)
    if units not in (None, "m", "mm"):
        raise CalibrationError(p, "units", "'m', 'mm' or None (as the file says)", units)
    fmt = detect_format(p)
    if fmt == "toml":
        return _load_toml(p, units)
    if fmt in ("yaml", "json", "xml"):
        return _load_opencv(p, units)
    return _load_qca(p)


def _verify_written(tmp: Path, fmt: str, cams: list[Camera]) -> None:
    """Load what was just written and compare it with ``cams``; raise naming the first difference.

    This catches what a writer cannot store (a camera named ``true`` in OpenCV YAML reads back as a
    boolean; quotes are dropped from OpenCV strings).
    """
    try:
        back = {"toml": _load_toml, "qca": _load_qca}.get(fmt, _load_opencv)(tmp, *(() if fmt == "qca" else ("m",)))
    except CalibrationError as e:
        raise CalibrationError(None, e.field, f"cameras that the {fmt} writer can store ({e.expected})", e.got) \
            from None
    got = {c.name: c for c in back}
    for c in cams:
        b = got.get(c.name)
        if b is None:
            raise CalibrationError(None, f"camera {c.name!r}.name", f"a name that the {fmt} format stores "
                                   "unchanged", f"read back as one of {sorted(got)}")
        for attr in ("K", "dist", "R", "t"):
            if not np.allclose(getattr(b, attr), getattr(c, attr), rtol=1e-9, atol=1e-9):
                raise CalibrationError(None, f"camera {c.name!r}.{attr}", f"values that the {fmt} format stores "
                                       "unchanged", getattr(b, attr).tolist())
        if b.size != c.size:
            raise CalibrationError(None, f"camera {c.name!r}.size", "a size stored unchanged", list(b.size))


def save_calibration(cameras: list[Camera], path, format: str | None = None) -> Path:
    """Write cameras to ``path`` in ``format`` (default: from the suffix). Returns the path.

    Args:
        cameras: the rig; validated first (names must be unique).
        path: the file to write; written to a temporary sibling, read back and compared, then renamed
            over it.
        format: one of :data:`FORMATS`; None picks it from the suffix (``.toml``, ``.yaml``/``.yml``,
            ``.json``, ``.xml``, ``.qca.txt``).
    """
    p = Path(path)
    fmt = format or detect_format(p, head=b"")
    if fmt not in FORMATS:
        raise CalibrationError(p, "format", f"one of {', '.join(FORMATS)}", fmt)
    cams = _check_rig(list(cameras), None)
    if fmt == "toml":
        text = _dump_toml(cams)
    elif fmt == "qca":
        text = _dump_qca(cams)
    else:
        text = _dump_opencv(cams, fmt)
    # write a sibling, read it back, and only then rename it over the target: an existing file is
    # never replaced by a half-written one or by one that does not load as these cameras
    tmp = p.with_name(f".{p.name}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        _verify_written(tmp, fmt, cams)
        tmp.replace(p)
    except OSError as e:
        raise CalibrationError(p, "file", "a writable path", f"{type(e).__name__}: {e}") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return p
