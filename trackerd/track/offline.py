"""Offline tracking of a recording folder (``trackerd track``) and accuracy against ground truth
(``trackerd eval``). The daemon (trackerd.daemon.pipeline) runs the same stages live; this is the plain
frame-by-frame loop: read frames -> observations -> tracker -> poses.jsonl (one line per frame,
flushed per line, so a killed run leaves only valid lines)."""
from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from trackerd import schema
from trackerd.model.body import JOINTS
from trackerd.imaging.processing import ProcessingConfig, make_background
from trackerd.formats.recording import Recording
from trackerd.outputs.posefile import PoseTarget
from trackerd.track.config import TrackerConfig, edge_cue_warning
from trackerd.track.tracker import Tracker

log = logging.getLogger(__name__)


def tracking_cameras(rec: Recording, size: tuple[int, int] | None):
    """The recording's cameras at tracking resolution (aspect kept when only a width is wanted)."""
    cams = rec.cameras
    if size is None:
        return cams
    return [c.scaled(size[0], size[1]) for c in cams]


def default_tracking_size(rec: Recording, width: int = 480) -> tuple[int, int]:
    c = rec.cameras[0]
    if c.width <= width:
        return (c.width, c.height)
    return (width, int(round(c.height * width / c.width)))


class Progress:
    """A one-line progress bar on stderr (silent when not a terminal, except every 10%)."""

    def __init__(self, total: int | None, label: str = "track"):
        self.total, self.label, self.t0, self.last = total, label, time.monotonic(), -1
        self.tty = sys.stderr.isatty()

    def update(self, done: int, extra: str = "") -> None:
        el = time.monotonic() - self.t0
        fps = done / el if el > 0 else 0.0
        if self.total:
            pct = int(100 * done / self.total)
            if self.tty:
                bar = "#" * (pct // 4)
                sys.stderr.write(f"\r{self.label} [{bar:<25s}] {done}/{self.total} {fps:5.1f} fps {extra}")
            elif pct // 10 != self.last // 10:
                sys.stderr.write(f"{self.label}: {done}/{self.total} ({pct}%) {fps:.1f} fps {extra}\n")
            self.last = pct
        elif self.tty:
            sys.stderr.write(f"\r{self.label}: {done} frames {fps:5.1f} fps {extra}")
        sys.stderr.flush()

    def close(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


def recording_observations(rec: Recording, proc: ProcessingConfig, start: int = 0, stop: int | None = None,
                           volume: tuple | None = None):
    """Yield (frame index, images, observations, processing ms) for frames ``start`` to ``stop`` of
    ``rec``, each camera's background model kept across frames (the recording's plates, if any),
    with the floor test (:mod:`trackerd.imaging.floor`) over ``volume`` ((min, max) corners, the
    tracker's; its defaults when None) as the daemon runs it.
    The frames go on until the recording's last camera ends; a camera that ended earlier has None
    for its image and an invalid observation from then on (as the daemon's acquisition marks it)."""
    from trackerd.imaging.floor import rig_floor
    from trackerd.imaging.processing import build_observations
    backgrounds = [make_background(proc, rec.background(i), source=e.media) for i, e in enumerate(rec.entries)]
    shapes = [(proc.tracking_size[1], proc.tracking_size[0]) if proc.tracking_size else (c.height, c.width)
              for c in rec.cameras]
    floor = rig_floor(tracking_cameras(rec, proc.tracking_size), *(volume or (None, None)), proc)
    for i, images in enumerate(rec.iter_frames(start, stop, until_last=True)):
        t0 = time.perf_counter()
        obs = build_observations(images, backgrounds, proc, floor, shapes)
        yield start + i, images, obs, (time.perf_counter() - t0) * 1e3


def track_observations(tracker: Tracker, seq, hints=None) -> list:
    """Run ``tracker`` over ``seq``, (frame index, observations) pairs in the order given (reversed
    for a backward pass): the list of PoseEstimates, in that order (:func:`iter_track`)."""
    return list(iter_track(tracker, seq, hints))


def iter_track(tracker: Tracker, seq, hints=None):
    """Yield the tracker's PoseEstimate for each (frame index, observations) of ``seq``.

    ``hints``: another pass's estimates of the same frames, in the same order. Where a hint fits
    this frame better than the tracker's own estimate, the tracker adopts it and goes on from there
    (:meth:`Tracker.adopt`), so a stretch one pass tracked well carries into the frames the other
    pass had lost."""
    for k, (idx, obs) in enumerate(seq):
        est = tracker.step(obs, idx)
        if hints is not None:
            hint = hints[k]
            if hint.frame != idx:
                raise ValueError(f"track_observations: hint {k} is frame {hint.frame}, not {idx}")
            if tracker.initialized and hint.tracking_state == "tracking" and hint.fitness < est.fitness:
                tracker.adopt(hint.state)
                est = hint
        yield est


def merge_by_fitness(a: list, b: list) -> list:
    """Per frame, the estimate of lower fitness from two passes over the same frames (lists of
    PoseEstimates in the same frame order): both passes scored the same observations, so their
    fitnesses compare, and a stretch one pass lost is taken from the other."""
    if [e.frame for e in a] != [e.frame for e in b]:
        raise ValueError("merge_by_fitness: the two passes cover different frames")
    return [x if x.fitness <= y.fitness else y for x, y in zip(a, b)]


def backward_pass(tracker: Tracker, forward: list, reversed_seq, adopt: bool = True, on_estimate=None,
                  body=None, appearance=None):
    """The second pass of two: ``tracker`` (a fresh one) over ``reversed_seq`` ((frame index,
    observations) from the last frame of ``forward`` to its first), adopting the forward estimates
    where they fit better unless ``adopt`` is false. With ``body`` (the forward tracker's) and a
    forward pass that ends tracking, the backward pass starts from the forward pass's last pose
    with that body rather than from an automatic start of its own: a second start can settle on
    the front/back mirror of the pose, which fits about as well and is far off. ``appearance``: the
    forward track's cone colours (tracker.appearance), kept for the backward pass when it starts
    from the forward pass's last pose. Returns (backward estimates, per-frame merge), both in
    forward order. ``on_estimate(k, est)`` is called after each frame (progress).
    """
    if body is not None and forward and forward[-1].tracking_state == "tracking":
        tracker.start_at(forward[-1].state, body, appearance)
    back = []
    for k, est in enumerate(iter_track(tracker, reversed_seq, forward[::-1] if adopt else None)):
        back.append(est)
        if on_estimate is not None:
            on_estimate(k, est)
    back.reverse()
    return back, merge_by_fitness(forward, back)


class ObservationStore:
    """The observations of a pass, kept for a backward pass in a temporary file beside the output
    (deleted on close): per camera the validity, the silhouette and the edge map, bit-packed (about
    32 KB per camera at 480x270), and with ``images`` the colour image at tracking resolution (the
    appearance term's; 389 KB at 480x270); the distance maps are recomputed from the edges on
    reading, the same function of them as in :func:`~trackerd.imaging.processing.build_observation`."""

    def __init__(self, folder: Path, shape: tuple[int, int], distance_max: float, images: bool = False):
        import tempfile
        self.shape, self.distance_max, self.images = shape, distance_max, images
        self.packed = (shape[0] * shape[1] + 7) // 8
        self.image_bytes = shape[0] * shape[1] * 3 if images else 0
        self.fh = tempfile.TemporaryFile(dir=folder, prefix=".trackerd-obs-")
        self.frames: list[int] = []
        self.ncam = None

    def append(self, idx: int, observations) -> None:
        if self.ncam is None:
            self.ncam = len(observations)
        buf = bytearray()
        for o in observations:
            if o.silhouette.shape != self.shape:
                raise ValueError(f"observation {o.silhouette.shape} != store shape {self.shape}")
            buf.append(1 if o.valid else 0)
            buf += np.packbits(o.silhouette != 0).tobytes() + np.packbits(o.edges != 0).tobytes()
            if self.images:
                im = o.image if o.image is not None else np.zeros((*self.shape, 3), np.uint8)
                buf += np.ascontiguousarray(im, dtype=np.uint8).tobytes()
        self.fh.seek(0, 2)
        self.fh.write(buf)
        self.frames.append(int(idx))

    def read(self, k: int):
        """(frame index, observations) of the k-th stored frame set."""
        from trackerd.imaging.processing import distance_map
        from trackerd.records import Observation
        rec = 1 + 2 * self.packed + self.image_bytes
        self.fh.seek(k * self.ncam * rec)
        raw = np.frombuffer(self.fh.read(self.ncam * rec), np.uint8)
        n = self.shape[0] * self.shape[1]
        obs = []
        for c in range(self.ncam):
            r = raw[c * rec:(c + 1) * rec]
            sil = np.unpackbits(r[1:1 + self.packed])[:n].reshape(self.shape)
            edges = np.unpackbits(r[1 + self.packed:1 + 2 * self.packed])[:n].reshape(self.shape)
            image = r[1 + 2 * self.packed:].reshape(*self.shape, 3) if self.images else None
            obs.append(Observation(silhouette=sil, edges=edges, distance=distance_map(edges, self.distance_max),
                                   valid=bool(r[0]), image=image))
        return self.frames[k], obs

    def reversed(self):
        for k in range(len(self.frames) - 1, -1, -1):
            yield self.read(k)

    def close(self) -> None:
        self.fh.close()


def track_recording(recording, out_path, tracker_cfg: TrackerConfig | None = None,
                    processing: ProcessingConfig | None = None, device: str = "cpu", body="auto",
                    start: int = 0, frames: int | None = None, viewer=None, progress: bool = True,
                    observer=None, passes: int = 1, mode: str = "overwrite") -> dict:
    """Track ``recording`` frame by frame into ``out_path`` (JSONL). Returns a summary dict.

    ``out_path``: a path, or a :class:`~trackerd.outputs.posefile.PoseTarget` (a command that checked
    it before starting anything; ``mode`` is then its own). The poses go line by line to
    ``out_path.partial``, which becomes ``out_path`` in one rename once
    every frame is tracked (trackerd.outputs.posefile): ``mode`` "new" refuses an existing
    ``out_path``, "overwrite" replaces it then, "append" adds the new poses after its own. A run that
    stops early (an exception, Ctrl-C, SIGTERM) leaves ``out_path`` as it was and its poses in
    ``out_path.partial``.

    ``passes`` 2: after the forward pass (written to ``out_path`` as it goes, as with one pass) a
    backward pass runs over the same observations, from where the forward pass ended, back to the
    first frame (:func:`backward_pass`). It goes on from the forward estimate wherever that fits
    better, and per frame the estimate of lower fitness is kept (:func:`merge_by_fitness`); then
    ``out_path`` is replaced in one step by those estimates, each with the ``pass`` it came from.
    Twice the tracking time."""
    if passes not in (1, 2):
        raise ValueError(f"passes must be 1 or 2, not {passes!r}")
    rec = recording if isinstance(recording, Recording) else Recording.open(recording)
    target = out_path if isinstance(out_path, PoseTarget) else PoseTarget(out_path, mode, "--out", staged=True)
    out_path = target.path
    proc = processing or ProcessingConfig(tracking_size=default_tracking_size(rec))
    size = proc.tracking_size or (rec.cameras[0].width, rec.cameras[0].height)
    cams = tracking_cameras(rec, size)
    cfg = tracker_cfg or TrackerConfig()
    if cfg.fps != rec.fps:
        cfg = cfg.replace(fps=float(rec.fps))
    if body == "recording":
        if rec.body_dims is None:
            from trackerd.errors import RecordingError
            raise RecordingError(rec.manifest_path, "body", "body dimensions in the manifest for --body recording")
        body = rec.body_dims
    warning = edge_cue_warning(cfg, proc.edge_method)
    if warning:
        log.warning(warning)
    tracker = Tracker(cams, body, cfg, device=device)
    stop = None if frames is None else start + frames
    total = rec.frames - start if rec.frames is not None else None
    if stop is not None:
        total = frames if total is None else min(total, frames)
    bar = Progress(total) if progress else None
    store = (ObservationStore(out_path.parent, (size[1], size[0]), proc.distance_max, images=cfg.advanced.appearance > 0)
             if passes == 2 else None)
    forward = []
    n, t_all, states = 0, time.perf_counter(), {}
    try:
        with open(target.partial, "w", encoding="utf-8") as fh:
            for idx, images, obs, ms in recording_observations(rec, proc, start, stop,
                                                               volume=(cfg.volume_min, cfg.volume_max)):
                t1 = time.perf_counter()
                est = tracker.step(obs, idx)
                t2 = time.perf_counter()
                est.timings.update(processing=ms, estimation=(t2 - t1) * 1e3)
                fh.write(_pose_line(est, rec.fps, "forward" if store else None))
                fh.flush()
                states[est.tracking_state] = states.get(est.tracking_state, 0) + 1
                if store is not None:
                    store.append(idx, obs)
                    forward.append(est)
                if viewer is not None:
                    swarm = tracker.swarm_sample() if viewer.swarm_due() else None
                    viewer.submit(est, observations=obs, images=images, swarm=swarm)
                if observer is not None:
                    observer(idx, images, obs, est)
                n += 1
                if bar:
                    bar.update(n, f"fit {est.fitness:.3f} {est.tracking_state}")
        if bar:
            bar.close()
        result_body = tracker.body.name
        if store is not None and forward:
            bar = Progress(n, "backward") if progress else None
            _, merged = backward_pass(Tracker(cams, body, cfg, device=device), forward, store.reversed(),
                                      on_estimate=(lambda k, e: bar.update(k + 1, f"fit {e.fitness:.3f}"))
                                      if bar else None, body=tracker.body, appearance=tracker.appearance)
            if bar:
                bar.close()
            tmp = out_path.with_name(out_path.name + ".tmp")
            with open(tmp, "w", encoding="utf-8") as fh:
                for m, f in zip(merged, forward):
                    fh.write(_pose_line(m, rec.fps, "forward" if m is f else "backward"))
            os.replace(tmp, target.partial)
            states = {}
            for m in merged:
                states[m.tracking_state] = states.get(m.tracking_state, 0) + 1
            states["from_backward"] = sum(m is not f for m, f in zip(merged, forward))
        target.commit()
    except BaseException as e:
        kept = target.abandon()
        if kept is not None and not isinstance(e, KeyboardInterrupt):     # a stop is reported by the command
            log.error("tracking failed: %s is as it was; the %d poses of this run are in %s",
                      out_path, target.lines_written(), kept)
        raise
    finally:
        if store is not None:
            store.close()
    el = time.perf_counter() - t_all
    return {"frames": n, "seconds": el, "fps": n / el if el > 0 else 0.0, "states": states,
            "body": result_body, "output": str(out_path)}


@dataclass(frozen=True)
class TrackOptions:
    """What decides the poses of ``trackerd track`` besides the recording: its options, with its
    defaults. ``trackerd track`` and every task of ``trackerd batch`` run :func:`track_with_options`
    on these, so that both give the same poses for the same seed and device.

    ``tracker`` (tracker settings, nested as in the config file's tracker section) and
    ``processing`` (extra image-processing fields) override the fields above them, as ``--tracker``
    and ``--processing`` do."""

    particles: int = 300
    iterations: int = 10
    seed: int = 0
    device: str = "cpu"
    body: str = "auto"
    size: tuple[int, int] | None = None
    background: str | None = None
    start: int = 0
    frames: int | None = None
    tracker: dict = field(default_factory=dict)
    processing: dict = field(default_factory=dict)
    passes: int = 1

    def configs(self, rec: Recording, source: str = "command line") -> tuple[TrackerConfig, ProcessingConfig]:
        """The tracker's and the image processing's configuration for ``rec``; ConfigError names
        ``source`` (the tracker's fields) or ``--processing``."""
        cfg = TrackerConfig.from_dict(schema.merge({"particles": self.particles, "iterations": self.iterations,
                                                    "seed": self.seed, "fps": float(rec.fps)}, self.tracker),
                                      source=source)
        has_plates = all(rec.background(i) is not None for i in range(len(rec.entries)))
        method = self.background or ("plate" if has_plates else "median")
        proc = ProcessingConfig.from_dict({"tracking_size": self.size or default_tracking_size(rec),
                                           "background": method, **self.processing},
                                          source="--processing" if source == "command line" else source)
        return cfg, proc


def track_with_options(recording, out_path, options: TrackOptions, *, viewer=None, progress: bool = True,
                       observer=None) -> dict:
    """``trackerd track``: track ``recording`` (a folder or a :class:`Recording`) with ``options``
    into ``out_path`` (:func:`track_recording`, whose summary it returns)."""
    rec = recording if isinstance(recording, Recording) else Recording.open(recording)
    cfg, proc = options.configs(rec)
    return track_recording(rec, out_path, cfg, proc, device=options.device, body=options.body, start=options.start,
                           frames=options.frames, viewer=viewer, progress=progress, observer=observer,
                           passes=options.passes)


def _pose_line(est, fps: float, which: str | None) -> str:
    rec_line = est.to_record()
    rec_line["fps"] = float(fps)
    if which:
        rec_line["pass"] = which
    return json.dumps(rec_line) + "\n"


# The 13 joints whose definitions other tools share (their mean is the "13-joint error" of docs/accuracy.md):
# pelvis, lumbar and head_top are left out, as points other skeletons place differently.
CORE_JOINTS = ["neck", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist", "l_hip", "r_hip",
               "l_knee", "r_knee", "l_ankle", "r_ankle"]


@dataclass
class Accuracy:
    frames: int
    mean_mm: float
    per_joint_mm: dict
    frame_mm: np.ndarray          # mean joint error per evaluated frame
    frames_over_100mm: float      # fraction
    after_first_second_mean_mm: float
    after_first_second_over_100mm: float
    max_after_first_second_mm: float
    core_mean_mm: float           # mean over CORE_JOINTS and frames
    core_over_100mm: float        # fraction of the CORE_JOINTS positions (joints x frames) off by more than 100 mm

    def table(self) -> str:
        lines = ["| joint | mean error (mm) |", "|---|---|"]
        lines += [f"| {j} | {v:.1f} |" for j, v in self.per_joint_mm.items()]
        lines.append(f"| **all** | **{self.mean_mm:.1f}** |")
        lines.append(f"| **13 joints** | **{self.core_mean_mm:.1f}** |")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"frames": self.frames, "mean_mm": self.mean_mm, "per_joint_mm": self.per_joint_mm,
                "frames_over_100mm": self.frames_over_100mm,
                "after_first_second_mean_mm": self.after_first_second_mean_mm,
                "after_first_second_over_100mm": self.after_first_second_over_100mm,
                "max_after_first_second_mm": self.max_after_first_second_mm,
                "core_joints": list(CORE_JOINTS), "core_mean_mm": self.core_mean_mm,
                "core_over_100mm": self.core_over_100mm}


def evaluate(recording, poses_path) -> Accuracy:
    """Mean joint position error of a poses file against the recording's ground truth."""
    from trackerd.outputs.export import read_poses
    from trackerd.errors import RecordingError
    rec = recording if isinstance(recording, Recording) else Recording.open(recording, check_media=False)
    if not rec.has_ground_truth:
        raise RecordingError(rec.manifest_path, "ground_truth", "a recording with ground truth to evaluate against")
    pf = read_poses(poses_path)
    return accuracy_of(rec, [e.frame for e in pf.estimates], [e.joints for e in pf.estimates], poses_path)


def accuracy_of(rec: Recording, frames, joints, source=None) -> Accuracy:
    """Joint errors of estimated ``joints`` ((16, 3) each, metres) at recording ``frames`` against
    the ground truth; frames the ground truth lacks are skipped. ``source`` names the estimates."""
    from trackerd.errors import RecordingError
    gt = rec.ground_truth_joints()
    index = {int(f): i for i, f in enumerate(rec.ground_truth_frames())}
    est_j, gt_j, fr = [], [], []
    for f, j in zip(frames, joints):
        if f in index:
            est_j.append(j)
            gt_j.append(gt[index[f]])
            fr.append(f)
    if not fr:
        raise RecordingError(source, "frame", "frames that the recording's ground truth covers")
    err = np.linalg.norm(np.asarray(est_j) - np.asarray(gt_j), axis=2) * 1000.0   # (F, J) mm
    frame_err = err.mean(axis=1)
    first = np.asarray(fr) >= int(round(rec.fps))
    after = frame_err[first] if first.any() else frame_err
    core = err[:, [JOINTS.index(j) for j in CORE_JOINTS]]
    return Accuracy(frames=len(fr), mean_mm=float(err.mean()),
                    per_joint_mm={j: float(err[:, i].mean()) for i, j in enumerate(JOINTS)},
                    frame_mm=frame_err, frames_over_100mm=float((frame_err > 100).mean()),
                    after_first_second_mean_mm=float(after.mean()),
                    after_first_second_over_100mm=float((after > 100).mean()),
                    max_after_first_second_mm=float(after.max()),
                    core_mean_mm=float(core.mean()), core_over_100mm=float((core > 100).mean()))
