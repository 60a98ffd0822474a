"""Round trips and known answers for the geometry core."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lerobot_egoavflow.geometry import (
    D435_COLOR,
    PinholeCamera,
    camera_pose9_from_transform,
    camera_pose9_to_transform,
    gripper_pose10_from_transform,
    gripper_pose10_to_transform,
    interpolate_rotation,
    invert_transform,
    make_transform,
    matrix_to_quat_xyzw,
    matrix_to_rot6d,
    quat_xyzw_to_matrix,
    rot6d_to_matrix,
    rotation_angle,
    rotvec_to_matrix,
    transform_points,
)

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
rotvecs = arrays(np.float64, (3,), elements=st.floats(-3.1, 3.1, allow_nan=False))
vec3 = arrays(np.float64, (3,), elements=finite)


@settings(max_examples=200, deadline=None)
@given(rotvecs)
def test_rot6d_matrix_round_trip(w):
    R = rotvec_to_matrix(w)
    np.testing.assert_allclose(rot6d_to_matrix(matrix_to_rot6d(R)), R, atol=1e-10)
    Rt = rot6d_to_matrix(torch.as_tensor(matrix_to_rot6d(R)))
    np.testing.assert_allclose(Rt.numpy(), R, atol=1e-10)


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, (6,), elements=st.floats(-5, 5, allow_nan=False)))
def test_rot6d_decodes_any_nondegenerate_vector_to_a_rotation(r6):
    a1, a2 = r6[:3], r6[3:]
    if np.linalg.norm(a1) < 1e-3 or np.linalg.norm(np.cross(a1, a2)) < 1e-3:
        return
    R = rot6d_to_matrix(r6)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # Gram-Schmidt keeps the direction of the first column.
    np.testing.assert_allclose(R[:, 0], a1 / np.linalg.norm(a1), atol=1e-12)


def test_rotvec_known_answer():
    R = rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert rotation_angle(R) == pytest.approx(np.pi / 2)


@settings(max_examples=200, deadline=None)
@given(rotvecs, vec3, st.floats(0, 1))
def test_pose_vectors_round_trip(w, t, g):
    T = make_transform(rotvec_to_matrix(w), t)
    np.testing.assert_allclose(camera_pose9_to_transform(camera_pose9_from_transform(T)), T, atol=1e-9)
    T2, g2 = gripper_pose10_to_transform(gripper_pose10_from_transform(T, g))
    np.testing.assert_allclose(T2, T, atol=1e-9)
    assert g2 == pytest.approx(g)


@settings(max_examples=200, deadline=None)
@given(rotvecs, vec3, vec3)
def test_inverse_and_point_transform(w, t, p):
    T_a_b = make_transform(rotvec_to_matrix(w), t)
    T_b_a = invert_transform(T_a_b)
    np.testing.assert_allclose(T_a_b @ T_b_a, np.eye(4), atol=1e-9)
    p_a = transform_points(T_a_b, p)
    np.testing.assert_allclose(p_a, (T_a_b @ np.append(p, 1.0))[:3], atol=1e-9)
    np.testing.assert_allclose(transform_points(T_b_a, p_a), p, atol=1e-9)


def test_batched_point_transform_matches_loop():
    rng = np.random.default_rng(0)
    T = make_transform(rotvec_to_matrix(rng.normal(size=(5, 3))), rng.normal(size=(5, 3)))
    p = rng.normal(size=(5, 7, 2, 3))
    out = transform_points(T, p)
    for b in range(5):
        np.testing.assert_allclose(out[b], transform_points(T[b], p[b]), atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(rotvecs)
def test_quaternion_round_trip(w):
    R = rotvec_to_matrix(w)
    q = matrix_to_quat_xyzw(R)
    assert q[3] >= 0
    np.testing.assert_allclose(quat_xyzw_to_matrix(q), R, atol=1e-9)


def test_quaternion_known_answer():
    # 90 degrees about z: (0, 0, sin 45, cos 45).
    q = np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])
    np.testing.assert_allclose(quat_xyzw_to_matrix(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(st.floats(0.001, 639.99), st.floats(0.001, 479.99), st.floats(0.1, 10))
def test_project_unproject_round_trip(u, v, z):
    cam = D435_COLOR
    p = cam.unproject(np.array([u, v]), z)
    uv, depth = cam.project(p)
    np.testing.assert_allclose(uv, [u, v], atol=1e-8)
    assert depth == pytest.approx(z)
    assert cam.in_image(uv)


def test_in_image_margin_and_behind_camera():
    cam = PinholeCamera(fx=100, fy=100, cx=50, cy=40, width=100, height=80)
    uv = np.array([[0.0, 0.0], [2.9, 40.0], [3.0, 40.0], [96.99, 40.0], [97.0, 40.0], [50.0, 79.5]])
    np.testing.assert_array_equal(cam.in_image(uv, margin_px=3), [False, False, True, True, False, False])
    np.testing.assert_array_equal(cam.in_image(uv), [True, True, True, True, True, True])
    # A point behind the camera projects nowhere, even though its mirrored pixel would be inside.
    assert not cam.sees(np.array([0.0, 0.0, -1.0]))
    assert cam.sees(np.array([0.0, 0.0, 1.0]))
    assert cam.project(np.array([0.0, 0.0, 1.0]))[0].tolist() == [50.0, 40.0]


def test_pixel_rays_point_through_pixels():
    cam = PinholeCamera(fx=50, fy=60, cx=10, cy=8, width=20, height=16)
    rays = cam.pixel_rays()
    uv, _ = cam.project(rays)
    np.testing.assert_allclose(uv[5, 7], [7, 5], atol=1e-12)
    np.testing.assert_allclose(rays[..., 2], 1.0)


# The hand-written formulas se3.py used before it called scipy's Rotation: the reference the scipy
# versions must reproduce (within 1e-12), near the identity and near half turns included.


def _old_quat_xyzw_to_matrix(q):
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _old_matrix_to_quat_xyzw(R):
    """Shepperd's method, the largest of the four squared components first; ``w >= 0``."""
    out = []
    for r in R.reshape(-1, 3, 3):
        tr = np.trace(r)
        k = int(np.argmax([tr, r[0, 0], r[1, 1], r[2, 2]]))
        if k == 0:
            s = np.sqrt(1.0 + tr) * 2
            q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
        else:
            i = k - 1
            j, m = (i + 1) % 3, (i + 2) % 3
            s = np.sqrt(1.0 + r[i, i] - r[j, j] - r[m, m]) * 2
            q = [0.0] * 4
            q[i], q[j], q[m] = s / 4, (r[i, j] + r[j, i]) / s, (r[i, m] + r[m, i]) / s
            q[3] = (r[m, j] - r[j, m]) / s
        q = np.asarray(q) * (-1.0 if q[3] < 0 else 1.0)
        out.append(q / np.linalg.norm(q))
    return np.reshape(out, (*R.shape[:-2], 4))


