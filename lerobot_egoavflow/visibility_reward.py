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

from lerobot_egoavflow.geometry import PinholeCamera, make_transform, rot6d_to_matrix, rotvec_to_matrix
from lerobot_egoavflow.raycasting import MeshOcclusion, StepwiseMeshOcclusion, segment_far_parameter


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


class VisibilityReward:
    """The total reward of Eq. (r_total) for batches of candidate camera trajectories.

    Call :meth:`prepare` once per replan (it builds the acceleration structures), then call the
    object on as many candidate batches as the sampler needs.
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

    def visibility(self, T_marker_cam_bt44: np.ndarray) -> np.ndarray:
        """r^vis_{t,i} = s_{t,i} f_{t,i} for camera poses ``(*B, T, 4, 4)``: ``(*B, T, N)`` bool."""
        self._check_prepared()
        T_all = np.asarray(T_marker_cam_bt44, dtype=np.float64)
        T = self.horizon
        if T_all.shape[-3:] != (T, 4, 4):
            raise ValueError(f"VisibilityReward: camera poses must be (..., {T}, 4, 4), got {T_all.shape}")
        vis = self._visibility(T_all[..., :3, 3].reshape(-1, T, 3), T_all[..., :3, :3].reshape(-1, T, 3, 3))
        return vis.reshape(*T_all.shape[:-3], T, -1)

    def _visibility(self, c_bt3: np.ndarray, R_bt33: np.ndarray) -> np.ndarray:
        """One pass over all segments: the field-of-view test, then the scene's and the robot's
        occlusion queries for the segments in view (the robot's skipping those the scene blocks)."""
        q = self.query_points_tn3
        T, N = q.shape[:2]
        d_btn3 = q[None] - c_bt3[:, :, None, :]  # segment vectors q - c
        visible = self.camera.sees(d_btn3 @ R_bt33, self.config.margin_px)  # rows of (R^T (q - c))^T
        if self._scene is None and self._robot is None:
            return visible
        visible = visible.reshape(-1)
        idx = np.flatnonzero(visible)
        bt = idx // N
        d = np.take(d_btn3.reshape(-1, 3), idx, axis=0)  # np.take: much faster than fancy indexing
        c = np.take(c_bt3.reshape(-1, 3), bt, axis=0)
        tfar = segment_far_parameter(np.sqrt(np.einsum("ij,ij->i", d, d)), self.config.surface_eps)
        blocked = np.zeros(len(idx), dtype=bool)
        if self._scene is not None:
            blocked = self._scene.rays_blocked(c, d, tfar)
        if self._robot is not None:
            blocked |= self._robot.rays_blocked(c, d, tfar, bt % T, skip_n=blocked)
        visible[idx[blocked]] = False
        return visible.reshape(-1, T, N)

    def __call__(self, camera_pose_mt9: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Total reward ``(M,)`` and its terms ``{"vis", "close", "margin", "safe"}`` (each ``(M,)``)."""
        self._check_prepared()
        v = np.asarray(camera_pose_mt9, dtype=np.float64)
        T = self.horizon
        if v.ndim != 3 or v.shape[1:] != (T, 9):
            raise ValueError(f"VisibilityReward: camera_pose_mt9 must be (M, {T}, 9), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("VisibilityReward: camera_pose_mt9 contains NaN or inf")
        cfg = self.config
        M = len(v)
        # The nominal poses and their J perturbations, (M, 1 + J, T, ...), scored in one pass.
        R_all, c_all = perturb_poses(rot6d_to_matrix(v[..., 3:9]), v[..., :3], self._dpos, self._dR)
        visible = self._visibility(c_all.reshape(-1, T, 3), R_all.reshape(-1, T, 3, 3))
        vis = r_vis(visible.reshape(M, 1 + cfg.n_perturb, T, -1))  # (M, 1 + J)
        terms = {
            "vis": vis[:, 0],
            "close": r_close(v[..., :3], self.query_points_tn3, cfg.close_mode, cfg.close_peak),
            "margin": r_margin(vis[:, 1:], cfg.lambda_var) if cfg.n_perturb else np.zeros(len(v)),
            "safe": r_safe(v[..., :3], self.gripper_pos_t3, cfg.sigma_safe),
        }
        total = (
            terms["vis"]
            + cfg.lambda_close * terms["close"]
            + cfg.lambda_margin * terms["margin"]
            + cfg.lambda_safe * terms["safe"]
        )
        return total, terms
