"""The visibility-aware reward of EgoAVFlow (paper Sec. IV-B), batched over candidate camera trajectories.

``R = R_vis + lambda_c R_close + lambda_m R_marg + lambda_s R_safe`` for each candidate trajectory
``v_{t+1:t+T}``, given the predicted query points ``q_{t,i}`` (future 3D flow without its indicator),
the predicted gripper trajectory ``a_{t+1:t+T}`` (its positions for R_safe, the robot posed along it
for occlusion) and the environment mesh ``M^e``. Everything is in the marker frame; camera poses
are the 9-D ``v`` vectors (position + 6D rotation of ``T_marker_cam``, optical frame).

Each term is a small pure function with the paper's formula. :class:`VisibilityReward` holds what
stays fixed within one replan (query points, the Embree scenes of ``M^e`` and of the robot posed at
every step, the perturbations of R_marg) and evaluates all ``M x T x N x (1 + J)`` segment tests of a
batch of candidates in one pass.
"""

from __future__ import annotations

from typing import Literal

import numba
import numpy as np
import trimesh

from lerobot_egoavflow.geometry import PinholeCamera, make_transform, rotvec_to_matrix
from lerobot_egoavflow.planning.raycasting import (
    DOP_DIRECTIONS,
    MeshOcclusion,
    StepwiseMeshOcclusion,
    occluded_query,
)
from lerobot_egoavflow.planning.reward_config import RewardConfig

# The per-pose and per-segment work runs in compiled loops (numba), one pass over the segments: as
# numpy array operations (about 130 per call, bound by their memory traffic and call overhead) it
# cost about as much as Embree's traversal itself. The kernels use IEEE arithmetic in the operation
# order their docstrings give (no fastmath: no reassociation, no fused multiply-adds), so every number
# is bit-identical to those numpy expressions; error_model="numpy": x / 0 gives inf, as numpy does.
_kernel = numba.njit(cache=True, nogil=True, error_model="numpy")


# --- the terms, each the paper's formula, batched over candidates -------------------------------------


def r_vis(visible_mtn: np.ndarray) -> np.ndarray:
    """R_vis = 1/(TN) sum_t sum_i s_{t,i} f_{t,i}: the mean of the visibility indicators ``(..., T, N)``."""
    return np.asarray(visible_mtn, dtype=np.float64).mean(axis=(-2, -1))


def r_close(
    camera_pos_mt3: np.ndarray,
    query_points_tn3: np.ndarray,
    mode: Literal["paper", "peak"] = "paper",
    peak: float = 0.3,
) -> np.ndarray:
    """R_close = 1/(TN) sum_t sum_i exp(-d_ti), d = ||c_t - q_ti|| (``paper``) or |d - peak| (``peak``)."""
    d = np.linalg.norm(np.asarray(camera_pos_mt3)[..., :, None, :] - np.asarray(query_points_tn3), axis=-1)
    if mode == "peak":
        d = np.abs(d - peak)
    elif mode != "paper":
        raise ValueError(f"r_close: mode must be 'paper' or 'peak', got {mode!r}")
    return np.exp(-d).mean(axis=(-2, -1))


def r_margin(r_vis_perturbed_mj: np.ndarray, lambda_var: float = 0.1) -> np.ndarray:
    """R_marg = min_j R_vis^(j) * (1 - lambda_var * Var_j R_vis^(j)) over the J perturbed viewpoints.

    ``Var`` is the population variance (``ddof = 0``) over ``j``, computed as ``np.var`` does it
    (operation for operation, so bit-identical) without its per-call overhead.
    """
    r = np.asarray(r_vis_perturbed_mj, dtype=np.float64)
    J = r.shape[-1]
    dev = r - np.add.reduce(r, axis=-1, keepdims=True) / J
    var = np.add.reduce(np.multiply(dev, dev, out=dev), axis=-1) / J
    return np.minimum.reduce(r, axis=-1) * (1.0 - lambda_var * var)


def r_safe(camera_pos_mt3: np.ndarray, gripper_pos_t3: np.ndarray, sigma_safe: float = 0.1) -> np.ndarray:
    """R_safe = -1/T sum_t exp(-||c_t - a_t|| / sigma_safe), with ``a_t`` the end-effector position.

    The norm is summed in ``np.linalg.norm``'s order, ``(x^2 + y^2) + z^2`` (bit-identical to it).
    """
    sq = np.square(np.asarray(camera_pos_mt3) - np.asarray(gripper_pos_t3))
    d = np.sqrt(sq[..., 0] + sq[..., 1] + sq[..., 2])
    return -np.exp(-d / sigma_safe).mean(axis=-1)


