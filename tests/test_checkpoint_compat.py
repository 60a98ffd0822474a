"""A checkpoint saved by an earlier version of the policy loads and acts as it did when it was saved.

``tests/fixtures/egoavflow_tiny`` (see ``checkpoint_fixture``) holds a tiny trained checkpoint with
its processors and the actions it gave for fixed observations and seeds: plain DDIM view sampling,
SVDD against a known scene mesh, and SVDD against the TSDF fused from depth images.
"""

from __future__ import annotations

import numpy as np
import pytest
from checkpoint_fixture import EXPECTED, SCENARIOS, load, rollout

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
