"""Exact segment-occlusion tests against triangle meshes with Embree (through embreex).

The visibility reward asks, for many camera-centre -> query-point segments at once, whether any
triangle lies on the segment. Embree's ``OCCLUDED`` query answers exactly that for a ray with a
per-ray far distance ``tfar`` and stops at the first hit it finds, which makes it the cheapest
exact test there is. trimesh's embree wrapper (``trimesh.ray.ray_pyembree``) exposes only the
nearest-hit queries, so the scene is built with embreex directly.

Segment semantics (the same everywhere in the project):

* a segment from ``c`` to ``q`` is *blocked* when a triangle is hit at a distance ``s`` from ``c``
  with ``0 <= s < |q - c| - surface_eps``;
* ``surface_eps`` (metres) keeps the surface the point lies on from hiding the point itself: a query
  point on (or within ``surface_eps`` behind) a surface is visible from the side facing the camera.
  A wall thinner than ``surface_eps`` does not hide a point touching its far face; anything farther
  behind it is hidden. Segments shorter than ``surface_eps`` are never blocked;
* triangles are two-sided (embree culls no back faces), so a camera inside a closed mesh is blocked.

Embree computes in float32. Coordinates are re-centred on the mesh's bounding box before the cast
so that metre-scale scenes keep about 0.1 micrometre resolution.
"""

from __future__ import annotations

import itertools
import math
from concurrent.futures import ThreadPoolExecutor
from functools import cache

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

# Padding of the per-step bounding boxes (metres) so float32 rounding at a box face never clips a hit.
_AABB_PAD = 1e-3

# The 13 slab directions of a 26-DOP (a cube's face, edge and corner directions, not normalised): the
# robot's bound for culling segments, much tighter than its box (an arm fills little of its box).
DOP_DIRECTIONS = np.array(
    [
        *([1, 0, 0], [0, 1, 0], [0, 0, 1]),
        *([1, 1, 0], [1, -1, 0], [1, 0, 1], [1, 0, -1], [0, 1, 1], [0, 1, -1]),
        *([1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1]),
    ],
    dtype=np.float64,
)
# Bit i of a DOP code: below slab i; bit 13 + i: above it (as float64 weights: their sums are exact).
_DOP_BIT_WEIGHTS = 2.0 ** np.arange(2 * len(DOP_DIRECTIONS))


@cache
def _pool(num_threads: int) -> ThreadPoolExecutor:
    # embreex releases the GIL inside its ray loop, so plain threads scale over cores.
    return ThreadPoolExecutor(max_workers=num_threads, thread_name_prefix="embree")


