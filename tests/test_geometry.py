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
