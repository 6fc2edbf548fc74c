"""``trackerd bench``: the paper's Table I grid on CPU and GPU, particle/resolution sweeps, and the shipped
defaults beside them (``--defaults``); ``--pipeline``: the whole daemon path on a synthetic recording
(trackerd/bench/pipeline.py); ``trackerd bench accuracy``: the accuracy suite
(trackerd/bench/accuracy.py, docs/accuracy.md)."""
from __future__ import annotations

import argparse


def _size(s: str):
    w, h = s.lower().split("x")
    return int(w), int(h)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--devices", default="cpu,cuda:0", help="comma-separated Warp devices (default cpu,cuda:0; "
                   "unavailable ones are skipped with a message)")
    p.add_argument("--frames", type=int, default=100, help="timed frames per GPU configuration (default 100)")
    p.add_argument("--cpu-frames", type=int, default=100, help="timed frames per CPU configuration (default 100)")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--cameras", default=None, help="camera counts of the grid (default 1,2,4); --pipeline: "
                   "one count (default 4)")
    p.add_argument("--particles", default=None, help="particle counts of the grid (default 100,300,1000); "
                   "--pipeline: one count (default: the tracker's)")
    p.add_argument("--sweep-particles", default="100,300,1000,2000,5000,10000",
                   help="GPU particle sweep at 4 cameras 480x270 ('' for none)")
    p.add_argument("--sweep-sizes", default="480x270,960x540,1920x1080", help="GPU resolution sweep ('' for none)")
    p.add_argument("--defaults", action="store_true",
                   help="also time the shipped tracker (every default term) at 4 cameras beside the paper's swarm")
    p.add_argument("--json", default=None, help="write all results here (default bench.json; --pipeline: "
                   "bench_pipeline.json)")
    g = p.add_argument_group("--pipeline")
    g.add_argument("--pipeline", action="store_true",
                   help="time the daemon path (decode -> processing -> PSO -> publish) on a synthetic recording: "
                        "each stage alone, then the daemon replaying at max speed, lossless, with host and "
                        "device processing")
    g.add_argument("--device", default=None, help="the evaluation device (default cuda:0 where there is one, else cpu)")
    g.add_argument("--recording", default=None, help="a recording with ground truth instead of a rendered one")
    g.add_argument("--input-size", type=_size, default=(480, 270), help="rendered frames WxH (default 480x270)")
    g.add_argument("--tracking-size", type=_size, default=(480, 270), help="processing.tracking_size (default 480x270)")
    g.add_argument("--pipeline-frames", type=int, default=240, help="frames rendered (default 240)")
    g.add_argument("--stage-sets", type=int, default=60, help="frame sets each stage is timed alone on (default 60)")
    g.add_argument("--warmup", type=int, default=25, help="frame sets left out of the statistics (default 25)")
    g.add_argument("--processing", default="host,device", help="processing paths of the daemon runs (default host,device)")
    g.add_argument("--tracker-config", default=None, help="a YAML file whose tracker section (or whole document) is "
                   "the tracker's configuration (default: the shipped defaults)")
    sub = p.add_subparsers(dest="suite", metavar="SUITE", help="accuracy: the accuracy suite (without: the PSO grid)")
    add_accuracy_arguments(sub.add_parser(
        "accuracy", prog="trackerd bench accuracy",
        description="the accuracy suite: the CMU clips x subjects x clothing x camera layouts x the cone and "
                    "capsule renderers x seeds (design and split in trackerd/bench/accuracy.py)"))


def add_accuracy_arguments(p: argparse.ArgumentParser) -> None:
    from trackerd.bench.accuracy import CLIPS
    from trackerd.sim.clothing import STYLES
    from trackerd.sim.rig import LAYOUTS
    from trackerd.sim.subject import SUBJECTS
    p.add_argument("--mocap", default=None, help="folder of the CMU clips (default: shared/data/mocap, found in or "
                   "above the working directory, or $TRACKERD_MOCAP)")
    p.add_argument("--clips", default=",".join(CLIPS), help=f"comma list of clips (default {','.join(CLIPS)})")
    p.add_argument("--renderers", default=None, help="comma list of cones, capsules (default both)")
    p.add_argument("--split", default="all", help="all (default), tuning or held-aside")
    p.add_argument("--subjects", default=None, help=f"only these subject presets ({', '.join(SUBJECTS)})")
    p.add_argument("--clothing", default=None, help=f"only these clothing styles of the capsule renders "
                   f"({', '.join(STYLES)})")
    p.add_argument("--layouts", default=None, help=f"only these camera layouts ({', '.join(LAYOUTS)})")
    p.add_argument("--frames", type=int, default=None, help="frames per clip from its start (default: the whole clip)")
    p.add_argument("--size", default="480x270", help="image size WIDTHxHEIGHT (default 480x270)")
    p.add_argument("--cameras", type=int, default=4, help="cameras per render, 1..8 (default 4)")
    p.add_argument("--fps", type=float, default=25.0, help="frame rate of the renders (default 25)")
    p.add_argument("--seeds", default="1-8", help="tracker seeds, e.g. 1-8 or 1,3 (default 1-8)")
    p.add_argument("--particles", type=int, default=300)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--tracker", default=None, help="JSON object of extra TrackerConfig fields (as trackerd track)")
    p.add_argument("--processing", default=None, help="JSON object of extra image-processing fields")
    p.add_argument("--body", default="auto", help="the tracker's body, as trackerd track --body (default auto)")
    p.add_argument("--device", default="cpu", help="Warp device: cpu, cuda:0, ... (default cpu)")
    p.add_argument("--workers", type=int, default=1, help="processes rendering and tracking (default 1: this one)")
    p.add_argument("--renders", default="accuracy-renders",
                   help="folder of the cached renders (default accuracy-renders)")
    p.add_argument("--format", choices=("mp4", "png"), default="mp4", help="media of the renders (default mp4)")
    p.add_argument("--time-limit", type=float, default=0.0,
                   help="start no track after this many seconds (0: no limit); a rerun goes on from the runs file")
    p.add_argument("--render-only", action="store_true", help="fill the render cache and stop")
    p.add_argument("--json", default="accuracy.json", help="the suite document (default accuracy.json; finished "
                   "runs also go to JSON.runs.jsonl as they end)")




