"""The accuracy suite (``trackerd bench accuracy``): the three CMU clips, rendered by both synthetic
renderers over a fixed design of subjects, clothing and camera layouts, each render tracked over
several seeds, scored with :func:`trackerd.track.offline.accuracy_of`.

**Design** (:data:`DESIGN`, the same for every clip): for the capsule renderer (the mocap skeleton's
own body, :mod:`trackerd.sim.capsules`) eight combinations of subject preset
(:data:`trackerd.sim.subject.SUBJECTS`), clothing style (:data:`trackerd.sim.clothing.STYLES`) and
camera layout (:data:`trackerd.sim.rig.LAYOUTS`); for the cone renderer (the tracker's own model;
its colours come from the render seed, so it has no clothing styles) six of subject and layout.
Each combination is rendered once, with the render seed :func:`render_seed` (a fixed function of
the combination), and tracked once per seed in ``seeds`` (the tracker's seed).

**Split**: each combination is declared ``tuning`` or ``held-aside`` in :data:`DESIGN`; a held-aside
combination is none of the tuning ones, but each of its subject, clothing and layout is. Defaults
may be tuned on the tuning combinations only; the held-aside ones are reported apart, never looked
at while tuning (``--split tuning`` runs only the tuning ones).

**Scores** (per run, from :func:`~trackerd.track.offline.accuracy_of`): the 13-joint mean error
(:data:`~trackerd.track.offline.CORE_JOINTS`: neck, shoulders, elbows, wrists, hips, knees, ankles),
the per-joint means and the share of those 13 joints' positions (joints x frames) off by more than
100 mm. A table per clip and renderer has a row per combination (means over its seeds and the worst
seed) and a row per split (means over all their runs).

**Caching**: renders go to ``renders`` (one folder per combination and render settings, written
under a temporary name and renamed when complete), so later suites with other tracker settings
only track. Finished runs are appended to ``<json>.runs.jsonl`` as they end; a rerun with the same
settings skips the (render, seed) pairs it finds there, so a suite cut short (``time_limit``, a
killed job) goes on where it stopped.
"""
from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import platform
import statistics
import time
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

from trackerd.errors import ConfigError

__all__ = ["CLIPS", "DESIGN", "SPLITS", "Combination", "SuiteSettings", "design", "find_mocap", "parse_seeds",
           "parse_names", "render_seed", "run_suite", "tables_markdown"]

log = logging.getLogger(__name__)

CLIPS = ("cmu_131_01", "cmu_131_02", "cmu_131_03")
SPLITS = ("tuning", "held-aside")
PALETTE = "palette"        # the cone renderer's clothing: colours from the render seed
# (renderer, subject, clothing, layout, split), for every clip
DESIGN: tuple[tuple[str, str, str, str, str], ...] = (
    ("capsules", "mocap", "plain", "ring", "tuning"),
    ("capsules", "average", "patterned", "arc", "tuning"),
    ("capsules", "tall", "camouflage", "corners", "tuning"),
    ("capsules", "heavy", "summer", "ring", "tuning"),
    ("capsules", "mocap", "camouflage", "arc", "tuning"),
    ("capsules", "average", "summer", "corners", "tuning"),
    ("capsules", "tall", "plain", "arc", "held-aside"),
    ("capsules", "heavy", "patterned", "corners", "held-aside"),
    ("cones", "mocap", PALETTE, "ring", "tuning"),
    ("cones", "average", PALETTE, "arc", "tuning"),
    ("cones", "tall", PALETTE, "corners", "tuning"),
    ("cones", "heavy", PALETTE, "ring", "tuning"),
    ("cones", "tall", PALETTE, "arc", "held-aside"),
    ("cones", "heavy", PALETTE, "corners", "held-aside"),
)


@dataclass(frozen=True)
class Combination:
    """One rendered input of the suite."""

    clip: str
    renderer: str
    subject: str
    clothing: str
    layout: str
    split: str

    @property
    def name(self) -> str:
        return f"{self.clip}/{self.renderer}/{self.subject}/{self.clothing}/{self.layout}"

    @property
    def label(self) -> str:
        """The row label in a table of one clip and renderer."""
        return f"{self.subject} / {self.clothing} / {self.layout}"


def render_seed(c: Combination) -> int:
    """The render seed of a combination (cameras' jitter, room, clothing draw, proportions, noise):
    a fixed function of its name, so that every combination has its own draw."""
    return zlib.crc32(c.name.encode()) % 10_000


