"""An in-memory view of a video-free ``LeRobotDataset`` for training: the same items, 100x faster.

LeRobot 0.6.1 builds every training item by querying the Arrow table once per key and delta window
(``DatasetReader.get_item``): about 30 ms per item for EgoAVFlow's 24-27-step windows, so on a CPU
the data loader, not the model, bounds ``lerobot-train``. EgoAVFlow's features are a few hundred
floats per frame (no images once :func:`drop_unused_video_features` ran), so the whole table fits in
memory as tensors; :class:`FrameCache` serves each item by index arithmetic, with LeRobot's rules:
window indices clamped to the episode, ``<key>_is_pad`` where they were, the ``task`` string.
``tests/test_policy_training.py`` checks every item against LeRobot's own ``__getitem__``.
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from torch.utils.data import Dataset

logger = logging.getLogger(__name__)


class FrameCache(Dataset):
    """``dataset``'s items from tensors held in memory; every other attribute is ``dataset``'s."""

    def __init__(self, dataset: Any):
        table = dataset.hf_dataset.with_format("torch")[:]  # every column, as one tensor each
        self._dataset = dataset
        self._columns: dict[str, torch.Tensor] = dict(table)
        self._delta_indices: dict[str, list[int]] = dict(dataset.reader.delta_indices or {})
        episodes = dataset.meta.episodes
        index = self._columns["index"]
        if not torch.equal(index, torch.arange(len(index))):
            raise ValueError("FrameCache: needs the whole dataset in index order (no episode filter)")
        ep = self._columns["episode_index"]
        self._ep_start = torch.as_tensor(episodes["dataset_from_index"])[ep]
        self._ep_end = torch.as_tensor(episodes["dataset_to_index"])[ep]
        self._tasks = list(dataset.meta.tasks.index)
        self._windows = {key: torch.as_tensor(d, dtype=torch.long) for key, d in self._delta_indices.items()}

    def __len__(self) -> int:
        return len(self._columns["index"])

    def __getitem__(self, idx: int) -> dict[str, Any]:
        item: dict[str, Any] = {key: col[idx] for key, col in self._columns.items()}
        start, end = int(self._ep_start[idx]), int(self._ep_end[idx])
        for key, window in self._windows.items():
            query = idx + window
            item[f"{key}_is_pad"] = (query < start) | (query >= end)
            item[key] = self._columns[key][query.clamp(start, end - 1)]
        item["task"] = self._tasks[int(item["task_index"])]
        return item

    def __getattr__(self, name: str) -> Any:
        if (
            name.startswith("__") or name == "_dataset"
        ):  # unpickling (data loader workers) looks these up first
            raise AttributeError(name)
        return getattr(self._dataset, name)


def cache_frames(dataset: Any) -> Any:
    """``FrameCache(dataset)`` where it applies (a ``LeRobotDataset`` without video features or
    image transforms, not filtered to some episodes); otherwise ``dataset`` unchanged."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if not isinstance(dataset, LeRobotDataset) or dataset.reader is None:
        return dataset
    if dataset.meta.video_keys or dataset.meta.image_keys or dataset.image_transforms is not None:
        return dataset
    if dataset.absolute_to_relative_idx is not None:  # filtered to some episodes
        return dataset
    try:
        cached = FrameCache(dataset)
    except (ValueError, KeyError) as err:
        logger.info("EgoAVFlow: training items read through LeRobot (%s)", err)
        return dataset
    logger.info("EgoAVFlow: %d training frames held in memory", len(cached))
    return cached
