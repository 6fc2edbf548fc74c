"""The PSO budget a device can afford (``tracker.budget: auto``): the largest particles x iterations
of :data:`LADDER` whose measured frame time stays within a share of the frame period.

The daemon calls :func:`choose_budget` once at start-up on each CUDA device, before the graphs of
the real tracker are captured. Each rung is timed on synthetic observations of the neutral pose
(the kernels' cost does not depend on what the silhouettes show): a few warm-up frames, then the
90th percentile of ``frames`` timed frames. The ladder is climbed until a rung misses the limit. On
the CPU device the configured budget is kept (a CPU cannot afford more than the paper's)."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from trackerd.model.body import BodyDims, neutral_pose
from trackerd.model.camera import Camera
from trackerd.track import geometry
from trackerd.track.config import TrackerConfig

__all__ = ["LADDER", "Budget", "choose_budget", "climb", "synthetic_observations"]

log = logging.getLogger(__name__)

# (particles, iterations), in the order of the evaluations they cost; iterations before particles,
# which is where the accuracy is (docs/accuracy.md, "Error against the PSO budget")
LADDER: tuple[tuple[int, int], ...] = ((300, 10), (300, 15), (300, 20), (500, 20), (1000, 20), (1000, 30),
                                       (2000, 30))


@dataclass
class Budget:
    """The chosen budget, the limit it was chosen against (ms) and each timed rung's p90 (ms)."""

    particles: int
    iterations: int
    limit_ms: float | None
    timed: dict[str, float] = field(default_factory=dict)
    reason: str = ""

    def describe(self) -> str:
        rungs = ", ".join(f"{k} {v:.2f} ms" for k, v in self.timed.items())
        return (f"{self.particles} particles x {self.iterations} iterations ({self.reason}"
                + (f"; limit {self.limit_ms:.1f} ms; p90 {rungs}" if rungs else "") + ")")


def climb(ladder, measure: Callable[[int, int], float], limit_ms: float) -> tuple[tuple[int, int] | None, dict]:
    """The last rung of ``ladder`` (climbed in order) whose ``measure(P, K)`` (ms) is within
    ``limit_ms``, and every measured rung's time; None when the first rung misses already."""
    best, timed = None, {}
    for P, K in ladder:
        ms = float(measure(P, K))
        timed[f"{P}x{K}"] = ms
        if ms > limit_ms:
            break
        best = (P, K)
    return best, timed


def synthetic_observations(cameras: list[Camera], body: BodyDims, pose: np.ndarray, dmax: float = 30.0):
    """Silhouettes (C, H, W) uint8 of ``pose`` drawn as the model's own cones and their edge distance
    maps (C, H, W) float32 in [0, 1] (cut off at ``dmax`` px): inputs whose cost is a real frame's."""
    quads, ok = geometry.project_trapezoids(pose, body, cameras)
    sils, dists = [], []
    for c, cam in enumerate(cameras):
        sil = geometry.model_mask(quads[0, c], ok[0, c], cam.width, cam.height)[0].astype(np.uint8)
        edge = sil - cv2.erode(sil, np.ones((3, 3), np.uint8))
        d = cv2.distanceTransform((1 - edge).astype(np.uint8), cv2.DIST_L2, 3)
        sils.append(sil)
        dists.append(np.clip(d / dmax, 0, 1).astype(np.float32))
    return np.stack(sils), np.stack(dists)


def _measure(cameras, body, cfg: TrackerConfig, device: str, frames: int):
    from trackerd.track.engine import SwarmEngine
    pose = neutral_pose(body, 0.1, -0.1, 0.5)
    sils, dists = synthetic_observations(cameras, body, pose)

    def measure(P: int, K: int) -> float:
        eng = SwarmEngine(cameras, body, cfg.replace(particles=P, iterations=K), device=device)
        eng.set_observations(sils, dists)
        times = []
        for i in range(frames + 3):
            eng.set_center(pose)
            t0 = time.perf_counter()
            eng.run_frame()             # returns the result on the host: the frame is done
            if i >= 3:
                times.append((time.perf_counter() - t0) * 1e3)
        return float(np.percentile(times, 90))
    return measure


def choose_budget(cameras: list[Camera], body: BodyDims, cfg: TrackerConfig, device: str,
                  frame_period_ms: float, *, frames: int = 20, ladder=LADDER, allow_cpu: bool = False) -> Budget:
    """The budget for ``cfg`` on ``device`` (see the module docstring); ``cfg.budget`` "fixed" or a
    CPU device (unless ``allow_cpu``): the configured one."""
    if cfg.budget != "auto":
        return Budget(cfg.particles, cfg.iterations, None, reason="tracker.budget: fixed")
    if not device.startswith("cuda") and not allow_cpu:
        return Budget(cfg.particles, cfg.iterations, None, reason=f"configured; {device} keeps it")
    limit = cfg.advanced.budget_share * frame_period_ms
    best, timed = climb(ladder, _measure(cameras, body, cfg, device, frames), limit)
    if best is None:
        return Budget(cfg.particles, cfg.iterations, limit, timed,
                      reason="configured; no rung of the ladder fits the frame period")
    return Budget(best[0], best[1], limit, timed, reason=f"auto on {device}")
