"""Per-episode quality report of a conversion, stored with the dataset and printed at the end, and the
plausibility checks that refuse finite but implausible inputs (:class:`PlausibilityConfig`).

The report is ``meta/egoavflow_conversion.json`` in the dataset folder: one entry per dataset episode
(in ``episode_index`` order, with the raw folder it came from), the episodes that were skipped with
their error, and the conversion options.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_egoavflow.errors import RawFormatError
from lerobot_egoavflow.flow3d import robust_depth_at
from lerobot_egoavflow.geometry.camera import PinholeCamera

REPORT_FILE = "meta/egoavflow_conversion.json"

# Thresholds of the warnings attached to an episode (the episode is still converted).
WARN_BOARD_DETECTION_RATE = 0.1
WARN_ALIGNMENT_RMS_MM = 10.0
WARN_HAND_VALID_RATE = 0.5
WARN_POINT_COVERAGE = 0.05


@dataclass
class EpisodeQuality:
    episode: str  # raw episode folder name
    num_frames: int  # frames in the episode
    board_detection_rate: float  # share of frames where the board pose was found
    board_inlier_rate: float  # share of those detections kept by the robust alignment
    alignment_position_rms_mm: float  # RMS disagreement of board and SLAM camera positions (inliers)
    alignment_rotation_rms_deg: float  # ... of their camera rotations
    slam_scale: float  # metres per SLAM unit applied
    slam_scale_estimated: bool  # False: the SLAM trajectory was taken as metric
    hand_valid_rate: float  # share of frames with a hand detection
    hand_depth_aligned_rate: float  # share of frames whose hand depth was corrected with the depth image
    gripper_closed_rate: float  # share of frames with the gripper closed
    point_coverage: list[float]  # per query point, share of frames with indicator 1
    warnings: list[str] = field(default_factory=list)  # what looks suspicious
    camera: dict[str, Any] | None = None  # colour intrinsics and image size (PinholeCamera.to_dict)
    depth_scale: float | None = None  # metres per depth unit of the recording

    def __post_init__(self) -> None:
        if not self.warnings:
            self.warnings = self._warnings()

    def _warnings(self) -> list[str]:
        w = []
        if self.board_detection_rate < WARN_BOARD_DETECTION_RATE:
            w.append(f"board found in only {self.board_detection_rate:.0%} of frames")
        if self.alignment_position_rms_mm > WARN_ALIGNMENT_RMS_MM:
            w.append(f"board and SLAM disagree by {self.alignment_position_rms_mm:.1f} mm RMS")
        if self.hand_valid_rate < WARN_HAND_VALID_RATE:
            w.append(f"hand detected in only {self.hand_valid_rate:.0%} of frames")
        low = [i for i, c in enumerate(self.point_coverage) if c < WARN_POINT_COVERAGE]
        if low:
            w.append(f"points {low} observed in < {WARN_POINT_COVERAGE:.0%} of frames")
        return w

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EpisodeQuality:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


_HEADER = (
    f"{'episode':<24} {'frames':>6} {'board':>6} {'inl.':>5} {'res.mm':>7} {'res.deg':>7} {'scale':>7}"
    f" {'hand':>5} {'cover min/mean':>15}"
)


def format_report(qualities: list[EpisodeQuality], failures: dict[str, str] | None = None) -> str:
    """A human-readable table of the episodes, their warnings and the skipped episodes."""
    lines = [_HEADER]
    for q in qualities:
        cover = np.asarray(q.point_coverage) if q.point_coverage else np.zeros(1)
        lines.append(
            f"{q.episode[:24]:<24} {q.num_frames:>6d} {q.board_detection_rate:>6.0%}"
            f" {q.board_inlier_rate:>5.0%}"
            f" {q.alignment_position_rms_mm:>7.2f} {q.alignment_rotation_rms_deg:>7.2f}"
            f" {q.slam_scale:>6.3f}{'*' if q.slam_scale_estimated else ' '} {q.hand_valid_rate:>5.0%}"
            f" {cover.min():>7.0%}/{cover.mean():<7.0%}"
        )
        lines.extend(f"    warning: {w}" for w in q.warnings)
    lines.append("(board: detection rate; inl.: detections kept; res.: board vs SLAM RMS; scale: * = fitted)")
    for name, err in (failures or {}).items():
        lines.append(f"skipped {name}: {err}")
    return "\n".join(lines)


def write_report(
    root: str | Path,
    qualities: list[EpisodeQuality],
    failures: dict[str, str],
    options: dict[str, Any],
) -> Path:
    path = Path(root) / REPORT_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "episodes": [{"episode_index": i, **q.to_dict()} for i, q in enumerate(qualities)],
        "skipped": [{"episode": k, "error": v} for k, v in failures.items()],
        "options": options,
    }
    path.write_text(json.dumps(report, indent=2) + "\n")
    return path


def read_report(root: str | Path) -> dict[str, Any] | None:
    path = Path(root) / REPORT_FILE
    return json.loads(path.read_text()) if path.is_file() else None


# ---------------------------------------------------------------------------------------------- plausibility


@dataclass
class PlausibilityConfig:
    """Limits of the checks that refuse finite but implausible inputs (see docs/dataset.md).

    Each failed check raises one RawFormatError with the value measured and its likely cause.
    """

    enabled: bool = True  # run the checks below
    # Wrist to middle-finger knuckle (OpenPose joints 0 and 9), median over frames: 0.07-0.10 m for adult
    # hands (HaMeR's MANO hand about 0.09 m); millimetre keypoints read about 90 "m".
    hand_size_m: tuple[float, float] = (0.04, 0.2)
    # Depth image at the hand's keypoints over the keypoints' own depth (median of all readings): HaMeR is
    # within about 30 % where the image shows the hand; a hand from another camera is not.
    hand_depth_ratio_max: float = 2.0  # ratio (or its inverse) above which the hand is refused
    hand_min_in_image: float = 0.5  # share of hand frames whose wrist must project into the image
    # Visible track samples outside the image by more than the margin: tracked at another resolution.
    track_margin_px: float = 2.0  # pixels beyond the border still counted as inside
    track_max_outside: float = 0.02  # share of visible samples allowed outside
    # Tracks whose grey level changes (frame to frame, median) this many times less when read at
    # another common resolution were computed at that resolution; the floor (grey levels) keeps
    # sensor noise on a still, textureless scene from deciding.
    # 5: tracks of a 640x480 video read at 256x256 change 5-16x more than read right; simulated
    # head-camera demonstrations with correct tracks reach 3.4x (an alternative falling on plain areas).
    track_photometric_ratio: float = 5.0
    track_photometric_floor: float = 1.0
    track_min_samples: int = 20  # visible point pairs needed for that comparison
    # On a plain region any coordinates keep their grey level, so wrong coordinates falling there look
    # like a perfect track (read at 384x384, simulated doll demonstrations changed by 0.6 grey levels
    # where their correct tracks, on the doll's texture, changed by 5). So the same comparison is made
    # again on the samples whose pixel has texture (gradient of the blurred image at least
    # track_min_gradient grey levels per pixel), and tracks are refused only if they also change more
    # there, by track_textured_ratio (the doll's correct tracks: 0.4-1.0x the 384x384 reading's).
    track_min_gradient: float = 2.0
    track_textured_ratio: float = 1.5
    # ... and the other resolution's change must be below this share of the change at its points held
    # still (its tracks follow the image's motion; a plain region where nothing changes decides nothing).
    track_still_ratio: float = 0.5
    # Camera motion in the SLAM trajectory (scale applied) against the motion the board shows: the
    # median distance of the camera positions from their median, over the frames with a board pose.
    slam_motion_ratio_max: float = 1.5  # ratio (or its inverse) above which the trajectory is refused
    slam_min_motion_m: float = 0.02  # below this RMS board motion the scale is not tested (too noisy)


# Sizes a tracker's input is commonly resized to (width, height), smallest first after the image's own.
_COMMON_SIZES = [
    (256, 256),
    (320, 240),
    (384, 384),
    (512, 384),
    (512, 512),
    (640, 360),
    (640, 480),
    (848, 480),
    (960, 540),
    (1024, 768),
    (1280, 720),
    (1280, 960),
    (1920, 1080),
    (3840, 2160),
]
_UNITS = [(1000.0, "millimetres"), (100.0, "centimetres")]


def check_hand(
    name: str,
    file: str,
    keypoints_t213: np.ndarray,
    valid_t: np.ndarray,
    depth_thw: np.ndarray,
    camera: PinholeCamera,
    depth_scale: float,
    config: PlausibilityConfig,
) -> None:
    """Refuse hand keypoints of implausible size, outside the image or at another depth than the image's."""
    if not config.enabled or not valid_t.any():
        return
    kp = np.asarray(keypoints_t213, dtype=np.float64)[valid_t]
    size = float(np.median(np.linalg.norm(kp[:, 9] - kp[:, 0], axis=-1)))
    lo, hi = config.hand_size_m
    if not lo <= size <= hi:
        cause = next(
            (
                f"keypoints_3d looks like {unit} (x{f:g}), it must be metres"
                for f, unit in _UNITS
                if lo <= size / f <= hi
            ),
            "not a hand in metres",
        )
        raise RawFormatError(
            name,
            file,
            "keypoints_3d",
            f"hand size {size:.4g} m (wrist to middle knuckle, median; plausible {lo:g}-{hi:g} m): {cause}",
        )
    uv, z = camera.project(kp)
    inside = (
        (uv[..., 0] >= 0) & (uv[..., 0] < camera.width) & (uv[..., 1] >= 0) & (uv[..., 1] < camera.height)
    )
    in_image = float(inside[:, 0].mean())
    if in_image < config.hand_min_in_image:
        raise RawFormatError(
            name,
            file,
            "keypoints_3d",
            f"the wrist projects into the image in only {in_image:.0%} of the hand "
            f"frames (at least {config.hand_min_in_image:.0%} expected): keypoints from another camera "
            "or in another frame",
        )
    measured = robust_depth_at(np.asarray(depth_thw)[valid_t], uv, depth_scale=depth_scale)
    ok = np.isfinite(measured) & inside & (z > 0)
    if ok.sum() < 10:  # too few readings to judge (the hand mostly outside the depth range)
        return
    ratio = float(np.median(measured[ok] / z[ok]))
    if max(ratio, 1.0 / ratio) > config.hand_depth_ratio_max:
        raise RawFormatError(
            name,
            file,
            "keypoints_3d",
            f"the hand is at {np.median(z[ok]):.3g} m, the depth image reads "
            f"{np.median(measured[ok]):.3g} m at its keypoints (ratio {ratio:.3g}, at most "
            f"{config.hand_depth_ratio_max:g} either way): keypoints from another camera, or the wrong "
            "depth_scale",
        )


