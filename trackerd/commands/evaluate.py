"""``trackerd eval RECORDING poses.jsonl``: joint position error against the recording's ground truth."""
from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="recording folder with ground truth")
    p.add_argument("poses", help="poses.jsonl from trackerd track / replay / listen")
    p.add_argument("--json", default=None, help="also write the figures as JSON here")


def run(args) -> int:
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
        with open(args.json, "w") as f:
            json.dump(acc.to_dict(), f, indent=1)
    return 0
