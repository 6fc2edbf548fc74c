"""Reprojection figures of a calibration on board views: per camera, how far the detected corners lie
from where the calibration puts them.

:func:`reprojection` places the board of every synchronised set in the world with the cameras held
fixed: the pose that minimises the reprojection error over all cameras that see it
(Levenberg-Marquardt from the best single camera's pose). A set seen by one camera only gives that camera's own board pose, which
tests its intrinsics alone; a set seen by several tests the extrinsics too. Per camera the figures are
the RMS, median, 95th percentile and largest corner error (px), the views and corners they come from,
the coverage of the image, and how many of the views were shared with another camera.
:func:`write_figures` draws, per camera, the residual vectors over the image and their histogram.
"""
from __future__ import annotations

import json
import logging
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from trackerd.calibrate.boards import Board, Detection
from trackerd.calibrate.views import coverage
from trackerd.errors import CalibrationError
from trackerd.model.camera import Camera, rodrigues, rodrigues_inverse

__all__ = ["CameraFigures", "reprojection", "format_table", "write_figures", "write_json"]

log = logging.getLogger(__name__)


@dataclass
class CameraFigures:
    """One camera's reprojection figures."""

    name: str
    size: tuple[int, int]
    views: int = 0                     # views of the board used
    shared: int = 0                    # of which seen by another camera in the same set
    corners: int = 0
    rms: float = float("nan")          # px
    median: float = float("nan")
    p95: float = float("nan")
    max: float = float("nan")
    coverage: float = 0.0
    worst_view: str = ""               # source of the view with the largest RMS
    worst_view_rms: float = float("nan")
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))      # detected corners (px)
    residuals: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))   # projected - detected (px)

    def to_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in
                {"name": self.name, "size": list(self.size), "views": self.views, "shared_views": self.shared,
                 "corners": self.corners, "rms_px": self.rms, "median_px": self.median, "p95_px": self.p95,
                 "max_px": self.max, "coverage": self.coverage, "worst_view": self.worst_view,
                 "worst_view_rms_px": self.worst_view_rms}.items()}


def _camera_pose_rt(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    return rodrigues_inverse(cam.R).reshape(3, 1), cam.t.reshape(3, 1).astype(np.float64)


def _project(cam: Camera, rb: np.ndarray, tb: np.ndarray, P: np.ndarray, jac: bool = False):
    """Pixels of board points P for the board pose (rb, tb) board -> world, with d(pixels)/d(rb, tb)."""
    rc, tc = _camera_pose_rt(cam)
    r3, t3, dr3dr1, dr3dt1, _, _, dt3dr1, dt3dt1, _, _ = cv2.composeRT(rb.reshape(3, 1), tb.reshape(3, 1), rc, tc)
    uv, J = cv2.projectPoints(P, r3, t3, cam.K, cam.dist)
    uv = uv.reshape(-1, 2)
    if not jac:
        return uv
    Jr, Jt = J[:, 0:3], J[:, 3:6]
    return uv, np.hstack([Jr @ dr3dr1 + Jt @ dt3dr1, Jr @ dr3dt1 + Jt @ dt3dt1])


def _board_in_world(cams: list[Camera], board: Board, dets: list[Detection], iterations: int = 30):
    """Board -> world pose (rvec, t) minimising the reprojection error over ``cams`` (fixed)."""
    best = None
    for cam, d in zip(cams, dets):
        obj, img = board.object_points[d.ids], d.corners.reshape(-1, 1, 2)
        ok, rv, tv = cv2.solvePnP(obj, img, cam.K, cam.dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            continue
        rv, tv = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, rv, tv)
        Rw = cam.R.T @ rodrigues(rv.reshape(3))
        tw = cam.R.T @ (tv.reshape(3) - cam.t)
        err = float(np.mean(np.sum((_project(cam, rodrigues_inverse(Rw), tw, obj) - d.corners) ** 2, axis=1)))
        if best is None or err < best[0]:
            best = (err, rodrigues_inverse(Rw), tw)
    if best is None:
        return None
    x = np.r_[best[1], best[2]]
    if len(cams) == 1:
        return x[:3], x[3:]

    def evaluate(x):
        rs, Js = [], []
        for cam, d in zip(cams, dets):
            uv, J = _project(cam, x[:3], x[3:], board.object_points[d.ids], jac=True)
            rs.append((uv - d.corners).ravel())
            Js.append(J)
        r = np.concatenate(rs)
        return r, np.vstack(Js), float(r @ r)

    r, J, cost = evaluate(x)
    lam = 1e-3
    for _ in range(iterations):          # Levenberg-Marquardt
        A = J.T @ J
        step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -J.T @ r)
        rn, Jn, cn = evaluate(x + step)
        if cn < cost:
            done = cost - cn <= 1e-12 * cost or np.linalg.norm(step) < 1e-12
            x, r, J, cost, lam = x + step, rn, Jn, cn, max(lam / 10.0, 1e-12)
            if done:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    return x[:3], x[3:]


