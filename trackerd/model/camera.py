"""Pinhole camera with OpenCV distortion: the one camera model every stage uses.

Conventions (the OpenCV ones):
  * world frame in metres, Z up (the calibration's frame);
  * ``R``, ``t`` map world to camera: ``X_cam = R @ X_world + t``;
  * camera looks along +z, x right, y down; pixel (u, v) has its centre at integer
    coordinates, (0, 0) is the centre of the top-left pixel;
  * ``dist`` is OpenCV's ``k1, k2, p1, p2, k3`` (always stored as 5 values).

Loaders and writers for the calibration file formats live in :mod:`trackerd.formats.calibration`.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from trackerd.errors import CalibrationError

__all__ = ["Camera", "rodrigues", "rodrigues_inverse"]


def rodrigues(rvec) -> np.ndarray:
    """Rotation matrix from a Rodrigues (axis * angle) vector; same result as cv2.Rodrigues."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1.0 - np.cos(theta)) * (kx @ kx)


def rodrigues_inverse(R) -> np.ndarray:
    """Rodrigues vector of a rotation matrix (the inverse of :func:`rodrigues`)."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    # sin(theta) * axis from the skew part, cos(theta) from the trace; atan2 keeps theta accurate
    # everywhere (arccos alone loses half the digits near 0 and near pi).
    s = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    sin_t = float(np.linalg.norm(s))
    cos_t = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    theta = float(np.arctan2(sin_t, cos_t))
    if theta < 1e-12:
        return np.zeros(3)
    if cos_t < 0.0:
        # Beyond a quarter turn the skew part shrinks to 0 at pi: take the axis from the symmetric
        # part, (R + R^T)/2 = cos I + (1 - cos) k k^T, and its sign from the skew part.
        kk = ((R + R.T) / 2.0 - cos_t * np.eye(3)) / (1.0 - cos_t)
        i = int(np.argmax(np.diag(kk)))
        axis = kk[:, i] / np.sqrt(max(kk[i, i], 1e-300))
        if float(axis @ s) < 0.0:
            axis = -axis
        return axis / np.linalg.norm(axis) * theta
    return s / sin_t * theta


@dataclass
class Camera:
    """A calibrated camera. See the module docstring for the conventions."""

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        d = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if d.size > 5:
            if np.any(d[5:] != 0):
                raise CalibrationError(None, f"camera {self.name}.dist",
                                       "at most 5 non-zero coefficients (k1, k2, p1, p2, k3)", list(d))
            d = d[:5]
        self.dist = np.concatenate([d, np.zeros(5 - d.size)])
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.width = int(self.width)
        self.height = int(self.height)

    # ------------------------------------------------------------------ checks
    def validate(self, source: str | None = None) -> "Camera":
        """Raise :class:`CalibrationError` naming the field for anything malformed or impossible."""
        where = f"camera {self.name!r}"
        for fname in ("K", "dist", "R", "t"):
            v = getattr(self, fname)
            if not np.all(np.isfinite(v)):
                raise CalibrationError(source, f"{where}.{fname}", "finite numbers", v.tolist())
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(source, f"{where}.size", "positive width and height",
                                   [self.width, self.height])
        fx, fy = self.K[0, 0], self.K[1, 1]
        if fx <= 0 or fy <= 0:
            raise CalibrationError(source, f"{where}.K", "positive focal lengths fx, fy", [fx, fy])
        if abs(self.K[2, 2] - 1.0) > 1e-9 or abs(self.K[1, 0]) > 1e-9 or abs(self.K[2, 0]) > 1e-9 \
                or abs(self.K[2, 1]) > 1e-9:
            raise CalibrationError(source, f"{where}.K", "an upper-triangular matrix with K[2,2] = 1",
                                   self.K.tolist())
        err = np.abs(self.R.T @ self.R - np.eye(3)).max()
        if err > 1e-6:
            raise CalibrationError(source, f"{where}.R", "an orthonormal rotation (|R^T R - I| <= 1e-6)",
                                   f"deviation {err:.3g}")
        if np.linalg.det(self.R) < 0:
            raise CalibrationError(source, f"{where}.R", "a proper rotation (det R = +1)", "det R = -1")
        return self

    # --------------------------------------------------------------- geometry
    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates (metres)."""
        return -self.R.T @ self.t

    @property
    def size(self) -> tuple[int, int]:
        return (self.width, self.height)

    @property
    def rvec(self) -> np.ndarray:
        return rodrigues_inverse(self.R)

    def world_to_camera(self, X) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        return X @ self.R.T + self.t

    def distort_normalized(self, x, y):
        """Apply OpenCV's distortion to normalized image coordinates."""
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return xd, yd

    def project(self, X, return_depth: bool = False):
        """Project world points (..., 3) to pixels (..., 2), with distortion (cv2.projectPoints)."""
        Xc = self.world_to_camera(X)
        z = Xc[..., 2]
        zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
        x = Xc[..., 0] / zs
        y = Xc[..., 1] / zs
        xd, yd = self.distort_normalized(x, y)
        K = self.K
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        uv = np.stack([u, v], axis=-1)
        return (uv, z) if return_depth else uv

    def undistort_pixels(self, uv, iterations: int = 20) -> np.ndarray:
        """Pixels (..., 2) to undistorted normalized coordinates (..., 2) (cv2.undistortPoints)."""
        uv = np.asarray(uv, dtype=np.float64)
        K = self.K
        yd = (uv[..., 1] - K[1, 2]) / K[1, 1]
        xd = (uv[..., 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        x, y = xd.copy(), yd.copy()
        k1, k2, p1, p2, k3 = self.dist
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x = (xd - dx) / radial
            y = (yd - dy) / radial
        return np.stack([x, y], axis=-1)

    def pixel_rays(self, uv) -> np.ndarray:
        """Unit viewing rays in world coordinates for pixels (..., 2)."""
        xy = self.undistort_pixels(uv)
        d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        d = d @ self.R  # R^T d for row vectors
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera for an image resized to ``width`` x ``height``.

        Pixel centres are at integer coordinates, so a scale s maps u to (u + 0.5) * s - 0.5.
        """
        sx = width / self.width
        sy = height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return replace(self, width=int(width), height=int(height), K=K)

    @staticmethod
    def looking_at(name: str, eye, target, width: int, height: int, fov_x_deg: float = 60.0,
                   up=(0.0, 0.0, 1.0), dist=None) -> "Camera":
        """A camera at ``eye`` (world, m) looking at ``target`` with horizontal field of view."""
        eye = np.asarray(eye, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, dtype=np.float64))
        if np.linalg.norm(x) < 1e-9:
            x = np.cross(z, np.array([0.0, 1.0, 0.0]))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in world
        f = 0.5 * width / np.tan(np.radians(fov_x_deg) / 2.0)
        K = np.array([[f, 0, (width - 1) / 2.0], [0, f, (height - 1) / 2.0], [0, 0, 1.0]])
        return Camera(name=name, width=width, height=height, K=K,
                      dist=np.zeros(5) if dist is None else dist, R=R, t=-R @ eye)

    def to_dict(self) -> dict:
        return {
            "name": self.name, "size": [self.width, self.height], "matrix": self.K.tolist(),
            "distortions": self.dist.tolist(), "rotation": self.rvec.tolist(),
            "translation": self.t.tolist(),
        }

    def allclose(self, other: "Camera", atol: float = 1e-9) -> bool:
        return (self.name == other.name and self.size == other.size
                and np.allclose(self.K, other.K, atol=atol) and np.allclose(self.dist, other.dist, atol=atol)
                and np.allclose(self.R, other.R, atol=atol) and np.allclose(self.t, other.t, atol=atol))
