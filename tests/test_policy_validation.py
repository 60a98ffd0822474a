"""The policy checks what it is given at inference: one ValueError per problem, naming the key."""

from __future__ import annotations

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig, EgoAVFlowPolicy

from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, STATE

N_POINTS = 6
pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def policy() -> EgoAVFlowPolicy:
    cfg = EgoAVFlowConfig(
        preset="small",
        hidden_dim=16,
        num_heads=2,
        horizon=6,
        n_action_steps=3,
        num_inference_steps=2,
        view_sampling="prior",
        prediction_type="epsilon",  # an untrained x0 network would answer the mean whatever it is given
        device="cpu",
    )
    cfg.input_features = {
        STATE: PolicyFeature(FeatureType.STATE, (10,)),
        FLOW: PolicyFeature(FeatureType.STATE, (N_POINTS, 4)),
        CAMERA_POSE: PolicyFeature(FeatureType.STATE, (9,)),
    }
    cfg.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (19,))}
    torch.manual_seed(0)
    return EgoAVFlowPolicy(cfg).eval()


def step(batch_size: int = 2, seed: int = 0, n_points: int = N_POINTS) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        STATE: torch.randn(batch_size, 10, generator=g),
        FLOW: torch.randn(batch_size, n_points, 4, generator=g),
        CAMERA_POSE: torch.randn(batch_size, 9, generator=g),
    }


def act(policy: EgoAVFlowPolicy, obs: dict, seed: int = 1) -> torch.Tensor:
    policy.reset()
    return policy.select_action(obs, generator=torch.Generator().manual_seed(seed))


def test_a_missing_observation_is_named(policy):
    obs = step()
    del obs[FLOW]
    with pytest.raises(ValueError, match=r"select_action: the observation lacks \['observation.flow'\]"):
        act(policy, obs)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        (
            FLOW,
            torch.zeros(2, 7, 4),
            r"'observation.flow' has shape \(2, 7, 4\), expected \(B, 6, 4\).*N = 6",
        ),
        (STATE, torch.zeros(2, 7), r"'observation.state' has shape \(2, 7\), expected \(B, 10\)"),
        (CAMERA_POSE, torch.zeros(2, 9, 1), r"'observation.camera_pose' has shape \(2, 9, 1\)"),
    ],
)
def test_shapes_other_than_the_trained_features_are_refused(policy, key, value, message):
    obs = step()
    obs[key] = value
    with pytest.raises(ValueError, match=message):
        act(policy, obs)
    window = {k: v[:, None].expand(-1, policy.config.n_obs_steps, *v.shape[1:]) for k, v in obs.items()}
    with pytest.raises(ValueError, match=rf"predict_action_chunk: '{key}' has shape \(2, 3, "):
        policy.predict_action_chunk(window)


def test_unbatched_observations_get_a_batch_axis(policy):
    obs = step(batch_size=1)
    batched = act(policy, obs)
    unbatched = act(policy, {key: value[0] for key, value in obs.items()})
    assert unbatched.shape == (1, 19)
    torch.testing.assert_close(unbatched, batched, rtol=0, atol=0)


def test_float64_and_numpy_observations_are_converted(policy):
    obs = step()
    expected = act(policy, obs)
    as_float64 = act(policy, {key: value.double() for key, value in obs.items()})
    as_numpy = act(policy, {key: value.numpy() for key, value in obs.items()})
    assert as_float64.dtype == torch.float32
    torch.testing.assert_close(as_float64, expected, rtol=0, atol=0)
    torch.testing.assert_close(as_numpy, expected, rtol=0, atol=0)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nan_and_inf_are_refused_with_the_key_and_index(policy, bad):
    obs = step()
    obs[FLOW][1, 2, 0] = bad
    with pytest.raises(
        ValueError, match=r"'observation.flow' holds 1 NaN or inf values, the first at index \(1, 2, 0\)"
    ):
        act(policy, obs)
    window = {
        k: v[:, None].expand(-1, policy.config.n_obs_steps, *v.shape[1:]).clone() for k, v in step().items()
    }
    window[STATE][0, 1, 4] = bad
    with pytest.raises(
        ValueError, match=r"'observation.state' holds 1 NaN or inf values, the first at index \(0, 1, 4\)"
    ):
        policy.predict_action_chunk(window)


def test_a_batch_size_change_without_reset_is_refused(policy):
    act(policy, step(batch_size=1))
    with pytest.raises(ValueError, match=r"a batch of 2 after batches of 1.*policy.reset\(\)"):
        policy.select_action(step(batch_size=2))
    with pytest.raises(ValueError, match=r"a batch of 2 after batches of 1"):
        policy.predict_action_chunk(step(batch_size=2))
    assert act(policy, step(batch_size=2)).shape == (2, 19)  # after reset()
    obs = step()
    obs[CAMERA_POSE] = obs[CAMERA_POSE][:1]
    with pytest.raises(ValueError, match=r"batch sizes differ"):
        act(policy, obs)