def _pipeline(args) -> int:
    import json

    import warp as wp
    import yaml

    from trackerd.bench.pipeline import PATHS, pipeline_bench
    from trackerd.errors import ConfigError
    from trackerd.warp_setup import init_warp

    init_warp()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    tracker: dict = {}
    if args.tracker_config:
        doc = yaml.safe_load(open(args.tracker_config, encoding="utf-8")) or {}
        if not isinstance(doc, dict):
            raise ConfigError(args.tracker_config, "tracker", "a mapping", type(doc).__name__)
        tracker = dict(doc.get("tracker", doc))
    for key, value in (("--particles", args.particles), ("--cameras", args.cameras)):
        if value is not None and not str(value).strip().isdigit():
            raise ConfigError(None, key, "one count with --pipeline", value)
    if args.particles:
        tracker["particles"] = int(args.particles)
    if "iterations" not in tracker or args.iterations != 10:
        tracker["iterations"] = args.iterations
    paths = tuple(p.strip() for p in args.processing.split(",") if p.strip())
    bad = [p for p in paths if p not in PATHS]
    if bad or not paths:
        raise ConfigError(None, "--processing", "host, device or host,device", args.processing)
    cams = int(args.cameras) if args.cameras else 4
    doc = pipeline_bench(recording=args.recording, device=device, cameras=cams, input_size=args.input_size,
                         tracking_size=args.tracking_size, frames=args.pipeline_frames, stage_sets=args.stage_sets,
                         warmup=args.warmup, tracker=tracker, paths=paths)
    out = args.json or "bench_pipeline.json"
    with open(out, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1)
    print()
    print(doc["environment"])
    print(doc["markdown"])
    print(f"\nwrote {out}")
    return 0


def run(args) -> int:
    if getattr(args, "suite", None) == "accuracy":
        return run_accuracy(args)
    if args.pipeline:
        return _pipeline(args)
    from trackerd.bench.pso import main_bench
    import warp as wp

    from trackerd.warp_setup import init_warp
    init_warp()
    devices = []
    for d in [s.strip() for s in args.devices.split(",") if s.strip()]:
        if d != "cpu" and not wp.is_cuda_available():
            print(f"bench: skipping {d}: no CUDA device on this machine")
            continue
        devices.append(d)
    ints = lambda s: [int(v) for v in s.split(",") if v.strip()]
    doc = main_bench(devices, args.frames, args.cpu_frames, cameras=ints(args.cameras or "1,2,4"),
                     particles=ints(args.particles or "100,300,1000"), iterations=args.iterations,
                     sweep_particles=ints(args.sweep_particles),
                     sweep_sizes=[_size(s) for s in args.sweep_sizes.split(",") if s.strip()],
                     out_json=args.json or "bench.json", configs=("paper", "defaults") if args.defaults else ("paper",))
    print()
    print(doc["environment"])
    print(doc["markdown"])
    return 0


def run_accuracy(args) -> int:
    from trackerd.bench.accuracy import (CLIPS, SuiteSettings, design, parse_names, parse_seeds, run_suite,
                                         tables_markdown)
    from trackerd.commands import json_option
    from trackerd.commands.synth import parse_size
    from trackerd.errors import ConfigError
    from trackerd.sim.clothing import STYLES
    from trackerd.sim.rig import LAYOUTS
    from trackerd.sim.subject import SUBJECTS
    from trackerd.sim.synth import BODY_RENDERERS
    clips = [c.strip() for c in args.clips.split(",") if c.strip()]
    if not clips:
        raise ConfigError(None, "--clips", f"a comma list of clips (such as {','.join(CLIPS)})", args.clips)
    combos = design(clips, parse_names(args.renderers, BODY_RENDERERS, "--renderers"),
                    parse_names(args.subjects, list(SUBJECTS), "--subjects"),
                    parse_names(args.clothing, STYLES, "--clothing"),
                    parse_names(args.layouts, list(LAYOUTS), "--layouts"), args.split)
    settings = SuiteSettings(cameras=args.cameras, size=parse_size(args.size), fps=args.fps, frames=args.frames,
                             seeds=tuple(parse_seeds(args.seeds)), particles=args.particles,
                             iterations=args.iterations, tracker=json_option(args.tracker, "--tracker",
                                                                             "TrackerConfig fields"),
                             processing=json_option(args.processing, "--processing", "image-processing fields"),
                             body=args.body, device=args.device, fmt=args.format)
    doc = run_suite(combos, settings, renders=args.renders, out_json=args.json, mocap=args.mocap,
                    workers=args.workers, time_limit=args.time_limit, render_only=args.render_only)
    print()
    print(tables_markdown(doc))
    print()
    state = "complete" if doc["complete"] else f"{doc['missing_runs']} runs missing (rerun to go on)"
    print(f"{len(doc['runs'])} runs, {state}; {doc['wall_seconds']:.0f} s; wrote {args.json}")
    return 0
