"""The automatic start: find the person, the heading, the pose and the body's scale from the first
frames with silhouettes, on a swarm of its own (better than the paper's manual first pose).

  1. locate the person: the silhouettes' centroids give one viewing ray per camera; the point
     closest to all rays is the body centre, its ground projection the start position;
  2. search orientation and pose with a larger swarm, from several heading hypotheses, for every
     candidate body preset; keep the best; resolve front from back;
  3. scale the body so that the model's projected height matches the silhouettes' (extent_scale)
     and polish the pose, twice.
"""
from __future__ import annotations

import numpy as np

from trackerd.model.body import DOF_GROUPS, DOF_INDEX, DOF_LOWER, DOF_UPPER, NDOF, BodyDims, neutral_pose
from trackerd.model.camera import Camera
from trackerd.records import Observation
from trackerd.track.config import TrackerConfig
from trackerd.track.engine import Sampling, SwarmEngine
from trackerd.track.geometry import project_trapezoids

__all__ = ["AutomaticStart", "start_sigma", "silhouette_center", "extent_scale", "flipped_pose"]


def start_sigma() -> np.ndarray:
    """Search spread around a neutral pose for the automatic start."""
    s = np.empty(NDOF)
    table = {"position": 0.08, "orientation": 0.15, "spine": 0.15, "arms": 0.6, "legs": 0.35}
    for i, g in enumerate(DOF_GROUPS):
        s[i] = table[g]
    s[DOF_INDEX["root_z"]] = 0.05
    return s


