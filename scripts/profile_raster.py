#!/usr/bin/env python3
"""One PSO frame with direct launches (no graph), for Nsight Compute:

    ncu --kernel-name regex:rasterize_fitness --launch-skip 10 --launch-count 1 \\
        --section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats \\
        python3 scripts/profile_raster.py --particles 10000

4 cameras at 480x270, the benchmark's observations (trackerd.bench.pso), 10 iterations per frame."""
import argparse

import warp as wp

from trackerd.bench.pso import bench_observations, bench_pose, bench_rig
from trackerd.model.body import BodyDims
from trackerd.track.engine import SwarmEngine

ap = argparse.ArgumentParser()
ap.add_argument("--particles", type=int, default=10000)
ap.add_argument("--cameras", type=int, default=4)
ap.add_argument("--frames", type=int, default=2)
ap.add_argument("--device", default="cuda:0")
ap.add_argument("--block-dim", type=int, default=None)
ap.add_argument("--cams-per-block", type=int, default=None)
a = ap.parse_args()
wp.init()
body = BodyDims()
cams = bench_rig(a.cameras, 480, 270)
pose = bench_pose(body)
sils, dists = bench_observations(cams, body, pose)
eng = SwarmEngine(cams, body, a.particles, 10, device=a.device, use_graph=False, block_dim=a.block_dim,
                  cams_per_block=a.cams_per_block)
eng.set_observations(sils, dists)
for _ in range(a.frames):
    eng.set_center(pose + 0.02)
    eng.run_frame()
wp.synchronize_device(a.device)
print("done")
