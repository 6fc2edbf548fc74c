"""scripts/diagnose_track.py on a small synthetic recording: fitness of the track against the truth,
and silhouette recall per cone."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from trackerd.model.body import DOF_INDEX
from trackerd.formats.recording import Recording
from trackerd.sim.synth import synthesize

ROOT = Path(__file__).resolve().parent.parent
CLIP = ROOT / "trackerd" / "data" / "cmu_131_01.bvh"


@pytest.fixture(scope="module")
def rec_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("diag") / "rec"
    synthesize(CLIP, out, cameras=3, size=(256, 144), fps=25, frames=3, start=2.0, seed=2, fmt="png", shadow=0.0)
    return out


def _run(*args):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "diagnose_track.py"), *map(str, args)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def test_fitness_tells_a_wrong_arm_from_the_truth(rec_dir, tmp_path):
    truth = Recording.open(rec_dir).ground_truth_states()
    poses = tmp_path / "poses.jsonl"
    d0 = DOF_INDEX["r_shoulder_flex"]
    with open(poses, "w") as fh:
        for f, s in enumerate(truth):
            wrong = s.copy()
            wrong[d0:d0 + 4] = [1.5, 1.2, 0.0, 1.5]      # the right arm somewhere else
            fh.write(json.dumps({"frame": f, "state": wrong.tolist(), "body": "medium"}) + "\n")
    out = _run("fitness", rec_dir, poses, "--frames", "1,2", "--body", "recording", "--json",
               "--tracker", '{"particles": 40, "iterations": 2}')
    rows = [json.loads(l) for l in out.splitlines() if l.startswith("{")]
    assert [r["frame"] for r in rows] == [1, 2]
    for r in rows:
        assert r["truth"] < r["track"] - 0.01                  # the wrong arm costs fitness
        assert r["track_true_right_arm"] == pytest.approx(r["truth"], abs=1e-6)   # putting it back is the truth
        assert r["track_true_left_arm"] == pytest.approx(r["track"], abs=0.002)
        assert r["track_error_mm"] > 10                       # one arm off: about 15 mm over 16 joints


def test_recall_covers_every_cone_and_the_silhouette_outside_the_model(rec_dir):
    out = _run("recall", rec_dir, "--step", "1").splitlines()
    cones = dict(zip(out[0].split()[::2], map(float, out[0].split()[1::2])))
    assert len(cones) == 11 and cones["torso"] > 0.9 and all(0.0 <= v <= 1.0 for v in cones.values())
    outside = float(out[1].split(": ")[1])
    assert 0.0 <= outside < 0.15


def test_sensitivity_rises_away_from_the_truth(rec_dir):
    out = _run("sensitivity", rec_dir, "--frames", "1", "--dofs", "torso_flex,root_x", "--offsets=-0.4,0.4",
               "--tracker", '{"particles": 8, "iterations": 2}').splitlines()
    rows = [l for l in out if l.startswith("frame 1 ")]
    assert len(rows) == 2
    for row in rows:
        rises = [float(v) for v in row.split("rise ")[1].split(" |")[0].split()]
        shifts = [float(v) for v in row.split("shift mm ")[1].split()]
        assert len(rises) == 2 == len(shifts) and sum(s > 5 for s in shifts) >= 1
        for r, sh in zip(rises, shifts):
            # the truth fits best; an offset past a joint limit is clipped to the truth itself
            assert r > 0.01 if sh > 5 else abs(r) < 1e-6
    summary = dict(p.rsplit(" ", 1) for p in out[-1].split(": ", 1)[1].split(", "))
    assert set(summary) == {"torso_flex", "root_x"} and all(float(v) > 0 for v in summary.values())


def test_drift_tracks_from_the_truth_and_reports_the_shortfall(rec_dir):
    out = _run("drift", rec_dir, "--frames", "2", "--steps", "1", "--seeds", "1,2", "--json",
               "--tracker", '{"particles": 40, "iterations": 4}').splitlines()
    rows = [json.loads(l) for l in out if l.startswith("{")]
    assert [(r["seed"], r["frame"]) for r in rows] == [(1, 2), (2, 2)]
    for r in rows:
        assert 0.0 < r["error_mm"] < 60.0                 # one frame from the truth stays near it
        assert 0.0 < r["truth_fitness"] < 1.0 and 0.0 < r["fitness"] < 1.0
        assert r["mean_error_mm"] == pytest.approx(r["error_mm"])      # one frame: its mean is itself
        gain = r["gain_with_true_part"]
        assert set(gain) == {"trunk", "left arm", "right arm", "left leg", "right leg"}
        assert all(np.isfinite(v) and abs(v) < 0.5 for v in gain.values())
    assert out[-1].startswith("drift over 1 frames: mean error ")
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "diagnose_track.py"), "drift", str(rec_dir),
                          "--frames", "1", "--steps", "1"], capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "--frames" in bad.stderr
