#!/usr/bin/env python3
"""On a CUDA machine: (1) the CUDA kernels against the CPU kernels on the same inputs (pixel counts
exactly, fitness to 1e-5), (2) graph replay against direct launches, (3) a per-kernel profile of one
frame (direct launches, wp.timing_begin/end). Writes gpu_check.json to --out."""
import argparse
import json
import os
import time

import numpy as np
import warp as wp

from trackerd.bench import bench_observations, bench_pose, bench_rig
from trackerd.body import DOF_LOWER, DOF_UPPER, NDOF, BodyDims
from trackerd.pso import SwarmEngine

ap = argparse.ArgumentParser()
ap.add_argument("--out", default=".")
ap.add_argument("--device", default="cuda:0")
a = ap.parse_args()
wp.init()
res = {}
body = BodyDims()
rng = np.random.default_rng(0)
worst_f, count_mismatch, n_total = 0.0, 0, 0
for trial in range(3):
    cams = bench_rig(4, 480, 270)
    pose = bench_pose(body)
    sils, dists = bench_observations(cams, body, pose)
    states = np.clip(pose + rng.normal(0, 0.15, (256, NDOF)), DOF_LOWER, DOF_UPPER)
    out = []
    for dev in ("cpu", a.device):
        eng = SwarmEngine(cams, body, 256, 1, device=dev, use_graph=False)
        eng.set_observations(sils, dists)
        out.append(eng.evaluate_states(states))
    for o in out[1:]:
        worst_f = max(worst_f, float(np.abs(out[0][0] - o[0]).max()))
        count_mismatch += int((out[0][2] != o[2]).any(axis=-1).sum())
    n_total += out[0][2].shape[0] * out[0][2].shape[1]
res["cuda_vs_cpu"] = {"max_abs_fitness_diff": worst_f, "count_mismatches": count_mismatch, "pairs": n_total}
print("CUDA vs CPU:", res["cuda_vs_cpu"])

cams = bench_rig(4, 480, 270)
pose = bench_pose(body)
sils, dists = bench_observations(cams, body, pose)
fr = []
for g in (True, False):
    eng = SwarmEngine(cams, body, 300, 10, device=a.device, seed=3, use_graph=g)
    eng.set_observations(sils, dists)
    eng.set_center(pose + 0.02)
    fr.append([eng.run_frame() for _ in range(3)])
res["graph_equals_direct"] = bool(all(np.array_equal(x.state, y.state) for x, y in zip(*fr)))
print("graph == direct:", res["graph_equals_direct"])

# per-kernel profile of one frame, 4 cameras, 1000 particles
for P in (300, 1000, 10000):
    eng = SwarmEngine(cams, body, P, 10, device=a.device, use_graph=False)
    eng.set_observations(sils, dists)
    eng.set_center(pose + 0.02)
    eng.run_frame()
    wp.synchronize_device(a.device)
    wp.timing_begin()
    eng.run_frame()
    timings = wp.timing_end()
    agg = {}
    for t in timings:
        agg.setdefault(t.name, [0.0, 0])
        agg[t.name][0] += t.elapsed
        agg[t.name][1] += 1
    total = sum(v[0] for v in agg.values())
    res[f"profile_{P}"] = {k: {"ms": v[0], "count": v[1]} for k, v in sorted(agg.items(), key=lambda kv: -kv[1][0])}
    print(f"profile, 4 cameras, {P} particles, 10 iterations: total {total:.3f} ms of device activity")
    for k, v in sorted(agg.items(), key=lambda kv: -kv[1][0])[:8]:
        print(f"  {v[0]:8.3f} ms  x{v[1]:3d}  {k}")
# block_dim tuning of the rasteriser (median of 20 frames after 3 warm-up)
tune = {}
for bd in (16, 32, 64, 128):
    for P in (300, 1000, 10000):
        eng = SwarmEngine(cams, body, P, 10, device=a.device, block_dim=bd)
        eng.set_observations(sils, dists)
        ts = []
        for i in range(23):
            eng.set_center(pose + 0.02)
            t0 = time.perf_counter()
            eng.run_frame()
            ts.append((time.perf_counter() - t0) * 1e3)
        key = f"bd{bd}_p{P}"
        tune[key] = float(np.median(ts[3:]))
        print(f"block_dim {bd:3d} particles {P:5d}: {tune[key]:.3f} ms/frame (median of 20)")
best = min((16, 32, 64, 128), key=lambda bd: tune[f"bd{bd}_p1000"] + 0.1 * tune[f"bd{bd}_p10000"])
res["best_block_dim"] = best
print("best:", best)
res["block_dim"] = tune
with open(os.path.join(a.out, "gpu_check.json"), "w") as f:
    json.dump(res, f, indent=1)
