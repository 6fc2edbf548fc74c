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
  sensitivity: how sharply the fitness holds each DOF: the true pose with one DOF offset by each of
           OFFSETS (radians; metres x 0.1 for root_x/y/z), its fitness rise over the truth, and how
           far that moves the joints; the summary is the rise per 100 mm of mean joint shift. A DOF
           whose rise is far below the search's own shortfall (drift) is not held by the fitness.
  drift:   the track started on the true pose of frame F - STEPS (exact body), STEPS frames of the
           tracker (--tracker) to frame F, for each of --frames and --seeds: the joint error at F (and
           its mean over the STEPS frames), the fitness shortfall below the truth's at F (the
           search's loss of the truth's basin), and how much of it each part of the body (trunk, each
           arm, each leg) makes up: the fitness gained by putting that part's DOFs to the truth's.

  python scripts/diagnose_track.py fitness RECORDING POSES --frames 5,35,110 [--tracker JSON] [--processing JSON]
  python scripts/diagnose_track.py search RECORDING POSES --frames 35,110 [--rounds 3] [--scales 1,0.5,0.25]
  python scripts/diagnose_track.py recall RECORDING [--processing JSON] [--step 10]
  python scripts/diagnose_track.py sensitivity RECORDING --frames 36,84,150 [--dofs r_elbow_flex,torso_flex]
  python scripts/diagnose_track.py drift RECORDING --frames 13,21,29 --steps 6 [--seeds 1,2] [--tracker JSON]

--json prints one JSON object per frame (fitness, search, drift) in place of the table row.