def _old_rotvec_to_matrix(w):
    """Rodrigues' formula with its Taylor series below 1e-8 rad."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros((*w.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def _hard_rotvecs(rng, n):
    """Random axes at angles spread over (0, pi], tiny angles and angles within 1e-9 of pi."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.concatenate(
        [
            rng.uniform(0.0, np.pi, n // 4),
            10.0 ** rng.uniform(-12, -3, n // 4),
            np.pi - 10.0 ** rng.uniform(-12, -3, n // 4),
            np.full(n - 3 * (n // 4), np.pi),
        ]
    )
    return axes * angles[:, None]


def test_scipy_rotations_match_the_hand_written_formulas():
    rng = np.random.default_rng(7)
    w = _hard_rotvecs(rng, 4000)
    R = rotvec_to_matrix(w)
    np.testing.assert_allclose(R, _old_rotvec_to_matrix(w), rtol=0, atol=1e-12)
    q = matrix_to_quat_xyzw(R)
    q_old = _old_matrix_to_quat_xyzw(R)
    assert np.all(q[:, 3] >= 0)
    # At exactly w = 0 (half turns) q and -q both have w >= 0: the sign is free there.
    half_turn = np.abs(q_old[:, 3]) < 1e-12
    np.testing.assert_allclose(q[~half_turn], q_old[~half_turn], rtol=0, atol=1e-12)
    sign = np.sign(np.sum(q[half_turn] * q_old[half_turn], axis=-1, keepdims=True))
    np.testing.assert_allclose(q[half_turn], sign * q_old[half_turn], rtol=0, atol=1e-12)
    q_any = rng.normal(size=(1000, 4)) * rng.uniform(0.1, 10.0, (1000, 1))  # not normalised
    np.testing.assert_allclose(
        quat_xyzw_to_matrix(q_any), _old_quat_xyzw_to_matrix(q_any), rtol=0, atol=1e-12
    )


def test_rotation_helpers_keep_batch_shapes():
    rng = np.random.default_rng(3)
    w = rng.normal(size=(4, 5, 3))
    R = rotvec_to_matrix(w)
    assert R.shape == (4, 5, 3, 3) and matrix_to_quat_xyzw(R).shape == (4, 5, 4)
    np.testing.assert_allclose(quat_xyzw_to_matrix(matrix_to_quat_xyzw(R)), R, atol=1e-12)
    assert rotvec_to_matrix(np.zeros((0, 3))).shape == (0, 3, 3)
    assert rotvec_to_matrix(w[0, 0]).shape == (3, 3) and matrix_to_quat_xyzw(R[0, 0]).shape == (4,)


def _old_interp_rotation(R_a, R_b, s):
    """The axis from the relative rotation's skew part (unstable near half turns, not tested there)."""
    R_rel = R_a.T @ R_b
    angle = np.arccos(np.clip((np.trace(R_rel) - 1) / 2, -1.0, 1.0))
    if angle < 1e-9:
        return R_a
    axis = np.array([R_rel[2, 1] - R_rel[1, 2], R_rel[0, 2] - R_rel[2, 0], R_rel[1, 0] - R_rel[0, 1]])
    axis /= max(np.linalg.norm(axis), 1e-12)
    return R_a @ _old_rotvec_to_matrix(axis * angle * s)


def test_interpolate_rotation_follows_the_geodesic():
    rng = np.random.default_rng(11)
    for _ in range(200):
        R_a = rotvec_to_matrix(rng.normal(size=3))
        angle = rng.uniform(0.01, 3.0)
        axis = rng.normal(size=3)
        R_b = R_a @ rotvec_to_matrix(axis / np.linalg.norm(axis) * angle)
        s = rng.uniform()
        R_s = interpolate_rotation(R_a, R_b, s)
        np.testing.assert_allclose(
            R_s, R_a @ rotvec_to_matrix(axis / np.linalg.norm(axis) * angle * s), atol=1e-12
        )
        # The old formula's arccos loses ~1e-8 rad near small angles: compare to 1e-7 there.
        np.testing.assert_allclose(
            R_s, _old_interp_rotation(R_a, R_b, s), atol=1e-12 if angle > 0.1 else 1e-7
        )
    np.testing.assert_allclose(interpolate_rotation(R_a, R_b, 0.0), R_a, atol=1e-12)
    np.testing.assert_allclose(interpolate_rotation(R_a, R_b, 1.0), R_b, atol=1e-12)
    assert interpolate_rotation(R_a, R_b, np.linspace(0, 1, 5)).shape == (5, 3, 3)
    # A half turn less 1e-6: the skew part nearly vanishes, slerp still moves along the short way.
    R_b = rotvec_to_matrix(np.array([0.0, 0.0, np.pi - 1e-6]))
    np.testing.assert_allclose(
        interpolate_rotation(np.eye(3), R_b, 0.5),
        rotvec_to_matrix(np.array([0.0, 0.0, (np.pi - 1e-6) / 2])),
        atol=1e-9,
    )