def silhouette_center(cameras: list[Camera], observations: list[Observation], min_cameras: int = 2):
    """Least-squares closest point to the rays through the silhouettes' centroids (or None)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    used = 0
    for cam, obs in zip(cameras, observations):
        if not obs.valid:
            continue
        ys, xs = np.nonzero(obs.silhouette)
        if xs.size < 20:
            continue
        d = cam.pixel_rays(np.array([xs.mean(), ys.mean()]))
        o = cam.center
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ o
        used += 1
    if used < min_cameras:
        return None
    return np.linalg.solve(A, b)


def extent_scale(cameras: list[Camera], observations: list[Observation], state, body: BodyDims,
                 min_cameras: int = 2) -> float | None:
    """The body scale the silhouettes ask for: per camera, the silhouette's extent along the image of
    the world's up axis (at the body's root) over the model's (pose ``state`` with ``body``, its
    trapezoids' corners), the median over the cameras; None with fewer than ``min_cameras`` cameras
    where both lie wholly inside the image (a person cut off at the border gives no height).

    The fitness can't tell the scale at the start: a body a few per cent too large covers the pose's
    errors. The extents compare the same pose's outline with the silhouette's, pixel for pixel."""
    quads, ok = project_trapezoids(np.asarray(state, dtype=np.float64)[None], body, cameras)
    root = np.asarray(state, dtype=np.float64)[:3]
    ratios = []
    for c, (cam, obs) in enumerate(zip(cameras, observations)):
        if not obs.valid or not ok[0, c].any():
            continue
        ys, xs = np.nonzero(obs.silhouette)
        h, w = obs.silhouette.shape
        if xs.size < 20 or xs.min() == 0 or ys.min() == 0 or xs.max() == w - 1 or ys.max() == h - 1:
            continue
        corners = quads[0, c][ok[0, c]].reshape(-1, 2)
        if corners.min() < 0 or np.any(corners.max(axis=0) > (w, h)):
            continue
        up = cam.project(np.stack([root, root + (0.0, 0.0, 0.5)]))
        d = up[0] - up[1]                 # image direction of "up", pointing down the person
        n = np.linalg.norm(d)
        if not np.isfinite(n) or n < 1e-6:
            continue
        d = d / n
        t_sil = (xs + 0.5) * d[0] + (ys + 0.5) * d[1]
        t_model = corners @ d
        model = t_model.max() - t_model.min()
        if model > 1.0:
            # pixel centres span one pixel less than the area they cover
            ratios.append((t_sil.max() - t_sil.min() + 1.0) / model)
    if len(ratios) < min_cameras:
        return None
    return float(np.median(ratios))


def flipped_pose(state: np.ndarray) -> np.ndarray:
    """The front/back mirror hypothesis: heading turned by pi, left and right limbs swapped,
    forward flexion of shoulders and hips negated, twists negated."""
    s = np.asarray(state, dtype=np.float64).copy()
    out = s.copy()
    out[DOF_INDEX["root_yaw"]] = (s[DOF_INDEX["root_yaw"]] + 2 * np.pi) % (2 * np.pi) - np.pi
    out[DOF_INDEX["root_pitch"]] = -s[DOF_INDEX["root_pitch"]]
    out[DOF_INDEX["torso_flex"]] = -s[DOF_INDEX["torso_flex"]]
    for a, b in (("l_shoulder", "r_shoulder"), ("l_hip", "r_hip")):
        for dof, sign in (("flex", -1.0), ("abd", 1.0), ("twist", -1.0)):
            out[DOF_INDEX[f"{a}_{dof}"]] = sign * s[DOF_INDEX[f"{b}_{dof}"]]
            out[DOF_INDEX[f"{b}_{dof}"]] = sign * s[DOF_INDEX[f"{a}_{dof}"]]
    for a, b in (("l_elbow_flex", "r_elbow_flex"), ("l_knee_flex", "r_knee_flex")):
        out[DOF_INDEX[a]], out[DOF_INDEX[b]] = s[DOF_INDEX[b]], s[DOF_INDEX[a]]
    return np.clip(out, DOF_LOWER, DOF_UPPER)


class AutomaticStart:
    """The automatic start on its own swarm (``advanced.init_particles`` x ``init_iterations``, the
    paper's flat PSO with the inner edges, spreads of :func:`start_sigma`): locate the person, search
    heading and pose for each candidate body, resolve front/back, scale the body to the silhouettes.

    ``body_mode``: "auto" (compare the presets ``advanced.init_bodies``, then scale), "preset" (the
    given body, scaled) or "fixed" (the given body as it is)."""

    def __init__(self, cameras: list[Camera], config: TrackerConfig, device: str):
        self.cameras = cameras
        a = config.advanced
        self.config = config.replace(particles=a.init_particles, iterations=a.init_iterations, schedule="flat",
                                     advanced=dict(adaptive_spread=0.0, wide_every=0, trunk_coupling=0.0,
                                                   pose_prior={}, limb_reset_every=0, forearm_reset_every=0,
                                                   appearance=0.0, body_fit_rounds=0))
        self.advanced = a
        self.device = device
        self._engine: SwarmEngine | None = None
        self.done = 0               # searches run (the daemon's status line shows the start's progress)

    def planned(self, n_bodies: int, body_mode: str) -> int:
        """The searches of :meth:`searches` for ``n_bodies`` candidate bodies (the scale may stop early)."""
        return n_bodies * self.advanced.init_headings + 3 + (0 if body_mode == "fixed" else 2)

    def engine(self, body: BodyDims) -> SwarmEngine:
        if self._engine is None:
            sig = start_sigma()
            self._engine = SwarmEngine(self.cameras, body, self.config, device=self.device,
                                       seed=self.config.seed + 1,
                                       sampling=Sampling(sig, 0.25 * sig, sig, np.zeros(NDOF)))
        return self._engine

    def _search(self, eng: SwarmEngine, body: BodyDims, start: np.ndarray, rounds: int, sigma_scale=1.0):
        self.done += 1
        eng.set_body(body)
        sig = start_sigma() * sigma_scale
        eng.set_sampling(sigma=sig, sigma_v=0.25 * sig, vmax=sig)
        eng.set_center(start)
        best = None
        for _ in range(rounds):
            r = eng.run_frame()
            if best is None or r.fitness <= best.fitness:
                best = r
        eng.set_center(best.state)
        return best

    def searches(self, eng: SwarmEngine, bodies: list[BodyDims], body_mode: str, center_of, observations_of):
        """The start as a sequence of short searches on ``eng``, with whatever observations it holds:
        yields (best FrameResult so far, its body) after each search and returns the final
        (FrameResult, body). ``center_of()`` gives the person's latest position, ``observations_of()``
        the latest observations."""
        a = self.advanced
        best, best_body = None, None
        for body in bodies:
            for h in range(a.init_headings):
                yaw = -np.pi + (h + 0.5) * 2 * np.pi / a.init_headings
                center = center_of()
                start = neutral_pose(body, center[0], center[1], yaw)
                r = self._search(eng, body, start, a.init_rounds)
                if best is None or r.fitness < best.fitness:
                    best, best_body = r, body
                yield best, best_body
        # front/back: cones are symmetric about their axes, so a body turned by a half turn with
        # mirrored limbs casts nearly the same silhouettes; only knees and elbows (which bend one
        # way) tell them apart. Give both the same polishing search and keep the better.
        flip = self._search(eng, best_body, flipped_pose(best.state), a.init_rounds, sigma_scale=0.5)
        yield best, best_body
        keep = self._search(eng, best_body, best.state, a.init_rounds, sigma_scale=0.5)
        best = flip if flip.fitness < keep.fitness else keep
        yield best, best_body
        # a short polish of the chosen pose, then the scale: the body scaled to the silhouettes'
        # height (extent_scale), the pose polished again
        r = self._search(eng, best_body, best.state, a.init_rounds, sigma_scale=0.3)
        if r.fitness < best.fitness:
            best = r
        if body_mode == "fixed":
            return best, best_body
        base, factor = best_body, 1.0
        for _ in range(2):      # the pose fitted to a wrong body makes up for part of it: twice
            s = extent_scale(self.cameras, observations_of(), best.state, best_body, a.init_min_cameras)
            if s is None or abs(s - 1.0) < 0.005:
                break
            yield best, best_body
            s = float(np.clip(factor * s, 1.0 - a.init_scale_range, 1.0 + a.init_scale_range)) / factor
            factor *= s
            body = base.scaled(factor, name=f"{base.name}x{factor:.3f}")
            start = best.state.copy()
            start[DOF_INDEX["root_z"]] *= s   # the feet stay on the floor
            best, best_body = self._search(eng, body, start, a.init_rounds, sigma_scale=0.3), body
        return best, best_body
