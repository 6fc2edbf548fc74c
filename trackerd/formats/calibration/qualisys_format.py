"""Qualisys ``.qca.txt`` calibrations (XML exported by QTM), converted the way Pose2Sim's
``calib_qca_fun`` does; written too, so that the conversion can be round-trip tested."""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from trackerd import __version__
from trackerd.errors import CalibrationError
from trackerd.model.camera import Camera
from trackerd.formats.calibration.checks import (MAX_TRANSLATION, natural_key, _bounded_matrix, _check_rig, _read_bytes, _validate_named)

log = logging.getLogger(__name__)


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
