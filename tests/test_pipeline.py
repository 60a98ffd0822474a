"""The README's main job end to end with tiny sizes: simulated human demos -> egoavflow-convert ->
lerobot-train -> lerobot-eval (SVDD and prior view sampling) in the simulated scene."""

import json

import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_egoavflow.experiments import demo
from lerobot_egoavflow.experiments.benchmark import demonstration_start_pose
from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, STATE


@pytest.mark.slow
def test_main_job_runs_end_to_end(tmp_path):
    work = tmp_path / "demo"
    rc = demo.main(
        [
            "--workdir",
            str(work),
            "--episodes",
            "2",
            "--steps",
            "4",
            "--batch-size",
            "4",
            "--eval-episodes",
            "1",
        ]
    )
    assert rc == 0
    dataset = LeRobotDataset(demo.REPO_ID, root=work / "dataset")
    assert dataset.num_episodes == 2
    frame = dataset[0]
    assert frame[STATE].shape == (10,) and frame[CAMERA_POSE].shape == (9,) and frame[ACTION].shape == (19,)
    assert frame[FLOW].ndim == 2 and frame[FLOW].shape[1] == 4
    model = work / "train" / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((model / "config.json").read_text())["type"] == "egoavflow"
    summary = json.loads((work / "summary.json").read_text())
    assert len(summary) == 2
    for metrics in summary.values():
        # One episode: it succeeded or not; R_vis (the share of query points in view) is at most 1 a step.
        assert metrics["n_episodes"] == 1 and metrics["pc_success"] in (0.0, 100.0)
        best_step = metrics["avg_max_reward"]
        assert 0.0 < best_step <= 1.0 and best_step <= metrics["avg_sum_reward"]
    # lerobot-eval parsed the demonstrations' start pose into its env config (printed in its log).
    start, _ = demonstration_start_pose(work / "dataset", demo.REPO_ID)
    for mode in ("svdd", "prior"):
        assert f"'wx_start_pose': [{float(start[0])!r}," in (work / f"eval_{mode}.log").read_text()
