"""Observations rendered straight from the body model (no image pipeline) for tracker tests."""
import cv2
import numpy as np

from trackerd.track import reference as ref
from trackerd.bench.pso import bench_rig
from trackerd.model.body import neutral_pose
from trackerd.records import Observation


def model_observations(state, body, cams, dmax=15.0):
    q, ok = ref.project_trapezoids(state, body, cams)
    out = []
    for c, cam in enumerate(cams):
        sil = ref.model_mask(q[0, c], ok[0, c], cam.width, cam.height)[0].astype(np.uint8)
        edge = sil - cv2.erode(sil, np.ones((3, 3), np.uint8))
        d = np.clip(cv2.distanceTransform((1 - edge).astype(np.uint8), cv2.DIST_L2, 3) / dmax, 0, 1)
        out.append(Observation(sil, edge, d.astype(np.float32)))
    return out


def walking_pose(body, t, x0=0.0, y0=0.1, yaw=0.8):
    """A simple walk-in-place-while-drifting motion (arms and legs swinging at 1 Hz)."""
    s = neutral_pose(body, x0 + 0.3 * t, y0, yaw)
    w = 2 * np.pi * t
    s[10], s[14] = 0.5 * np.sin(w), -0.5 * np.sin(w)
    s[18], s[22] = 0.4 * np.sin(w), -0.4 * np.sin(w)
    s[21], s[25] = 0.3 + 0.3 * np.sin(w + 1), 0.3 + 0.3 * np.sin(w + 2)
    s[13] = 0.6
    return s


def rig(n=4, w=240, h=135):
    return bench_rig(n, w, h)
