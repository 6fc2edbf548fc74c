#!/usr/bin/env python3
"""Accuracy sweep: many seeds of several tracker configurations on one device, the observations of
each image-processing configuration computed once and shared by all runs that use it.

The outcome of one run is chaotic in the seed (docs/accuracy.md), so configurations are compared as
distributions over seeds. On a GPU one 207-frame run of 300 x 10 takes about a second, so a sweep of
dozens of configurations x a dozen seeds fits one device call; ``--time-limit`` stops starting runs
in time and every finished run is already in ``--out`` (one JSON line each; a rerun skips the
(label, seed) pairs it finds there). With ``--workers`` > 1 the runs go to trackerd batch's runner
(trackerd.batch.runner: local worker processes, or Ray tasks with ``--backend ray``), each retried
once if it fails.

A ``--run LABEL=JSON`` holds ``tracker`` (TrackerConfig fields, as ``trackerd track --tracker``),
``processing`` (image-processing fields, as ``--processing``), ``body`` (as ``--body``, default
auto), ``passes`` (1; 2 adds a backward pass over the same frames and per frame the estimate of
lower fitness, ``trackerd.track.offline.backward_pass``; 3: that backward pass adopting, then a second
forward pass adopting the merge, "merged3") and ``adopt`` (with passes 2: the backward pass starts
where the forward one ended and goes on from the forward estimate wherever that fits better, as
``trackerd track --passes 2``; without it, the backward pass is independent, from its own
automatic start on the last frame).

Example (the method of docs/accuracy.md)::

    python scripts/accuracy_sweep.py /tmp/acc_rec --device cuda:0 --seeds 1-12 --out sweep.jsonl \\
        --run 'default={}' --run 'slow_arms={"tracker": {"speed": {"arms": 3.0}}}' --workers 4
    python scripts/accuracy_sweep.py /tmp/acc_rec --out sweep.jsonl --summary   # the table again
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

_CACHE: dict = {}      # per worker process: the recording and its observations per processing key


def parse_seeds(text: str) -> list[int]:
    """"1-4,9" -> [1, 2, 3, 4, 9]."""
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b or a) + 1))
    if not out:
        raise argparse.ArgumentTypeError(f"seeds like 1-10 or 1,3,5 (got {text!r})")
    return out


def parse_run(text: str) -> tuple[str, dict]:
    label, eq, js = text.partition("=")
    if not eq or not label:
        raise argparse.ArgumentTypeError(f"LABEL=JSON (got {text!r})")
    try:
        spec = json.loads(js)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"--run {label}: invalid JSON ({e})") from None
    if not isinstance(spec, dict) or set(spec) - {"tracker", "processing", "body", "passes", "adopt"}:
        raise argparse.ArgumentTypeError(f"--run {label}: an object with keys among tracker, processing, "
                                         f"body, passes, adopt (got {js})")
    if spec.get("passes", 1) not in (1, 2, 3):
        raise argparse.ArgumentTypeError(f"--run {label}: passes 1, 2 or 3 (got {spec['passes']!r})")
    return label, spec


def _observations(recording: str, processing: dict, frames: int | None):
    """(rec, cameras, [(frame, observations)]) for one processing configuration, cached per process."""
    from trackerd.track.offline import default_tracking_size, recording_observations, tracking_cameras
    from trackerd.imaging.processing import ProcessingConfig
    from trackerd.formats.recording import Recording
    key = (recording, json.dumps(processing, sort_keys=True), frames)
    if key not in _CACHE:
        rec = Recording.open(recording)
        has_plates = all(rec.background(i) is not None for i in range(len(rec.entries)))
        proc = ProcessingConfig.from_dict({"tracking_size": default_tracking_size(rec),
                                           "background": "plate" if has_plates else "median", **processing},
                                          source="--run processing")
        seq = [(idx, obs) for idx, _, obs, _ in recording_observations(rec, proc, 0, frames)]
        _CACHE[key] = (rec, tracking_cameras(rec, proc.tracking_size), seq)
    return _CACHE[key]


def run_one(task: dict, ctx=None) -> dict:
    """Track (and evaluate) one (label, seed); a task past its deadline comes back ``skipped``.
    ``ctx``: the batch runner's TaskContext, when a worker of trackerd.batch runs it."""
    if task["deadline"] and time.time() > task["deadline"]:
        return {**_ident(task), "skipped": True}
    import warp as wp
    wp.config.quiet = True
    from trackerd.track.offline import accuracy_of, backward_pass, merge_by_fitness, track_observations
    from trackerd.track.tracker import Tracker, TrackerConfig
    spec = task["spec"]
    rec, cams, seq = _observations(task["recording"], spec.get("processing", {}), task["frames"])
    cfg = TrackerConfig.from_dict({**spec.get("tracker", {}), "seed": task["seed"], "fps": float(rec.fps)},
                                  source=f"--run {task['label']}")
    body = spec.get("body", "auto")
    if body == "recording":
        body = rec.body_dims
    t0 = time.perf_counter()
    fwd_tracker = Tracker(cams, body, cfg, device=task["device"])
    passes = {"forward": track_observations(fwd_tracker, seq)}
    npass = spec.get("passes", 1)
    if npass >= 2:
        # passes 3 always adopts: forward, backward and forward again, each from the last merge
        adopt = bool(spec.get("adopt")) or npass == 3
        # adopting, the backward pass starts where the forward one ended (as trackerd track --passes 2);
        # not adopting, it is independent: its own automatic start on the last frame
        passes["backward"], passes["merged"] = backward_pass(Tracker(cams, body, cfg, device=task["device"]),
                                                             passes["forward"], seq[::-1], adopt,
                                                             body=fwd_tracker.body if adopt else None,
                                                             appearance=fwd_tracker.appearance)
    if npass == 3:
        again = track_observations(Tracker(cams, body, cfg, device=task["device"]), seq, passes["merged"])
        passes["merged3"] = merge_by_fitness(passes["merged"], again)
    seconds = time.perf_counter() - t0
    out = {**_ident(task), "device": task["device"], "seconds": round(seconds, 2), "frames": len(seq)}
    for name, ests in passes.items():
        acc = accuracy_of(rec, [e.frame for e in ests], [e.joints for e in ests], f"run {task['label']}")
        out[name] = {"mean_mm": round(acc.mean_mm, 2), "after_mean_mm": round(acc.after_first_second_mean_mm, 2),
                     "after_max_mm": round(acc.max_after_first_second_mm, 1),
                     "after_over_100": round(acc.after_first_second_over_100mm, 4),
                     "per_joint_mm": {k: round(v, 1) for k, v in acc.per_joint_mm.items()},
                     "mean_fitness": round(sum(e.fitness for e in ests) / len(ests), 5),
                     "lost": sum(e.tracking_state == "lost" for e in ests)}
    return out


