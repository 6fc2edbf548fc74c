"""Calibration accuracy on a synthetic rig: cameras around the volume, a ChArUco board projected through
them at many moments (corner noise, partial views, one moment on the floor), intrinsics from close-ups
of each camera, then the bundle adjustment; prints each camera's error against the truth.

    PYTHONPATH=. python scripts/calib_synthetic.py [--cameras 8] [--moments 80] [--noise 0.1] [--seed 1]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from trackerd.calibrate.boards import parse_board
from trackerd.calibrate.extrinsics import calibrate_extrinsics, rotation_angle_deg
from trackerd.calibrate.intrinsics import calibrate_intrinsics
from trackerd.calibrate.synthetic import board_session, rig_around


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, default=8)
    ap.add_argument("--moments", type=int, default=80)
    ap.add_argument("--closeups", type=int, default=20, help="views per camera for its intrinsics")
    ap.add_argument("--noise", type=float, default=0.1, help="corner noise, px per coordinate")
    ap.add_argument("--board", default="charuco:7x5:0.1:0.075:4X4_50")
    ap.add_argument("--fixed-intrinsics", action="store_true", help="keep the close-ups' intrinsics in the adjustment")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    board = parse_board(a.board)
    cams = rig_around(a.cameras, rng)
    session = board_session(cams, board, rng, moments=a.moments, closeups=a.closeups, noise_px=a.noise)
    start = [calibrate_intrinsics(c.name, board, session.closeups[c.name], c.size).camera for c in cams]
    t = time.perf_counter()
    res = calibrate_extrinsics(start, board, session.views, origin="floor", floor_key=session.floor_key,
                               fix_intrinsics=a.fixed_intrinsics)
    dt = time.perf_counter() - t
    print(f"{a.cameras} cameras, {len(res.sets)} moments, noise {a.noise} px, bundle adjustment {dt:.1f} s "
          f"({res.nfev} evaluations)")
    print(f"{'camera':<7} {'views':>5} {'start f %':>9} {'f %':>7} {'pp px':>6} {'centre mm':>9} {'angle deg':>9} {'RMS px':>6}")
    for c, s0, e in zip(cams, start, res.cameras):
        print(f"{c.name:<7} {res.views[c.name]:>5} {100 * (s0.K[0, 0] / c.K[0, 0] - 1):>+9.3f} "
              f"{100 * (e.K[0, 0] / c.K[0, 0] - 1):>+7.3f} {np.abs(e.K[:2, 2] - c.K[:2, 2]).max():>6.2f} "
              f"{1000 * np.linalg.norm(c.center - e.center):>9.2f} {rotation_angle_deg(c.R @ e.R.T):>9.3f} "
              f"{res.rms[c.name]:>6.3f}")


if __name__ == "__main__":
    main()
