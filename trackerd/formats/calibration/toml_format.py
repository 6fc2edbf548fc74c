"""Pose2Sim / anipose TOML calibrations: one table per camera, read with :mod:`tomllib`, written in
Pose2Sim's layout."""
from __future__ import annotations

import logging
import math
import re
import tomllib
from pathlib import Path

import numpy as np

from trackerd import __version__
from trackerd.errors import CalibrationError
from trackerd.model.camera import Camera
from trackerd.formats.calibration.checks import (TOML_SKIP_TABLES, natural_key, _vec, _mat, _size, _dist, _rotation, _check_rig, _read_bytes, _validate_named, _apply_units)

log = logging.getLogger(__name__)


# ============================================================================ TOML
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


def _dump_toml(cams: list[Camera], error: float | None = None) -> str:
    """Pose2Sim's layout: ``[name]`` tables, distortions k1,k2,p1,p2 (+k3 if nonzero), metres;
    ``error`` (px, a calibration's RMS) goes to ``[metadata]`` with ``adjusted = true``."""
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
    adjusted = error is not None and math.isfinite(error)
    lines += ["[metadata]", f"adjusted = {'true' if adjusted else 'false'}",
              f"error = {float(error) if adjusted else 0.0!r}", 'units = "m"',
              f"writer = {_toml_str('trackerd ' + __version__)}", ""]
    return "\n".join(lines)
