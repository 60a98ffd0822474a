"""Marker frame: ChArUco board poses and the per-episode SLAM-world-to-marker transform (paper III-A).

Each colour frame where OpenCV finds the board gives ``T_cam_marker`` (``solvePnP`` on the board's
chessboard corners, so the marker frame is OpenCV's ChArUco board frame). The SLAM trajectory gives
``T_world_cam`` in its own world frame, possibly at an unknown scale. One similarity per episode maps
one onto the other::

    T_marker_cam(t) = T_marker_world * S(s) * T_world_cam(t)     (S(s) scales translations by s)

It is fitted to all detections at once, so single bad detections (a flipped planar pose, a partial
board) are rejected as outliers, and the SLAM trajectory (smooth, every frame) carries the camera pose
through the frames where the board is hidden.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.se3 import invert_transform, make_transform, rotation_angle

from .raw_format import BoardSpec


@dataclass
class BoardDetection:
    T_cam_marker: np.ndarray  # (4, 4) board pose in the camera frame
    n_corners: int  # ChArUco corners used
    reprojection_px: float  # RMS reprojection error of those corners


class BoardDetector:
    """ChArUco board detection and pose (``cv2.aruco.CharucoDetector`` + ``solvePnP``)."""

    def __init__(
        self,
        board: BoardSpec,
        camera: PinholeCamera,
        min_corners: int = 4,  # fewer corners give no reliable pose
        max_reprojection_px: float = 2.0,  # poses that explain the corners worse are discarded
        # Adaptive-threshold windows (min, max, step) of the marker search: two passes (5 and 15 px)
        # find D435-sized boards as reliably as OpenCV's three (3, 13, 23) at two thirds of the cost.
        threshold_windows: tuple[int, int, int] = (5, 15, 10),
    ):
        self.spec = board
        self.board = board.to_cv2()
        self.camera = camera
        self.K = camera.K
        self.dist = np.zeros(5)
        # No camera matrix in CharucoParameters: corners are then interpolated by local homographies,
        # as accurate for an undistorted camera and cheaper than the pose-based interpolation.
        params = cv2.aruco.CharucoParameters()
        marker_params = cv2.aruco.DetectorParameters()
        (
            marker_params.adaptiveThreshWinSizeMin,
            marker_params.adaptiveThreshWinSizeMax,
            marker_params.adaptiveThreshWinSizeStep,
        ) = threshold_windows
        self.detector = cv2.aruco.CharucoDetector(self.board, params, marker_params)
        self.min_corners = min_corners
        self.max_reprojection_px = max_reprojection_px

    def detect(self, rgb_hw3: np.ndarray) -> BoardDetection | None:
        gray = cv2.cvtColor(np.ascontiguousarray(rgb_hw3), cv2.COLOR_RGB2GRAY)
        corners, ids, _, _ = self.detector.detectBoard(gray)
        if ids is None or len(ids) < self.min_corners:
            return None
        obj, img = self.board.matchImagePoints(corners, ids)
        obj = obj.reshape(-1, 3).astype(np.float64)
        img = img.reshape(-1, 2).astype(np.float64)
        if len(obj) < self.min_corners or _collinear(obj):
            return None
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, self.K, self.dist, flags=cv2.SOLVEPNP_IPPE)
        if n == 0:
            return None
        best = int(np.argmin(np.asarray(errs).reshape(-1)))
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, self.K, self.dist, rvecs[best].copy(), tvecs[best].copy())
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self.K, self.dist)
        err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
        if err > self.max_reprojection_px or tvec[2, 0] <= 0:
            return None
        return BoardDetection(make_transform(cv2.Rodrigues(rvec)[0], tvec.reshape(3)), len(obj), err)


def _collinear(points_k3: np.ndarray) -> bool:
    centred = points_k3[:, :2] - points_k3[:, :2].mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return len(s) < 2 or s[1] < 1e-6


@dataclass
class AlignmentConfig:
    scale: str = "auto"  # "auto": fit the SLAM scale when the camera moved enough, "estimate", "metric"
    min_baseline_m: float = 0.01  # RMS camera spread (marker frame) needed to fit a scale in "auto"
    consensus_deg: float = 5.0  # detections whose implied rotation disagrees more are outliers at first
    position_floor_m: float = 0.005  # the adaptive inlier threshold on position never goes below this
    position_ceiling_m: float = 0.03  # ... nor above this
    rotation_floor_deg: float = 1.0  # the adaptive inlier threshold on rotation never goes below this
    rotation_ceiling_deg: float = 5.0  # ... nor above this
    iterations: int = 10  # inlier re-selection rounds


@dataclass
class MarkerAlignment:
    """The fitted ``T_marker_world`` (rigid) and SLAM scale, with how well the detections agree."""

    T_marker_world: np.ndarray  # (4, 4) rigid, applied after scaling world translations by ``scale``
    scale: float  # metres per SLAM unit
    scale_estimated: bool  # False when the scale was taken as metric (1.0)
    inliers: np.ndarray  # (K,) bool over the detections passed in
    position_rms_m: float  # RMS camera-position disagreement of the inliers, metres
    rotation_rms_deg: float  # RMS camera-rotation disagreement of the inliers, degrees

    def apply(self, T_world_cam_t44: np.ndarray) -> np.ndarray:
        """SLAM poses to rigid ``T_marker_cam`` poses."""
        T = np.array(T_world_cam_t44, dtype=np.float64)
        T[..., :3, 3] *= self.scale
        return self.T_marker_world @ T


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _fit(
    a_k3: np.ndarray, Ra_k33: np.ndarray, b_k3: np.ndarray, Rb_k33: np.ndarray, fit_scale: bool, weight: float
) -> tuple[np.ndarray, float, np.ndarray]:
    """Least squares ``a ~ s R b + t`` and ``Ra ~ R Rb`` (an Umeyama fit with rotation terms).

    ``weight`` (m^2) trades the rotation residuals (Frobenius) against the position residuals. Alternates
    the closed-form rotation (SVD of the cross-covariance) and the closed-form scale. Written here
    because OpenCV's ``estimateAffine3D`` / Umeyama fit points only: the camera orientations are what
    pins the rotation when the head barely moves.
    """
    a_mean, b_mean = a_k3.mean(axis=0), b_k3.mean(axis=0)
    a_c, b_c = a_k3 - a_mean, b_k3 - b_mean
    cov = a_c.T @ b_c
    rot_sum = np.einsum("kij,klj->il", Ra_k33, Rb_k33)
    s = 1.0
    R = _project_so3(rot_sum)
    spread = float(np.sum(b_c**2))
    for _ in range(20):
        if fit_scale and spread > 0:
            s = max(float(np.sum(a_c * (b_c @ R.T))) / spread, 1e-9)
        R_new = _project_so3(s * cov + weight * rot_sum)
        converged = np.allclose(R_new, R, atol=1e-12)
        R = R_new
        if converged:
            break
    return R, s, a_mean - s * R @ b_mean


def align_world_to_marker(
    T_world_cam_k44: np.ndarray,
    T_cam_marker_k44: np.ndarray,
    config: AlignmentConfig | None = None,
) -> MarkerAlignment:
    """Fit ``T_marker_world`` and the SLAM scale to ``K`` frames that have both a SLAM pose and a detection.

    Outliers are rejected in two stages: a consensus on the rotation each detection implies (a flipped
    planar pose disagrees by far more than ``consensus_deg``), then iterated re-fits that keep the
    detections within an adaptive residual threshold (3 robust sigmas, clipped to the floor/ceiling).
    """
    cfg = config or AlignmentConfig()
    if cfg.scale not in ("auto", "estimate", "metric"):
        raise ValueError(f"scale must be 'auto', 'estimate' or 'metric', got {cfg.scale!r}")
    B = np.asarray(T_world_cam_k44, dtype=np.float64)
    A = invert_transform(np.asarray(T_cam_marker_k44, dtype=np.float64))  # detected T_marker_cam
    K = len(A)
    if K == 0 or len(B) != K:
        raise ValueError(f"need matching, non-empty pose lists, got {K} detections and {len(B)} SLAM poses")
    a, Ra, b, Rb = A[:, :3, 3], A[:, :3, :3], B[:, :3, 3], B[:, :3, :3]

    # Stage 1: the rotation every detection implies, R_marker_world = Ra Rb^T; keep the largest consensus.
    R_cand = Ra @ np.swapaxes(Rb, 1, 2)
    probe = np.linspace(0, K - 1, min(K, 200)).astype(int)
    agree = rotation_angle(R_cand[probe][:, None], R_cand[None, :]) < np.deg2rad(cfg.consensus_deg)
    inliers = agree[int(np.argmax(agree.sum(axis=1)))]

    fit_scale = cfg.scale == "estimate"
    weight = float(np.mean(np.sum(a**2, axis=1)))  # camera-board distance^2: rotation error x lever arm
    for _ in range(cfg.iterations):
        if cfg.scale == "auto":
            spread = np.sqrt(np.mean(np.sum((a[inliers] - a[inliers].mean(axis=0)) ** 2, axis=1)))
            fit_scale = bool(spread >= cfg.min_baseline_m and inliers.sum() >= 3)
        R, s, t = _fit(a[inliers], Ra[inliers], b[inliers], Rb[inliers], fit_scale, weight)
        pos_res = np.linalg.norm(a - (s * b @ R.T + t), axis=1)
        rot_res = np.rad2deg(rotation_angle(Ra, R @ Rb))
        pos_thr = np.clip(
            3 * 1.4826 * np.median(pos_res[inliers]), cfg.position_floor_m, cfg.position_ceiling_m
        )
        rot_thr = np.clip(
            3 * 1.4826 * np.median(rot_res[inliers]), cfg.rotation_floor_deg, cfg.rotation_ceiling_deg
        )
        new = (pos_res <= pos_thr) & (rot_res <= rot_thr)
        if not new.any() or np.array_equal(new, inliers):
            break
        inliers = new
    R, s, t = _fit(a[inliers], Ra[inliers], b[inliers], Rb[inliers], fit_scale, weight)
    pos_res = np.linalg.norm(a - (s * b @ R.T + t), axis=1)
    rot_res = np.rad2deg(rotation_angle(Ra, R @ Rb))
    return MarkerAlignment(
        T_marker_world=make_transform(R, t),
        scale=s,
        scale_estimated=fit_scale,
        inliers=inliers,
        position_rms_m=float(np.sqrt(np.mean(pos_res[inliers] ** 2))),
        rotation_rms_deg=float(np.sqrt(np.mean(rot_res[inliers] ** 2))),
    )
