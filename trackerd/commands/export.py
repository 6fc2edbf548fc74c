"""``trackerd export POSES --to trc|c3d|bvh|csv OUT``: convert poses.jsonl for OpenSim, biomechanics
software, Blender or spreadsheets.

See docs/outputs.md for the formats, axes and units.
"""
from __future__ import annotations

import argparse
import logging

from trackerd.outputs.export import CONVENTIONS, DEFAULT_FPS, FORMATS, export_poses

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("poses", help="poses.jsonl written by trackerd track / run")
    p.add_argument("--to", required=True, choices=FORMATS, dest="format",
                   help="trc: OpenSim markers (Y up, m); c3d: points (trackerd's Z-up world, mm); bvh: skeleton + "
                        "joint angles (Y up, m, degrees); csv: joints and DOFs (trackerd's Z-up world, m, radians)")
    p.add_argument("out", help="output file (written to a temporary file, then renamed)")
    p.add_argument("--fps", type=float, default=None,
                   help=f"frame rate in Hz (default: the 'fps' of the first record, else {DEFAULT_FPS:g})")
    p.add_argument("--convention", choices=CONVENTIONS, default="trackerd",
                   help="TRC and C3D marker names: trackerd's joint names, or opensim: the names of Pose2Sim's "
                        "OpenSim models (Hip, Neck, Head, LShoulder, ...; docs/outputs.md)")
    p.add_argument("--body", default=None,
                   help="BVH: body preset name or preset YAML path for the OFFSETs "
                        "(default: the preset the records name, else medium)")


def run(args: argparse.Namespace) -> int:
    if args.body is not None and args.format != "bvh":
        log.warning("--body only affects BVH export; ignored for %s", args.format)
    if args.convention != "trackerd" and args.format not in ("trc", "c3d"):
        log.warning("--convention only affects TRC and C3D export; ignored for %s", args.format)
    s = export_poses(args.poses, args.format, args.out, fps=args.fps, body=args.body, convention=args.convention)
    extra = ""
    if s.format == "bvh":
        extra = f", body {s.body}, {s.filled_frames} filled frames, FK vs recorded joints {s.max_joint_error_m * 1000:.3f} mm"
    print(f"wrote {s.path} ({s.format}, {s.frames} frames at {s.fps:g} Hz{extra})")
    return 0
