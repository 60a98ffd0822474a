"""Hand keypoints to a gripper-equivalent pose and a binary gripper command (paper section III-A).

The frame follows the public EgoAVFlow code (OpenPose order: 2 thumb MCP, 4 thumb tip, 5 index MCP,
8 index tip):

* origin: midpoint of joints 2 and 5;
* z: normal of the least-squares plane through joints 2..8 (thumb and index finger);
* y: ``J2 - J5`` projected onto that plane;
* x: ``y x z``, which lies in the plane across the knuckles; the normal's sign is chosen so that ``x``
  points from the origin towards the fingertips, as the robot tool frame's x points along its fingers.

Closed when ``|J4 - J8|`` (thumb tip to index tip) is below a per-task threshold.

HaMeR's depth is ambiguous: it places a hand of average size where the image shows it, so a larger
or smaller hand, or a wrong apparent size, puts it too far or too near while its keypoints still
project onto the image. The hand is therefore rescaled about the camera centre by the robust median
ratio of measured to predicted depth at its visible keypoints: its projections stay where HaMeR
put them, and its size and distance become metric.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from lerobot_egoavflow.flow3d import DEFAULT_DEPTH_RANGE_M, DEFAULT_DEPTH_WINDOW, robust_depth_at
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.se3 import make_transform

THUMB_MCP, THUMB_TIP, INDEX_MCP, INDEX_TIP = 2, 4, 5, 8
GRIPPER_PLANE_JOINTS = slice(2, 9)  # joints 2..8: thumb MCP, IP, tip and the index finger
# The 20 bones of the OpenPose hand (wrist to each finger's base, then along each finger).
HAND_BONES = np.array(
    [(0, 1), (1, 2), (2, 3), (3, 4)]
    + [(0, 5 + 4 * f) for f in range(4)]
    + [(5 + 4 * f + k, 6 + 4 * f + k) for f in range(4) for k in range(3)]
)


@dataclass
class HandToGripperConfig:
    close_threshold_m: float = 0.06  # thumb-tip to index-tip distance below which the gripper is closed
    align_to_depth: bool = True  # correct HaMeR's depth with the depth image
    depth_window: int = DEFAULT_DEPTH_WINDOW  # pixels, robust depth window at each keypoint
    depth_range_m: tuple[float, float] = DEFAULT_DEPTH_RANGE_M  # depth readings kept, metres
    # Joint centres lie under the skin the depth camera sees (about half a finger's thickness).
    keypoint_depth_offset_m: float = 0.008
    finger_radius_m: float = 0.009  # keypoints behind a bone of this radius are self-occluded, not used
    min_depth_keypoints: int = 3  # visible keypoints with a depth reading needed to align a frame
    inlier_tolerance_m: float = 0.02  # keypoints disagreeing with the median ratio by more are outliers
    max_depth_correction_m: float = 0.4  # larger corrections are rejected (the depth saw something else)
    smooth_sigma_frames: float = 0.0  # Gaussian smoothing of the gripper trajectory over time, 0 = off


def align_hand_to_depth(
    keypoints_t213: np.ndarray,
    valid_t: np.ndarray,
    depth_thw: np.ndarray,
    camera: PinholeCamera,
    config: HandToGripperConfig,
    depth_scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Rescale each hand about the camera centre so that its keypoints agree with the depth image.

    The factor is the robust median over keypoints of ``(measured depth + joint offset) / HaMeR depth``.
    Only keypoints that the hand itself does not hide (:func:`self_occluded`) are compared: a hidden joint
    reads the finger or palm in front of it, which is always nearer. Returns the corrected keypoints
    ``(T, 21, 3)`` and a ``(T,)`` flag of the aligned frames (other valid frames keep HaMeR's depth).
    ``depth_thw`` is in units of ``depth_scale`` metres.
    """
    kp = np.asarray(keypoints_t213, dtype=np.float64)
    valid = np.asarray(valid_t, dtype=bool)
    uv, z = camera.project(kp)
    d = robust_depth_at(depth_thw, uv, config.depth_window, config.depth_range_m, depth_scale=depth_scale)
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = valid[:, None] & np.isfinite(d) & (z > 0.05)
        ok &= ~self_occluded(uv, z, camera.fx, config.finger_radius_m)
        ratio = np.where(ok, (d + config.keypoint_depth_offset_m) / z, np.nan)  # (T, 21)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: frames without any reading
        first = np.nanmedian(ratio, axis=1)
        inlier = ok & (np.abs((ratio - first[:, None]) * z) <= config.inlier_tolerance_m)
        scale = np.nanmedian(np.where(inlier, ratio, np.nan), axis=1)
        correction_m = np.abs(scale - 1.0) * np.nanmean(np.where(ok, z, np.nan), axis=1)
    aligned = (inlier.sum(axis=1) >= config.min_depth_keypoints) & (
        correction_m <= config.max_depth_correction_m
    )
    scale = np.where(aligned, scale, 1.0)
    return kp * scale[:, None, None], aligned


