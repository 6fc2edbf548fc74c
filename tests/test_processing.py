"""Image processing: silhouettes, shadow suppression, edges, distance maps, background models, pool."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from trackerd.errors import ConfigError, InputError
from trackerd.imaging.processing import (AdaptiveBackground, MedianBackground, ProcessingConfig, ProcessingPool,
                                 StaticPlate, build_observation, clean_mask, distance_map,
                                 silhouette_edges)
from trackerd.records import FrameSet, Observation

W, H = 320, 180            # input frames; tracking at 160x90 keeps the tests fast
TRACK = (160, 90)
CENTER, AXES = (150, 95), (40, 70)


def make_plate(seed=0) -> np.ndarray:
    """A smooth colour gradient with mild texture (a plausible empty scene)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    plate = np.dstack([60 + 120 * xx / W, 80 + 100 * yy / H, 170 - 60 * xx / W])
    plate += rng.uniform(0, 20, plate.shape)
    return cv2.GaussianBlur(np.clip(plate, 0, 255).astype(np.uint8), (5, 5), 0)


def ellipse_mask(center=CENTER, axes=AXES, shape=(H, W)) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.ellipse(m, center, axes, 0, 0, 360, 1, -1)
    return m


def make_frame(plate, seed=1, center=CENTER, shadow=True, noise=3.0) -> np.ndarray:
    """plate + a darker shadow patch with the plate's chroma + a filled green ellipse + noise."""
    rng = np.random.default_rng(seed)
    f = plate.astype(np.float32)
    if shadow:
        f[130:178, 90:260] *= 0.7          # same chroma, 30 % darker: a soft cast shadow at the feet
    cv2.ellipse(f, center, AXES, 0, 0, 360, (40, 200, 60), -1)
    f += rng.normal(0, noise, f.shape)
    return np.clip(f, 0, 255).astype(np.uint8)


def iou(a, b) -> float:
    a, b = a.astype(bool), b.astype(bool)
    return float((a & b).sum() / max(1, (a | b).sum()))


def small_truth(mask):
    return cv2.resize(mask, TRACK, interpolation=cv2.INTER_NEAREST)


# the silhouette's own boundary as the edge map (not the default, which adds Canny edges inside it):
# what most tests here check
CFG = ProcessingConfig(tracking_size=TRACK, close_size=5, distance_max=20.0, edge_method="silhouette")


def test_plate_silhouette_iou_and_shadow_suppressed():
    plate = make_plate()
    frame = make_frame(plate)
    obs = build_observation(frame, plate, CFG)
    assert isinstance(obs, Observation) and obs.valid
    assert obs.silhouette.shape == (TRACK[1], TRACK[0]) and obs.silhouette.dtype == np.uint8
    assert set(np.unique(obs.silhouette)) <= {0, 1}
    truth = small_truth(ellipse_mask())
    assert iou(obs.silhouette, truth) >= 0.95
    # the shadow region outside the ellipse is background
    shadow = np.zeros((H, W), np.uint8)
    shadow[130:178, 90:260] = 1
    shadow_only = small_truth(shadow) & (1 - cv2.dilate(truth, np.ones((3, 3), np.uint8)))
    assert obs.silhouette[shadow_only.astype(bool)].mean() < 0.01
    # without shadow suppression the shadow becomes foreground: the test above can fail
    raw = build_observation(frame, plate, ProcessingConfig(tracking_size=TRACK, close_size=5,
                                                           shadow_suppression=False, max_components=0))
    assert raw.silhouette[shadow_only.astype(bool)].mean() > 0.9
    assert iou(raw.silhouette, truth) < 0.8


def test_model_object_equals_plate_image_and_is_reused():
    plate = make_plate()
    bg = StaticPlate(plate)
    for seed in (1, 2):
        frame = make_frame(plate, seed=seed)
        a = build_observation(frame, bg, CFG)
        b = build_observation(frame, plate, CFG)
        np.testing.assert_array_equal(a.silhouette, b.silhouette)
        np.testing.assert_array_equal(a.distance, b.distance)


