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

from trackerd.bench.pso import bench_observations, bench_pose, bench_rig
from trackerd.model.body import DOF_LOWER, DOF_UPPER, NDOF, BodyDims
from trackerd.track.engine import PSOParams, SwarmEngine

ap = argparse.ArgumentParser()
ap.add_argument("--out", default=".")
ap.add_argument("--device", default="cuda:0")
ap.add_argument("--quick", action="store_true",
                help="only the CUDA-vs-CPU check and one tuning pass (for a variant such as TRACKERD_FAST_MATH=1)")
a = ap.parse_args()
wp.init()
res = {"fast_math": os.environ.get("TRACKERD_FAST_MATH") == "1"}
body = BodyDims()
rng = np.random.default_rng(0)
n_total = 0
VARIANTS_CPB = (1, 2, 4)
per_variant = {}
for trial in range(3):
    cams = bench_rig(4, 480, 270)
    pose = bench_pose(body)
    sils, dists = bench_observations(cams, body, pose)
    states = np.clip(pose + rng.normal(0, 0.15, (256, NDOF)), DOF_LOWER, DOF_UPPER)
    out = []
    for dev, cpb in (("cpu", 1),) + tuple((a.device, c) for c in VARIANTS_CPB):
        eng = SwarmEngine(cams, body, 256, 1, device=dev, use_graph=False, cams_per_block=cpb)
        eng.set_observations(sils, dists)
        out.append(eng.evaluate_states(states))
    for cpb, o in zip(VARIANTS_CPB, out[1:]):
        r = per_variant.setdefault(cpb, [0.0, 0])
        r[0] = max(r[0], float(np.abs(out[0][0] - o[0]).max()))
        r[1] += int((out[0][2] != o[2]).any(axis=-1).sum())
    n_total += out[0][2].shape[0] * out[0][2].shape[1]
worst_f, count_mismatch = per_variant[1]
res["cuda_vs_cpu"] = {"max_abs_fitness_diff": worst_f, "count_mismatches": count_mismatch, "pairs": n_total}
res["cuda_vs_cpu_per_cams_per_block"] = {str(k): {"max_abs_fitness_diff": v[0], "count_mismatches": v[1]}
                                         for k, v in per_variant.items()}
print("CUDA vs CPU:", res["cuda_vs_cpu"])
for k, v in per_variant.items():
    print(f"  cams_per_block {k}: max |dfitness| {v[0]:.2e}, pairs with a count mismatch {v[1]} of {n_total}")

# the inner-edge term (tracker option inner_edges) on CUDA against the CPU device
states = np.clip(bench_pose(body) + rng.normal(0, 0.6, (256, NDOF)), DOF_LOWER, DOF_UPPER)
inner = []
for dev in ("cpu", a.device):
    eng = SwarmEngine(cams, body, 256, 1, PSOParams(inner_edges=8), device=dev, use_graph=False)
    eng.set_observations(sils, dists)
    inner.append(eng.evaluate_states(states))
res["inner_edges_cuda_vs_cpu"] = {"max_abs_fitness_diff": float(np.abs(inner[0][0] - inner[1][0]).max()),
                                  "count_mismatches": int((inner[0][2] != inner[1][2]).any(axis=-1).sum()),
                                  "pairs": int(inner[0][2].shape[0] * inner[0][2].shape[1])}
print("inner edges, CUDA vs CPU:", res["inner_edges_cuda_vs_cpu"])

cams = bench_rig(4, 480, 270)
pose = bench_pose(body)
sils, dists = bench_observations(cams, body, pose)
fr = []
if a.quick:
    PROFILE_SIZES = ()
else:
    PROFILE_SIZES = (300, 1000, 10000)
for g in ((True, False) if not a.quick else ()):
    eng = SwarmEngine(cams, body, 300, 10, device=a.device, seed=3, use_graph=g)
    eng.set_observations(sils, dists)
    eng.set_center(pose + 0.02)
    fr.append([eng.run_frame() for _ in range(3)])
if fr:
    res["graph_equals_direct"] = bool(all(np.array_equal(x.state, y.state) for x, y in zip(*fr)))
    print("graph == direct:", res["graph_equals_direct"])

# per-kernel profile of one frame, 4 cameras, 1000 particles
for P in PROFILE_SIZES:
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
# rasteriser tuning: threads per (particle, camera) x cameras per block (median of 20 frames
# after 3 warm-up; two passes over the grid, so the spread between passes shows the noise)
tune = {}
grid = [(32, 1), (16, 1), (64, 1), (32, 2), (32, 4), (16, 2)]
if os.environ.get("TUNE_GRID"):      # e.g. TUNE_GRID=32x1,32x2 (threads per (p, c) x cameras per block)
    grid = [tuple(int(v) for v in g.split("x")) for g in os.environ["TUNE_GRID"].split(",")]
for rep in range(1 if a.quick else 2):
    for bd, cpb in grid:
        for P in (300, 1000, 10000):
            eng = SwarmEngine(cams, body, P, 10, device=a.device, block_dim=bd, cams_per_block=cpb)
            eng.set_observations(sils, dists)
            ts = []
            for i in range(23):
                eng.set_center(pose + 0.02)
                t0 = time.perf_counter()
                eng.run_frame()
                ts.append((time.perf_counter() - t0) * 1e3)
            key = f"bd{bd}_cpb{cpb}_p{P}"
            tune.setdefault(key, []).append(float(np.median(ts[3:])))
            print(f"pass {rep} block_dim {bd:3d} cams/block {cpb} particles {P:5d}: "
                  f"{tune[key][-1]:.3f} ms/frame (median of 20)")
score = lambda v: min(tune[f"bd{v[0]}_cpb{v[1]}_p1000"]) + 0.1 * min(tune[f"bd{v[0]}_cpb{v[1]}_p10000"])
best = min(grid, key=score)
res["best_block_dim"] = best[0]
res["best_cams_per_block"] = best[1]
print("best: block_dim %d, cams_per_block %d" % best)
print("| threads/(p,c) | cams/block | 300 p (ms) | 1000 p (ms) | 10000 p (ms) |")
print("|---|---|---|---|---|")
for bd, cpb in grid:
    cells = " | ".join("/".join(f"{t:.2f}" for t in tune[f"bd{bd}_cpb{cpb}_p{P}"]) for P in (300, 1000, 10000))
    print(f"| {bd} | {cpb} | {cells} |")
res["tuning"] = tune
with open(os.path.join(a.out, "gpu_check.json"), "w") as f:
    json.dump(res, f, indent=1)
