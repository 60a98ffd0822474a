"""Raw episode -> EgoAVFlow frames (paper section III-A).

:func:`convert_episode` is pure and per-episode (read, detect the board, align SLAM to the marker frame,
hand -> gripper, tracks -> 3D flow); it writes nothing, so a sharded pipeline (datatrove) can run it
per shard. :func:`lerobot_egoavflow.conversion.dataset_writer.convert_raw_dir` runs it over a raw
folder and writes the dataset.

Every quantity is in the marker frame. The action of frame ``t`` is ``[p_{t+1}, v_{t+1}]``; at the last
frame of an episode it holds (repeats) the last state and camera pose.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_egoavflow import features as feat
from lerobot_egoavflow.flow3d import (
    DEFAULT_DEPTH_RANGE_M,
    DEFAULT_DEPTH_WINDOW,
    DEFAULT_MIN_VALID_FRACTION,
    DEFAULT_SAME_SURFACE_M,
    flow_to_frame,
    hold_last_valid,
    unproject_tracks,
)
from lerobot_egoavflow.geometry.pose_vector import camera_pose9_from_transform, gripper_pose10_from_transform
from lerobot_egoavflow.geometry.se3 import invert_transform

from .hand_to_gripper import HandToGripperConfig, hand_to_gripper, smooth_poses
from .marker_frame import AlignmentConfig, BoardDetector, align_world_to_marker
from .quality import EpisodeQuality, PlausibilityConfig, check_camera_motion, check_hand, check_tracks
from .raw_format import BoardSpec, RawEpisode, RawFormatError, read_raw_episode

BOARD_RUN_FRAMES = 16  # board searches seeded by the previous frame's pose; each run starts afresh


@dataclass
class ConversionOptions:
    hand: HandToGripperConfig = field(default_factory=HandToGripperConfig)  # hand -> gripper settings
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)  # SLAM -> marker fit settings
    plausibility: PlausibilityConfig = field(default_factory=PlausibilityConfig)  # implausible input checks
    # Gripper closing thresholds by task string; they override ``hand.close_threshold_m`` (and a
    # ``gripper_threshold_m`` in an episode's meta.json overrides both).
    task_gripper_thresholds: dict[str, float] = field(default_factory=dict)
    depth_window: int = DEFAULT_DEPTH_WINDOW  # pixels, robust depth window of the tracked points
    depth_range_m: tuple[float, float] = DEFAULT_DEPTH_RANGE_M  # depth readings kept, metres
    min_valid_fraction: float = DEFAULT_MIN_VALID_FRACTION  # share of the window needed for a reading
    same_surface_m: float = DEFAULT_SAME_SURFACE_M  # window pixels farther from the centre are ignored
    board_every: int = 1  # detect the board in every k-th frame (1 = all; SLAM fills the others)
    board_min_corners: int = 4  # ChArUco corners needed for a pose
    board_max_reprojection_px: float = 2.0  # poses with a larger RMS reprojection error are dropped
    threads: int = 2  # threads decoding images and detecting the board within one episode
    keep_rgb: bool = True  # keep the colour frames in the result (needed for the video feature)
    keep_depth: bool = False  # keep the depth frames in metres (needed for the depth feature)

    def threshold_for(self, raw: RawEpisode) -> float:
        if raw.gripper_threshold_m is not None:
            return float(raw.gripper_threshold_m)
        return float(self.task_gripper_thresholds.get(raw.task, self.hand.close_threshold_m))


@dataclass
class ConvertedEpisode:
    """One episode as dataset frames (marker frame), with its quality and a timing breakdown."""

    name: str  # raw episode folder name
    task: str  # task string
    fps: float  # frame rate
    state: np.ndarray  # (T, 10) p_t
    flow: np.ndarray  # (T, N, 4) F_t
    camera_pose: np.ndarray  # (T, 9) v_t
    action: np.ndarray  # (T, 19) [p_{t+1}, v_{t+1}], held at the last frame
    T_marker_cam: np.ndarray  # (T, 4, 4)
    T_marker_gripper: np.ndarray  # (T, 4, 4)
    quality: EpisodeQuality  # detection, alignment, hand and tracking statistics
    rgb: np.ndarray | None = None  # (T, H, W, 3) uint8 when kept
    depth_m: np.ndarray | None = None  # (T, H, W) float32 metres when kept, 0 = no measurement
    # Wall seconds per stage; "<stage>_cpu": CPU seconds of the whole process meanwhile (so it includes
    # other threads' work, e.g. the encoder of the previous episode when prefetching).
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.state.shape[0])

    @property
    def image_hw(self) -> tuple[int, int]:
        if self.rgb is None:
            raise ValueError("colour frames were not kept")
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])

    def frames(self, video: bool = True, depth: bool = False) -> Iterator[dict[str, Any]]:
        """``LeRobotDataset.add_frame`` dicts, in order."""
        if video and self.rgb is None:
            raise ValueError("video frames requested but the colour frames were not kept")
        if depth and self.depth_m is None:
            raise ValueError("depth frames requested but the depth frames were not kept")
        for t in range(self.num_frames):
            frame: dict[str, Any] = {
                feat.STATE: self.state[t].astype(np.float32),
                feat.FLOW: self.flow[t].astype(np.float32),
                feat.CAMERA_POSE: self.camera_pose[t].astype(np.float32),
                feat.ACTION: self.action[t].astype(np.float32),
                "task": self.task,
            }
            if video:
                frame[feat.IMAGE] = self.rgb[t]
            if depth:
                frame[feat.DEPTH] = self.depth_m[t][..., None]
            yield frame


def next_step_actions(state_t10: np.ndarray, camera_pose_t9: np.ndarray) -> np.ndarray:
    """``a_t = [p_{t+1}, v_{t+1}]`` with the last frame holding ``[p_{T-1}, v_{T-1}]``."""
    nxt = np.concatenate([state_t10, camera_pose_t9], axis=1)
    return np.concatenate([nxt[1:], nxt[-1:]], axis=0)


def detect_boards(
    raw: RawEpisode, board: BoardSpec, options: ConversionOptions
) -> tuple[np.ndarray, np.ndarray]:
    """Board poses ``T_cam_marker (K, 4, 4)`` and their frame indices ``(K,)``.

    The frames are cut into runs of ``BOARD_RUN_FRAMES``, spread over ``options.threads`` threads
    (OpenCV releases the GIL); within a run each frame's search starts around the previous frame's
    board pose. The runs do not depend on the thread count, so neither do the poses.
    """
    frames = list(range(0, raw.num_frames, max(1, options.board_every)))

    def detect_run(run: list[int]) -> list:
        # One detector per run: OpenCV detectors keep internal state.
        detector = BoardDetector(
            board, raw.camera, options.board_min_corners, options.board_max_reprojection_px
        )
        found, near = [], None
        for t in run:
            found.append(detector.detect(raw.rgb[t], near))
            near = found[-1].T_cam_marker if found[-1] is not None else None
        return found

    runs = [frames[i : i + BOARD_RUN_FRAMES] for i in range(0, len(frames), BOARD_RUN_FRAMES)]
    if options.threads <= 1 or len(runs) == 1:
        found = [d for run in runs for d in detect_run(run)]
    else:
        with ThreadPoolExecutor(min(options.threads, len(runs))) as pool:
            found = [d for run in pool.map(detect_run, runs) for d in run]
    hits = [(t, d) for t, d in zip(frames, found, strict=True) if d is not None]
    poses = np.array([d.T_cam_marker for _, d in hits]).reshape(-1, 4, 4)
    return poses, np.array([t for t, _ in hits], dtype=np.int64)


def convert_episode(
    episode_dir: str | Path,
    board: BoardSpec,
    options: ConversionOptions | None = None,
    raw: RawEpisode | None = None,
) -> ConvertedEpisode:
    """Convert one raw episode folder (or an already read ``raw``) into marker-frame dataset frames.

    Raises:
        RawFormatError: the episode's files are invalid, the board is never detected, or the hand, the
            tracks or the SLAM trajectory are implausible (``options.plausibility``).
    """
    opts = options or ConversionOptions()
    timings: dict[str, float] = {}
    clock = (time.perf_counter(), time.process_time())

    def lap(stage: str) -> None:  # wall-clock and CPU seconds (all threads of the process) per stage
        nonlocal clock
        now = (time.perf_counter(), time.process_time())
        timings[stage] = timings.get(stage, 0.0) + now[0] - clock[0]
        timings[f"{stage}_cpu"] = timings.get(f"{stage}_cpu", 0.0) + now[1] - clock[1]
        clock = now

    if raw is None:
        raw = read_raw_episode(episode_dir, threads=opts.threads)
    name = raw.name or Path(episode_dir).name
    check_tracks(name, "cotracker", raw.tracks, raw.visibility, raw.camera, opts.plausibility, raw.rgb)
    check_hand(
        name,
        "hamer",
        raw.keypoints_3d,
        raw.hand_valid,
        raw.depth,
        raw.camera,
        raw.depth_scale,
        opts.plausibility,
    )
    lap("decode")

    T_cam_marker, det_frames = detect_boards(raw, board, opts)
    lap("board_detection")
    if len(det_frames) == 0:
        raise RawFormatError(
            name,
            "rgb",
            "board",
            f"the ChArUco board ({board.squares_x}x{board.squares_y}, {board.dictionary}) "
            f"was not detected in any of the {raw.num_frames} frames",
        )
    alignment = align_world_to_marker(raw.T_world_cam[det_frames], T_cam_marker, opts.alignment)
    T_marker_cam = alignment.apply(raw.T_world_cam)
    inliers = alignment.inliers  # board detections the alignment kept (outliers would inflate the spread)
    check_camera_motion(
        name,
        invert_transform(T_cam_marker)[inliers],
        T_marker_cam[det_frames][inliers],
        alignment.scale,
        alignment.scale_estimated,
        opts.plausibility,
    )
    lap("alignment")

    # The depth is read in the recorder's units where it is sampled: an episode-sized float copy
    # would cost more than the sampling (memory traffic), and is made only for the depth feature.
    hand_cfg = replace(opts.hand, close_threshold_m=opts.threshold_for(raw))
    grip = hand_to_gripper(
        raw.keypoints_3d, raw.hand_valid, raw.depth, raw.camera, hand_cfg, float(raw.depth_scale)
    )
    T_marker_gripper = T_marker_cam @ grip.T_cam_gripper
    # Frames without a hand hold the last detected pose and command (the flow's last-valid rule).
    T_marker_gripper = hold_last_valid(T_marker_gripper.reshape(-1, 1, 16), grip.valid[:, None]).reshape(
        -1, 4, 4
    )
    closed = hold_last_valid(grip.closed[:, None, None], grip.valid[:, None])[:, 0, 0]
    T_marker_gripper = smooth_poses(T_marker_gripper, hand_cfg.smooth_sigma_frames)
    state = gripper_pose10_from_transform(T_marker_gripper, closed)
    lap("hand")

    flow_cam = unproject_tracks(
        raw.tracks,
        raw.visibility,
        raw.depth,
        raw.camera,
        opts.depth_window,
        opts.depth_range_m,
        opts.min_valid_fraction,
        opts.same_surface_m,
        float(raw.depth_scale),
    )
    flow = flow_to_frame(flow_cam, T_marker_cam)
    camera_pose = camera_pose9_from_transform(T_marker_cam)
    action = next_step_actions(state, camera_pose)
    lap("unprojection")

    quality = EpisodeQuality(
        episode=name,
        num_frames=raw.num_frames,
        board_detection_rate=len(det_frames) / raw.num_frames,
        board_inlier_rate=float(alignment.inliers.mean()),
        alignment_position_rms_mm=1000.0 * alignment.position_rms_m,
        alignment_rotation_rms_deg=alignment.rotation_rms_deg,
        slam_scale=alignment.scale,
        slam_scale_estimated=alignment.scale_estimated,
        hand_valid_rate=float(grip.valid.mean()),
        hand_depth_aligned_rate=float(grip.depth_aligned.mean()),
        gripper_closed_rate=float(closed.mean()),
        point_coverage=[float(c) for c in flow[..., feat.FLOW_INDICATOR].mean(axis=0)],
        camera=raw.camera.to_dict(),
        depth_scale=float(raw.depth_scale),
    )
    return ConvertedEpisode(
        name=name,
        task=raw.task,
        fps=raw.fps,
        state=state,
        flow=flow,
        camera_pose=camera_pose,
        action=action,
        T_marker_cam=T_marker_cam,
        T_marker_gripper=T_marker_gripper,
        quality=quality,
        rgb=raw.rgb if opts.keep_rgb else None,
        depth_m=raw.depth_m() if opts.keep_depth else None,
        timings_s=timings,
    )