The body is the one the run used (its poses.jsonl names a preset, e.g. ``xsmallx1.03``); --body
overrides it (``recording``: the manifest's dimensions).
"""
from __future__ import annotations

import argparse
import json

import cv2
import numpy as np

from trackerd.model.body import DOF_INDEX, DOF_LOWER, DOF_UPPER, SEGMENTS, forward_kinematics, get_body
from trackerd.track.reference import project_trapezoids
from trackerd.track.offline import default_tracking_size, recording_observations, tracking_cameras
from trackerd.imaging.processing import ProcessingConfig
from trackerd.formats.recording import Recording
from trackerd.track.tracker import Tracker, TrackerConfig, group_mask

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


# the parts of the body whose DOFs drift puts to the truth one at a time
# (the tracker's stage groups, trackerd.track.tracker.group_mask)
PARTS = {name: np.flatnonzero(group_mask(groups)) for name, groups in (
    ("trunk", ["position", "orientation", "spine"]), ("left arm", ["l_arm"]), ("right arm", ["r_arm"]),
    ("left leg", ["l_leg"]), ("right leg", ["r_leg"]))}
SENSITIVITY_DOFS = ("root_x", "root_yaw", "root_pitch", "torso_flex", "torso_twist", "l_shoulder_flex",
                    "l_shoulder_twist", "l_elbow_flex", "r_shoulder_flex", "r_shoulder_twist", "r_elbow_flex",
                    "l_hip_flex", "l_knee_flex")


def sensitivity(rec, proc, truth, a) -> None:
    """The fitness rise of the true pose with one DOF offset (see the module docstring)."""
    body = body_of(a.body or "recording", rec)
    frames = [int(f) for f in a.frames.split(",")]
    dofs = a.dofs.split(",")
    unknown = [d for d in dofs if d not in DOF_INDEX]
    if unknown:
        raise SystemExit(f"--dofs: unknown DOF {unknown[0]!r} (one of {', '.join(DOF_INDEX)})")
    offsets = np.array([float(o) for o in a.offsets.split(",")])
    trk = Tracker(tracking_cameras(rec, proc.tracking_size), body,
                  TrackerConfig(**{"fps": float(rec.fps), "particles": len(offsets) + 1, **json.loads(a.tracker)}))
    per_100mm = {d: [] for d in dofs}
    for i, cams, obs in observations(rec, proc, frames):
        trk.engine.set_observations(*trk._obs_arrays(obs))
        true = truth[i]
        base = forward_kinematics(true, body).joints
        for name in dofs:
            d = DOF_INDEX[name]
            scale = 0.1 if name in ("root_x", "root_y", "root_z") else 1.0
            states = np.repeat(true[None], len(offsets) + 1, axis=0)
            states[1:, d] = np.clip(true[d] + scale * offsets, DOF_LOWER[d], DOF_UPPER[d])
            fit = trk.engine.evaluate_states(states)[0]
            rise = fit[1:] - fit[0]
            shift = np.linalg.norm(forward_kinematics(states[1:], body).joints - base, axis=2).mean(axis=1) * 1000
            moved = shift > 1.0
            per_100mm[name].extend((100.0 * rise[moved] / shift[moved]).tolist())
            print(f"frame {i} {name}: rise " + " ".join(f"{r:+.4f}" for r in rise)
                  + " | mean joint shift mm " + " ".join(f"{v:.0f}" for v in shift), flush=True)
    print("fitness rise per 100 mm of mean joint shift (median over frames and offsets): "
          + ", ".join(f"{n} {np.median(v):.3f}" for n, v in per_100mm.items() if v))


def drift(rec, proc, truth, truth_joints, a) -> None:
    """Track STEPS frames from the truth (see the module docstring)."""
    body = body_of(a.body or "recording", rec)
    frames = [int(f) for f in a.frames.split(",")]
    if min(frames) - a.steps < 1:
        raise SystemExit(f"--frames: each frame needs --steps {a.steps} frames and one more before it")
    cams = tracking_cameras(rec, proc.tracking_size)
    wanted = sorted({k for f in frames for k in range(f - a.steps, f + 1)})
    obs = {i: o for i, _, o in observations(rec, proc, wanted)}
    judge = Tracker(cams, body, TrackerConfig(**{"fps": float(rec.fps), **json.loads(a.tracker),
                                                 "particles": len(PARTS) + 1}))
    errors, gaps, means, gains = [], [], [], {}
    for seed in (int(s) for s in a.seeds.split(",")):
        trk = Tracker(cams, body, TrackerConfig(**{"fps": float(rec.fps), **json.loads(a.tracker), "seed": seed}))
        for f in frames:
            s0 = f - a.steps
            trk.start_at(truth[s0], body)
            trk.learn_appearance(truth[s0], obs[s0])            # (with tracker.appearance on)
            trk.engine.set_center(truth[s0], truth[s0 - 1])     # the motion model as if tracking
            along = []
            for k in range(s0 + 1, f + 1):
                est = trk.step(obs[k], k)
                along.append(joint_error_mm(est.state, body, truth_joints[k]))
            means.append(float(np.mean(along)))
            judge.engine.set_observations(*judge._obs_arrays(obs[f]))
            judge._set_appearance(trk.appearance)               # the fitness the track was searched with
            # the truth, then the estimate with each part's DOFs put to the truth's: which part's
            # error costs the fitness
            parts = [truth[f]]
            for idx in PARTS.values():
                mixed = est.state.copy()
                mixed[idx] = truth[f][idx]
                parts.append(mixed)
            fits = judge.engine.evaluate_states(np.array(parts))[0]
            true_fit = float(fits[0])
            part_gain = {n: float(est.fitness - v) for n, v in zip(PARTS, fits[1:])}
            for n, v in part_gain.items():
                gains.setdefault(n, []).append(v)
            err = along[-1]         # the error at frame f
            errors.append(err)
            gaps.append(est.fitness - true_fit)
            row = {"seed": seed, "frame": f, "error_mm": err, "fitness": est.fitness, "truth_fitness": true_fit,
                   "mean_error_mm": means[-1], "gain_with_true_part": part_gain}
            print(json.dumps(row) if a.json else
                  f"seed {seed} frame {f}: {err:.1f} mm, fitness {est.fitness:.4f} (truth {true_fit:.4f}); "
                  f"{means[-1]:.1f} mm over the {a.steps} frames", flush=True)
    print(f"drift over {a.steps} frames: mean error {np.mean(errors):.1f} mm at the last frame, "
          f"{np.mean(means):.1f} mm over the frames; fitness above the truth's by "
          f"{np.mean(gaps):+.4f} on average ({np.mean(np.array(gaps) > 0) * 100:.0f} % of the runs); "
          "the fitness gained by putting one part to the truth: "
          + ", ".join(f"{n} {np.mean(v):+.4f}" for n, v in gains.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("fitness", "search", "recall", "sensitivity", "drift"))
    ap.add_argument("recording")
    ap.add_argument("poses", nargs="?")
    ap.add_argument("--frames", default="5,35,110,180")
    ap.add_argument("--tracker", default="{}", help="JSON of TrackerConfig fields (as trackerd track --tracker)")
    ap.add_argument("--processing", default="{}", help="JSON of image-processing fields")
    ap.add_argument("--body", help="preset[xSCALE] or 'recording' (default: the run's body)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scales", default="1,0.5,0.25")
    ap.add_argument("--step", type=int, default=10)
    ap.add_argument("--json", action="store_true", help="fitness, search, drift: one JSON object per frame")
    ap.add_argument("--dofs", default=",".join(SENSITIVITY_DOFS), help="sensitivity: the DOFs to offset")
    ap.add_argument("--offsets", default="-0.6,-0.4,-0.2,0.2,0.4,0.6", help="sensitivity: offsets (rad; write --offsets=-0.2,0.2)")
    ap.add_argument("--steps", type=int, default=6, help="drift: frames tracked from the truth")
    ap.add_argument("--seeds", default="1", help="drift: tracker seeds, e.g. 1,2")
    a = ap.parse_args()
    rec = Recording.open(a.recording)
    proc = ProcessingConfig(**{"tracking_size": default_tracking_size(rec), **json.loads(a.processing)})
    truth = rec.ground_truth_states()
    if truth is None:
        raise SystemExit(f"{a.recording}: the ground truth has no states (a synthetic recording has them)")
    truth_joints = rec.ground_truth_joints()
    if a.what == "recall":
        body = body_of(a.body or "recording", rec)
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
    if a.what == "sensitivity":
        sensitivity(rec, proc, truth, a)
        return
    if a.what == "drift":
        drift(rec, proc, truth, truth_joints, a)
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
        eng.set_observations(*trk._obs_arrays(obs))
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
