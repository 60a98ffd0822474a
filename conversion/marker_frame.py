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

from lerobot_egoavflow.board import BoardSpec
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.se3 import invert_transform, make_transform, rotation_angle


@dataclass
class BoardDetection:
    T_cam_marker: np.ndarray  # (4, 4) board pose in the camera frame
    n_corners: int  # ChArUco corners used
    reprojection_px: float  # RMS reprojection error of those corners


def _detector_parameters(threshold_windows: tuple[int, int, int]) -> cv2.aruco.DetectorParameters:
    """ArUco detector parameters with the adaptive-threshold windows (min, max, step) in pixels."""
    params = cv2.aruco.DetectorParameters()
    (
        params.adaptiveThreshWinSizeMin,
        params.adaptiveThreshWinSizeMax,
        params.adaptiveThreshWinSizeStep,
    ) = threshold_windows
    return params


class BoardDetector:
    """ChArUco board detection and pose (``cv2.aruco.CharucoDetector`` + ``solvePnP``).

    Given ``near`` (the board pose of a neighbouring frame), :meth:`detect` first searches only the
    image region around where that pose puts the board (about a fifth of a 640x480 frame for a board
    at arm's length) and falls back to the whole frame unless the board is found well inside that
    region. The marker search is local (adaptive threshold, contours, corner refinement), so a board
    found well inside the region gives the same corners, hence the same pose, as the whole frame.
    """

    def __init__(
        self,
        board: BoardSpec,
        camera: PinholeCamera,
        min_corners: int = 4,  # fewer corners give no reliable pose
        max_reprojection_px: float = 2.0,  # poses that explain the corners worse are discarded
        # Adaptive-threshold windows (min, max, step) of the marker search: two passes (5 and 15 px)
        # find D435-sized boards as reliably as OpenCV's three (3, 13, 23) at two thirds of the cost.
        threshold_windows: tuple[int, int, int] = (5, 15, 10),
        # Search region around the board's outline under ``near``: this share of the outline's size
        # plus ``near_min_margin_px`` on every side (what the board may move between the two frames).
        near_margin: float = 0.3,
        near_min_margin_px: int = 24,
    ):
        self.spec = board
        self.board = board.to_cv2()
        self.camera = camera
        self.K = camera.K
        self.dist = np.zeros(5)
        self.near_margin = near_margin
        self.near_min_margin_px = near_min_margin_px
        w, h = board.size_m
        self._outline = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], dtype=np.float64)
        # No camera matrix in CharucoParameters: corners are then interpolated by local homographies,
        # as accurate for an undistorted camera and cheaper than the pose-based interpolation.
        params = cv2.aruco.CharucoParameters()
        self._params = _detector_parameters(threshold_windows)
        self.detector = cv2.aruco.CharucoDetector(self.board, params, self._params)
        # The region search has its own detector: marker size limits are relative to the image's
        # larger side, so they are rescaled per region to stay the whole frame's limits in pixels.
        self._region_params = _detector_parameters(threshold_windows)
        self._region_detector = cv2.aruco.CharucoDetector(self.board, params, self._region_params)
        self.min_corners = min_corners
        self.max_reprojection_px = max_reprojection_px

    def detect(self, rgb_hw3: np.ndarray, near: np.ndarray | None = None) -> BoardDetection | None:
        """The board pose in ``rgb_hw3`` or None; ``near``: ``T_cam_marker`` in a neighbouring frame."""
        gray = cv2.cvtColor(np.ascontiguousarray(rgb_hw3), cv2.COLOR_RGB2GRAY)
        region = self._search_region(near, gray.shape) if near is not None else None
        if region is not None:
            x0, y0, x1, y1 = region
            scale = max(gray.shape) / max(x1 - x0, y1 - y0)
            self._region_params.minMarkerPerimeterRate = self._params.minMarkerPerimeterRate * scale
            self._region_params.maxMarkerPerimeterRate = self._params.maxMarkerPerimeterRate * scale
            self._region_detector.setDetectorParameters(self._region_params)
            crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
            found = self._detect_gray(crop, self._region_detector, (x0, y0))
            if found is not None and self._well_inside(found.T_cam_marker, region, gray.shape):
                return found
        return self._detect_gray(gray, self.detector, (0, 0))

    def _project_outline(self, T_cam_marker: np.ndarray) -> np.ndarray | None:
        p = self._outline @ T_cam_marker[:3, :3].T + T_cam_marker[:3, 3]
        if np.any(p[:, 2] <= 1e-3):
            return None
        uv = p @ self.K.T
        return uv[:, :2] / uv[:, 2:]

    def _search_region(self, near: np.ndarray, shape_hw: tuple[int, ...]) -> tuple[int, int, int, int] | None:
        uv = self._project_outline(near)
        if uv is None:
            return None
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        margin = self.near_margin * float(np.max(hi - lo)) + self.near_min_margin_px
        h, w = shape_hw[:2]
        x0, y0 = int(max(0.0, np.floor(lo[0] - margin))), int(max(0.0, np.floor(lo[1] - margin)))
        x1, y1 = int(min(w, np.ceil(hi[0] + margin))), int(min(h, np.ceil(hi[1] + margin)))
        if x1 - x0 < 16 or y1 - y0 < 16 or (x1 - x0) * (y1 - y0) > 0.6 * w * h:
            return None  # off screen, or too much of the frame to save anything
        return x0, y0, x1, y1

    def _well_inside(
        self, T_cam_marker: np.ndarray, region: tuple[int, int, int, int], shape_hw: tuple[int, ...]
    ) -> bool:
        """The whole board outline lies inside ``region`` (region edges on the image's own excepted)."""
        uv = self._project_outline(T_cam_marker)
        if uv is None:
            return False
        x0, y0, x1, y1 = region
        h, w = shape_hw[:2]
        pad = 4.0
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        return bool(
            (x0 == 0 or lo[0] >= x0 + pad)
            and (y0 == 0 or lo[1] >= y0 + pad)
            and (x1 == w or hi[0] <= x1 - pad)
            and (y1 == h or hi[1] <= y1 - pad)
        )

    def _detect_gray(self, gray: np.ndarray, detector, offset: tuple[int, int]) -> BoardDetection | None:
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < self.min_corners:
            return None
        obj, img = self.board.matchImagePoints(corners, ids)
        obj = obj.reshape(-1, 3).astype(np.float64)
        img = img.reshape(-1, 2).astype(np.float64) + np.asarray(offset, dtype=np.float64)
        if len(obj) < self.min_corners or _collinear(obj):
            return None
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, self.K, self.dist, flags=cv2.SOLVEPNP_IPPE)
        if n == 0:
            return None
        best = int(np.argmin(np.asarray(errs).reshape(-1)))
        R, t, err = _refine_pose(obj, img, self.K, cv2.Rodrigues(rvecs[best])[0], tvecs[best].reshape(3))
        if err > self.max_reprojection_px or t[2] <= 0:
            return None
        return BoardDetection(make_transform(R, t), len(obj), err)


