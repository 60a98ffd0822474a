"""3D flow: robust depth, the last-valid rule, unprojection and frame change (known answers)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lerobot_egoavflow.flow3d import flow_to_frame, hold_last_valid, robust_depth_at, unproject_tracks
from lerobot_egoavflow.geometry.camera import D435_COLOR
from lerobot_egoavflow.geometry.se3 import (
    invert_transform,
    make_transform,
    rotvec_to_matrix,
    transform_points,
)


def _hold_reference(points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Brute force: walk each point through time."""
    out = np.zeros_like(points, dtype=np.float64)
    for n in range(valid.shape[1]):
        seen = np.flatnonzero(valid[:, n])
        if len(seen) == 0:
            continue
        last = points[seen[0], n]
        for t in range(valid.shape[0]):
            if valid[t, n]:
                last = points[t, n]
            out[t, n] = last
    return out


def test_hold_last_valid_known_answer():
    p = np.arange(5, dtype=float)[:, None, None] * np.ones((5, 3, 3))
    valid = np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0], [1, 1, 0], [0, 0, 0]], dtype=bool)
    out = hold_last_valid(p, valid)
    assert out[:, 0, 0].tolist() == [1, 1, 1, 3, 3]  # back-filled with the first observation, then held
    assert out[:, 1, 0].tolist() == [0, 0, 0, 3, 3]
    assert np.all(out[:, 2] == 0)  # never observed


@settings(max_examples=50, deadline=None)
@given(
    arrays(np.bool_, st.tuples(st.integers(1, 12), st.integers(1, 5))),
    st.integers(0, 2**31 - 1),
)
def test_hold_last_valid_matches_brute_force(valid, seed):
    points = np.random.default_rng(seed).normal(size=(*valid.shape, 3))
    np.testing.assert_array_equal(hold_last_valid(points, valid), _hold_reference(points, valid))


def _brute_robust_depth(depth, u, v, window, lo, hi, frac, same):
    h = window // 2
    H, W = depth.shape
    ui, vi = round(u), round(v)
    if not (0 <= ui < W and 0 <= vi < H):
        return np.nan
    vals = []
    centre = np.nan
    for dv in range(-h, h + 1):
        for du in range(-h, h + 1):
            r, c = vi + dv, ui + du
            if 0 <= r < H and 0 <= c < W and lo <= depth[r, c] <= hi:
                vals.append(depth[r, c])
                if dv == 0 and du == 0:
                    centre = depth[r, c]
    if not vals:
        return np.nan
    ref = centre if np.isfinite(centre) else np.median(vals)
    keep = [x for x in vals if abs(x - ref) <= same]
    return np.median(keep) if len(keep) >= max(1, np.ceil(frac * window * window)) else np.nan


def test_robust_depth_matches_brute_force():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 1.2, size=(1, 20, 24))
    depth[0, 5:12, 3:9] = 0.5 + rng.normal(0, 0.002, (7, 6))  # a surface with an edge
    depth[rng.uniform(size=depth.shape) < 0.2] = 0.0  # holes
    uv = np.column_stack([rng.uniform(-2, 26, 200), rng.uniform(-2, 22, 200)])[None]
    got = robust_depth_at(
        depth, uv, window=5, depth_range_m=(0.1, 3.0), min_valid_fraction=0.2, same_surface_m=0.015
    )
    ref = [_brute_robust_depth(depth[0], u, v, 5, 0.1, 3.0, 0.2, 0.015) for u, v in uv[0]]
    np.testing.assert_allclose(got[0], ref, equal_nan=True)


def test_robust_depth_reads_raw_recorder_units_like_metres():
    """uint16 millimetres with ``depth_scale=0.001`` give what the same depth in metres gives."""
    rng = np.random.default_rng(3)
    rows, cols = np.mgrid[0:40, 0:50]
    raw = (900 + 4 * cols + 2 * rows + rng.integers(-3, 4, size=(3, 40, 50))).astype(np.uint16)  # a slope
    raw[:, 10:20, 10:30] = 500  # a nearer box with an edge
    raw[rng.uniform(size=raw.shape) < 0.15] = 0  # holes stay holes
    raw[0, 30:, 40:] = 9000  # beyond the range once scaled
    uv = np.stack([rng.uniform(-3, 53, (3, 64)), rng.uniform(-3, 43, (3, 64))], axis=-1)
    metres = raw.astype(np.float64) * 0.001
    want = robust_depth_at(metres, uv, window=5, same_surface_m=0.01)
    got = robust_depth_at(raw, uv, window=5, same_surface_m=0.01, depth_scale=0.001)
    assert np.isfinite(want).sum() > 100 and np.isnan(want).sum() > 5
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12, equal_nan=True)