def _photometric_change(
    gray_thw: np.ndarray,
    gradient_khw: np.ndarray,
    frames: np.ndarray,
    uv_tn2: np.ndarray,
    vis_tn: np.ndarray,
    min_gradient: float,
) -> tuple[float, float, int, float, int]:
    """Median absolute grey-level change of the tracked points from frame ``t`` to ``t + 1`` (for ``t``
    in ``frames``, the rows of ``gray_thw`` holding frames ``t`` and ``t + 1``), the same at the
    points' frame-``t`` pixels held still, and the samples used; then the median change and the
    samples of those whose frame-``t`` pixel has a gradient magnitude (``gradient_khw[i]`` for
    ``frames[i]``) of at least ``min_gradient``.

    A point tracked correctly keeps its grey level (brightness constancy, what the tracker relies on);
    coordinates at another resolution land on other pixels in each frame. Held still, the points show
    how much the image changes there anyway. On a plain surface every reading keeps its grey level.
    """
    from scipy.ndimage import map_coordinates

    h, w = gray_thw.shape[1:]
    changes, still, textured = [], [], []
    for i, t in enumerate(frames):
        a, b = uv_tn2[t], uv_tn2[t + 1]
        ok = vis_tn[t] & vis_tn[t + 1]
        ok &= (a[:, 0] >= 0) & (a[:, 0] <= w - 1) & (a[:, 1] >= 0) & (a[:, 1] <= h - 1)
        ok &= (b[:, 0] >= 0) & (b[:, 0] <= w - 1) & (b[:, 1] >= 0) & (b[:, 1] <= h - 1)
        if ok.any():
            ga = map_coordinates(gray_thw[2 * i], [a[ok, 1], a[ok, 0]], order=1)
            gb = map_coordinates(gray_thw[2 * i + 1], [b[ok, 1], b[ok, 0]], order=1)
            gs = map_coordinates(gray_thw[2 * i + 1], [a[ok, 1], a[ok, 0]], order=1)
            changes.append(np.abs(ga - gb))
            still.append(np.abs(ga - gs))
            textured.append(map_coordinates(gradient_khw[i], [a[ok, 1], a[ok, 0]], order=1) >= min_gradient)
    if not changes:
        return float("inf"), float("inf"), 0, float("inf"), 0
    c, tex = np.concatenate(changes), np.concatenate(textured)
    level_textured = float(np.median(c[tex])) if tex.any() else float("inf")
    return (
        float(np.median(c)),
        float(np.median(np.concatenate(still))),
        len(c),
        level_textured,
        int(tex.sum()),
    )


