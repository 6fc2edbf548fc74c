"""OpenCV FileStorage calibrations (``.yaml``, ``.yml``, ``.json``, ``.xml``), read and written with
``cv2.FileStorage`` (PyYAML cannot read ``!!opencv-matrix``)."""
from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from trackerd import __version__
from trackerd.model.camera import Camera, rodrigues
from trackerd.errors import CalibrationError
from trackerd.formats.calibration.checks import (MAX_RODRIGUES_RAD, _size, _dist, _bounded_matrix, _check_rig, _read_bytes, _validate_named, _apply_units)

log = logging.getLogger(__name__)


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
    except Exception as e:  # cv2.error, or a SystemError whose cause is the cv2.error of the parser
        raise CalibrationError(source, "file", "an OpenCV FileStorage calibration (YAML, JSON or XML holding "
                                               "a map with the cameras)", _cv_parse_error(e)) from None
    if not ok:
        raise CalibrationError(source, "file", "an OpenCV FileStorage document whose top level is a map",
                               "something else")
    return fs


_CV_PARSE = re.compile(r"\((?P<code>-?\d+):(?P<kind>[^)]*)\).*?'\((?P<line>\d+)\):\s*(?P<what>[^']*)'", re.S)


def _cv_parse_error(e: BaseException) -> str:
    """OpenCV's parse error as "<kind> at line N: <what>" (the binding raises a SystemError whose
    message says nothing; the parser's ``cv2.error`` is its cause)."""
    cv = e
    while cv is not None and type(cv).__name__ != "error":
        cv = cv.__cause__ or cv.__context__
    text = str(cv if cv is not None else e)
    m = _CV_PARSE.search(text)
    if m:
        return f"{m['kind'].strip().lower() or 'parse error'} at line {m['line']}: {m['what'].strip()}"
    last = text.strip().splitlines()[-1] if text.strip() else type(e).__name__
    return last[:200]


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
