"""Camera poses from a board seen by several cameras at once, refined by bundle adjustment.

1. **Board poses per view.** Each camera's detection of the board in a synchronised set gives the
   board's pose in that camera (``cv2.solvePnP``, IPPE for a planar target, refined by
   Levenberg-Marquardt); a view above :data:`PNP_LIMIT_PX` RMS is left out.
2. **Camera graph.** Two cameras that saw the board in the same sets are joined by an edge whose
   relative pose is a robust average over those sets (rotation: chordal mean of the sets within
   :data:`ROT_INLIER_DEG` of the medoid; translation: median); its weight is the number of agreeing
   sets. A maximum spanning tree from the first camera chains the poses of all cameras.
3. **Bundle adjustment.** Levenberg-Marquardt on the normal equations with the board poses
   eliminated first (Schur complement), an exact sparse Jacobian (``cv2.composeRT`` and
   ``cv2.projectPoints`` derivatives) and a Huber loss of scale :data:`HUBER_PX` (reweighted each
   iteration), adjusts every camera pose but the first one's, every board pose, and, unless
   ``fix_intrinsics``, each camera's focal lengths, principal point and free distortion coefficients,
   to minimise the reprojection error of all board corners. Views whose RMS after adjustment exceeds
   :data:`VIEW_OUTLIER_FACTOR` x the median view (and :data:`VIEW_OUTLIER_FLOOR_PX`) are dropped and
   the adjustment run again.
4. **World frame.** The first camera's frame turned so that Z is up (world X = camera x, Y = camera
   z, Z = -camera y: the camera looks along +Y, level cameras keep the floor horizontal), or the
   board lying face up on the floor in one set: origin at its corner 0, X along its rows, Z up, Y =
   Z x X. The board's square size gives the metric scale.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.sparse import csr_matrix

from trackerd.calibrate.boards import Board, Detection
from trackerd.errors import CalibrationError
from trackerd.model.camera import Camera, rodrigues, rodrigues_inverse

__all__ = ["ExtrinsicsResult", "calibrate_extrinsics", "board_pose", "project_points", "rotation_angle_deg",
           "FIRST_CAMERA_TO_WORLD", "FLOOR_BOARD_TO_WORLD", "PNP_LIMIT_PX", "HUBER_PX"]

log = logging.getLogger(__name__)

#: A single view's board pose is not used above this RMS reprojection error (px).
PNP_LIMIT_PX = 3.0
#: Relative poses within this angle of the medoid count as agreeing (degrees) ...
ROT_INLIER_DEG = 2.0
#: ... and within this distance of the median translation (m, plus 5 % of the baseline).
TRANS_INLIER_M = 0.05
#: Scale of the Huber loss in the bundle adjustment (px): residuals beyond it count linearly.
HUBER_PX = 1.0
VIEW_OUTLIER_FACTOR = 4.0
VIEW_OUTLIER_FLOOR_PX = 1.0

#: World axes in the first camera's frame: p_world = M @ p_cam0 (X = x, Y = z, Z = -y).
FIRST_CAMERA_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
#: World axes in the frame of a board lying face up (its z into the floor): p_world = F @ p_board.
FLOOR_BOARD_TO_WORLD = np.diag([1.0, -1.0, -1.0])


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (accurate near 0)."""
    return float(np.degrees(np.linalg.norm(rodrigues_inverse(R))))


def project_points(cam: Camera, X_cam: np.ndarray) -> np.ndarray:
    """Pixels of points given in the camera's own frame (..., 3)."""
    return replace(cam, R=np.eye(3), t=np.zeros(3)).project(X_cam)


def board_pose(cam: Camera, board: Board, det: Detection) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(R, t, RMS px) of the board in ``cam``'s frame (X_cam = R X_board + t), or None."""
    obj = board.object_points[det.ids]
    img = det.corners.reshape(-1, 1, 2)
    if len(obj) < 4:
        return None
    ok, rv, tv = cv2.solvePnP(obj, img, cam.K, cam.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rv, tv = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, rv, tv)
    R = rodrigues(rv.reshape(3))
    t = tv.reshape(3)
    if np.any(obj @ R.T[:, 2] + t[2] <= 0):
        return None
    err = project_points(cam, obj @ R.T + t) - det.corners
    return R, t, float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))


