"""The tracker: per frame, re-diversify the swarm around the last best pose, run K PSO iterations,
output the best pose; start automatically (trackerd.track.start) and re-initialise when the track
is lost.

The subject's own body: after the start, a window of tracked frames goes to the body fit
(trackerd.track.bodyfit) and tracking goes on with the fitted proportions (``advanced.body_fit_*``);
the estimate of a frame that set a new body carries its dimensions (PoseEstimate.body_dims).

Lost track: fitness above ``advanced.lost_fitness`` for ``advanced.lost_frames`` frames, a non-finite
pose, or a pelvis outside the capture volume -> state "lost", and the next frame re-initialises.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from trackerd.model.body import DOF_INDEX, NSEG, BodyDims, forward_kinematics, get_body, neutral_pose
from trackerd.model.camera import Camera
from trackerd.records import Observation, PoseEstimate
from trackerd.track import appearance as appear
from trackerd.track.appearance import AppearanceModel
from trackerd.track.bodyfit import FitFrame, fit_steps
from trackerd.track.config import TrackerConfig
from trackerd.track.engine import SwarmEngine
from trackerd.track.start import AutomaticStart, silhouette_center

__all__ = ["Tracker", "TrackerConfig"]

log = logging.getLogger(__name__)


class Tracker:
    """Tracks one person through frame sets of observations (see the module docstring)."""

    def __init__(self, cameras: list[Camera], body: str | BodyDims = "auto",
                 config: TrackerConfig | None = None, device: str = "cpu"):
        self.cameras = list(cameras)
        self.config = config or TrackerConfig()
        self.device = device
        # "auto": the automatic start picks the preset and its scale; a preset name: only the scale;
        # BodyDims: exactly these dimensions
        self.body_mode = "auto" if body == "auto" else "fixed" if isinstance(body, BodyDims) else "preset"
        self.body = body if isinstance(body, BodyDims) else get_body("medium" if body == "auto" else body)
        self.engine = SwarmEngine(self.cameras, self.body, self.config, device=device)
        self.start = AutomaticStart(self.cameras, self.config, device)
        self._start = None          # the automatic start in progress (init_slice > 0), a generator
        self._start_total: int | None = None   # searches the start in progress plans (progress)
        self._start_center = self._start_obs = None
        self.initialized = False
        self.lost_count = 0
        self.last_state: np.ndarray | None = None
        self._appearance: AppearanceModel | None = None   # the cones' colours of the current track
        self._appearance_on_device = False   # the device path followed them since (engine.models)
        self.fits_done = 0
        self._window: list[FitFrame] = []
        self._tracked = 0               # tracked frames since the start (the window's spacing)
        self._new_body = False          # this frame set a new body: its estimate reports the dims
        self._fit = None                # a body fit in progress (trackerd.track.bodyfit.fit_steps)
        self.fit_rng = np.random.default_rng(self.config.seed + 7919)

    # ------------------------------------------------------------------ helpers
    def _obs_arrays(self, observations: list[Observation]):
        """Per-camera maps (references, no copies: the engine copies them once into its staging
        buffers), validity and colour images (None where an observation has none); a missing camera
        gets empty maps, and the kernels ignore it."""
        if len(observations) != len(self.cameras):
            raise ValueError(f"{len(observations)} observations for {len(self.cameras)} cameras")
        h, w = self.engine.height, self.engine.width
        empty_sil = empty_dist = None
        sils, dists, images = [], [], []
        valid = np.zeros(len(observations), np.int32)
        for c, o in enumerate(observations):
            if o.valid:
                if o.silhouette.shape != (h, w) or o.distance.shape != (h, w):
                    raise ValueError(f"camera {c}: observation {o.silhouette.shape} != tracking size {(h, w)}")
                if o.image is not None and o.image.shape != (h, w, 3):
                    raise ValueError(f"camera {c}: observation image {o.image.shape} != tracking size {(h, w, 3)}")
                sils.append(o.silhouette)       # any non-zero pixel is silhouette for the kernels
                dists.append(o.distance)
                images.append(o.image)
                valid[c] = 1
            else:
                if empty_sil is None:
                    empty_sil, empty_dist = np.zeros((h, w), np.uint8), np.ones((h, w), np.float32)
                sils.append(empty_sil)
                dists.append(empty_dist)
                images.append(None)
        return sils, dists, valid, images

    @property
    def start_progress(self) -> tuple[int, int] | None:
        """(searches done, searches planned) while an automatic start is in progress, else None: the
        daemon's status line shows it (a start takes many frame times on a CPU)."""
        if self._start_total is None or self.initialized:
            return None
        return min(self.start.done, self._start_total), self._start_total

    def initialize(self, sils, dists, valid, observations) -> tuple | None:
        """Automatic start on this frame: (FrameResult, body, finished), or None when the person can't
        be located. With ``init_slice`` > 0 each frame runs at most that many of the start's searches
        on its own observations, so no frame waits for the whole start (the daemon's worst-case
        latency); until the last one, ``finished`` is False and the result is the best so far."""
        a = self.config.advanced
        center = silhouette_center(self.cameras, observations, a.init_min_cameras)
        if center is None:
            self._start = None      # the person is gone: a later start begins again
            return None
        eng = self.start.engine(self.body)
        eng.set_observations(sils, dists, valid)
        self._start_center, self._start_obs = center, observations
        if self._start is None:
            bodies = [get_body(n) for n in a.init_bodies] if self.body_mode == "auto" else [self.body]
            self._start = self.start.searches(eng, bodies, self.body_mode, lambda: self._start_center,
                                              lambda: self._start_obs)
            self._start_total, self.start.done = self.start.planned(len(bodies), self.body_mode), 0
            log.info("automatic start: %d searches (body and heading, front/back, scale)", self._start_total)
        n = 0
        while a.init_slice == 0 or n < a.init_slice:
            try:
                best, body = next(self._start)
            except StopIteration as done:
                self._start = None
                return (*done.value, True)
            n += 1
        return best, body, False

    def adopt(self, state) -> None:
        """Go on from ``state`` (a pose of this frame found elsewhere, e.g. another pass over the
        recording) as if this frame's search had found it; the motion model restarts from rest."""
        state = np.asarray(state, dtype=np.float64)
        self.engine.set_center(state)
        self.last_state = state
        self.engine.reset_spread()

    def start_at(self, state, body: BodyDims, appearance: AppearanceModel | None = None) -> None:
        """Begin tracking from ``state`` with ``body``: the end of the automatic start, or a backward
        pass from where the forward pass ended (``appearance``: the forward track's cone colours;
        else the track has none until :meth:`learn_appearance`)."""
        self.body = body
        self.engine.set_body(body)
        self._new_body = True
        self._window, self._tracked, self._fit = [], 0, None
        self._set_appearance(appearance)
        self.initialized = True
        self.lost_count = 0
        self._start = None
        self.adopt(state)

    @property
    def appearance(self) -> AppearanceModel | None:
        """The cones' colours of the current track (None: none learnt); after device-path frames
        the model the device followed (a synchronising read)."""
        if self._appearance_on_device and self._appearance is not None:
            colours, enabled, samples = self.engine.appearance_model()
            self._appearance = AppearanceModel(colours=colours, enabled=enabled, samples=samples)
            self._appearance_on_device = False
        return self._appearance

    def _set_appearance(self, model: AppearanceModel | None) -> None:
        self._appearance = model
        self._appearance_on_device = False
        if self.config.advanced.appearance > 0:
            if model is None:
                self.engine.set_appearance(np.zeros((NSEG, 3)), np.zeros(NSEG, bool))
            else:
                self.engine.set_appearance(model.colours, model.enabled, model.samples)

    def learn_appearance(self, state, observations: list[Observation]) -> AppearanceModel | None:
        """With the appearance term on: the cones' colours seen with ``state`` in ``observations``,
        the track's model from now on (followed at ``advanced.appearance_update`` once there is one)."""
        a = self.config.advanced
        if a.appearance <= 0:
            return None
        seen = appear.learn(state, self.body, self.cameras, [o.image if o.valid else None for o in observations],
                            [o.silhouette for o in observations], a.appearance_samples,
                            min_samples=a.appearance_min_samples)
        model = seen if self.appearance is None else appear.follow(self.appearance, seen, a.appearance_update)
        self._set_appearance(model)
        return model

    def swarm_sample(self, limit: int = 32) -> np.ndarray | None:
        """Up to ``limit`` particles' states (n, 26) after the last tracked frame, evenly picked from
        the swarm (a synchronising read of the particles: for the viewer's sampled frames only); None
        while the track is not initialised."""
        if not self.initialized or getattr(self, "engine", None) is None:
            return None
        x = self.engine.swarm_positions()
        step = max(1, -(-x.shape[0] // max(1, int(limit))))
        return np.array(x[::step], dtype=np.float64)

    def reset(self) -> None:
        self._fit = None                # a fit of the lost track's frames is dropped
        self.initialized = False
        self.lost_count = 0
        self.last_state = None
        self._start = None

    def _inside_volume(self, state) -> bool:
        lo, hi = np.asarray(self.config.volume_min), np.asarray(self.config.volume_max)
        return bool(np.all(np.isfinite(state)) and np.all(state[:3] >= lo) and np.all(state[:3] <= hi))

    # --------------------------------------------------------------------- step
    def step(self, observations: list[Observation], frame: int = 0, maps=None) -> PoseEstimate:
        """Estimate the pose of one frame set. ``maps``: the same frame set's maps on the device
        (trackerd.imaging.device.DeviceMaps): while tracking, the engine takes them without a host
        round trip (``observations`` is then never read; it may be a LazyObservations that copies
        the maps to the host on first access, which the automatic start does)."""
        t0 = time.perf_counter()
        if maps is not None and self.initialized and self.engine.accepts(maps):
            if len(observations) != len(self.cameras):
                raise ValueError(f"{len(observations)} observations for {len(self.cameras)} cameras")
            return self._step_device(maps, observations, frame, t0)
        sils, dists, valid, images = self._obs_arrays(observations)
        ncam = len(self.cameras)
        if not self.initialized:
            found = self.initialize(sils, dists, valid, observations)
            if found is None:
                state = self.last_state if self.last_state is not None else neutral_pose(self.body)
                return self._estimate(frame, state, 1.0, np.full(ncam, np.nan), np.full(ncam, np.nan),
                                      "initializing", [], t0)
            res, body, finished = found
            if not finished:        # a sliced start still going on: its best pose so far
                return self._masked(frame, res, valid, "initializing", t0, body=body)
            self.start_at(res.state, body)
            model = self.learn_appearance(res.state, observations)
            log.info("frame %d: initialised (body %s, fitness %.3f%s)", frame, body.name, res.fitness,
                     f", colours of {model.describe()}" if model is not None else "")
            return self._masked(frame, res, valid, "initializing", t0)
        self.engine.set_observations(sils, dists, valid, images)
        res = self.engine.run_frame()
        state = res.state
        yaw = state[DOF_INDEX["root_yaw"]]
        if abs(yaw) > np.pi and np.isfinite(yaw):   # keep the heading inside the limits
            wrapped = state.copy()
            wrapped[DOF_INDEX["root_yaw"]] = (yaw + np.pi) % (2 * np.pi) - np.pi
            self.engine.set_center(wrapped)
            state = wrapped
            res.state = state
        status, _ = self._judge(frame, res, state)
        if status == "tracking":
            if self.config.advanced.appearance_update > 0:
                self.learn_appearance(state, observations)
            self._collect_for_fit(frame, state)
        return self._masked(frame, res, valid, status, t0)

    def _judge(self, frame: int, res, state) -> tuple[str, bool]:
        """("tracking" | "lost", whether the pose is invalid) of a tracking frame's result. Tracking:
        ``state`` becomes the last good pose. Lost: the tracker is reset for a new start, and an
        invalid pose is replaced in ``res`` by the last good one."""
        a = self.config.advanced
        bad = (not np.isfinite(res.fitness)) or not self._inside_volume(state)
        self.lost_count = self.lost_count + 1 if res.fitness > a.lost_fitness else 0
        if not (bad or self.lost_count >= a.lost_frames):
            self.last_state = state
            return "tracking", False
        log.warning("frame %d: track lost (fitness %.3f, pose %s); re-initialising", frame, res.fitness,
                    "invalid" if bad else "valid")
        held = self.last_state          # read before reset() forgets it
        self.reset()                    # the next start's start_at -> adopt resets the spread
        if bad:
            res.state = np.nan_to_num(held if held is not None else state)
        return "lost", bad

    def _collect_for_fit(self, frame, state) -> None:
        """Put every ``body_fit_spacing``-th tracked frame into the window (the observations it was
        just scored on stay on the device: SwarmEngine.keep_observations); a full window starts a
        fit, which then goes on ``body_fit_slice`` launches a frame (all at once with 0); the fit's
        steps replace the engine's maps, and the next frame sets its own."""
        a = self.config.advanced
        if self.body_mode == "fixed" or self.fits_done >= a.body_fit_rounds:
            return
        if self._fit is None:
            self._tracked += 1
            if self._tracked % a.body_fit_spacing:
                return
            slot = len(self._window)
            self.engine.keep_observations(slot)
            self._window.append(FitFrame(np.array(state, np.float64), slot=slot))
            if len(self._window) < a.body_fit_window:
                return
            self._fit = fit_steps(self.engine, self.body, self._window, rng=self.fit_rng,
                                  population=a.body_fit_population, generations=a.body_fit_generations,
                                  scale_range=a.body_fit_range)
            self._fit_ms, self._window = 0.0, []
        t0 = time.perf_counter()
        fit, n = None, 0
        while a.body_fit_slice == 0 or n < a.body_fit_slice:
            try:
                next(self._fit)
            except StopIteration as done:
                fit = done.value
                break
            n += 1
        self._fit_ms += (time.perf_counter() - t0) * 1e3
        if fit is not None:
            self._fit = None
            self._apply_fit(frame, fit)

    def _apply_fit(self, frame, fit) -> None:
        a = self.config.advanced
        self.fits_done += 1
        log.info("frame %d: body fit %d of %d: fitness %.4f -> %.4f over the window (%.0f ms); %s", frame,
                 self.fits_done, a.body_fit_rounds, fit.fitness_before, fit.fitness_after, self._fit_ms,
                 ", ".join(f"{k} x{v:.3f}" for k, v in fit.scales.items()))
        if fit.fitness_after >= fit.fitness_before:
            return
        self.body = fit.body
        self.engine.set_body(fit.body)
        moved = self.last_state.copy()
        moved[DOF_INDEX["root_z"]] += fit.dz
        self.last_state = moved
        self.engine.set_center(moved)
        self._new_body = True
        if self.fits_done >= a.body_fit_rounds:
            self.body_mode = "fixed"          # a later start (a lost track) keeps the subject's body

    def _step_device(self, maps, observations, frame: int, t0: float) -> PoseEstimate:
        """A tracking frame on the device path: the graph wraps the heading, computes the output
        joints and follows the colours (kernels/output.py); the host only judges the track (the body
        fit's window keeps its frames on the device)."""
        self.engine.set_device_observations(maps)
        res = self.engine.run_frame()
        valid = res.valid
        state = res.state
        a = self.config.advanced
        if a.appearance > 0 and a.appearance_update > 0 and self._appearance is not None:
            self._appearance_on_device = True
        joints = res.joints
        status, bad = self._judge(frame, res, state)
        if bad:
            joints = None               # not the graph's pose: the host's forward kinematics
        elif status == "tracking":
            self._collect_for_fit(frame, state)
            if self._new_body:
                joints = None           # the fit changed the body: the joints of the new one, as on the host
        return self._masked(frame, res, valid, status, t0, joints=joints)

    def _masked(self, frame, res, valid, status, t0, body=None, joints=None):
        cf = np.where(valid > 0, res.camera_fitness, np.nan)
        ci = np.where(valid > 0, res.camera_iou, np.nan)
        return self._estimate(frame, res.state, res.fitness, cf, ci, status, list(res.history), t0, body, joints)

    def _estimate(self, frame, state, fit, cam_fit, cam_iou, status, history, t0, body=None,
                  joints=None) -> PoseEstimate:
        state = np.asarray(state, dtype=np.float64)
        body = body or self.body
        if joints is None:
            joints = forward_kinematics(state, body).joints
        dims = None
        if self._new_body and self.initialized:
            dims = {k: v for k, v in body.to_dict().items() if k != "name"}
            self._new_body = False
        return PoseEstimate(frame=int(frame), state=state, joints=joints, fitness=float(fit),
                            camera_fitness=[float(v) for v in cam_fit], camera_overlap=[float(v) for v in cam_iou],
                            tracking_state=status, body=body.name, iterations=self.config.iterations,
                            particles=self.config.particles, gbest_history=[float(h) for h in history],
                            timings={"pso": (time.perf_counter() - t0) * 1000.0}, body_dims=dims)
