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

    ``Var`` is the population variance (``ddof = 0``) over ``j``.
    """
    r = np.asarray(r_vis_perturbed_mj, dtype=np.float64)
    return r.min(axis=-1) * (1.0 - lambda_var * r.var(axis=-1))


def r_safe(camera_pos_mt3: np.ndarray, gripper_pos_t3: np.ndarray, sigma_safe: float = 0.1) -> np.ndarray:
    """R_safe = -1/T sum_t exp(-||c_t - a_t|| / sigma_safe), with ``a_t`` the end-effector position."""
    d = np.linalg.norm(np.asarray(camera_pos_mt3) - np.asarray(gripper_pos_t3), axis=-1)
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


def perturb_poses(
    R_mt33: np.ndarray, c_mt3: np.ndarray, dpos_tj3: np.ndarray, dR_tj33: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rotations ``(M, T, 3, 3)`` and centres ``(M, T, 3)`` to ``(M, 1 + J, T, ...)``: index 0 the
    poses themselves, 1..J the perturbed ones (``R dR``, ``c + dpos``)."""
    R_all = np.concatenate([R_mt33[:, None], R_mt33[:, None] @ np.swapaxes(dR_tj33, 0, 1)[None]], axis=1)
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


def _rot6d_to_matrix(r6_mt6: np.ndarray) -> np.ndarray:
    """:func:`rot6d_to_matrix` written out per component: bit-identical, without ``np.cross``'s and
    ``np.linalg.norm``'s per-call overhead (the reward decodes a few hundred poses per call)."""
    a0, a1, a2, b0, b1, b2 = (r6_mt6[..., k] for k in range(6))
    n = np.maximum(np.sqrt(a0 * a0 + a1 * a1 + a2 * a2), 1e-9)
    x0, x1, x2 = a0 / n, a1 / n, a2 / n
    z0, z1, z2 = x1 * b2 - x2 * b1, x2 * b0 - x0 * b2, x0 * b1 - x1 * b0
    n = np.maximum(np.sqrt(z0 * z0 + z1 * z1 + z2 * z2), 1e-9)
    z0, z1, z2 = z0 / n, z1 / n, z2 / n
    y0, y1, y2 = z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0
    return np.stack([x0, y0, z0, x1, y1, z1, x2, y2, z2], axis=-1).reshape(*r6_mt6.shape[:-1], 3, 3)


