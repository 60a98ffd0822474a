"""Per-episode quality report of a conversion, stored with the dataset and printed at the end.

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
