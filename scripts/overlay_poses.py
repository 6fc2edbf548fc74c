#!/usr/bin/env python3
"""Overlay tracked poses on a recording's camera images: the projected model (the 11 trapezoids the
fitness scores), the skeleton, and, when the recording has ground truth, the true skeleton.

    python scripts/overlay_poses.py RECORDING poses.jsonl --frames 10,40,70 --out overlay.png
"""
import argparse
import json

import cv2
import numpy as np

from trackerd.track import reference as ref
from trackerd.model.body import BONES, JOINTS, get_body
from trackerd.formats.recording import Recording


def draw(img, cam, body, state, joints, gt=None, color=(0, 220, 255)):
    q, ok = ref.project_trapezoids(state, body, [cam])
    for s in range(q.shape[2]):
        if ok[0, 0, s]:
            cv2.polylines(img, [np.round(q[0, 0, s]).astype(np.int32)], True, color, 1, cv2.LINE_AA)
    for pts, col in (((gt, (0, 255, 0)) if gt is not None else (None, None)), (joints, (0, 0, 255))):
        if pts is None:
            continue
        uv = cam.project(pts)
        for a, b in BONES:
            cv2.line(img, tuple(np.round(uv[a]).astype(int)), tuple(np.round(uv[b]).astype(int)), col, 1, cv2.LINE_AA)
    return img


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("recording")
    ap.add_argument("poses")
    ap.add_argument("--frames", default="10,40,70")
    ap.add_argument("--out", default="overlay.png")
    a = ap.parse_args()
    rec = Recording.open(a.recording)
    poses = {r["frame"]: r for r in map(json.loads, open(a.poses)) if r.get("frame") is not None}
    gt = rec.ground_truth_joints() if rec.has_ground_truth else None
    want = [int(f) for f in a.frames.split(",")]
    rows = []
    for i, images in enumerate(rec.iter_frames(0, max(want) + 1)):
        if i not in want or i not in poses:
            continue
        r = poses[i]
        body = get_body(r["body"] or "medium")
        state = np.array(r["state"])
        joints = np.array([r["joints"][j] for j in JOINTS])
        tiles = []
        for cam, img in zip(rec.cameras, images):
            tile = draw(img.copy(), cam, body, state, joints, None if gt is None else gt[i])
            cv2.putText(tile, f"{cam.name} frame {i} fit {r['fitness']:.3f}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX,
                        0.45, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
        rows.append(np.hstack(tiles))
    cv2.imwrite(a.out, np.vstack(rows))
    print(a.out)


if __name__ == "__main__":
    main()
