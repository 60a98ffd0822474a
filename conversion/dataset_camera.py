"""The camera travels with the dataset: each episode's intrinsics, image size and depth scale.

Stored as ``meta/egoavflow_cameras.json`` next to LeRobot's own metadata: ``push_to_hub`` uploads the
``meta/`` folder and ``LeRobotDatasetMetadata`` downloads it, so the file is there wherever the dataset
is read (LeRobot's ``info.json`` drops keys it does not know, and its episode table has a fixed set of
columns). One entry per dataset episode, in ``episode_index`` order::

    {"episodes": [{"episode_index": 0, "episode": "ep_000",
                   "camera": {"fx": ..., "fy": ..., "cx": ..., "cy": ..., "width": ..., "height": ...},
                   "depth_scale": 0.001}, ...]}
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot_egoavflow.geometry.camera import PinholeCamera

CAMERAS_FILE = "meta/egoavflow_cameras.json"


@dataclass(frozen=True)
class EpisodeCamera:
    episode_index: int  # dataset episode index
    episode: str  # raw episode folder name
    camera: PinholeCamera  # colour intrinsics and image size
    depth_scale: float  # metres per depth unit of the recording


def write_cameras(root: str | Path, cameras: list[EpisodeCamera]) -> Path:
    path = Path(root) / CAMERAS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    entries = [
        {
            "episode_index": c.episode_index,
            "episode": c.episode,
            "camera": c.camera.to_dict(),
            "depth_scale": c.depth_scale,
        }
        for c in cameras
    ]
    path.write_text(json.dumps({"episodes": entries}, indent=2) + "\n")
    return path


def write_episode_cameras(root: str | Path, qualities: list[Any]) -> Path | None:
    """The cameras of a converted dataset's episodes (``EpisodeQuality`` list in episode order); nothing
    is written when an episode does not state its camera."""
    if not qualities or any(q.camera is None for q in qualities):
        return None
    return write_cameras(
        root,
        [
            EpisodeCamera(i, q.episode, PinholeCamera.from_dict(q.camera), float(q.depth_scale))
            for i, q in enumerate(qualities)
        ],
    )


def read_cameras(root: str | Path) -> list[EpisodeCamera] | None:
    """The episodes' cameras, or ``None`` for a dataset written without them."""
    path = Path(root) / CAMERAS_FILE
    if not path.is_file():
        return None
    entries = json.loads(path.read_text())["episodes"]
    return [
        EpisodeCamera(
            int(e["episode_index"]),
            str(e["episode"]),
            PinholeCamera.from_dict(e["camera"]),
            float(e["depth_scale"]),
        )
        for e in entries
    ]


def dataset_camera(dataset_meta: Any) -> PinholeCamera | None:
    """The one camera of a dataset (``LeRobotDatasetMetadata`` or its root folder), ``None`` when the
    dataset does not state it.

    Raises:
        ValueError: the episodes were recorded with different cameras (the policy scores viewpoints
            with one camera); the message names the first episodes of each camera.
    """
    root = Path(dataset_meta) if isinstance(dataset_meta, str | Path) else getattr(dataset_meta, "root", None)
    cameras = read_cameras(root) if root is not None else None
    if not cameras:
        return None
    groups: dict[PinholeCamera, list[EpisodeCamera]] = {}
    for c in cameras:
        groups.setdefault(c.camera, []).append(c)
    if len(groups) > 1:
        parts = [
            f"{cam.width}x{cam.height} fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f} "
            f"(episodes {', '.join(str(e.episode_index) for e in eps[:5])}{', ...' if len(eps) > 5 else ''})"
            for cam, eps in groups.items()
        ]
        raise ValueError(
            f"{Path(root) / CAMERAS_FILE}: camera: the episodes were recorded with {len(groups)} different "
            f"cameras: {'; '.join(parts)}. One EgoAVFlow policy scores viewpoints with one camera: "
            "convert the "
            "episodes of each camera into their own dataset"
        )
    return next(iter(groups))
