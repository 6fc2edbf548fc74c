"""``trackerd track RECORDING --out poses.jsonl``: offline, frame by frame, with a progress bar.

The poses go to ``poses.jsonl.partial`` and become ``poses.jsonl`` when every frame is tracked; an
existing ``poses.jsonl`` needs ``--overwrite`` or ``--append`` (trackerd.outputs.posefile). Stopped
by Ctrl-C or SIGTERM, the command leaves an earlier ``poses.jsonl`` as it was, keeps the stopped
run's poses in ``poses.jsonl.partial``, says so and exits 130 (SIGINT) or 143 (SIGTERM).
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading

from trackerd.commands import json_option
from trackerd.outputs.posefile import PoseTarget, add_mode_arguments, mode_from_args


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C's KeyboardInterrupt (the default action of
    SIGTERM would end the process without closing the poses file)."""


def _raise_terminated(signum, frame):
    raise Terminated()


def _size(s: str):
    try:
        w, h = s.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {s!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="recording folder (or its manifest.yaml)")
    p.add_argument("--out", "-o", default="poses.jsonl",
                   help="poses file to write (JSONL); an existing one needs --overwrite or --append")
    add_mode_arguments(p, "--out")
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
    _, proc = opts.configs(rec)                 # bad settings are named before the output is looked at
    target = PoseTarget(args.out, mode_from_args(args), "--out", staged=True)   # refused before anything starts
    viewer = None
    if getattr(args, "rerun", None):
        from trackerd.model.body import get_body
        from trackerd.track.offline import tracking_cameras
        from trackerd.outputs.viewer import viewer_from_args
        vb = get_body("medium") if args.body in ("auto", "recording") else get_body(args.body)
        viewer = viewer_from_args(args, tracking_cameras(rec, proc.tracking_size), vb)
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main else None
    try:
        summary = track_with_options(rec, target, opts, viewer=viewer, progress=not args.quiet)
        if viewer is not None and getattr(args, "rerun_linger", 0.0) > 0:
            from trackerd.daemon.runner import install_signal_handlers, linger_viewer
            stop = threading.Event()
            restore = install_signal_handlers(stop)      # a signal now ends the wait, not the finished run
            try:
                linger_viewer(viewer, args.rerun_linger, stop)
            finally:
                restore()
    except KeyboardInterrupt as e:
        return _stopped(target, e)
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
        if viewer is not None:
            viewer.close()
    return 0


def _stopped(target: PoseTarget, e: KeyboardInterrupt) -> int:
    """The message and exit status of a run stopped by a signal (the files are already in place)."""
    out, partial = target.path, target.partial
    name = "SIGTERM" if isinstance(e, Terminated) else "SIGINT"
    kept = (f"{out} is as it was" if out.exists() else f"{out} was not written")
    if partial.exists():
        with open(partial, "rb") as f:
            n = f.read().count(b"\n")
        got = f"the {n} poses this run tracked are in {partial}"
    else:
        got = "this run tracked no pose"
    lead = "\n" if sys.stderr.isatty() else ""
    print(f"{lead}trackerd track: stopped by {name}: {kept}; {got}", file=sys.stderr)
    return 143 if isinstance(e, Terminated) else 130
