"""The scene mesh ``M^e`` from live depth: the robots removed from each depth image, then TSDF fusion.

The two arms move through the camera's view; fused as they are they would leave a trail of phantom
obstacles in the environment mesh the view planner avoids. Each depth image is therefore masked
with the arms' posed meshes (their forward kinematics in the marker frame), raycast from the camera
with Embree: a pixel whose ray hits an arm no farther than the measured depth (plus a margin) is the
arm, and is dropped, with a few pixels of dilation for the calibration error. Integration runs every
``integrate_every`` ticks, which bounds the cost per tick (``benchmarks/bench_deploy.py`` measures it).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.planning.scene_reconstruction import TSDFVolume


@dataclass(frozen=True)
class LiveSceneConfig:
    voxel_size_m: float = 0.01  # TSDF voxel edge
    bounds_min: tuple[float, float, float] = (-0.5, -0.5, -0.1)  # reconstructed box, marker frame
    bounds_max: tuple[float, float, float] = (0.5, 0.5, 0.5)
    integrate_every: int = 4  # fuse every k-th tick (1 Hz at the paper's 4 Hz control)
    mask_margin_m: float = 0.02  # an arm hit this far behind the measured depth still masks the pixel
    mask_dilate_px: int = 3  # dilation of the arm mask (calibration and depth-edge error)


def robot_mask(
    meshes_marker: list[trimesh.Trimesh],
    camera: PinholeCamera,
    T_marker_cam: np.ndarray,
    depth_m: np.ndarray,
    margin_m: float = 0.02,
    dilate_px: int = 3,
    near_m: float = 0.05,
) -> np.ndarray:
    """``(H, W)`` bool: pixels showing one of the posed meshes (marker frame), by Embree raycasting.

    Rays start ``near_m`` in front of the camera (the D435 measures nothing closer), so the camera arm's
    own housing around the optical centre does not mask the whole image."""
    h, w = depth_m.shape
    mask = np.zeros((h, w), dtype=bool)
    if not meshes_marker:
        return mask
    mesh = trimesh.util.concatenate(meshes_marker)
    R, t = np.asarray(T_marker_cam)[:3, :3], np.asarray(T_marker_cam)[:3, 3]
    # Only the pixels inside the meshes' projected bounding box are cast (all of them when a vertex is
    # behind the camera, where the projection is not bounded).
    p_cam = (np.asarray(mesh.vertices) - t) @ R
    if np.all(p_cam[:, 2] > 1e-3):
        uv, _ = camera.project(p_cam)
        u0, v0 = np.maximum(np.floor(uv.min(axis=0)).astype(int), 0)
        u1, v1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 1, (w, h))
    else:
        u0, v0, u1, v1 = 0, 0, w, h
    if u1 <= u0 or v1 <= v0:
        return mask
    vv, uu = np.mgrid[v0:v1, u0:u1]
    pixels = (vv * w + uu).reshape(-1)
    rays_cam = camera.pixel_rays().reshape(-1, 3)[pixels]  # z = 1 per pixel
    directions = rays_cam @ R.T
    origins = t + near_m * directions  # directions have z = 1 in the camera frame
    locations, index_ray, _ = RayMeshIntersector(mesh).intersects_location(
        origins, directions, multiple_hits=False
    )
    if len(index_ray) == 0:
        return mask
    z_hit = (locations - t) @ R[:, 2]  # depth along the optical axis
    hit_pixels = pixels[index_ray]
    measured = np.asarray(depth_m, dtype=np.float64).reshape(-1)[hit_pixels]
    arm = ~(measured > 0) | (z_hit <= measured + margin_m)
    mask.reshape(-1)[hit_pixels[arm]] = True
    return dilate_mask(mask, dilate_px)


def dilate_mask(mask_hw: np.ndarray, dilate_px: int) -> np.ndarray:
    """``mask_hw`` grown by ``dilate_px`` pixels in every direction (a square kernel)."""
    if dilate_px <= 0:
        return np.asarray(mask_hw, dtype=bool)
    kernel = np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), dtype=np.uint8)
    return cv2.dilate(np.asarray(mask_hw, dtype=np.uint8), kernel).astype(bool)


class LiveSceneMesh:
    """Environment mesh from the live depth stream, the arms masked out, fused every k-th tick."""

    def __init__(self, camera: PinholeCamera, config: LiveSceneConfig | None = None):
        self.camera = camera
        self.config = config or LiveSceneConfig()
        cfg = self.config
        self.volume = TSDFVolume(cfg.voxel_size_m, bounds_min=cfg.bounds_min, bounds_max=cfg.bounds_max)
        self.ticks = 0
        self.last_mask: np.ndarray | None = None

    def update(
        self, depth_m: np.ndarray, T_marker_cam: np.ndarray, arm_meshes_marker: list[trimesh.Trimesh]
    ) -> bool:
        """One tick; returns whether this tick's depth was fused."""
        cfg = self.config
        self.ticks += 1
        if (self.ticks - 1) % cfg.integrate_every:
            return False
        mask = robot_mask(
            arm_meshes_marker, self.camera, T_marker_cam, depth_m, cfg.mask_margin_m, cfg.mask_dilate_px
        )
        self.volume.integrate(np.where(mask, 0.0, depth_m), self.camera, T_marker_cam)
        self.last_mask = mask
        return True

    def mesh(self) -> trimesh.Trimesh:
        return self.volume.extract_mesh()