def parse_seeds(text: str, option: str = "--seeds") -> list[int]:
    """"1-4,9" -> [1, 2, 3, 4, 9]."""
    out: list[int] = []
    try:
        for part in str(text).split(","):
            part = part.strip()
            if part:
                a, _, b = part.partition("-")
                lo, hi = int(a), int(b or a)
                if hi < lo:
                    raise ValueError(part)
                out.extend(range(lo, hi + 1))
    except ValueError:
        out = []
    if not out:
        raise ConfigError(None, option, "seeds like 1-8 or 1,3,5", text)
    return out


def parse_names(text: str | None, allowed, option: str) -> list[str] | None:
    """A comma list of names among ``allowed`` (None: all)."""
    if text is None:
        return None
    names = [s.strip() for s in text.split(",") if s.strip()]
    bad = [n for n in names if n not in allowed]
    if bad or not names:
        raise ConfigError(None, option, f"a comma list of {', '.join(allowed)}", text)
    return names


def design(clips=CLIPS, renderers=None, subjects=None, clothing=None, layouts=None,
           split: str = "all") -> list[Combination]:
    """The combinations of :data:`DESIGN` for ``clips``, those with the renderers, subjects, clothing
    styles and layouts named (None: any) and in ``split`` (``all``, ``tuning`` or ``held-aside``)."""
    if split not in ("all", *SPLITS):
        raise ConfigError(None, "--split", "all, tuning or held-aside", split)
    out = []
    for clip in clips:
        for renderer, subject, cloth, layout, sp in DESIGN:
            if renderers is not None and renderer not in renderers:
                continue
            if subjects is not None and subject not in subjects:
                continue
            if clothing is not None and cloth not in clothing and cloth != PALETTE:
                continue
            if layouts is not None and layout not in layouts:
                continue
            if split != "all" and sp != split:
                continue
            out.append(Combination(clip, renderer, subject, cloth, layout, sp))
    if not out:
        raise ConfigError(None, "suite", "at least one combination of the design for the options given", "none")
    return out


def find_mocap(folder: str | Path | None = None) -> Path:
    """The folder of the CMU clips: ``folder``, else $TRACKERD_MOCAP, else ``shared/data/mocap`` in or
    above the working directory or the package's checkout."""
    if folder is not None:
        cands = [Path(folder)]
    else:
        cands = [Path(os.environ["TRACKERD_MOCAP"])] if os.environ.get("TRACKERD_MOCAP") else []
        for base in (Path.cwd(), Path(__file__).resolve().parent.parent.parent):
            cands += [p / "shared" / "data" / "mocap" for p in (base, *base.parents[:2])]
    for c in cands:
        if (c / f"{CLIPS[0]}.bvh").is_file():
            return c
    raise ConfigError(folder, "--mocap", f"a folder holding {', '.join(c + '.bvh' for c in CLIPS)} "
                      "(shared/data/mocap; or set TRACKERD_MOCAP)", [str(c) for c in cands][:4])


@dataclass
class SuiteSettings:
    """What a suite renders and how it tracks."""

    cameras: int = 4
    size: tuple[int, int] = (480, 270)
    fps: float = 25.0
    frames: int | None = None            # None: each clip to its end
    seeds: tuple[int, ...] = tuple(range(1, 9))
    particles: int = 300
    iterations: int = 10
    tracker: dict | None = None          # extra TrackerConfig fields (as trackerd track --tracker)
    processing: dict | None = None       # extra image-processing fields (as --processing)
    body: str = "auto"
    device: str = "cpu"
    fmt: str = "mp4"

    def validate(self) -> "SuiteSettings":
        if not (1 <= self.cameras <= 8):
            raise ConfigError(None, "--cameras", "1..8 cameras (the corners layout holds at most 8)", self.cameras)
        if self.frames is not None and self.frames < 2:
            raise ConfigError(None, "--frames", "at least 2 frames", self.frames)
        if not (1 <= self.particles <= 100_000):
            raise ConfigError(None, "--particles", "1..100000 particles", self.particles)
        if not (1 <= self.iterations <= 1000):
            raise ConfigError(None, "--iterations", "1..1000 iterations", self.iterations)
        if not self.seeds:
            raise ConfigError(None, "--seeds", "at least one seed", list(self.seeds))
        return self

    def render_key(self, c: Combination) -> str:
        """The cache folder name of the render of ``c`` with these settings."""
        w, h = self.size
        frames = "all" if self.frames is None else f"{self.frames}f"
        return (f"{c.clip}-{c.renderer}-{c.subject}-{c.clothing}-{c.layout}-{self.cameras}cam-{w}x{h}-"
                f"{self.fps:g}fps-{frames}-r{render_seed(c)}")

    def track_key(self) -> str:
        """Identifies the tracking settings of a run (the runs file keeps runs of other settings apart)."""
        doc = {"particles": self.particles, "iterations": self.iterations, "tracker": self.tracker or {},
               "processing": self.processing or {}, "body": self.body, "device": self.device}
        return f"{zlib.crc32(json.dumps(doc, sort_keys=True).encode()):08x}"


