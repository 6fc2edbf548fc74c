"""scripts/accuracy_sweep.py and the two-pass merge (trackerd.track.offline.merge_by_fitness) on a small
synthetic recording, on Warp's CPU device."""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from trackerd.track.offline import accuracy_of, backward_pass, merge_by_fitness, recording_observations, track_observations, tracking_cameras
from trackerd.imaging.processing import ProcessingConfig
from trackerd.formats.recording import Recording
from trackerd.sim.synth import synthesize
from trackerd.track.tracker import Tracker, TrackerConfig

from tiny import tiny_tracker

ROOT = Path(__file__).resolve().parent.parent
CLIP = ROOT / "trackerd" / "data" / "cmu_131_01.bvh"
SIZE = (160, 90)


def _sweep_module():
    spec = importlib.util.spec_from_file_location("accuracy_sweep", ROOT / "scripts" / "accuracy_sweep.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def rec_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "rec"
    synthesize(CLIP, out, cameras=3, size=SIZE, fps=25, frames=8, seed=3, fmt="png", shadow=0.0)
    return out


def _passes(rec_dir, seed=1):
    rec = Recording.open(rec_dir)
    proc = ProcessingConfig(tracking_size=SIZE)
    seq = [(i, obs) for i, _, obs, _ in recording_observations(rec, proc)]
    cams = tracking_cameras(rec, SIZE)
    cfg = TrackerConfig.from_dict({**tiny_tracker(seed), "fps": 25.0})
    first = Tracker(cams, "auto", cfg)
    fwd = track_observations(first, seq)
    back = track_observations(Tracker(cams, "auto", cfg), seq[::-1])[::-1]
    return rec, seq, fwd, back, first.body, first.appearance


def test_merge_takes_the_lower_fitness_of_each_frame(rec_dir):
    rec, seq, fwd, back, _, _ = _passes(rec_dir)
    assert [e.frame for e in fwd] == [e.frame for e in back] == list(range(8))
    # the backward pass started on the last frame: its first estimate is there
    assert back[-1].tracking_state == "initializing" and fwd[0].tracking_state == "initializing"
    merged = merge_by_fitness(fwd, back)
    fit = np.array([[a.fitness, b.fitness] for a, b in zip(fwd, back)])
    np.testing.assert_array_equal([m.fitness for m in merged], fit.min(axis=1))
    assert any(m is b for m, b in zip(merged, back)) and any(m is a for m, a in zip(merged, fwd))
    accs = [accuracy_of(rec, [e.frame for e in p], [e.joints for e in p]) for p in (fwd, back, merged)]
    assert all(a.frames == 8 and np.isfinite(a.mean_mm) for a in accs)
    with pytest.raises(ValueError, match="different frames"):
        merge_by_fitness(fwd, back[1:])


def test_a_backward_pass_with_hints_adopts_the_better_forward_estimates(rec_dir):
    # the passes of these tiny swarms disagree on some frame for some seeds: the first seed whose
    # hinted backward pass takes a forward estimate shows the adoption
    adopted = False
    for seed in range(1, 9):
        rec, seq, fwd, back, _, _ = _passes(rec_dir, seed=seed)
        cams = tracking_cameras(rec, SIZE)
        cfg = TrackerConfig.from_dict({**tiny_tracker(2), "fps": 25.0})
        hinted = track_observations(Tracker(cams, "auto", cfg), seq[::-1], fwd[::-1])[::-1]
        # wherever the forward pass was tracking, the hinted backward pass fits at least as well
        for f, h in zip(fwd, hinted):
            if f.tracking_state == "tracking":
                assert h.fitness <= f.fitness
        if any(h is f for f, h in zip(fwd, hinted)):
            adopted = True
            break
    assert adopted
    with pytest.raises(ValueError, match="hint 0 is frame"):
        track_observations(Tracker(cams, "auto", cfg), seq[::-1], fwd)


def test_sweep_runs_resumes_and_summarises(rec_dir, tmp_path, capsys):
    mod = _sweep_module()
    out = tmp_path / "sweep.jsonl"
    tiny = {k: v for k, v in tiny_tracker(0).items() if k != "seed"}
    runs = ["--run", "one=" + json.dumps({"tracker": tiny, "processing": {"tracking_size": list(SIZE)}}),
            "--run", "two=" + json.dumps({"tracker": tiny, "processing": {"tracking_size": list(SIZE)}, "passes": 2})]
    assert mod.main([str(rec_dir), "--out", str(out), "--seeds", "1-2", *runs]) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert sorted((r["label"], r["seed"]) for r in rows) == [("one", 1), ("one", 2), ("two", 1), ("two", 2)]
    for r in rows:
        assert r["frames"] == 8 and r["device"] == "cpu"
        assert 0 < r["forward"]["mean_mm"] < 2000
        assert set(r["forward"]["per_joint_mm"]) >= {"pelvis", "l_wrist"}
    # the same seed and configuration give the same forward pass, whichever run it belongs to
    by = {(r["label"], r["seed"]): r for r in rows}
    assert by["one", 1]["forward"] == by["two", 1]["forward"]
    for s in (1, 2):
        two = by["two", s]
        assert two["merged"]["mean_fitness"] <= min(two["forward"]["mean_fitness"], two["backward"]["mean_fitness"]) + 1e-5
    # resumed: nothing done twice, only the new seed runs
    assert mod.main([str(rec_dir), "--out", str(out), "--seeds", "1-3", *runs[:2]]) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == 5 and rows[-1]["label"] == "one" and rows[-1]["seed"] == 3
    capsys.readouterr()
    assert mod.main([str(rec_dir), "--out", str(out), "--summary"]) == 0
    table = capsys.readouterr().out
    assert "| one | forward | 3 |" in table and "| two | merged | 2 |" in table


def test_sweep_deadline_and_bad_runs(rec_dir, tmp_path, capsys):
    mod = _sweep_module()
    out = tmp_path / "sweep.jsonl"
    task = {"label": "x", "seed": 1, "spec": {}, "recording": str(rec_dir), "frames": 2, "device": "cpu",
            "deadline": 1.0}    # long past
    assert mod.run_one(task) == {"label": "x", "seed": 1, "spec": {}, "skipped": True}
    for bad, msg in (("x={", "--run x: invalid JSON"), ('x={"trackr": {}}', "keys among tracker"),
                     ('x={"passes": 4}', "passes 1, 2 or 3"), ("nolabel", "LABEL=JSON")):
        with pytest.raises(SystemExit):
            mod.main([str(rec_dir), "--out", str(out), "--run", bad])
        assert msg in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("images", [False, True])
def test_observation_store_gives_back_the_observations_exactly(rec_dir, tmp_path, images):
    from trackerd.track.offline import ObservationStore
    rec = Recording.open(rec_dir)
    proc = ProcessingConfig(tracking_size=SIZE, edge_method="silhouette+canny")   # edges of 0, 1 and 255
    seq = [(i, obs) for i, _, obs, _ in recording_observations(rec, proc)]
    store = ObservationStore(tmp_path, (SIZE[1], SIZE[0]), proc.distance_max, images=images)
    for i, obs in seq:
        store.append(i, obs)
    back = list(store.reversed())
    assert [i for i, _ in back] == [i for i, _ in seq][::-1]
    for (i, obs), (j, got) in zip(seq, back[::-1]):
        for o, g in zip(obs, got):
            assert g.valid == o.valid
            np.testing.assert_array_equal(g.silhouette != 0, o.silhouette != 0)
            np.testing.assert_array_equal(g.edges != 0, o.edges != 0)
            np.testing.assert_array_equal(g.distance, o.distance)
            if images:      # the appearance term's colour images, for a backward pass
                np.testing.assert_array_equal(g.image, o.image)
            else:
                assert g.image is None
    store.close()
    assert not list(tmp_path.iterdir())        # the temporary file is gone


def test_two_pass_tracking_writes_the_merged_estimates(rec_dir, tmp_path):
    from trackerd.track.offline import track_recording
    rec, seq, fwd, _, body, colours = _passes(rec_dir)
    cams = tracking_cameras(rec, SIZE)
    cfg = TrackerConfig.from_dict({**tiny_tracker(1), "fps": 25.0})
    starter = Tracker(cams, "auto", cfg)
    # the forward track's colours go on into the backward pass (appearance on by default)
    assert colours is not None
    back, want = backward_pass(starter, fwd, seq[::-1], body=body, appearance=colours)
    # the backward pass began where the forward one ended: no automatic start of its own
    assert back[-1].tracking_state == "tracking" and starter.body == body
    assert want == merge_by_fitness(fwd, back)
    out = tmp_path / "poses.jsonl"
    summary = track_recording(rec, out, cfg, ProcessingConfig(tracking_size=SIZE), progress=False, passes=2)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["frame"] for r in rows] == list(range(8))
    # the backward pass read its observations back from the store: the same estimates as in memory
    for r, w, f in zip(rows, want, fwd):
        np.testing.assert_allclose(r["state"], w.state, atol=1e-6)
        assert r["pass"] == ("forward" if w is f else "backward")
    assert summary["states"]["from_backward"] == sum(r["pass"] == "backward" for r in rows)
    assert [p.name for p in tmp_path.iterdir()] == ["poses.jsonl"]   # no store or .tmp left behind
    with pytest.raises(ValueError, match="passes must be 1 or 2"):
        track_recording(rec, out, cfg, passes=3)


