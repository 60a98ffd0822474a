"""A cheap, conservative stand-in for a robot's detailed visual meshes, for ray casting on the hot path.

The visibility reward ray-casts the arm posed at 24 predicted configurations per replan, and building
the BVH costs in proportion to the triangles: the WidowX AI's STL visuals (40,824 triangles) make it
seconds where the WidowX 250's boxes (120) take milliseconds. A decimated mesh would move outlines
both ways; this one only grows them. Each visual mesh (in its link frame) is cut into slabs along its
longest axis, and each slab's part is covered by one convex polytope: the convex hull of the part
(its vertices and the points where its edges cross the slab's planes), cut down to a few planes
(``PlanningMeshConfig.n_planes``) chosen greedily where the polytope stands farthest from the hull.
Every plane supports the part's points, so the union of the pieces contains the whole surface: a ray
that meets the visual mesh meets the planning mesh (never a missed occlusion); where the two differ,
the planning mesh blocks a little more. ``benchmarks/bench_reward.py --arm-mesh`` measures how many
rays agree and what a replan costs; ``docs/view_planning.md`` has the figures.

Convex decomposition libraries (V-HACD, CoACD) give tighter pieces but take seconds to minutes per
mesh and do not promise containment; the slab cover is built in about a second, with scipy's
Qhull alone.
"""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import trimesh
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection


class PosesMeshes(Protocol):
    """What :func:`ray_agreement` compares: a ``RobotKinematics`` (of either mesh kind)."""

    def posed_mesh(self, q_bd: np.ndarray) -> list[trimesh.Trimesh]: ...


@dataclass(frozen=True)
class PlanningMeshConfig:
    # Visuals with at most this many triangles are kept as they are (URDF boxes and cylinders).
    max_exact_faces: int = 64
    # Slab width along each visual's longest axis, metres: one convex piece per slab. Narrower slabs
    # follow bends and notches more closely, at more triangles.
    slab_m: float = 0.05
    # Planes per piece besides the six axis-aligned ones (each piece has at most 2 (n + 6) - 4
    # triangles); a piece whose hull has fewer triangles than that keeps its hull.
    n_planes: int = 12
    # Points closer than this to a plane count as on it (metres), when testing containment.
    tolerance_m: float = 1e-7


def _slab_points(vertices_v3: np.ndarray, edges_e2: np.ndarray, slab_m: float) -> list[np.ndarray]:
    """The points of each slab's part of the surface: its vertices and its edges' crossings of the cut
    planes. Their convex hull holds the part (every triangle's part within a slab is the hull of
    such points)."""
    axis = int(np.argmax(np.ptp(vertices_v3, axis=0)))
    x = vertices_v3[:, axis]
    lo, hi = float(x.min()), float(x.max())
    n_slabs = max(1, int(np.ceil((hi - lo) / slab_m - 1e-9)))
    cuts = np.linspace(lo, hi, n_slabs + 1)
    points, xa, xb = [vertices_v3], x[edges_e2[:, 0]], x[edges_e2[:, 1]]
    for c in cuts[1:-1]:
        crossing = (xa - c) * (xb - c) < 0
        a, b = vertices_v3[edges_e2[crossing, 0]], vertices_v3[edges_e2[crossing, 1]]
        t = (c - xa[crossing]) / (xb[crossing] - xa[crossing])
        p = a + t[:, None] * (b - a)
        p[:, axis] = c
        points.append(p)
    p_all = np.concatenate(points)
    eps = 1e-9 * max(hi - lo, 1.0)
    return [
        p_all[(p_all[:, axis] >= a - eps) & (p_all[:, axis] <= b + eps)] for a, b in itertools.pairwise(cuts)
    ]


def _reduced_hull(points_n3: np.ndarray, n_planes: int) -> tuple[np.ndarray, np.ndarray]:
    """Halfspaces ``normals (P, 3) . x <= offsets (P,)`` of a polytope holding ``points_n3``: their
    hull when it has few facets, else its axis box cut greedily by the hull's facet planes."""
    hull = ConvexHull(points_n3)
    normals, offsets = hull.equations[:, :3], -hull.equations[:, 3]
    if len(hull.simplices) <= 2 * (n_planes + 6) - 4:
        return normals, offsets
    chosen_n = [*np.eye(3), *-np.eye(3)]
    chosen_d = [*points_n3.max(axis=0), *-points_n3.min(axis=0)]
    interior = points_n3[hull.vertices].mean(axis=0)
    for _ in range(n_planes):
        cover = HalfspaceIntersection(
            np.column_stack([np.array(chosen_n), -np.array(chosen_d)]), interior
        ).intersections
        # The cover's vertex farthest outside the hull, and the hull plane it lies farthest beyond.
        excess_vp = cover @ normals.T - offsets
        v = int(np.argmax(excess_vp.max(axis=1)))
        p = int(np.argmax(excess_vp[v]))
        if excess_vp[v, p] <= 1e-6:
            break
        chosen_n.append(normals[p])
        chosen_d.append(offsets[p])
    return np.array(chosen_n), np.array(chosen_d)