def tracker_config(settings: SuiteSettings, seed: int, fps: float, source: str = "--tracker"):
    """The TrackerConfig of one run: the settings' budget, their overrides (merged as trackerd track
    merges --tracker), the run's seed and the recording's frame rate."""
    from trackerd import schema
    from trackerd.track.config import TrackerConfig
    doc = schema.merge({"particles": settings.particles, "iterations": settings.iterations}, settings.tracker or {})
    return TrackerConfig.from_dict(schema.merge(doc, {"seed": seed, "fps": float(fps)}), source=source)


# ----------------------------------------------------------------------------- render
def _render(task: tuple) -> tuple[str, float]:
    """Render one combination into the cache (a worker's job): (folder, seconds; 0 when cached)."""
    from trackerd.sim.synth import synthesize
    comb, settings, mocap, renders = task
    folder = Path(renders) / settings.render_key(comb)
    if (folder / "manifest.yaml").exists():
        return str(folder), 0.0
    tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}")
    if tmp.exists():
        import shutil
        shutil.rmtree(tmp)
    t0 = time.perf_counter()
    kw = dict(clothing=comb.clothing) if comb.renderer == "capsules" else {}
    synthesize(Path(mocap) / f"{comb.clip}.bvh", tmp, cameras=settings.cameras, size=settings.size, fps=settings.fps,
               frames=settings.frames, seed=render_seed(comb), fmt=settings.fmt, body_render=comb.renderer,
               layout=comb.layout, subject=comb.subject, **kw)
    os.replace(tmp, folder)
    return str(folder), time.perf_counter() - t0


# ----------------------------------------------------------------------------- track
def _track(task: dict) -> list[dict]:
    """Track one render over its seeds (a worker's job): the observations once, then one run a seed."""
    import warp as wp
    wp.config.quiet = True
    from trackerd.formats.recording import Recording
    from trackerd.imaging.processing import ProcessingConfig
    from trackerd.track.offline import (CORE_JOINTS, accuracy_of, default_tracking_size, recording_observations,
                                        track_observations, tracking_cameras)
    from trackerd.track.tracker import Tracker
    settings: SuiteSettings = task["settings"]
    comb: Combination = task["combination"]
    rec = Recording.open(task["folder"])
    proc = ProcessingConfig.from_dict({"tracking_size": default_tracking_size(rec), "background": "plate",
                                       **(settings.processing or {})}, source="--processing")
    cams = tracking_cameras(rec, proc.tracking_size)
    seq = None
    rows = []
    for seed in task["seeds"]:
        if task["deadline"] and time.time() > task["deadline"]:
            break
        cfg = tracker_config(settings, seed, rec.fps)
        if seq is None:
            seq = [(idx, obs) for idx, _, obs, _ in recording_observations(rec, proc,
                                                                            volume=(cfg.volume_min, cfg.volume_max))]
        t0 = time.perf_counter()
        tracker = Tracker(cams, settings.body, cfg, device=settings.device)
        ests = track_observations(tracker, seq)
        seconds = time.perf_counter() - t0
        acc = accuracy_of(rec, [e.frame for e in ests], [e.joints for e in ests], comb.name)
        rows.append({"combination": comb.name, "render": Path(task["folder"]).name, "seed": seed,
                     "track_key": task["track_key"], "split": comb.split, "frames": acc.frames,
                     "seconds": round(seconds, 2), "body": tracker.body.name,
                     "lost": sum(e.tracking_state == "lost" for e in ests),
                     "core_mean_mm": round(acc.core_mean_mm, 3), "core_over_100mm": round(acc.core_over_100mm, 5),
                     "mean_mm": round(acc.mean_mm, 3),
                     "per_joint_mm": {j: round(acc.per_joint_mm[j], 2) for j in CORE_JOINTS}})
    return rows


