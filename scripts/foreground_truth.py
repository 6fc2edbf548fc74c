#!/usr/bin/env python3
"""The silhouettes of synthetic recordings against their ground truth: recall, precision and IoU of
what the image-processing stage makes (`trackerd.track.offline.recording_observations`, the path
`trackerd track` and the accuracy suite take, floor test included) against the body masks that
`trackerd synth --masks` wrote (masks.npz).

    python scripts/foreground_truth.py REC [REC ...] [--every 4] [--frames N] [--processing JSON]

Prints one line per recording (the means over its cameras and sampled frames) and the mean of the
lines; `--json FILE` writes them.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from trackerd.commands import json_option
from trackerd.formats.recording import Recording
from trackerd.imaging.processing import ProcessingConfig
from trackerd.sim.synth import read_masks
from trackerd.track.offline import default_tracking_size, recording_observations


def scores(folder: str, every: int, frames: int | None, extra: dict) -> dict:
    rec = Recording.open(folder)
    masks = read_masks(rec.root)
    proc = ProcessingConfig.from_dict({"tracking_size": default_tracking_size(rec), **extra}, source="--processing")
    rows = []
    for idx, _, obs, _ in recording_observations(rec, proc, 0, frames):
        if idx % every:
            continue
        for o, name in zip(obs, rec.camera_names):
            m = masks[name][idx]
            if m.shape != o.silhouette.shape:
                m = cv2.resize(m.astype(np.uint8), o.silhouette.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
            s = o.silhouette > 0
            i, g, f, u = int((s & m).sum()), int(m.sum()), int(s.sum()), int((s | m).sum())
            rows.append((i / max(g, 1), i / max(f, 1), i / max(u, 1)))
    r = np.array(rows).mean(axis=0) if rows else np.zeros(3)
    return {"recording": str(folder), "views": len(rows), "recall": round(float(r[0]), 4),
            "precision": round(float(r[1]), 4), "iou": round(float(r[2]), 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="+")
    ap.add_argument("--every", type=int, default=4, help="score every n-th frame")
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--processing", default=None, help="JSON object of ProcessingConfig fields")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    extra = json_option(a.processing, "--processing", "ProcessingConfig fields")
    out = []
    for folder in a.recordings:
        r = scores(folder, max(1, a.every), a.frames, extra)
        out.append(r)
        print(f"{Path(folder).name:48s} recall {r['recall']:.3f}  precision {r['precision']:.3f}  IoU {r['iou']:.3f}")
    if len(out) > 1:
        print(f"{'mean':48s} recall {np.mean([r['recall'] for r in out]):.3f}  "
              f"precision {np.mean([r['precision'] for r in out]):.3f}  IoU {np.mean([r['iou'] for r in out]):.3f}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