# ----------------------------------------------------------------------------- robust averaging
def _chordal_mean(Rs: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(Rs.sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _average_pose(Rs: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Robust mean of relative poses: (R, t, number of agreeing samples)."""
    n = len(Rs)
    if n == 1:
        return Rs[0], ts[0], 1
    # medoid: the sample with the least summed angle to the others
    rel = np.einsum("aij,bkj->abik", Rs, Rs)                 # R_a R_b^T
    cosang = np.clip((np.trace(rel, axis1=2, axis2=3) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.degrees(np.arccos(cosang))
    med = int(np.argmin(ang.sum(axis=1)))
    spread = float(np.median(ang[med]))
    inl = ang[med] <= max(ROT_INLIER_DEG, 3.0 * spread)
    tmed = np.median(ts[inl], axis=0)
    d = np.linalg.norm(ts - tmed, axis=1)
    inl &= d <= TRANS_INLIER_M + 0.05 * float(np.linalg.norm(tmed))
    if not inl.any():
        inl[med] = True
    return _chordal_mean(Rs[inl]), np.median(ts[inl], axis=0), int(inl.sum())


# ----------------------------------------------------------------------------- the adjustment
_DIST_INDEX = {"k1": 0, "k2": 1, "p1": 2, "p2": 3, "k3": 4}


def _free_dist(model: str) -> list[int]:
    if model == "none":
        return []
    names = ["k1", "k2", "p1", "p2", "k3"]
    return [_DIST_INDEX[n] for n in names if n in model]


@dataclass
class _Layout:
    """Where each unknown lives in the parameter vector of the bundle adjustment."""

    n_cam: int
    n_set: int
    intr: list[list[str]]          # per camera: names of the free intrinsics ("fx", "fy", "f", "cx", "cy", "d0".."d4")

    @property
    def cam0(self) -> int:
        return 0

    def cam_slice(self, c: int) -> slice:
        """Pose of camera c >= 1."""
        return slice(6 * (c - 1), 6 * c)

    def set_slice(self, s: int) -> slice:
        o = 6 * (self.n_cam - 1)
        return slice(o + 6 * s, o + 6 * s + 6)

    def intr_offset(self, c: int) -> int:
        return 6 * (self.n_cam - 1) + 6 * self.n_set + sum(len(x) for x in self.intr[:c])

    @property
    def size(self) -> int:
        return self.intr_offset(self.n_cam)


def _intr_names(distortion: str, fix_aspect: bool, fix_pp: bool) -> list[str]:
    names = ["f"] if fix_aspect else ["fx", "fy"]
    if not fix_pp:
        names += ["cx", "cy"]
    return names + [f"d{i}" for i in _free_dist(distortion)]


def _intr_value(cam: Camera, name: str) -> float:
    if name[0] == "d":
        return float(cam.dist[int(name[1:])])
    return float({"f": cam.K[0, 0], "fx": cam.K[0, 0], "fy": cam.K[1, 1], "cx": cam.K[0, 2], "cy": cam.K[1, 2]}[name])


def _unpack_intrinsics(x: np.ndarray, lay: _Layout, cams: list[Camera]) -> tuple[np.ndarray, np.ndarray]:
    """(n_cam, 4) fx, fy, cx, cy and (n_cam, 5) distortion from x (fixed values from ``cams``)."""
    F = np.array([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]] for c in cams])
    D = np.array([c.dist for c in cams])
    for c in range(lay.n_cam):
        o = lay.intr_offset(c)
        for k, nm in enumerate(lay.intr[c]):
            v = x[o + k]
            if nm == "f":    # one focal length; fy keeps the starting aspect ratio
                F[c, 0], F[c, 1] = v, v * cams[c].K[1, 1] / cams[c].K[0, 0]
            elif nm == "fx":
                F[c, 0] = v
            elif nm == "fy":
                F[c, 1] = v
            elif nm == "cx":
                F[c, 2] = v
            elif nm == "cy":
                F[c, 3] = v
            else:
                D[c, int(nm[1])] = v
    return F, D


@dataclass
class _Obs:
    cam: np.ndarray      # (m,) camera index
    set: np.ndarray      # (m,) set index
    view: np.ndarray     # (m,) view index (one per camera and set); rows of a view are contiguous
    P: np.ndarray        # (m, 3) board points
    uv: np.ndarray       # (m, 2) detected pixels


class _Problem:
    """Residuals and their exact sparse Jacobian.

    A view (camera c, set s) projects the board points through the composed pose camera <- world <-
    board: ``cv2.composeRT`` gives the composed Rodrigues vector and translation with their derivatives
    with respect to both poses, ``cv2.projectPoints`` the pixels with their derivatives with respect to
    the composed pose, the focal lengths, the principal point and the distortion; the chain rule joins
    them. Camera 0's pose is the gauge (fixed at the identity).
    """

    def __init__(self, lay: _Layout, obs: _Obs, cams: list[Camera]):
        self.lay, self.obs, self.cams = lay, obs, cams
        starts = np.flatnonzero(np.r_[True, np.diff(obs.view) != 0])
        ends = np.r_[starts[1:], len(obs.view)]
        self.views = [(int(obs.cam[a]), int(obs.set[a]), a, b) for a, b in zip(starts, ends)]
        self._x: np.ndarray | None = None
        self._r = self._J = None

    def _intr_columns(self, c: int, J: np.ndarray) -> tuple[np.ndarray, list[int]]:
        names = self.lay.intr[c]
        if not names:
            return np.zeros((J.shape[0], 0)), []
        o = self.lay.intr_offset(c)
        cols = []
        for nm in names:
            if nm == "f":
                cols.append(J[:, 6] + J[:, 7] * (self.cams[c].K[1, 1] / self.cams[c].K[0, 0]))
            elif nm[0] == "d":
                cols.append(J[:, 10 + int(nm[1:])])
            else:
                cols.append(J[:, {"fx": 6, "fy": 7, "cx": 8, "cy": 9}[nm]])
        return np.stack(cols, axis=1), list(range(o, o + len(names)))

    def _eval(self, x: np.ndarray, jac: bool) -> None:
        if self._x is not None and np.array_equal(x, self._x) and (self._J is not None or not jac):
            return
        lay, obs = self.lay, self.obs
        F, D = _unpack_intrinsics(x, lay, self.cams)
        m = len(obs.view)
        r = np.empty(2 * m)
        rows, cols, vals = [], [], []
        zero = np.zeros(3)
        for c, s, a, b in self.views:
            bs = x[lay.set_slice(s)]
            if c == 0:
                rc = tc = zero
            else:
                cp = x[lay.cam_slice(c)]
                rc, tc = cp[:3], cp[3:]
            r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = \
                cv2.composeRT(bs[:3].copy(), bs[3:].copy(), np.asarray(rc, float).copy(), np.asarray(tc, float).copy())
            K = np.array([[F[c, 0], 0.0, F[c, 2]], [0.0, F[c, 1], F[c, 3]], [0.0, 0.0, 1.0]])
            proj, J = cv2.projectPoints(obs.P[a:b], r3, t3, K, D[c])
            r[2 * a:2 * b] = (proj.reshape(-1, 2) - obs.uv[a:b]).ravel()
            if not jac:
                continue
            Jr, Jt = J[:, 0:3], J[:, 3:6]
            blocks = [np.hstack([Jr @ dr3dr1 + Jt @ dt3dr1, Jr @ dr3dt1 + Jt @ dt3dt1])]
            idx = [list(range(lay.set_slice(s).start, lay.set_slice(s).stop))]
            if c > 0:
                blocks.append(np.hstack([Jr @ dr3dr2 + Jt @ dt3dr2, Jr @ dr3dt2 + Jt @ dt3dt2]))
                idx.append(list(range(lay.cam_slice(c).start, lay.cam_slice(c).stop)))
            bi, ii = self._intr_columns(c, J)
            blocks.append(bi)
            idx.append(ii)
            B = np.hstack(blocks)
            ci = np.concatenate([np.asarray(i, dtype=np.int64) for i in idx])
            rr = np.arange(2 * a, 2 * b)
            rows.append(np.repeat(rr, len(ci)))
            cols.append(np.tile(ci, len(rr)))
            vals.append(B.ravel())
        self._r = r
        self._J = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(2 * m, lay.size)) if jac else None
        self._x = x.copy()

    def residuals(self, x: np.ndarray) -> np.ndarray:
        self._eval(x, jac=False)
        return self._r

    def jacobian(self, x: np.ndarray):
        self._eval(x, jac=True)
        return self._J


def _robust_cost(r: np.ndarray) -> float:
    """Huber cost of the corner residuals: |e|^2 within :data:`HUBER_PX`, linear beyond."""
    e = np.linalg.norm(r.reshape(-1, 2), axis=1)
    return float(np.sum(np.where(e <= HUBER_PX, e * e, 2.0 * HUBER_PX * e - HUBER_PX ** 2)))


class _Normal:
    """The damped normal equations ``(A + lam D) dx = -g`` solved by eliminating the board poses first
    (Schur complement: each board pose's 6 x 6 block is inverted alone), so that the solve grows with the
    number of cameras, not with the number of moments."""

    def __init__(self, lay: _Layout, A, g: np.ndarray):
        o, nb = 6 * (lay.n_cam - 1), 6 * lay.n_set
        self.bi = np.arange(o, o + nb)
        self.ci = np.r_[np.arange(0, o), np.arange(o + nb, lay.size)]
        A = A.tocsr()
        Ab = A[self.bi]
        self.Acc = A[self.ci][:, self.ci].toarray()
        self.Acb = A[self.ci][:, self.bi].toarray()
        bb = Ab[:, self.bi].tocoo()
        same = bb.row // 6 == bb.col // 6
        self.Abb = np.zeros((lay.n_set, 6, 6))
        self.Abb[bb.row[same] // 6, bb.row[same] % 6, bb.col[same] % 6] = bb.data[same]
        self.gc, self.gb = g[self.ci], g[self.bi]
        dc, db = np.diag(self.Acc), self.Abb[:, np.arange(6), np.arange(6)]
        top = max(float(dc.max(initial=0.0)), float(db.max(initial=0.0)), 1e-300)
        self.dc, self.db = np.maximum(dc, 1e-12 * top), np.maximum(db, 1e-12 * top)
        self.size = lay.size

    def solve(self, lam: float) -> np.ndarray:
        n_set = len(self.Abb)
        Mbb = self.Abb.copy()
        Mbb[:, np.arange(6), np.arange(6)] += lam * self.db
        Binv = np.linalg.inv(Mbb)                                             # (n_set, 6, 6)
        T = np.einsum("csi,sij->csj", self.Acb.reshape(len(self.ci), n_set, 6), Binv).reshape(len(self.ci), -1)
        S = self.Acc + lam * np.diag(self.dc) - T @ self.Acb.T
        xc = np.linalg.solve(S, -self.gc + T @ self.gb) if len(self.ci) else np.zeros(0)
        rb = (-self.gb - self.Acb.T @ xc).reshape(n_set, 6)
        xb = np.einsum("sij,sj->si", Binv, rb).ravel()
        dx = np.empty(self.size)
        dx[self.ci], dx[self.bi] = xc, xb
        return dx


def _levenberg_marquardt(prob: _Problem, x0: np.ndarray, max_iter: int) -> tuple[np.ndarray, float, int]:
    """Minimise the Huber cost of ``prob`` from ``x0``: Levenberg-Marquardt (Marquardt's scaling) on the
    normal equations (:class:`_Normal`), reweighted each iteration (a corner beyond :data:`HUBER_PX`
    weighs HUBER_PX / |e|). Returns (x, cost, evaluations)."""
    x = x0.copy()
    r, J = prob.residuals(x), prob.jacobian(x)
    cost = _robust_cost(r)
    lam, nfev = 1e-4, 1
    for _ in range(max_iter):
        e = np.linalg.norm(r.reshape(-1, 2), axis=1)
        w = np.repeat(np.where(e <= HUBER_PX, 1.0, HUBER_PX / np.maximum(e, 1e-300)), 2)
        JW = J.multiply(w[:, None]).tocsr()
        normal = _Normal(prob.lay, J.T @ JW, JW.T @ r)
        improved = False
        while lam < 1e12:
            try:
                dx = normal.solve(lam)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            xn = x + dx
            rn = prob.residuals(xn)
            nfev += 1
            cn = _robust_cost(rn)
            if np.isfinite(cn) and cn < cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        small = cost - cn <= 1e-7 * cost or float(np.linalg.norm(dx)) <= 1e-12 * (float(np.linalg.norm(x)) + 1e-12)
        x, r, cost = xn, rn, cn
        J = prob.jacobian(x)
        lam = max(lam / 10.0, 1e-12)
        if small:
            break
    return x, cost, nfev


# ----------------------------------------------------------------------------- result
@dataclass
class ExtrinsicsResult:
    """The calibrated rig and the figures of its adjustment."""

    cameras: list[Camera]
    rms: dict[str, float]                  # px per camera after adjustment (all its corners)
    initial_rms: dict[str, float]          # px per camera with the chained poses, before adjustment
    views: dict[str, int]                  # views used per camera
    sets: list[str]                        # keys of the synchronised sets used
    edges: list[tuple[str, str, int]]      # camera graph tree: (parent, child, agreeing sets)
    dropped_views: list[tuple[str, str, float]] = field(default_factory=list)   # (camera, key, RMS px)
    board_poses: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # world <- board
    origin: str = "first-camera"
    cost: float = 0.0
    nfev: int = 0


def calibrate_extrinsics(cameras: list[Camera], board: Board, views: dict[str, list[Detection]], *,
                         origin: str = "first-camera", floor_key: str | None = None,
                         fix_intrinsics: bool = False, distortion: str = "k1k2p1p2",
                         fix_aspect_ratio: bool = False, fix_principal_point: bool = False,
                         max_iterations: int = 100) -> ExtrinsicsResult:
    """Poses of ``cameras`` (their intrinsics as starting values) from synchronised board views.

    Args:
        cameras: one per camera, in order; the first is the reference of the camera graph.
        board: the board; its ordering must be unique (:attr:`Board.orientation_unique`).
        views: camera name -> detections; detections with the same ``key`` were taken at the same time.
        origin: ``"first-camera"`` or ``"floor"`` (the board lies face up on the floor in set
            ``floor_key``); see the module docstring.
        fix_intrinsics: keep K and the distortion as given.
        distortion, fix_aspect_ratio, fix_principal_point: the free intrinsics when refined.
        max_iterations: limit on Levenberg-Marquardt iterations per adjustment round.

    Raises:
        CalibrationError: a board with an ambiguous ordering, a camera without usable views, cameras
            that never see the board together with the others, a missing floor set.
    """
    names = [c.name for c in cameras]
    if not board.orientation_unique:
        raise CalibrationError(None, "--board", "a board whose corners have one ordering for every camera (a "
                                                "ChArUco board, or a checkerboard with one even and one odd count "
                                                "of inner corners)", board.spec)
    if origin not in ("first-camera", "floor"):
        raise CalibrationError(None, "--origin", "first-camera or floor", origin)
    if origin == "floor" and floor_key is None:
        raise CalibrationError(None, "--floor-view", "the view in which the board lies on the floor "
                                                     "(for --origin floor)", None)
    # 1. board pose in every camera view
    poses: dict[tuple[int, str], tuple[np.ndarray, np.ndarray, float]] = {}
    dets: dict[tuple[int, str], Detection] = {}
    for ci, cam in enumerate(cameras):
        for d in views.get(cam.name, []):
            if len(d) < max(board.min_corners, 4):
                continue
            p = board_pose(cam, board, d)
            if p is None or p[2] > PNP_LIMIT_PX:
                log.info("camera %s, view %s: board pose not used (%s)", cam.name, d.key,
                         "no solution" if p is None else f"RMS {p[2]:.2f} px")
                continue
            poses[(ci, d.key)] = p
            dets[(ci, d.key)] = d
    for ci, nm in enumerate(names):
        if not any(k[0] == ci for k in poses):
            raise CalibrationError(None, f"camera {nm!r}.views", f"at least one view in which the board {board.spec} "
                                                                 "is found and fits", "none")
    by_set: dict[str, list[int]] = {}
    for ci, key in poses:
        by_set.setdefault(key, []).append(ci)
    if origin == "floor" and floor_key not in by_set:
        raise CalibrationError(None, "--floor-view", f"a view key in which some camera sees the board (one of "
                                                     f"{sorted(by_set, key=_keysort)[:20]})", floor_key)
    sets = sorted((k for k, cs in by_set.items() if len(cs) >= 2 or k == floor_key), key=_keysort)

    # 2. camera graph and spanning tree
    n = len(cameras)
    edge: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, int]] = {}
    for a in range(n):
        for b in range(a + 1, n):
            common = [k for k in sets if (a, k) in poses and (b, k) in poses]
            if not common:
                continue
            Rs, ts = [], []
            for k in common:
                Ra, ta, _ = poses[(a, k)]
                Rb, tb, _ = poses[(b, k)]
                Rab = Ra @ Rb.T
                Rs.append(Rab)
                ts.append(ta - Rab @ tb)
            R, t, w = _average_pose(np.array(Rs), np.array(ts))
            edge[(a, b)] = (R, t, w)
    pose0: dict[int, tuple[np.ndarray, np.ndarray]] = {0: (np.eye(3), np.zeros(3))}   # cam <- cam0
    tree: list[tuple[str, str, int]] = []
    while len(pose0) < n:
        best = None
        for (a, b), (R, t, w) in edge.items():
            if (a in pose0) != (b in pose0) and (best is None or w > best[3]):
                best = (a, b, (R, t), w)
        if best is None:
            missing = [names[i] for i in range(n) if i not in pose0]
            raise CalibrationError(None, "views", "every camera seeing the board in the same sets as another camera "
                                                  f"linked to {names[0]}", f"not linked: {', '.join(missing)}")
        a, b, (Rab, tab), w = best           # X_a = Rab X_b + tab
        if a in pose0:
            Ra, ta = pose0[a]
            Rb, tb = Rab.T @ Ra, Rab.T @ (ta - tab)
            pose0[b] = (Rb, tb)
            tree.append((names[a], names[b], w))
        else:
            Rb, tb = pose0[b]
            pose0[a] = (Rab @ Rb, Rab @ tb + tab)
            tree.append((names[b], names[a], w))

    # initial board poses in camera 0's frame, from the camera with the lowest RMS in each set
    board0 = {}
    for k in sets:
        ci = min((c for c in by_set[k]), key=lambda c: poses[(c, k)][2])
        Rcb, tcb, _ = poses[(ci, k)]
        Rc, tc = pose0[ci]
        board0[k] = (Rc.T @ Rcb, Rc.T @ (tcb - tc))

    # 3. bundle adjustment
    names_intr = [[] if fix_intrinsics else _intr_names(distortion, fix_aspect_ratio, fix_principal_point)
                  for _ in cameras]
    active = [(ci, k) for k in sets for ci in by_set[k]]
    dropped: list[tuple[str, str, float]] = []
    cams = [replace(c) for c in cameras]
    for rnd in range(3):
        set_index = {k: i for i, k in enumerate(sets)}
        lay = _Layout(n, len(sets), names_intr)
        x0 = np.zeros(lay.size)
        for c in range(1, n):
            R, t = pose0[c]
            x0[lay.cam_slice(c)] = np.r_[rodrigues_inverse(R), t]
        for k, i in set_index.items():
            R, t = board0[k]
            x0[lay.set_slice(i)] = np.r_[rodrigues_inverse(R), t]
        for c in range(n):
            o = lay.intr_offset(c)
            for j, nm in enumerate(names_intr[c]):
                x0[o + j] = _intr_value(cams[c], nm)
        view_ids = {v: i for i, v in enumerate(active)}
        cam_i, set_i, view_i, P, uv = [], [], [], [], []
        for (ci, k) in active:
            d = dets[(ci, k)]
            m = len(d)
            cam_i.append(np.full(m, ci))
            set_i.append(np.full(m, set_index[k]))
            view_i.append(np.full(m, view_ids[(ci, k)]))
            P.append(board.object_points[d.ids])
            uv.append(d.corners)
        obs = _Obs(np.concatenate(cam_i), np.concatenate(set_i), np.concatenate(view_i), np.concatenate(P),
                   np.concatenate(uv))
        prob = _Problem(lay, obs, cams)
        r0 = prob.residuals(x0).reshape(-1, 2)
        if rnd == 0:
            initial = _per_camera_rms(r0, obs, names)
        xs, cost, nfev = _levenberg_marquardt(prob, x0, max_iterations)
        r = prob.residuals(xs).reshape(-1, 2)
        err2 = np.sum(r ** 2, axis=1)
        view_rms = np.sqrt(np.bincount(obs.view, err2, len(active)) / np.bincount(obs.view, minlength=len(active)))
        limit = max(VIEW_OUTLIER_FACTOR * float(np.median(view_rms)), VIEW_OUTLIER_FLOOR_PX)
        bad = [active[i] for i in np.flatnonzero(view_rms > limit) if active[i][1] != floor_key]
        # unpack the solution (also the starting point of another round)
        F, D = _unpack_intrinsics(xs, lay, cams)
        for c in range(n):
            K = cams[c].K.copy()
            K[0, 0], K[1, 1], K[0, 2], K[1, 2] = F[c]
            cams[c] = replace(cams[c], K=K, dist=D[c].copy())
        for c in range(1, n):
            p = xs[lay.cam_slice(c)]
            pose0[c] = (rodrigues(p[:3]), p[3:].copy())
        for k, i in set_index.items():
            p = xs[lay.set_slice(i)]
            board0[k] = (rodrigues(p[:3]), p[3:].copy())
        if not bad or rnd == 2:
            break
        for ci, k in bad:
            dropped.append((names[ci], k, float(view_rms[view_ids[(ci, k)]])))
            log.info("camera %s, view %s: dropped after adjustment (RMS %.2f px, limit %.2f px)", names[ci], k,
                     view_rms[view_ids[(ci, k)]], limit)
        active = [v for v in active if v not in set(bad)]
        counts: dict[str, int] = {}
        for ci, k in active:
            counts[k] = counts.get(k, 0) + 1
        sets = [k for k in sets if counts.get(k, 0) >= 2 or (k == floor_key and counts.get(k, 0) >= 1)]
        active = [v for v in active if v[1] in sets]
        for ci in range(n):
            if not any(v[0] == ci for v in active):
                raise CalibrationError(None, f"camera {names[ci]!r}.views", "views consistent with the other cameras",
                                       "all its views dropped as outliers")

    final = _per_camera_rms(r, obs, names)
    # 4. world frame
    if origin == "first-camera":
        A, b = FIRST_CAMERA_TO_WORLD, np.zeros(3)       # p_world = A p_cam0 + b
    else:
        Rs, ts = board0[floor_key]                        # p_cam0 = Rs p_board + ts
        A = FLOOR_BOARD_TO_WORLD @ Rs.T
        b = -A @ ts
    out = []
    for c in range(n):
        R0, t0 = pose0[c]                                  # X_c = R0 p_cam0 + t0, p_cam0 = A^T (p_world - b)
        R = R0 @ A.T
        t = t0 - R @ b
        out.append(replace(cams[c], R=R, t=t).validate())
    boards_w = {k: (A @ R, A @ t + b) for k, (R, t) in board0.items()}
    views_used = {nm: sum(1 for ci, _ in active if ci == i) for i, nm in enumerate(names)}
    return ExtrinsicsResult(cameras=out, rms=final, initial_rms=initial, views=views_used, sets=sets, edges=tree,
                            dropped_views=dropped, board_poses=boards_w, origin=origin, cost=0.5 * cost,
                            nfev=int(nfev))


def _per_camera_rms(r: np.ndarray, obs: _Obs, names: list[str]) -> dict[str, float]:
    out = {}
    for i, nm in enumerate(names):
        sel = obs.cam == i
        out[nm] = float(np.sqrt(np.mean(np.sum(r[sel] ** 2, axis=1)))) if sel.any() else float("nan")
    return out


def _keysort(k: str):
    return (0, int(k), "") if k.isdigit() else (1, 0, k)
