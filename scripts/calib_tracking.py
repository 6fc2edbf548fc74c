"""Does a computed calibration track as well as the true one? A synthetic recording (trackerd synth) is
tracked twice: with its true calibration and with one computed by trackerd.calibrate from a ChArUco
board projected through its cameras (0.1 px corner noise, partial views, close-ups for the intrinsics,
one moment on the floor for the world frame, bundle adjustment refining the intrinsics). Prints the
calibration's errors, both tracks' joint errors against the ground truth and their distance from each
other (same seed).

    PYTHONPATH=. python scripts/calib_tracking.py --out /tmp/calib_tracking [--frames 50] [--particles 300]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import yaml

from trackerd import cli
from trackerd.calibrate.boards import parse_board
from trackerd.calibrate.extrinsics import calibrate_extrinsics, rotation_angle_deg
from trackerd.calibrate.intrinsics import calibrate_intrinsics
from trackerd.calibrate.synthetic import board_session
from trackerd.formats.calibration import load_calibration, save_calibration
from trackerd.outputs.export import read_poses

BVH = Path(__file__).resolve().parent.parent / "trackerd" / "data" / "cmu_131_01.bvh"


def computed_calibration(cams, board, rng, moments: int, noise: float):
    session = board_session(cams, board, rng, moments=moments, noise_px=noise, spread=(1.0, 1.0, 0.5))
    start = [calibrate_intrinsics(c.name, board, session.closeups[c.name], c.size).camera for c in cams]
    return calibrate_extrinsics(start, board, session.views, origin="floor", floor_key=session.floor_key,
                                fix_intrinsics=False).cameras


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--size", default="480x270")
    ap.add_argument("--particles", type=int, default=300)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--board", default="charuco:7x5:0.1:0.075:4X4_50")
    ap.add_argument("--moments", type=int, default=80)
    ap.add_argument("--noise", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    rec = a.out / "recording"
    if not (rec / "manifest.yaml").is_file():
        assert cli.main(["synth", "--out", str(rec), "--cameras", str(a.cameras), "--size", a.size,
                         "--frames", str(a.frames), "--motion", str(BVH)]) == 0
    truth = load_calibration(rec / "calibration.toml")
    cams = computed_calibration(truth, parse_board(a.board), np.random.default_rng(a.seed), a.moments, a.noise)
    save_calibration(cams, rec / "calibration_computed.toml")
    doc = yaml.safe_load((rec / "manifest.yaml").read_text())
    doc["calibration"] = "calibration_computed.toml"
    (rec / "manifest_computed.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    print("calibration: camera, focal %, principal point px, centre mm, angle deg")
    for t, c in zip(truth, cams):
        print(f"  {t.name}: {100 * (c.K[0, 0] / t.K[0, 0] - 1):+.3f} %  {np.abs(c.K[:2, 2] - t.K[:2, 2]).max():.2f} px  "
              f"{1000 * np.linalg.norm(t.center - c.center):.2f} mm  {rotation_angle_deg(t.R @ c.R.T):.3f} deg")
    tracks, errs = {}, {}
    for name, manifest in (("true", rec / "manifest.yaml"), ("computed", rec / "manifest_computed.yaml")):
        out = a.out / f"poses_{name}.jsonl"
        assert cli.main(["track", str(manifest), "--out", str(out), "--particles", str(a.particles), "--iterations",
                         str(a.iterations), "--seed", "0", "--quiet"]) == 0
        assert cli.main(["eval", str(manifest), str(out), "--json", str(a.out / f"eval_{name}.json")]) == 0
        errs[name] = json.loads((a.out / f"eval_{name}.json").read_text())
        tracks[name] = read_poses(out).joints
    d = 1000 * np.linalg.norm(tracks["true"] - tracks["computed"], axis=-1)
    print(f"mean joint error against the ground truth: true calibration {errs['true']['mean_mm']:.2f} mm, "
          f"computed {errs['computed']['mean_mm']:.2f} mm")
    print(f"the two tracks: mean joint distance {np.nanmean(d):.2f} mm, median {np.nanmedian(d):.2f} mm")


if __name__ == "__main__":
    main()
