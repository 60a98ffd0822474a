"""What the training step computes: the reference loss, gradients and actions of saved checkpoints' layout
(one transformer per model, converted on load into the stacked one), the stacked transformer against
each model's own, and bf16 autocast against fp32 on the same batch."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig, EgoAVFlowPolicy
from lerobot_egoavflow.policies.egoavflow.flow_model import FlowModel
from lerobot_egoavflow.policies.egoavflow.robot_policy import RobotPolicy
from lerobot_egoavflow.policies.egoavflow.view_policy import ViewPolicy

from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, STATE

REFERENCE = json.loads((Path(__file__).parent / "data" / "egoavflow_reference_step.json").read_text())
N_POINTS = 6
GRAD_KEYS = [k.removeprefix("grad:") for k in REFERENCE["expected"] if k.startswith("grad:")]

pytestmark = pytest.mark.usefixtures("single_thread")


def tiny_policy() -> EgoAVFlowPolicy:
    cfg = EgoAVFlowConfig(
        preset="small", hidden_dim=32, num_heads=2, device="cpu", use_ema=False, view_sampling="prior"
    )
    cfg.input_features = {
        STATE: PolicyFeature(FeatureType.STATE, (10,)),
        FLOW: PolicyFeature(FeatureType.STATE, (N_POINTS, 4)),
        CAMERA_POSE: PolicyFeature(FeatureType.STATE, (9,)),
    }
    cfg.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (19,))}
    return EgoAVFlowPolicy(cfg)


def reference_state_dict() -> dict[str, torch.Tensor]:
    """Weights in the saved checkpoints' layout: every tensor drawn in sorted key order (non-zero output
    layers, so every parameter gets a gradient)."""
    g = torch.Generator().manual_seed(7)
    shapes = REFERENCE["state_dict_shapes"]
    return {key: 0.1 * torch.randn(shapes[key], generator=g) for key in sorted(shapes)}


def reference_batch(policy: EgoAVFlowPolicy, batch_size: int = 5) -> dict[str, torch.Tensor]:
    cfg = policy.config
    s = cfg.n_obs_steps + cfg.horizon
    g = torch.Generator().manual_seed(3)
    flow = torch.randn(batch_size, s, N_POINTS, 4, generator=g)
    flow[..., 3] = (flow[..., 3] > 0).float()
    return {
        STATE: torch.randn(batch_size, s, 10, generator=g),
        FLOW: flow,
        CAMERA_POSE: torch.randn(batch_size, s, 9, generator=g),
        ACTION: torch.randn(batch_size, cfg.horizon, 19, generator=g),
    }


@pytest.fixture
def reference_policy() -> EgoAVFlowPolicy:
    policy = tiny_policy()
    missing, unexpected = policy.load_state_dict(reference_state_dict(), strict=False)
    # Normalisation statistics and the training-noise stream's seed and counter are not weights.
    not_weights = ("stats.", "noise_seed", "optimizer_steps")
    assert not unexpected and all(k.startswith(not_weights) for k in missing), (missing, unexpected)
    return policy


def saved_layout(policy: EgoAVFlowPolicy, tensors: dict[str, torch.Tensor] | None = None) -> dict:
    """The policy's weights (or ``tensors`` named like its parameters, e.g. gradients) in the saved
    checkpoints' layout, one transformer per model, through the policy's own converter."""
    models = policy.models
    if tensors is not None:
        stacked = {
            k.removeprefix("models.net."): v for k, v in tensors.items() if k.startswith("models.net.")
        }
        states = models.net.member_states(stacked)
        return {f"models.{n}.net.{k}": v for n, state in states.items() for k, v in state.items()}
    return {f"models.{k}": v for k, v in models.member_state_dict().items()}


def test_the_saved_layout_loads_into_every_parameter(reference_policy):
    """Every parameter of the policy is filled by a checkpoint of the saved layout (none left at init),
    and converting back gives that checkpoint's tensors."""
    state = reference_state_dict()
    assert not any(k.startswith("models.") for k in reference_policy.models.members.state_dict())
    back = saved_layout(reference_policy)
    assert sorted(back) == sorted(state), "a weight of the saved layout is not converted"
    for key in back:
        assert torch.equal(back[key], state[key]), key
    # Every stacked parameter is filled: its numel equals that of the saved tensors it holds.
    assert sum(p.numel() for p in reference_policy.models.parameters()) == sum(
        v.numel() for v in state.values()
    )


def test_training_loss_and_gradients_match_the_reference(reference_policy):
    """fp32 loss of the fixed batch, seeds and weights within 1e-5 of the reference, gradients within 1e-4
    relative (the same noise and timesteps are drawn in the same order)."""
    expected = REFERENCE["expected"]
    # In eval mode the forward draws its noise and timesteps from the global generator, as the reference
    # was recorded (training-mode forwards draw from the policy's own resumable stream instead).
    reference_policy.eval()
    torch.manual_seed(11)
    loss, info = reference_policy.forward(reference_batch(reference_policy))
    loss.backward()
    assert loss.item() == pytest.approx(expected["loss"], abs=1e-5)
    for key in ("loss_robot", "loss_flow", "loss_view"):
        assert info[key] == pytest.approx(expected[key], abs=1e-5), key
    grads = saved_layout(reference_policy, {k: p.grad for k, p in reference_policy.named_parameters()})
    for key in GRAD_KEYS:
        assert grads[key].norm().item() == pytest.approx(expected[f"grad:{key}"], rel=1e-4), key


