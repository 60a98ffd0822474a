"""Environment mesh ``M^e`` by TSDF fusion of depth frames (the role nvblox plays in the paper, on the CPU).

A dense truncated signed distance volume over a fixed box of the marker frame (Curless & Levoy 1996,
as in KinectFusion / nvblox): each frame projects every voxel centre into the depth image, takes the
projective signed distance ``sdf = depth(u, v) - z_cam`` (positive in front of the surface), truncates
it to ``[-1, 1]`` in units of ``truncation`` and folds it into a running weighted average. Voxels
more than ``truncation`` behind the measured surface are left untouched (occluded, not empty).
The mesh is the zero level set by marching cubes (scikit-image), without the spurious faces that
unobserved voxels would otherwise create.

Dense numpy arrays suit the table-top volumes of this project (1 m^3 at 1 cm is 1 M voxels, 8 MB);
the voxel grid's structure makes the per-frame transform a sum of three broadcast axes.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

from lerobot_egoavflow.geometry import PinholeCamera, invert_transform

# Voxels processed per vectorised block (bounds the temporaries to a few tens of MB).
_BLOCK_VOXELS = 1 << 18


class TSDFVolume:
    """Incremental TSDF fusion over the box ``[bounds_min, bounds_max]`` (marker frame, metres).

    Args:
        voxel_size: voxel edge length, metres.
        truncation: truncation distance, metres (default: 3 voxels).
        bounds_min: lower corner of the reconstructed box.
        bounds_max: upper corner of the reconstructed box.
        max_weight: cap of the per-voxel weight, so old frames fade when the scene changes.
    """

    def __init__(
        self,
        voxel_size: float = 0.01,
        truncation: float | None = None,
        bounds_min: tuple[float, float, float] = (-0.5, -0.5, -0.1),
        bounds_max: tuple[float, float, float] = (0.5, 0.5, 0.5),
        max_weight: float = 64.0,
    ):
        if voxel_size <= 0:
            raise ValueError(f"TSDFVolume: voxel_size must be > 0, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.truncation = float(truncation) if truncation is not None else 3.0 * self.voxel_size
        if self.truncation <= 0:
            raise ValueError(f"TSDFVolume: truncation must be > 0, got {self.truncation}")
        lo = np.asarray(bounds_min, dtype=np.float64)
        hi = np.asarray(bounds_max, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
            raise ValueError(
                f"TSDFVolume: bounds must be 3-vectors with max > min, got {bounds_min}, {bounds_max}"
            )
        self.dims = tuple(
            max(2, math.ceil(round((h - l) / self.voxel_size, 6))) for l, h in zip(lo, hi, strict=True)
        )
        self.origin = lo + 0.5 * self.voxel_size  # centre of voxel (0, 0, 0)
        self.max_weight = float(max_weight)
        self.tsdf = np.ones(self.dims, dtype=np.float32)
        self.weight = np.zeros(self.dims, dtype=np.float32)
        self.num_frames = 0

    def voxel_centres(self, axis: int) -> np.ndarray:
        """Coordinates of the voxel centres along one axis of the marker frame."""
        return self.origin[axis] + self.voxel_size * np.arange(self.dims[axis])

    def integrate(self, depth_hw_m: np.ndarray, camera: PinholeCamera, T_marker_cam: np.ndarray) -> None:
        """Fuse one planar depth image (metres; 0 or NaN = no measurement) seen from ``T_marker_cam``."""
        depth = np.asarray(depth_hw_m, dtype=np.float32)
        if depth.shape != (camera.height, camera.width):
            raise ValueError(
                f"TSDFVolume.integrate: depth_hw_m has shape {depth.shape}, the camera is "
                f"{camera.height}x{camera.width}"
            )
        if np.any(depth < 0):
            raise ValueError(
                "TSDFVolume.integrate: depth_hw_m has negative values (metres expected, 0 = missing)"
            )
        T = np.asarray(T_marker_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(
                f"TSDFVolume.integrate: T_marker_cam must be a finite 4x4 transform, got {T.shape}"
            )
        depth = np.nan_to_num(depth, nan=0.0)
        T_cam_marker = invert_transform(T)
        R, t = T_cam_marker[:3, :3].astype(np.float32), T_cam_marker[:3, 3].astype(np.float32)
        xs, ys, zs = (self.voxel_centres(a).astype(np.float32) for a in range(3))
        # p_cam = R x e_x + R y e_y + R z e_z + t: one broadcast term per grid axis, x-slabs in blocks.
        gy = (
            R[:, 1][:, None, None] * ys[None, :, None]
            + R[:, 2][:, None, None] * zs[None, None, :]
            + t[:, None, None]
        )
        fx, fy, cx, cy = (np.float32(v) for v in (camera.fx, camera.fy, camera.cx, camera.cy))
        trunc = np.float32(self.truncation)
        step = max(1, _BLOCK_VOXELS // (self.dims[1] * self.dims[2]))
        for i0 in range(0, self.dims[0], step):
            p = gy[:, None] + (R[:, 0][:, None] * xs[i0 : i0 + step])[:, :, None, None]  # (3, nx, Y, Z)
            z = p[2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.rint(fx * p[0] / z + cx)
                v = np.rint(fy * p[1] / z + cy)
            ok = (z > 0) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
            ii, jj, kk = np.nonzero(ok)
            if len(ii) == 0:
                continue
            d = depth[v[ii, jj, kk].astype(np.intp), u[ii, jj, kk].astype(np.intp)]
            sdf = d - z[ii, jj, kk]
            keep = (d > 0) & (sdf >= -trunc)
            ii, jj, kk, sdf = ii[keep] + i0, jj[keep], kk[keep], sdf[keep]
            obs = np.minimum(sdf / trunc, np.float32(1.0))
            w_old = self.weight[ii, jj, kk]
            self.tsdf[ii, jj, kk] = (self.tsdf[ii, jj, kk] * w_old + obs) / (w_old + 1.0)
            self.weight[ii, jj, kk] = np.minimum(w_old + 1.0, self.max_weight)
        self.num_frames += 1

    def extract_mesh(self) -> trimesh.Trimesh:
        """The zero level set as a mesh in the marker frame (empty when no surface was observed).

        Marching cubes runs on the whole grid; a vertex is kept only where both voxels of its grid
        edge have been observed, which drops the false surfaces between observed and unobserved space.
        """
        try:
            from skimage.measure import marching_cubes
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError(
                "TSDFVolume.extract_mesh needs scikit-image (pip install scikit-image) for marching cubes"
            ) from e
        observed = self.weight > 0
        if not observed.any() or self.tsdf[observed].min() >= 0 or self.tsdf[observed].max() <= 0:
            return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
        # gradient_direction="ascent": the TSDF grows away from surfaces, so normals point outward.
        verts, faces, _, _ = marching_cubes(self.tsdf, level=0.0, gradient_direction="ascent")
        lo = np.clip(np.floor(verts).astype(np.intp), 0, np.array(self.dims) - 1)
        hi = np.clip(np.ceil(verts).astype(np.intp), 0, np.array(self.dims) - 1)
        good = observed[lo[:, 0], lo[:, 1], lo[:, 2]] & observed[hi[:, 0], hi[:, 1], hi[:, 2]]
        faces = faces[good[faces].all(axis=1)]
        mesh = trimesh.Trimesh(self.origin + verts * self.voxel_size, faces, process=False)
        mesh.remove_unreferenced_vertices()
        return mesh
