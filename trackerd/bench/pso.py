"""PSO benchmark: the paper's Table I grid (1, 2, 4 cameras x 100, 300, 1000 particles x 10 iterations
at 480x270), CPU and GPU on the same observation data, plus particle and resolution sweeps.

The observation maps are rendered from a reference pose with the numpy rasteriser (the person covers
a realistic part of each image); the swarm re-diversifies around a slightly perturbed pose every frame,
so every frame does the full work of a tracking frame. Time per frame is host wall-clock around
``set_observations`` + ``run_frame`` (which ends in a stream synchronisation): the upload of the maps,
the whole captured PSO graph and the read-back of the best pose, i.e. what the tracker pays per frame.
"""
from __future__ import annotations

import json
import platform
import statistics
import time
from dataclasses import asdict, dataclass

import numpy as np

from trackerd.model.body import NDOF, BodyDims, neutral_pose
from trackerd.model.camera import Camera
from trackerd.track.config import TrackerConfig, paper_config
from trackerd.track.budget import synthetic_observations
from trackerd.track.engine import Sampling, SwarmEngine
from trackerd.track.geometry import chromaticity

CONFIGS = ("paper", "defaults")   # the paper's tracker; the shipped one (every default term)
SHIRT_BGR = (60, 90, 200)          # the colour the benchmark's person wears (appearance term)

PAPER_TABLE1 = {  # particles -> (GPU ms, CPU ms, speed-up); 4 cameras, 480x270, 10 iterations
    100: (45.4, 169.5, 3.7), 300: (61.7, 439.8, 7.1), 1000: (110.8, 1378.1, 12.4)}


def bench_rig(ncam: int, width: int, height: int) -> list[Camera]:
    cams = []
    for i in range(ncam):
        a = 2 * np.pi * i / max(ncam, 1) + 0.3
        cams.append(Camera.looking_at(f"cam{i + 1}", [4.0 * np.cos(a), 4.0 * np.sin(a), 2.2], [0, 0, 1.0],
                                      width, height, 60.0, dist=[-0.03, 0.01, 0.0, 0.0, 0.0]))
    return cams


def bench_observations(cams: list[Camera], body: BodyDims, pose: np.ndarray, dmax: float = 30.0):
    """The pose's own silhouettes and edge distance maps (trackerd.track.budget.synthetic_observations)."""
    return synthetic_observations(cams, body, pose, dmax)


def bench_pose(body: BodyDims) -> np.ndarray:
    s = neutral_pose(body, 0.1, -0.1, 0.5)
    s[10], s[13], s[15], s[18], s[21], s[25] = 0.6, 0.8, 0.4, 0.4, 0.6, 0.2
    return s


@dataclass
class BenchResult:
    device: str
    cameras: int
    particles: int
    iterations: int
    width: int
    height: int
    frames: int
    mean_ms: float
    sd_ms: float
    p50_ms: float
    max_ms: float
    graph: bool
    covered_px: float       # mean model pixels per (particle, camera) at the final iteration
    config: str = "paper"   # CONFIGS


def run_one(device: str, ncam: int, particles: int, iterations: int, width: int, height: int,
            frames: int, warmup: int = 3, use_graph: bool = True, block_dim: int | None = None,
            seed: int = 0, config: str = "paper") -> BenchResult:
    """Time one configuration: ``config`` "paper" (paper_config: the swarm the paper times) or
    "defaults" (the shipped tracker with every default term, its own spreads; the person's colour
    images and cone colours in place, so the appearance term does its full work)."""
    body = BodyDims()
    cams = bench_rig(ncam, width, height)
    pose = bench_pose(body)
    sils, dists = bench_observations(cams, body, pose)
    images = None
    if config == "paper":
        sig = np.full(NDOF, 0.05)
        eng = SwarmEngine(cams, body, paper_config(particles, iterations), device=device, seed=seed,
                          sampling=Sampling(sig, 0.25 * sig, sig, np.zeros(NDOF)), use_graph=use_graph,
                          block_dim=block_dim)
    elif config == "defaults":
        cfg = TrackerConfig(particles=particles, iterations=iterations, seed=seed)
        eng = SwarmEngine(cams, body, cfg, device=device, use_graph=use_graph, block_dim=block_dim)
        images = np.zeros(sils.shape + (3,), np.uint8)
        images[sils > 0] = SHIRT_BGR
        colour = chromaticity(np.array(SHIRT_BGR, np.uint8))
        eng.set_appearance(np.tile(colour, (11, 1)), np.ones(11, bool))
    else:
        raise ValueError(f"config: one of {', '.join(CONFIGS)} (got {config!r})")
    start = pose + 0.02
    times = []
    for i in range(warmup + frames):
        eng.set_center(start)   # fixed work per frame: the same search around the same start
        t0 = time.perf_counter()
        eng.set_observations(sils, dists, images=images)
        eng.run_frame()
        dt = (time.perf_counter() - t0) * 1000.0
        if i >= warmup:
            times.append(dt)
    counts = eng.counts.numpy()
    return BenchResult(device=str(eng.device), cameras=ncam, particles=particles, iterations=iterations,
                       width=width, height=height, frames=frames, mean_ms=statistics.fmean(times),
                       sd_ms=statistics.pstdev(times), p50_ms=statistics.median(times), max_ms=max(times),
                       graph=eng.graph is not None, covered_px=float(counts[..., 0].mean()), config=config)