def in_fov(
    camera: PinholeCamera, T_marker_cam_bt44: np.ndarray, query_points_tn3: np.ndarray, margin_px: float
) -> np.ndarray:
    """f_{t,i}: ``q`` lies in front of the camera and projects inside the image with ``margin_px``.

    Camera poses ``(*B, T, 4, 4)``, points ``(T, N, 3)``; returns ``(*B, T, N)``.
    """
    rel = np.asarray(query_points_tn3) - T_marker_cam_bt44[..., None, :3, 3]
    return camera.sees(rel @ T_marker_cam_bt44[..., :3, :3], margin_px)  # rows (R^T (q - c))^T


def perturbation_rotations(n_steps: int, config: RewardConfig) -> tuple[np.ndarray, np.ndarray]:
    """The R_marg perturbations ``(dpos (T, J, 3), dR (T, J, 3, 3))`` drawn from ``config.seed``.

    The same perturbations apply to every candidate (common random numbers), so a candidate's
    reward depends on it alone, not on the batch it is scored in. Rotations act in the camera frame:
    ``R_marker_cam @ exp(omega)`` with ``omega ~ N(0, sigma_rot^2 I)``.
    """
    rng = np.random.default_rng(config.seed)
    J = config.n_perturb
    dpos = rng.normal(0.0, config.sigma_pos, size=(n_steps, J, 3))
    omega = rng.normal(0.0, config.sigma_rot, size=(n_steps, J, 3))
    return dpos, rotvec_to_matrix(omega)


def perturbation_factors(dR_tj33: np.ndarray) -> np.ndarray:
    """The right factors of :func:`compose_rotations`, nominal first: ``(T, 1 + J, 3, 3)`` with
    ``dR_0 = I`` and ``dR_p = dR_tj33[:, p - 1]``."""
    T = dR_tj33.shape[0]
    return np.concatenate([np.broadcast_to(np.eye(3), (T, 1, 3, 3)), dR_tj33], axis=1)


def perturbation_offsets(dpos_tj3: np.ndarray) -> np.ndarray:
    """The centre offsets of :func:`perturbed_centres`, nominal (zero) first: ``(1 + J, T, 3)``."""
    return np.concatenate([np.zeros((1, *dpos_tj3.shape[::2])), np.swapaxes(dpos_tj3, 0, 1)])


@_kernel
def _compose_kernel(R_tm33, dR_tp33, out_mpt33):
    T, M = R_tm33.shape[:2]
    for m in range(M):
        for p in range(dR_tp33.shape[1]):
            for t in range(T):
                for i in range(3):
                    a0, a1, a2 = R_tm33[t, m, i, 0], R_tm33[t, m, i, 1], R_tm33[t, m, i, 2]
                    for j in range(3):
                        b0, b1, b2 = dR_tp33[t, p, 0, j], dR_tp33[t, p, 1, j], dR_tp33[t, p, 2, j]
                        out_mpt33[m, p, t, i, j] = (a0 * b0 + a1 * b1) + a2 * b2


@_kernel
def _centres_kernel(c_mt3, dpos_pt3, out_mpt3):
    M, T = c_mt3.shape[:2]
    for m in range(M):
        for p in range(dpos_pt3.shape[0]):
            for t in range(T):
                for j in range(3):
                    out_mpt3[m, p, t, j] = c_mt3[m, t, j] + dpos_pt3[p, t, j]


def perturbed_centres(c_mt3: np.ndarray, dpos_pt3: np.ndarray) -> np.ndarray:
    """``c_m + dpos_p`` for every candidate ``m`` and offset ``p`` at every step: ``(M, P, T, 3)``."""
    M, T = c_mt3.shape[:2]
    out = np.empty((M, len(dpos_pt3), T, 3))
    _centres_kernel(np.asarray(c_mt3, dtype=np.float64), np.ascontiguousarray(dpos_pt3), out)
    return out


def compose_rotations(R_tm33: np.ndarray, dR_tp33: np.ndarray) -> np.ndarray:
    """``R_m dR_p`` for every candidate ``m`` and perturbation ``p`` at every step: ``(M, P, T, 3, 3)``.

    Each entry summed as ``(a_0 b_0 + a_1 b_1) + a_2 b_2``. Every composition in this module goes
    through here, so the reward's perturbed poses and :func:`perturb_poses`' agree bit for bit.
    """
    T, M = R_tm33.shape[:2]
    out = np.empty((M, dR_tp33.shape[1], T, 3, 3))
    _compose_kernel(np.ascontiguousarray(R_tm33, dtype=np.float64), np.ascontiguousarray(dR_tp33), out)
    return out


