"""``trackerd demo``: synthesize a 4-camera 480x270 recording of the whole bundled CMU clip
(trackerd/data/cmu_131_01.bvh, 8.3 s, 207 frames at 25 fps, via trackerd.sim.synth), replay it live
and lossless through the daemon's pipeline with the tracker as it is meant to run (its defaults:
300 particles x 10 iterations, the full automatic start) on the CPU device, then print the timing
summary and the joint position error against the recording's ground truth, and say where
everything was written (``./trackerd-demo`` unless ``--out``).

The demo's own files in its folder (poses.jsonl, timing.jsonl, accuracy.json) are replaced by each
run (an explicit ``--poses`` follows the rule of every poses file). ``--particles``, ``--iterations``
and ``--frames`` make a quicker, smaller run. Timings and figures: README.md, "The demo".
"""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("trackerd.demo")

BVH = Path(__file__).resolve().parent.parent / "data" / "cmu_131_01.bvh"


def clip_frames(fps: float, start: float = 0.0) -> int:
    """Frames of the bundled clip from ``start`` to its end at ``fps`` (as trackerd.sim.retarget counts them)."""
    import math

    from trackerd.sim.bvh import load_bvh

    b = load_bvh(BVH)
    dur = (b.n_frames - 1) * b.frame_time
    return int(math.floor((dur - start) * fps + 1e-9)) + 1


def add_arguments(parser) -> None:
    from trackerd.commands.replay import add_replay_arguments

    parser.add_argument("--out", default="trackerd-demo", metavar="DIR",
                        help="output folder (recording/, poses.jsonl, timing.jsonl, accuracy.json); "
                             "default ./trackerd-demo")
    parser.add_argument("--cameras", type=int, default=4, help="number of synthetic cameras (default 4)")
    parser.add_argument("--size", default="480x270", metavar="WxH", help="camera resolution (default 480x270)")
    parser.add_argument("--fps", type=float, default=25.0, help="recording frame rate (default 25)")
    parser.add_argument("--start", type=float, default=0.0, help="start time in the clip, seconds")
    parser.add_argument("--resynth", action="store_true", help="render the recording again even if it exists")
    add_replay_arguments(parser, recording=False)
    parser._option_string_actions["--frames"].help = "frames to synthesize and track (default: the whole clip)"


def _explain_start(poses_path, period_ms: float) -> None:
    """Say how much of the latency is the automatic start: frames queue behind it (lossless)."""
    try:
        with open(poses_path, encoding="utf-8") as fh:
            first = json.loads(fh.readline())
    except (OSError, ValueError):
        return
    ms = first.get("timings", {}).get("estimation")
    if ms and ms > period_ms:
        print(f"note: the first frame set includes the automatic start ({ms:.0f} ms: person located, body and "
              f"heading searched); in a lossless replay the frames behind it queue, so the end-to-end latency "
              f"above includes that backlog until the tracker catches up (if it is faster than the frame "
              f"period of {period_ms:.0f} ms)")


def _reusable(rec_dir: Path, frames: int, cameras: int, size: tuple[int, int], fps: float, start: float) -> bool:
    """An earlier demo recording that is exactly the one asked for."""
    from trackerd.errors import TrackerdError
    from trackerd.formats.recording import Recording

    try:
        rec = Recording.open(rec_dir)
    except TrackerdError:
        return False
    info = rec.info or {}
    return (rec.frames == frames and len(rec.entries) == cameras and float(rec.fps) == float(fps)
            and (rec.cameras[0].width, rec.cameras[0].height) == size
            and float(info.get("motion_start_s", start)) == float(start))


def run(args) -> int:
    from trackerd.config import build_tracker_config, config_from_dict
    from trackerd.formats.recording import Recording
    from trackerd.sim.synth import synthesize
    from trackerd.commands.replay import poses_target, print_summary, replay_doc, run_replay

    out = Path(args.out).absolute()
    rec_dir = out / "recording"
    frames = args.frames or clip_frames(args.fps, args.start)
    w, h = (int(x) for x in args.size.lower().split("x"))
    if args.resynth or not _reusable(rec_dir, frames, args.cameras, (w, h), args.fps, args.start):
        print(f"synthesizing {frames} frames x {args.cameras} cameras at {w}x{h} from {BVH.name} into {rec_dir} ...",
              flush=True)
        synthesize(BVH, rec_dir, cameras=args.cameras, size=(w, h), fps=args.fps, frames=frames,
                   start=args.start, overwrite=True)
    else:
        print(f"using the existing recording {rec_dir} (--resynth renders it again)", flush=True)
    rec = Recording.open(rec_dir)
    (out / "timing.jsonl").unlink(missing_ok=True)      # the timing log appends runs: the demo's holds one
    doc = {
        "sources": {"pacing": "realtime", "speed": 1.0},
        "ring_buffer": {"capacity": 8},
        "devices": {"use": ["cpu"]},
        "body": {"preset": "auto"},
        "processing": {"tracking_size": [480, 270], "workers": 2},
        "publisher": {"endpoint": "tcp://127.0.0.1:*"},
        "timing": {"log": str(out / "timing.jsonl")},
    }
    if args.speed is None:
        args.speed = 1.0
    if not args.live:
        args.lossless = True          # the demo tracks every frame (use --live to see drops instead)
    if args.poses is None:            # the demo's own file: replaced by each run
        args.poses = str(out / "poses.jsonl")
        args.overwrite, args.append = True, False
    args.timing = args.timing or str(out / "timing.jsonl")
    args.frames = None                                 # the recording is exactly `frames` long
    target = poses_target(args)
    cfg = config_from_dict(replay_doc(args, doc, recording=rec_dir), source="<trackerd demo>", base_dir=out)
    tc = build_tracker_config(cfg)
    print(f"replaying {rec.frames} frame sets ({rec.frames / rec.fps:.1f} s) live ({cfg.sources.pacing}, "
          f"x{cfg.sources.speed}, {cfg.ring_buffer.policy}) on {', '.join(cfg.devices.use)} with "
          f"{tc.particles} particles x {tc.iterations} iterations ...", flush=True)
    res, poses = run_replay(cfg, target, {"show_swarm": True} if getattr(args, "rerun_swarm", False) else None)
    print_summary(res, cfg, poses=poses)
    if poses is not None and res.reason != "failed":
        _explain_start(poses, 1000.0 / rec.fps)
    if res.stats.published and poses is not None and res.reason != "failed":
        from trackerd.track.offline import evaluate      # the `trackerd eval` figures

        acc = evaluate(rec, poses)
        (out / "accuracy.json").write_text(json.dumps(acc.to_dict(), indent=2) + "\n")
        print(f"\naccuracy against ground truth ({acc.frames} frames, 16 joints):\n{acc.table()}\n"
              f"mean joint error {acc.mean_mm:.1f} mm, frames over 100 mm: {100 * acc.frames_over_100mm:.0f} %; "
              f"after the first second: mean {acc.after_first_second_mean_mm:.1f} mm, worst frame "
              f"{acc.max_after_first_second_mm:.1f} mm")
    else:
        print("\naccuracy: no pose was published", file=sys.stderr)
    print(f"\noutputs in {out}:\n  recording/      the synthetic {args.cameras}-camera recording (manifest.yaml, "
          f"videos, plates, ground truth)\n  poses.jsonl     one pose per frame set\n  timing.jsonl    the WCET "
          f"timing log (trackerd timing {out / 'timing.jsonl'})\n  accuracy.json   the error figures above")
    if cfg.rerun.mode == "save":
        print(f"  {cfg.rerun.path}   rerun recording (rerun {cfg.rerun.path})")
    return res.exit_code