def check_tracks(
    name: str,
    file: str,
    tracks_tn2: np.ndarray,
    visibility_tn: np.ndarray,
    camera: PinholeCamera,
    config: PlausibilityConfig,
    rgb_thw3: np.ndarray | None = None,
) -> None:
    """Refuse tracks computed at another resolution than the video's.

    Two signs: visible points outside the image, and (with ``rgb_thw3``) points whose grey level
    changes far less along the tracks when read as coordinates of a common smaller or larger size.
    The message names the probable resolution.
    """
    if not config.enabled:
        return
    uv_tn2 = np.asarray(tracks_tn2, dtype=np.float64)
    vis = np.asarray(visibility_tn, dtype=bool)
    uv = uv_tn2[vis]
    if len(uv) == 0:
        return
    W, H, m = camera.width, camera.height, config.track_margin_px
    outside = (uv[:, 0] < -m) | (uv[:, 0] > W - 1 + m) | (uv[:, 1] < -m) | (uv[:, 1] > H - 1 + m)
    share = float(outside.mean())
    u_max, v_max = float(uv[:, 0].max()), float(uv[:, 1].max())
    sizes = [
        (w, h) for w, h in _COMMON_SIZES if (w, h) != (W, H) and u_max <= w - 1 + m and v_max <= h - 1 + m
    ]
    change, change_textured = {}, {}
    if rgb_thw3 is not None and len(uv_tn2) > 1 and sizes:
        import cv2

        frames = np.unique(np.linspace(0, len(uv_tn2) - 2, min(32, len(uv_tn2) - 1)).astype(int))
        gray = np.stack(
            [
                cv2.GaussianBlur(
                    cv2.cvtColor(rgb_thw3[t + k], cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 1.0
                )
                for t in frames
                for k in (0, 1)
            ]
        )
        # Sobel over 8: grey levels per pixel.
        gradient = np.stack(
            [
                np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)) / 8.0
                for g in gray[::2]
            ]
        )
        for size in [(W, H), *sizes]:
            scale = np.array([W / size[0], H / size[1]])
            level, level_still, n, level_tex, n_tex = _photometric_change(
                gray, gradient, frames, uv_tn2 * scale, vis, config.track_min_gradient
            )
            if n_tex >= config.track_min_samples:
                change_textured[size] = level_tex
            # Another size counts only where its tracks explain the image motion (far better than
            # points held still); the video's own size always counts.
            if n >= config.track_min_samples and (
                size == (W, H) or level <= config.track_still_ratio * level_still
            ):
                change[size] = level
    credible = [s for s in sizes if s in change]
    guess = min(credible, key=change.get) if credible else (sizes[0] if sizes else None)
    what = f"probably {guess[0]}x{guess[1]}" if guess else "larger than any common size"
    if share > config.track_max_outside:
        raise RawFormatError(
            name,
            file,
            "tracks",
            f"{share:.0%} of the visible track points lie outside the {W}x{H} image (they reach "
            f"u = {u_max:.0f}, v = {v_max:.0f}; at most {config.track_max_outside:.0%} allowed): the tracks "
            f"were computed at another resolution, {what}",
        )
    if (W, H) in change and guess in change:
        own, best = change[(W, H)], change[guess]
        # With texture under the video's own reading, that reading must change more there too
        # (one whose samples lie almost all on plain regions is no evidence); without, all samples decide.
        textured_agrees = (W, H) not in change_textured or (
            guess in change_textured
            and change_textured[(W, H)] > config.track_textured_ratio * change_textured[guess]
        )
        if (
            own > config.track_photometric_ratio * max(best, config.track_photometric_floor)
            and textured_agrees
        ):
            raise RawFormatError(
                name,
                file,
                "tracks",
                f"the tracked points change by {own:.1f} grey levels from frame to frame (median), read "
                f"as {guess[0]}x{guess[1]} coordinates by {best:.1f} (more than x"
                f"{config.track_photometric_ratio:g} apart): the tracks were computed at {guess[0]}x"
                f"{guess[1]}, not on this {W}x{H} video",
            )