def _check_mesh(vertices: np.ndarray, faces: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim < 2 or vertices.shape[-1] != 3:
        raise ValueError(f"{what}: vertices must have shape (..., V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(
            f"{what}: faces must be an integer array of shape (F, 3), got {faces.dtype} {faces.shape}"
        )
    if len(faces) and (faces.min() < 0 or faces.max() >= vertices.shape[-2]):
        raise ValueError(
            f"{what}: face indices must lie in [0, {vertices.shape[-2]}), got {faces.min()}..{faces.max()}"
        )
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{what}: vertices contain NaN or inf")
    return vertices, faces.astype(np.int32)


def _new_scene(vertices_v3_f32: np.ndarray, faces_f3: np.ndarray) -> rtcore_scene.EmbreeScene:
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(
        scene=scene, vertices=np.ascontiguousarray(vertices_v3_f32), indices=np.ascontiguousarray(faces_f3)
    )
    return scene


def occluded_query(
    scene: rtcore_scene.EmbreeScene,
    origins_n3: np.ndarray,
    directions_n3: np.ndarray,
    tfar_n: np.ndarray,
    num_threads: int = 1,
) -> np.ndarray:
    """Raw Embree ``OCCLUDED`` query: True where a hit lies at ray parameter ``t`` in ``[0, tfar]``.

    Inputs are float32 and contiguous (the scene's re-centred coordinates); ``t`` is measured in
    units of the (not normalised) direction's length. ``tfar`` must be >= 0: embreex reports a ray
    with a negative ``tfar`` as occluded.
    """
    n = len(origins_n3)
    if n == 0:
        return np.zeros(0, dtype=bool)
    if num_threads <= 1 or n < 4096:
        return scene.run(origins_n3, directions_n3, dists=tfar_n, query="OCCLUDED") != -1
    bounds = np.linspace(0, n, num_threads + 1).astype(int)
    futures = [
        _pool(num_threads).submit(
            scene.run, origins_n3[a:b], directions_n3[a:b], dists=tfar_n[a:b], query="OCCLUDED"
        )
        for a, b in itertools.pairwise(bounds)
    ]
    return np.concatenate([f.result() for f in futures]) != -1


def dop_codes(
    points_3n: np.ndarray, lo_dn: np.ndarray, hi_dn: np.ndarray, out_2dn: np.ndarray | None = None
) -> np.ndarray:
    """Which slabs ``lo_i <= x . n_i <= hi_i`` of a 26-DOP (:data:`DOP_DIRECTIONS`) points ``(3, n)``
    lie outside, as ``(n,)`` uint32 bits: bit ``i`` below slab ``i``, bit ``13 + i`` above it.

    When the codes of a segment's two ends share a bit, both lie beyond the same face plane, so the
    segment misses the DOP and every triangle inside it. ``lo``/``hi`` broadcast against ``(13, n)``;
    ``out_2dn`` is an optional ``(26, n)`` float64 scratch buffer.
    """
    proj = DOP_DIRECTIONS @ points_3n
    sides = np.empty((2 * len(proj), proj.shape[1])) if out_2dn is None else out_2dn
    np.less(proj, lo_dn, out=sides[: len(proj)], casting="unsafe")  # 1.0 or 0.0
    np.greater(proj, hi_dn, out=sides[len(proj) :], casting="unsafe")
    return (_DOP_BIT_WEIGHTS @ sides).astype(np.uint32)


def segment_far_parameter(length_n: np.ndarray, surface_eps: float) -> np.ndarray:
    """Ray parameter (direction = ``q - c``) at which the blocking test stops: ``1 - eps / |q - c|``.

    Non-positive for segments shorter than ``surface_eps`` (those are never blocked).
    """
    with np.errstate(divide="ignore"):
        return 1.0 - surface_eps / length_n


def _grid_spacing(
    lo: np.ndarray, hi: np.ndarray, unclipped_box: tuple[np.ndarray, np.ndarray] | None, num_steps: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """The unclipped box grown to hold the union box ``[lo, hi]`` (the whole space for one step, which
    has no other copy to reach), and the grid spacing ``D`` of :class:`StepwiseMeshOcclusion`.

    A clipped segment lies inside the union box ``U``: ``D > extent(U)`` isolates it (1.5 times, plus
    5 cm, covers float32 rounding). An unclipped segment inside a box ``R`` holding ``U`` reaches
    another step's copy, offset by ``Delta`` (``|Delta_j| >= D`` along some axis ``j``), only where
    ``R`` meets ``U + Delta``: impossible once ``D > max_j max(R_hi - U_lo, U_hi - R_lo)_j``.
    """
    spacing = 1.5 * float(np.max(hi - lo)) + 0.05
    if num_steps == 1:
        return np.full(3, -np.inf), np.full(3, np.inf), spacing
    if unclipped_box is None:
        return lo, hi, spacing
    box_lo = np.minimum(np.asarray(unclipped_box[0], dtype=np.float64), lo)
    box_hi = np.maximum(np.asarray(unclipped_box[1], dtype=np.float64), hi)
    reach = float(np.max(np.maximum(box_hi - lo, hi - box_lo)))
    return box_lo, box_hi, max(spacing, reach + 0.05)


class MeshOcclusion:
    """One static triangle mesh (the scene ``M^e``) in one BVH, built once."""

    def __init__(self, vertices_v3: np.ndarray, faces_f3: np.ndarray, num_threads: int = 1):
        vertices_v3, faces_f3 = _check_mesh(vertices_v3, faces_f3, "scene mesh")
        if vertices_v3.ndim != 2:
            raise ValueError(f"scene mesh: vertices must have shape (V, 3), got {vertices_v3.shape}")
        self.num_faces = len(faces_f3)
        self.num_threads = num_threads
        self.center = (
            (vertices_v3.min(axis=0) + vertices_v3.max(axis=0)) / 2 if len(vertices_v3) else np.zeros(3)
        )
        self.scene = (
            _new_scene((vertices_v3 - self.center).astype(np.float32), faces_f3) if self.num_faces else None
        )

    def segments_blocked(
        self, origins_n3: np.ndarray, targets_n3: np.ndarray, surface_eps: float
    ) -> np.ndarray:
        """``(n,)`` bool: segment ``origins -> targets`` is blocked (see the module docstring)."""
        origins_n3 = np.asarray(origins_n3, dtype=np.float64)
        d = np.asarray(targets_n3, dtype=np.float64) - origins_n3
        return self.rays_blocked(
            origins_n3, d, segment_far_parameter(np.linalg.norm(d, axis=-1), surface_eps)
        )

    def rays_blocked(
        self, origins_n3: np.ndarray, directions_n3: np.ndarray, tfar_n: np.ndarray
    ) -> np.ndarray:
        """``(n,)`` bool: a triangle lies at ray parameter ``[0, tfar]`` (``tfar <= 0``: never blocked)."""
        if self.scene is None or len(tfar_n) == 0:
            return np.zeros(len(tfar_n), dtype=bool)
        blocked = occluded_query(
            self.scene,
            (origins_n3 - self.center).astype(np.float32),
            directions_n3.astype(np.float32),
            np.maximum(tfar_n, 0.0).astype(np.float32),
            self.num_threads,
        )
        return blocked & (tfar_n > 0)


class StepwiseMeshOcclusion:
    """T poses of one mesh (the robot ``M^r_t`` along the horizon) answered by a single BVH.

    Step ``t``'s copy is translated by its own offset on a cubic grid of spacing ``D``; a segment
    tested against step ``t`` is first clipped to that step's (padded) bounding box and then shifted
    by the same offset. Every clipped segment lies inside the union box, and ``D`` exceeds that box's
    extent, so it can only meet its own step's triangles: one build per replan serves all steps.

    Segments that lie inside ``unclipped_box`` (a box ``(lo (3,), hi (3,))`` given at construction,
    grown to hold the union box) may skip the clip (:meth:`rays_blocked_unclipped`): ``D`` is then
    also chosen so that no such segment, shifted into its step's cell, reaches another step's copy.
    """

    def __init__(
        self,
        vertices_tv3: np.ndarray,
        faces_f3: np.ndarray,
        num_threads: int = 1,
        unclipped_box: tuple[np.ndarray, np.ndarray] | None = None,
    ):
        vertices_tv3, faces_f3 = _check_mesh(vertices_tv3, faces_f3, "robot mesh")
        if vertices_tv3.ndim != 3 or vertices_tv3.shape[1] == 0:
            raise ValueError(
                f"robot mesh: vertices must have shape (T, V, 3) with V > 0, got {vertices_tv3.shape}"
            )
        T, V, _ = vertices_tv3.shape
        self.num_steps = T
        self.num_faces = len(faces_f3) * T
        self.num_threads = num_threads
        self.box_lo_t3 = vertices_tv3.min(axis=1) - _AABB_PAD
        self.box_hi_t3 = vertices_tv3.max(axis=1) + _AABB_PAD
        # Each step's 26-DOP (padded like the boxes, whose slabs are its first three).
        proj_tvd = vertices_tv3 @ DOP_DIRECTIONS.T
        pad_d = _AABB_PAD * np.linalg.norm(DOP_DIRECTIONS, axis=1)
        self.dop_lo_td, self.dop_hi_td = proj_tvd.min(axis=1) - pad_d, proj_tvd.max(axis=1) + pad_d
        lo, hi = self.box_lo_t3.min(axis=0), self.box_hi_t3.max(axis=0)
        self.center = (lo + hi) / 2
        self.unclipped_lo, self.unclipped_hi, spacing = _grid_spacing(lo, hi, unclipped_box, T)
        side = max(1, math.ceil(round(T ** (1 / 3), 9)))
        grid = np.stack(np.unravel_index(np.arange(T), (side, side, side)), axis=-1).astype(np.float64)
        # Offsets centred on the origin keep the largest float32 coordinate as small as possible.
        self.offset_t3 = (grid - (side - 1) / 2) * spacing
        self.shift_t3 = self.offset_t3 - self.center  # marker frame -> BVH coordinates of step t
        stacked = (vertices_tv3 - self.center + self.offset_t3[:, None, :]).reshape(T * V, 3)
        faces_all = (faces_f3[None, :, :] + (np.arange(T, dtype=np.int32) * V)[:, None, None]).reshape(-1, 3)
        self.scene = _new_scene(stacked.astype(np.float32), faces_all) if len(faces_f3) else None

    def dop_codes(self, points_n3: np.ndarray, step_n: np.ndarray) -> np.ndarray:
        """:func:`dop_codes` of points ``(n, 3)`` against their step's DOP: ``(n,)`` uint32."""
        return dop_codes(
            np.asarray(points_n3, dtype=np.float64).T, self.dop_lo_td[step_n].T, self.dop_hi_td[step_n].T
        )

    def segments_miss_dop(
        self, origins_n3: np.ndarray, targets_n3: np.ndarray, step_n: np.ndarray
    ) -> np.ndarray:
        """``(n,)`` bool: both ends lie beyond one face plane of the step's DOP (never blocked by it)."""
        return (self.dop_codes(origins_n3, step_n) & self.dop_codes(targets_n3, step_n)) != 0

    def clip_to_step_boxes(
        self, origins_n3: np.ndarray, directions_n3: np.ndarray, tfar_n: np.ndarray, step_n: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Slab test: the parameter interval ``[s0, s1]`` of each segment inside its step's box.

        Empty where ``not s1 >= s0``. A zero direction component gives +-inf slab bounds (outside the
        slab: empty) or NaN when the origin lies exactly on a face plane of the padded box, which is
        also empty: such a segment runs outside the robot by the padding.
        """
        # np.take rather than fancy indexing: several times faster on these small row gathers.
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / directions_n3
            a = np.take(self.box_lo_t3, step_n, axis=0)
            a -= origins_n3
            a *= inv
            b = np.take(self.box_hi_t3, step_n, axis=0)
            b -= origins_n3
            b *= inv
            near = np.minimum(a, b)
            far = np.maximum(a, b, out=b)
            s0 = np.maximum(np.maximum(near[:, 0], near[:, 1]), np.maximum(near[:, 2], 0.0))
            s1 = np.minimum(np.minimum(far[:, 0], far[:, 1]), np.minimum(far[:, 2], tfar_n))
        return s0, s1

    def segments_blocked(
        self, origins_n3: np.ndarray, targets_n3: np.ndarray, step_n: np.ndarray, surface_eps: float
    ) -> np.ndarray:
        """``(n,)`` bool: segment ``i`` is blocked by the mesh posed at step ``step_n[i]``."""
        origins_n3 = np.asarray(origins_n3, dtype=np.float64)
        d = np.asarray(targets_n3, dtype=np.float64) - origins_n3
        tfar = segment_far_parameter(np.linalg.norm(d, axis=-1), surface_eps)
        return self.rays_blocked(origins_n3, d, tfar, np.asarray(step_n))

    def rays_blocked(
        self,
        origins_n3: np.ndarray,
        directions_n3: np.ndarray,
        tfar_n: np.ndarray,
        step_n: np.ndarray,
        skip_n: np.ndarray | None = None,
    ) -> np.ndarray:
        """``(n,)`` bool: the step-``step_n[i]`` mesh has a triangle at ray parameter ``[0, tfar]``.

        Rays flagged in ``skip_n`` (e.g. already blocked by the scene) are not queried and read False.
        """
        n = len(tfar_n)
        if step_n.shape != (n,) or (n and (step_n.min() < 0 or step_n.max() >= self.num_steps)):
            raise ValueError(
                f"robot mesh: step indices must be (n,) in [0, {self.num_steps}), got {step_n.shape}"
            )
        out = np.zeros(n, dtype=bool)
        if self.scene is None or n == 0:
            return out
        s0, s1 = self.clip_to_step_boxes(origins_n3, directions_n3, tfar_n, step_n)
        live = s1 >= s0
        if skip_n is not None:
            live &= ~skip_n
        live = np.flatnonzero(live)
        if len(live) == 0:
            return out
        d = np.take(directions_n3, live, axis=0)
        s0, s1 = np.take(s0, live), np.take(s1, live)
        start = np.take(origins_n3, live, axis=0)
        start += s0[:, None] * d
        start += np.take(self.shift_t3, np.take(step_n, live), axis=0)
        out[live] = occluded_query(
            self.scene,
            start.astype(np.float32),
            d.astype(np.float32),
            (s1 - s0).astype(np.float32),
            self.num_threads,
        )
        return out

    def rays_blocked_unclipped(
        self, origins_n3: np.ndarray, directions_n3: np.ndarray, tfar_n: np.ndarray, step_n: np.ndarray
    ) -> np.ndarray:
        """:meth:`rays_blocked` for segments ``origin + [0, tfar] direction`` (``tfar <= 1``) that lie
        inside ``unclipped_box``: shifted into their step's cell without clipping (raises otherwise).

        The same decisions up to float32 rounding of the rays (both are float32 casts of the same
        segment); one Embree ray per segment and no slab test, so cheaper to set up. Segments that
        miss their step's DOP (:meth:`segments_miss_dop`) are not traced.
        """
        n = len(tfar_n)
        ends = (origins_n3, origins_n3 + directions_n3)
        if n and not all(((e >= self.unclipped_lo) & (e <= self.unclipped_hi)).all() for e in ends):
            raise ValueError("robot mesh: rays_blocked_unclipped takes segments inside unclipped_box only")
        if self.scene is None or n == 0:
            return np.zeros(n, dtype=bool)
        live = (tfar_n > 0) & ~self.segments_miss_dop(*ends, step_n)
        blocked = occluded_query(
            self.scene,
            (origins_n3 + np.take(self.shift_t3, step_n, axis=0)).astype(np.float32),
            directions_n3.astype(np.float32),
            np.where(live, tfar_n, -1.0).astype(np.float32),
            self.num_threads,
        )
        return blocked & live
