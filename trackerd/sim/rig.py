"""Camera rigs of synthetic recordings: where the cameras stand and how they are calibrated.

Every layout (:data:`LAYOUTS`, ``trackerd synth --layout NAME``) aims each camera at the capture
volume with seeded jitter of position, aim point and roll, gives it a small radial distortion (k1 in
+-0.05) and the largest focal length that keeps the whole motion (``points``) inside the image with
a 6 % margin, within a 45-100 degree horizontal field of view:

* ``ring``: evenly spaced on a ring (``radius``, ``cam_height``) around the volume (:func:`make_rig`).
* ``arc``: a half ring on the +x side of the volume, from -80 to +80 degrees of azimuth (a frontal
  arc: no camera behind the volume).
* ``corners``: high up (2.7 m) in the four corners of a square around the volume at ``radius``,
  then the middles of its sides (at most 8 cameras), looking down at the volume.
* ``mixed``: a ring whose cameras alternate low (0.9 m) and high (2.6 m), nearer (0.85 ``radius``)
  and farther (1.15 ``radius``).
"""
from __future__ import annotations

import numpy as np

from trackerd.errors import ConfigError
from trackerd.model.camera import Camera, rodrigues

__all__ = ["VOLUME_CENTRE", "LAYOUTS", "make_rig", "make_layout"]

VOLUME_CENTRE = np.array([0.0, 0.0, 1.0])
LAYOUTS = {
    "ring": "evenly spaced on a ring around the volume, all at about the same height",
    "arc": "a half ring on one side of the volume (-80..+80 degrees), none behind it",
    "corners": "high up (2.7 m) in the corners of a square around the volume, then the middles of its sides",
    "mixed": "a ring of cameras alternating low (0.9 m) and high (2.6 m), nearer and farther",
}
CORNER_HEIGHT = 2.7
MAX_CORNER_CAMERAS = 8


def _focal(points: np.ndarray, eye: np.ndarray, R: np.ndarray, k1: float, cx: float, cy: float,
           width: int, height: int) -> float:
    """The largest focal length (px) that keeps ``points`` inside the image with a 6 % margin."""
    Xc = (np.asarray(points).reshape(-1, 3) - eye) @ R.T
    z = np.maximum(Xc[:, 2], 0.3)
    x = np.abs(Xc[:, 0] / z).max()
    y = np.abs(Xc[:, 1] / z).max()
    margin = 0.94
    return min(margin * min(cx, width - 1 - cx) / max(x, 1e-6) / (1 + k1 * x * x if k1 > 0 else 1.0),
               margin * min(cy, height - 1 - cy) / max(y, 1e-6) / (1 + k1 * y * y if k1 > 0 else 1.0))


def make_rig(n: int, width: int, height: int, *, radius: float = 4.0, cam_height: float = 2.2,
             seed: int = 0, points: np.ndarray | None = None, fov_x: float | None = None,
             target: np.ndarray = VOLUME_CENTRE) -> list[Camera]:
    """``n`` cameras cam1..camN on a ring around ``target`` (the ``ring`` layout).

    ``points`` (..., 3): world points that must be in view (the motion); the focal length is the
    largest that keeps them inside the image with a 6% margin, within a 45-100 degree horizontal field
    of view. ``fov_x`` (degrees) fixes it instead.
    """
    if n < 1:
        raise ConfigError(None, "cameras", "at least 1 camera", n)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    cams = []
    for i in range(n):
        az = 2 * np.pi * i / n + np.radians(rng.uniform(-6.0, 6.0))
        eye = np.array([radius * np.cos(az), radius * np.sin(az), cam_height + rng.uniform(-0.1, 0.1)])
        aim = np.asarray(target, dtype=np.float64) + np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15),
                                                               rng.uniform(-0.1, 0.1)])
        cams.append(_aimed_camera(f"cam{i + 1}", eye, aim, rng, width, height, points, fov_x))
    return cams