def reprojection(cameras: list[Camera], board: Board, views: dict[str, list[Detection]]) -> list[CameraFigures]:
    """Per camera, the reprojection figures of ``views`` (camera name -> detections; the same ``key``
    means the same moment) under ``cameras`` (see the module docstring).

    Raises:
        CalibrationError: a camera named in ``views`` that the calibration lacks, or a detection whose
            image size differs from the camera's.
    """
    by_name = {c.name: c for c in cameras}
    for nm, dets in views.items():
        if nm not in by_name:
            raise CalibrationError(None, f"camera {nm!r}", f"a camera of the calibration ({', '.join(by_name)})",
                                   "not in the calibration")
        for d in dets:
            if tuple(d.image_size) != by_name[nm].size:
                raise CalibrationError(d.source or None, f"camera {nm!r}.size",
                                       f"images of the calibration's size {by_name[nm].size[0]}x{by_name[nm].size[1]}",
                                       f"{d.image_size[0]}x{d.image_size[1]}")
    sets: dict[str, list[tuple[str, Detection]]] = {}
    for nm, dets in views.items():
        for d in dets:
            if len(d) >= 4:
                sets.setdefault(d.key, []).append((nm, d))
    pts: dict[str, list[np.ndarray]] = {nm: [] for nm in views}
    res: dict[str, list[np.ndarray]] = {nm: [] for nm in views}
    per_view: dict[str, list[tuple[str, float, bool]]] = {nm: [] for nm in views}
    for key, members in sets.items():
        cams = [by_name[nm] for nm, _ in members]
        dets = [d for _, d in members]
        pose = _board_in_world(cams, board, dets)
        if pose is None:
            continue
        rb, tb = pose
        for (nm, d), cam in zip(members, cams):
            r = _project(cam, rb, tb, board.object_points[d.ids]) - d.corners
            pts[nm].append(d.corners)
            res[nm].append(r)
            per_view[nm].append((d.source or key, float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))), len(members) > 1))
    out = []
    for nm in views:
        cam = by_name[nm]
        f = CameraFigures(name=nm, size=cam.size)
        if res[nm]:
            P, R = np.concatenate(pts[nm]), np.concatenate(res[nm])
            e = np.linalg.norm(R, axis=1)
            worst = max(per_view[nm], key=lambda v: v[1])
            f = replace(f, views=len(res[nm]), shared=sum(1 for v in per_view[nm] if v[2]), corners=len(e),
                        rms=float(np.sqrt(np.mean(e ** 2))), median=float(np.median(e)),
                        p95=float(np.percentile(e, 95)), max=float(e.max()),
                        coverage=coverage([d for _, d in _members_of(sets, nm)], cam.size),
                        worst_view=worst[0], worst_view_rms=worst[1], points=P, residuals=R)
        out.append(f)
    return out


def _members_of(sets: dict, nm: str):
    return [(k, d) for k, members in sets.items() for n, d in members if n == nm]


def format_table(figs: list[CameraFigures], title: str = "reprojection error") -> str:
    """The figures as a text table, one row per camera."""
    head = f"{'camera':<12} {'views':>5} {'shared':>6} {'corners':>7} {'RMS px':>7} {'median':>7} {'p95':>7} " \
           f"{'max':>7} {'cover':>6}  worst view"
    rows = [title, head]
    for f in figs:
        if f.views == 0:
            rows.append(f"{f.name:<12} {0:>5} {0:>6} {0:>7}  (no view of the board)")
            continue
        rows.append(f"{f.name:<12} {f.views:>5} {f.shared:>6} {f.corners:>7} {f.rms:>7.3f} {f.median:>7.3f} "
                    f"{f.p95:>7.3f} {f.max:>7.3f} {100 * f.coverage:>5.0f}%  {f.worst_view} ({f.worst_view_rms:.2f} px)")
    return "\n".join(rows)


def write_json(path, data: dict) -> Path:
    """Write ``data`` as JSON through a temporary sibling renamed over ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def write_figures(figs: list[CameraFigures], folder, *, scale: float | None = None) -> list[Path]:
    """One PNG per camera in ``folder`` (``reprojection_<camera>.png``): the detected corners over the
    image with their residual vectors magnified ``scale`` times (default: so that the 95th percentile
    spans 5 % of the image's larger side), and the histogram of the corner errors."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise CalibrationError(None, "--figures", "matplotlib for the figures: pip install 'trackerd[plots]'",
                               "not installed") from None

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for f in figs:
        fig, (ax, hx) = plt.subplots(1, 2, figsize=(11, 5), gridspec_kw={"width_ratios": [3, 2]})
        w, h = f.size
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_aspect("equal")
        ax.set_title(f"{f.name}: {f.views} views, {f.corners} corners, RMS {f.rms:.3f} px")
        if f.corners:
            e = np.linalg.norm(f.residuals, axis=1)
            s = scale or (0.05 * max(w, h) / max(float(np.percentile(e, 95)), 1e-6))
            ax.scatter(f.points[:, 0], f.points[:, 1], s=3, c=e, cmap="viridis")
            ax.quiver(f.points[:, 0], f.points[:, 1], f.residuals[:, 0] * s, f.residuals[:, 1] * s,
                      angles="xy", scale_units="xy", scale=1.0, width=0.002, color="tab:red")
            ax.set_xlabel(f"residuals x {s:.0f}")
            hx.hist(e, bins=40, color="tab:blue")
            hx.axvline(f.rms, color="tab:red", label=f"RMS {f.rms:.3f} px")
            hx.axvline(f.p95, color="tab:orange", label=f"95 % {f.p95:.3f} px")
            hx.legend()
        hx.set_xlabel("corner error (px)")
        hx.set_ylabel("corners")
        fig.tight_layout()
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in f.name)
        p = folder / f"reprojection_{safe}.png"
        tmp = folder / f".{p.name}.tmp.png"
        fig.savefig(tmp, dpi=80)
        plt.close(fig)
        os.replace(tmp, p)
        written.append(p)
    return written
