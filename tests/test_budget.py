"""tracker.budget: auto (trackerd.track.budget): the ladder is climbed while the measured frame time
fits the limit; fixed budgets and CPU devices keep the configured one; the daemon announces the
budget in its meta message."""
from __future__ import annotations

import pytest

from trackerd.config import ConfigError
from trackerd.track.budget import LADDER, choose_budget, climb
from trackerd.track.config import TrackerConfig

from test_kernels import random_rig
import numpy as np
from trackerd.model.body import BodyDims


def test_climb_takes_the_last_rung_within_the_limit_and_stops_at_the_first_miss():
    cost = {rung: 0.001 * rung[0] * rung[1] for rung in LADDER}     # ms, proportional to evaluations
    asked = []
    best, timed = climb(LADDER, lambda P, K: asked.append((P, K)) or cost[(P, K)], limit_ms=10.5)
    assert best == (500, 20) and timed["500x20"] == pytest.approx(10.0)
    assert asked == list(LADDER[:5])           # 1000 x 20 missed: nothing above it is timed
    assert climb(LADDER, lambda P, K: 99.0, 1.0)[0] is None


def test_fixed_budget_and_cpu_device_keep_the_configured_budget():
    cams = random_rig(np.random.default_rng(1), 2, 64, 48)
    fixed = TrackerConfig.from_dict({"particles": 120, "iterations": 7})
    b = choose_budget(cams, BodyDims(), fixed, "cuda:0", 40.0)
    assert (b.particles, b.iterations) == (120, 7) and "fixed" in b.reason
    auto = TrackerConfig.from_dict({"particles": 120, "iterations": 7, "budget": "auto"})
    b = choose_budget(cams, BodyDims(), auto, "cpu", 40.0)
    assert (b.particles, b.iterations) == (120, 7) and "cpu" in b.reason and not b.timed


def test_auto_budget_times_real_frames_on_the_device():
    """On Warp's CPU device (allowed for the test) with a tiny ladder: each rung is timed by running
    the engine; a generous limit takes the top rung, an impossible one keeps the configured budget."""
    cams = random_rig(np.random.default_rng(2), 2, 64, 48)
    cfg = TrackerConfig.from_dict({"particles": 10, "iterations": 1, "budget": "auto",
                                   "advanced": {"budget_share": 1.0}})
    ladder = ((8, 1), (16, 2))
    b = choose_budget(cams, BodyDims(), cfg, "cpu", 1.0e6, frames=2, ladder=ladder, allow_cpu=True)
    assert (b.particles, b.iterations) == (16, 2) and set(b.timed) == {"8x1", "16x2"}
    assert all(v > 0 for v in b.timed.values()) and "16 particles x 2 iterations" in b.describe()
    b = choose_budget(cams, BodyDims(), cfg, "cpu", 1.0e-6, frames=2, ladder=ladder, allow_cpu=True)
    assert (b.particles, b.iterations) == (10, 1) and "no rung" in b.reason


def test_budget_settings_are_checked():
    with pytest.raises(ConfigError, match="tracker.budget.*fixed, auto"):
        TrackerConfig.from_dict({"budget": "max"})
    with pytest.raises(ConfigError, match=r"tracker.advanced.budget_share.*\(0, 1\]"):
        TrackerConfig.from_dict({"advanced": {"budget_share": 0}})


def test_the_meta_message_announces_the_budget():
    from trackerd.outputs.publisher import Publisher
    pub = Publisher("tcp://127.0.0.1:0", cameras=["a"], body="medium",
                    tracker={"particles": 1000, "iterations": 20, "budget": "auto",
                             "budget_p90_ms": {"1000x20": 3.1}})
    meta = pub._meta()
    assert meta["tracker"]["particles"] == 1000 and meta["tracker"]["budget_p90_ms"]["1000x20"] == 3.1
    assert "tracker" not in Publisher("tcp://127.0.0.1:0")._meta()
