"""A checkpoint saved by an earlier version of the policy loads and acts as it did when it was saved.

``tests/fixtures/egoavflow_tiny`` (see ``checkpoint_fixture``) holds a tiny trained checkpoint with
its processors and the actions it gave for fixed observations and seeds: plain DDIM view sampling,
SVDD against a known scene mesh, and SVDD against the TSDF fused from depth images.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from checkpoint_fixture import EXPECTED, FIXTURE_DIR, SCENARIOS, load, rollout

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def fixture_policy():
    return load()


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_saved_checkpoint_acts_as_recorded(fixture_policy, scenario):
    policy, pre, post = fixture_policy
    assert int(policy.ema.n_averaged) == 5  # the EMA weights sample
    expected = np.load(EXPECTED)[scenario]
    actions = rollout(policy, pre, post, scenario)
    assert actions.shape == expected.shape
    np.testing.assert_allclose(actions, expected, rtol=0, atol=1e-5)


def test_configs_with_flat_reward_keys_load_into_the_reward_group(tmp_path):
    from lerobot.configs import PreTrainedConfig
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig
    from lerobot_egoavflow.policies.egoavflow.configuration_egoavflow import FLAT_REWARD_KEYS

    from lerobot_egoavflow.planning.visibility_reward import RewardConfig

    raw = json.loads((FIXTURE_DIR / "config.json").read_text())
    assert raw["reward_margin_perturbations"] == 2 and "reward" not in raw  # the older layout
    cfg = PreTrainedConfig.from_pretrained(FIXTURE_DIR, cli_overrides=["--reward.lambda_close=0.7"])
    assert isinstance(cfg, EgoAVFlowConfig) and cfg.reward == RewardConfig(n_perturb=2, lambda_close=0.7)
    cfg.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert all(saved[key] is None for key in FLAT_REWARD_KEYS)  # the aliases moved into `reward`
    assert saved["reward"]["n_perturb"] == 2 and saved["reward"]["lambda_close"] == 0.7
    assert PreTrainedConfig.from_pretrained(tmp_path) == cfg
