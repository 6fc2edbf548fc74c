"""``trackerd calib``: calibrate a rig from board images, check a calibration, convert calibration files
between formats, or show what one contains.

    trackerd calib intrinsics --board SPEC --out OUT.toml NAME=PATH [NAME=PATH ...]
    trackerd calib extrinsics --board SPEC [--intrinsics FILE] --out OUT.toml NAME=PATH [NAME=PATH ...]
    trackerd calib check CALIB (RECORDING | NAME=PATH ...) --board SPEC
    trackerd calib convert IN OUT [--format FMT] [--units m|mm]
    trackerd calib show FILE [--units m|mm]

A bad file or argument raises :class:`~trackerd.errors.CalibrationError` (or another
:class:`~trackerd.errors.InputError`), which the CLI prints and turns into exit status 78. See
docs/calibration.md.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from trackerd.formats.calibration import FORMATS, detect_format, load_calibration, save_calibration
from trackerd.model.camera import Camera

__all__ = ["add_arguments", "run", "describe_camera", "format_rig"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    _add_board_parsers(sub)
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
    if args.action == "intrinsics":
        return _run_intrinsics(args)
    if args.action == "extrinsics":
        return _run_extrinsics(args)
    if args.action == "check":
        return _run_check(args)
    if args.action == "convert":
        cams = load_calibration(args.input, units=args.units)
        out = save_calibration(cams, args.output, format=args.format)
        fmt = args.format or detect_format(out, head=b"")
        print(f"{args.input} -> {out}: {len(cams)} camera{'s' if len(cams) != 1 else ''} written as {fmt}")
        return 0
    cams = load_calibration(args.file, units=args.units)
    print(format_rig(cams, str(args.file), detect_format(args.file)))
    return 0


# ----------------------------------------------------------------------------- calibration from boards
_BOARD_HELP = ("checkerboard:COLSxROWS:SQUARE (inner corners, metres: checkerboard:4x7:0.060) or "
               "charuco:COLSxROWS:SQUARE:MARKER:DICT (squares, metres, ArUco dictionary: charuco:5x7:0.04:0.03:4X4_50)")
_SOURCES_HELP = "a camera name, '=', and a folder of images or a video file (cam01=calib/cam01)"


def _add_common(p: argparse.ArgumentParser, *, out: bool = True) -> None:
    from trackerd.calibrate.intrinsics import DISTORTION_MODELS
    p.add_argument("--board", required=True, help=_BOARD_HELP)
    if out:
        p.add_argument("--out", required=True, type=Path,
                       help="calibration file to write (.toml, or .yaml/.json/.xml/.qca.txt by suffix)")
        p.add_argument("--distortion", choices=DISTORTION_MODELS, default="k1k2p1p2",
                       help="which of OpenCV's k1 k2 p1 p2 k3 are estimated (default k1k2p1p2)")
        p.add_argument("--fix-principal-point", action="store_true",
                       help="keep the principal point at the image centre (for views that cover little of the image)")
        p.add_argument("--fix-aspect-ratio", action="store_true", help="estimate one focal length (fx = fy)")
    p.add_argument("--step", type=int, default=1, help="use every n-th image or video frame (default 1)")
    p.add_argument("--report", type=Path, default=None, help="also write the figures as JSON to this file")
    p.add_argument("--figures", type=Path, default=None, metavar="DIR",
                   help="draw each camera's reprojection residuals into DIR/reprojection_<camera>.png")


def _add_board_parsers(sub) -> None:
    intr = sub.add_parser("intrinsics", help="intrinsics of each camera from views of a board",
                          description="Detect the board in each camera's images (a folder) or video, pick the "
                                      "views for coverage and sharpness, run OpenCV's calibrateCamera with outlier "
                                      "views dropped, print each camera's figures and write the calibration "
                                      "(extrinsics: identity).")
    _add_common(intr)
    intr.add_argument("--max-views", type=int, default=40, help="views used per camera at most (default 40)")
    intr.add_argument("--max-view-rms", type=float, default=None,
                      help="drop views above this RMS (px; default: 3 x the median view, at least 0.5 px)")
    intr.add_argument("sources", nargs="+", metavar="NAME=PATH", help=_SOURCES_HELP)

    ext = sub.add_parser("extrinsics", help="camera poses from a board seen by several cameras at once",
                         description="The n-th image of every folder (frame n of every video) is one moment. "
                                     "Board poses per view, a camera graph chained from the first camera, then a "
                                     "bundle adjustment of all cameras and board poses; the world frame from the "
                                     "first camera (Z up) or from the board lying on the floor in one view.")
    _add_common(ext)
    ext.add_argument("--intrinsics", type=Path, default=None,
                     help="calibration file with every camera's intrinsics (default: calibrate them from these views)")
    ext.add_argument("--refine-intrinsics", action="store_true",
                     help="let the bundle adjustment refine the focal lengths, principal points and distortion")
    ext.add_argument("--origin", choices=("first-camera", "floor"), default="first-camera",
                     help="world frame: the first camera's (X right, Y forward, Z up) or the floor board's")
    ext.add_argument("--floor-view", default=None, metavar="KEY",
                     help="--origin floor: the view (image index from 0, or frame number) with the board on the floor")
    ext.add_argument("sources", nargs="+", metavar="NAME=PATH", help=_SOURCES_HELP)

    chk = sub.add_parser("check", help="reprojection figures of a calibration on board views",
                         description="Place the board of every moment with the calibrated cameras held fixed and "
                                     "report, per camera, how far the detected corners lie from their projections.")
    chk.add_argument("calibration", type=Path, metavar="CALIB", help="calibration file")
    chk.add_argument("sources", nargs="+", metavar="RECORDING|NAME=PATH",
                     help="a recording folder (manifest.yaml), or " + _SOURCES_HELP)
    _add_common(chk, out=False)


def _finish_report(args, figs, title: str, extra: dict) -> None:
    from trackerd.calibrate.report import format_table, write_figures, write_json
    print(format_table(figs, title))
    if args.report is not None:
        write_json(args.report, {**extra, "cameras": [f.to_dict() for f in figs]})
        print(f"figures written to {args.report}")
    if args.figures is not None:
        paths = write_figures(figs, args.figures)
        print(f"{len(paths)} reprojection figure{'s' if len(paths) != 1 else ''} in {args.figures}")


def _run_intrinsics(args) -> int:
    from trackerd.calibrate.boards import parse_board
    from trackerd.calibrate.pipeline import run_intrinsics
    from trackerd.calibrate.report import reprojection
    from trackerd.calibrate.views import parse_sources
    board = parse_board(args.board)
    sources = parse_sources(args.sources)
    run = run_intrinsics(sources, board, args.out, step=args.step, max_views=args.max_views,
                         distortion=args.distortion, fix_principal_point=args.fix_principal_point,
                         fix_aspect_ratio=args.fix_aspect_ratio, max_view_rms=args.max_view_rms)
    for r in run.results:
        d = run.detected[r.camera.name]
        st = run.stats[r.camera.name]
        K = r.camera.K
        print(f"camera {r.camera.name}: {d.size[0]}x{d.size[1]}, board in {st['detected']} of {d.examined} views, "
              f"{len(r.views_used)} used ({st['blurred']} blurred, {st.get('not_chosen', 0)} not chosen, "
              f"{len(r.views_dropped)} dropped as outliers), coverage {100 * r.coverage:.0f} %")
        print(f"  RMS {r.rms:.3f} px   fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f}  "
              f"(std {r.std.get('fx', float('nan')):.2f} {r.std.get('fy', float('nan')):.2f} "
              f"{r.std.get('cx', float('nan')):.2f} {r.std.get('cy', float('nan')):.2f} px)   "
              f"dist {' '.join(f'{v:.5g}' for v in r.camera.dist)}")
        for v, e in r.views_dropped:
            print(f"  dropped {v.source} (RMS {e:.2f} px)")
    # one view per key, each view its own moment: the figures test each camera's intrinsics alone
    figs = []
    for r in run.results:
        views = {r.camera.name: [replace(v, key=f"{i}") for i, v in enumerate(r.views_used)]}
        figs += reprojection([r.camera], board, views)
    _finish_report(args, figs, "reprojection error of the views used", {"board": board.spec, "rms_px": run.rms})
    print(f"wrote {run.path}: {len(run.results)} camera{'s' if len(run.results) != 1 else ''}, "
          f"RMS {run.rms:.3f} px over all views used")
    return 0


def _run_extrinsics(args) -> int:
    from trackerd.calibrate.boards import parse_board
    from trackerd.calibrate.pipeline import run_extrinsics
    from trackerd.calibrate.views import parse_sources
    board = parse_board(args.board)
    sources = parse_sources(args.sources)
    run = run_extrinsics(sources, board, args.out, intrinsics=args.intrinsics, step=args.step, origin=args.origin,
                         floor_view=args.floor_view, refine_intrinsics=args.refine_intrinsics,
                         distortion=args.distortion, fix_principal_point=args.fix_principal_point,
                         fix_aspect_ratio=args.fix_aspect_ratio)
    res = run.result
    for r in run.intrinsics:
        print(f"camera {r.camera.name}: intrinsics from {len(r.views_used)} views, RMS {r.rms:.3f} px")
    print(f"{len(res.sets)} moments with the board seen by two or more cameras; camera graph: "
          + ", ".join(f"{a}-{b} ({w} agreeing)" for a, b, w in res.edges))
    for nm in res.rms:
        print(f"camera {nm}: {res.views[nm]} views, RMS {res.initial_rms[nm]:.3f} px chained, "
              f"{res.rms[nm]:.3f} px adjusted")
    for cam, view, e in res.dropped_views:
        print(f"  dropped camera {cam} view {view} (RMS {e:.2f} px after adjustment)")
    _finish_report(args, run.figures, "reprojection error (cameras fixed, board placed per moment)",
                   {"board": board.spec, "origin": res.origin, "rms_px": run.rms})
    print(f"wrote {run.path}: {len(res.cameras)} cameras, world frame from the {res.origin.replace('-', ' ')}, "
          f"RMS {run.rms:.3f} px")
    return 0


def _run_check(args) -> int:
    from trackerd.calibrate.boards import parse_board
    from trackerd.calibrate.pipeline import detect_recording, detect_sources, run_check
    from trackerd.calibrate.views import parse_sources
    board = parse_board(args.board)
    first = Path(args.sources[0])
    if len(args.sources) == 1 and "=" not in args.sources[0] and (first.is_dir() or first.suffix in (".yaml", ".yml")):
        from trackerd.formats.recording import Recording
        rec = Recording.open(first)
        views = detect_recording(rec, board, step=args.step)
        where = str(rec.root)
    else:
        det = detect_sources(parse_sources(args.sources), board, step=args.step)
        views = {nm: d.detections for nm, d in det.items()}
        where = ", ".join(args.sources)
    figs = run_check(args.calibration, board, views)
    _finish_report(args, figs, f"reprojection error of {args.calibration} on {where}",
                   {"calibration": str(args.calibration), "board": board.spec})
    return 0
