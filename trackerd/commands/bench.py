"""``trackerd bench``: the paper's Table I grid on CPU and GPU, particle/resolution sweeps, and the shipped
defaults beside them (``--defaults``)."""
from __future__ import annotations

import argparse

from trackerd.bench.pso import main_bench


def _size(s: str):
    w, h = s.lower().split("x")
    return int(w), int(h)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--devices", default="cpu,cuda:0", help="comma-separated Warp devices (default cpu,cuda:0; "
                   "unavailable ones are skipped with a message)")
    p.add_argument("--frames", type=int, default=100, help="timed frames per GPU configuration (default 100)")
    p.add_argument("--cpu-frames", type=int, default=100, help="timed frames per CPU configuration (default 100)")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--cameras", default="1,2,4")
    p.add_argument("--particles", default="100,300,1000")
    p.add_argument("--sweep-particles", default="100,300,1000,2000,5000,10000",
                   help="GPU particle sweep at 4 cameras 480x270 ('' for none)")
    p.add_argument("--sweep-sizes", default="480x270,960x540,1920x1080", help="GPU resolution sweep ('' for none)")
    p.add_argument("--defaults", action="store_true",
                   help="also time the shipped tracker (every default term) at 4 cameras beside the paper's swarm")
    p.add_argument("--json", default="bench.json", help="write all results here (default bench.json)")


def run(args) -> int:
    import warp as wp
    wp.init()
    devices = []
    for d in [s.strip() for s in args.devices.split(",") if s.strip()]:
        if d != "cpu" and not wp.is_cuda_available():
            print(f"bench: skipping {d}: no CUDA device on this machine")
            continue
        devices.append(d)
    ints = lambda s: [int(v) for v in s.split(",") if v.strip()]
    doc = main_bench(devices, args.frames, args.cpu_frames, cameras=ints(args.cameras),
                     particles=ints(args.particles), iterations=args.iterations,
                     sweep_particles=ints(args.sweep_particles),
                     sweep_sizes=[_size(s) for s in args.sweep_sizes.split(",") if s.strip()],
                     out_json=args.json, configs=("paper", "defaults") if args.defaults else ("paper",))
    print()
    print(doc["environment"])
    print(doc["markdown"])
    return 0