def test_edges_are_silhouette_boundary_and_distance_map():
    plate = make_plate()
    obs = build_observation(make_frame(plate), plate, CFG)
    sil, edges, dist = obs.silhouette, obs.edges, obs.distance
    assert edges.dtype == np.uint8 and set(np.unique(edges)) <= {0, 1}
    assert edges.sum() > 0
    assert np.all(sil[edges == 1] == 1)               # boundary pixels lie inside the silhouette
    inner = cv2.erode(sil, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)))
    assert not np.any(edges & inner)                  # interior pixels are not edges
    assert dist.dtype == np.float32 and dist.shape == sil.shape
    assert dist.min() >= 0.0 and dist.max() <= 1.0
    assert np.all(dist[edges == 1] == 0.0)
    # brute force check against the true Euclidean distance (mask-3 is an approximation: 5 %)
    ys, xs = np.nonzero(edges)
    for (y, x) in [(45, 10), (5, 5), (48, 75), (80, 150), (20, 100)]:
        d = np.sqrt(((ys - y) ** 2 + (xs - x) ** 2).min())
        expect = min(d / CFG.distance_max, 1.0)
        assert abs(dist[y, x] - expect) <= 0.05 * max(expect, 0.05) + 1e-6, (y, x, dist[y, x], expect)
    # increases away from the edge along a row through the ellipse centre, outwards
    row = int(np.median(ys))
    right = xs[ys == row].max()
    profile = dist[row, right:right + 15]
    assert np.all(np.diff(profile) > 0)


def test_distance_map_helpers():
    e = np.zeros((30, 40), np.uint8)
    assert np.all(distance_map(e, 10.0) == 1.0)       # no edges anywhere: everything is far
    e[15, 20] = 1
    d = distance_map(e, 10.0)
    assert d[15, 20] == 0.0 and abs(d[15, 25] - 0.5) < 0.03 and d[0, 0] == 1.0
    m = np.zeros((10, 10), np.uint8)
    m[2:8, 2:8] = 1
    b = silhouette_edges(m)
    assert b.sum() == 20 and b[2, 2] == 1 and b[4, 4] == 0
    full = np.ones((5, 6), np.uint8)                  # image border counts as background
    assert silhouette_edges(full).sum() == 2 * 6 + 2 * 3


def test_clean_mask_keeps_largest_component_and_fills_small_holes():
    cfg = ProcessingConfig(tracking_size=None, open_size=0, close_size=0, min_component_area=5)
    m = np.zeros((100, 100), np.uint8)
    m[10:60, 10:50] = 255          # big
    m[30:34, 25:29] = 0            # a small hole: filled
    m[80:90, 80:90] = 255          # small blob: dropped (max_components=1)
    sil = clean_mask(m, cfg)
    assert sil[80:90, 80:90].sum() == 0 and sil[30:34, 25:29].all() and sil[10:60, 10:50].all()
    cfg2 = ProcessingConfig(tracking_size=None, open_size=0, close_size=0, max_components=2,
                            keep_fraction=0.01, min_component_area=5, fill_holes_max=0.0)
    sil2 = clean_mask(m, cfg2)
    assert sil2[80:90, 80:90].all() and sil2[30:34, 25:29].sum() == 0
    # a large hole (an arm touching the hip) is kept
    m2 = np.zeros((100, 100), np.uint8)
    m2[10:90, 10:90] = 255
    m2[30:70, 30:70] = 0
    assert clean_mask(m2, cfg)[30:70, 30:70].sum() == 0


def test_canny_edge_option_adds_inner_edges():
    plate = make_plate()
    frame = make_frame(plate)
    cv2.line(frame, (150, 40), (150, 150), (255, 255, 255), 3)   # a strong line inside the subject
    base = build_observation(frame, plate, CFG)
    both = build_observation(frame, plate, ProcessingConfig(tracking_size=TRACK, close_size=5,
                                                            edge_method="silhouette+canny",
                                                            distance_max=20.0))
    assert both.edges.sum() > base.edges.sum()
    assert np.all(both.edges >= base.edges)
    assert np.all(both.silhouette == base.silhouette)


def _sequence(plate, n, seed=0):
    """Frames with the ellipse moving left to right (so a median of them is the empty plate)."""
    out = []
    for i in range(n):
        cx = 40 + int(240 * i / max(1, n - 1))
        out.append(make_frame(plate, seed=seed + i, center=(cx, 95), shadow=False, noise=2.0))
    return out


