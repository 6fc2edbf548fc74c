"""``trackerd bench --pipeline``: the whole daemon path on a synthetic (or given) recording, decode ->
processing -> PSO -> publish, with the per-stage split.

Two parts, both on the same recording and tracker configuration:

1. **Stages alone** (each synchronised, one frame set at a time, medians and p99 after a warm-up):
   decode (every frame set of the recording; the recording's readers, cameras in turn: per frame
   set the sum over cameras), then on the first ``stage_sets`` frame sets: processing
   on the host (ProcessingPool, its threads) and on the device (DeviceProcessor, waited for), and
   the tracker's frame (Tracker.step while tracking, from the recording's first ground-truth pose)
   fed host maps or the device maps (the device path's frame: no host round trip, no host numpy).
2. **The daemon** (trackerd.daemon.pipeline, ``replay --speed max --lossless``): per processing path
   its throughput (frame sets per second after the warm-up), capture-to-publish latency (p50, p99,
   max after the warm-up; the first set's, which includes the automatic start) and the mean of
   every stage span of the timing log.
"""
from __future__ import annotations

import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

BVH = Path(__file__).resolve().parent.parent / "data" / "cmu_131_01.bvh"
PATHS = ("host", "device")


def _stats(ms: list[float]) -> dict:
    if not ms:
        return {"n": 0, "p50": None, "p99": None, "mean": None, "max": None}
    a = np.asarray(ms, dtype=np.float64)
    return {"n": int(a.size), "p50": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "mean": float(a.mean()), "max": float(a.max())}


def make_recording(folder: Path, cameras: int, size: tuple[int, int], frames: int, fps: float = 25.0) -> Path:
    """A synthetic recording (textured room, cast shadows, noise; MP4) of the CMU clip."""
    from trackerd.sim.synth import synthesize

    synthesize(BVH, folder, cameras=cameras, size=size, fps=fps, frames=frames, noise=2.0)
    return folder


def _decode(rec, keep: int) -> tuple[list[float], list[list[np.ndarray]]]:
    """ms per frame set (the recording's readers, cameras in turn) and the first ``keep`` frame sets."""
    times, sets = [], []
    it = rec.iter_frames()
    while True:
        t0 = time.perf_counter()
        frames = next(it, None)
        if frames is None:
            return times, sets
        times.append((time.perf_counter() - t0) * 1e3)
        if len(sets) < keep:
            sets.append(frames)


def _frameset(k: int, images) -> "FrameSet":
    from trackerd.records import FrameSet

    return FrameSet(seq=k, index=k, images=list(images), t_capture=[time.time()] * len(images),
                    valid=[True] * len(images))


