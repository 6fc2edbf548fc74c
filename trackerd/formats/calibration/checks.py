"""Value checks and unit handling shared by the calibration formats: every rejection names the file and
the field."""
from __future__ import annotations

import logging
import re
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from trackerd.model.camera import Camera, rodrigues
from trackerd.errors import CalibrationError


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



def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise CalibrationError(path, "file", "a readable calibration file", f"{type(e).__name__}: {e}") from None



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