def _reprojection(obj_k3: np.ndarray, img_k2: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Residuals ``(2K,)`` (u then v) of a pinhole camera, and the camera-frame points ``(K, 3)``."""
    p = obj_k3 @ R.T + t
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2] - img_k2[:, 0]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2] - img_k2[:, 1]
    return np.concatenate([u, v]), p


def _refine_pose(
    obj_k3: np.ndarray, img_k2: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, iterations: int = 10
) -> tuple[np.ndarray, np.ndarray, float]:
    """Gauss-Newton on the reprojection error from an IPPE pose: ``(R, t, RMS error in px)``.

    Gives the same optimum as ``cv2.solvePnPRefineLM`` (within 1e-8 on the boards here) in a third of
    its time, which matters at one call per frame. A step that does not lower the error is not taken.
    """
    r, p = _reprojection(obj_k3, img_k2, K, R, t)
    cost = float(r @ r)
    for _ in range(iterations):
        iz = 1.0 / p[:, 2]
        zero = np.zeros_like(iz)
        # d(u, v)/dp, then dp/d(rotation) = -[R X]_x (left perturbation) and dp/dt = I.
        J_p = np.concatenate(
            [
                np.stack([K[0, 0] * iz, zero, -K[0, 0] * p[:, 0] * iz**2], axis=1),
                np.stack([zero, K[1, 1] * iz, -K[1, 1] * p[:, 1] * iz**2], axis=1),
            ]
        )
        q = np.concatenate([p - t, p - t])
        J = np.concatenate([np.cross(q, J_p), J_p], axis=1)
        try:
            step = -np.linalg.solve(J.T @ J, J.T @ r)
        except np.linalg.LinAlgError:
            break
        R_new = cv2.Rodrigues(step[:3])[0] @ R
        t_new = t + step[3:]
        r_new, p_new = _reprojection(obj_k3, img_k2, K, R_new, t_new)
        cost_new = float(r_new @ r_new)
        if not np.isfinite(cost_new) or cost_new > cost or np.any(p_new[:, 2] <= 0):
            break
        R, t, r, p, cost = R_new, t_new, r_new, p_new, cost_new
        if np.abs(step).max() < 1e-10:
            break
    return R, t, float(np.sqrt(cost / len(obj_k3)))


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