def test_sampled_actions_match_the_reference(reference_policy):
    """DDIM chunks of pi_r, f, pi_v from a checkpoint of the saved layout equal the reference ones."""
    expected = REFERENCE["expected"]
    batch = reference_batch(reference_policy)
    reference_policy.eval()
    with torch.no_grad():
        actions = reference_policy.predict_action_chunk(
            {k: batch[k] for k in (STATE, FLOW, CAMERA_POSE)}, torch.Generator().manual_seed(0)
        )
    torch.testing.assert_close(actions[0, 0], torch.tensor(expected["actions_0_0"]), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(actions[4, 23], torch.tensor(expected["actions_4_23"]), rtol=1e-4, atol=1e-4)
    assert actions.abs().sum().item() == pytest.approx(expected["actions_abs_sum"], rel=1e-4)


def test_bf16_autocast_follows_fp32_on_a_fixed_batch(reference_policy):
    """``--policy.use_amp=true`` (accelerate's bf16 autocast): each model's loss within 0.2 % of fp32 and
    the gradients pointing the same way (cosine > 0.999). bf16 keeps 8 mantissa bits (~0.4 % per
    rounding), averaged over the loss's elements; measured here: 0.002-0.005 %."""
    batch = reference_batch(reference_policy, batch_size=16)
    reference_policy.eval()  # both forwards draw the same noise from the reseeded global generator
    results = []
    for autocast in (False, True):
        reference_policy.zero_grad()
        torch.manual_seed(11)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            loss, info = reference_policy.forward(batch)
        assert loss.dtype == torch.float32
        loss.backward()
        grads = torch.cat([p.grad.flatten() for p in reference_policy.parameters() if p.grad is not None])
        results.append((info, grads))
    (info32, grad32), (info16, grad16) = results
    for key in ("loss_robot", "loss_flow", "loss_view"):
        assert info16[key] == pytest.approx(info32[key], rel=2e-3), (key, info16[key], info32[key])
    assert torch.nn.functional.cosine_similarity(grad16, grad32, dim=0) > 0.999
    assert not torch.equal(grad16, grad32)  # autocast did run in bf16


def test_stacked_transformer_computes_each_members_network():
    """One batched pass of the stacked members (and each member alone, with its conditions encoded once)
    gives what each member's own ``DiffusionTransformer`` gives with the same weights."""
    from lerobot_egoavflow.policies.egoavflow.diffusion_transformer import StackedDiffusionTransformer

    policy = tiny_policy()
    torch.manual_seed(0)
    nets = {}
    for name, cls in (("robot", RobotPolicy), ("flow", FlowModel), ("view", ViewPolicy)):
        nets[name] = cls(policy.config, N_POINTS).net.eval()
        with torch.no_grad():
            for p in nets[name].parameters():  # the zero-initialised output layer would hide differences
                p.normal_(0.0, 0.2)
    stacked = StackedDiffusionTransformer(nets).eval()
    B, T = 4, policy.config.horizon
    g = torch.Generator().manual_seed(5)
    conditions = {k: torch.randn(B, n, d, generator=g) for k, (n, d) in stacked.condition_shapes.items()}
    samples = [torch.randn(B, T, net.out.out_features, generator=g) for net in nets.values()]
    timesteps = [torch.randint(0, 100, (B,), generator=g) for _ in nets]
    with torch.no_grad():
        expected = [
            net(x, t, {k: conditions[k] for k in net.condition_shapes})
            for net, x, t in zip(nets.values(), samples, timesteps, strict=True)
        ]
        for got, want in zip(stacked(samples, timesteps, conditions), expected, strict=True):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        for j, name in enumerate(nets):
            own = {k: conditions[k] for k in nets[name].condition_shapes}
            kv = stacked.encode_conditions(own, slice(j, j + 1))
            got = stacked([samples[j]], [timesteps[j]], None, kv, slice(j, j + 1))[0]
            torch.testing.assert_close(got, expected[j], rtol=1e-5, atol=1e-5)
    back = stacked.member_states()
    for name, net in nets.items():
        assert back[name].keys() == net.state_dict().keys()
        assert all(torch.equal(v, back[name][k]) for k, v in net.state_dict().items())


def test_a_saved_checkpoint_without_one_models_weights_is_refused():
    """Converting the saved layout needs all three models' transformers: one missing is named."""
    policy = tiny_policy()
    state = {k: v for k, v in reference_state_dict().items() if not k.startswith("models.view.")}
    with pytest.raises(ValueError, match=r"no weights for \['view'\]"):
        policy.load_state_dict(state, strict=False)
