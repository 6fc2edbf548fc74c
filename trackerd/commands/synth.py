"""``trackerd synth``: render a synthetic multi-camera recording with ground truth from a BVH clip.

    trackerd synth --motion CLIP.bvh --cameras 4 --size 480x270 --fps 25 --out DIR
                   [--seconds S | --frames N] [--start S] [--radius 4.0] [--height 2.2]
                   [--layout ring|arc|corners|mixed] [--noise 2.0] [--seed 0]
                   [--body-render cones|capsules] [--subject PRESET]
                   [--body medium] [--body-height H] [--adapt-body]                 (cones)
                   [--subject-height H] [--build B] [--proportions P] [--clothing STYLE]  (capsules)
                   [--shadow 0.35] [--format mp4|png] [--unit-scale 0.056444] [--masks] [--overwrite]

Writes DIR/manifest.yaml, calibration.toml, camN.mp4 (or camN/%06d.png), camN_bg.png and
ground_truth.jsonl (see docs/recordings.md). Bad arguments or input raise ConfigError / BVHError,
which the CLI prints and turns into exit status 78.
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path

from trackerd.errors import ConfigError
from trackerd.sim.clothing import STYLES
from trackerd.sim.retarget import CMU_UNIT
from trackerd.sim.rig import LAYOUTS
from trackerd.sim.subject import SUBJECTS

__all__ = ["add_arguments", "run", "parse_size"]

DEFAULT_MOTION = Path(__file__).resolve().parent.parent / "data" / "cmu_131_01.bvh"


def parse_size(text: str) -> tuple[int, int]:
    """'480x270' -> (480, 270)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise ConfigError(None, "--size", "WIDTHxHEIGHT in pixels, e.g. 480x270", text)
    return int(m.group(1)), int(m.group(2))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--motion", type=Path, default=DEFAULT_MOTION,
                        help="BVH clip (default: the bundled CMU 131_01 walk)")
    parser.add_argument("--out", type=Path, required=True, help="recording folder to create")
    parser.add_argument("--cameras", type=int, default=4, help="number of cameras (default 4)")
    parser.add_argument("--layout", default="ring", help="where the cameras stand: " + "; ".join(
        f"{k}: {v}" for k, v in LAYOUTS.items()) + " (default ring)")
    parser.add_argument("--size", default="480x270", help="image size WIDTHxHEIGHT (default 480x270)")
    parser.add_argument("--fps", type=float, default=25.0, help="output frame rate (default 25)")
    span = parser.add_mutually_exclusive_group()
    span.add_argument("--seconds", type=float, default=None, help="length in seconds (default: to the clip's end)")
    span.add_argument("--frames", type=int, default=None, help="length in frames")
    parser.add_argument("--start", type=float, default=0.0, help="start time in the clip, seconds (default 0)")
    parser.add_argument("--radius", type=float, default=4.0, help="camera ring radius, m (default 4.0)")
    parser.add_argument("--height", type=float, default=2.2, help="camera height above the floor, m (default 2.2)")
    parser.add_argument("--noise", type=float, default=2.0, help="sensor noise sigma, grey levels (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of camera jitter, room, clothes and noise")
    parser.add_argument("--body-render", default="cones",
                        help="cones: the tracker's own 11 cones, retargeted (default); capsules: the mocap "
                             "skeleton's own body (capsules and ellipsoids, hands, feet, clothing), ground truth "
                             "the skeleton's joints")
    parser.add_argument("--subject", default=None,
                        help="subject preset: " + "; ".join(f"{k}: {v.about}" for k, v in SUBJECTS.items())
                             + " (capsules: default mocap; cones: the nearest body preset at that height)")
    parser.add_argument("--subject-height", type=float, default=None, help="capsules: stature, m (replaces the preset's)")
    parser.add_argument("--build", type=float, default=None,
                        help="capsules: factor on every radius, 0.6..1.6 (replaces the preset's)")
    parser.add_argument("--proportions", type=float, default=None,
                        help="capsules: spread of the seeded length factor per segment group, 0..0.15")
    parser.add_argument("--clothing", default=None,
                        help=f"capsules: clothing style, one of {', '.join(STYLES)} (default random)")
    parser.add_argument("--body", default=None, help="cones: body preset name or YAML file (default medium)")
    parser.add_argument("--body-height", type=float, default=None,
                        help="cones: scale the preset to this height, m (default: fitted to the BVH skeleton)")
    parser.add_argument("--adapt-body", action="store_true",
                        help="cones: take segment lengths from the BVH skeleton (smaller retarget residual)")
    parser.add_argument("--shadow", type=float, default=0.35, help="floor shadow strength 0..1 (0: none)")
    parser.add_argument("--masks", action="store_true",
                        help="also write masks.npz: each camera's body mask per frame, the silhouettes' ground truth "
                             "(scripts/foreground_truth.py)")
    parser.add_argument("--format", choices=("mp4", "png"), default="mp4",
                        help="mp4v videos (default) or PNG image sequences")
    parser.add_argument("--unit-scale", type=float, default=CMU_UNIT,
                        help=f"metres per BVH length unit (default {CMU_UNIT}, CMU)")
    parser.add_argument("--overwrite", action="store_true", help="write into an existing recording folder")