class _SegmentLayout:
    """Per-replan arrays for ``K = B * T`` camera poses (B per step), stored component-major.

    Segment quantities are ``(3, N, K)`` or ``(N, K)`` with the camera index ``k = b * T + t``
    innermost: per-camera quantities ``(3, K)`` broadcast along the outer axes, so every numpy
    operation runs on long contiguous rows (numpy's short inner loops over 3 components or N points
    are what made the straightforward layout slow). The pass writes into buffers allocated here once
    per replan rather than into fresh temporaries. Rays go to Embree in this order (measured: the
    order of the rays does not change Embree's time here).
    """

    def __init__(self, q_tn3: np.ndarray, B: int, robot: StepwiseMeshOcclusion | None):
        T, N = q_tn3.shape[:2]
        K = B * T
        self.q_3nk = np.ascontiguousarray(np.tile(q_tn3.transpose(2, 1, 0), (1, 1, B)))
        self.k_of_s = np.tile(np.arange(K), N)  # camera of each segment (flat index into (N, K))
        if robot is not None:  # each camera's step box and its shift into the robot BVH, (3, K)
            self.box_lo_3k = np.ascontiguousarray(np.tile(robot.box_lo_t3.T, (1, B)))
            self.box_hi_3k = np.ascontiguousarray(np.tile(robot.box_hi_t3.T, (1, B)))
            self.shift_3k = np.ascontiguousarray(np.tile(robot.shift_t3.T, (1, B)))
        self.d_3nk, self.p_3nk, self.a_3nk, self.b_3nk, self.e_3nk = (np.empty((3, N, K)) for _ in range(5))
        self.length_nk, self.tfar_nk, self.s0_nk, self.s1_nk, self.tmp_nk = (
            np.empty((N, K)) for _ in range(5)
        )
        self.visible_nk, self.mask_nk = np.empty((N, K), dtype=bool), np.empty((N, K), dtype=bool)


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
            self._robot = StepwiseMeshOcclusion(rv, robot_faces_f3, num_threads=threads)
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
        # The perturbations with the nominal pose first (dR = I, dpos = 0), component-major (3, [3,] P, T).
        dR_pt33 = np.concatenate([np.broadcast_to(np.eye(3), (1, T, 3, 3)), np.swapaxes(self._dR, 0, 1)])
        dpos_pt3 = np.concatenate([np.zeros((1, T, 3)), np.swapaxes(self._dpos, 0, 1)])
        self._dR_pt33 = np.ascontiguousarray(dR_pt33)
        self._dpos_3pt = np.ascontiguousarray(dpos_pt3.transpose(2, 0, 1))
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
        visible_nk, _ = self._visibility(
            np.ascontiguousarray(T_k44[:, :3, 3].T), np.ascontiguousarray(T_k44[:, :3, :3].transpose(1, 2, 0))
        )
        return visible_nk.reshape(N, -1, T).transpose(1, 2, 0).reshape(*T_all.shape[:-3], T, N)

    def _visibility(self, c_3k: np.ndarray, R_33k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All ``N x K`` segments of ``K = B * T`` camera poses (``k = b * T + t``; centres ``(3, K)``,
        rotations ``(3, 3, K)``) in one pass: ``(visible (N, K) bool, |q - c| (N, K))``.

        The field-of-view test, the segment parameters and the robot-box clip run on the whole
        layout at once; only the segments in view go to the scene's occlusion query, and only those
        in view, not blocked by the scene and crossing their step's robot box to the robot's. The
        returned arrays are the layout's buffers, overwritten by the next call.
        """
        K = c_3k.shape[1]
        cam = self.camera
        m = self.config.margin_px
        w = self._layout(K // self.query_points_tn3.shape[0])
        d, p, tmp = w.d_3nk, w.p_3nk, w.a_3nk
        np.subtract(w.q_3nk, c_3k[:, None], out=d)  # segment vectors q - c
        # Camera-frame coordinates p_l = sum_j d_j R_jl (rows of (R^T (q - c))^T), then PinholeCamera.sees.
        np.multiply(R_33k[0][:, None], d[0], out=p)
        p += np.multiply(R_33k[1][:, None], d[1], out=tmp)
        p += np.multiply(R_33k[2][:, None], d[2], out=tmp)
        x, y, z = p
        inv_z, visible, mask = w.tmp_nk, w.visible_nk, w.mask_nk
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(1.0, z, out=inv_z)  # read only where z > 0
            x *= cam.fx
            x *= inv_z
            x += cam.cx
            y *= cam.fy
            y *= inv_z
            y += cam.cy
            np.greater(z, 0.0, out=visible)
            visible &= np.greater_equal(x, m, out=mask)
            visible &= np.less(x, cam.width - m, out=mask)
            visible &= np.greater_equal(y, m, out=mask)
            visible &= np.less(y, cam.height - m, out=mask)
        dd = np.multiply(d, d, out=tmp)
        length = np.add(dd[0], dd[1], out=w.length_nk)  # the order np.linalg.norm sums in (r_close)
        length += dd[2]
        np.sqrt(length, out=length)
        if self._scene is not None or self._robot is not None:
            self._occlude(c_3k, w)
        return visible, length

    def _occlude(self, c_3k: np.ndarray, w: _SegmentLayout) -> None:
        """Clear ``w.visible_nk`` where the scene or the robot blocks the segment.

        Rays are handed to Embree as transposed views of the component-major arrays (embreex reads
        any strides), so no row-major copies are made.
        """
        visible = w.visible_nk
        flat = visible.reshape(-1)
        d_3s = w.d_3nk.reshape(3, -1)
        with np.errstate(divide="ignore"):  # segment_far_parameter, into the layout's buffer
            tfar_nk = np.divide(self.config.surface_eps, w.length_nk, out=w.tfar_nk)
        np.subtract(1.0, tfar_nk, out=tfar_nk)
        scene, robot = self._scene, self._robot
        if scene is not None:
            s_idx = np.flatnonzero(flat)
            if len(s_idx) == 0:
                return
            tfar = tfar_nk.reshape(-1).take(s_idx)
            origins_3k = (c_3k - scene.center[:, None]).astype(np.float32)
            blocked = occluded_query(
                scene.scene,
                origins_3k.take(w.k_of_s.take(s_idx), axis=1).T,
                d_3s.take(s_idx, axis=1).astype(np.float32).T,
                np.maximum(tfar, 0.0).astype(np.float32),
                scene.num_threads,
            )
            blocked &= tfar > 0
            flat[s_idx[blocked]] = False
        if robot is None:
            return
        # Slab test against each segment's step box: StepwiseMeshOcclusion.clip_to_step_boxes on the layout.
        inv, a, b, near = w.p_3nk, w.a_3nk, w.b_3nk, w.e_3nk
        s0, s1, tmp, crossing = w.s0_nk, w.s1_nk, w.tmp_nk, w.mask_nk
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(1.0, w.d_3nk, out=inv)
            np.multiply((w.box_hi_3k - c_3k)[:, None], inv, out=b)
            np.multiply((w.box_lo_3k - c_3k)[:, None], inv, out=a)
            np.minimum(a, b, out=near)
            far = np.maximum(a, b, out=b)
            np.maximum(np.maximum(near[0], near[1], out=s0), np.maximum(near[2], 0.0, out=tmp), out=s0)
            np.minimum(np.minimum(far[0], far[1], out=s1), np.minimum(far[2], tfar_nk, out=tmp), out=s1)
            np.greater_equal(s1, s0, out=crossing)
        crossing &= visible
        s_idx = np.flatnonzero(crossing)
        if len(s_idx) == 0:
            return
        k_idx = w.k_of_s.take(s_idx)
        d = d_3s.take(s_idx, axis=1)
        s0, s1 = s0.reshape(-1).take(s_idx), s1.reshape(-1).take(s_idx)
        start = c_3k.take(k_idx, axis=1)
        start += s0 * d
        start += w.shift_3k.take(k_idx, axis=1)
        blocked = occluded_query(
            robot.scene,
            start.astype(np.float32).T,
            d.astype(np.float32).T,
            (s1 - s0).astype(np.float32),
            robot.num_threads,
        )
        flat[s_idx[blocked]] = False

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
        R_all = np.matmul(_rot6d_to_matrix(v[..., 3:9])[:, None], self._dR_pt33)  # (M, P, T, 3, 3)
        R_33k = R_all.transpose(3, 4, 0, 1, 2).reshape(3, 3, -1)
        c_3k = (v[..., :3].transpose(2, 0, 1)[:, :, None] + self._dpos_3pt[:, None]).reshape(3, -1)
        visible_nk, length_nk = self._visibility(c_3k, R_33k)
        # R_vis of every pose: the count of visible segments over T N, exactly r_vis's mean of 0 / 1.
        vis = visible_nk.reshape(N, M, P, T).sum(axis=(0, 3)) / (T * N)  # (M, 1 + J)
        # R_close from the nominal segments' lengths |q - c| (the numbers r_close computes), (M, T, N).
        d_mtn = np.ascontiguousarray(length_nk.reshape(N, M, P, T)[:, :, 0].transpose(1, 2, 0))
        if cfg.close_mode == "peak":
            d_mtn = np.abs(d_mtn - cfg.close_peak)
        terms = {
            "vis": vis[:, 0],
            "close": np.exp(-d_mtn).mean(axis=(-2, -1)),
            "margin": r_margin(vis[:, 1:], cfg.lambda_var) if cfg.n_perturb else np.zeros(M),
            "safe": r_safe(v[..., :3], self.gripper_pos_t3, cfg.sigma_safe),
        }
        total = (
            terms["vis"]
            + cfg.lambda_close * terms["close"]
            + cfg.lambda_margin * terms["margin"]
            + cfg.lambda_safe * terms["safe"]
        )
        return total, terms
