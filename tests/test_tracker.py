"""The tracker end to end on model-rendered observations: automatic start, tracking, lost track."""
import numpy as np
import pytest

from trackerd.body import DOF_INDEX, forward_kinematics, get_body
from trackerd.errors import ConfigError
from trackerd.tracker import Tracker, TrackerConfig, silhouette_center
from trackerd.types import Observation

from synthrig import model_observations, rig, walking_pose

FAST = dict(particles=120, iterations=8, init_particles=120, init_iterations=8, init_rounds=1, init_headings=4,
            init_bodies=("medium", "large"), init_scales=(), fps=25)


def joint_error_mm(est, state, body):
    return float(np.linalg.norm(est.joints - forward_kinematics(state, body).joints, axis=1).mean() * 1000)


def test_silhouette_center_locates_the_person():
    body = get_body("medium")
    cams = rig()
    s = walking_pose(body, 0.0, x0=0.4, y0=-0.3)
    c = silhouette_center(cams, model_observations(s, body, cams))
    assert np.linalg.norm(c[:2] - s[:2]) < 0.1
    assert 0.6 < c[2] < 1.4


def test_automatic_start_then_tracking():
    body = get_body("medium")
    cams = rig()
    trk = Tracker(cams, "auto", TrackerConfig(**{**FAST, "init_bodies": ("medium", "large")}))
    errs, states = [], []
    for f in range(10):
        s = walking_pose(body, f / 25)
        est = trk.step(model_observations(s, body, cams), f)
        states.append(est.tracking_state)
        errs.append(joint_error_mm(est, s, body))
        assert np.all(np.isfinite(est.joints))
        assert est.frame == f and len(est.camera_fitness) == 4
    assert states[0] == "initializing" and set(states[1:]) == {"tracking"}
    yaw_err = abs((trk.last_state[DOF_INDEX["root_yaw"]] - 0.8 + np.pi) % (2 * np.pi) - np.pi)
    assert yaw_err < 0.3
    assert trk.body.name.startswith("medium")      # the right preset among medium / large
    assert np.mean(errs) < 60.0, errs
    assert est.fitness < 0.25 and min(est.camera_overlap) > 0.6


def test_no_person_keeps_initializing():
    body = get_body("medium")
    cams = rig(3, 120, 68)
    trk = Tracker(cams, body, TrackerConfig(**FAST))
    empty = [Observation(np.zeros((68, 120), np.uint8), np.zeros((68, 120), np.uint8), np.ones((68, 120), np.float32))
             for _ in cams]
    est = trk.step(empty, 0)
    assert est.tracking_state == "initializing" and not trk.initialized


def test_lost_track_is_detected_and_reinitialised():
    body = get_body("medium")
    cams = rig(4, 160, 90)
    cfg = TrackerConfig(**{**FAST, "lost_frames": 2, "lost_fitness": 0.5})
    trk = Tracker(cams, body, cfg)
    s = walking_pose(body, 0.0)
    trk.step(model_observations(s, body, cams), 0)
    assert trk.initialized
    # the person jumps 1.5 m away: the swarm can't follow, fitness is bad -> lost -> re-initialised
    far = walking_pose(body, 0.0, x0=-1.5, y0=1.2)
    states = [trk.step(model_observations(far, body, cams), f).tracking_state for f in range(1, 5)]
    assert "lost" in states
    assert states[-1] in ("initializing", "tracking")
    est = trk.step(model_observations(far, body, cams), 5)
    assert np.linalg.norm(est.state[:2] - far[:2]) < 0.15


def test_config_rejects_bad_values_naming_the_key():
    with pytest.raises(ConfigError, match="tracker.particles"):
        TrackerConfig.from_dict({"particles": 0}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.nonsense"):
        TrackerConfig.from_dict({"nonsense": 1}, source="x.yaml")
    with pytest.raises(ConfigError, match="tracker.speed.arms"):
        TrackerConfig.from_dict({"speed": {"arms": -1}}, source="x.yaml")
