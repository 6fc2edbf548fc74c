"""The floor test (trackerd.imaging.floor): the geometry of its index maps, its rule, and what it
does to the silhouettes of a capsule render whose clothes have the room's colours."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from trackerd.formats.recording import Recording
from trackerd.imaging.floor import FloorCheck, floor_index, rig_floor
from trackerd.imaging.processing import ProcessingConfig, StaticPlate, build_observations
from trackerd.model.camera import Camera
from trackerd.track.offline import recording_observations, tracking_cameras

BVH = Path(__file__).resolve().parent.parent / "trackerd" / "data" / "cmu_131_01.bvh"
SIZE = (192, 108)


def _cams():
    a = Camera.looking_at("a", (4.0, 0.0, 2.5), (0.0, 0.0, 0.5), 160, 90)
    b = Camera.looking_at("b", (0.0, 4.0, 2.5), (0.0, 0.0, 0.5), 160, 90)
    return a, b


def test_index_maps_a_floor_point_to_where_the_other_camera_sees_it():
    """Against the floor plane's homography between the two (distortion-free) cameras, fitted to
    projected floor points: each pixel's index is the homography's image of its centre, rounded."""
    a, b = _cams()
    idx = floor_index(a, b, (-3.0, -3.0, 3.0, 3.0))
    G = np.array([[x, y, 0.0] for x in np.linspace(-1.5, 1.5, 5) for y in np.linspace(-1.5, 1.5, 5)])
    Hab, _ = cv2.findHomography(a.project(G), b.project(G))
    ys, xs = np.nonzero(idx.reshape(a.height, a.width) >= 0)
    assert len(ys) > 1000
    pa = np.column_stack([xs, ys]).astype(np.float64)[:, None, :]
    pb = cv2.perspectiveTransform(pa, Hab)[:, 0, :]
    yb, xb = np.divmod(idx.reshape(a.height, a.width)[ys, xs], b.width)
    assert np.abs(xb - pb[:, 0]).max() <= 0.5 + 1e-6 and np.abs(yb - pb[:, 1]).max() <= 0.5 + 1e-6
    # pixels above the horizon and floor points outside the region have no image
    assert (idx.reshape(a.height, a.width)[0] == -1).all()
    small = floor_index(a, b, (-0.2, -0.2, 0.2, 0.2))
    assert 0 < (small >= 0).sum() < 0.1 * (idx >= 0).sum()


def test_rule_restores_a_shadow_only_where_another_camera_sees_the_floor_lit():
    a, b = _cams()
    fc = FloorCheck([a, b], (-3.0, -3.0, 3.0, 3.0))
    H, W = a.height, a.width
    ia = fc.index[0, 1].reshape(H, W)
    ys, xs = np.nonzero(ia >= 0)
    y, x = ys[len(ys) // 2], xs[len(xs) // 2]          # a pixel of a whose floor point b sees
    zero = np.zeros((H, W), np.uint8)
    quiet_b = np.full((H, W), 255, np.uint8)
    block = zero.copy()
    block[y - 2:y + 3, x - 2:x + 3] = 255              # a 5x5 patch the shadow test removed

    def run(shadow, quiet, present=True):
        masks = [zero.copy(), zero.copy() if present else None]
        return fc.restore(masks, [shadow, None], [zero, quiet if present else None])[0]

    # b sees the floor there lit: the patch was body, it comes back whole
    assert np.array_equal(run(block, quiet_b), block)
    # b sees that floor changed (dark, or covered): a real shadow, it stays removed
    assert run(block, zero).sum() == 0
    # a seam one or two pixels wide (the blur's mixed pixels along an edge) has no core: it stays out
    seam = zero.copy()
    seam[y - 2:y + 3, x] = 255
    seam[y - 2:y + 3, x + 1] = 255
    assert run(seam, quiet_b).sum() == 0
    # a camera without a frame says nothing
    assert run(block, quiet_b, present=False).sum() == 0


def test_with_core_keeps_whole_regions_that_hold_a_core():
    from trackerd.imaging.floor import with_core
    m = np.zeros((20, 30), np.uint8)
    m[2:8, 2:8] = 255                  # a blob with a core
    m[8:15, 7] = 255                   # a one-pixel tail of the blob: kept with it
    m[15:19, 20:22] = 255              # a separate two-pixel-wide strip: no core
    out = with_core(m)
    assert (out[2:8, 2:8] == 255).all() and (out[8:15, 7] == 255).all()
    assert (out[15:19, 20:22] == 0).all()
    assert with_core(np.zeros((5, 5), np.uint8)).sum() == 0


def test_rig_floor_needs_two_cameras_of_one_size():
    a, b = _cams()
    assert rig_floor([a]) is None
    assert rig_floor([a, b.scaled(80, 45)]) is None
    assert isinstance(rig_floor([a, b]), FloorCheck)


@pytest.fixture(scope="module")
def camouflage(tmp_path_factory):
    """A 4-camera capsule render whose shirt and trousers have the room's colours, with cast shadows
    and sensor noise, and its ground-truth masks (the same render without noise and shadow)."""
    from trackerd.sim.synth import synthesize

    root = tmp_path_factory.mktemp("floor")
    kw = dict(cameras=4, size=SIZE, frames=6, seed=7, fmt="png", body_render="capsules", clothing="camouflage",
              subject="mocap", layout="ring")
    synthesize(BVH, root / "gt", noise=0.0, shadow=0.0, **kw)
    synthesize(BVH, root / "rec", noise=2.0, shadow=0.5, **kw)
    gt = Recording.open(root / "gt")
    plates = gt.backgrounds()
    masks = [[cv2.absdiff(f, p).max(2) > 3 for f, p in zip(frames, plates)] for frames in gt.iter_frames()]
    return Recording.open(root / "rec"), masks


def _scores(rec, masks, proc):
    inter = truth = found = 0
    for (_, _, obs, _), gts in zip(recording_observations(rec, proc), masks):
        for o, g in zip(obs, gts):
            s = o.silhouette.astype(bool)
            inter += (s & g).sum()
            truth += g.sum()
            found += s.sum()
    return inter / truth, inter / found


def test_floor_test_recovers_a_body_in_the_rooms_colours(camouflage):
    rec, masks = camouflage
    base = ProcessingConfig(tracking_size=SIZE)
    r_on, p_on = _scores(rec, masks, base)
    r_off, p_off = _scores(rec, masks, base.replace(floor_shadows=False))
    r_none, p_none = _scores(rec, masks, base.replace(shadow_suppression=False))
    assert r_on >= r_off + 0.15, (r_on, r_off)           # the shaded garments come back
    assert p_on >= p_none + 0.02, (p_on, p_none)         # and the cast shadows stay out
    assert p_on >= 0.85


def test_pool_and_offline_path_agree(camouflage):
    from trackerd.imaging.processing import ProcessingPool
    from trackerd.records import FrameSet

    rec, _ = camouflage
    proc = ProcessingConfig(tracking_size=SIZE)
    floor = rig_floor(tracking_cameras(rec, SIZE))
    plates = rec.backgrounds()
    offline = [obs for _, _, obs, _ in recording_observations(rec, proc)]
    with ProcessingPool(4, proc, workers=2, plates=plates, floor=floor) as pool:
        for k, frames in enumerate(rec.iter_frames()):
            fs = FrameSet(seq=k, index=k, images=list(frames), t_capture=[0.0] * 4, valid=[True] * 4)
            for o, p, s in zip(offline[k], pool.process(fs).observations, pool.process_serial(fs).observations):
                assert np.array_equal(o.silhouette, p.silhouette) and np.array_equal(o.silhouette, s.silhouette)
    direct = build_observations(list(next(iter(rec.iter_frames()))), [StaticPlate(p) for p in plates], proc, floor,
                                [(SIZE[1], SIZE[0])] * 4)
    assert all(np.array_equal(a.silhouette, b.silhouette) for a, b in zip(direct, offline[0]))
