#!/usr/bin/env python3
"""Several trackers, one after another, in one process, on one device: each must track as a fresh
process would. The accuracy sweep (scripts/accuracy_sweep.py) and any host that rebuilds its tracker
(a reconfigured daemon) depend on it. Per run: the same seed gives the same poses as that seed's
first run (to --tol), and the swarm's random states are distinct per particle.

    python scripts/reuse_check.py REC [--device cuda:0] [--frames 40]

Prints one line per run (mean joint error, mm; the largest pose difference to the first run of that
seed) and exits 1 when a run fails either check."""
from __future__ import annotations

import argparse
import gc
import json
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording")
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--tol", type=float, default=0.05, help="largest state difference allowed to a rerun")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    import warp as wp
    wp.config.quiet = True
    from trackerd.track.offline import (accuracy_of, default_tracking_size, recording_observations,
                                  tracking_cameras, track_observations)
    from trackerd.imaging.processing import ProcessingConfig
    from trackerd.formats.recording import Recording
    from trackerd.track.tracker import Tracker, TrackerConfig
    rec = Recording.open(args.recording)
    proc = ProcessingConfig.from_dict({"tracking_size": default_tracking_size(rec)}, source="reuse_check")
    seq = [(i, o) for i, _, o, _ in recording_observations(rec, proc, 0, args.frames)]
    cams = tracking_cameras(rec, proc.tracking_size)
    first: dict[int, np.ndarray] = {}
    rows, bad = [], 0
    for seed in (1, 2, 1, 1, 2):
        cfg = TrackerConfig.from_dict({"seed": seed, "fps": float(rec.fps)}, source="reuse_check")
        tracker = Tracker(cams, "auto", cfg, device=args.device)
        ests = track_observations(tracker, seq)
        # the swarm's random states: one per particle, all distinct (seeded alike, they stay alike)
        wp.synchronize_device(tracker.engine.device)
        rng_distinct = len(np.unique(tracker.engine.rng.numpy()))
        del tracker
        gc.collect()
        states = np.stack([e.state for e in ests])
        acc = accuracy_of(rec, [e.frame for e in ests], [e.joints for e in ests], "reuse_check")
        ref = first.setdefault(seed, states)
        diff = float(np.abs(states - ref).max())
        ok = diff <= args.tol and rng_distinct == cfg.particles
        bad += not ok
        row = {"seed": seed, "mean_mm": round(acc.mean_mm, 1), "max_state_diff": diff,
               "rng_distinct": rng_distinct, "ok": ok}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)
    print("runs that fail a check:", bad)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
