"""``trackerd bench accuracy``: the design and its split, the suite end to end on a tiny setting
(one clip, 8 frames, 2 seeds, a tiny swarm, CPU), its cache and its scores against ``trackerd eval``."""
from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from tiny import tiny_tracker  # noqa: E402

from trackerd.bench.accuracy import (DESIGN, PALETTE, SPLITS, SuiteSettings, design, find_mocap,  # noqa: E402
                                     parse_seeds, render_seed)
from trackerd.cli import EXIT_INPUT, main  # noqa: E402
from trackerd.errors import ConfigError  # noqa: E402
from trackerd.formats.recording import Recording  # noqa: E402
from trackerd.track.offline import CORE_JOINTS, evaluate, track_recording  # noqa: E402
from trackerd.track.config import TrackerConfig  # noqa: E402

try:
    MOCAP = find_mocap()
except ConfigError:
    MOCAP = None
needs_mocap = pytest.mark.skipif(MOCAP is None, reason="the CMU clips (shared/data/mocap) are not here")

TINY = {k: v for k, v in tiny_tracker(0).items() if k != "seed"}
SUITE = ["bench", "accuracy", "--clips", "cmu_131_02", "--frames", "8", "--seeds", "1-2", "--size", "96x54",
         "--cameras", "3", "--format", "png", "--subjects", "mocap,tall", "--layouts", "ring,arc",
         "--tracker", json.dumps(TINY)]


def test_design_and_split():
    combos = design()
    assert {c.clip for c in combos} == {"cmu_131_01", "cmu_131_02", "cmu_131_03"}
    assert {c.renderer for c in combos} == {"cones", "capsules"}
    assert {c.split for c in combos} == set(SPLITS)
    for renderer in ("cones", "capsules"):
        rows = [d for d in DESIGN if d[0] == renderer]
        tuned = {d[1:4] for d in rows if d[4] == "tuning"}
        held = {d[1:4] for d in rows if d[4] == "held-aside"}
        assert held and not held & tuned
        # every subject, clothing and layout a held-aside combination uses is also tuned on
        for k in range(3):
            assert {h[k] for h in held} <= {t[k] for t in tuned}
        assert len({t[2] for t in tuned}) >= 2            # at least two camera layouts
    assert all(d[2] == PALETTE for d in DESIGN if d[0] == "cones")
    assert len({render_seed(c) for c in combos}) == len(combos)
    assert [c.split for c in design(split="held-aside")] == ["held-aside"] * len(design(split="held-aside"))
    assert parse_seeds("1-3,7") == [1, 2, 3, 7]
    for bad in ("", "x", "3-1"):
        with pytest.raises(ConfigError):
            parse_seeds(bad)
    with pytest.raises(ConfigError):
        design(split="train")
    with pytest.raises(ConfigError):
        design(subjects=["nobody"])


@pytest.mark.parametrize("args, option", [
    (["--split", "train"], "--split"),
    (["--seeds", "many"], "--seeds"),
    (["--renderers", "mesh"], "--renderers"),
    (["--layouts", "circle"], "--layouts"),
    (["--cameras", "9"], "--cameras"),
    (["--size", "big"], "--size"),
    (["--tracker", "{particles"], "--tracker"),
    (["--tracker", '{"advanced": {"init_round": 1}}'], "init_round"),
    (["--clips", "cmu_999_01"], "--clips"),
    (["--mocap", "/nonexistent"], "--mocap"),
    (["--workers", "0"], "--workers"),
])
def test_bad_options_exit_78_naming_the_option(tmp_path, args, option, capsys):
    rc = main(["bench", "accuracy", "--frames", "4", "--renders", str(tmp_path / "r"), "--json",
               str(tmp_path / "a.json"), *args])
    assert rc == EXIT_INPUT
    err = capsys.readouterr().err
    assert option in err and "expected" in err, err
    assert not (tmp_path / "a.json").exists()


