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
import numpy as np
from pathlib import Path


from trackerd.model.camera import Camera
from trackerd.errors import CalibrationError
from trackerd.formats.calibration.checks import FORMATS, natural_key, _check_rig, _read_bytes
from trackerd.formats.calibration.toml_format import _load_toml, _dump_toml
from trackerd.formats.calibration.opencv_format import _load_opencv, _dump_opencv
from trackerd.formats.calibration.qualisys_format import _load_qca, _dump_qca
from trackerd.formats.calibration.image_size import check_image_size


__all__ = ["load_calibration", "save_calibration", "check_image_size", "natural_key", "FORMATS",
           "detect_format"]

log = logging.getLogger(__name__)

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


def save_calibration(cameras: list[Camera], path, format: str | None = None, *, error: float | None = None) -> Path:
    """Write cameras to ``path`` in ``format`` (default: from the suffix). Returns the path.

    Args:
        cameras: the rig; validated first (names must be unique).
        path: the file to write; written to a temporary sibling, read back and compared, then renamed
            over it.
        format: one of :data:`FORMATS`; None picks it from the suffix (``.toml``, ``.yaml``/``.yml``,
            ``.json``, ``.xml``, ``.qca.txt``).
        error: the calibration's RMS reprojection error (px), written by TOML as ``[metadata] error``
            with ``adjusted = true`` (Pose2Sim's fields); other formats have no place for it.
    """
    p = Path(path)
    fmt = format or detect_format(p, head=b"")
    if fmt not in FORMATS:
        raise CalibrationError(p, "format", f"one of {', '.join(FORMATS)}", fmt)
    cams = _check_rig(list(cameras), None)
    if fmt == "toml":
        text = _dump_toml(cams, error=error)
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