def test_median_background_after_warmup():
    plate = make_plate()
    bg = MedianBackground(9)
    for f in _sequence(plate, 9):
        o = build_observation(f, bg, CFG)
    assert bg.ready
    frame = make_frame(plate, seed=99, shadow=False)
    obs = build_observation(frame, bg, CFG)
    assert obs.valid and iou(obs.silhouette, small_truth(ellipse_mask())) >= 0.9


def test_median_background_invalid_while_collecting():
    plate = make_plate()
    bg = MedianBackground(5)
    o = build_observation(make_frame(plate), bg, CFG)
    assert not o.valid and o.silhouette.sum() == 0 and o.shape == (TRACK[1], TRACK[0])


@pytest.mark.parametrize("method", ["mog2", "knn"])
def test_adaptive_background_after_warmup(method):
    plate = make_plate()
    rng = np.random.default_rng(5)
    bg = AdaptiveBackground(method, warmup_frames=20, learning_rate=0.0, history=100)
    for i in range(20):       # empty scene with sensor noise
        f = np.clip(plate.astype(np.float32) + rng.normal(0, 2, plate.shape), 0, 255).astype(np.uint8)
        assert not build_observation(f, bg, CFG).valid
    truth = small_truth(ellipse_mask())
    frame = make_frame(plate, seed=7, shadow=False, noise=2.0)
    for _ in range(5):        # learning rate 0: a still subject does not fade
        obs = build_observation(frame, bg, CFG)
        assert obs.valid and iou(obs.silhouette, truth) >= 0.9


def test_config_validation_names_field():
    with pytest.raises(ConfigError, match=r"processing.background.*plate, median, mog2, knn.*mgo2"):
        ProcessingConfig.from_dict({"background": "mgo2"})
    with pytest.raises(ConfigError, match=r"processing.tracking_size: expected a list of 2 items \(\[width, height\]"):
        ProcessingConfig.from_dict({"tracking_size": [480]})
    with pytest.raises(ConfigError, match="processing.distance_max"):
        ProcessingConfig.from_dict({"distance_max": 0})
    with pytest.raises(ConfigError, match=r"cfg.yaml: processing.thresold.*did you mean 'threshold'"):
        ProcessingConfig.from_dict({"thresold": 3}, source="cfg.yaml")
    c = ProcessingConfig.from_dict({"tracking_size": [320, 180], "background": "knn"})
    assert c.tracking_size == (320, 180) and c.background == "knn"


def test_bad_inputs_are_rejected():
    plate = make_plate()
    with pytest.raises(InputError, match="frame"):
        build_observation(np.zeros((H, W, 3), np.float32), plate, CFG)
    with pytest.raises(InputError, match="background plate"):
        build_observation(make_frame(plate), np.zeros((100, 100, 3), np.uint8), CFG)
    with pytest.raises(InputError, match="background"):
        build_observation(make_frame(plate), "plate.png", CFG)


def test_pool_equals_serial_and_handles_missing_cameras():
    plates = [make_plate(seed=s) for s in range(4)]
    frames = [make_frame(p, seed=10 + c, center=(120 + 10 * c, 95)) for c, p in enumerate(plates)]
    images = list(frames)
    images[2] = None
    fs = FrameSet(seq=3, index=7, images=images, t_capture=[0.0, 0.0, float("nan"), 0.0],
                  valid=[True, True, False, True])
    with ProcessingPool(4, CFG, workers=2, plates=plates) as pool:
        par = pool.process(fs)
        assert fs.timings["processing"] > 0 and "processing.segment" in fs.timings
        ser = pool.process_serial(fs)
    assert par.seq == 3 and par.index == 7 and par.frameset is fs
    for c in range(4):
        a, b = par.observations[c], ser.observations[c]
        assert a.valid == b.valid == (c != 2)
        np.testing.assert_array_equal(a.silhouette, b.silhouette)
        np.testing.assert_array_equal(a.edges, b.edges)
        np.testing.assert_array_equal(a.distance, b.distance)
        if c != 2:
            ref = build_observation(frames[c], plates[c], CFG)
            np.testing.assert_array_equal(a.distance, ref.distance)
    miss = par.observations[2]
    assert miss.shape == (TRACK[1], TRACK[0]) and not miss.silhouette.any() and not miss.distance.any()


