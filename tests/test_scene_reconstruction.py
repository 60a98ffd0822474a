"""TSDF fusion against ground truth: depth rendered by raycasting a known box on a table plane."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from lerobot_egoavflow.geometry import D435_COLOR, make_transform
from lerobot_egoavflow.planning.scene_reconstruction import TSDFVolume

CAMERA = D435_COLOR.scaled(0.25)  # 160 x 120
BOX_CENTRE, BOX_HALF = np.array([0.05, -0.02, 0.06]), np.array([0.06, 0.04, 0.06])
VOXEL = 0.01


def look_at(eye, target):
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    return make_transform(np.stack([x, np.cross(z, x), z], axis=-1), eye)


def ground_truth_scene() -> trimesh.Trimesh:
    table = trimesh.creation.box([3.0, 3.0, 0.02])
    table.apply_translation([0.0, 0.0, -0.01])  # top face at z = 0
    box = trimesh.creation.box(2 * BOX_HALF)
    box.apply_translation(BOX_CENTRE)
    return trimesh.util.concatenate([table, box])


def render_depth(mesh: trimesh.Trimesh, camera, T_marker_cam) -> np.ndarray:
    """Planar depth (metres, 0 = miss) by casting one ray per pixel centre."""
    dirs_cam = camera.pixel_rays().reshape(-1, 3)
    dirs = dirs_cam @ T_marker_cam[:3, :3].T
    origins = np.broadcast_to(T_marker_cam[:3, 3], dirs.shape)
    locations, index_ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    depth = np.zeros(len(dirs))
    depth[index_ray] = (locations - T_marker_cam[:3, 3]) @ T_marker_cam[:3, 2]
    return depth.reshape(camera.height, camera.width)


def distance_to_truth(p: np.ndarray) -> np.ndarray:
    """Unsigned distance to the union of the table plane z = 0 and the box surface."""
    q = np.abs(p - BOX_CENTRE) - BOX_HALF
    box_sdf = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
    return np.minimum(np.abs(box_sdf), np.abs(p[:, 2]))


def test_fused_mesh_lies_on_the_true_surface():
    scene = ground_truth_scene()
    volume = TSDFVolume(voxel_size=VOXEL, bounds_min=(-0.25, -0.25, -0.05), bounds_max=(0.25, 0.25, 0.25))
    views = []
    for k in range(8):
        phi = 2 * np.pi * k / 8
        eye = np.array([0.6 * np.cos(phi), 0.6 * np.sin(phi), 0.45])
        views.append(look_at(eye, np.array([0.0, 0.0, 0.03])))
    for T_marker_cam in views:
        volume.integrate(render_depth(scene, CAMERA, T_marker_cam), CAMERA, T_marker_cam)
    mesh = volume.extract_mesh()
    assert len(mesh.faces) > 500

    err = distance_to_truth(mesh.vertices)
    # Flat faces come out almost exact; the box's edges and corners are rounded by under a voxel.
    p50, p99 = np.percentile(err, [50, 99])
    assert p50 < 0.1 * VOXEL and p99 < 0.6 * VOXEL and err.max() < 1.0 * VOXEL, (p50, p99, err.max())

    # Coverage: the box's top and sides and the table around it are all reconstructed.
    rng = np.random.default_rng(0)
    top = BOX_CENTRE + BOX_HALF * np.c_[rng.uniform(-0.9, 0.9, (200, 2)), np.ones(200)]
    side = (
        BOX_CENTRE + BOX_HALF * np.c_[np.ones(200), rng.uniform(-0.9, 0.9, 200), rng.uniform(-0.7, 0.9, 200)]
    )
    table = np.c_[rng.uniform(-0.2, 0.2, (400, 2)), np.zeros(400)]
    table = table[distance_to_truth(table) < 1e-9]
    table = table[np.any(np.abs(table[:, :2] - BOX_CENTRE[:2]) > BOX_HALF[:2] + 0.02, axis=1)]
    tree = cKDTree(mesh.vertices)
    for name, pts in (("top", top), ("side", side), ("table", table)):
        gap, _ = tree.query(pts)
        assert gap.max() < 1.5 * VOXEL, (name, gap.max())


def test_single_frontal_view_gives_the_exact_truncated_distance():
    """A plane seen head-on: voxel TSDF = min((plane depth - voxel depth) / truncation, 1), in closed form."""
    camera = CAMERA
    volume = TSDFVolume(
        voxel_size=VOXEL, truncation=0.04, bounds_min=(-0.1, -0.1, -0.1), bounds_max=(0.1, 0.1, 0.1)
    )
    T_marker_cam = make_transform(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1.0]))  # looking down -z
    depth = np.full((camera.height, camera.width), 1.0)  # the plane z = 0
    volume.integrate(depth, camera, T_marker_cam)
    volume.integrate(depth, camera, T_marker_cam)  # a repeated frame changes values, not weights' meaning
    z = volume.voxel_centres(2)
    expected = np.clip(z / 0.04, -np.inf, 1.0)
    seen = z >= -0.04
    np.testing.assert_allclose(volume.tsdf[5, 7][seen], expected[seen], atol=1e-5)
    np.testing.assert_array_equal(volume.weight[5, 7], np.where(seen, 2.0, 0.0))
    assert np.all(volume.tsdf[5, 7][~seen] == 1.0)  # occluded voxels stay unobserved

    # Missing depth (0 or NaN) leaves the volume untouched.
    before = volume.tsdf.copy(), volume.weight.copy()
    holes = np.zeros_like(depth)
    holes[::2] = np.nan
    volume.integrate(holes, camera, T_marker_cam)
    np.testing.assert_array_equal(volume.tsdf, before[0])
    np.testing.assert_array_equal(volume.weight, before[1])


def test_bad_inputs_raise():
    volume = TSDFVolume(bounds_min=(0, 0, 0), bounds_max=(0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="depth_hw_m has shape"):
        volume.integrate(np.zeros((10, 10)), CAMERA, np.eye(4))
    with pytest.raises(ValueError, match="negative"):
        volume.integrate(-np.ones((CAMERA.height, CAMERA.width)), CAMERA, np.eye(4))
    with pytest.raises(ValueError, match="4x4"):
        volume.integrate(np.zeros((CAMERA.height, CAMERA.width)), CAMERA, np.eye(3))
    with pytest.raises(ValueError, match="bounds"):
        TSDFVolume(bounds_min=(0, 0, 0), bounds_max=(0.1, -0.1, 0.1))
