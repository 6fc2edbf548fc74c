"""``trackerd calib``: convert calibration files between formats, or show what one contains.

    trackerd calib convert IN OUT [--format FMT] [--units m|mm]
    trackerd calib show FILE [--units m|mm]

A bad file raises :class:`~trackerd.errors.CalibrationError`, which the CLI prints and turns into exit
status 78.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from trackerd.formats.calibration import FORMATS, detect_format, load_calibration, save_calibration
from trackerd.model.camera import Camera

__all__ = ["add_arguments", "run", "describe_camera", "format_rig"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    conv = sub.add_parser("convert", help="read a calibration file and write it in another format",
                          description="Read IN (any supported format) and write OUT; the format comes from "
                                      "OUT's suffix unless --format is given.")
    conv.add_argument("input", type=Path, metavar="IN", help="calibration file to read")
    conv.add_argument("output", type=Path, metavar="OUT", help="calibration file to write")
    conv.add_argument("--format", choices=FORMATS, default=None,
                      help="output format (default: from OUT's suffix: .toml, .yaml/.yml, .json, .xml, .qca.txt)")
    conv.add_argument("--units", choices=("m", "mm"), default=None,
                      help="units of IN's translations (TOML/OpenCV; default: as the file says, else metres "
                           "unless every camera is over 100 m from the origin)")
    show = sub.add_parser("show", help="print each camera's intrinsics and where it is in the world",
                          description="Print a table per camera: size, focal lengths, principal point, "
                                      "distortion, camera centre, viewing direction and distance to the origin.")
    show.add_argument("file", type=Path, metavar="FILE", help="calibration file to read")
    show.add_argument("--units", choices=("m", "mm"), default=None, help="units of the file's translations")


def describe_camera(cam: Camera) -> list[tuple[str, str]]:
    """(label, value) rows describing one camera, for :func:`format_rig`."""
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    fov_x = math.degrees(2 * math.atan2(cam.width / 2.0, fx))
    fov_y = math.degrees(2 * math.atan2(cam.height / 2.0, fy))
    c = cam.center
    view = cam.R[2]  # the camera's +z axis in world coordinates
    elevation = math.degrees(math.asin(max(-1.0, min(1.0, float(view[2])))))
    azimuth = math.degrees(math.atan2(float(view[1]), float(view[0])))
    k1, k2, p1, p2, k3 = cam.dist
    rows = [
        ("size", f"{cam.width} x {cam.height} px"),
        ("fx, fy", f"{fx:.3f}, {fy:.3f} px   (field of view {fov_x:.1f} x {fov_y:.1f} deg)"),
        ("cx, cy", f"{cx:.3f}, {cy:.3f} px"),
        ("distortion", f"k1 {k1:.6g}  k2 {k2:.6g}  p1 {p1:.6g}  p2 {p2:.6g}  k3 {k3:.6g}"),
        ("centre (world)", f"[{c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}] m"),
        ("looks along", f"[{view[0]:.4f}, {view[1]:.4f}, {view[2]:.4f}]   (azimuth {azimuth:.1f} deg, "
                        f"elevation {elevation:.1f} deg)"),
        ("distance to origin", f"{float(np.linalg.norm(c)):.4f} m"),
    ]
    if cam.K[0, 1] != 0.0:
        rows.insert(3, ("skew", f"{cam.K[0, 1]:.6g}"))
    return rows


def format_rig(cams: list[Camera], source: str, fmt: str) -> str:
    """The text ``calib show`` prints: a header, then one two-column table per camera."""
    out = [f"{source}: {len(cams)} camera{'s' if len(cams) != 1 else ''} ({fmt})"]
    for cam in cams:
        rows = describe_camera(cam)
        width = max(len(k) for k, _ in rows)
        out.append("")
        out.append(f"camera {cam.name}")
        out += [f"  {k:<{width}}  {v}" for k, v in rows]
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    if args.action == "convert":
        cams = load_calibration(args.input, units=args.units)
        out = save_calibration(cams, args.output, format=args.format)
        fmt = args.format or detect_format(out, head=b"")
        print(f"{args.input} -> {out}: {len(cams)} camera{'s' if len(cams) != 1 else ''} written as {fmt}")
        return 0
    cams = load_calibration(args.file, units=args.units)
    print(format_rig(cams, str(args.file), detect_format(args.file)))
    return 0