def test_pool_survives_a_failing_camera():
    plates = [make_plate(), make_plate(1)]
    bad = np.zeros((H, W), np.float64)          # not uint8: that camera fails, the other goes on
    fs = FrameSet(seq=0, index=0, images=[make_frame(plates[0]), bad], t_capture=[0.0, 0.0],
                  valid=[True, True])
    with ProcessingPool(2, CFG, workers=2, plates=plates) as pool:
        out = pool.process(fs)
        assert pool.errors == 1
    assert out.observations[0].valid and not out.observations[1].valid


def test_pool_requires_plates_for_plate_method():
    with pytest.raises(ConfigError, match="plate"):
        ProcessingPool(2, CFG, workers=1)


def _clean_full_frame(mask, cfg):
    """The straightforward whole-frame version of clean_mask (the reference for the ROI version)."""
    from trackerd.imaging.processing import _ellipse, _fill_holes
    k = _ellipse(cfg.open_size)
    if k is not None:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
    k = _ellipse(cfg.close_size)
    if k is not None:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return np.zeros(mask.shape, np.uint8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-areas, kind="stable")
    keep = [int(i) + 1 for i in order
            if areas[i] >= cfg.min_component_area and areas[i] >= cfg.keep_fraction * areas[order[0]]]
    if cfg.max_components > 0:
        keep = keep[:cfg.max_components]
    if keep and cfg.near_fraction > 0:        # pieces near the largest one's box
        x, y, bw, bh = stats[int(order[0]) + 1, :4]
        g = int(cfg.near_fraction * bh)
        ys, xs = np.nonzero(labels)
        inside = (xs >= x - g) & (xs < x + bw + g) & (ys >= y - g) & (ys < y + bh + g)
        near = {int(j) for j in labels[ys[inside], xs[inside]] if stats[j, cv2.CC_STAT_AREA] >= cfg.min_component_area}
        keep = sorted(set(keep) | near)
    lut = np.zeros(n, np.uint8)
    lut[keep] = 1
    sil = lut[labels]
    return _fill_holes(sil, cfg.fill_holes_max) if cfg.fill_holes_max > 0 and keep else sil


@pytest.mark.parametrize("seed", range(12))
def test_roi_clean_and_distance_equal_whole_frame(seed):
    """clean_mask and distance_map work on the foreground's bounding box only; the result must be
    the whole frame's, bit for bit, also for blobs at the image border and for speckle noise."""
    rng = np.random.default_rng(seed)
    h, w = 90 + seed, 160 - seed
    m = np.zeros((h, w), np.uint8)
    for _ in range(rng.integers(1, 4)):
        c = (int(rng.integers(-10, w + 10)), int(rng.integers(-10, h + 10)))
        ax = (int(rng.integers(3, 40)), int(rng.integers(3, 40)))
        cv2.ellipse(m, c, ax, float(rng.uniform(0, 180)), 0, 360, 255, -1)
    m[rng.random((h, w)) < 0.01 * (seed % 3)] = 255            # speckle noise
    cfg = ProcessingConfig(tracking_size=None, close_size=int(rng.choice([0, 5, 7, 11])),
                           max_components=int(rng.integers(0, 3)), min_component_area=10,
                           near_fraction=float(rng.choice([0.0, 0.25, 0.6])))
    sil = clean_mask(m, cfg)
    np.testing.assert_array_equal(sil, _clean_full_frame(m, cfg))
    edges = silhouette_edges(sil)
    for dmax in (5.0, 30.0, 12.5):
        d = distance_map(edges, dmax)
        if edges.any():
            ref = cv2.distanceTransform(cv2.compare(edges, 0, cv2.CMP_EQ), cv2.DIST_L2, 3)
            ref = np.minimum(ref / np.float32(dmax), 1.0)
        else:
            ref = np.ones(edges.shape, np.float32)
        np.testing.assert_allclose(d, ref, rtol=0, atol=1e-6)
