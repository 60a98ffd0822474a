"""Colour and depth images and line-of-sight tests by MuJoCo ray casting (no OpenGL anywhere).

``mujoco.mj_multiRay`` casts every pixel's ray from the camera centre against the scene's true
geometry. Ray directions are the camera's pixel rays scaled to ``z = 1`` and rotated into the world,
so the returned ray parameter already is the planar depth. Colour is each hit geom's colour with
Lambertian shading; the ChArUco board's print is composited onto the pixels whose ray hits the
board (:func:`lerobot_egoavflow.sim.synthetic_recording.draw_board`), so occluders stay in front of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_egoavflow.board import BoardSpec, draw_board
from lerobot_egoavflow.geometry.camera import D435_COLOR, PinholeCamera
from lerobot_egoavflow.geometry.se3 import invert_transform, transform_points
from lerobot_egoavflow.sim.scene import GROUP_OBJECT

ALL_GROUPS = (1, 1, 1, 1, 1, 1)
# Geom group 5 holds collision-only shapes (``scene.GROUP_COLLISION``): no camera ever sees them.
_UNSEEN_GROUP = 5
_CUTOFF = 1e3  # metres; every geom of the scene is nearer


def geomgroup_mask(include: tuple[int, ...] | None = None, exclude: tuple[int, ...] = ()) -> np.ndarray:
    """The ``(6,)`` uint8 geom-group mask of ``mj_ray``: ``include`` (default every seen group) minus
    ``exclude``."""
    mask = np.zeros(6, dtype=np.uint8)
    mask[[g for g in range(6) if g != _UNSEEN_GROUP] if include is None else list(include)] = 1
    mask[list(exclude)] = 0
    return mask


def segment_blockers(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    origin_w3: np.ndarray,
    points_n3: np.ndarray,
    body_exclude: int = -1,
    geomgroup: np.ndarray | None = None,
    surface_eps: float = 0.01,
) -> np.ndarray:
    """The geom that blocks the line of sight from ``origin_w3`` to each of ``points_n3`` (world
    frame), ``(N,)`` int, ``-1`` where the segment is clear.

    The segment is tested up to ``surface_eps`` metres short of the point, so the surface a point
    lies on does not hide it, while any other surface (the far side of its own object included) does.
    ``body_exclude`` is the body the rays start in (the camera housing).
    """
    origin = np.ascontiguousarray(origin_w3, dtype=np.float64)
    vec = np.ascontiguousarray(np.asarray(points_n3, dtype=np.float64) - origin)
    n = len(vec)
    if n == 0:
        return np.zeros(0, dtype=np.int32)
    length = np.linalg.norm(vec, axis=-1)
    geomid = np.empty(n, dtype=np.int32)
    dist = np.empty(n, dtype=np.float64)
    mask = geomgroup_mask() if geomgroup is None else np.asarray(geomgroup, dtype=np.uint8)
    mujoco.mj_multiRay(
        model, data, origin, vec.reshape(-1), mask, 1, body_exclude, geomid, dist, None, n, _CUTOFF
    )
    # dist is the ray parameter in units of |vec|: the point itself is at 1.
    free_until = 1.0 - surface_eps / np.maximum(length, 1e-9)
    return np.where((geomid < 0) | (dist >= free_until), -1, geomid).astype(np.int32)


def segment_visible(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    origin_w3: np.ndarray,
    points_n3: np.ndarray,
    body_exclude: int = -1,
    geomgroup: np.ndarray | None = None,
    surface_eps: float = 0.01,
) -> np.ndarray:
    """Unobstructed line of sight from ``origin_w3`` to each of ``points_n3``, ``(N,)`` bool
    (:func:`segment_blockers` finds no blocking geom)."""
    return segment_blockers(model, data, origin_w3, points_n3, body_exclude, geomgroup, surface_eps) < 0


def points_in_view(
    points_n3: np.ndarray, T_world_cam: np.ndarray, camera: PinholeCamera = D435_COLOR, margin_px: float = 0.0
) -> np.ndarray:
    """In front of the camera and inside its image (the paper's in-FoV indicator), ``(N,)`` bool."""
    p_cam = transform_points(invert_transform(T_world_cam), points_n3)
    return camera.sees(p_cam, margin_px)


@dataclass(frozen=True)
class ShadingConfig:
    light_dir_world: tuple[float, float, float] = (0.3, 0.2, -1.0)  # direction the light travels
    ambient: float = 0.45  # share of light that reaches every surface
    background_rgb: tuple[int, int, int] = (186, 196, 206)  # colour of rays that hit nothing
    table_grain: float = 0.025  # amplitude of the table's wood-like stripes (0 = plain)
    # Contrast of a printed-pattern texture on the movable objects (0 = plain colour). Real objects carry
    # labels and print a tracker locks on to; a plain-coloured box has no texture inside its faces.
    object_texture: float = 0.0
    object_texture_cell_m: float = 0.012  # cell size of that pattern, metres, in each geom's own frame


class RayCastCamera:
    """A pinhole camera rendering RGB, depth and geom ids of a MuJoCo scene by ray casting."""

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: PinholeCamera,
        geomgroup: np.ndarray | None = None,
        shading: ShadingConfig | None = None,
        board: BoardSpec | None = None,
        board_geom: int = -1,
        table_geom: int = -1,
        T_world_marker: np.ndarray | None = None,
    ):
        self.model = model
        self.camera = camera
        self.geomgroup = geomgroup_mask() if geomgroup is None else np.asarray(geomgroup, dtype=np.uint8)
        self.shading = shading or ShadingConfig()
        self.board = board
        self.board_geom = board_geom
        self.table_geom = table_geom
        self.T_world_marker = T_world_marker
        self._dirs_cam_p3 = camera.pixel_rays().reshape(-1, 3)
        n = len(self._dirs_cam_p3)
        self._geomid = np.empty(n, dtype=np.int32)
        self._dist = np.empty(n, dtype=np.float64)
        self._normal = np.empty(3 * n, dtype=np.float64)
        light = np.asarray(self.shading.light_dir_world, dtype=np.float64)
        self._to_light = -light / np.linalg.norm(light)
        self._inv_ray_norm = 1.0 / np.linalg.norm(self._dirs_cam_p3, axis=-1)  # rotations keep lengths
        self._rgb255 = model.geom_rgba[:, :3] * 255.0

    def _cast(self, data: mujoco.MjData, T_world_cam: np.ndarray, body_exclude: int) -> np.ndarray:
        """Fill the ray buffers; returns the world-frame ray directions ``(P, 3)`` (camera z = 1)."""
        R = np.asarray(T_world_cam[:3, :3], dtype=np.float64)
        origin = np.ascontiguousarray(T_world_cam[:3, 3], dtype=np.float64)
        vec = np.ascontiguousarray(self._dirs_cam_p3 @ R.T)
        mujoco.mj_multiRay(
            self.model,
            data,
            origin,
            vec.reshape(-1),
            self.geomgroup,
            1,
            body_exclude,
            self._geomid,
            self._dist,
            self._normal,
            len(vec),
            _CUTOFF,
        )
        return vec

    def _object_texture(self, data: mujoco.MjData, gid: np.ndarray, p_world: np.ndarray) -> np.ndarray:
        """Brightness factor per hit: a 3D checker pattern fixed in each object geom's frame."""
        factor = np.ones(len(gid))
        on_object = self.model.geom_group[gid] == GROUP_OBJECT
        if not np.any(on_object):
            return factor
        g = gid[on_object]
        R = data.geom_xmat[g].reshape(-1, 3, 3)
        p_geom = np.einsum("pji,pj->pi", R, p_world[on_object] - data.geom_xpos[g])
        cells = np.floor(p_geom / self.shading.object_texture_cell_m).astype(np.int64)
        # Two interleaved checkers (one of double size) so that no two neighbouring windows look alike.
        parity = (cells.sum(axis=1) % 2) + 0.5 * ((cells // 2).sum(axis=1) % 2)
        factor[on_object] = 1.0 + self.shading.object_texture * (parity / 1.5 - 0.5) * 2.0
        return factor

    def cast(
        self, data: mujoco.MjData, T_world_cam: np.ndarray, body_exclude: int = -1
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Planar depth ``(H, W)`` metres (0 = no hit), geom ids ``(H, W)`` (-1 = none), world normals."""
        self._cast(data, T_world_cam, body_exclude)
        h, w = self.camera.height, self.camera.width
        depth = np.where(self._geomid >= 0, self._dist, 0.0).reshape(h, w)
        return depth, self._geomid.reshape(h, w).copy(), self._normal.reshape(h, w, 3).copy()

    def render(
        self, data: mujoco.MjData, T_world_cam: np.ndarray, body_exclude: int = -1
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(rgb (H, W, 3) uint8, depth (H, W) float32 metres, geom ids (H, W))``."""
        vec = self._cast(data, T_world_cam, body_exclude)
        h, w = self.camera.height, self.camera.width
        sh = self.shading
        geomid = self._geomid.copy()
        hit = np.flatnonzero(geomid >= 0)
        gid = geomid[hit]
        dist = self._dist[hit]
        normal = self._normal.reshape(-1, 3)[hit]
        ray = vec[hit]
        lambert = np.clip(normal @ self._to_light, 0.0, 1.0)
        # Surfaces facing the camera get a little headlight so vertical faces are not flat.
        facing = np.clip(-np.einsum("pi,pi->p", normal, ray) * self._inv_ray_norm[hit], 0.0, 1.0)
        light = sh.ambient + (1.0 - sh.ambient) * (0.7 * lambert + 0.3 * facing)
        if self.table_geom >= 0 and sh.table_grain > 0:
            on_table = gid == self.table_geom
            if np.any(on_table):
                p = T_world_cam[:3, 3] + ray[on_table] * dist[on_table, None]
                light[on_table] *= 1.0 + sh.table_grain * np.sin(p[:, 0] * 60.0 + 2.0 * np.sin(p[:, 1] * 9.0))
        if sh.object_texture > 0:
            light *= self._object_texture(data, gid, T_world_cam[:3, 3] + ray * dist[:, None])
        rgb = np.empty((h * w, 3), dtype=np.uint8)
        rgb[:] = sh.background_rgb
        rgb[hit] = np.clip(self._rgb255[gid] * light[:, None], 0, 255).astype(np.uint8)
        rgb = rgb.reshape(h, w, 3)
        depth = np.zeros(h * w, dtype=np.float32)
        depth[hit] = dist
        geomid = geomid.reshape(h, w)
        if self.board is not None and self.board_geom >= 0 and self.T_world_marker is not None:
            on_board = gid == self.board_geom
            if np.any(on_board):
                T_cam_marker = invert_transform(T_world_cam) @ self.T_world_marker
                printed = draw_board(rgb, self.camera, T_cam_marker, self.board).reshape(-1, 3)
                pix = hit[on_board]
                shade = np.clip(light[on_board] / (sh.ambient + (1.0 - sh.ambient) * 0.8), 0.6, 1.1)
                rgb.reshape(-1, 3)[pix] = np.clip(printed[pix] * shade[:, None], 0, 255).astype(np.uint8)
        return rgb, depth.reshape(h, w), geomid