def _ident(task: dict) -> dict:
    return {"label": task["label"], "seed": task["seed"], "spec": task["spec"]}


def load_done(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            rows.append(json.loads(line))
    return rows


def summarize(rows: list[dict]) -> str:
    """Markdown: per label and pass, the mean / median / worst of the runs' mean errors over seeds,
    the seeds over 100 mm, the mean of the runs' worst frame after the first second and the mean
    share of frames over 100 mm after it."""
    groups: dict = {}
    for r in rows:
        for name in ("forward", "backward", "merged", "merged3"):
            if name in r:
                groups.setdefault((r["label"], name), []).append(r)
    lines = ["| run | pass | seeds | mean | median | worst | seeds > 100 mm | worst frame after 1 s (mean) "
             "| frames > 100 mm after 1 s | s per run |", "|---|---|---|---|---|---|---|---|---|---|"]
    for (label, name), rs in groups.items():
        m = [r[name]["mean_mm"] for r in rs]
        lines.append(f"| {label} | {name} | {len(rs)} | {statistics.fmean(m):.1f} | {statistics.median(m):.1f} "
                     f"| {max(m):.1f} | {sum(v > 100 for v in m)} "
                     f"| {statistics.fmean(r[name]['after_max_mm'] for r in rs):.0f} "
                     f"| {100 * statistics.fmean(r[name]['after_over_100'] for r in rs):.1f} % "
                     f"| {statistics.fmean(r['seconds'] for r in rs):.1f} |")
    same = seed_independent(rows)
    if same:
        lines.append("")
        lines.append("WARNING: different seeds gave the same forward track (error and fitness) in runs "
                     + ", ".join(f"{k} (seeds {', '.join(map(str, v))})" for k, v in same.items())
                     + ": the swarm's random numbers did not depend on the seed; check the device")
    return "\n".join(lines)


def seed_independent(rows: list[dict]) -> dict[str, list[int]]:
    """Per label, the seeds whose forward pass came out exactly like another seed's (mean error and
    mean fitness alike): a broken random number setup, never a chance (a swarm of hundreds of
    particles does not land on the same 207-frame track twice)."""
    out: dict[str, list[int]] = {}
    by: dict = {}
    for r in rows:
        key = (r["forward"]["mean_mm"], r["forward"]["mean_fitness"])
        by.setdefault(r["label"], {}).setdefault(key, []).append(r["seed"])
    for label, groups in by.items():
        seeds = sorted(s for g in groups.values() if len(set(g)) > 1 for s in set(g))
        if seeds:
            out[label] = seeds
    return out


def grid_cells(rows: list[dict]) -> dict[tuple[int, int], list[float]]:
    """The paper's Fig. 10 grid from sweep rows: {(particles, iterations): forward mean errors over
    seeds} for the labels ``grid_*`` and ``default`` (particles and iterations from the row's
    tracker spec, 300 and 10 where it names none)."""
    cells: dict = {}
    for r in rows:
        if r["label"] == "default" or r["label"].startswith("grid_"):
            t = r["spec"].get("tracker", {})
            key = (int(t.get("particles", 300)), int(t.get("iterations", 10)))
            cells.setdefault(key, []).append(r["forward"]["mean_mm"])
    return cells


def plot_grid(rows: list[dict], path: Path, title: str) -> Path:
    """Error against iterations (one line per particle count) and against particles (one line per
    iteration count): mean over seeds, bars from the best to the worst seed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cells = grid_cells(rows)
    if not cells:
        raise SystemExit("--plot-grid: no rows labelled grid_* or default in --out")
    ps = sorted({p for p, _ in cells})
    ks = sorted({k for _, k in cells})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, (x_is_k, xs, lines) in zip(axes, ((True, ks, ps), (False, ps, ks))):
        for n, lv in enumerate(lines):
            keys = [((lv, x) if x_is_k else (x, lv), x) for x in xs]      # (particles, iterations), x
            pts = [(x, cells[k]) for k, x in keys if k in cells]
            if not pts:
                continue
            x = [a for a, _ in pts]
            y = [statistics.fmean(v) for _, v in pts]
            err = [[m - min(v) for m, (_, v) in zip(y, pts)], [max(v) - m for m, (_, v) in zip(y, pts)]]
            ax.errorbar(x, y, yerr=err, fmt="-o", capsize=3, color=f"C{n}",
                        label=f"{lv} {'particles' if x_is_k else 'iterations'}")
        ax.axhline(30, color="k", lw=0.8, ls=":", label="30 mm")
        ax.axhline(55, color="grey", lw=0.8, ls="-.", label="paper < 55 mm (real data, 300x20)")
        ax.set_xscale("linear" if x_is_k else "log")
        ax.set_xticks(xs)
        ax.set_xticklabels([str(v) for v in xs])
        ax.set_xlabel("PSO iterations" if x_is_k else "particles")
        ax.set_ylabel("mean joint error (mm)")
        ax.set_ylim(0, ax.get_ylim()[1] * 1.3)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=2)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording")
    ap.add_argument("--out", type=Path, required=True, help="JSONL of finished runs (appended; resumed)")
    ap.add_argument("--run", type=parse_run, action="append", default=[], metavar="LABEL=JSON")
    ap.add_argument("--seeds", type=parse_seeds, default=parse_seeds("1-10"))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--workers", type=int, default=1,
                    help="runs at once sharing the device (1: one after another in this process; more: worker "
                         "processes of trackerd batch's runner, --backend)")
    ap.add_argument("--backend", choices=("local", "ray"), default="local",
                    help="with --workers > 1 or --address: local worker processes, or Ray tasks taking "
                         "1/workers of a GPU each with a cuda device (docs/batch.md)")
    ap.add_argument("--address", default=None, help="with --backend ray: the Ray cluster to join")
    ap.add_argument("--time-limit", type=float, default=0.0, help="start no run after this many seconds (0: no limit)")
    ap.add_argument("--summary", action="store_true", help="print the table of --out and exit")
    ap.add_argument("--plot-grid", type=Path, metavar="PNG",
                    help="with --summary: plot the Fig. 10 grid (labels grid_* and default, grid_cells) of --out")
    ap.add_argument("--title", default="Joint error vs PSO budget (synthetic cmu_131_01, 4 cameras, 480x270)")
    args = ap.parse_args(argv)
    done = load_done(args.out)
    if args.summary:
        print(summarize(done))
        if args.plot_grid:
            print(f"wrote {plot_grid(done, args.plot_grid, args.title)}")
        return 0
    if not args.run:
        ap.error("at least one --run LABEL=JSON")
    have = {(r["label"], r["seed"]) for r in done}
    deadline = time.time() + args.time_limit if args.time_limit > 0 else 0.0
    # seeds outermost, so that a sweep cut short by --time-limit has every label on about as many seeds
    tasks = [{"label": label, "seed": seed, "spec": spec, "recording": str(args.recording), "frames": args.frames,
              "device": args.device, "deadline": deadline}
             for seed in args.seeds for label, spec in args.run if (label, seed) not in have]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    skipped, failed = [0], []
    with open(args.out, "a", encoding="utf-8") as fh:
        def store(r: dict) -> int:
            if r.get("skipped"):
                skipped[0] += 1
                return 0
            fh.write(json.dumps(r) + "\n")
            fh.flush()
            print(f"{r['label']} seed {r['seed']}: {r['forward']['mean_mm']:.1f} mm"
                  + (f", merged {r['merged']['mean_mm']:.1f}" if "merged" in r else "") + f" ({r['seconds']:.1f} s)",
                  flush=True)
            return r["frames"]

        if args.workers > 1 or args.address or args.backend == "ray":
            from trackerd.batch.runner import Job, open_runner
            jobs = [Job(f"{t['label']}/{t['seed']}", f"{t['label']} seed {t['seed']}", t) for t in tasks]
            gpus = 1.0 / args.workers if args.backend == "ray" and args.device.startswith("cuda") else 0.0
            with open_runner(args.backend, address=args.address, cpus=args.workers if not args.address else None,
                             gpus_per_task=gpus, progress=False, label="sweep") as runner:
                outcome = runner.run(run_one, jobs, lambda job, r, attempt: store(r),
                                     lambda job, line, detail, attempts: failed.append(f"{job.label}: {line}"))
            if outcome.interrupted:
                print("interrupted: the finished runs are in --out; run the same command again to go on")
        else:
            for t in tasks:
                store(run_one(t))
    if skipped[0]:
        print(f"{skipped[0]} runs not started (--time-limit)")
    for line in failed:
        print(f"failed twice: {line}")
    labels = {label for label, _ in args.run}
    print(summarize([r for r in load_done(args.out) if r["label"] in labels]))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