def _load_runs(path: Path, track_key: str) -> dict[tuple[str, int], dict]:
    done = {}
    if path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue       # a line cut by a kill: that run is simply run again
            if isinstance(r, dict) and r.get("track_key") == track_key:
                done[(r["render"], int(r["seed"]))] = r
    return done


def _pool(workers: int):
    return mp.get_context("spawn").Pool(workers, initializer=_quiet_worker) if workers > 1 else None


def _quiet_worker() -> None:
    logging.basicConfig(level=logging.WARNING)


def _map(pool, fn, tasks):
    return pool.imap_unordered(fn, tasks) if pool is not None else map(fn, tasks)


# ----------------------------------------------------------------------------- summary
def _summary(runs: list[dict]) -> dict:
    from trackerd.track.offline import CORE_JOINTS
    if not runs:
        return {"runs": 0}
    worst = max(runs, key=lambda r: r["core_mean_mm"])
    return {"runs": len(runs),
            "core_mean_mm": round(statistics.fmean(r["core_mean_mm"] for r in runs), 2),
            "core_over_100mm": round(statistics.fmean(r["core_over_100mm"] for r in runs), 5),
            "worst": {"combination": worst["combination"], "seed": worst["seed"],
                      "core_mean_mm": worst["core_mean_mm"]},
            "per_joint_mm": {j: round(statistics.fmean(r["per_joint_mm"][j] for r in runs), 1) for j in CORE_JOINTS}}


def build_tables(combos: list[Combination], runs: list[dict]) -> list[dict]:
    """One table per clip and renderer: a row per combination, then one per split."""
    by_comb: dict[str, list[dict]] = {}
    for r in runs:
        by_comb.setdefault(r["combination"], []).append(r)
    tables = []
    keys = []
    for c in combos:
        if (c.clip, c.renderer) not in keys:
            keys.append((c.clip, c.renderer))
    for clip, renderer in keys:
        cs = [c for c in combos if (c.clip, c.renderer) == (clip, renderer)]
        rows = []
        for c in cs:
            rs = sorted(by_comb.get(c.name, []), key=lambda r: r["seed"])
            rows.append({"combination": c.name, "label": c.label, "subject": c.subject, "clothing": c.clothing,
                         "layout": c.layout, "split": c.split, "render_seed": render_seed(c),
                         "seeds": [r["seed"] for r in rs], **_summary(rs)})
        splits = {sp: _summary([r for c in cs if c.split == sp for r in by_comb.get(c.name, [])]) for sp in SPLITS}
        tables.append({"clip": clip, "renderer": renderer, "rows": rows, "splits": splits})
    return tables


def tables_markdown(doc: dict) -> str:
    """The tables of a suite document as markdown (what ``trackerd bench accuracy`` prints)."""
    from trackerd.track.offline import CORE_JOINTS
    s = doc["settings"]
    out = []
    head = ("| combination | split | 13-joint mean (mm) | joints > 100 mm | worst seed (mm) | "
            + " | ".join(CORE_JOINTS) + " |")
    sep = "|" + "---|" * (5 + len(CORE_JOINTS))

    def cells(label: str, split: str, r: dict, summary: bool = False) -> str:
        if not r.get("runs"):
            return f"| {label} | {split} | (no runs) |" + " |" * (2 + len(CORE_JOINTS))
        w = r["worst"]
        where = f"{w['combination']}, seed {w['seed']}" if summary else f"seed {w['seed']}"
        worst = f"{w['core_mean_mm']:.1f} ({where})"
        return (f"| {label} | {split} | {r['core_mean_mm']:.1f} | {100 * r['core_over_100mm']:.1f} % | {worst} | "
                + " | ".join(f"{r['per_joint_mm'][j]:.0f}" for j in CORE_JOINTS) + " |")

    for t in doc["tables"]:
        frames = "full clip" if s["frames"] is None else f"{s['frames']} frames"
        out.append(f"### {t['clip']}, {t['renderer']} renderer ({s['cameras']} cameras {s['size'][0]}x{s['size'][1]}, "
                   f"{frames}, {s['particles']} x {s['iterations']}, seeds {_seed_text(s['seeds'])}, "
                   f"device {s['device']})")
        out.append("")
        out.append(head)
        out.append(sep)
        for r in t["rows"]:
            out.append(cells(r["label"], r["split"], r))
        for sp in SPLITS:
            out.append(cells(f"**all {sp}**", sp, t["splits"][sp], summary=True))
        out.append("")
    out.append("### all clips and renderers")
    out.append("")
    out.append(head)
    out.append(sep)
    for sp in SPLITS:
        out.append(cells(f"**all {sp}**", sp, doc["splits"][sp], summary=True))
    return "\n".join(out)


