"""Board images rendered through known cameras, for testing the calibration against the truth.

:func:`render_board` ray-casts every pixel of a camera (distortion included, 2 x 2 supersampled)
onto the board's plane and samples the printed pattern (:func:`trackerd.calibrate.boards.board_texture`):
the exact inverse of the camera model, so the corners the detector finds have known positions.
The board's back is blank: a camera behind it sees a white plate. Blur and sensor noise are added.
:func:`board_poses_for_rig` and :func:`board_poses_for_camera` place boards where cameras see them
(several at once for a rig; close, tilted and partly outside the image for one camera).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from trackerd.calibrate.boards import Board, Detection, board_texture
from trackerd.model.camera import Camera, rodrigues

__all__ = ["BoardPose", "FLOOR", "render_board", "project_board", "occlude", "rig_around", "board_poses_for_rig",
           "board_poses_for_camera", "look_rotation", "BoardSession", "board_session"]


@dataclass(frozen=True)
class BoardPose:
    """Board -> world: X_world = R @ X_board + t (metres)."""

    R: np.ndarray
    t: np.ndarray

    def centre(self, board: Board) -> np.ndarray:
        a, b = board.corner_grid
        return self.R @ np.array([(a - 1) * board.square / 2, (b - 1) * board.square / 2, 0.0]) + self.t


#: A board lying face up on the floor with its corner 0 at the world origin and its rows along X (the
#: frame ``calib extrinsics --origin floor`` sets).
FLOOR = BoardPose(np.diag([1.0, -1.0, -1.0]), np.zeros(3))


def rig_around(n: int, rng: np.random.Generator, size=(1280, 720), radius: float = 3.0) -> list[Camera]:
    """``n`` cameras on a circle of ``radius`` around the origin, 1.6-2.6 m high, looking at (0, 0, 1),
    each with its own field of view (60-80 degrees), distortion and principal point (up to 15 px off
    centre)."""
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + rng.uniform(-0.2, 0.2)
        c = Camera.looking_at(f"cam{i}", [radius * np.cos(a), radius * np.sin(a), rng.uniform(1.6, 2.6)], [0, 0, 1],
                              *size, fov_x_deg=rng.uniform(60, 80),
                              dist=[rng.uniform(-0.25, -0.05), rng.uniform(0, 0.1), rng.normal(0, 5e-4),
                                    rng.normal(0, 5e-4), 0])
        c.K[0, 2] += rng.uniform(-15, 15)
        c.K[1, 2] += rng.uniform(-15, 15)
        cams.append(c)
    return cams


def occlude(d: Detection, rng: np.random.Generator) -> Detection:
    """The detection with the corners on one side of a random line through the board removed (an arm in
    front of the board), keeping at least 6."""
    n = rng.normal(size=2)
    s = (d.corners - d.corners.mean(axis=0)) @ n
    keep = s >= np.quantile(s, rng.uniform(0.2, 0.6))
    if keep.sum() < 6:
        return d
    return replace(d, ids=d.ids[keep], corners=d.corners[keep])


_RAY_CACHE: dict[tuple, np.ndarray] = {}


def _rays(cam: Camera, ss: int) -> np.ndarray:
    """Undistorted normalised coordinates (h*ss, w*ss, 2) of the sub-pixel centres, cached per camera."""
    key = (cam.width, cam.height, ss, cam.K.tobytes(), cam.dist.tobytes())
    if key not in _RAY_CACHE:
        if len(_RAY_CACHE) > 16:
            _RAY_CACHE.clear()
        off = (np.arange(ss) + 0.5) / ss - 0.5
        u = (np.arange(cam.width)[:, None] + off[None, :]).ravel()
        v = (np.arange(cam.height)[:, None] + off[None, :]).ravel()
        uu, vv = np.meshgrid(u, v)
        uv = np.stack([uu, vv], axis=-1)
        xy = cam.undistort_pixels(uv, iterations=12)
        # the fixed-point inversion converges fast for moderate distortion; check it and go on if not
        xd, yd = cam.distort_normalized(xy[..., 0], xy[..., 1])
        back = np.stack([cam.K[0, 0] * xd + cam.K[0, 1] * yd + cam.K[0, 2], cam.K[1, 1] * yd + cam.K[1, 2]], axis=-1)
        if np.abs(back - uv).max() > 1e-6:
            xy = cam.undistort_pixels(uv, iterations=60)
        _RAY_CACHE[key] = xy
    return _RAY_CACHE[key]


def render_board(cam: Camera, board: Board, pose: BoardPose, *, rng: np.random.Generator | None = None,
                 noise: float = 1.5, blur: float = 0.5, background: int = 110, px_per_square: int = 64,
                 supersample: int = 2) -> np.ndarray:
    """An 8-bit grey image of ``board`` at ``pose`` as ``cam`` sees it."""
    tex, Ht = board_texture(board, px_per_square=px_per_square)
    ss = supersample
    xy = _rays(cam, ss)
    Rcb = cam.R @ pose.R
    tcb = cam.R @ pose.t + cam.t
    Hcb = np.column_stack([Rcb[:, 0], Rcb[:, 1], tcb])          # board (x, y, 1) -> camera, up to scale
    M = Ht @ np.linalg.inv(Hcb)
    X = xy[..., 0] * M[0, 0] + xy[..., 1] * M[0, 1] + M[0, 2]
    Y = xy[..., 0] * M[1, 0] + xy[..., 1] * M[1, 1] + M[1, 2]
    Z = xy[..., 0] * M[2, 0] + xy[..., 1] * M[2, 1] + M[2, 2]
    # Z is the board point's depth (times a positive factor): negative behind the camera
    behind = Z <= 0
    Zs = np.where(behind, 1.0, Z)
    mapx = (X / Zs).astype(np.float32)
    mapy = (Y / Zs).astype(np.float32)
    mapx[behind] = -1e6
    seen_from_front = float((cam.center - pose.t) @ pose.R[:, 2]) < 0
    src = tex if seen_from_front else np.full_like(tex, 235)
    img = cv2.remap(src, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=background)
    if ss > 1:
        img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    img = img.astype(np.float32)
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    if noise > 0:
        rng = rng or np.random.default_rng(0)
        img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def project_board(cam: Camera, board: Board, pose: BoardPose, *, rng: np.random.Generator | None = None,
                  noise_px: float = 0.0, key: str = "", margin: float = 2.0) -> Detection | None:
    """The detection a perfect detector would make: the board corners that ``cam`` sees from the front
    and inside the image (``margin`` px), with Gaussian noise of ``noise_px`` per coordinate; None when
    fewer than :attr:`Board.min_corners` are seen (a checkerboard needs all of them)."""
    if float((cam.center - pose.t) @ pose.R[:, 2]) >= 0:
        return None
    uv, z = cam.project(board.object_points @ pose.R.T + pose.t, return_depth=True)
    inside = (z > 0) & np.all((uv >= margin) & (uv <= np.array([cam.width - 1 - margin, cam.height - 1 - margin])), axis=1)
    if inside.sum() < board.min_corners:
        return None
    ids = np.flatnonzero(inside)
    c = uv[ids]
    if noise_px > 0:
        c = c + (rng or np.random.default_rng(0)).normal(0.0, noise_px, c.shape)
    return Detection(ids=ids, corners=c, image_size=cam.size, sharpness=1.0, source=f"{cam.name}#{key}", key=key)


def look_rotation(normal_towards: np.ndarray, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """Board -> world rotation whose front (-z) faces ``normal_towards`` with the board's -y near ``up``."""
    n = -np.asarray(normal_towards, dtype=np.float64)
    n /= np.linalg.norm(n)                               # board z (into the board)
    up = np.asarray(up, dtype=np.float64)
    y = -(up - (up @ n) * n)
    if np.linalg.norm(y) < 1e-6:
        y = np.cross(n, [1.0, 0.0, 0.0])
    y /= np.linalg.norm(y)
    x = np.cross(y, n)
    R = np.column_stack([x, y, n])
    return R @ rodrigues([0.0, 0.0, roll])