def test_summary_flags_tracks_that_do_not_depend_on_the_seed(tmp_path):
    """Rows of a sweep in which the swarm's random numbers did not depend on the seed (every seed of
    a label after a process's first run gave the same track, as a CUDA stream race in the engine's
    set-up once did): the summary names those seeds; rows of a healthy sweep raise no warning, even
    where two seeds share a mean error by chance but not the fitness."""
    mod = _sweep_module()

    def row(label, seed, mm, fitness):
        return {"label": label, "seed": seed, "spec": {}, "seconds": 1.0,
                "forward": {"mean_mm": mm, "after_mean_mm": mm, "after_max_mm": mm, "after_over_100": 0.0,
                            "mean_fitness": fitness}}

    broken = [row("reset4", s, 236.47, 0.36018) for s in range(1, 13)]
    broken += [row("swap8", 1, 61.2, 0.2301)] + [row("swap8", s, 88.05, 0.2534) for s in range(2, 13)]
    broken += [row("default", s, 50.0 + s, 0.2 + s / 1000) for s in range(1, 13)]
    healthy = [row("reset4", s, 50.0 + s, 0.2 + s / 1000) for s in range(1, 13)]
    healthy += [row("swap8", 1, 55.0, 0.21), row("swap8", 2, 55.0, 0.22)]
    before, after = tmp_path / "broken.jsonl", tmp_path / "healthy.jsonl"
    for path, rows in ((before, broken), (after, healthy)):
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    before, after = mod.load_done(before), mod.load_done(after)
    assert len(before) == 36 and len(after) == 14
    flagged = mod.seed_independent(before)
    assert flagged == {"reset4": list(range(1, 13)), "swap8": list(range(2, 13))}
    assert mod.seed_independent(after) == {}
    assert "WARNING: different seeds gave the same forward track" in mod.summarize(before)
    assert "reset4 (seeds 1, 2, 3" in mod.summarize(before)
    assert "WARNING" not in mod.summarize(after)


