"""A tiny synthetic recording and swarm shared by the daemon-level tests (service, reliability, security)."""
from pathlib import Path

BVH = Path(__file__).resolve().parent.parent / "trackerd" / "data" / "cmu_131_01.bvh"


def tiny_tracker(seed: int) -> dict:
    """A swarm small enough that a CPU daemon test runs in seconds."""
    return {"particles": 16, "iterations": 2, "seed": seed,
            "advanced": {"init_particles": 24, "init_iterations": 2, "init_rounds": 1, "init_headings": 1}}


def tiny_recording(folder: Path, frames: int, cameras: int = 3, size=(120, 68)) -> Path:
    """A synthetic 25 fps recording with plates and ground truth, rendered into ``folder``."""
    from trackerd.sim.synth import synthesize

    synthesize(BVH, folder, cameras=cameras, size=size, fps=25.0, frames=frames, noise=1.0)
    return folder


def pipeline_doc(recording: Path, tmp: Path, tracker: dict, size, **over) -> dict:
    """A daemon configuration replaying ``recording`` losslessly as fast as possible on the CPU, with
    the pose file and timing log in ``tmp``; each keyword replaces a section (a dict is merged into it)."""
    doc = {
        "recording": str(recording),
        "sources": {"pacing": "max"},
        "ring_buffer": {"policy": "lossless", "capacity": 4},
        "devices": {"use": ["cpu"]},
        "tracker": dict(tracker),
        "body": {"preset": "recording"},
        "processing": {"tracking_size": list(size), "workers": 2},
        "publisher": {"endpoint": "tcp://127.0.0.1:*", "poses_jsonl": str(tmp / "poses.jsonl")},
        "timing": {"log": str(tmp / "timing.jsonl")},
    }
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(doc.get(k), dict):
            doc[k] = {**doc[k], **v}
        else:
            doc[k] = v
    return doc


def read_jsonl(path: Path) -> list[dict]:
    import json
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def env_for_subprocess(**extra) -> dict:
    """The test process's environment without systemd's notify/watchdog variables, unbuffered, with
    the trackerd under test first on the import path (a script run from scripts/ finds it)."""
    import os

    import trackerd
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    env["PYTHONUNBUFFERED"] = "1"
    root = str(Path(trackerd.__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.update(extra)
    return env


def tracker_config(base: dict | None = None, **over):
    """A TrackerConfig from flat keyword settings: a field of TrackerConfig goes to the top level,
    any other to ``advanced`` (a test convenience; configuration files spell ``advanced`` out)."""
    from trackerd import schema
    from trackerd.track.config import TrackerConfig

    top = set(schema.known_keys(TrackerConfig))
    doc: dict = {"advanced": {}}
    for k, v in {**(base or {}), **over}.items():
        if k == "advanced":
            doc["advanced"].update(v)
        elif k in top:
            doc[k] = v
        else:
            doc["advanced"][k] = v
    return TrackerConfig.from_dict(doc, source="test")


class FakeClock:
    """A monotonic clock the test moves by hand (``clock.t += dt``)."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t