def self_occluded(uv_tk2: np.ndarray, z_tk: np.ndarray, fx: float, radius_m: float) -> np.ndarray:
    """``(T, 21)`` True where a hand bone (a capsule of ``radius_m``) lies in front of the keypoint.

    Bones are tested in the image: the keypoint must fall within the bone's projected radius and the
    bone, at the closest point, must be nearer by more than the radius. Bones ending at the keypoint
    are skipped.
    """
    a, b = HAND_BONES[:, 0], HAND_BONES[:, 1]
    uv_a, uv_b = uv_tk2[:, a], uv_tk2[:, b]  # (T, B, 2)
    seg = uv_b - uv_a
    rel = uv_tk2[:, :, None, :] - uv_a[:, None]  # (T, K, B, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip(np.sum(rel * seg[:, None], -1) / np.sum(seg * seg, -1)[:, None], 0.0, 1.0)
        dist_px = np.linalg.norm(rel - s[..., None] * seg[:, None], axis=-1)
        z_bone = z_tk[:, a][:, None] + s * (z_tk[:, b] - z_tk[:, a])[:, None]
        hides = (dist_px < fx * radius_m / z_bone) & (z_bone < z_tk[..., None] - radius_m)
    k = np.arange(uv_tk2.shape[1])
    hides &= (k[:, None] != a[None, :]) & (k[:, None] != b[None, :])
    return hides.any(axis=-1)


def gripper_frame_from_keypoints(keypoints_k213: np.ndarray) -> np.ndarray:
    """Gripper-equivalent frame ``(..., 4, 4)`` in the keypoints' frame (see the module docstring)."""
    kp = np.asarray(keypoints_k213, dtype=np.float64)
    origin = 0.5 * (kp[..., THUMB_MCP, :] + kp[..., INDEX_MCP, :])
    plane = kp[..., GRIPPER_PLANE_JOINTS, :]
    centred = plane - plane.mean(axis=-2, keepdims=True)
    normal = np.linalg.svd(centred)[2][..., -1, :]  # direction of least variance
    y = kp[..., THUMB_MCP, :] - kp[..., INDEX_MCP, :]
    y = y - np.sum(y * normal, axis=-1, keepdims=True) * normal
    y = y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-12)
    x = np.cross(y, normal)
    towards_tips = 0.5 * (kp[..., THUMB_TIP, :] + kp[..., INDEX_TIP, :]) - origin
    flip = np.where(np.sum(x * towards_tips, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    x, z = x * flip, normal * flip
    return make_transform(np.stack([x, y, z], axis=-1), origin)


def gripper_closed(keypoints_k213: np.ndarray, threshold_m: float) -> np.ndarray:
    """Binary command ``(...)``: 1 when the thumb and index tips are closer than ``threshold_m``."""
    kp = np.asarray(keypoints_k213, dtype=np.float64)
    gap = np.linalg.norm(kp[..., THUMB_TIP, :] - kp[..., INDEX_TIP, :], axis=-1)
    return (gap < threshold_m).astype(np.float64)


@dataclass
class GripperTrack:
    """Per-frame gripper-equivalent poses in the camera frame (valid frames only are meaningful)."""

    T_cam_gripper: np.ndarray  # (T, 4, 4)
    closed: np.ndarray  # (T,) 1 closed, 0 open
    valid: np.ndarray  # (T,) bool, a hand was detected
    depth_aligned: np.ndarray  # (T,) bool, HaMeR's depth was corrected with the depth image


def hand_to_gripper(
    keypoints_t213: np.ndarray,
    valid_t: np.ndarray,
    depth_thw: np.ndarray,
    camera: PinholeCamera,
    config: HandToGripperConfig,
    depth_scale: float = 1.0,
) -> GripperTrack:
    """HaMeR keypoints (camera frame) to gripper-equivalent poses and commands, aligned to the depth
    image (``depth_thw`` in units of ``depth_scale`` metres) when ``config.align_to_depth``."""
    valid = np.asarray(valid_t, dtype=bool)
    kp = np.asarray(keypoints_t213, dtype=np.float64)
    aligned = np.zeros_like(valid)
    if config.align_to_depth:
        kp, aligned = align_hand_to_depth(kp, valid, depth_thw, camera, config, depth_scale)
    safe = np.where(valid[:, None, None], kp, _REFERENCE_HAND)  # keeps the SVD finite on empty frames
    return GripperTrack(
        T_cam_gripper=gripper_frame_from_keypoints(safe),
        closed=gripper_closed(safe, config.close_threshold_m),
        valid=valid,
        depth_aligned=aligned & valid,
    )


def smooth_poses(T_t44: np.ndarray, sigma_frames: float) -> np.ndarray:
    """Gaussian smoothing of a pose trajectory over time (rotations re-projected onto SO(3))."""
    if sigma_frames <= 0:
        return np.asarray(T_t44, dtype=np.float64).copy()
    T = np.asarray(T_t44, dtype=np.float64)
    p = gaussian_filter1d(T[:, :3, 3], sigma_frames, axis=0, mode="nearest")
    M = gaussian_filter1d(T[:, :3, :3], sigma_frames, axis=0, mode="nearest")
    U, _, Vt = np.linalg.svd(M)
    D = np.ones((len(T), 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    return make_transform(U @ (D[..., None] * Vt), p)


# A plausible open right hand (metres, gripper-like frame), used where no detection exists.
_REFERENCE_HAND = np.array(
    [
        [-0.08, 0.0, 0.02],
        [-0.04, 0.03, 0.0],
        [-0.01, 0.04, 0.0],
        [0.03, 0.05, 0.0],
        [0.06, 0.05, 0.0],
        [0.0, -0.04, 0.0],
        [0.035, -0.035, 0.0],
        [0.06, -0.03, 0.0],
        [0.08, -0.025, 0.0],
        [0.0, -0.06, 0.01],
        [0.035, -0.06, 0.01],
        [0.06, -0.06, 0.01],
        [0.08, -0.06, 0.01],
        [-0.005, -0.075, 0.015],
        [0.03, -0.08, 0.015],
        [0.05, -0.08, 0.015],
        [0.07, -0.08, 0.015],
        [-0.01, -0.09, 0.02],
        [0.015, -0.095, 0.02],
        [0.035, -0.1, 0.02],
        [0.05, -0.1, 0.02],
    ]
)