@needs_mocap
def test_suite_end_to_end_tiny(tmp_path, capsys):
    renders, out = tmp_path / "renders", tmp_path / "acc.json"
    rc = main([*SUITE, "--renders", str(renders), "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "### cmu_131_02, capsules renderer" in text and "### cmu_131_02, cones renderer" in text
    assert "| **all held-aside** |" in text
    doc = json.loads(out.read_text())
    assert doc["complete"] and doc["settings"]["seeds"] == [1, 2] and doc["settings"]["frames"] == 8
    names = {d["name"] for d in doc["design"]}
    assert names == {"cmu_131_02/capsules/mocap/plain/ring", "cmu_131_02/capsules/mocap/camouflage/arc",
                     "cmu_131_02/capsules/tall/plain/arc", "cmu_131_02/cones/mocap/palette/ring",
                     "cmu_131_02/cones/tall/palette/arc"}
    assert [(t["clip"], t["renderer"]) for t in doc["tables"]] == [("cmu_131_02", "capsules"), ("cmu_131_02", "cones")]
    runs = doc["runs"]
    assert len(runs) == 10 and {r["seed"] for r in runs} == {1, 2}
    for t in doc["tables"]:
        for row in t["rows"]:
            mine = [r for r in runs if r["combination"] == row["combination"]]
            assert row["seeds"] == [1, 2] and row["runs"] == 2
            assert row["core_mean_mm"] == pytest.approx(statistics.fmean(r["core_mean_mm"] for r in mine), abs=0.01)
            assert row["worst"]["core_mean_mm"] == max(r["core_mean_mm"] for r in mine)
            assert set(row["per_joint_mm"]) == set(CORE_JOINTS)
            assert 0.0 <= row["core_over_100mm"] <= 1.0
        held = [r for r in runs if r["split"] == "held-aside" and r["combination"].split("/")[1] == t["renderer"]]
        assert t["splits"]["held-aside"]["runs"] == len(held) == 2
    assert doc["splits"]["tuning"]["runs"] == 6 and doc["splits"]["held-aside"]["runs"] == 4
    # the renders are the synth's recordings: capsule ground truth from the skeleton, no model body
    caps = Recording.open(renders / next(r["render"] for r in runs if "/capsules/" in r["combination"]))
    assert caps.info["body_render"] == "capsules" and caps.body() is None and caps.frames == 8

    # the scores are trackerd eval's: track one render with that run's settings, evaluate it
    run = next(r for r in runs if r["combination"] == "cmu_131_02/capsules/tall/plain/arc" and r["seed"] == 2)
    folder = renders / run["render"]
    cfg = TrackerConfig.from_dict({**TINY, "seed": 2, "fps": 25.0})
    from trackerd.imaging.processing import ProcessingConfig
    from trackerd.track.offline import default_tracking_size
    rec = Recording.open(folder)
    proc = ProcessingConfig.from_dict({"tracking_size": default_tracking_size(rec), "background": "plate"})
    track_recording(rec, tmp_path / "poses.jsonl", cfg, proc, progress=False)
    acc = evaluate(folder, tmp_path / "poses.jsonl")
    assert run["core_mean_mm"] == pytest.approx(acc.core_mean_mm, abs=1e-3)
    assert run["core_over_100mm"] == pytest.approx(acc.core_over_100mm, abs=1e-5)

    # a second suite renders and tracks nothing: the cache and the runs file answer it
    stamps = {p: p.stat().st_mtime_ns for p in renders.rglob("manifest.yaml")}
    lines = (tmp_path / "acc.json.runs.jsonl").read_text().splitlines()
    rc = main([*SUITE, "--renders", str(renders), "--json", str(out)])
    assert rc == 0 and "10 runs, complete" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in renders.rglob("manifest.yaml")} == stamps
    assert (tmp_path / "acc.json.runs.jsonl").read_text().splitlines() == lines
    assert json.loads(out.read_text())["runs"] == runs


def test_settings_keys():
    a, b = SuiteSettings(), SuiteSettings(particles=500)
    assert a.track_key() != b.track_key()
    c = design(["cmu_131_01"])[0]
    assert a.render_key(c) == b.render_key(c) != SuiteSettings(frames=10).render_key(c)
    with pytest.raises(ConfigError):
        SuiteSettings(cameras=0).validate()


def test_core_joint_scores(tmp_path):
    """The 13-joint mean and the share of their positions over 100 mm, from accuracy_of."""
    import numpy as np

    from trackerd.model.body import JOINT_INDEX
    from trackerd.sim.synth import synthesize
    from trackerd.track.offline import accuracy_of
    clip = Path(__file__).resolve().parent.parent / "trackerd" / "data" / "cmu_131_01.bvh"
    res = synthesize(clip, tmp_path / "r", cameras=1, size=(64, 36), frames=4, fmt="png", body_render="capsules")
    rec = Recording.open(res.folder)
    gt = rec.ground_truth_joints()
    est = gt.copy()
    est[:, JOINT_INDEX["head_top"], 2] += 0.5               # not one of the 13
    est[:2, JOINT_INDEX["l_wrist"], 0] += 0.15               # 150 mm in two of the four frames
    acc = accuracy_of(rec, range(4), est)
    assert acc.core_mean_mm == pytest.approx(150.0 * 2 / (4 * 13))
    assert acc.core_over_100mm == pytest.approx(2 / (4 * 13))
    assert acc.mean_mm == pytest.approx((500.0 * 4 + 150.0 * 2) / (4 * 16))
    assert acc.to_dict()["core_joints"] == CORE_JOINTS and len(CORE_JOINTS) == 13
    assert np.isclose(acc.per_joint_mm["l_wrist"], 75.0)
