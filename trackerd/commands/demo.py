"""``trackerd demo``: synthesize a short 4-camera 480x270 recording from the bundled CMU clip
(trackerd/data/cmu_131_01.bvh, via trackerd.sim.synth), replay it live and lossless through the daemon's
pipeline (CPU device and a CPU-sized swarm by default), then print the timing summary and the joint
position error against the recording's ground truth, and say where everything was written.

Sized to finish in a few minutes on a 2-core CPU without a GPU.
"""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("trackerd.demo")

BVH = Path(__file__).resolve().parent.parent / "data" / "cmu_131_01.bvh"

# A swarm the 2-core CPU runs at about 100 ms per frame at 480x270 (the paper's 300 x 10 runs on a GPU).
CPU_TRACKER = {"particles": 200, "iterations": 10,
               "advanced": {"init_particles": 200, "init_iterations": 10, "init_rounds": 2, "init_headings": 8}}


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
    parser._option_string_actions["--frames"].help = "frames to synthesize and track (default 75)"


def _explain_start(poses_path: Path, period_ms: float) -> None:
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


def run(args) -> int:
    from trackerd.config import config_from_dict
    from trackerd.formats.recording import MANIFEST_NAME, Recording
    from trackerd.daemon.runner import run_pipeline
    from trackerd.sim.synth import synthesize
    from trackerd.commands.replay import print_summary, replay_doc

    out = Path(args.out).absolute()
    rec_dir = out / "recording"
    frames = args.frames or 75
    w, h = (int(x) for x in args.size.lower().split("x"))
    if args.resynth or not (rec_dir / MANIFEST_NAME).exists():
        print(f"synthesizing {frames} frames x {args.cameras} cameras at {w}x{h} from {BVH.name} ...", flush=True)
        synthesize(BVH, rec_dir, cameras=args.cameras, size=(w, h), fps=args.fps, frames=frames,
                   start=args.start, overwrite=True)
    else:
        print(f"using the existing recording {rec_dir} (--resynth renders it again)", flush=True)
    rec = Recording.open(rec_dir)
    for name in ("poses.jsonl", "timing.jsonl"):       # a fresh run, not appended to the last demo's
        (out / name).unlink(missing_ok=True)
    doc = {
        "sources": {"pacing": "realtime", "speed": 1.0},
        "ring_buffer": {"capacity": 8},
        "devices": {"use": ["cpu"]},
        "tracker": dict(CPU_TRACKER),
        "body": {"preset": "auto"},
        "processing": {"tracking_size": [480, 270], "workers": 2},
        "publisher": {"endpoint": "tcp://127.0.0.1:*", "poses_jsonl": str(out / "poses.jsonl")},
        "timing": {"log": str(out / "timing.jsonl")},
    }
    if args.speed is None:
        args.speed = 1.0
    if not args.live:
        args.lossless = True          # the demo tracks every frame (use --live to see drops instead)
    args.poses = args.poses or str(out / "poses.jsonl")
    args.timing = args.timing or str(out / "timing.jsonl")
    args.frames = None                                 # the recording is exactly `frames` long
    cfg = config_from_dict(replay_doc(args, doc, recording=rec_dir), source="<trackerd demo>", base_dir=out)
    print(f"replaying {rec.frames} frame sets live ({cfg.sources.pacing}, x{cfg.sources.speed}, "
          f"{cfg.ring_buffer.policy}) on {', '.join(cfg.devices.use)} ...", flush=True)
    res = run_pipeline(cfg, viewer_options={"show_swarm": True} if getattr(args, "rerun_swarm", False) else None)
    print_summary(res, cfg)
    _explain_start(Path(cfg.publisher.poses_jsonl), 1000.0 / rec.fps)
    if res.stats.published:
        from trackerd.track.offline import evaluate      # the `trackerd eval` figures

        acc = evaluate(rec, cfg.publisher.poses_jsonl)
        (out / "accuracy.json").write_text(json.dumps(acc.to_dict(), indent=2) + "\n")
        print(f"\naccuracy against ground truth ({acc.frames} frames, 16 joints):\n{acc.table()}\n"
              f"mean joint error {acc.mean_mm:.1f} mm, frames over 100 mm: {100 * acc.frames_over_100mm:.0f} %; "
              f"after the first second: mean {acc.after_first_second_mean_mm:.1f} mm, worst frame "
              f"{acc.max_after_first_second_mm:.1f} mm")
    else:
        print("\naccuracy: no pose was published", file=sys.stderr)
    print(f"\noutputs in {out}:\n  recording/      the synthetic 4-camera recording (manifest.yaml, videos, plates, "
          f"ground truth)\n  poses.jsonl     one pose per frame set\n  timing.jsonl    the WCET timing log "
          f"(trackerd timing {out / 'timing.jsonl'})\n  accuracy.json   the error figures above")
    if cfg.rerun.mode == "save":
        print(f"  {cfg.rerun.path}   rerun recording (rerun {cfg.rerun.path})")
    return res.exit_code