def convex_cover(
    mesh: trimesh.Trimesh, config: PlanningMeshConfig = PlanningMeshConfig()
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The convex pieces covering ``mesh``, each as halfspaces ``(normals (P, 3), offsets (P,))``."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    pieces = []
    for points in _slab_points(vertices, np.asarray(mesh.edges_unique), config.slab_m):
        if len(points) < 4 or np.linalg.matrix_rank(points - points.mean(axis=0), tol=1e-9) < 3:
            continue  # a slab the surface only touches at a cut plane: the neighbour holds those points
        pieces.append(_reduced_hull(points, config.n_planes))
    return pieces


def _piece_mesh(normals: np.ndarray, offsets: np.ndarray) -> trimesh.Trimesh:
    # Qhull's halfspace intersection needs a point strictly inside: the Chebyshev centre (the point
    # deepest inside, a small linear programme).
    norm = np.linalg.norm(normals, axis=1)
    res = linprog(
        c=[0.0, 0.0, 0.0, -1.0],
        A_ub=np.column_stack([normals, norm]),
        b_ub=offsets,
        bounds=[(None, None)] * 3 + [(0.0, None)],
        method="highs",
    )
    corners = HalfspaceIntersection(np.column_stack([normals, -offsets]), res.x[:3]).intersections
    return trimesh.convex.convex_hull(corners)


# Covers already built in this process, by the mesh's geometry and the config: every view planner of a
# process (one per policy, more in tests) poses the same arm.
_COVERS: dict[tuple[str, PlanningMeshConfig], tuple[np.ndarray, np.ndarray]] = {}


def planning_mesh(
    mesh: trimesh.Trimesh, config: PlanningMeshConfig = PlanningMeshConfig()
) -> trimesh.Trimesh:
    """The conservative cover of ``mesh`` as one triangle mesh (same frame), or ``mesh`` itself when it
    has at most ``config.max_exact_faces`` triangles."""
    if len(mesh.faces) <= config.max_exact_faces:
        return mesh
    vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    key = (hashlib.sha256(vertices.tobytes() + faces.tobytes()).hexdigest(), config)
    if key not in _COVERS:
        cover = trimesh.util.concatenate([_piece_mesh(n, d) for n, d in convex_cover(mesh, config)])
        _COVERS[key] = (np.asarray(cover.vertices), np.asarray(cover.faces))
    v, f = _COVERS[key]
    return trimesh.Trimesh(v.copy(), f.copy(), process=False)


def inside_cover(
    points_n3: np.ndarray, pieces: list[tuple[np.ndarray, np.ndarray]], tolerance: float
) -> np.ndarray:
    """``(n,)`` bool: the point lies in at least one piece (within ``tolerance`` of its planes)."""
    points_n3 = np.asarray(points_n3, dtype=np.float64)
    inside = np.zeros(len(points_n3), dtype=bool)
    for normals, offsets in pieces:
        inside |= np.all(points_n3 @ normals.T <= offsets + tolerance, axis=1)
    return inside


def _look_at_rays(
    eye: np.ndarray, target: np.ndarray, image_hw: tuple[int, int], fov_deg: float
) -> np.ndarray:
    """Unit ray directions ``(H W, 3)`` of a pinhole camera at ``eye`` looking at ``target``."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    h, w = image_hw
    f = 0.5 * w / np.tan(np.deg2rad(fov_deg) / 2)
    u, v = np.meshgrid(np.arange(w) + 0.5 - w / 2, np.arange(h) + 0.5 - h / 2)
    d = u.reshape(-1, 1) * x + v.reshape(-1, 1) * y + f * z
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def ray_agreement(
    reference: PosesMeshes,
    candidate: PosesMeshes,
    q_bd: np.ndarray,
    rng: np.random.Generator,
    cameras_per_pose: int = 5,
    image_hw: tuple[int, int] = (48, 64),
    fov_deg: float = 60.0,
) -> dict[str, float]:
    """How often two meshes of one arm block the same camera rays (Embree, through trimesh).

    Per configuration of ``q_bd``, ``cameras_per_pose`` cameras 0.5-1 m from the arm's centre, in random
    directions, look at it; each pixel's ray is blocked or not by each mesh. Returns the ray count, the
    rays the reference blocks (``rays_hit``), the share of rays on which both agree (``agreement``),
    the reference's blocked rays the candidate lets through (``missed``: 0 for a conservative cover),
    the candidate's extra blocked rays (``extra``) and the silhouettes' intersection over union.
    """
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    counts = dict.fromkeys(("rays", "rays_hit", "agree", "missed", "extra", "union"), 0)
    for ref, cand in zip(reference.posed_mesh(q_bd), candidate.posed_mesh(q_bd), strict=True):
        ref_rays, cand_rays = RayMeshIntersector(ref), RayMeshIntersector(cand)
        centre = ref.vertices.mean(axis=0)
        for _ in range(cameras_per_pose):
            direction = rng.normal(size=3)
            eye = centre + direction / np.linalg.norm(direction) * rng.uniform(0.5, 1.0)
            rays = _look_at_rays(eye, centre, image_hw, fov_deg)
            origins = np.broadcast_to(eye, rays.shape)
            hit_ref, hit_cand = (
                ref_rays.intersects_any(origins, rays),
                cand_rays.intersects_any(origins, rays),
            )
            counts["rays"] += len(rays)
            counts["rays_hit"] += int(hit_ref.sum())
            counts["agree"] += int((hit_ref == hit_cand).sum())
            counts["missed"] += int((hit_ref & ~hit_cand).sum())
            counts["extra"] += int((hit_cand & ~hit_ref).sum())
            counts["union"] += int((hit_ref | hit_cand).sum())
    return {
        **counts,
        "agreement": counts["agree"] / counts["rays"],
        "iou": (counts["union"] - counts["missed"] - counts["extra"]) / max(counts["union"], 1),
    }