def _centred(board: Board, R: np.ndarray, centre: np.ndarray) -> BoardPose:
    a, b = board.corner_grid
    mid = np.array([(a - 1) * board.square / 2, (b - 1) * board.square / 2, 0.0])
    return BoardPose(R, centre - R @ mid)


def board_poses_for_rig(cameras: list[Camera], board: Board, n: int, rng: np.random.Generator, *,
                        centre=(0.0, 0.0, 1.0), spread=(0.6, 0.6, 0.4), tilt_deg: float = 35.0) -> list[BoardPose]:
    """``n`` poses near ``centre``, each facing between a random camera and its nearest neighbour (so
    that both see it, and often more), tilted and rolled at random."""
    centre = np.asarray(centre, dtype=np.float64)
    out = []
    for _ in range(n):
        c = centre + rng.uniform(-1, 1, 3) * np.asarray(spread)
        i = int(rng.integers(len(cameras)))
        dirs = np.array([(k.center - c) / np.linalg.norm(k.center - c) for k in cameras])
        to_cam = dirs[i].copy()
        if len(cameras) > 1:
            near = np.argsort(-(dirs @ dirs[i]))[1]
            to_cam = to_cam + dirs[near]
        to_cam /= np.linalg.norm(to_cam)
        axis = np.cross(to_cam, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        tilt = rodrigues(axis * np.radians(rng.uniform(0, tilt_deg)))
        R = look_rotation(tilt @ to_cam, roll=float(rng.uniform(-0.6, 0.6)))
        out.append(_centred(board, R, c))
    return out


def board_poses_for_camera(cam: Camera, board: Board, n: int, rng: np.random.Generator, *,
                           distance=(0.8, 1.6), tilt_deg: float = 45.0, partial: float = 0.0) -> list[BoardPose]:
    """``n`` poses in front of ``cam`` at ``distance`` (times the distance at which the board spans half
    the image), tilted 10..``tilt_deg`` degrees, spread over the image and wholly inside it; a fraction
    ``partial`` of them lies part-way out of the image (30-80 % of the corners inside)."""
    w_m, h_m = board.size_m()
    d_half = max(cam.K[0, 0] * w_m / (0.5 * cam.width), cam.K[1, 1] * h_m / (0.5 * cam.height))
    a, b = board.corner_grid
    s = board.square
    outline = np.array([[-s, -s, 0], [a * s, -s, 0], [a * s, b * s, 0], [-s, b * s, 0]], dtype=np.float64)
    out = []
    for i in range(n):
        edge = i < round(partial * n)
        for _ in range(500):
            d = d_half * rng.uniform(*distance)
            reach = 0.65 if edge else 0.35
            u = cam.K[0, 2] + rng.uniform(-reach, reach) * cam.width
            v = cam.K[1, 2] + rng.uniform(-reach, reach) * cam.height
            ray = cam.pixel_rays(np.array([u, v]))
            c = cam.center + d * ray
            axis = np.cross(-ray, rng.normal(size=3))
            axis /= np.linalg.norm(axis)
            tilt = rodrigues(axis * np.radians(rng.uniform(10.0, tilt_deg)))
            R = look_rotation(tilt @ (-ray), up=-cam.R[1], roll=float(rng.uniform(-0.5, 0.5)))
            pose = _centred(board, R, c)
            if edge:
                uv = cam.project(board.object_points @ R.T + pose.t)
                inside = np.mean((uv[:, 0] > 2) & (uv[:, 1] > 2) & (uv[:, 0] < cam.width - 3) & (uv[:, 1] < cam.height - 3))
                ok = 0.3 <= inside <= 0.8
            else:
                uv = cam.project(outline @ R.T + pose.t)
                ok = bool(np.all((uv > 2) & (uv < np.array([cam.width - 3, cam.height - 3]))))
            if ok:
                out.append(pose)
                break
        else:
            raise ValueError(f"no board pose found for camera {cam.name} (board too large for the image?)")
    return out


@dataclass
class BoardSession:
    """The detections of a simulated calibration session (:func:`board_session`)."""

    views: dict[str, list[Detection]]      # camera -> the rig moments it sees, the floor moment last
    closeups: dict[str, list[Detection]]   # camera -> its own close views (for its intrinsics)
    floor_key: str                         # the key of the moment with the board on the floor (FLOOR)


def board_session(cams: list[Camera], board: Board, rng: np.random.Generator, *, moments: int = 80,
                  closeups: int = 20, noise_px: float = 0.1, occluded: float = 0.25,
                  centre=(0.0, 0.0, 1.0), spread=(0.8, 0.8, 0.5)) -> BoardSession:
    """A calibration session projected through ``cams`` (:func:`project_board`, ``noise_px``): the board
    at ``moments`` poses around ``centre`` (:func:`board_poses_for_rig`), a fraction ``occluded`` of the
    views cut by :func:`occlude`, then lying on the floor (:data:`FLOOR`); and ``closeups`` views of it
    close to each camera, 30 % of them partly out of the image."""
    poses = board_poses_for_rig(cams, board, moments, rng, centre=centre, spread=spread) + [FLOOR]
    views: dict[str, list[Detection]] = {c.name: [] for c in cams}
    for k, p in enumerate(poses):
        for c in cams:
            d = project_board(c, board, p, rng=rng, noise_px=noise_px, key=str(k))
            if d is not None:
                views[c.name].append(occlude(d, rng) if rng.uniform() < occluded else d)
    close: dict[str, list[Detection]] = {}
    for c in cams:
        ds = [project_board(c, board, p, rng=rng, noise_px=noise_px, key=str(k))
              for k, p in enumerate(board_poses_for_camera(c, board, closeups, rng, partial=0.3))]
        close[c.name] = [d for d in ds if d is not None]
    return BoardSession(views, close, str(len(poses) - 1))
