"""``trackerd eval RECORDING poses.jsonl``: joint position error against the recording's ground truth;
with ``--views``, the quality without ground truth (:mod:`trackerd.quality.views`)."""
from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="recording folder (with ground truth, unless --views)")
    p.add_argument("poses", help="poses.jsonl from trackerd track / replay / listen")
    p.add_argument("--json", default=None, help="also write the figures as JSON here")
    v = p.add_argument_group("quality without ground truth (--views)")
    v.add_argument("--views", action="store_true", help="measure the track against the recording's own views: "
                   "IoU, reprojection against a 2D keypoint detector (median px, PCK), jitter, bone lengths, "
                   "limbs lost, distance to the detector's triangulation")
    v.add_argument("--detector", default="mediapipe", choices=["mediapipe", "truth"],
                   help="mediapipe (pip install 'trackerd[keypoints]') or truth (the ground truth projected: "
                        "synthetic recordings)")
    v.add_argument("--cache", default=None, help="folder of the detector cache (default RECORDING/keypoints)")
    v.add_argument("--frames", type=int, default=None, help="evaluate only the first N poses")
    v.add_argument("--crop", default="track", choices=["track", "full"],
                   help="detect inside a box around the tracked skeleton (default; finds the subject among "
                        "others) or on the whole image")
    v.add_argument("--pck", type=float, default=0.05, help="PCK radius, fraction of the subject's image height")
    v.add_argument("--min-score", type=float, default=0.5, help="detector points below this score are not compared")
    v.add_argument("--disagree", type=float, default=0.10,
                   help="a limb disagrees with the detector beyond this fraction of the image height")
    v.add_argument("--lost-views", type=int, default=2, help="views that must disagree to flag a limb")
    v.add_argument("--lost-frames", type=int, default=5, help="flagged frames in a row that make a limb lost")


def run(args) -> int:
    if args.views:
        return _views(args)
    from trackerd.track.offline import evaluate
    acc = evaluate(args.recording, args.poses)
    print(acc.table())
    print()
    print(f"frames evaluated: {acc.frames}")
    print(f"mean joint error: {acc.mean_mm:.1f} mm; frames over 100 mm: {100 * acc.frames_over_100mm:.1f} %")
    print(f"13 joints (neck, shoulders, elbows, wrists, hips, knees, ankles): mean {acc.core_mean_mm:.1f} mm; "
          f"joint positions over 100 mm: {100 * acc.core_over_100mm:.1f} %")
    print(f"after the first second: mean {acc.after_first_second_mean_mm:.1f} mm, max frame "
          f"{acc.max_after_first_second_mm:.1f} mm, frames over 100 mm: {100 * acc.after_first_second_over_100mm:.1f} %")
    if args.json:
        _write_json(args.json, acc.to_dict())
    return 0


def _views(args) -> int:
    from trackerd.formats.recording import Recording
    from trackerd.quality.keypoints import make_detector
    from trackerd.quality.views import evaluate_views
    rec = Recording.open(args.recording)
    q = evaluate_views(rec, args.poses, make_detector(args.detector, rec), cache_dir=args.cache, frames=args.frames,
                       crop=args.crop, pck=args.pck, min_score=args.min_score, disagree=args.disagree,
                       lost_views=args.lost_views, lost_frames=args.lost_frames)
    print(q.table())
    if args.json:
        _write_json(args.json, q.to_dict())
    return 0


def _write_json(path, doc) -> None:
    import os
    import tempfile
    from pathlib import Path
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".part", dir=p.parent if str(p.parent) else ".")
    with os.fdopen(fd, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, p)
