"""The golden track: the shipped tracker's poses on a small synthetic recording, fixed seeds, CPU device.

``python tests/golden.py`` writes tests/data/golden_track.json; tests/test_golden.py re-tracks and
compares. Regenerate the file only in a change that means to change the tracks (and say so in the
commit message): a refactoring must leave them equal.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
GOLDEN = HERE / "data" / "golden_track.json"
BVH = HERE.parent / "trackerd" / "data" / "cmu_131_01.bvh"
FRAMES = 8
# the shipped defaults but a smaller swarm, and the paper's flat schedule beside them
RUNS = {
    "defaults": {"particles": 48, "iterations": 4, "seed": 3,
                 "advanced": {"init_particles": 48, "init_iterations": 3, "init_rounds": 1, "init_headings": 2}},
    "flat": {"particles": 48, "iterations": 4, "seed": 5, "schedule": "flat",
             "advanced": {"init_particles": 48, "init_iterations": 3, "init_rounds": 1, "init_headings": 2}},
}


def recording(folder: Path) -> Path:
    from trackerd.sim.synth import synthesize

    synthesize(BVH, folder, cameras=3, size=(128, 72), fps=25.0, frames=FRAMES, noise=1.0)
    return folder


def track(rec: Path, out: Path, tracker: dict) -> list[list[float]]:
    from trackerd.track.offline import track_recording
    from trackerd.track.config import TrackerConfig

    track_recording(rec, out, TrackerConfig.from_dict(tracker), device="cpu")
    return [json.loads(line)["state"] for line in out.read_text().splitlines()]


def main() -> int:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        rec = recording(Path(tmp) / "rec")
        states = {name: track(rec, Path(tmp) / f"{name}.jsonl", cfg) for name, cfg in RUNS.items()}
    GOLDEN.write_text(json.dumps(states, indent=0) + "\n")
    print(f"wrote {GOLDEN}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
