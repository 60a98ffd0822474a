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

from dataclasses import dataclass
from typing import Literal

import numpy as np
import trimesh

from lerobot_egoavflow.geometry import PinholeCamera, make_transform, rotvec_to_matrix
from lerobot_egoavflow.raycasting import (
    MeshOcclusion,
    StepwiseMeshOcclusion,
    dop_codes,
    occluded_query,
)


@dataclass
class RewardConfig:
    lambda_close: float = 0.5  # weight lambda_c of R_close (public code: 0.5)
    lambda_margin: float = 0.1  # weight lambda_m of R_marg (public code: 0.1)
    lambda_safe: float = 1.0  # weight lambda_s of R_safe (R_safe lies in [-1, 0])
    close_mode: Literal["paper", "peak"] = "paper"  # "paper": exp(-d); "peak": exp(-|d - close_peak|)
    close_peak: float = 0.3  # preferred camera-to-point distance of the "peak" mode, metres
    n_perturb: int = 5  # J, perturbed viewpoints per camera pose for R_marg (0 disables R_marg)
    sigma_pos: float = 0.02  # std of the position perturbation, metres, per axis
    sigma_rot: float = 0.05  # std of the rotation perturbation, radians, per rotation-vector axis
    lambda_var: float = 0.1  # lambda_var, weight of the variance in R_marg
    sigma_safe: float = 0.1  # length scale of R_safe, metres
    margin_px: float = 3.0  # a point must project at least this far inside the image border, pixels
    surface_eps: float = 0.01  # metres cut off the segment's far end: a point's own surface never hides it
    seed: int = 0  # seed of the R_marg perturbations (drawn once per replan: the reward is deterministic)
    num_threads: int = 1  # threads for the Embree queries (embreex releases the GIL)

    def __post_init__(self):
        if self.close_mode not in ("paper", "peak"):
            raise ValueError(f"RewardConfig.close_mode must be 'paper' or 'peak', got {self.close_mode!r}")
        for name in ("sigma_pos", "sigma_rot", "lambda_var", "margin_px", "surface_eps", "close_peak"):
            if getattr(self, name) < 0:
                raise ValueError(f"RewardConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.sigma_safe <= 0:
            raise ValueError(f"RewardConfig.sigma_safe must be > 0, got {self.sigma_safe}")
        if self.n_perturb < 0 or self.num_threads < 1:
            raise ValueError(
                "RewardConfig.n_perturb must be >= 0 and num_threads >= 1, "
                f"got {self.n_perturb}, {self.num_threads}"
            )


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
    """The right factors of :func:`compose_rotations`, nominal first: ``(T, 3, 3 (1 + J))`` with
    ``[t, i, 3 p + l] = dR_p[t][i, l]``, ``dR_0 = I`` and ``dR_p = dR_tj33[:, p - 1]``."""
    T = dR_tj33.shape[0]
    dR_tp33 = np.concatenate([np.broadcast_to(np.eye(3), (T, 1, 3, 3)), dR_tj33], axis=1)
    return np.ascontiguousarray(dR_tp33.transpose(0, 2, 1, 3).reshape(T, 3, -1))


def compose_rotations(R_tm33: np.ndarray, dR_t3p3: np.ndarray) -> np.ndarray:
    """``R_m dR_p`` for every candidate ``m`` and perturbation ``p`` at every step: ``(T, M, 3, P, 3)``.

    One BLAS product ``(3M, 3) @ (3, 3P)`` per step instead of ``M P`` 3x3 products (ten times
    faster). Every composition in this module goes through here, so the reward's perturbed poses and
    :func:`perturb_poses`' agree bit for bit.
    """
    T, M = R_tm33.shape[:2]
    out = np.matmul(np.ascontiguousarray(R_tm33).reshape(T, 3 * M, 3), dR_t3p3)
    return out.reshape(T, M, 3, -1, 3)


def perturb_poses(
    R_mt33: np.ndarray, c_mt3: np.ndarray, dpos_tj3: np.ndarray, dR_tj33: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rotations ``(M, T, 3, 3)`` and centres ``(M, T, 3)`` to ``(M, 1 + J, T, ...)``: index 0 the
    poses themselves, 1..J the perturbed ones (``R dR``, ``c + dpos``)."""
    R_tmp33 = compose_rotations(np.swapaxes(R_mt33, 0, 1), perturbation_factors(dR_tj33))
    R_all = R_tmp33.transpose(1, 3, 0, 2, 4)
    c_all = np.concatenate([c_mt3[:, None], c_mt3[:, None] + np.swapaxes(dpos_tj3, 0, 1)[None]], axis=1)
    return R_all, c_all


def perturb_camera_poses(
    T_marker_cam_mt44: np.ndarray, dpos_tj3: np.ndarray, dR_tj33: np.ndarray
) -> np.ndarray:
    """:func:`perturb_poses` on transforms: ``(M, T, 4, 4)`` to ``(M, 1 + J, T, 4, 4)``."""
    R_all, c_all = perturb_poses(
        T_marker_cam_mt44[..., :3, :3], T_marker_cam_mt44[..., :3, 3], dpos_tj3, dR_tj33
    )
    return make_transform(R_all, c_all)


# --- the per-replan reward --------------------------------------------------------------------------


# The 9-D pose's rotation components a (3:6) and b (6:9), each twice: rows x0 x1 x2 x0 x1 x2 make the
# cross product (x cross b)_j = x_{j+1} b_{j+2} - x_{j+2} b_{j+1} three operations on shifted views.
_A2_B2_ROWS = np.array([3, 4, 5, 3, 4, 5, 6, 7, 8, 6, 7, 8])


def _rotations_tm33(camera_pose_mt9: np.ndarray) -> np.ndarray:
    """:func:`rot6d_to_matrix` of the poses ``(M, T, 9)`` as ``(T, M, 3, 3)``, bit-identical to it.

    Gram-Schmidt on component-major ``(3, T, M)`` arrays: about 20 numpy operations for all poses
    rather than ``np.cross``'s and ``np.linalg.norm``'s overhead (norms summed in their order).
    """
    ab = camera_pose_mt9.transpose(2, 1, 0).take(_A2_B2_ROWS, axis=0)  # (12, T, M)
    a2, b2 = ab[:6], ab[6:]
    R_tm33 = np.empty((*ab.shape[1:], 3, 3))
    x, y, z = (R_tm33[..., l].transpose(2, 0, 1) for l in range(3))  # the columns, (3, T, M) views
    sq = np.square(a2[:3])
    n = np.add(sq[0], sq[1])
    n += sq[2]
    np.maximum(np.sqrt(n, out=n), 1e-9, out=n)
    x2 = np.divide(a2, n, out=a2)
    np.multiply(x2[1:4], b2[2:5], out=z)
    z -= np.multiply(x2[2:5], b2[1:4], out=sq)
    np.square(z, out=sq)
    np.add(sq[0], sq[1], out=n)
    n += sq[2]
    np.maximum(np.sqrt(n, out=n), 1e-9, out=n)
    z /= n
    z2 = np.concatenate([z, z])
    np.multiply(z2[1:4], x2[2:5], out=y)
    y -= np.multiply(z2[2:5], x2[1:4], out=sq)
    x[...] = x2[:3]
    return R_tm33


def _count_per_pose(visible_nk: np.ndarray, T: int) -> np.ndarray:
    """The number of visible segments of each of the ``B`` trajectories in ``(N, B * T)``: ``(B,)``."""
    per_camera_k = np.add.reduce(
        visible_nk.view(np.uint8), axis=0, dtype=np.uint16 if len(visible_nk) < 2**16 else np.intp
    )
    return np.add.reduce(per_camera_k.reshape(-1, T), axis=-1, dtype=np.intp)


# Cameras at most this far (metres, along each axis) outside the box of the query points and the
# robot's step boxes trace the robot's rays unclipped (StepwiseMeshOcclusion.rays_blocked_unclipped:
# no slab test); the others clipped. A larger reach spaces the robot's BVH copies wider, which
# costs float32 resolution: at 0.5 m the copies stay within the same float32 binade as clipped ones.
_UNCLIPPED_REACH = 0.5

# A query gathers its rays when fewer than this fraction of the segments are live (_query_rays).
_GATHER_BELOW = 0.75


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


def _image_bounds(camera: PinholeCamera, margin_px: float) -> tuple[tuple[float, float, float], ...]:
    """Per image axis ``(focal, lo, hi)``: with ``a = (x focal) (1 / z)``, the pixel ``u = a + c``
    satisfies ``margin <= u < size - margin`` exactly when ``lo <= a < hi`` (:func:`_addition_threshold`)."""
    return tuple(
        (focal, _addition_threshold(centre, margin_px), _addition_threshold(centre, size - margin_px))
        for focal, centre, size in (
            (camera.fx, camera.cx, camera.width),
            (camera.fy, camera.cy, camera.height),
        )
    )


class _SegmentLayout:
    """Per-replan arrays for ``K = B * T`` camera poses (B per step), stored component-major.

    Segment quantities are ``(3, N, K)`` or ``(N, K)`` with the camera index ``k = b * T + t``
    innermost: per-camera quantities ``(3, K)`` broadcast along the outer axes, so every numpy
    operation runs on long contiguous rows (numpy's short inner loops over 3 components or N points
    are what made the straightforward layout slow). The pass writes into buffers allocated here once
    per replan rather than into fresh temporaries, and rays go to Embree in this order as views of
    them (measured: the order of the rays does not change Embree's time here). Temporaries are one
    component, ``(N, K)``, wide: the pass is bound by memory traffic, and the smaller footprint beat
    ``(3, N, K)`` temporaries by 30-60 us a call at M = 10, J = 5 (fewer, larger operations).
    """

    def __init__(self, q_tn3: np.ndarray, B: int, robot: StepwiseMeshOcclusion | None):
        T, N = q_tn3.shape[:2]
        K = B * T
        self.num_steps = T
        self.q_3nk = np.ascontiguousarray(np.tile(q_tn3.transpose(2, 1, 0), (1, 1, B)))
        self.d_3nk = np.empty((3, N, K))
        self.length_nk, self.tfar_nk = np.empty((N, K)), np.empty((N, K))
        self.scratch_3nk = np.empty((3, N, K))  # three (N, K) temporaries
        self.d32_3nk, self.origin32_3nk = np.empty((3, N, K), np.float32), np.empty((3, N, K), np.float32)
        self.tfar32_nk = np.empty((N, K), np.float32)
        self.visible_nk, self.live_nk = np.empty((N, K), dtype=bool), np.empty((N, K), dtype=bool)
        self.checks_5nk = np.empty((5, N, K), dtype=bool)
        if robot is not None:
            # Each camera's shift into its step's BVH cell.
            self.shift_3k = np.ascontiguousarray(np.tile(robot.shift_t3.T, (1, B)))
            # Each camera's step DOP and each point's DOP code (see _robot_rays).
            self.dop_lo_dk, self.dop_hi_dk = (
                np.tile(x.T, (1, B)) for x in (robot.dop_lo_td, robot.dop_hi_td)
            )
            steps_nt = np.broadcast_to(np.arange(T), (N, T))
            point_code_nt = robot.dop_codes(q_tn3.transpose(1, 0, 2).reshape(-1, 3), steps_nt.reshape(-1))
            self.point_code_nk = np.tile(point_code_nt.reshape(N, T), (1, B))
            self.camera_sides_2dk = np.empty((2 * len(self.dop_lo_dk), K))
            self.shared_code_nk = np.empty((N, K), dtype=np.uint32)
            self.robot_live_nk = np.empty((N, K), dtype=bool)


def _camera_coordinate(
    R_33k: np.ndarray, d_3nk: np.ndarray, l: int, out_nk: np.ndarray, tmp_nk: np.ndarray
) -> np.ndarray:
    """Component ``l`` of ``p = R^T (q - c)``: ``(d_0 R_0l + d_1 R_1l) + d_2 R_2l``, ``(N, K)``."""
    np.multiply(R_33k[0, l], d_3nk[0], out=out_nk)
    out_nk += np.multiply(R_33k[1, l], d_3nk[1], out=tmp_nk)
    out_nk += np.multiply(R_33k[2, l], d_3nk[2], out=tmp_nk)
    return out_nk


def _segments_in_view(
    w: _SegmentLayout, c_3k: np.ndarray, R_33k: np.ndarray, image_bounds: tuple[tuple[float, ...], ...]
) -> np.ndarray:
    """f for every segment into ``w.visible_nk``, with the segment vectors ``q - c`` in ``w.d_3nk``.

    The arithmetic of :meth:`PinholeCamera.sees` on ``p = R^T (q - c)``, operation for operation
    (``u = x fx / z + cx`` as ``(x fx) (1 / z) + cx``), so that no point at the image border flips;
    the last addition is folded into the bounds (:func:`_image_bounds`).
    """
    d = np.subtract(w.q_3nk, c_3k[:, None], out=w.d_3nk)
    a, inv_z, tmp = w.scratch_3nk
    checks = w.checks_5nk  # z > 0, u >= m, v >= m, u < W - m, v < H - m
    z = _camera_coordinate(R_33k, d, 2, inv_z, tmp)
    np.greater(z, 0.0, out=checks[0])
    np.reciprocal(z, out=inv_z)  # read only where z > 0
    for l, (focal, lo, hi) in enumerate(image_bounds):
        _camera_coordinate(R_33k, d, l, a, tmp)
        a *= focal
        a *= inv_z
        np.greater_equal(a, lo, out=checks[1 + l])
        np.less(a, hi, out=checks[3 + l])
    return np.logical_and.reduce(checks, axis=0, out=w.visible_nk)


def _segment_lengths(w: _SegmentLayout, surface_eps: float) -> tuple[np.ndarray, np.ndarray]:
    """``|q - c|`` (summed in the order of ``np.linalg.norm``, for R_close) and the far parameter
    ``1 - eps / |q - c|`` of every segment (:func:`segment_far_parameter`), into the layout."""
    tmp = w.scratch_3nk[0]
    length = np.square(w.d_3nk[0], out=w.length_nk)
    length += np.square(w.d_3nk[1], out=tmp)
    length += np.square(w.d_3nk[2], out=tmp)
    np.sqrt(length, out=length)
    tfar = np.divide(surface_eps, length, out=w.tfar_nk)
    np.subtract(1.0, tfar, out=tfar)
    return length, tfar


def _ray_arrays(w: _SegmentLayout) -> int:
    """The float32 directions and far parameters of every segment (shared by the scene's and the
    robot's rays) into the layout; returns how many segments are live.

    Live (``w.live_nk``): in view and longer than ``surface_eps`` (the others are never blocked).
    """
    live = np.greater(w.tfar_nk, 0.0, out=w.live_nk)
    live &= w.visible_nk
    n_live = int(np.count_nonzero(live))
    if n_live:
        np.copyto(w.d32_3nk, w.d_3nk)
        np.copyto(w.tfar32_nk, w.tfar_nk)
    return n_live


def _query_rays(
    w: _SegmentLayout, origin32_3k: np.ndarray, live_nk: np.ndarray, n_live: int
) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray]:
    """One Embree query's float32 rays ``(origins (S, 3), directions (S, 3), tfar (S,))``, after the
    flat indices of their segments (None: all ``N K`` segments, in order).

    While at least :data:`_GATHER_BELOW` of the segments are live, the rays are views of the layout's
    buffers with the others dropped (``tfar = -1``: Embree skips them before any traversal, at about
    12 ns a ray, against 50-60 ns a traced one); otherwise the live rays are gathered (about 4 ns a
    ray). The origins come per camera, ``(3, K)``, and are broadcast or gathered.
    """
    if n_live >= _GATHER_BELOW * live_nk.size:
        if n_live < live_nk.size:
            np.copyto(w.tfar32_nk, -1.0, where=np.logical_not(live_nk, out=w.checks_5nk[0]))
        np.copyto(w.origin32_3nk, origin32_3k[:, None])
        return None, w.origin32_3nk.reshape(3, -1).T, w.d32_3nk.reshape(3, -1).T, w.tfar32_nk.reshape(-1)
    s_idx = np.flatnonzero(live_nk)
    k_idx = s_idx % live_nk.shape[1]
    return (
        s_idx,
        origin32_3k.take(k_idx, axis=1).T,
        w.d32_3nk.reshape(3, -1).take(s_idx, axis=1).T,
        w.tfar32_nk.reshape(-1).take(s_idx),
    )


def _clear_blocked(w: _SegmentLayout, rays: tuple, live_nk: np.ndarray, blocked: np.ndarray) -> None:
    """Clear ``w.visible_nk`` where the query on :func:`_query_rays`' ``rays`` found a hit."""
    s_idx = rays[0]
    if s_idx is None:
        blocked = blocked.reshape(live_nk.shape)
        blocked &= live_nk  # embreex reports the dropped rays as occluded
        np.greater(w.visible_nk, blocked, out=w.visible_nk)  # visible and not blocked
    else:
        w.visible_nk.reshape(-1)[s_idx[blocked]] = False


def _scene_rays(w: _SegmentLayout, scene: MeshOcclusion, c_3k: np.ndarray, n_live: int) -> tuple:
    """The scene's rays of the live segments (:meth:`MeshOcclusion.rays_blocked`'s), see
    :func:`_query_rays`. Origins per camera, then broadcast: a ufunc writing float64 results to
    float32 runs ~10x slower than this cast."""
    return _query_rays(w, (c_3k - scene.center[:, None]).astype(np.float32), w.live_nk, n_live)


def _robot_rays(
    w: _SegmentLayout, robot: StepwiseMeshOcclusion, c_3k: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None]:
    """The robot's unclipped rays (:meth:`StepwiseMeshOcclusion.rays_blocked_unclipped`): the
    segments to trace into ``w.robot_live_nk``; returns the rays' origins per camera ``(3, K)``
    float32, and the cameras outside the unclipped box ``(K,)`` (their segments take the clipped
    rays, :func:`_clear_robot_blocked_clipped`) or None when there are none.

    A live segment is traced unless both its ends lie beyond the same face plane of its step's DOP
    (:meth:`StepwiseMeshOcclusion.segments_miss_dop`): then it misses every triangle of the step.
    The points' codes are computed once per replan, so the test costs a few operations per camera
    and two per segment, and it spares Embree about half of the rays that reach the robot's box.
    """
    camera_code_k = dop_codes(c_3k, w.dop_lo_dk, w.dop_hi_dk, out_2dn=w.camera_sides_2dk)
    shared = np.bitwise_and(w.point_code_nk, camera_code_k, out=w.shared_code_nk)
    culled = np.not_equal(shared, 0, out=w.robot_live_nk)
    traced = np.greater(w.live_nk, culled, out=culled)  # live and not culled
    far_k = None
    lo, hi = robot.unclipped_lo, robot.unclipped_hi
    if not (np.all(c_3k.min(axis=1) >= lo) and np.all(c_3k.max(axis=1) <= hi)):
        far_k = ((c_3k < lo[:, None]) | (c_3k > hi[:, None])).any(axis=0)
        traced &= ~far_k
    return (c_3k + w.shift_3k).astype(np.float32), far_k


def _clear_scene_blocked(w: _SegmentLayout, scene: MeshOcclusion, rays: tuple) -> None:
    """Clear ``w.visible_nk`` where the scene blocks the segment (Embree on :func:`_scene_rays`)."""
    _clear_blocked(w, rays, w.live_nk, occluded_query(scene.scene, *rays[1:], scene.num_threads))


def _clear_robot_blocked(w: _SegmentLayout, robot: StepwiseMeshOcclusion, origin32_3k: np.ndarray) -> int:
    """Clear ``w.visible_nk`` where the robot blocks a segment of :func:`_robot_rays` still visible
    after the scene's query (Embree on their rays); returns how many were traced."""
    live = np.logical_and(w.robot_live_nk, w.visible_nk, out=w.robot_live_nk)
    n_live = int(np.count_nonzero(live))
    if n_live:
        rays = _query_rays(w, origin32_3k, live, n_live)
        _clear_blocked(w, rays, live, occluded_query(robot.scene, *rays[1:], robot.num_threads))
    return n_live


def _clear_robot_blocked_clipped(
    w: _SegmentLayout, robot: StepwiseMeshOcclusion, c_3k: np.ndarray, far_k: np.ndarray
) -> int:
    """Clear ``w.visible_nk`` where the robot blocks a visible segment of a camera in ``far_k``, by
    :meth:`StepwiseMeshOcclusion.rays_blocked` (clipped rays); returns how many segments were tested."""
    s_idx = np.flatnonzero(w.visible_nk & far_k)
    k_idx = s_idx % len(far_k)
    blocked = robot.rays_blocked(
        c_3k[:, k_idx].T,
        w.d_3nk.reshape(3, -1)[:, s_idx].T,
        w.tfar_nk.reshape(-1)[s_idx],
        k_idx % w.num_steps,
    )
    w.visible_nk.reshape(-1)[s_idx[blocked]] = False
    return len(s_idx)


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
        # factors and the centre offsets component-major, (3, P, T).
        self._dR_t3p3 = perturbation_factors(self._dR)
        dpos_pt3 = np.concatenate([np.zeros((1, T, 3)), np.swapaxes(self._dpos, 0, 1)])
        self._dpos_3pt = np.ascontiguousarray(dpos_pt3.transpose(2, 0, 1))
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

    def _layout(self, B: int) -> _SegmentLayout:
        """The segment layout for ``B`` poses per step (built on first use, kept for the replan)."""
        if B not in self._layouts:
            self._layouts[B] = _SegmentLayout(self.query_points_tn3, B, self._robot)
        return self._layouts[B]

    def visibility(self, T_marker_cam_bt44: np.ndarray) -> np.ndarray:
        """r^vis_{t,i} = s_{t,i} f_{t,i} for camera poses ``(*B, T, 4, 4)``: ``(*B, T, N)`` bool."""
        self._check_prepared()
        T_all = np.asarray(T_marker_cam_bt44, dtype=np.float64)
        T, N = self.query_points_tn3.shape[:2]
        if T_all.shape[-3:] != (T, 4, 4):
            raise ValueError(f"VisibilityReward: camera poses must be (..., {T}, 4, 4), got {T_all.shape}")
        T_k44 = T_all.reshape(-1, 4, 4)
        c_3k = np.ascontiguousarray(T_k44[:, :3, 3].T)
        w, pending = self._segment_pass(c_3k, np.ascontiguousarray(T_k44[:, :3, :3].transpose(1, 2, 0)))
        self._run_queries(w, pending)
        return w.visible_nk.reshape(N, -1, T).transpose(1, 2, 0).reshape(*T_all.shape[:-3], T, N)

    def _segment_pass(self, c_3k: np.ndarray, R_33k: np.ndarray) -> tuple[_SegmentLayout, tuple]:
        """Every per-segment array of the ``N x K`` segments of ``K = B * T`` camera poses
        (``k = b * T + t``; centres ``(3, K)``, rotations ``(3, 3, K)``): field of view into
        ``w.visible_nk``, lengths ``|q - c|`` into ``w.length_nk``, and the scene's and robot's rays.

        Returns the layout (its buffers are overwritten by the next call) and the pending queries for
        :meth:`_run_queries`.
        """
        w = self._layout(c_3k.shape[1] // self.query_points_tn3.shape[0])
        scene_rays = robot_rays = None
        with np.errstate(divide="ignore", invalid="ignore"):
            _segments_in_view(w, c_3k, R_33k, self._image_bounds)
            _segment_lengths(w, self.config.surface_eps)
            n_live = _ray_arrays(w)
            if n_live and self._robot is not None:
                robot_rays = _robot_rays(w, self._robot, c_3k)
            if n_live and self._scene is not None:
                scene_rays = _scene_rays(w, self._scene, c_3k, n_live)
        return w, (n_live, c_3k, scene_rays, robot_rays)

    def _run_queries(self, w: _SegmentLayout, pending: tuple) -> None:
        """The Embree queries of :meth:`_segment_pass`: clear ``w.visible_nk`` where the scene, then
        the robot (for the segments still visible), blocks the segment. Records the number of rays
        each query traced in ``self.queried_rays`` (the others are dropped unqueried)."""
        n_live, c_3k, scene_rays, robot_rays = pending
        n_robot = 0
        if scene_rays is not None:
            _clear_scene_blocked(w, self._scene, scene_rays)
        if robot_rays is not None:
            origin32_3k, far_k = robot_rays
            n_robot = _clear_robot_blocked(w, self._robot, origin32_3k)
            if far_k is not None:
                n_robot += _clear_robot_blocked_clipped(w, self._robot, c_3k, far_k)
        self.queried_rays = {"scene": 0 if scene_rays is None else n_live, "robot": n_robot}

    def __call__(self, camera_pose_mt9: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Total reward ``(M,)`` and its terms ``{"vis", "close", "margin", "safe"}`` (each ``(M,)``)."""
        self._check_prepared()
        v = np.asarray(camera_pose_mt9, dtype=np.float64)
        T, N = self.query_points_tn3.shape[:2]
        if v.ndim != 3 or v.shape[1:] != (T, 9):
            raise ValueError(f"VisibilityReward: camera_pose_mt9 must be (M, {T}, 9), got {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError("VisibilityReward: camera_pose_mt9 contains NaN or inf")
        cfg = self.config
        M, P = len(v), 1 + cfg.n_perturb
        # The nominal poses and their J perturbations (as perturb_poses), k = (m * P + p) * T + t:
        # R_all = R dR, c_all = c + dpos, with dR = I and dpos = 0 at p = 0 (exact).
        R_tmp33 = compose_rotations(_rotations_tm33(v), self._dR_t3p3)
        R_33k = R_tmp33.transpose(2, 4, 1, 3, 0).reshape(3, 3, -1)
        c_3k = (v[..., :3].transpose(2, 0, 1)[:, :, None] + self._dpos_3pt[:, None]).reshape(3, -1)
        w, pending = self._segment_pass(c_3k, R_33k)
        # The terms that do not depend on visibility, before the queries push numpy's code and data
        # out of the cache. R_close from the nominal segments' lengths |q - c| (the numbers r_close
        # computes), (M, T, N); its mean as np.mean computes it (the sum, then / T N).
        d_mtn = np.ascontiguousarray(w.length_nk.reshape(N, M, P, T)[:, :, 0].transpose(1, 2, 0))
        if cfg.close_mode == "peak":
            d_mtn = np.abs(d_mtn - cfg.close_peak)
        close = np.add.reduce(np.exp(-d_mtn), axis=(-2, -1)) / (T * N)
        safe = r_safe(v[..., :3], self.gripper_pos_t3, cfg.sigma_safe)
        weighted_close, weighted_safe = cfg.lambda_close * close, cfg.lambda_safe * safe
        self._run_queries(w, pending)
        # R_vis of every pose: the count of visible segments over T N, exactly r_vis's mean of 0 / 1.
        vis = _count_per_pose(w.visible_nk, T).reshape(M, P) / (T * N)  # (M, 1 + J)
        margin = r_margin(vis[:, 1:], cfg.lambda_var) if cfg.n_perturb else np.zeros(M)
        # R_vis + lambda_c R_close + lambda_m R_marg + lambda_s R_safe, summed left to right.
        total = vis[:, 0] + weighted_close
        total += cfg.lambda_margin * margin
        total += weighted_safe
        terms = {"vis": vis[:, 0], "close": close, "margin": margin, "safe": safe}
        return total, terms