def check_camera_motion(
    name: str,
    T_marker_cam_board_k44: np.ndarray,
    T_marker_cam_slam_k44: np.ndarray,
    scale: float,
    scale_estimated: bool,
    config: PlausibilityConfig,
) -> None:
    """Refuse a SLAM trajectory whose motion (scale applied) disagrees with the motion the board shows.

    The board's camera positions are regressed on the SLAM's (both about their means, least squares:
    the board poses' own noise, 1-2 cm for a distant or grazing board, adds variance but no bias); the
    trajectory is refused when the slope is outside ``slam_motion_ratio_max`` either way by more than
    two standard errors. A scale fitted to the same detections agrees by construction; a trajectory
    taken as metric in other units does not, however little the camera moves against the noise."""
    if not config.enabled or len(T_marker_cam_board_k44) < 3:
        return
    p_board_k3 = np.asarray(T_marker_cam_board_k44, dtype=np.float64)[:, :3, 3]
    p_slam_k3 = np.asarray(T_marker_cam_slam_k44, dtype=np.float64)[:, :3, 3]
    a_k3, b_k3 = p_slam_k3 - p_slam_k3.mean(axis=0), p_board_k3 - p_board_k3.mean(axis=0)
    board_rms = float(np.sqrt((b_k3**2).sum(axis=1).mean()))
    slam_ss = float((a_k3**2).sum())
    if board_rms < config.slam_min_motion_m or slam_ss <= 0.0:
        return
    slope = float((a_k3 * b_k3).sum()) / slam_ss
    residual_var = float(((b_k3 - slope * a_k3) ** 2).sum()) / max(a_k3.size - 1, 1)
    se = float(np.sqrt(residual_var / slam_ss))
    r = config.slam_motion_ratio_max
    if slope - 2 * se > r or slope + 2 * se < 1.0 / r:
        slam_rms = float(np.sqrt(slam_ss / len(a_k3)))
        how = "fitted" if scale_estimated else "taken as metric"
        fix = "its scale fit failed" if scale_estimated else "it is not metric: use --slam-scale estimate"
        raise RawFormatError(
            name,
            "slam",
            "scale",
            f"the camera moves {board_rms * 1000:.0f} mm (RMS) against the board but "
            f"{slam_rms * 1000:.0f} mm in the SLAM trajectory: the board's camera positions follow the "
            f"SLAM's at x{slope:.3g} (+- {2 * se:.2g}, scale {scale:.4g} {how}; at most x{r:g} either "
            f"way): {fix}, or the trajectory is another recording's",
        )
