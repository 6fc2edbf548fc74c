#!/usr/bin/env python3
"""On a CUDA machine, the checks a CPU test run cannot make:

1. the CUDA kernels against the CPU kernels on the same inputs, with the paper's fitness and with
   the shipped defaults' terms (inner edges, appearance off here: it needs learned colours): pixel
   counts equal but for edge pixels (at most 2 px in at most 1 % of the particle-camera pairs),
   fitness to 1e-5 where the counts agree and to 1e-3 where an edge pixel moved;
2. graph replay against direct launches, and two graph replays against each other (same seed, same
   poses, bit for bit);
3. a per-kernel profile of one frame (direct launches, wp.timing_begin/end) at 300 and 1000 particles.

    python scripts/gpu_check.py --out OUTDIR [--device cuda:0]

Writes OUTDIR/gpu_check.json and exits 1 when a check fails."""
import argparse
import json
import os
import sys

import numpy as np
import warp as wp

from trackerd.bench.pso import bench_observations, bench_pose, bench_rig
from trackerd.model.body import DOF_LOWER, DOF_UPPER, NDOF, BodyDims
from trackerd.track.config import TrackerConfig, paper_config
from trackerd.track.engine import SwarmEngine

ap = argparse.ArgumentParser()
ap.add_argument("--out", default=".")
ap.add_argument("--device", default="cuda:0")
a = ap.parse_args()
wp.init()
res = {"device": wp.get_device(a.device).name}
body = BodyDims()
rng = np.random.default_rng(0)
cams = bench_rig(4, 480, 270)
pose = bench_pose(body)
sils, dists = bench_observations(cams, body, pose)
ok = True

for name, cfg in (("paper", paper_config(256, 1)),
                  ("defaults", TrackerConfig.from_dict({"particles": 256, "iterations": 1,
                                                        "advanced": {"appearance": 0.0}}))):
    states = np.clip(pose + rng.normal(0, 0.3, (256, NDOF)), DOF_LOWER, DOF_UPPER)
    out = []
    for dev in ("cpu", a.device):
        eng = SwarmEngine(cams, body, cfg, device=dev, use_graph=False)
        eng.set_observations(sils, dists)
        out.append(eng.evaluate_states(states))
    dfit = np.abs(out[0][0] - out[1][0])
    dcount = np.abs(out[0][2].astype(np.int64) - out[1][2].astype(np.int64))   # (particles, cameras, terms)
    differs = (dcount != 0).any(axis=-1)                                        # (particles, cameras)
    same = ~differs.any(axis=-1)                                                # particles with equal counts
    r = {"max_abs_fitness_diff": float(dfit.max()),
         "max_abs_fitness_diff_equal_counts": float(dfit[same].max()) if same.any() else 0.0,
         "count_mismatches": int(differs.sum()), "max_count_diff_px": int(dcount.max()),
         "pairs": int(differs.size)}
    res[f"cuda_vs_cpu_{name}"] = r
    # A pixel centre on a trapezoid's edge can fall either side with the GPU's fused multiply-adds:
    # allowed are a few such pixels in at most 1 % of the (particle, camera) pairs, each moving that
    # particle's fitness by about one pixel over the silhouette's area; where every count agrees the
    # fitness must agree to 1e-5.
    ok &= (r["max_abs_fitness_diff_equal_counts"] < 1e-5 and r["max_count_diff_px"] <= 2
           and r["count_mismatches"] <= 0.01 * r["pairs"] and r["max_abs_fitness_diff"] < 1e-3)
    print(f"CUDA vs CPU ({name} fitness):", r)

runs = {}
for label, g in (("graph_a", True), ("graph_b", True), ("direct", False)):
    eng = SwarmEngine(cams, body, paper_config(300, 10), device=a.device, seed=3, use_graph=g)
    eng.set_observations(sils, dists)
    eng.set_center(pose + 0.02)
    runs[label] = [eng.run_frame() for _ in range(3)]
for x, y in (("graph_a", "graph_b"), ("graph_a", "direct")):
    same = all(np.array_equal(p.state, q.state) for p, q in zip(runs[x], runs[y]))
    res[f"{x}_equals_{y}"] = bool(same)
    ok &= same
    print(f"{x} == {y}:", same)

for P in (300, 1000):
    eng = SwarmEngine(cams, body, paper_config(P, 10), device=a.device, use_graph=False)
    eng.set_observations(sils, dists)
    eng.set_center(pose + 0.02)
    eng.run_frame()
    wp.synchronize_device(a.device)
    wp.timing_begin()
    eng.run_frame()
    agg = {}
    for t in wp.timing_end():
        ms, n = agg.get(t.name, (0.0, 0))
        agg[t.name] = (ms + t.elapsed, n + 1)
    rows = sorted(agg.items(), key=lambda kv: -kv[1][0])
    res[f"profile_{P}"] = {k: {"ms": v[0], "count": v[1]} for k, v in rows}
    print(f"profile, 4 cameras 480x270, {P} particles x 10 iterations: "
          f"{sum(v[0] for _, v in rows):.3f} ms of kernel time")
    for k, v in rows[:8]:
        print(f"  {v[0]:8.3f} ms  x{v[1]:3d}  {k}")

os.makedirs(a.out, exist_ok=True)
with open(os.path.join(a.out, "gpu_check.json"), "w") as f:
    json.dump(res, f, indent=1)
print("all checks passed" if ok else "A CHECK FAILED")
sys.exit(0 if ok else 1)
