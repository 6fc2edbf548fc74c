"""Plain dataclasses handed from one pipeline stage to the next (data flows one way):

sources -> Frame -> (acquisition) FrameSet -> ring buffer -> (processing) ObservationSet
        -> (tracker) PoseEstimate -> publishing / viewer / pose files
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Frame:
    """One image from one camera."""

    camera: int                 # index into the rig's camera list
    index: int                  # the source's frame index (from 0)
    t_capture: float            # capture time, seconds (wall clock, CLOCK_REALTIME; replay: epoch + PTS)
    image: np.ndarray | None    # HxWx3 uint8 BGR; None when the camera delivered nothing
    t_received: float = 0.0     # time.monotonic() when the acquisition thread had it


@dataclass
class FrameSet:
    """Synchronised frames of all cameras for one instant. ``images[c]`` is None for a missing camera."""

    seq: int                            # sequence number given by the acquisition manager
    index: int                          # frame index (the recording's for files)
    images: list[np.ndarray | None]
    t_capture: list[float]              # per camera; NaN where missing
    valid: list[bool]                   # which cameras contributed
    source: str = "live"                # "live" or "replay": replay is never passed off as live
    t_assembled: float = 0.0            # monotonic
    timings: dict[str, float] = field(default_factory=dict)   # stage -> ms, filled along the way

    @property
    def skew_ms(self) -> float:
        """Inter-camera skew: spread of the valid capture times, in ms."""
        ts = [t for t, v in zip(self.t_capture, self.valid) if v]
        return 0.0 if len(ts) < 2 else (max(ts) - min(ts)) * 1000.0


@dataclass
class Observation:
    """What one camera shows, at tracking resolution: the inputs of the fitness function."""

    silhouette: np.ndarray      # HxW uint8, 1 = foreground
    edges: np.ndarray           # HxW uint8, 1 = silhouette edge pixel
    distance: np.ndarray        # HxW float32 in [0, 1]: distance to the nearest edge / max distance
    valid: bool = True          # False: the camera is missing or unusable for this frame
    image: np.ndarray | None = None  # HxWx3 uint8 BGR frame at tracking resolution (the tracker's
                                     # appearance term; None where not kept)

    @property
    def shape(self) -> tuple[int, int]:
        return self.silhouette.shape[:2]


@dataclass
class ObservationSet:
    seq: int
    index: int
    observations: list[Observation]
    frameset: FrameSet | None = None
    maps: object | None = None          # the device path's maps on the evaluation device
                                        # (trackerd.imaging.device.DeviceMaps); None on the host path


@dataclass
class PoseEstimate:
    """The tracker's output for one frame set (the record the daemon publishes and poses.jsonl holds)."""

    frame: int
    state: np.ndarray                   # (26,) DOF values, see trackerd.model.body.DOF_NAMES
    joints: np.ndarray                  # (16, 3) metres, world frame, trackerd.model.body.JOINTS order
    fitness: float                      # mean over valid cameras of 1 - f1^w1 f2^w2 (0 best)
    camera_fitness: list[float]         # per camera (NaN where missing)
    camera_overlap: list[float]         # per camera IoU of projected model and silhouette
    tracking_state: str                 # "initializing" | "tracking" | "lost"
    body: str = ""                      # body preset name
    iterations: int = 0
    particles: int = 0
    gbest_history: list[float] = field(default_factory=list)   # gbest fitness after each PSO iteration
    timings: dict[str, float] = field(default_factory=dict)
    body_dims: dict[str, float] | None = None   # the body's dimensions (m) on a frame that set a new one

    def to_record(self) -> dict:
        from trackerd.model.body import JOINTS
        return {
            "frame": int(self.frame),
            "joints": {n: [round(float(v), 6) for v in self.joints[i]] for i, n in enumerate(JOINTS)},
            "state": [round(float(v), 6) for v in self.state],
            "fitness": float(self.fitness),
            "camera_fitness": [None if not np.isfinite(v) else float(v) for v in self.camera_fitness],
            "camera_overlap": [None if not np.isfinite(v) else float(v) for v in self.camera_overlap],
            "tracking_state": self.tracking_state,
            "body": self.body,
            "iterations": self.iterations,
            "particles": self.particles,
            "timings": {k: round(float(v), 3) for k, v in self.timings.items()},
            **({"body_dims": {k: round(float(v), 5) for k, v in self.body_dims.items()}}
               if self.body_dims is not None else {}),
        }