def environment() -> dict:
    import warp as wp
    env = {"warp": wp.__version__, "python": platform.python_version(), "cpu": platform.processor() or platform.machine()}
    try:
        import subprocess
        out = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=10)
        if out.returncode == 0:
            env["gpu"] = out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    env["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return env


def fmt(r: BenchResult | None) -> str:
    return "-" if r is None else f"{r.mean_ms:.2f} ± {r.sd_ms:.2f}"


def table1(results: list[BenchResult], cpu: str, gpu: str | None) -> str:
    lines = ["| cameras | particles | CPU ms/frame | GPU ms/frame | speed-up | paper GPU | paper CPU | paper speed-up |",
             "|---|---|---|---|---|---|---|---|"]
    for ncam in sorted({r.cameras for r in results}):
        for p in sorted({r.particles for r in results}):
            c = next((r for r in results if r.device == cpu and r.cameras == ncam and r.particles == p
                      and r.width == 480), None)
            g = next((r for r in results if gpu and r.device == gpu and r.cameras == ncam and r.particles == p
                      and r.width == 480), None) if gpu else None
            sp = f"{c.mean_ms / g.mean_ms:.1f}" if c and g else "-"
            paper = PAPER_TABLE1.get(p) if ncam == 4 else None
            lines.append(f"| {ncam} | {p} | {fmt(c)} | {fmt(g)} | {sp} | "
                         + (" | ".join(f"{v}" for v in paper) if paper else "- | - | -") + " |")
    return "\n".join(lines)


def sweep_table(results: list[BenchResult], key: str) -> str:
    lines = ["| device | cameras | particles | size | ms/frame (mean ± sd) | p50 | max | frames |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r.device} | {r.cameras} | {r.particles} | {r.width}x{r.height} | {fmt(r)} | "
                     f"{r.p50_ms:.2f} | {r.max_ms:.2f} | {r.frames} |")
    return "\n".join(lines)


def main_bench(devices: list[str], frames: int, cpu_frames: int, cameras=(1, 2, 4), particles=(100, 300, 1000),
               iterations: int = 10, sweep_particles=(), sweep_sizes=(), out_json: str | None = None,
               log=print, configs=("paper",)) -> dict:
    results: list[BenchResult] = []
    shipped: list[BenchResult] = []     # the shipped tracker's defaults (configs "defaults")
    cpu = next((d for d in devices if d == "cpu"), None)
    gpus = [d for d in devices if d != "cpu"]
    for dev in devices:
        n = cpu_frames if dev == "cpu" else frames
        for ncam in cameras:
            for p in particles:
                r = run_one(dev, ncam, p, iterations, 480, 270, n)
                log(f"{r.device:8s} cams={ncam} particles={p:5d} {fmt(r)} ms (p50 {r.p50_ms:.2f}, max {r.max_ms:.2f})")
                results.append(r)
        if "defaults" in configs:
            for p in particles:
                r = run_one(dev, 4, p, iterations, 480, 270, n, config="defaults")
                log(f"{r.device:8s} defaults cams=4 particles={p:5d} {fmt(r)} ms")
                shipped.append(r)
    sweeps = []
    for dev in gpus:
        for p in sweep_particles:
            r = run_one(dev, 4, p, iterations, 480, 270, frames)
            log(f"{r.device:8s} sweep particles={p:6d} {fmt(r)} ms")
            sweeps.append(r)
        for (w, h) in sweep_sizes:
            for p in (300, 1000):
                r = run_one(dev, 4, p, iterations, w, h, frames)
                log(f"{r.device:8s} sweep size={w}x{h} particles={p} {fmt(r)} ms")
                sweeps.append(r)
    cpu_name = None
    gpu_name = None
    if cpu:
        cpu_name = next(r.device for r in results if r.device.startswith("cpu"))
    if gpus:
        gpu_name = next((r.device for r in results if not r.device.startswith("cpu")), None)
    doc = {"environment": environment(), "iterations": iterations,
           "results": [asdict(r) for r in results], "sweeps": [asdict(r) for r in sweeps],
           "defaults": [asdict(r) for r in shipped],
           "cpu_path": "Warp CPU device (LLVM-compiled kernels, one core per launch), whole frame as a Warp CPU graph"}
    md = ["## Table I (4/2/1 cameras, 480x270, %d iterations)" % iterations, "",
          table1(results, cpu_name, gpu_name)]
    if sweeps:
        md += ["", "## Sweeps (4 cameras)", "", sweep_table(sweeps, "sweep")]
    if shipped:
        md += ["", "## The shipped defaults (4 cameras, 480x270; every default term)", "", sweep_table(shipped, "defaults")]
    doc["markdown"] = "\n".join(md)
    if out_json:
        with open(out_json, "w") as f:
            json.dump(doc, f, indent=1)
    return doc
