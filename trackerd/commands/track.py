"""``trackerd track RECORDING --out poses.jsonl``: offline, frame by frame, with a progress bar."""
from __future__ import annotations

import argparse

from trackerd.commands import json_option


def _size(s: str):
    try:
        w, h = s.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {s!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="recording folder (or its manifest.yaml)")
    p.add_argument("--out", "-o", default="poses.jsonl", help="poses file to write (JSONL)")
    p.add_argument("--particles", type=int, default=300)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--device", default="cpu", help="Warp device: cpu, cuda:0, ...")
    p.add_argument("--body", default="auto", help="'auto' (the automatic start picks the preset and scale "
                   "that fit best), a preset name (trackerd/data/bodies), a YAML path, or 'recording' (the manifest's)")
    p.add_argument("--size", type=_size, default=None, help="tracking resolution WxH (default: 480 px wide)")
    p.add_argument("--background", default=None, choices=["plate", "median", "mog2", "knn"],
                   help="background model (default: plate if the recording has plates, else median)")
    p.add_argument("--start", type=int, default=0, help="first frame")
    p.add_argument("--frames", type=int, default=None, help="number of frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tracker", default=None, help="JSON object of extra TrackerConfig fields")
    p.add_argument("--processing", default=None,
                   help="JSON object of extra image-processing fields (the config file's imaging keys), "
                        "e.g. '{\"edge_method\": \"silhouette+canny\"}'")
    p.add_argument("--passes", type=int, choices=(1, 2), default=1,
                   help="2: a backward pass after the forward one, from where that ended back to the first frame, "
                        "going on from the forward estimate wherever that fits better; per frame the better "
                        "estimate is kept (twice the time; docs/accuracy.md)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    try:
        from trackerd.outputs.viewer import add_rerun_argument
        add_rerun_argument(p)
    except ImportError:  # rerun-sdk missing: the option is simply not offered
        pass


def run(args) -> int:
    from trackerd.track.offline import TrackOptions, track_with_options
    from trackerd.formats.recording import Recording
    rec = Recording.open(args.recording)
    opts = TrackOptions(particles=args.particles, iterations=args.iterations, seed=args.seed, device=args.device,
                        body=args.body, size=args.size, background=args.background, start=args.start,
                        frames=args.frames, passes=args.passes,
                        tracker=json_option(args.tracker, "--tracker", "tracker settings"),
                        processing=json_option(args.processing, "--processing", "image-processing fields"))
    viewer = None
    if getattr(args, "rerun", None):
        from trackerd.model.body import get_body
        from trackerd.track.offline import tracking_cameras
        from trackerd.outputs.viewer import viewer_from_args
        vb = get_body("medium") if args.body in ("auto", "recording") else get_body(args.body)
        viewer = viewer_from_args(args, tracking_cameras(rec, opts.configs(rec)[1].tracking_size), vb)
    try:
        summary = track_with_options(rec, args.out, opts, viewer=viewer, progress=not args.quiet)
    finally:
        if viewer is not None:
            viewer.close()
    print(f"tracked {summary['frames']} frames in {summary['seconds']:.1f} s ({summary['fps']:.1f} fps), "
          f"body {summary['body']}, states {summary['states']} -> {summary['output']}")
    return 0
