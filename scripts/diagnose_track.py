#!/usr/bin/env python3
"""Is it the fitness or the search? Diagnostics of a tracked run on a recording with ground truth
(a synthetic one: the ground-truth states are the poses that were rendered). docs/accuracy.md.

  fitness: per frame, the fitness of the tracked pose, of the tracked pose with the true left or right
           arm put in, and of the true pose. A true pose that fits worse than the track means the
           fitness prefers the wrong pose there; better means the search missed it.
  search:  the same frames, plus a longer search from the tracked pose (the automatic start's spread
           x SCALE, ROUNDS rounds of the start swarm): can a local search reach the truth's basin?
  recall:  per cone, the share of the true pose's rasterised cone that the silhouette covers (every
           STEP-th frame, all cameras), and the share of silhouette pixels outside the true model.

  python scripts/diagnose_track.py fitness RECORDING POSES --frames 5,35,110 [--tracker JSON] [--processing JSON]
  python scripts/diagnose_track.py search RECORDING POSES --frames 35,110 [--rounds 3] [--scales 1,0.5,0.25]
  python scripts/diagnose_track.py recall RECORDING [--processing JSON] [--step 10]

--json prints one JSON object per frame (fitness, search) in place of the table row.

The body is the one the run used (its poses.jsonl names a preset, e.g. ``xsmallx1.03``); --body
overrides it (``recording``: the manifest's dimensions).
"""
from __future__ import annotations

import argparse
import json

import cv2
import numpy as np

from trackerd.body import DOF_INDEX, SEGMENTS, forward_kinematics, get_body
from trackerd.fitness_ref import project_trapezoids
from trackerd.offline import default_tracking_size, recording_observations, tracking_cameras
from trackerd.processing import ProcessingConfig
from trackerd.recording import Recording
from trackerd.tracker import Tracker, TrackerConfig

ARMS = {"left arm": DOF_INDEX["l_shoulder_flex"], "right arm": DOF_INDEX["r_shoulder_flex"]}


def body_of(name: str, rec: Recording):
    """'recording': the manifest's dimensions; else a preset, scaled preset ("xsmallx1.03") or path."""
    return rec.body_dims if name == "recording" else get_body(name)


def observations(rec, proc, frames):
    cams = tracking_cameras(rec, proc.tracking_size)
    wanted = set(frames)
    for i, _, obs, _ in recording_observations(rec, proc, 0, max(frames) + 1):
        if i in wanted:
            yield i, cams, obs


def joint_error_mm(state, body, truth_joints) -> float:
    return float(np.linalg.norm(forward_kinematics(state, body).joints - truth_joints, axis=1).mean() * 1000)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("fitness", "search", "recall"))
    ap.add_argument("recording")
    ap.add_argument("poses", nargs="?")
    ap.add_argument("--frames", default="5,35,110,180")
    ap.add_argument("--tracker", default="{}", help="JSON of TrackerConfig fields (as trackerd track --tracker)")
    ap.add_argument("--processing", default="{}", help="JSON of image-processing fields")
    ap.add_argument("--body", help="preset[xSCALE] or 'recording' (default: the run's body)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scales", default="1,0.5,0.25")
    ap.add_argument("--step", type=int, default=10)
    ap.add_argument("--json", action="store_true", help="fitness, search: one JSON object per frame")
    a = ap.parse_args()
    rec = Recording.open(a.recording)
    proc = ProcessingConfig(**{"tracking_size": default_tracking_size(rec), **json.loads(a.processing)})
    truth = rec.ground_truth_states()
    if truth is None:
        raise SystemExit(f"{a.recording}: the ground truth has no states (a synthetic recording has them)")
    truth_joints = rec.ground_truth_joints()
    if a.what == "recall":
        body = rec.body_dims if a.body in (None, "recording") else body_of(a.body, rec)
        covered, area = np.zeros(len(SEGMENTS)), np.zeros(len(SEGMENTS))
        outside = total = 0
        for i, cams, obs in observations(rec, proc, range(0, len(truth), a.step)):
            quads, ok = project_trapezoids(truth[i][None], body, cams)
            for c, o in enumerate(obs):
                sil = o.silhouette > 0
                model = np.zeros(sil.shape, bool)
                for s in np.flatnonzero(ok[0, c]):
                    m = np.zeros(sil.shape, np.uint8)
                    cv2.fillConvexPoly(m, np.round(quads[0, c, s]).astype(np.int32), 1)
                    covered[s] += (sil & (m > 0)).sum()
                    area[s] += m.sum()
                    model |= m > 0
                outside += (sil & ~model).sum()
                total += sil.sum()
        print(" ".join(f"{n} {r:.2f}" for n, r in zip(SEGMENTS, covered / np.maximum(area, 1))))
        print(f"silhouette outside the true model: {outside / max(total, 1):.3f}")
        return
    if not a.poses:
        raise SystemExit("fitness and search need POSES (a trackerd track output)")
    poses = {r["frame"]: r for r in map(json.loads, open(a.poses)) if r}
    frames = [int(f) for f in a.frames.split(",")]
    body = body_of(a.body or poses[frames[0]]["body"], rec)
    trk = Tracker(tracking_cameras(rec, proc.tracking_size), body,
                  TrackerConfig(**{"fps": float(rec.fps), **json.loads(a.tracker)}))
    eng = trk._get_init_engine() if a.what == "search" else trk.engine
    for i, cams, obs in observations(rec, proc, frames):
        sils, dists, valid = trk._obs_arrays(obs)
        eng.set_observations(sils, dists, valid)
        tracked, true = np.asarray(poses[i]["state"], float), truth[i]
        states = [tracked]
        for d0 in ARMS.values():
            s = tracked.copy()
            s[d0:d0 + 4] = true[d0:d0 + 4]
            states.append(s)
        states.append(true)
        fit = eng.evaluate_states(np.array(states))[0]
        row = {"frame": i, "track": fit[0], "track_error_mm": joint_error_mm(tracked, body, truth_joints[i]),
               "track_true_left_arm": fit[1], "track_true_right_arm": fit[2], "truth": fit[3], "search": []}
        cols = [f"frame {i}: track {fit[0]:.4f} ({row['track_error_mm']:.0f} mm)"]
        cols += [f"+true {n} {f:.4f}" for n, f in zip(ARMS, fit[1:3])] + [f"truth {fit[3]:.4f}"]
        if a.what == "search":
            for sc in map(float, a.scales.split(",")):
                r = trk._search(eng, body, tracked, a.rounds, sigma_scale=sc)
                err = joint_error_mm(r.state, body, truth_joints[i])
                row["search"].append({"scale": sc, "fitness": r.fitness, "error_mm": err})
                cols.append(f"search x{sc:g}: {r.fitness:.4f} ({err:.0f} mm)")
        print(json.dumps(row) if a.json else " | ".join(cols), flush=True)


if __name__ == "__main__":
    main()
