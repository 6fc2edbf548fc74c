#!/usr/bin/env python3
"""Same seed, same inputs: are graph replays reproducible, direct launches reproducible, and equal?"""
import numpy as np
import warp as wp
from trackerd.bench.pso import bench_observations, bench_pose, bench_rig
from trackerd.model.body import BodyDims
from trackerd.track.engine import SwarmEngine

wp.init()
body = BodyDims(); cams = bench_rig(4, 480, 270); pose = bench_pose(body)
sils, dists = bench_observations(cams, body, pose)
runs = {}
for name, g in (("graph_a", True), ("graph_b", True), ("direct_a", False), ("direct_b", False)):
    eng = SwarmEngine(cams, body, 300, 10, device="cuda:0", seed=3, use_graph=g)
    eng.set_observations(sils, dists)
    eng.set_center(pose + 0.02)
    runs[name] = [eng.run_frame() for _ in range(3)]
for a, b in (("graph_a", "graph_b"), ("direct_a", "direct_b"), ("graph_a", "direct_a")):
    same = [bool(np.array_equal(x.state, y.state)) for x, y in zip(runs[a], runs[b])]
    diff = [float(np.abs(x.state - y.state).max()) for x, y in zip(runs[a], runs[b])]
    print(a, b, "equal per frame:", same, "max |diff|:", diff,
          "fitness:", [round(x.fitness, 6) for x in runs[a]], [round(y.fitness, 6) for y in runs[b]])
