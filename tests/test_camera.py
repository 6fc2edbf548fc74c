"""trackerd.model.camera against OpenCV: projection, undistortion, rescaling, Rodrigues, validation."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from trackerd.model.camera import Camera, rodrigues, rodrigues_inverse
from trackerd.errors import CalibrationError


def random_camera(rng: np.random.Generator, name: str = "cam", skew: bool = False) -> Camera:
    """A plausible random camera: random K, small realistic distortion, random pose."""
    w = int(rng.integers(320, 2000))
    h = int(rng.integers(240, 1500))
    fx = rng.uniform(0.8, 2.0) * max(w, h)  # at most 64 deg across the long side
    fy = fx * rng.uniform(0.95, 1.05)
    K = np.array([[fx, rng.uniform(-2, 2) if skew else 0.0, w / 2 + rng.uniform(-30, 30)],
                  [0.0, fy, h / 2 + rng.uniform(-30, 30)],
                  [0.0, 0.0, 1.0]])
    dist = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.1, 0.1), rng.uniform(-0.003, 0.003),
                     rng.uniform(-0.003, 0.003), rng.uniform(-0.03, 0.03)])
    axis = rng.normal(size=3)
    rvec = axis / np.linalg.norm(axis) * rng.uniform(0, np.pi)
    return Camera(name=name, width=w, height=h, K=K, dist=dist, R=rodrigues(rvec), t=rng.uniform(-3, 3, 3))


def points_in_front(cam: Camera, rng: np.random.Generator, n: int = 200) -> np.ndarray:
    """World points that the camera sees inside (roughly) its field of view, 0.5 to 10 m away."""
    z = rng.uniform(0.5, 10.0, n)
    half_x = 0.5 * cam.width / cam.K[0, 0]
    half_y = 0.5 * cam.height / cam.K[1, 1]
    Xc = np.stack([rng.uniform(-half_x, half_x, n) * z, rng.uniform(-half_y, half_y, n) * z, z], axis=1)
    return (Xc - cam.t) @ cam.R  # R^T (Xc - t) for row vectors


@pytest.mark.parametrize("seed", range(20))
def test_project_matches_cv2_projectPoints(seed):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng)
    X = points_in_front(cam, rng)
    ref, _ = cv2.projectPoints(X.reshape(-1, 1, 3), cam.rvec, cam.t, cam.K, cam.dist)
    uv = cam.project(X)
    assert uv.shape == (len(X), 2)
    assert np.abs(uv - ref.reshape(-1, 2)).max() < 1e-6


def test_project_batch_shapes_and_depth():
    rng = np.random.default_rng(1)
    cam = random_camera(rng)
    X = points_in_front(cam, rng, 24).reshape(2, 3, 4, 3)
    uv, z = cam.project(X, return_depth=True)
    assert uv.shape == (2, 3, 4, 2) and z.shape == (2, 3, 4)
    assert np.all(z > 0.4)
    np.testing.assert_allclose(uv.reshape(-1, 2), cam.project(X.reshape(-1, 3)), atol=0)


@pytest.mark.parametrize("seed", range(10))
def test_undistort_pixels_matches_cv2_and_inverts_projection(seed):
    rng = np.random.default_rng(100 + seed)
    cam = random_camera(rng)
    X = points_in_front(cam, rng)
    Xc = cam.world_to_camera(X)
    truth = Xc[:, :2] / Xc[:, 2:]
    uv = cam.project(X)
    xy = cam.undistort_pixels(uv)
    fx = cam.K[0, 0]  # compare in pixels
    assert np.abs(xy - truth).max() * fx < 1e-6
    # OpenCV's undistortPoints, iterated to convergence (its default is 5 iterations), agrees
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    assert np.abs(xy - ref.reshape(-1, 2)).max() * fx < 1e-6


def test_pixel_rays_point_at_the_projected_points():
    rng = np.random.default_rng(7)
    cam = random_camera(rng)
    X = points_in_front(cam, rng, 50)
    rays = cam.pixel_rays(cam.project(X))
    want = X - cam.center
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    assert np.abs(rays - want).max() < 1e-7


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("size", [(0.5, 0.5), (0.25, 0.25), (2.0, 2.0), (0.5, 0.75)])
def test_scaled_camera_projects_to_scaled_pixels(seed, size):
    rng = np.random.default_rng(200 + seed)
    cam = random_camera(rng, skew=True)
    w, h = round(cam.width * size[0]), round(cam.height * size[1])
    small = cam.scaled(w, h)
    assert small.size == (w, h)
    sx, sy = w / cam.width, h / cam.height
    X = points_in_front(cam, rng)
    uv = cam.project(X)
    want = np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], axis=1)
    assert np.abs(small.project(X) - want).max() < 1e-9
    # the pose and the lens do not change
    np.testing.assert_array_equal(small.R, cam.R)
    np.testing.assert_array_equal(small.dist, cam.dist)


def _random_axis(rng):
    a = rng.normal(size=3)
    return a / np.linalg.norm(a)


ANGLES = [0.0, 1e-10, 1e-6, 0.3, 1.0, np.pi / 2, 2.5, np.pi - 1e-3, np.pi - 1e-5, np.pi - 2e-6,
          np.pi - 1e-8, np.pi]


@pytest.mark.parametrize("angle", ANGLES)
def test_rodrigues_matches_cv2(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 2**32)
    for _ in range(20):
        r = _random_axis(rng) * angle
        ref, _ = cv2.Rodrigues(r)
        assert np.abs(rodrigues(r) - ref).max() < 1e-12


@pytest.mark.parametrize("angle", ANGLES)
def test_rodrigues_inverse_matches_cv2_and_round_trips(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 2**32 + 1)
    for _ in range(20):
        r = _random_axis(rng) * angle
        R = rodrigues(r)
        ours = rodrigues_inverse(R)
        ref = cv2.Rodrigues(R)[0].reshape(3)
        # exact inverse: the rotation comes back to rounding error
        assert np.abs(rodrigues(ours) - R).max() < 1e-12
        if angle == np.pi:  # r and -r are the same half turn
            assert min(np.abs(ours - r).max(), np.abs(ours + r).max()) < 1e-9
        else:
            assert np.abs(ours - r).max() < 1e-9
        # OpenCV itself is less accurate: it returns 0 below about 1e-5 rad, and near pi it may
        # return the opposite vector (the same rotation, to about 2 (pi - angle))
        if angle < 1e-5:
            assert np.abs(ours - ref).max() < 1e-9 + angle
        elif angle > np.pi - 1e-4:
            assert min(np.abs(ours - ref).max(), np.abs(ours + ref).max()) < 1e-7
        else:
            assert np.abs(ours - ref).max() < 1e-9


def test_rodrigues_inverse_of_random_rotations_matches_cv2():
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        ref = cv2.Rodrigues(R)[0].reshape(3)
        ours = rodrigues_inverse(R)
        if np.linalg.norm(ref) < np.pi - 1e-3:
            assert np.abs(ours - ref).max() < 1e-9
        assert np.abs(rodrigues(ours) - R).max() < 1e-12


def _good():
    return Camera.looking_at("c1", [3.0, 0.0, 1.5], [0.0, 0.0, 1.0], 640, 480)


@pytest.mark.parametrize("mutate, field", [
    (lambda c: c.K.__setitem__((0, 0), np.nan), "K"),
    (lambda c: c.K.__setitem__((1, 2), np.inf), "K"),
    (lambda c: c.dist.__setitem__(0, np.nan), "dist"),
    (lambda c: c.t.__setitem__(2, np.nan), "t"),
    (lambda c: c.R.__setitem__((0, 0), np.nan), "R"),
    (lambda c: c.K.__setitem__((0, 0), -500.0), "K"),
    (lambda c: c.K.__setitem__((1, 1), 0.0), "K"),
    (lambda c: c.K.__setitem__((2, 0), 0.1), "K"),
    (lambda c: setattr(c, "R", c.R * 1.01), "R"),
    (lambda c: setattr(c, "R", c.R + 0.01 * np.arange(9.0).reshape(3, 3)), "R"),
    (lambda c: setattr(c, "R", c.R @ np.diag([1.0, 1.0, -1.0])), "R"),  # det -1: a reflection
    (lambda c: setattr(c, "width", 0), "size"),
    (lambda c: setattr(c, "height", -4), "size"),
])
def test_validate_rejects_and_names_the_field(mutate, field):
    cam = _good()
    cam.validate("rig.toml")
    mutate(cam)
    with pytest.raises(CalibrationError) as ei:
        cam.validate("rig.toml")
    msg = str(ei.value)
    assert ei.value.field == f"camera 'c1'.{field}"
    assert "rig.toml" in msg and f"'c1'.{field}" in msg and "expected" in msg


def test_validate_accepts_good_cameras():
    rng = np.random.default_rng(11)
    for i in range(20):
        random_camera(rng, f"c{i}", skew=True).validate("x")