def test_grid_cells_and_plot_from_sweep_rows(tmp_path, capsys):
    """The Fig. 10 grid of a sweep: cells by the rows' particles and iterations (the default label is
    300 x 10), other labels left out; --summary --plot-grid draws it."""
    mod = _sweep_module()

    def row(label, seed, mm, tracker=None):
        return {"label": label, "seed": seed, "spec": {"tracker": tracker} if tracker else {},
                "forward": {"mean_mm": mm, "after_mean_mm": mm, "after_max_mm": mm, "after_over_100": 0.0,
                            "mean_fitness": 0.1 + mm / 1000}, "seconds": 1.0}

    rows = [row("default", 1, 50.0), row("default", 2, 60.0), row("other", 1, 10.0, {"iterations": 5}),
            row("grid_p100_i5", 1, 120.0, {"particles": 100, "iterations": 5}),
            row("grid_p100_i20", 1, 70.0, {"particles": 100, "iterations": 20}),
            row("grid_p1000_i10", 3, 40.0, {"particles": 1000})]
    assert mod.grid_cells(rows) == {(300, 10): [50.0, 60.0], (100, 5): [120.0], (100, 20): [70.0],
                                    (1000, 10): [40.0]}
    out = tmp_path / "sweep.jsonl"
    out.write_text("".join(json.dumps(r) + "\n" for r in rows))
    png = tmp_path / "grid.png"
    assert mod.main(["rec", "--out", str(out), "--summary", "--plot-grid", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10000
    assert f"wrote {png}" in capsys.readouterr().out
    (tmp_path / "none.jsonl").write_text(json.dumps(row("other", 1, 10.0)) + "\n")
    with pytest.raises(SystemExit, match="no rows labelled grid_"):
        mod.main(["rec", "--out", str(tmp_path / "none.jsonl"), "--summary", "--plot-grid", str(png)])


def test_sweep_on_the_batch_runners_worker_processes(rec_dir, tmp_path, monkeypatch):
    """--workers 2 runs on trackerd batch's local runner: the same rows as one after another here."""
    monkeypatch.syspath_prepend(str(ROOT / "scripts"))     # the workers import the script by name
    import accuracy_sweep as mod
    tiny = {k: v for k, v in tiny_tracker(0).items() if k != "seed"}
    run = ["--run", "one=" + json.dumps({"tracker": tiny, "processing": {"tracking_size": list(SIZE)}})]
    rows = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}.jsonl"
        assert mod.main([str(rec_dir), "--out", str(out), "--seeds", "1-2", "--frames", "3", "--workers",
                         str(workers), *run]) == 0
        rows[workers] = {r["seed"]: (r["forward"], r["frames"]) for r in map(json.loads, out.read_text().splitlines())}
    assert sorted(rows[2]) == [1, 2] and rows[2] == rows[1]