def _seed_text(seeds) -> str:
    seeds = list(seeds)
    if seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2:
        return f"{seeds[0]}-{seeds[-1]}"
    return ",".join(map(str, seeds))


# ----------------------------------------------------------------------------- suite
def run_suite(combos: list[Combination], settings: SuiteSettings, *, renders: str | Path, out_json: str | Path,
              mocap: str | Path | None = None, workers: int = 1, time_limit: float = 0.0,
              render_only: bool = False, progress=print) -> dict:
    """Render (cached) and track ``combos`` with ``settings``; write and return the suite document."""
    settings.validate()
    tracker_config(settings, settings.seeds[0], settings.fps)     # a bad --tracker fails before any render
    if workers < 1:
        raise ConfigError(None, "--workers", "at least 1 worker process", workers)
    if time_limit < 0:
        raise ConfigError(None, "--time-limit", "seconds >= 0 (0: no limit)", time_limit)
    mocap = find_mocap(mocap)
    for clip in {c.clip for c in combos}:
        if not (mocap / f"{clip}.bvh").is_file():
            raise ConfigError(mocap, "--clips", f"clips present in {mocap}", clip)
    renders = Path(renders)
    renders.mkdir(parents=True, exist_ok=True)
    out_json = Path(out_json)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    runs_path = out_json.with_name(out_json.name + ".runs.jsonl")
    t_start = time.time()
    deadline = t_start + time_limit if time_limit > 0 else 0.0

    pool = _pool(workers)
    try:
        folders: dict[str, str] = {}
        render_s = 0.0
        todo = [(c, settings, str(mocap), str(renders)) for c in combos]
        for k, (folder, seconds) in enumerate(_map(pool, _render, todo)):
            folders[Path(folder).name] = folder
            render_s += seconds
            progress(f"render {k + 1}/{len(todo)}: {Path(folder).name}" + (f" ({seconds:.0f} s)" if seconds else
                                                                              " (cached)"))
        track_key = settings.track_key()
        done = _load_runs(runs_path, track_key)
        tasks = []
        for c in combos:
            key = settings.render_key(c)
            seeds = [s for s in settings.seeds if (key, s) not in done]
            if seeds and not render_only:
                tasks.append({"combination": c, "folder": folders[key], "seeds": seeds, "settings": settings,
                              "track_key": track_key, "deadline": deadline})
        if done:
            progress(f"{len(done)} runs of these settings found in {runs_path}; "
                     f"{sum(len(t['seeds']) for t in tasks)} to go")
        with open(runs_path, "a", encoding="utf-8") as fh:
            for k, rows in enumerate(_map(pool, _track, tasks)):
                for r in rows:
                    fh.write(json.dumps(r) + "\n")
                    fh.flush()
                    done[(r["render"], r["seed"])] = r
                if rows:
                    progress(f"track {k + 1}/{len(tasks)}: {rows[0]['combination']}: "
                             + ", ".join(f"seed {r['seed']} {r['core_mean_mm']:.1f} mm" for r in rows))
    finally:
        if pool is not None:
            pool.close()
            pool.join()

    keys = {settings.render_key(c) for c in combos}
    runs = [r for (render, seed), r in sorted(done.items()) if render in keys and seed in settings.seeds]
    missing = len(combos) * len(settings.seeds) - len(runs)
    doc = {"suite": "trackerd bench accuracy",
           "settings": {**asdict(settings), "size": list(settings.size), "seeds": list(settings.seeds),
                        "track_key": track_key, "mocap": str(mocap), "renders": str(renders)},
           "environment": {"python": platform.python_version(), "machine": platform.machine(),
                           "node": platform.node(), "device": settings.device},
           "design": [{**asdict(c), "name": c.name, "render_seed": render_seed(c)} for c in combos],
           "complete": missing == 0, "missing_runs": missing,
           "render_seconds": round(render_s, 1), "wall_seconds": round(time.time() - t_start, 1),
           "tables": build_tables(combos, runs),
           "splits": {sp: _summary([r for r in runs if r["split"] == sp]) for sp in SPLITS},
           "runs": runs}
    tmp = out_json.with_name(out_json.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    os.replace(tmp, out_json)
    return doc
