"""A tiny synthetic recording and swarm shared by the daemon-level tests (service, reliability, security)."""
from pathlib import Path

BVH = Path(__file__).resolve().parent.parent / "trackerd" / "data" / "cmu_131_01.bvh"


def tiny_tracker(seed: int) -> dict:
    """A swarm small enough that a CPU daemon test runs in seconds."""
    return {"particles": 16, "iterations": 2, "init_particles": 24, "init_iterations": 2,
            "init_rounds": 1, "init_headings": 1, "seed": seed}


def tiny_recording(folder: Path, frames: int, cameras: int = 3, size=(120, 68)) -> Path:
    """A synthetic 25 fps recording with plates and ground truth, rendered into ``folder``."""
    from trackerd.synth import synthesize

    synthesize(BVH, folder, cameras=cameras, size=size, fps=25.0, frames=frames, noise=1.0)
    return folder