def _aimed_camera(name: str, eye: np.ndarray, aim: np.ndarray, rng: np.random.Generator, width: int, height: int,
                  points: np.ndarray | None, fov_x: float | None) -> Camera:
    """A camera at ``eye`` looking at ``aim``, with roll, distortion and principal point drawn from
    ``rng`` (in this order) and the focal length of the module docstring."""
    c = Camera.looking_at(name, eye, aim, width, height, fov_x_deg=60.0)
    roll = np.radians(rng.uniform(-1.5, 1.5))
    R = rodrigues([0.0, 0.0, roll]) @ c.R
    k1 = float(rng.uniform(-0.05, 0.05))
    cx = (width - 1) / 2.0 + rng.uniform(-0.01, 0.01) * width
    cy = (height - 1) / 2.0 + rng.uniform(-0.01, 0.01) * height
    if fov_x is not None:
        f = 0.5 * width / np.tan(np.radians(fov_x) / 2)
    elif points is not None:
        f = _focal(points, eye, R, k1, cx, cy, width, height)
    else:
        f = 0.5 * width / np.tan(np.radians(70.0) / 2)
    f_min = 0.5 * width / np.tan(np.radians(100.0) / 2)
    f_max = 0.5 * width / np.tan(np.radians(45.0) / 2)
    f = float(np.clip(f, f_min, f_max))
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return Camera(name, width, height, K, [k1, 0, 0, 0, 0], R, -R @ eye).validate()


def _eyes(layout: str, n: int, radius: float, cam_height: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) camera positions of a layout other than ``ring`` (jittered by ``rng``)."""
    eyes = np.zeros((n, 3))
    for i in range(n):
        if layout == "arc":
            az = np.radians(-80.0 + 160.0 * i / max(n - 1, 1) + rng.uniform(-5.0, 5.0))
            r, z = radius * rng.uniform(0.95, 1.05), cam_height + rng.uniform(-0.25, 0.25)
        elif layout == "corners":
            az = np.radians(45.0 + 90.0 * i + rng.uniform(-3.0, 3.0)) if i < 4 else \
                np.radians(90.0 * (i - 4) + rng.uniform(-5.0, 5.0))
            # corners of a square with its corners at ``radius``, then the middles of its sides
            r = radius * (1.0 if i < 4 else np.sqrt(0.5)) * rng.uniform(0.97, 1.03)
            z = CORNER_HEIGHT + rng.uniform(-0.1, 0.05)
        elif layout == "mixed":
            az = 2 * np.pi * i / n + np.radians(rng.uniform(-10.0, 10.0))
            low = i % 2 == 1
            r = radius * (0.85 if low else 1.15) * rng.uniform(0.97, 1.03)
            z = (0.9 if low else 2.6) + rng.uniform(-0.1, 0.1)
        else:  # pragma: no cover - make_layout checks the name
            raise ConfigError(None, "layout", f"one of {', '.join(LAYOUTS)}", layout)
        eyes[i] = [r * np.cos(az), r * np.sin(az), z]
    return eyes


def make_layout(layout: str, n: int, width: int, height: int, *, radius: float = 4.0, cam_height: float = 2.2,
                seed: int = 0, points: np.ndarray | None = None, fov_x: float | None = None,
                target: np.ndarray = VOLUME_CENTRE) -> list[Camera]:
    """``n`` cameras cam1..camN in ``layout`` (one of :data:`LAYOUTS`; module docstring)."""
    if layout not in LAYOUTS:
        raise ConfigError(None, "layout", f"one of {', '.join(LAYOUTS)}", layout)
    if layout == "ring":
        return make_rig(n, width, height, radius=radius, cam_height=cam_height, seed=seed, points=points,
                        fov_x=fov_x, target=target)
    if n < 1:
        raise ConfigError(None, "cameras", "at least 1 camera", n)
    if layout == "corners" and n > MAX_CORNER_CAMERAS:
        raise ConfigError(None, "cameras", f"at most {MAX_CORNER_CAMERAS} cameras in the corners layout", n)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1, list(LAYOUTS).index(layout)]))
    eyes = _eyes(layout, n, radius, cam_height, rng)
    cams = []
    for i, eye in enumerate(eyes):
        aim = np.asarray(target, dtype=np.float64) + rng.uniform([-0.15, -0.15, -0.1], [0.15, 0.15, 0.1])
        cams.append(_aimed_camera(f"cam{i + 1}", eye, aim, rng, width, height, points, fov_x))
    return cams