def test_robust_depth_rejects_holes_range_and_takes_the_tracked_surface():
    depth = np.full((1, 30, 30), 0.8)
    depth[0, :, 15:] = 0.5  # an occluder edge at column 15
    depth[0, 0:5, 0:5] = 0.0  # no measurement
    depth[0, 25:, 25:] = 9.0  # out of range
    uv = np.array([[[14.0, 15.0], [15.0, 15.0], [2.0, 2.0], [27.0, 27.0], [-3.0, 4.0]]])
    d = robust_depth_at(depth, uv, window=5)
    assert d[0, 0] == pytest.approx(0.8)  # the window straddles the edge; the centre's surface wins
    assert d[0, 1] == pytest.approx(0.5)
    assert np.isnan(d[0, 2]) and np.isnan(d[0, 3]) and np.isnan(d[0, 4])


def test_unproject_tracks_recovers_points_on_a_plane_and_sets_the_indicator():
    cam = D435_COLOR
    rng = np.random.default_rng(1)
    T, N = 4, 8
    # A fronto-parallel plane at 0.7 m with 1 mm noise: the median of a 5x5 window is within 1 mm.
    depth = 0.7 + rng.normal(0, 0.001, (T, cam.height, cam.width))
    uv = np.stack([rng.uniform(20, 600, (T, N)), rng.uniform(20, 460, (T, N))], axis=-1)
    vis = rng.uniform(size=(T, N)) < 0.8
    vis[:, 0] = True
    u0, v0 = np.rint(uv[2, 0]).astype(int)
    depth[2, v0 - 3 : v0 + 4, u0 - 3 : u0 + 4] = 0.0  # a hole under point 0 at frame 2
    flow = unproject_tracks(uv, vis, depth, cam)
    truth = cam.unproject(uv, np.full((T, N), 0.7))
    indicator = flow[..., 3] > 0.5
    expected = vis.copy()
    expected[2, 0] = False
    np.testing.assert_array_equal(indicator, expected)
    assert np.abs(flow[..., :3][indicator] - truth[indicator]).max() < 0.002
    np.testing.assert_allclose(flow[2, 0, :3], flow[1, 0, :3])  # held from the previous frame


def test_flow_to_frame_holds_points_fixed_in_the_target_frame():
    """A static point seen by a moving camera: once hidden it stays where it was in the marker frame."""
    cam = D435_COLOR
    p_marker = np.array([0.1, 0.05, 0.0])
    T_marker_cam = np.stack(
        [
            make_transform(rotvec_to_matrix(np.array([0.0, 0.1 * t, 0.0])), [0.02 * t, 0.0, -0.6])
            for t in range(5)
        ]
    )
    p_cam = transform_points(invert_transform(T_marker_cam), np.broadcast_to(p_marker, (5, 3)))
    uv, z = cam.project(p_cam)
    depth = np.zeros((5, cam.height, cam.width))
    for t in range(5):
        depth[t] = z[t]  # the point's depth everywhere around it
    vis = np.array([True, True, False, False, True])[:, None]
    flow_cam = unproject_tracks(uv[:, None], vis, depth, cam)
    flow_marker = flow_to_frame(flow_cam, T_marker_cam)
    np.testing.assert_allclose(flow_marker[:, 0, :3], np.broadcast_to(p_marker, (5, 3)), atol=2e-3)
    np.testing.assert_array_equal(flow_marker[:, 0, 3], vis[:, 0].astype(float))
    # Held in the camera frame instead, the hidden frames would move with the camera:
    naive = transform_points(T_marker_cam, flow_cam[..., :3])
    assert np.linalg.norm(naive[3, 0] - p_marker) > 0.01


def test_robust_depth_on_the_nearest_surface_reads_a_thin_part_beside_the_background():
    """A bar 2 px wide at 0.5 m in front of a wall at 0.9 m: a window centred on the wall beside it reads
    the wall with the centre rule and the bar with ``surface="nearest"``; a window the bar does not reach
    reads the wall both ways, and a bar pixel too few for ``min_valid_fraction`` reads nothing."""
    depth = np.full((1, 30, 30), 0.9)
    depth[0, :, 14:16] = 0.5 + 0.001 * np.arange(30)[:, None]  # the bar, slightly sloped
    uv = np.array([[[17.0, 10.0], [25.0, 10.0]]])
    centre = robust_depth_at(depth, uv, window=5, min_valid_fraction=0.12)
    nearest = robust_depth_at(depth, uv, window=5, min_valid_fraction=0.12, surface="nearest")
    assert centre[0, 0] == pytest.approx(0.9) and centre[0, 1] == pytest.approx(0.9)
    assert nearest[0, 0] == pytest.approx(0.5 + 0.001 * 10, abs=1.5e-3)  # the bar's rows 8-12
    assert nearest[0, 1] == pytest.approx(0.9)
    # one column of the bar in the window (5 of 25 pixels) is below a 0.3 share: no reading
    assert np.isnan(robust_depth_at(depth, uv[:, :1], window=5, surface="nearest")[0, 0])
    with pytest.raises(ValueError, match="surface"):
        robust_depth_at(depth, uv, surface="median")