def stage_times(rec, device: str, tracking_size, tracker_cfg, n_sets: int, warmup: int,
                paths=PATHS, workers: int | None = None) -> dict:
    """Part 1 (see the module docstring): {stage: stats} in ms per frame set."""
    from trackerd.daemon.rig import processing_workers
    from trackerd.imaging.config import ProcessingConfig
    from trackerd.imaging.device import DeviceProcessor, device_supported
    from trackerd.imaging.processing import ProcessingPool
    from trackerd.track.offline import tracking_cameras
    from trackerd.track.tracker import Tracker

    out: dict[str, dict] = {}
    dec, sets = _decode(rec, n_sets)
    out["decode"] = _stats(dec[warmup:])
    if not sets:
        raise ValueError(f"{rec.folder}: no frames decoded")
    pcfg = ProcessingConfig(tracking_size=tuple(tracking_size))
    cams = tracking_cameras(rec, pcfg.tracking_size)
    truth = rec.ground_truth_states()
    if truth is None:
        raise ValueError(f"{rec.folder}: the pipeline bench needs ground-truth states (a synthetic recording)")
    C = len(cams)
    plates = rec.backgrounds()
    nwork = workers or processing_workers(C)
    host_obs = []
    from trackerd.imaging.floor import rig_floor
    floor = rig_floor(cams, config=pcfg)
    with ProcessingPool(C, pcfg, workers=nwork, plates=plates, floor=floor) as pool:
        ms = []
        for k, images in enumerate(sets):
            t0 = time.perf_counter()
            host_obs.append(pool.process(_frameset(k, images)).observations)
            ms.append((time.perf_counter() - t0) * 1e3)
        out[f"processing host ({nwork} threads)"] = _stats(ms[warmup:])
    dp = None
    if "device" in paths and device_supported(pcfg) is None:
        dp = DeviceProcessor(C, pcfg, device, plates=plates, input_sizes=[(c.width, c.height) for c in rec.cameras],
                             floor=floor)
        ms = []
        for k, images in enumerate(sets):
            t0 = time.perf_counter()
            o = dp.process(_frameset(k, images))
            dp.wait(o.maps)
            ms.append((time.perf_counter() - t0) * 1e3)
            dp.release(o.maps)
        out["processing device"] = _stats(ms[warmup:])
    # the tracker's frame, tracking from the first true pose (the automatic start is part 2's)
    trk = Tracker(cams, rec.body_dims, tracker_cfg, device=device)
    if dp is not None:
        trk.engine.attach_maps(dp.slots)
    trk.start_at(truth[0], rec.body_dims)
    trk.learn_appearance(truth[0], host_obs[0])
    ms = []
    for k, obs in enumerate(host_obs):
        t0 = time.perf_counter()
        trk.step(obs, k)
        ms.append((time.perf_counter() - t0) * 1e3)
    out["PSO frame, host maps"] = _stats(ms[warmup:])
    if dp is not None:
        trk.start_at(truth[0], rec.body_dims)
        trk.learn_appearance(truth[0], host_obs[0])
        ms = []
        for k, images in enumerate(sets):
            o = dp.process(_frameset(k, images))
            dp.wait(o.maps)
            t0 = time.perf_counter()
            trk.step(o.observations, k, maps=o.maps)
            ms.append((time.perf_counter() - t0) * 1e3)
            dp.release(o.maps)
        out["PSO frame, device maps"] = _stats(ms[warmup:])
        dp.close()
    return out


def daemon_run(rec_path: Path, work: Path, device: str, path: str, tracking_size, tracker: dict,
               warmup: int) -> dict:
    """Part 2 for one processing path ("host" or "device"): the daemon replaying at max speed, lossless."""
    from trackerd.config import config_from_dict
    from trackerd.daemon.pipeline import Pipeline
    from trackerd.outputs.timing import read_log

    work.mkdir(parents=True, exist_ok=True)
    doc = {
        "recording": str(rec_path),
        "sources": {"pacing": "max"},
        "ring_buffer": {"policy": "lossless", "capacity": 8},
        "devices": {"use": [device]},
        "tracker": tracker,
        "body": {"preset": "recording"},
        "processing": {"tracking_size": list(tracking_size), "device": "host" if path == "host" else device},
        "publisher": {"endpoint": "tcp://127.0.0.1:*", "poses_jsonl": str(work / "poses.jsonl")},
        "timing": {"log": str(work / "timing.jsonl")},
    }
    cfg = config_from_dict(doc, source="bench --pipeline")
    pipe = Pipeline(cfg).start()
    try:
        reason = pipe.run_until(threading.Event())
    finally:
        st = pipe.stop()
    if reason != "eos":
        raise RuntimeError(f"bench --pipeline ({path} processing): the daemon ended with {reason!r}: {pipe.failure}")
    frames = read_log(work / "timing.jsonl").frames
    steady = frames[warmup:]
    res = {"path": path, "frames": len(frames), "tracked": st.tracked, "drops": st.drops_total,
           "first_latency_ms": frames[0]["end_to_end_ms"] if frames else None,
           "latency": _stats([f["end_to_end_ms"] for f in steady if f.get("end_to_end_ms") is not None]),
           "stages": {}}
    for s in frames[0]["ms"] if frames else []:
        res["stages"][s] = statistics.fmean(f["ms"].get(s, 0.0) for f in steady) if steady else None
    ends = [f["span"]["publish"][1] for f in steady if "publish" in f.get("span", {})]
    res["sets_per_s"] = (len(ends) - 1) / (ends[-1] - ends[0]) if len(ends) > 1 and ends[-1] > ends[0] else None
    return res