def perturb_poses(
    R_mt33: np.ndarray, c_mt3: np.ndarray, dpos_tj3: np.ndarray, dR_tj33: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rotations ``(M, T, 3, 3)`` and centres ``(M, T, 3)`` to ``(M, 1 + J, T, ...)``: index 0 the
    poses themselves, 1..J the perturbed ones (``R dR``, ``c + dpos``)."""
    R_all = compose_rotations(np.swapaxes(R_mt33, 0, 1), perturbation_factors(dR_tj33))
    return R_all, perturbed_centres(c_mt3, perturbation_offsets(dpos_tj3))


def perturb_camera_poses(
    T_marker_cam_mt44: np.ndarray, dpos_tj3: np.ndarray, dR_tj33: np.ndarray
) -> np.ndarray:
    """:func:`perturb_poses` on transforms: ``(M, T, 4, 4)`` to ``(M, 1 + J, T, 4, 4)``."""
    R_all, c_all = perturb_poses(
        T_marker_cam_mt44[..., :3, :3], T_marker_cam_mt44[..., :3, 3], dpos_tj3, dR_tj33
    )
    return make_transform(R_all, c_all)


# --- the per-replan reward --------------------------------------------------------------------------

# Cameras at most this far (metres, along each axis) outside the box of the query points and the
# robot's step boxes trace the robot's rays unclipped (StepwiseMeshOcclusion.rays_blocked_unclipped:
# no slab test); the others clipped. A larger reach spaces the robot's BVH copies wider, which
# costs float32 resolution: at 0.5 m the copies stay within the same float32 binade as clipped ones.
_UNCLIPPED_REACH = 0.5


@_kernel
def _rotations_kernel(v_mt9: np.ndarray, out_tm33: np.ndarray) -> None:
    M, T = v_mt9.shape[:2]
    for m in range(M):
        for t in range(T):
            a0, a1, a2 = v_mt9[m, t, 3], v_mt9[m, t, 4], v_mt9[m, t, 5]
            b0, b1, b2 = v_mt9[m, t, 6], v_mt9[m, t, 7], v_mt9[m, t, 8]
            n = max(np.sqrt((a0 * a0 + a1 * a1) + a2 * a2), 1e-9)
            x0, x1, x2 = a0 / n, a1 / n, a2 / n
            z0, z1, z2 = x1 * b2 - x2 * b1, x2 * b0 - x0 * b2, x0 * b1 - x1 * b0
            n = max(np.sqrt((z0 * z0 + z1 * z1) + z2 * z2), 1e-9)
            z0, z1, z2 = z0 / n, z1 / n, z2 / n
            R = out_tm33[t, m]
            R[0, 0], R[1, 0], R[2, 0] = x0, x1, x2
            R[0, 1], R[1, 1], R[2, 1] = z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0
            R[0, 2], R[1, 2], R[2, 2] = z0, z1, z2


def _rotations_tm33(camera_pose_mt9: np.ndarray) -> np.ndarray:
    """:func:`rot6d_to_matrix` of the poses ``(M, T, 9)`` as ``(T, M, 3, 3)``, bit-identical to it:
    Gram-Schmidt with norms summed as ``np.linalg.norm`` sums them, ``(x^2 + y^2) + z^2``, clamped
    at 1e-9, and ``np.cross``'s products."""
    M, T = camera_pose_mt9.shape[:2]
    out = np.empty((T, M, 3, 3))
    _rotations_kernel(camera_pose_mt9, out)
    return out


def _addition_threshold(addend: float, bound: float) -> float:
    """The least float64 ``a`` with ``a + addend >= bound`` (the sum rounded as numpy rounds it).

    The rounded sum is non-decreasing in ``a``, so ``a + addend >= bound`` exactly when ``a >= `` the
    threshold (and ``a + addend < bound`` exactly when ``a <`` it): comparing ``a`` against it gives
    the same booleans as comparing the sum, for every float64 ``a`` including infinities and NaN,
    without computing the sum.
    """
    a, addend, bound = np.float64(bound) - np.float64(addend), np.float64(addend), np.float64(bound)
    while a + addend >= bound:
        a = np.nextafter(a, -np.inf)
    while a + addend < bound:
        a = np.nextafter(a, np.inf)
    return float(a)


def _image_bounds(camera: PinholeCamera, margin_px: float) -> np.ndarray:
    """``(fx, u_lo, u_hi, fy, v_lo, v_hi)``: with ``a = (x f) (1 / z)``, the pixel ``u = a + c``
    satisfies ``margin <= u < size - margin`` exactly when ``lo <= a < hi`` (:func:`_addition_threshold`)."""
    return np.array(
        [
            value
            for focal, centre, size in (
                (camera.fx, camera.cx, camera.width),
                (camera.fy, camera.cy, camera.height),
            )
            for value in (
                focal,
                _addition_threshold(centre, margin_px),
                _addition_threshold(centre, size - margin_px),
            )
        ]
    )


class _Rays:
    """Float32 rays for one Embree query, filled front to back (``n`` of them): origins and directions
    ``(S, 3)``, far parameters ``(S,)``, and each ray's segment as a flat index into ``(N, K)``."""

    def __init__(self, capacity: int):
        self.origin_s3 = np.empty((capacity, 3), np.float32)
        self.direction_s3 = np.empty((capacity, 3), np.float32)
        self.tfar_s = np.empty(capacity, np.float32)
        self.segment_s = np.empty(capacity, np.intp)
        self.n = 0

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        n = self.n
        return self.origin_s3[:n], self.direction_s3[:n], self.tfar_s[:n], self.segment_s[:n]


class _SegmentLayout:
    """Per-replan buffers for the ``N x K`` segments of ``K = B * T`` camera poses (B per step,
    ``k = b * T + t``; segment ``s = n K + k``), allocated once per replan and batch size. The
    trajectories come in groups of ``P`` (a candidate and its perturbations), the group's first the
    nominal one."""

    def __init__(self, q_tn3: np.ndarray, B: int, P: int, robot: StepwiseMeshOcclusion | None):
        T, N = q_tn3.shape[:2]
        K = B * T
        self.num_steps = T
        self.visible_nk = np.empty((N, K), dtype=bool)
        self.length_mtn = np.empty((B // P, T, N))  # |q - c| of the nominal trajectories
        self.scene = _Rays(N * K)
        self.robot = _Rays(N * K if robot is not None else 0)
        # The live segments of cameras outside the unclipped box: float64 vectors q - c and far
        # parameters for the clipped robot rays.
        self.clipped_s = np.empty(N * K if robot is not None else 0, np.intp)
        self.clipped_d_s3 = np.empty((len(self.clipped_s), 3))
        self.clipped_tfar_s = np.empty(len(self.clipped_s))
        self.n_clipped = 0
        self.counts_b = np.empty(B, np.intp)
        self.c_k3: np.ndarray | None = None  # the last pass's camera centres (K, 3)
        if robot is not None:  # each point's DOP code against its step's DOP (see _segments_in_view)
            steps = np.repeat(np.arange(T), N)
            self.point_code_tn = robot.dop_codes(q_tn3.reshape(-1, 3), steps).reshape(T, N).astype(np.int64)


@_kernel
def _segment_kernel(
    q_tn3, c_k3, R_k33, P, bounds, surface_eps, scene_center, robot_on, shift_t3, unclipped_lo,
    unclipped_hi, dop_lo_td, dop_hi_td, point_code_tn,
    visible_nk, length_mtn, scene_origin, scene_direction, scene_tfar, scene_segment,
    robot_origin, robot_direction, robot_tfar, robot_segment, clipped_s, clipped_d, clipped_tfar,
):  # fmt: skip
    """The loop of :func:`_segments_in_view`: returns how many scene, robot and clipped rays it wrote."""
    T, N = q_tn3.shape[:2]
    K = c_k3.shape[0]
    fx, u_lo, u_hi, fy, v_lo, v_hi = bounds[0], bounds[1], bounds[2], bounds[3], bounds[4], bounds[5]
    n_scene = n_robot = n_clipped = 0
    for k in range(K):
        b, t = k // T, k % T
        nominal = b % P == 0
        c0, c1, c2 = c_k3[k, 0], c_k3[k, 1], c_k3[k, 2]
        s0 = np.float32(c0 - scene_center[0])
        s1 = np.float32(c1 - scene_center[1])
        s2 = np.float32(c2 - scene_center[2])
        far = False
        code = 0
        r0 = r1 = r2 = np.float32(0.0)
        if robot_on:
            r0 = np.float32(c0 + shift_t3[t, 0])
            r1 = np.float32(c1 + shift_t3[t, 1])
            r2 = np.float32(c2 + shift_t3[t, 2])
            far = (
                c0 < unclipped_lo[0] or c1 < unclipped_lo[1] or c2 < unclipped_lo[2]
                or c0 > unclipped_hi[0] or c1 > unclipped_hi[1] or c2 > unclipped_hi[2]
            )  # fmt: skip
            # DOP_DIRECTIONS is a compile-time constant here: its 0 / +-1 products fold away.
            for i in range(len(DOP_DIRECTIONS)):  # branch-free: the sides are hard to predict
                p = (DOP_DIRECTIONS[i, 0] * c0 + DOP_DIRECTIONS[i, 1] * c1) + DOP_DIRECTIONS[i, 2] * c2
                code |= (np.int64(p < dop_lo_td[t, i]) << i) | (np.int64(p > dop_hi_td[t, i]) << (13 + i))
        for n in range(N):
            d0, d1, d2 = q_tn3[t, n, 0] - c0, q_tn3[t, n, 1] - c1, q_tn3[t, n, 2] - c2
            length = np.sqrt((d0 * d0 + d1 * d1) + d2 * d2)
            if nominal:
                length_mtn[b // P, t, n] = length
            z = (R_k33[k, 0, 2] * d0 + R_k33[k, 1, 2] * d1) + R_k33[k, 2, 2] * d2
            visible = False
            if z > 0.0:
                inv_z = 1.0 / z
                u = (((R_k33[k, 0, 0] * d0 + R_k33[k, 1, 0] * d1) + R_k33[k, 2, 0] * d2) * fx) * inv_z
                if u >= u_lo and u < u_hi:
                    v = (((R_k33[k, 0, 1] * d0 + R_k33[k, 1, 1] * d1) + R_k33[k, 2, 1] * d2) * fy) * inv_z
                    visible = v >= v_lo and v < v_hi
            visible_nk[n, k] = visible
            tfar = 1.0 - surface_eps / length
            if not (visible and tfar > 0.0):
                continue  # out of view, or too short to be blocked
            s = n * K + k
            e0, e1, e2, f = np.float32(d0), np.float32(d1), np.float32(d2), np.float32(tfar)
            scene_origin[n_scene, 0], scene_origin[n_scene, 1], scene_origin[n_scene, 2] = s0, s1, s2
            scene_direction[n_scene, 0], scene_direction[n_scene, 1], scene_direction[n_scene, 2] = e0, e1, e2
            scene_tfar[n_scene], scene_segment[n_scene] = f, s
            n_scene += 1
            if not robot_on:
                continue
            if far:
                clipped_s[n_clipped] = s
                clipped_d[n_clipped, 0], clipped_d[n_clipped, 1], clipped_d[n_clipped, 2] = d0, d1, d2
                clipped_tfar[n_clipped] = tfar
                n_clipped += 1
            elif point_code_tn[t, n] & code == 0:  # the ends do not lie beyond one DOP face plane
                robot_origin[n_robot, 0], robot_origin[n_robot, 1], robot_origin[n_robot, 2] = r0, r1, r2
                robot_direction[n_robot, 0], robot_direction[n_robot, 1] = e0, e1
                robot_direction[n_robot, 2] = e2
                robot_tfar[n_robot], robot_segment[n_robot] = f, s
                n_robot += 1
    return n_scene, n_robot, n_clipped


@_kernel
def _clear_blocked_kernel(visible_s, blocked_r, segment_r):
    """Clear the visibility of the segments whose ray a query found blocked."""
    for r in range(blocked_r.shape[0]):
        if blocked_r[r]:
            visible_s[segment_r[r]] = False


@_kernel
def _keep_visible_kernel(visible_s, origin, direction, tfar, segment, n):
    """Drop the rays whose segment is no longer visible, in place; returns how many are kept."""
    kept = 0
    for r in range(n):
        if visible_s[segment[r]]:
            for j in range(3):
                origin[kept, j] = origin[r, j]
                direction[kept, j] = direction[r, j]
            tfar[kept], segment[kept] = tfar[r], segment[r]
            kept += 1
    return kept


@_kernel
def _count_kernel(visible_nk, T, counts_b):
    """The number of visible segments of each trajectory ``b`` (its ``N x T`` segments)."""
    N, K = visible_nk.shape
    for b in range(K // T):
        count = 0
        for n in range(N):
            for t in range(b * T, (b + 1) * T):
                count += visible_nk[n, t]
        counts_b[b] = count


# Stand-ins for the kernel's robot and scene arguments when there is no robot or scene.
_NO_ROBOT = (
    np.zeros((1, 1), np.int64),
    np.zeros((1, 3)),
    np.zeros(3),
    np.zeros(3),
    np.zeros((1, len(DOP_DIRECTIONS))),
    np.zeros((1, len(DOP_DIRECTIONS))),
)
_ORIGIN = np.zeros(3)


def _segments_in_view(
    w: _SegmentLayout,
    q_tn3: np.ndarray,
    c_k3: np.ndarray,
    R_k33: np.ndarray,
    P: int,
    image_bounds: np.ndarray,
    surface_eps: float,
    scene: MeshOcclusion | None,
    robot: StepwiseMeshOcclusion | None,
) -> None:
    """One pass over the segments ``q_{t,i} - c_k`` of camera poses ``c_k3``, ``R_k33`` (marker frame;
    trajectories in groups of ``P``, see :class:`_SegmentLayout`):

    - ``w.visible_nk``: f, :meth:`PinholeCamera.sees` on ``p = R^T (q - c)`` operation for operation
      (``p_l = (d_0 R_0l + d_1 R_1l) + d_2 R_2l``, ``u = (x fx) (1 / z)`` against the folded bounds
      of :func:`_image_bounds`), so that no point at the image border flips;
    - ``w.length_mtn``: ``|q - c|`` of the nominal poses (every ``P``-th trajectory), summed as
      ``np.linalg.norm`` sums it (R_close's distances);
    - ``w.scene``: the scene's rays (:meth:`MeshOcclusion.rays_blocked`'s, float32, far parameter
      ``1 - eps / |q - c|``) of the live segments: in view and longer than ``surface_eps``;
    - ``w.robot``: the robot's unclipped rays (:meth:`StepwiseMeshOcclusion.rays_blocked_unclipped`'s)
      of the live segments of cameras inside the unclipped box, unless both ends lie beyond the same
      face plane of the step's 26-DOP (:meth:`StepwiseMeshOcclusion.segments_miss_dop`: such a
      segment misses every triangle of the step; the points' codes are computed once per replan);
    - the live segments of the other cameras, for the clipped robot rays.
    """
    robot_on = robot is not None
    w.c_k3 = c_k3
    point_code_tn, shift_t3, lo, hi, dop_lo, dop_hi = (
        (
            w.point_code_tn,
            robot.shift_t3,
            robot.unclipped_lo,
            robot.unclipped_hi,
            robot.dop_lo_td,
            robot.dop_hi_td,
        )
        if robot_on
        else _NO_ROBOT
    )
    n_scene, n_robot, n_clipped = _segment_kernel(
        q_tn3, c_k3, R_k33, P, image_bounds, surface_eps,
        _ORIGIN if scene is None else scene.center, robot_on, shift_t3, lo, hi,
        dop_lo, dop_hi, point_code_tn, w.visible_nk, w.length_mtn,
        w.scene.origin_s3, w.scene.direction_s3, w.scene.tfar_s, w.scene.segment_s,
        w.robot.origin_s3, w.robot.direction_s3, w.robot.tfar_s, w.robot.segment_s,
        w.clipped_s, w.clipped_d_s3, w.clipped_tfar_s,
    )  # fmt: skip
    w.scene.n, w.robot.n, w.n_clipped = n_scene, n_robot, n_clipped


def _clear_scene_blocked(w: _SegmentLayout, scene: MeshOcclusion) -> int:
    """Clear ``w.visible_nk`` where the scene blocks the segment (Embree on ``w.scene``); returns how
    many rays were traced."""
    origin, direction, tfar, segment = w.scene.arrays()
    if len(tfar):
        blocked = occluded_query(scene.scene, origin, direction, tfar, scene.num_threads)
        _clear_blocked_kernel(w.visible_nk.reshape(-1), blocked, segment)
    return len(tfar)


def _clear_robot_blocked(w: _SegmentLayout, robot: StepwiseMeshOcclusion) -> int:
    """Clear ``w.visible_nk`` where the robot blocks a segment still visible after the scene's query
    (Embree on the unclipped rays ``w.robot``, :meth:`StepwiseMeshOcclusion.rays_blocked` on the
    clipped ones); returns how many were tested."""
    visible_s = w.visible_nk.reshape(-1)
    rays = w.robot
    rays.n = _keep_visible_kernel(
        visible_s, rays.origin_s3, rays.direction_s3, rays.tfar_s, rays.segment_s, rays.n
    )
    origin, direction, tfar, segment = rays.arrays()
    if len(tfar):
        _clear_blocked_kernel(
            visible_s, occluded_query(robot.scene, origin, direction, tfar, robot.num_threads), segment
        )
    n_clipped = 0
    if w.n_clipped:
        s_idx = w.clipped_s[: w.n_clipped]
        keep = visible_s[s_idx]
        s_idx = s_idx[keep]
        k_idx = s_idx % w.visible_nk.shape[1]
        blocked = robot.rays_blocked(
            w.c_k3[k_idx], w.clipped_d_s3[: w.n_clipped][keep], w.clipped_tfar_s[: w.n_clipped][keep],
            k_idx % w.num_steps,
        )  # fmt: skip
        visible_s[s_idx[blocked]] = False
        n_clipped = len(s_idx)
    return len(tfar) + n_clipped


def _count_per_pose(w: _SegmentLayout) -> np.ndarray:
    """The number of visible segments of each of the ``B`` trajectories: ``(B,)``."""
    _count_kernel(w.visible_nk, w.num_steps, w.counts_b)
    return w.counts_b


class VisibilityReward:
    """The total reward of Eq. (r_total) for batches of candidate camera trajectories.

    Call :meth:`prepare` once per replan (it builds the acceleration structures and everything that
    does not depend on the candidates), then call the object on as many candidate batches as the
    sampler needs. One object scores one batch at a time (it reuses its buffers).
    """

    def __init__(self, camera: PinholeCamera, config: RewardConfig | None = None):
        self.camera = camera
        self.config = config or RewardConfig()
        self._prepared = False
        self._scene, self._scene_key = None, None
        self.queried_rays = {"scene": 0, "robot": 0}  # rays Embree traced in the last call

    def prepare(
        self,
        query_points_tn3: np.ndarray,
        gripper_pose_t10: np.ndarray,
        robot_vertices_tv3: np.ndarray | None = None,
        robot_faces_f3: np.ndarray | None = None,
        scene_mesh: trimesh.Trimesh | None = None,
    ) -> None:
        """Fix the replan's query points ``(T, N, 3)``, gripper poses ``(T, 10)``, robot mesh posed at
        each step ``(T, V, 3)`` + ``(F, 3)`` and scene mesh (all in the marker frame).

        Builds one Embree BVH for all T robot poses and, unless this same unchanged mesh was given
        before, one for the scene.
        """
        q = np.asarray(query_points_tn3, dtype=np.float64)
        if q.ndim != 3 or q.shape[-1] != 3:
            raise ValueError(f"VisibilityReward.prepare: query_points_tn3 must be (T, N, 3), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("VisibilityReward.prepare: query_points_tn3 contain NaN or inf")
        T = q.shape[0]
        a = np.asarray(gripper_pose_t10, dtype=np.float64)
        if a.shape != (T, 10):
            raise ValueError(f"VisibilityReward.prepare: gripper_pose_t10 must be ({T}, 10), got {a.shape}")
        if (robot_vertices_tv3 is None) != (robot_faces_f3 is None):
            raise ValueError(
                "VisibilityReward.prepare: give both robot_vertices_tv3 and robot_faces_f3, or neither"
            )
        threads = self.config.num_threads
        self._robot = None
        if robot_vertices_tv3 is not None:
            rv = np.asarray(robot_vertices_tv3, dtype=np.float64)
            if rv.ndim != 3 or rv.shape[0] != T:
                raise ValueError(
                    f"VisibilityReward.prepare: robot_vertices_tv3 must be ({T}, V, 3), got {rv.shape}"
                )
            # Unclipped rays for the cameras near the query points (see _UNCLIPPED_REACH).
            near = (q.min(axis=(0, 1)) - _UNCLIPPED_REACH, q.max(axis=(0, 1)) + _UNCLIPPED_REACH)
            self._robot = StepwiseMeshOcclusion(rv, robot_faces_f3, threads, unclipped_box=near)
            if self._robot.scene is None:
                self._robot = None
        # The scene BVH is kept across replans while the mesh is unchanged (trimesh hashes its arrays).
        key = None if scene_mesh is None or len(scene_mesh.faces) == 0 else hash(scene_mesh)
        if key != self._scene_key:
            self._scene = (
                None if key is None else MeshOcclusion(scene_mesh.vertices, scene_mesh.faces, threads)
            )
            self._scene_key = key
        self.query_points_tn3 = q
        self.gripper_pos_t3 = a[:, :3]
        self._dpos, self._dR = perturbation_rotations(T, self.config)
        # The perturbations with the nominal pose first (dR = I, dpos = 0): compose_rotations' right
        # factors and the centre offsets (P, T, 3).
        self._dR_tp33 = perturbation_factors(self._dR)
        self._dpos_pt3 = perturbation_offsets(self._dpos)
        self._image_bounds = _image_bounds(self.camera, self.config.margin_px)
        self._layouts: dict[int, _SegmentLayout] = {}
        self._prepared = True

    @property
    def horizon(self) -> int:
        self._check_prepared()
        return self.query_points_tn3.shape[0]

    def _check_prepared(self):
        if not self._prepared:
            raise RuntimeError(
                "VisibilityReward: call prepare(...) once per replan before scoring candidates"
            )

    def _layout(self, B: int, P: int) -> _SegmentLayout:
        """The segment layout for ``B`` poses per step in groups of ``P`` (built on first use, kept
        for the replan)."""
        if (B, P) not in self._layouts:
            self._layouts[B, P] = _SegmentLayout(self.query_points_tn3, B, P, self._robot)
        return self._layouts[B, P]

    def visibility(self, T_marker_cam_bt44: np.ndarray) -> np.ndarray:
        """r^vis_{t,i} = s_{t,i} f_{t,i} for camera poses ``(*B, T, 4, 4)``: ``(*B, T, N)`` bool."""
        self._check_prepared()
        T_all = np.asarray(T_marker_cam_bt44, dtype=np.float64)
        T, N = self.query_points_tn3.shape[:2]
        if T_all.shape[-3:] != (T, 4, 4):
            raise ValueError(f"VisibilityReward: camera poses must be (..., {T}, 4, 4), got {T_all.shape}")
        T_k44 = np.ascontiguousarray(T_all.reshape(-1, 4, 4))
        w = self._segment_pass(
            np.ascontiguousarray(T_k44[:, :3, 3]), np.ascontiguousarray(T_k44[:, :3, :3]), 1
        )
        self._run_queries(w)
        return w.visible_nk.reshape(N, -1, T).transpose(1, 2, 0).reshape(*T_all.shape[:-3], T, N)

    def _segment_pass(self, c_k3: np.ndarray, R_k33: np.ndarray, P: int) -> _SegmentLayout:
        """:func:`_segments_in_view` for the ``N x K`` segments of ``K = B * T`` camera poses
        (``k = b * T + t``; centres ``(K, 3)``, rotations ``(K, 3, 3)``; trajectories in groups of
        ``P``). Returns the layout (its buffers are overwritten by the next call) with the queries'
        rays pending."""
        w = self._layout(len(c_k3) // self.query_points_tn3.shape[0], P)
        _segments_in_view(
            w, self.query_points_tn3, c_k3, R_k33, P, self._image_bounds, self.config.surface_eps,
            self._scene, self._robot,
        )  # fmt: skip
        return w

    def _run_queries(self, w: _SegmentLayout) -> None:
        """The Embree queries of :meth:`_segment_pass`: clear ``w.visible_nk`` where the scene, then
        the robot (for the segments still visible), blocks the segment. Records the number of rays
        each query traced in ``self.queried_rays`` (the other segments need no query)."""
        n_scene = 0 if self._scene is None else _clear_scene_blocked(w, self._scene)
        n_robot = 0 if self._robot is None else _clear_robot_blocked(w, self._robot)
        self.queried_rays = {"scene": n_scene, "robot": n_robot}

    def __call__(self, camera_pose_mt9: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Total reward ``(M,)`` and its terms ``{"vis", "close", "margin", "safe"}`` (each ``(M,)``)."""
        self._check_prepared()
        v = np.ascontiguousarray(camera_pose_mt9, dtype=np.float64)
        T, N = self.query_points_tn3.shape[:2]
        if v.ndim != 3 or v.shape[1:] != (T, 9):
            raise ValueError(f"VisibilityReward: camera_pose_mt9 must be (M, {T}, 9), got {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError("VisibilityReward: camera_pose_mt9 contains NaN or inf")
        cfg = self.config
        M, P = len(v), 1 + cfg.n_perturb
        # The nominal poses and their J perturbations (as perturb_poses), k = (m * P + p) * T + t:
        # R_all = R dR, c_all = c + dpos, with dR = I and dpos = 0 at p = 0 (exact).
        R_k33 = compose_rotations(_rotations_tm33(v), self._dR_tp33).reshape(-1, 3, 3)
        c_k3 = perturbed_centres(v[..., :3], self._dpos_pt3).reshape(-1, 3)
        w = self._segment_pass(c_k3, R_k33, P)
        # R_close from the nominal segments' lengths |q - c| (the numbers r_close computes), (M, T, N);
        # its mean as np.mean computes it (the sum, then / T N).
        d_mtn = w.length_mtn
        if cfg.close_mode == "peak":
            d_mtn = np.abs(d_mtn - cfg.close_peak)
        close = np.add.reduce(np.exp(-d_mtn), axis=(-2, -1)) / (T * N)
        safe = r_safe(v[..., :3], self.gripper_pos_t3, cfg.sigma_safe)
        self._run_queries(w)
        # R_vis of every pose: the count of visible segments over T N, exactly r_vis's mean of 0 / 1.
        vis = _count_per_pose(w).reshape(M, P) / (T * N)  # (M, 1 + J)
        margin = r_margin(vis[:, 1:], cfg.lambda_var) if cfg.n_perturb else np.zeros(M)
        # R_vis + lambda_c R_close + lambda_m R_marg + lambda_s R_safe, summed left to right.
        total = vis[:, 0] + cfg.lambda_close * close
        total += cfg.lambda_margin * margin
        total += cfg.lambda_safe * safe
        terms = {"vis": vis[:, 0], "close": close, "margin": margin, "safe": safe}
        return total, terms