def subject_option(args: argparse.Namespace):
    """The ``subject`` argument of :func:`~trackerd.sim.synth.synthesize`: a preset name, or a
    SubjectSpec where --subject-height, --build or --proportions change the preset's."""
    from dataclasses import replace

    from trackerd.sim.subject import subject_preset
    options = {"height": ("--subject-height", args.subject_height), "build": ("--build", args.build),
               "proportions": ("--proportions", args.proportions)}
    over = {k: v for k, (_, v) in options.items() if v is not None}
    if not over:
        return args.subject
    if args.body_render != "capsules":
        raise ConfigError(None, options[next(iter(over))][0], "--body-render capsules",
                          "--body-render " + args.body_render)
    spec = subject_preset(args.subject or "mocap", "--subject").spec
    return replace(spec, **over).validate("command line")


def run(args: argparse.Namespace) -> int:
    from trackerd.sim.synth import synthesize

    size = parse_size(args.size)
    if args.cameras < 1 or args.cameras > 64:
        raise ConfigError(None, "--cameras", "1..64 cameras", args.cameras)
    res = synthesize(args.motion, args.out, cameras=args.cameras, size=size, fps=args.fps, seconds=args.seconds,
                     frames=args.frames, start=args.start, radius=args.radius, cam_height=args.height,
                     noise=args.noise, seed=args.seed, body=args.body, body_height=args.body_height,
                     adapt_body=args.adapt_body, shadow=args.shadow, fmt=args.format,
                     unit_scale=args.unit_scale, overwrite=args.overwrite, body_render=args.body_render,
                     layout=args.layout, subject=subject_option(args), clothing=args.clothing, masks=args.masks)
    print(f"wrote {res.manifest}: {res.frames} frames x {len(res.cameras)} cameras at {size[0]}x{size[1]}, "
          f"{args.fps:g} fps, {args.layout} layout")
    t = res.timings
    rt = res.retarget
    if rt is not None:
        print(f"body {rt.body.name} {rt.body.model_height():.3f} m; retarget residual {rt.residual_mm:.1f} mm "
              f"(mean joint distance to the mocap joints)")
        first = f"retarget {t['retarget_s']:.1f} s"
    else:
        sub = res.subject
        print(f"capsule body: stature {sub.shape.stature:.3f} m, build {sub.shape.build:g}; ground truth: the mocap "
              f"skeleton's joints")
        first = f"subject {t['subject_s']:.1f} s"
    print(f"time {res.seconds:.1f} s ({first}, setup {t['setup_s']:.1f} s, render+encode {t['render_s']:.1f} s)")
    return 0
