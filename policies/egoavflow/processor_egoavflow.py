"""Pre- and post-processors of the EgoAVFlow policy: LeRobot's standard steps with EgoAVFlow's statistics.

Mean-std normalisation of state, flow, camera pose and action, with two adjustments made to the
statistics (not to the steps, so ``lerobot-train`` / ``lerobot-eval`` can override the steps by key):

* the flow indicator channel gets mean 0 and std 1, i.e. it is never normalised;
* the flow's statistics are per channel (x, y, z shared by the N interchangeable query points, as
  LeRobot computes them; per-point ``(N, 4)`` statistics are pooled), and every std is floored at
  ``config.min_std``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, FLOW_INDICATOR, STATE

from .configuration_egoavflow import EgoAVFlowConfig

NORMALISED_KEYS = (STATE, FLOW, CAMERA_POSE, ACTION)


def _as_array(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=np.float64)


def _pooled_flow_stats(mean: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel ``(4,)`` flow statistics (pooling per-point ``(N, 4)`` ones), indicator mean 0 std 1."""
    if mean.shape != std.shape or mean.shape[-1:] != (4,) or mean.ndim not in (1, 2):
        raise ValueError(
            f"stats of '{FLOW}' must have shape (4,) or (N, 4), got {mean.shape} and {std.shape}"
        )
    if mean.ndim == 2:  # equal counts per point: pool the first two moments
        second_moment = (std**2 + mean**2).mean(axis=0)
        mean = mean.mean(axis=0)
        std = np.sqrt(np.maximum(second_moment - mean**2, 0.0))
    mean, std = mean.copy(), std.copy()
    mean[FLOW_INDICATOR], std[FLOW_INDICATOR] = 0.0, 1.0
    return mean, std


def egoavflow_normalization_stats(
    dataset_stats: dict[str, dict[str, Any]] | None, min_std: float = 1e-2
) -> dict[str, dict[str, Any]] | None:
    """The dataset statistics as the EgoAVFlow policy normalises with them (see the module docstring).

    Returns a new dict; ``mean`` and ``std`` of the normalised keys become float32 arrays, other
    entries are passed through unchanged.
    """
    if dataset_stats is None:
        return None
    stats = {key: dict(value) for key, value in dataset_stats.items()}
    for key in NORMALISED_KEYS:
        if key not in stats or "mean" not in stats[key] or "std" not in stats[key]:
            continue
        mean, std = _as_array(stats[key]["mean"]), _as_array(stats[key]["std"])
        if key == FLOW:
            mean, std = _pooled_flow_stats(mean, std)
        stats[key]["mean"] = mean.astype(np.float32)
        stats[key]["std"] = np.maximum(std, min_std).astype(np.float32)
    return stats


def make_egoavflow_pre_post_processors(
    config: EgoAVFlowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> add batch dim -> device -> normalise; unnormalise -> cpu (LeRobot's default steps).

    Args:
        config: the policy config (its features, normalisation mapping, device and ``min_std``).
        dataset_stats: the dataset's statistics, adjusted by :func:`egoavflow_normalization_stats`.
    """
    return make_default_pre_post_processors(
        config, egoavflow_normalization_stats(dataset_stats, config.min_std)
    )