def pipeline_bench(*, recording: str | Path | None = None, device: str = "cuda:0", cameras: int = 4,
                   input_size=(480, 270), tracking_size=(480, 270), frames: int = 240, stage_sets: int = 60,
                   warmup: int = 25, tracker: dict | None = None, paths=PATHS, workdir: str | Path | None = None,
                   log=print) -> dict:
    """Both parts; returns {"environment", "setup", "stages", "daemon", "markdown"}."""
    from trackerd.bench.pso import environment
    from trackerd.formats.recording import Recording
    from trackerd.track.config import TrackerConfig

    tracker = dict(tracker or {})
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="trackerd-bench-")
        workdir = tmp.name
    work = Path(workdir)
    try:
        if recording is None:
            rec_path = work / "recording"
            t0 = time.perf_counter()
            make_recording(rec_path, cameras, tuple(input_size), frames)
            log(f"bench --pipeline: rendered a {cameras}-camera {input_size[0]}x{input_size[1]} recording of "
                f"{frames} frames in {time.perf_counter() - t0:.1f} s")
        else:
            rec_path = Path(recording)
        rec = Recording.open(rec_path)
        cfg = TrackerConfig.from_dict(tracker, source="bench --pipeline")
        if cfg.fps != rec.fps:
            cfg = cfg.replace(fps=float(rec.fps))
            tracker["fps"] = float(rec.fps)
        setup = {"recording": str(rec_path), "cameras": len(rec.cameras),
                 "input": f"{rec.cameras[0].width}x{rec.cameras[0].height}",
                 "tracking": f"{tracking_size[0]}x{tracking_size[1]}", "frames": rec.frames, "device": device,
                 "particles": cfg.particles, "iterations": cfg.iterations, "warmup": warmup}
        wu = min(warmup, max(0, stage_sets - 2))
        stages = stage_times(rec, device, tracking_size, cfg, stage_sets, wu, paths)
        daemon = [daemon_run(rec_path, work / f"daemon-{p}", device, p, tracking_size, tracker,
                             min(warmup, max(0, (rec.frames or 0) - 2)))
                  for p in paths]
    finally:
        if tmp is not None:
            tmp.cleanup()
    doc = {"environment": environment(), "setup": setup, "stages": stages, "daemon": daemon}
    doc["markdown"] = markdown(doc)
    return doc


def _f(x, nd=2) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def markdown(doc: dict) -> str:
    s = doc["setup"]
    lines = [f"{s['cameras']} cameras, {s['input']} input tracked at {s['tracking']}, {s['frames']} frames, "
             f"{s['particles']} x {s['iterations']} on {s['device']} (warm-up {s['warmup']} sets)", "",
             "| stage alone | ms per frame set p50 | p99 | max |", "|---|---|---|---|"]
    for name, st in doc["stages"].items():
        lines.append(f"| {name} | {_f(st['p50'])} | {_f(st['p99'])} | {_f(st['max'])} |")
    stage_names = []
    for r in doc["daemon"]:
        stage_names += [k for k in r["stages"] if k not in stage_names]
    lines += ["", "| daemon, processing on | sets/s | latency p50 | p99 | max | first set | "
              + " | ".join(f"{k} mean" for k in stage_names) + " |",
              "|---|---|---|---|---|---|" + "---|" * len(stage_names)]
    for r in doc["daemon"]:
        lat = r["latency"]
        lines.append(f"| {r['path']} | {_f(r['sets_per_s'], 1)} | {_f(lat['p50'])} | {_f(lat['p99'])} | "
                     f"{_f(lat['max'])} | {_f(r['first_latency_ms'], 1)} | "
                     + " | ".join(_f(r["stages"].get(k)) for k in stage_names) + " |")
    return "\n".join(lines)
