"""Forward kinematics of the 26-DOF body model against poses whose joint positions are known by hand."""
from __future__ import annotations

import numpy as np
import pytest

from trackerd.model.body import (BONES, DOF_INDEX, DOF_LOWER, DOF_NAMES, DOF_UPPER, JOINT_INDEX, JOINT_PARENTS, JOINTS,
                           NDOF, NSEG, SEGMENTS, BodyDims, forward_kinematics, get_body, joints_dict,
                           list_presets, load_body, neutral_pose)
from trackerd.errors import ConfigError

BODY = BodyDims()
J = JOINT_INDEX


def zero_pose(body: BodyDims = BODY) -> np.ndarray:
    s = np.zeros(NDOF)
    s[2] = body.standing_root_height()
    return s


def fk_joints(state, body: BodyDims = BODY) -> np.ndarray:
    return forward_kinematics(state, body).joints


def random_states(n: int, seed: int = 0) -> np.ndarray:
    """Random states within the joint limits, the root near the origin."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(DOF_LOWER, DOF_UPPER, size=(n, NDOF))
    x[:, 0:2] = rng.uniform(-1.0, 1.0, size=(n, 2))
    x[:, 2] = rng.uniform(0.8, 1.2, size=n)
    return x


def test_zero_pose_joint_positions_from_segment_lengths():
    d = BODY
    j = fk_joints(zero_pose())
    root = np.array([0.0, 0.0, d.standing_root_height()])
    up = np.array([0.0, 0.0, 1.0])
    expect = {
        "pelvis": root,
        "lumbar": root + up * d.pelvis_len,
        "neck": root + up * (d.pelvis_len + d.torso_len),
        "head_top": root + up * (d.pelvis_len + d.torso_len + d.head_len),
        "l_shoulder": root + np.array([0, d.shoulder_half_width, d.pelvis_len + d.torso_len - d.shoulder_drop]),
        "r_shoulder": root + np.array([0, -d.shoulder_half_width, d.pelvis_len + d.torso_len - d.shoulder_drop]),
        "l_hip": root + np.array([0, d.hip_half_width, 0]),
        "r_hip": root + np.array([0, -d.hip_half_width, 0]),
    }
    for side in "lr":
        sh = expect[f"{side}_shoulder"]
        expect[f"{side}_elbow"] = sh - up * d.upper_arm_len
        expect[f"{side}_wrist"] = sh - up * (d.upper_arm_len + d.lower_arm_len)
        hip = expect[f"{side}_hip"]
        expect[f"{side}_knee"] = hip - up * d.upper_leg_len
        expect[f"{side}_ankle"] = hip - up * (d.upper_leg_len + d.lower_leg_len)
    assert set(expect) == set(JOINTS)
    for name, p in expect.items():
        np.testing.assert_allclose(j[J[name]], p, atol=1e-12, err_msg=name)
    # standing: ankles at ankle height, head top at the model height
    assert j[J["l_ankle"], 2] == pytest.approx(d.ankle_height)
    assert j[J["head_top"], 2] == pytest.approx(d.model_height())


@pytest.mark.parametrize("seed", [0, 1])
def test_segment_lengths_equal_the_dims_in_any_pose(seed):
    d = BODY
    want = {"pelvis": d.pelvis_below + d.pelvis_len, "torso": d.torso_len, "head": d.head_len,
            "l_upper_arm": d.upper_arm_len, "r_upper_arm": d.upper_arm_len, "l_lower_arm": d.lower_arm_len,
            "r_lower_arm": d.lower_arm_len, "l_upper_leg": d.upper_leg_len, "r_upper_leg": d.upper_leg_len,
            "l_lower_leg": d.lower_leg_len, "r_lower_leg": d.lower_leg_len}
    fk = forward_kinematics(random_states(20, seed), d)
    lengths = np.linalg.norm(fk.B - fk.A, axis=-1)
    for i, s in enumerate(SEGMENTS):
        np.testing.assert_allclose(lengths[:, i], want[s], atol=1e-12, err_msg=s)
    assert fk.radii.shape == (NSEG, 2) and np.all(fk.radii > 0)
    # bones of connected joints keep their lengths too
    bl = np.linalg.norm(fk.joints[:, [a for a, _ in BONES]] - fk.joints[:, [b for _, b in BONES]], axis=-1)
    assert np.allclose(bl.std(axis=0), 0.0, atol=1e-12)


def test_left_right_symmetry():
    s = zero_pose()
    rng = np.random.default_rng(3)
    for lname in [n for n in DOF_NAMES if n.startswith("l_")]:
        v = rng.uniform(DOF_LOWER[DOF_INDEX[lname]], DOF_UPPER[DOF_INDEX[lname]])
        s[DOF_INDEX[lname]] = v
        s[DOF_INDEX["r_" + lname[2:]]] = v
    s[DOF_INDEX["torso_flex"]] = 0.3
    s[DOF_INDEX["head_flex"]] = 0.2
    s[DOF_INDEX["root_pitch"]] = 0.1
    j = fk_joints(s)
    for name in JOINTS:
        if name.startswith("l_"):
            a, b = j[J[name]], j[J["r_" + name[2:]]]
            np.testing.assert_allclose([a[0], a[1], a[2]], [b[0], -b[1], b[2]], atol=1e-12, err_msg=name)
        elif not name.startswith("r_"):
            assert abs(j[J[name], 1]) < 1e-12, name


def test_elbow_flexion_90_degrees_puts_the_wrist_forward():
    for side in "lr":
        s = zero_pose()
        s[DOF_INDEX[f"{side}_elbow_flex"]] = np.pi / 2
        j = fk_joints(s)
        np.testing.assert_allclose(j[J[f"{side}_wrist"]] - j[J[f"{side}_elbow"]],
                                   [BODY.lower_arm_len, 0.0, 0.0], atol=1e-12)


def test_knee_flexion_moves_the_ankle_backwards():
    for side in "lr":
        s = zero_pose()
        s[DOF_INDEX[f"{side}_knee_flex"]] = np.pi / 2
        j = fk_joints(s)
        np.testing.assert_allclose(j[J[f"{side}_ankle"]] - j[J[f"{side}_knee"]],
                                   [-BODY.lower_leg_len, 0.0, 0.0], atol=1e-12)
        s[DOF_INDEX[f"{side}_knee_flex"]] = 0.4
        j2 = fk_joints(s)
        assert j2[J[f"{side}_ankle"], 0] < -0.1   # behind the knee's vertical


def test_sign_conventions_of_shoulders_hips_and_spine():
    d = BODY
    s = zero_pose()
    s[DOF_INDEX["l_shoulder_flex"]] = np.pi / 2      # raise forward
    s[DOF_INDEX["r_shoulder_abd"]] = np.pi / 2       # raise sideways (to the right for the right arm)
    s[DOF_INDEX["l_hip_flex"]] = np.pi / 2           # thigh forward
    s[DOF_INDEX["r_hip_abd"]] = 0.5                  # right thigh out to the right
    j = fk_joints(s)
    np.testing.assert_allclose(j[J["l_elbow"]] - j[J["l_shoulder"]], [d.upper_arm_len, 0, 0], atol=1e-12)
    np.testing.assert_allclose(j[J["r_elbow"]] - j[J["r_shoulder"]], [0, -d.upper_arm_len, 0], atol=1e-12)
    np.testing.assert_allclose(j[J["l_knee"]] - j[J["l_hip"]], [d.upper_leg_len, 0, 0], atol=1e-12)
    assert j[J["r_knee"], 1] < j[J["r_hip"], 1] - 0.1
    s = zero_pose()
    s[DOF_INDEX["torso_flex"]] = 0.5
    s[DOF_INDEX["torso_lateral"]] = 0.3
    j = fk_joints(s)
    assert j[J["neck"], 0] > 0.1            # bends forward
    assert j[J["neck"], 1] < -0.05          # leans to the subject's right (-y)
    s = zero_pose()
    s[DOF_INDEX["torso_twist"]] = 0.5       # twist to the left: the right shoulder comes forward
    j = fk_joints(s)
    assert j[J["r_shoulder"], 0] > 0.05 and j[J["l_shoulder"], 0] < -0.05
    s = zero_pose()
    s[DOF_INDEX["head_flex"]] = 0.6
    j = fk_joints(s)
    assert j[J["head_top"], 0] > j[J["neck"], 0] + 0.1


def _arm_jacobian(s, side="l", h=1e-6):
    """d(elbow, wrist) / d(shoulder flex, abd, twist): (6, 3), numerically."""
    cols = []
    for d in ("flex", "abd", "twist"):
        a, b = s.copy(), s.copy()
        a[DOF_INDEX[f"{side}_shoulder_{d}"]] += h
        b[DOF_INDEX[f"{side}_shoulder_{d}"]] -= h
        ja, jb = fk_joints(a), fk_joints(b)
        cols.append(np.concatenate([ja[J[f"{side}_elbow"]] - jb[J[f"{side}_elbow"]],
                                    ja[J[f"{side}_wrist"]] - jb[J[f"{side}_wrist"]]]) / (2 * h))
    return np.stack(cols, 1)


@pytest.mark.parametrize("side", ["l", "r"])
def test_shoulder_has_no_singularity_with_the_arm_raised_sideways(side):
    """The swing-twist shoulder: with the arm raised sideways (abduction pi/2), where Euler angles
    lock (flexion and twist turn about the same axis, so the elbow cannot move forward), the three
    shoulder DOFs still move the elbow and wrist in three independent directions, as well as at rest."""
    s = zero_pose()
    s[DOF_INDEX[f"{side}_elbow_flex"]] = 1.0
    rest = np.linalg.svd(_arm_jacobian(s, side), compute_uv=False)
    s[DOF_INDEX[f"{side}_shoulder_abd"]] = np.pi / 2
    raised = np.linalg.svd(_arm_jacobian(s, side), compute_uv=False)
    assert raised[-1] > 0.9 * rest[-1] > 0.05
    # the elbow itself moves forward under flexion (Euler: not at all), at sin(t)/t of its speed at
    # rest for a swing of t = pi/2 (the exponential map's stretch across the swing)
    j = _arm_jacobian(s, side)
    assert j[0, 0] == pytest.approx(np.sin(np.pi / 2) / (np.pi / 2) * BODY.upper_arm_len, rel=1e-4)
    # arm raised sideways and then forward: on the path the smallest singular value stays up
    worst = min(np.linalg.svd(_arm_jacobian(_with(s, {f"{side}_shoulder_flex": f}), side), compute_uv=False)[-1]
                for f in np.linspace(0.0, 1.5, 7))
    assert worst > 0.5 * rest[-1]


def _with(s, values):
    s = s.copy()
    for k, v in values.items():
        s[DOF_INDEX[k]] = v
    return s


def test_shoulder_and_hip_agree_for_small_angles():
    """Near rest the swing-twist shoulder and the Euler hip are the same rotation to first order,
    so the DOFs keep their meaning (flex forward, abd sideways, twist about the bone)."""
    from trackerd.model.body import hip_rotation, shoulder_rotation
    rng = np.random.default_rng(3)
    for side in (1.0, -1.0):
        for _ in range(20):
            f, a, t = rng.uniform(-0.05, 0.05, 3)
            diff = np.abs(shoulder_rotation(f, a, t, side) - hip_rotation(f, a, t, side)).max()
            assert diff < 5e-3
            assert diff > 0 or (f == 0 or a == 0)
        # one angle alone: exactly the same rotation
        for k in range(3):
            v = np.zeros(3)
            v[k] = 1.1
            np.testing.assert_allclose(shoulder_rotation(*v, side), hip_rotation(*v, side), atol=1e-12)


def test_root_yaw_rotates_everything_about_z():
    base = random_states(1, 7)[0]
    base[3] = 0.0
    theta = 0.8
    rot = base.copy()
    rot[3] = theta
    j0, j1 = fk_joints(base), fk_joints(rot)
    c, s = np.cos(theta), np.sin(theta)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    root = base[:3]
    np.testing.assert_allclose(j1, (j0 - root) @ Rz.T + root, atol=1e-12)
    fk0, fk1 = forward_kinematics(base), forward_kinematics(rot)
    np.testing.assert_allclose(fk1.A, (fk0.A - root) @ Rz.T + root, atol=1e-12)
    # root position translates everything
    moved = base.copy()
    moved[:3] += [1.0, -2.0, 0.3]
    np.testing.assert_allclose(fk_joints(moved), j0 + [1.0, -2.0, 0.3], atol=1e-12)


def test_batch_equals_per_pose():
    X = random_states(17, 11)
    fk = forward_kinematics(X)
    for i in range(len(X)):
        one = forward_kinematics(X[i])
        np.testing.assert_allclose(fk.A[i], one.A, atol=1e-13)
        np.testing.assert_allclose(fk.B[i], one.B, atol=1e-13)
        np.testing.assert_allclose(fk.joints[i], one.joints, atol=1e-13)
    assert fk.joints.shape == (17, len(JOINTS), 3)


def test_neutral_pose_feet_at_ankle_height_and_inside_limits():
    for name in list_presets():
        body = get_body(name)
        s = neutral_pose(body, x=0.5, y=-1.0, yaw=1.0)
        j = fk_joints(s, body)
        assert j[J["l_ankle"], 2] == pytest.approx(body.ankle_height)
        assert j[J["r_ankle"], 2] == pytest.approx(body.ankle_height)
        assert np.all(s >= DOF_LOWER) and np.all(s <= DOF_UPPER)
    d = joints_dict(j)
    assert list(d) == JOINTS and all(len(v) == 3 for v in d.values())


def test_joint_limits_are_consistent():
    assert len(DOF_NAMES) == NDOF == len(DOF_LOWER) == len(DOF_UPPER) == 26
    assert np.all(DOF_LOWER < DOF_UPPER)
    assert len(set(DOF_NAMES)) == NDOF
    assert JOINT_PARENTS[0] == -1 and all(0 <= p < i for i, p in enumerate(JOINT_PARENTS) if i)
    assert all((JOINT_PARENTS[b] == a) for a, b in BONES)


def test_presets_load_and_scale_to_their_height():
    import yaml
    presets = list_presets()
    assert {"small", "medium", "large", "slim", "broad"} <= set(presets)
    for name, path in presets.items():
        doc = yaml.safe_load(path.read_text())
        body = get_body(name)
        assert body.name == name
        assert body.model_height() == pytest.approx(doc["height"])
        assert body.height == pytest.approx(doc["height"])
        b2 = get_body(name, height=1.6)
        assert b2.model_height() == pytest.approx(1.6)
        assert b2.name == name
        ratio = b2.upper_leg_len / body.upper_leg_len
        assert b2.torso_r1 / body.torso_r1 == pytest.approx(ratio)


@pytest.mark.parametrize("text, field", [
    ("name: x\ndims: {torso_len: 0.4}\nextra: 1\n", "extra"),
    ("name: x\ndims: {torso_length: 0.4}\n", "dims.torso_length"),
    ("name: x\ndims: {torso_len: -0.4}\n", "dims.torso_len"),
    ("name: x\ndims: {torso_len: .nan}\n", "dims.torso_len"),
    ("name: x\ndims: {torso_len: true}\n", "dims.torso_len"),
    ("name: x\n", "dims"),
    ("name: x\nheight: 4.0\ndims: {torso_len: 0.4}\n", "height"),
    ("name: [x]\ndims: {torso_len: 0.4}\n", "name"),
    ("- a\n- b\n", "(top level)"),
    ("name: x\ndims: {torso_len: 0.4\n", "(syntax)"),
])
def test_load_body_errors_name_the_file_and_key(tmp_path, text, field):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_body(p)
    assert ei.value.source == str(p)
    assert ei.value.field == field
    assert str(p) in str(ei.value)


def test_load_body_missing_file_and_unknown_preset(tmp_path):
    with pytest.raises(ConfigError) as ei:
        load_body(tmp_path / "nope.yaml")
    assert ei.value.field == "(file)"
    with pytest.raises(ConfigError) as ei:
        get_body("no-such-preset")
    assert ei.value.field == "body" and "medium" in ei.value.expected


def test_scaled_body_scales_fk_uniformly():
    b2 = BODY.scaled(1.2)
    s = random_states(1, 5)[0]
    s[:3] = 0.0
    np.testing.assert_allclose(fk_joints(s, b2), 1.2 * fk_joints(s, BODY), atol=1e-12)
