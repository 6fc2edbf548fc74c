#!/usr/bin/env python3
"""Accuracy study: joint position error of the tracker on a recording with ground truth, over a grid of
particle counts x PSO iterations (the paper's Fig. 10), plus named extra configurations.

Each cell runs ``trackerd.track.offline.track_recording`` in its own spawned process (Warp's CPU kernels are
single-threaded per launch, so one process per cell, ``--workers`` at a time, is how the cores get used),
then ``trackerd.track.offline.evaluate`` against the recording's ground truth. Every finished cell is cached as
JSON in ``--out`` (its poses file beside it), so an interrupted study resumes where it stopped; ``--force``
recomputes. At the end the script writes one JSON of all results, markdown tables and the plots.

Example (the figures of docs/accuracy.md)::

    trackerd synth --motion trackerd/data/cmu_131_01.bvh --cameras 4 --size 480x270 --fps 25 --out /tmp/acc_rec
    python scripts/accuracy_study.py /tmp/acc_rec --out /tmp/acc_study \\
        --particles 100 300 1000 --iterations 5 10 20 \\
        --run 'headline={}' --run 'flat={"schedule": "flat"}' --plot-dir docs/img

A ``--run LABEL=JSON`` is tracked with 300 particles x 10 iterations unless its JSON names ``particles`` /
``iterations``; the JSON holds any ``TrackerConfig`` fields (as ``trackerd track --tracker``).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

GRID_DEFAULT_PARTICLES = (100, 300, 1000)
GRID_DEFAULT_ITERATIONS = (5, 10, 20)
HEADLINE = {"particles": 300, "iterations": 10}


# ----------------------------------------------------------------------------- one cell
def cell_key(spec: dict) -> str:
    """A stable file name for a cell: a hash of everything that changes its result (not the label, so a
    --run that repeats a grid cell's configuration reuses it)."""
    payload = json.dumps({k: spec[k] for k in ("recording", "config", "frames", "body", "code")}, sort_keys=True)
    return f"cell_{hashlib.sha1(payload.encode()).hexdigest()[:12]}"


def code_version() -> str:
    """The commit of the trackerd package that is imported: a COMMIT file beside it (a ``git archive``
    snapshot, see docs/accuracy.md) or ``git rev-parse HEAD`` (+ "-dirty" with uncommitted changes)."""
    import subprocess

    import trackerd
    root = Path(trackerd.__file__).resolve().parent.parent
    if (root / "COMMIT").exists():
        return (root / "COMMIT").read_text().strip()
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "trackerd"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_cell(spec: dict) -> dict:
    """Track and evaluate one configuration (runs in a spawned worker process)."""
    import logging

    import numpy as np
    import warp as wp

    wp.config.quiet = True
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from trackerd.track.offline import evaluate, track_recording
    from trackerd.formats.recording import Recording
    from trackerd.track.tracker import TrackerConfig

    out = Path(spec["out"])
    poses = out / f"{cell_key(spec)}.jsonl"
    rec = Recording.open(spec["recording"])
    cfg = TrackerConfig.from_dict({**spec["config"], "fps": float(rec.fps)}, source=f"cell {spec['label']}")
    t0 = time.perf_counter()
    summary = track_recording(rec, poses, cfg, device="cpu", body=spec["body"], frames=spec["frames"],
                              progress=False)
    wall = time.perf_counter() - t0
    acc = evaluate(rec, poses)
    fe = np.asarray(acc.frame_mm)
    statuses = []
    with open(poses, encoding="utf-8") as fh:
        for line in fh:
            statuses.append(json.loads(line).get("tracking_state"))
    return {
        "label": spec["label"], "config": spec["config"], "frames_requested": spec["frames"], "code": spec["code"],
        "particles": cfg.particles, "iterations": cfg.iterations, "seed": cfg.seed,
        "schedule": cfg.schedule, "body_arg": spec["body"], "body": summary["body"],
        "frames": acc.frames, "seconds": wall, "fps": summary["fps"], "states": summary["states"],
        "lost_frames": sum(1 for s in statuses if s == "lost"),
        "mean_mm": acc.mean_mm,
        "after_first_second_mean_mm": acc.after_first_second_mean_mm,
        "max_frame_mm": float(fe.max()),
        "max_after_first_second_mm": acc.max_after_first_second_mm,
        "frames_over_100mm": acc.frames_over_100mm,
        "after_first_second_over_100mm": acc.after_first_second_over_100mm,
        "per_joint_mm": acc.per_joint_mm,
        "frame_mm": [round(float(v), 2) for v in fe],
        "poses": str(poses),
    }


def start_check(spec: dict) -> dict:
    """The automatic start alone on the first frame: heading and joint error of the pose it picks."""
    import numpy as np
    import warp as wp

    wp.config.quiet = True
    from trackerd.track.offline import default_tracking_size, tracking_cameras
    from trackerd.imaging.processing import ProcessingConfig, build_observation, make_background
    from trackerd.formats.recording import Recording
    from trackerd.track.tracker import Tracker, TrackerConfig

    rec = Recording.open(spec["recording"])
    proc = ProcessingConfig(tracking_size=default_tracking_size(rec))
    cams = tracking_cameras(rec, proc.tracking_size)
    bgs = [make_background(proc, rec.background(i), source=e.media) for i, e in enumerate(rec.entries)]
    images = next(rec.iter_frames(0, 1))
    obs = [build_observation(im, bg, proc) for im, bg in zip(images, bgs)]
    gt_state, gt_joints = rec.ground_truth_states()[0], rec.ground_truth_joints()[0]
    cfg = TrackerConfig.from_dict({**spec["config"], "fps": float(rec.fps)}, source=f"start {spec['label']}")
    t0 = time.perf_counter()
    est = Tracker(cams, spec["body"], cfg, device="cpu").step(obs, 0)
    dyaw = float((est.state[3] - gt_state[3] + np.pi) % (2 * np.pi) - np.pi)
    return {"label": spec["label"], "config": spec["config"], "seed": cfg.seed, "body": est.body,
            "heading_error_deg": float(np.degrees(dyaw)),
            "joint_error_mm": float(np.linalg.norm(est.joints - gt_joints, axis=1).mean() * 1000),
            "seconds": time.perf_counter() - t0}


def run_start_checks(args, base: dict) -> list[dict]:
    """--start-check N: the automatic start for seeds 0..N-1, default settings and each --start-variant."""
    variants = [("default", {})]
    for item in args.start_variant:
        label, _, js = item.partition("=")
        variants.append((label, json.loads(js or "{}")))
    specs = [{**base, "label": f"{label}_s{seed}", "group": label, "config": {**cfg, "seed": seed}}
             for label, cfg in variants for seed in range(args.start_check)]
    ctx = mp.get_context("spawn")
    with ctx.Pool(processes=min(args.workers, len(specs)), maxtasksperchild=1) as pool:
        res = pool.map(start_check, specs)
    for r, s in zip(res, specs):
        r["group"] = s["group"]
    return res


def start_markdown(res: list[dict]) -> str:
    import numpy as np
    lines = ["| automatic start | seeds | mean abs heading error (deg) | heading error > 90 deg | frame-0 joint error "
             "mean (max) (mm) | bodies chosen |", "|---|---|---|---|---|---|"]
    for g in dict.fromkeys(r["group"] for r in res):
        rs = [r for r in res if r["group"] == g]
        h = np.abs([r["heading_error_deg"] for r in rs])
        e = np.array([r["joint_error_mm"] for r in rs])
        bodies = ", ".join(f"{b} x{n}" for b, n in sorted({b: sum(r["body"] == b for r in rs)
                                                          for b in {r["body"] for r in rs}}.items()))
        extra = {k: v for k, v in rs[0]["config"].items() if k != "seed"}
        lines.append(f"| {g}{' `' + json.dumps(extra) + '`' if extra else ''} | {len(rs)} | {h.mean():.0f} "
                     f"| {(h > 90).sum()} / {len(rs)} | {e.mean():.0f} ({e.max():.0f}) | {bodies} |")
    return "\n".join(lines)


def _worker(spec: dict) -> dict:
    try:
        return run_cell(spec)
    except Exception as e:  # report, don't kill the study
        import traceback
        return {"label": spec["label"], "config": spec["config"], "error": f"{e!r}",
                "traceback": traceback.format_exc()}


# ------------------------------------------------------------------------------- study
def build_specs(args) -> list[dict]:
    base = {"recording": str(Path(args.recording).resolve()), "out": str(Path(args.out).resolve()),
            "body": args.body, "code": code_version()}
    extra = json.loads(args.tracker) if args.tracker else {}
    specs = []
    for seed in args.seeds:
        for p in args.particles:
            for k in args.iterations:
                big = args.big_frames is not None and p * k >= args.big_cost
                frames = args.big_frames if big else args.frames
                cfg = {**extra, "particles": p, "iterations": k, "seed": seed}
                specs.append({**base, "label": f"grid_p{p}_k{k}_s{seed}", "group": "grid", "config": cfg,
                              "frames": frames})
    for seed in (args.run_seeds if args.run_seeds is not None else args.seeds):
        for item in args.run:
            label, _, js = item.partition("=")
            try:
                cfg = json.loads(js or "{}")
            except json.JSONDecodeError as e:
                raise SystemExit(f"--run {item!r}: the part after '=' must be a JSON object ({e})")
            if not isinstance(cfg, dict) or not label:
                raise SystemExit(f"--run {item!r}: expected LABEL=JSON-object")
            cfg = {**HEADLINE, **extra, **cfg, "seed": cfg.get("seed", seed)}
            specs.append({**base, "label": f"{label}_s{seed}", "group": label, "config": cfg,
                          "frames": args.run_frames})
    return specs


def run_study(specs: list[dict], workers: int, force: bool, cached_only: bool = False) -> list[dict]:
    out = Path(specs[0]["out"]) if specs else None
    results, todo, twins = [], [], {}
    for s in specs:
        key = cell_key(s)
        cache = out / f"{key}.json"
        if cache.exists() and not force:
            r = json.loads(cache.read_text())
            results.append({**r, "group": s["group"], "label": s["label"]})
        elif key in twins:          # the same configuration twice (e.g. headline = a grid cell): run once
            twins[key].append(s)
        else:
            twins[key] = []
            todo.append(s)
    if cached_only and todo:
        print(f"--cached-only: skipping {len(todo)} cells not computed yet: "
              + ", ".join(s["label"] for s in todo), flush=True)
        todo = []
    # longest first: with few workers this keeps the last cell from running alone
    todo.sort(key=lambda s: -s["config"]["particles"] * s["config"]["iterations"] * (s["frames"] or 10 ** 6))
    print(f"{len(results)} cells cached, {len(todo)} to run with {workers} worker(s)", flush=True)
    t0 = time.monotonic()
    if todo:
        ctx = mp.get_context("spawn")
        with ctx.Pool(processes=min(workers, len(todo)), maxtasksperchild=1) as pool:
            for s, r in _unordered(pool, todo):
                r["group"] = s["group"]
                if "error" in r:
                    print(f"[{time.monotonic() - t0:7.0f} s] {s['label']}: FAILED {r['error']}\n{r['traceback']}",
                          flush=True)
                    continue
                (out / f"{cell_key(s)}.json").write_text(json.dumps(r, indent=1))
                results.append(r)
                results.extend({**r, "group": t["group"], "label": t["label"]} for t in twins[cell_key(s)])
                print(f"[{time.monotonic() - t0:7.0f} s] {s['label']}: mean {r['mean_mm']:.1f} mm, after 1 s "
                      f"{r['after_first_second_mean_mm']:.1f} mm, max {r['max_frame_mm']:.0f} mm, "
                      f">100 mm {100 * r['frames_over_100mm']:.0f} % ({r['frames']} frames, {r['seconds']:.0f} s)",
                      flush=True)
    return results


def _unordered(pool, todo):
    """(spec, result) pairs as cells finish."""
    pending = {i: pool.apply_async(_worker, (s,)) for i, s in enumerate(todo)}
    while pending:
        for i in [i for i, a in pending.items() if a.ready()]:
            yield todo[i], pending.pop(i).get()
        time.sleep(0.5)


# ----------------------------------------------------------------------------- reports
def aggregate(results: list[dict]) -> dict:
    """Mean and range over seeds per (group, particles, iterations)."""
    import numpy as np
    groups: dict = {}
    for r in results:
        key = (r["group"], r["particles"], r["iterations"], r["frames"])
        groups.setdefault(key, []).append(r)
    rows = []
    for (g, p, k, f), rs in sorted(groups.items(), key=lambda kv: (kv[0][0] != "grid", kv[0])):
        row = {"group": g, "particles": p, "iterations": k, "frames": f, "seeds": [r["seed"] for r in rs],
               "config": rs[0]["config"], "seconds_per_frame": float(np.mean([r["seconds"] / r["frames"] for r in rs]))}
        for m in ("mean_mm", "after_first_second_mean_mm", "max_frame_mm", "max_after_first_second_mm",
                  "frames_over_100mm", "after_first_second_over_100mm"):
            v = np.array([r[m] for r in rs])
            row[m] = float(v.mean())
            row[m + "_min"], row[m + "_max"] = float(v.min()), float(v.max())
        row["per_joint_mm"] = {j: float(np.mean([r["per_joint_mm"][j] for r in rs])) for j in rs[0]["per_joint_mm"]}
        rows.append(row)
    return rows


def _rng(row, m, scale=1.0, fmt="{:.1f}"):
    v, lo, hi = row[m] * scale, row[m + "_min"] * scale, row[m + "_max"] * scale
    if len(row["seeds"]) < 2:
        return fmt.format(v)
    return f"{fmt.format(v)} ({fmt.format(lo)}-{fmt.format(hi)})"


def markdown(rows: list[dict]) -> str:
    head = ("| configuration | particles | iterations | frames | seeds | mean (mm) | after 1st s (mm) | max frame (mm) "
            "| max after 1st s (mm) | frames > 100 mm (%) | after 1st s > 100 mm (%) | CPU s/frame (incl. start) |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        extra = {k: v for k, v in r["config"].items() if k not in ("particles", "iterations", "seed")}
        name = r["group"] + (f" `{json.dumps(extra)}`" if extra else "")
        lines.append(f"| {name} | {r['particles']} | {r['iterations']} | {r['frames']} | {len(r['seeds'])} "
                     f"| {_rng(r, 'mean_mm')} | {_rng(r, 'after_first_second_mean_mm')} | {_rng(r, 'max_frame_mm', fmt='{:.0f}')} "
                     f"| {_rng(r, 'max_after_first_second_mm', fmt='{:.0f}')} | {_rng(r, 'frames_over_100mm', 100, '{:.0f}')} "
                     f"| {_rng(r, 'after_first_second_over_100mm', 100, '{:.0f}')} | {r['seconds_per_frame']:.2f} |")
    return "\n".join(lines)


def per_joint_markdown(rows: list[dict], groups: list[str]) -> str:
    """Per-joint mean error of the rows named in ``groups``: "LABEL" or "LABEL:PxK" (e.g. grid:1000x20)."""
    sel = []
    for g in groups:
        name, _, pk = g.partition(":")
        sel += [r for r in rows if r["group"] == name and (not pk or f"{r['particles']}x{r['iterations']}" == pk)]
    if not sel:
        return ""
    joints = list(sel[0]["per_joint_mm"])
    lines = ["| joint | " + " | ".join(f"{r['group']} {r['particles']}x{r['iterations']}" for r in sel) + " |",
             "|---|" + "---|" * len(sel)]
    for j in joints:
        lines.append(f"| {j} | " + " | ".join(f"{r['per_joint_mm'][j]:.1f}" for r in sel) + " |")
    lines.append("| **all** | " + " | ".join(f"**{r['mean_mm']:.1f}**" for r in sel) + " |")
    return "\n".join(lines)


def plot(rows: list[dict], results: list[dict], plot_dir: Path, frame_groups: list[str]) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    written = []
    grid = [r for r in rows if r["group"] == "grid"]
    if grid:
        ps = sorted({r["particles"] for r in grid})
        ks = sorted({r["iterations"] for r in grid})
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
        for ax, (xs_name, lines_name, xs, ls) in zip(axes, (("iterations", "particles", ks, ps),
                                                            ("particles", "iterations", ps, ks))):
            for lv in ls:
                pts = sorted((r[xs_name], r) for r in grid if r[lines_name] == lv)
                x = np.array([p for p, _ in pts])
                for metric, style in (("mean_mm", "-o"), ("after_first_second_mean_mm", "--")):
                    y = np.array([r[metric] for _, r in pts])
                    lo = y - np.array([r[metric + "_min"] for _, r in pts])
                    hi = np.array([r[metric + "_max"] for _, r in pts]) - y
                    lab = f"{lv} {lines_name}" + ("" if metric == "mean_mm" else " (after 1st s)")
                    ax.errorbar(x, y, yerr=[lo, hi] if len(pts[0][1]["seeds"]) > 1 else None, fmt=style,
                                capsize=3, label=lab, alpha=1.0 if metric == "mean_mm" else 0.55,
                                color=f"C{ls.index(lv)}")
            ax.axhline(30, color="k", lw=0.8, ls=":", label="target mean 30 mm")
            ax.axhline(55, color="grey", lw=0.8, ls="-.", label="paper < 55 mm (real data, 300x20)")
            ax.set_xscale("log" if xs_name == "particles" else "linear")
            ax.set_xticks(xs)
            ax.set_xticklabels([str(v) for v in xs])
            ax.set_xlabel(f"PSO {xs_name}" if xs_name == "iterations" else "particles")
            ax.set_ylabel("mean joint error (mm)")
            ax.set_ylim(0, ax.get_ylim()[1] * 1.4)   # headroom for the legend
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right", ncol=2)
        nfr = sorted({r["frames"] for r in grid})
        seeds = sorted({s for r in grid for s in r["seeds"]})
        fig.suptitle(f"Joint error vs PSO budget (synthetic CMU 131_01, 4 cameras, 480x270; frames {nfr}, "
                     f"seeds {seeds})", fontsize=10)
        fig.tight_layout()
        p = plot_dir / "accuracy_grid.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    sel = sorted((r for r in results if r["group"] in frame_groups),
                 key=lambda r: (frame_groups.index(r["group"]), r["seed"]))
    if sel:
        fig, ax = plt.subplots(figsize=(11, 4.2))
        styles = ("-", "--", ":", "-.")
        seeds = sorted({r["seed"] for r in sel})
        for r in sel:
            ax.plot(r["frame_mm"], color=f"C{frame_groups.index(r['group'])}", lw=1.1,
                    ls=styles[seeds.index(r["seed"]) % len(styles)],
                    label=f"{r['group']} {r['particles']}x{r['iterations']} seed {r['seed']}: mean {r['mean_mm']:.0f} mm")
        ax.axhline(100, color="k", lw=0.8, ls=":", label="100 mm")
        ax.axvline(25, color="grey", lw=0.8, ls="--", label="end of first second")
        ax.set_xlabel("frame (25 fps)")
        ax.set_ylabel("mean joint error (mm)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2, loc="upper left")
        fig.tight_layout()
        p = plot_dir / "accuracy_frames.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", help="recording folder with ground truth (trackerd synth)")
    ap.add_argument("--out", default="/tmp/acc_study", help="folder for poses files, cached cells and results")
    ap.add_argument("--particles", type=int, nargs="*", default=list(GRID_DEFAULT_PARTICLES))
    ap.add_argument("--iterations", type=int, nargs="*", default=list(GRID_DEFAULT_ITERATIONS))
    ap.add_argument("--frames", type=int, default=None, help="frames per grid cell (default: all)")
    ap.add_argument("--big-frames", type=int, default=None,
                    help="fewer frames for cells with particles x iterations >= --big-cost (default: same as --frames)")
    ap.add_argument("--big-cost", type=int, default=20000)
    ap.add_argument("--run", action="append", default=[], metavar="LABEL=JSON",
                    help="an extra configuration on the whole recording (300x10 unless the JSON says otherwise)")
    ap.add_argument("--run-frames", type=int, default=None, help="frames for --run configurations (default: all)")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0], help="seeds of the grid cells")
    ap.add_argument("--run-seeds", type=int, nargs="*", default=None, help="seeds of the --run configurations "
                    "(default: --seeds)")
    ap.add_argument("--tracker", default=None, help="JSON of TrackerConfig fields applied to every cell")
    ap.add_argument("--body", default="auto", help="as trackerd track --body (default: automatic start)")
    ap.add_argument("--start-check", type=int, default=0, metavar="N",
                    help="also run the automatic start alone on frame 0 for seeds 0..N-1 (heading and joint error)")
    ap.add_argument("--start-variant", action="append", default=[], metavar="LABEL=JSON",
                    help="TrackerConfig fields of an extra --start-check variant (e.g. 'hd8={\"init_headings\": 8}')")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--force", action="store_true", help="recompute cached cells")
    ap.add_argument("--cached-only", action="store_true",
                    help="track nothing: report (tables, JSON, plots) from the cells already in --out, skipping "
                    "the others (--start-check still runs unless cached)")
    ap.add_argument("--json", default=None, help="all results as one JSON (default: OUT/accuracy_study.json)")
    ap.add_argument("--plot-dir", default=None, help="write accuracy_grid.png / accuracy_frames.png here")
    ap.add_argument("--frame-plot", nargs="*", default=None,
                    help="--run labels drawn per frame in accuracy_frames.png (default: all --run labels)")
    ap.add_argument("--per-joint", nargs="*", default=None,
                    help="rows of the per-joint table: LABEL or LABEL:PxK, e.g. grid:1000x20 (default: the --run labels)")
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error("--workers must be >= 1")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    specs = build_specs(args)
    if not specs:
        ap.error("nothing to run: give --particles/--iterations or --run")
    t0 = time.monotonic()
    results = run_study(specs, args.workers, args.force, args.cached_only)
    if not results:
        print("no results")
        return 1
    rows = aggregate(results)
    run_labels = [item.partition("=")[0] for item in args.run]
    tables = markdown(rows)
    pj = per_joint_markdown(rows, args.per_joint if args.per_joint is not None else run_labels)
    starts = []
    if args.start_check:
        cache = out / "start_check.json"
        key = {"n": args.start_check, "variants": args.start_variant, "code": specs[0]["code"], "body": args.body}
        if cache.exists() and not args.force and json.loads(cache.read_text()).get("key") == key:
            starts = json.loads(cache.read_text())["results"]
        else:   # cheap (one frame per seed): runs even with --cached-only
            starts = run_start_checks(args, {k: specs[0][k] for k in ("recording", "out", "body", "code")})
            cache.write_text(json.dumps({"key": key, "results": starts}, indent=1))
    doc = {"recording": str(Path(args.recording).resolve()), "argv": sys.argv[1:] if argv is None else argv,
           "code": specs[0]["code"], "start_check": starts,
           "wall_seconds": time.monotonic() - t0, "cpu_count": os.cpu_count(), "summary": rows, "cells": results}
    jpath = Path(args.json) if args.json else out / "accuracy_study.json"
    jpath.parent.mkdir(parents=True, exist_ok=True)
    jpath.write_text(json.dumps(doc, indent=1))
    st = start_markdown(starts) if starts else ""
    (out / "tables.md").write_text(tables + "\n\n" + pj + "\n\n" + st + "\n")
    print(tables)
    print()
    print(pj)
    if st:
        print()
        print(st)
    print(f"\nresults: {jpath}; tables: {out / 'tables.md'}")
    if args.plot_dir:
        pdir = Path(args.plot_dir)
        pdir.mkdir(parents=True, exist_ok=True)
        for p in plot(rows, results, pdir, args.frame_plot if args.frame_plot is not None else run_labels):
            print(f"plot: {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
