"""The EgoAVFlow policy: config, LeRobot resolution, normalisation, models, inference and save / load."""

from __future__ import annotations

import ast
import inspect
import shutil

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors
from lerobot.processor.pipeline import DataProcessorPipeline
from lerobot_egoavflow.policies.egoavflow import (
    EgoAVFlowConfig,
    EgoAVFlowPolicy,
    make_egoavflow_pre_post_processors,
)
from lerobot_egoavflow.policies.egoavflow import configuration_egoavflow as configuration
from lerobot_egoavflow.policies.egoavflow.diffusion_transformer import Attention
from lerobot_egoavflow.policies.egoavflow.flow_model import FlowModel
from lerobot_egoavflow.policies.egoavflow.processor_egoavflow import egoavflow_normalization_stats
from policy_dataset import make_policy_dataset

from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, STATE, dataset_features

N_POINTS = 6
TINY = {"preset": "small", "hidden_dim": 32, "num_heads": 2, "device": "cpu"}


pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy") / "dataset"
    make_policy_dataset(root, n_episodes=3, n_frames=40)
    return root


def features_config(**overrides) -> EgoAVFlowConfig:
    cfg = EgoAVFlowConfig(**{**TINY, **overrides})
    cfg.input_features = {
        STATE: PolicyFeature(FeatureType.STATE, (10,)),
        FLOW: PolicyFeature(FeatureType.STATE, (N_POINTS, 4)),
        CAMERA_POSE: PolicyFeature(FeatureType.STATE, (9,)),
    }
    cfg.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (19,))}
    return cfg


def training_batch(cfg: EgoAVFlowConfig, batch_size: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s = cfg.n_obs_steps + cfg.horizon
    flow = torch.randn(batch_size, s, N_POINTS, 4, generator=g)
    flow[..., 3] = (flow[..., 3] > 0).float()
    return {
        STATE: torch.randn(batch_size, s, 10, generator=g),
        FLOW: flow,
        CAMERA_POSE: torch.randn(batch_size, s, 9, generator=g),
        ACTION: torch.randn(batch_size, cfg.horizon, 19, generator=g),
    }


def dataset_policy(root, **overrides):
    cfg = EgoAVFlowConfig(**{**TINY, **overrides})
    meta = LeRobotDataset("egoavflow/policy-test", root=root).meta
    dataset = LeRobotDataset(
        "egoavflow/policy-test", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    return policy, pre, post, dataset


# ---------------------------------------------------------------- config and LeRobot resolution
def test_config_defaults_follow_the_paper_and_public_code():
    cfg = EgoAVFlowConfig()
    assert (cfg.horizon, cfg.n_action_steps, cfg.n_obs_steps) == (24, 12, 3)
    assert (cfg.hidden_dim, cfg.num_layers, cfg.num_heads) == (512, 12, 16)
    assert (cfg.num_train_timesteps, cfg.beta_schedule, cfg.prediction_type) == (
        100,
        "squaredcos_cap_v2",
        "sample",
    )
    assert cfg.num_inference_steps == 10 and cfg.view_sampling == "svdd" and not cfg.relative_actions
    assert cfg.view_prediction_type == "epsilon"  # pi_v alone (docs/results.md)
    assert (cfg.num_candidates, cfg.svdd_eta, cfg.svdd_alpha) == (10, 1.0, 0.0)
    opt, sched = cfg.get_optimizer_preset(), cfg.get_scheduler_preset()
    assert (opt.type, opt.lr, opt.weight_decay) == ("adamw_implemented", 1e-4, 1e-2)
    assert opt.implementation == "fused"  # torch's fused AdamW kernel, on CPUs too
    assert (sched.name, sched.num_warmup_steps) == ("cosine", 500)
    small = EgoAVFlowConfig(preset="small")
    assert (small.hidden_dim, small.num_layers, small.num_heads) == configuration.MODEL_PRESETS["small"]
    assert small.get_optimizer_preset().lr == 1e-3
    assert EgoAVFlowConfig(preset="small", optimizer_lr=3e-4).get_optimizer_preset().lr == 3e-4
    assert EgoAVFlowConfig(preset="small", hidden_dim=48).hidden_dim == 48


def test_every_config_field_has_a_comment():
    source = inspect.getsource(EgoAVFlowConfig)
    lines = source.splitlines()
    tree = ast.parse(source)
    fields = [node for node in tree.body[0].body if isinstance(node, ast.AnnAssign)]
    assert len(fields) > 40
    for node in fields:
        text = " ".join(lines[node.lineno - 1 : node.end_lineno])
        assert "#" in text, f"field {node.target.id} has no comment"


@pytest.mark.parametrize(
    "overrides",
    [
        {"view_sampling": "greedy"},
        {"hidden_dim": 30, "num_heads": 4},
        {"num_layers": 3},
        {"preset": "tiny"},
        {"view_prediction_type": "v_prediction"},
    ],
)
def test_bad_config_values_are_rejected(overrides):
    with pytest.raises(ValueError):
        EgoAVFlowConfig(**overrides)


def test_lerobot_resolves_config_policy_and_processors():
    assert PreTrainedConfig.get_choice_class("egoavflow") is EgoAVFlowConfig
    assert get_policy_class("egoavflow") is EgoAVFlowPolicy
    pre, post = make_pre_post_processors(features_config(), dataset_stats=None)
    assert isinstance(pre, DataProcessorPipeline) and isinstance(post, DataProcessorPipeline)
    names = [type(step).__name__ for step in pre.steps] + [type(step).__name__ for step in post.steps]
    assert names == [
        "EgoAVFlowLivePerceptionStep",  # the rig steps (docs/deploy.md), inactive outside a rig
        "RenameObservationsProcessorStep",
        "AddBatchDimensionProcessorStep",
        "DeviceProcessorStep",
        "NormalizerProcessorStep",
        "UnnormalizerProcessorStep",
        "DeviceProcessorStep",
        "EgoAVFlowJointTargetsStep",
    ]


def test_delta_indices_give_history_future_flow_and_actions(dataset_root):
    cfg = EgoAVFlowConfig(**TINY)
    assert cfg.observation_delta_indices == list(range(-2, 25))
    assert cfg.action_delta_indices == list(range(24))
    meta = LeRobotDataset("egoavflow/policy-test", root=dataset_root).meta
    delta = resolve_delta_timestamps(cfg, meta)
    assert delta[FLOW] == [i / meta.fps for i in range(-2, 25)]
    assert delta[ACTION] == [i / meta.fps for i in range(24)]


# ---------------------------------------------------------------- feature validation
def test_missing_features_give_one_error_naming_them(tmp_path):
    features = dataset_features(N_POINTS, video=False)
    del features[FLOW], features[CAMERA_POSE]
    features[STATE] = {**features[STATE], "shape": (7,), "names": None}
    dataset = LeRobotDataset.create(
        "egoavflow/broken", 4, features, root=tmp_path / "broken", use_videos=False
    )
    for _ in range(3):
        dataset.add_frame({STATE: np.zeros(7, np.float32), ACTION: np.zeros(19, np.float32), "task": "t"})
    dataset.save_episode()
    dataset.finalize()
    with pytest.raises(ValueError) as err:
        make_policy(EgoAVFlowConfig(**TINY), ds_meta=dataset.meta)
    message = str(err.value)
    assert "'observation.flow' is missing" in message
    assert "'observation.camera_pose' is missing" in message
    assert "'observation.state' has shape (7,), expected (10,)" in message


def test_view_policy_alone_can_predict_epsilon():
    """``view_prediction_type`` sets pi_v's network output (training target and samplers) only."""

    def kinds(policy):
        return {
            name: (
                m.prediction_type,
                m.train_scheduler.config.prediction_type,
                m.sample_scheduler.config.prediction_type,
            )
            for name, m in policy.models.items()
        }

    same = {name: ("sample",) * 3 for name in ("robot", "flow", "view")}
    assert kinds(EgoAVFlowPolicy(features_config(view_prediction_type=None))) == same  # prediction_type
    policy = EgoAVFlowPolicy(features_config())
    assert kinds(policy) == {**same, "view": ("epsilon",) * 3}
    view = policy.models["view"]
    view.net.forward = lambda noisy, t, conditions: torch.zeros_like(noisy)  # loss = mean(target^2)
    x0 = torch.full((64, view.config.horizon, view.sample_dim), 5.0)
    conditions = {k: torch.zeros(64, *shape) for k, shape in view.net.condition_shapes.items()}
    torch.manual_seed(0)
    assert view.loss(x0, conditions).mean().item() == pytest.approx(1.0, abs=0.1)  # the noise, not x0 (25)


def test_training_batch_without_history_is_rejected():
    cfg = features_config()
    policy = EgoAVFlowPolicy(cfg)
    batch = {k: v[:, 0] if k != ACTION else v for k, v in training_batch(cfg).items()}
    with pytest.raises(ValueError, match="delta timestamps"):
        policy.forward(batch)


# ---------------------------------------------------------------- normalisation
def test_flow_indicator_is_never_normalised_and_xyz_uses_pooled_stats(dataset_root):
    policy, pre, post, dataset = dataset_policy(dataset_root)
    raw = torch.utils.data.default_collate([dataset[i] for i in (0, 17, 50)])
    out = pre(dict(raw))
    assert torch.equal(out[FLOW][..., 3], raw[FLOW][..., 3])
    assert set(raw[FLOW][..., 3].unique().tolist()) <= {0.0, 1.0}
    # x, y, z: brute-force mean and std over every point of every frame.
    all_points = torch.stack([torch.as_tensor(dataset.hf_dataset[i][FLOW]) for i in range(len(dataset))])
    xyz = all_points[..., :3].reshape(-1, 3).double()
    expected = (raw[FLOW][..., :3].double() - xyz.mean(0)) / xyz.std(0, correction=0)
    torch.testing.assert_close(out[FLOW][..., :3].double(), expected, atol=1e-4, rtol=1e-4)
    # The policy's buffers hold the same statistics (the reward unnormalises with them).
    torch.testing.assert_close(policy.stats.unnormalize(out[FLOW], FLOW), raw[FLOW], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(post(out[ACTION]), raw[ACTION], atol=1e-5, rtol=1e-5)


def test_per_point_flow_stats_are_pooled_like_the_samples():
    rng = np.random.default_rng(0)
    samples = rng.normal([0.1, -0.2, 0.3, 0.5], [0.05, 0.1, 0.2, 0.5], size=(200, N_POINTS, 4))
    samples[:, :, :3] += rng.normal(0, 0.1, (1, N_POINTS, 3))  # per-point offsets
    per_point = {FLOW: {"mean": samples.mean(0), "std": samples.std(0)}}
    pooled = egoavflow_normalization_stats(per_point)[FLOW]
    np.testing.assert_allclose(pooled["mean"][:3], samples[..., :3].reshape(-1, 3).mean(0), rtol=1e-5)
    np.testing.assert_allclose(pooled["std"][:3], samples[..., :3].reshape(-1, 3).std(0), rtol=1e-5)
    assert (pooled["mean"][3], pooled["std"][3]) == (0.0, 1.0)
    floored = egoavflow_normalization_stats(
        {STATE: {"mean": np.zeros(10), "std": np.zeros(10)}}, min_std=0.05
    )
    np.testing.assert_array_equal(floored[STATE]["std"], np.full(10, 0.05, np.float32))


# ---------------------------------------------------------------- backbone
def test_layers_cycle_through_the_condition_groups():
    cfg = features_config(num_layers=5)
    model = FlowModel(cfg, N_POINTS)
    batch = training_batch(cfg)
    h = cfg.n_obs_steps
    conditions = FlowModel.conditions(
        batch[FLOW][:, :h], batch[STATE][:, :h], batch[CAMERA_POSE][:, :h], batch[ACTION][..., :10]
    )
    seen = []
    hooks = [
        block.cross_attn.register_forward_hook(lambda m, args, out: seen.append(args[1]))
        for block in model.net.blocks
    ]
    model.net(torch.randn(3, cfg.horizon, 4 * N_POINTS), torch.tensor([1, 50, 99]), conditions)
    for hook in hooks:
        hook.remove()
    net = model.net
    groups = [
        net.condition_norm(net.condition_in[k](conditions[k]) + net.condition_pos[k]) for k in conditions
    ]
    assert list(conditions) == ["flow", "proprio", "view", "action"]
    for i, context in enumerate(seen):
        torch.testing.assert_close(context, groups[i % 4])


def test_attention_normalises_queries_and_keys():
    torch.manual_seed(0)
    attn = Attention(32, 4)
    x, context = torch.randn(2, 5, 32), torch.randn(2, 7, 32)
    before = attn(x, context)
    with torch.no_grad():  # RMSNorm makes the attention logits blind to the scale of q and k
        attn.to_q.weight.mul_(7.0)
        attn.to_q.bias.mul_(7.0)
        attn.to_kv.weight[:32].mul_(0.2)
        attn.to_kv.bias[:32].mul_(0.2)
    torch.testing.assert_close(attn(x, context), before, atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------- training
def test_forward_sums_and_logs_the_three_losses():
    cfg = features_config()
    policy = EgoAVFlowPolicy(cfg)
    torch.manual_seed(0)
    loss, info = policy.forward(training_batch(cfg))
    assert set(info) == {"loss_robot", "loss_flow", "loss_view"}
    assert loss.item() == pytest.approx(sum(info.values()), rel=1e-5)
    per_sample, _ = policy.forward(training_batch(cfg), reduction="none")
    assert per_sample.shape == (3,)


def test_training_noise_comes_from_the_policy_seed_and_step_not_the_global_stream():
    """A training forward's noise depends on the policy's ``noise_seed`` and ``optimizer_steps`` (saved with
    its weights) alone, and leaves the global generator as it was: what makes a resume exact."""
    cfg = features_config()
    batch = training_batch(cfg)
    policies = []
    for _ in range(2):
        torch.manual_seed(0)  # the same weights and noise_seed
        policies.append(EgoAVFlowPolicy(cfg))
    a, b = policies
    torch.manual_seed(5)
    state = torch.get_rng_state()
    loss_a = a.forward(batch)[0]
    assert torch.equal(torch.get_rng_state(), state)
    torch.manual_seed(99)
    assert torch.equal(b.forward(batch)[0], loss_a)
    for p in policies:
        p.update()
    assert int(a.optimizer_steps) == 1 and {"noise_seed", "optimizer_steps"} <= set(a.state_dict())
    after_a, after_b = a.forward(batch)[0], b.forward(batch)[0]
    assert torch.equal(after_a, after_b) and not torch.equal(after_a, loss_a)


def test_flow_and_view_models_see_ground_truth_actions_while_training(monkeypatch):
    cfg = features_config()
    policy = EgoAVFlowPolicy(cfg)
    batch = training_batch(cfg)
    seen = {}
    original = policy.models.losses  # the three models' losses in one batched pass

    def spy(x0, conditions, valid):
        seen.update(conditions)
        return original(x0, conditions, valid)

    monkeypatch.setattr(policy.models, "losses", spy)
    policy.forward(batch)
    assert [k for k in policy.models["flow"].net.condition_shapes] == ["flow", "proprio", "view", "action"]
    assert "action" in policy.models["view"].net.condition_shapes
    torch.testing.assert_close(seen["action"], batch[ACTION][..., :10])


def test_ema_follows_diffusers_decay_schedule():
    cfg = features_config(ema_power=0.75)
    policy = EgoAVFlowPolicy(cfg)
    p_model = next(policy.models.parameters())
    p_ema = next(policy.ema.module.parameters())
    with torch.no_grad():
        p_model.fill_(1.0)
    policy.update()  # first update copies
    assert torch.all(p_ema == 1.0)
    with torch.no_grad():
        p_model.fill_(3.0)
    policy.update()
    decay = 1.0 - 2.0**-0.75
    torch.testing.assert_close(p_ema, torch.full_like(p_ema, decay * 1.0 + (1 - decay) * 3.0))
    assert not any(p.requires_grad for p in policy.ema.parameters())
    assert {id(p) for p in policy.get_optim_params()} == {id(p) for p in policy.models.parameters()}


# ---------------------------------------------------------------- inference
def test_predict_chains_the_models_and_keeps_the_plan(monkeypatch):
    cfg = features_config(view_sampling="prior")
    policy = EgoAVFlowPolicy(cfg).eval()
    batch = training_batch(cfg)
    seen = {}
    for name in ("flow", "view"):
        model = policy._inference_models()[name]
        original = model.sample

        def spy(conditions, generator=None, _name=name, _original=original, **kw):
            seen[_name] = conditions["action"]
            return _original(conditions, generator, **kw)

        monkeypatch.setattr(model, "sample", spy)
    actions = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (3, cfg.horizon, 19)
    torch.testing.assert_close(seen["flow"], actions[..., :10])
    torch.testing.assert_close(seen["view"], actions[..., :10])
    plan = policy.last_plan
    assert plan.future_flow.shape == (3, cfg.horizon, N_POINTS, 4)
    torch.testing.assert_close(plan.actions, policy.stats.unnormalize(actions, ACTION))
    torch.testing.assert_close(plan.viewpoints, plan.actions[..., 10:])
    assert plan.candidates is None and plan.view_sampling == "prior"


def test_select_action_replans_every_n_action_steps(monkeypatch):
    cfg = features_config(view_sampling="prior")
    policy = EgoAVFlowPolicy(cfg).eval()
    calls = []
    original = policy.predict_action_chunk

    def counting(batch, generator=None):
        calls.append({k: v.clone() for k, v in batch.items()})
        return original(batch, generator)

    monkeypatch.setattr(policy, "predict_action_chunk", counting)
    H = cfg.n_action_steps
    frames = training_batch(cfg, batch_size=2)
    executed = []
    for step in range(2 * H + 1):
        obs = {
            STATE: frames[STATE][:, step],
            FLOW: frames[FLOW][:, step],
            CAMERA_POSE: frames[CAMERA_POSE][:, step],
        }
        executed.append(policy.select_action(obs))
        if step == 0:
            first_chunk = policy.last_plan.actions
    assert len(calls) == 3
    assert executed[0].shape == (2, 19)
    torch.testing.assert_close(
        policy.stats.unnormalize(torch.stack(executed[:H], 1), ACTION), first_chunk[:, :H]
    )
    # The second plan sees the last h observations (steps H-2, H-1, H).
    torch.testing.assert_close(calls[1][STATE], frames[STATE][:, H - 2 : H + 1])
    policy.reset()
    assert len(policy._queues[ACTION]) == 0 and len(policy._queues[STATE]) == 0


@pytest.mark.parametrize("relative", [False, True])
def test_zero_samples_decode_to_the_mean_or_to_the_current_pose(relative, monkeypatch):
    cfg = features_config(view_sampling="prior", relative_actions=relative)
    policy = EgoAVFlowPolicy(cfg).eval()
    policy.stats.observation_state_std = torch.linspace(0.5, 2.0, 10)
    policy.stats.observation_camera_pose_mean = torch.linspace(-1.0, 1.0, 9)
    policy.stats.action_mean = torch.linspace(-0.3, 0.3, 19)
    policy.stats.action_std = torch.linspace(0.2, 0.8, 19)
    monkeypatch.setattr(policy.models["robot"], "sample", lambda c, g=None: torch.zeros(3, 24, 10))
    monkeypatch.setattr(policy.models["flow"], "sample", lambda c, g=None: torch.zeros(3, 24, 4 * N_POINTS))
    monkeypatch.setattr(policy.models["view"], "sample", lambda c, g=None: torch.zeros(3, 24, 9))
    batch = training_batch(cfg)
    policy.predict_action_chunk(batch)
    actions = policy.last_plan.actions
    mean = policy.stats.mean(ACTION)
    if not relative:
        torch.testing.assert_close(actions, mean.expand_as(actions))
    else:
        current_gripper = policy.stats.unnormalize(batch[STATE][:, 2], STATE)
        current_camera = policy.stats.unnormalize(batch[CAMERA_POSE][:, 2], CAMERA_POSE)
        torch.testing.assert_close(actions[:, :, :9], current_gripper[:, None, :9].expand(-1, 24, -1))
        torch.testing.assert_close(actions[:, :, 9], mean[9].expand(3, 24))  # the command stays absolute
        torch.testing.assert_close(actions[:, :, 10:], current_camera[:, None].expand(-1, 24, -1))


def _target_reward(target_m3: np.ndarray):
    """A stand-in for the visibility reward: closeness of the camera to a point, and its terms."""

    def builder(query_points_btn3, gripper_bt10):
        assert query_points_btn3.shape[-1] == 3 and gripper_bt10.shape[-1] == 10

        def score(camera_bmt9):
            r = -np.linalg.norm(camera_bmt9[..., :3] - target_m3, axis=-1).mean(-1)
            return r, {"distance": -r}

        return score

    return builder


def test_svdd_mode_prefers_high_reward_viewpoints_and_keeps_candidates():
    pytest.importorskip("lerobot_egoavflow.planning.svdd_sampler")
    target = np.array([0.5, 0.5, 0.5])
    gains = []
    for seed in range(3):
        rewards = {}
        for mode in ("prior", "svdd"):
            # Untrained x0 networks (zero-initialised output) return the mean for every candidate;
            # epsilon prediction keeps an untrained policy's candidates apart.
            cfg = features_config(
                view_sampling=mode, ddim_eta=1.0, inpaint_first_pose=False, prediction_type="epsilon"
            )
            torch.manual_seed(seed)
            policy = EgoAVFlowPolicy(cfg).eval()
            policy.planner.reward_builder = _target_reward(target)
            batch = training_batch(cfg, batch_size=2, seed=seed)
            policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(seed))
            cams = policy.last_plan.viewpoints.double().numpy()
            rewards[mode] = -np.linalg.norm(cams[..., :3] - target, axis=-1).mean()
        gains.append(rewards["svdd"] - rewards["prior"])
        plan = policy.last_plan
        K, M = cfg.num_inference_steps, cfg.num_candidates
        assert plan.candidates.shape == (K, 2, M, cfg.horizon, 9)
        assert plan.candidate_rewards.shape == (K, 2, M) and plan.chosen.shape == (K, 2)
        best = plan.candidate_rewards.argmax(-1)
        assert torch.equal(plan.chosen, best)  # alpha = 0: argmax
        assert set(plan.reward_terms) == {"distance"}
        torch.testing.assert_close(plan.reward, -plan.reward_terms["distance"])
    assert min(gains) > 0, gains


def test_settings_changed_on_a_policy_reach_its_ema_weights():
    """The EMA copy samples at inference; a setting changed on the policy's config after construction
    (as the benchmark switches view_sampling, or a user raises num_candidates) must reach it."""
    cfg = features_config(view_sampling="svdd", prediction_type="epsilon", ddim_eta=1.0)
    assert cfg.use_ema and cfg.num_candidates != 3
    policy = EgoAVFlowPolicy(cfg)
    policy.update()  # the EMA weights now serve inference
    policy.eval()
    policy.planner.reward_builder = _target_reward(np.array([0.5, 0.5, 0.5]))
    policy.config.num_candidates = 3
    policy.predict_action_chunk(training_batch(cfg, batch_size=2), generator=torch.Generator().manual_seed(0))
    assert policy.last_plan.candidates.shape[:3] == (cfg.num_inference_steps, 2, 3)


def test_svdd_inpaints_the_current_camera_pose():
    pytest.importorskip("lerobot_egoavflow.planning.svdd_sampler")
    cfg = features_config(num_candidates=3)
    policy = EgoAVFlowPolicy(cfg).eval()
    policy.planner.reward_builder = _target_reward(np.zeros(3))
    batch = training_batch(cfg, batch_size=2)
    policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    current = policy.stats.unnormalize(batch[CAMERA_POSE][:, cfg.n_obs_steps - 1], CAMERA_POSE)
    torch.testing.assert_close(policy.last_plan.viewpoints[:, 0], current, atol=1e-5, rtol=1e-5)


def test_svdd_with_the_visibility_reward_and_robot_mesh(dataset_root):
    pytest.importorskip("lerobot_egoavflow.planning.svdd_sampler")
    pytest.importorskip("lerobot_egoavflow.planning.visibility_reward")
    policy, pre, _, dataset = dataset_policy(dataset_root, num_candidates=4, num_inference_steps=3)
    policy.eval()
    batch = pre(torch.utils.data.default_collate([dataset[i] for i in (5, 60)]))
    policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    plan = policy.last_plan
    assert set(plan.reward_terms) == {"vis", "close", "margin", "safe"}
    assert torch.all((plan.reward_terms["vis"] >= 0) & (plan.reward_terms["vis"] <= 1))
    assert torch.all(plan.candidate_rewards[-1].max(-1).values >= plan.candidate_rewards[-1].min(-1).values)


def test_depth_observations_build_the_scene_mesh():
    pytest.importorskip("lerobot_egoavflow.planning.scene_reconstruction")
    pytest.importorskip("skimage")
    from lerobot_egoavflow.features import DEPTH
    from lerobot_egoavflow.geometry.pose_vector import camera_pose9_from_transform
    from lerobot_egoavflow.geometry.se3 import make_transform

    cfg = features_config(
        camera_width=64, camera_height=48, camera_fx=60.0, camera_fy=60.0, camera_cx=31.5, camera_cy=23.5
    )
    policy = EgoAVFlowPolicy(cfg)
    T_marker_cam = make_transform(np.eye(3), np.array([0.0, 0.0, -0.4]))  # looking down +z at the table z = 0
    pose = torch.as_tensor(camera_pose9_from_transform(T_marker_cam), dtype=torch.float32)[None]
    policy._observe_depth({DEPTH: torch.full((1, 1, 48, 64), 0.4), CAMERA_POSE: pose})
    mesh = policy.current_scene_mesh(0)
    assert mesh is not None and len(mesh.faces) > 0
    np.testing.assert_allclose(np.median(mesh.vertices[:, 2]), 0.0, atol=0.01)
    known = object()
    policy.set_scene_mesh(known)
    assert policy.current_scene_mesh(0) is known


# ---------------------------------------------------------------- save / load
@pytest.mark.parametrize("mode", [pytest.param("prior", marks=pytest.mark.slow), "svdd"])  # prior: ~3 s
def test_save_and_load_round_trip_gives_identical_actions(dataset_root, tmp_path, mode):
    if mode == "svdd":
        pytest.importorskip("lerobot_egoavflow.planning.svdd_sampler")
    policy, pre, post, dataset = dataset_policy(dataset_root, view_sampling=mode, num_candidates=3)
    torch.manual_seed(0)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    batch = pre(torch.utils.data.default_collate([dataset[i] for i in range(0, 40, 5)]))
    for _ in range(3):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
    policy.save_pretrained(tmp_path / "model")
    pre.save_pretrained(tmp_path / "model")
    post.save_pretrained(tmp_path / "model")
    loaded = EgoAVFlowPolicy.from_pretrained(tmp_path / "model")
    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path / "model"))
    policy.eval()
    for p in (policy, loaded):
        p.planner.reward_builder = _target_reward(np.array([0.0, -0.5, -0.5]))
    raw = torch.utils.data.default_collate([dataset[i] for i in (3, 44)])
    a = post(policy.predict_action_chunk(pre(dict(raw)), generator=torch.Generator().manual_seed(7)))
    b = post2(loaded.predict_action_chunk(pre2(dict(raw)), generator=torch.Generator().manual_seed(7)))
    assert torch.equal(a, b)
    assert int(loaded.ema.n_averaged) == 3
    torch.testing.assert_close(loaded.stats.std(FLOW), policy.stats.std(FLOW))
    shutil.rmtree(tmp_path / "model")


def test_processor_factory_is_importable_by_name():
    pre, post = make_egoavflow_pre_post_processors(features_config())
    assert pre.name == "policy_preprocessor" and post.name == "policy_postprocessor"


def test_cached_condition_denoiser_matches_the_plain_network():
    """Conditions encoded once (keys / values shared by each row's candidates) give the network's output."""
    cfg = features_config(view_sampling="svdd")
    from lerobot_egoavflow.policies.egoavflow.view_policy import ViewPolicy

    model = ViewPolicy(cfg, N_POINTS).eval()
    with torch.no_grad():
        for p in model.parameters():  # the zero-initialised output layer would hide any difference
            p.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(p.numel()))
    batch = training_batch(cfg, batch_size=2)
    h, M = cfg.n_obs_steps, 4
    conditions = ViewPolicy.conditions(
        batch[FLOW][:, :h], batch[CAMERA_POSE][:, :h], batch[ACTION][:, :, :10]
    )
    repeated = {k: c.repeat_interleave(M, dim=0) for k, c in conditions.items()}
    x = torch.randn(2 * M, cfg.horizon, 9, generator=torch.Generator().manual_seed(1))
    t = torch.tensor([90, 90, 90, 90, 30, 30, 30, 30])
    with torch.no_grad():
        expected = model.net(x, t, repeated)
        torch.testing.assert_close(model.denoiser(conditions, repeats=M)(x, t), expected)
        # Identical candidates (SVDD's first step) are computed once and repeated.
        same = x[::M].repeat_interleave(M, dim=0)
        torch.testing.assert_close(
            model.denoiser(conditions, repeats=M)(same, t), model.net(same, t, repeated)
        )
        torch.testing.assert_close(
            model.denoiser(conditions)(x[:2], t[::M]), model.net(x[:2], t[::M], conditions)
        )


def svdd_policy_over_a_board(dataset_root):
    """A tiny SVDD policy (3 candidates, 2 denoising steps) whose scene mesh is a 40 cm board."""
    pytest.importorskip("lerobot_egoavflow.planning.visibility_reward")
    import trimesh

    # epsilon: an untrained x0 network plans one constant pose, a degenerate plan for these checks
    policy, pre, _, dataset = dataset_policy(
        dataset_root, num_candidates=3, num_inference_steps=2, prediction_type="epsilon"
    )
    policy.eval()
    policy.set_scene_mesh(trimesh.creation.box([0.4, 0.4, 0.02]))
    return policy, pre, dataset


def test_svdd_replans_reuse_the_scene_bvh_and_warm_start_ik(dataset_root):
    policy, pre, dataset = svdd_policy_over_a_board(dataset_root)
    batch = pre(torch.utils.data.default_collate([dataset[i] for i in (5, 60)]))
    policy.predict_action_chunk(dict(batch), generator=torch.Generator().manual_seed(0))
    scenes = [reward._scene for reward in policy.planner._rewards]
    assert len(scenes) == 2 and all(scene is not None for scene in scenes)
    first_solutions = [q.copy() for _, q in policy.planner._ik_warm_start]
    starts = []
    original = policy.planner._kinematics.inverse

    def spy(goals, q_init_bd=None, **kwargs):
        starts.append(q_init_bd)
        return original(goals, q_init_bd=q_init_bd, **kwargs)

    policy.planner._kinematics.inverse = spy
    policy.predict_action_chunk(dict(batch), generator=torch.Generator().manual_seed(0))
    assert [reward._scene for reward in policy.planner._rewards] == scenes  # same objects: not rebuilt
    # The same plan again: every goal starts from its own previous solution.
    assert len(starts) == 2
    for q_init, q_first in zip(starts, first_solutions, strict=True):
        np.testing.assert_array_equal(q_init, q_first)


@pytest.mark.slow  # six SVDD plans with the robot mesh's IK (~3 s)
def test_svdd_plans_do_not_depend_on_the_episodes_before(dataset_root):
    """After ``reset()`` a replan is a function of its inputs and generator: the robot mesh's IK
    restarts do not carry a random stream over from earlier episodes."""
    policy, pre, dataset = svdd_policy_over_a_board(dataset_root)
    batch = pre(torch.utils.data.default_collate([dataset[i] for i in (5, 60)]))
    other = pre(torch.utils.data.default_collate([dataset[i] for i in (20, 90)]))

    def plan_of(b, seed=0):
        policy.predict_action_chunk(dict(b), generator=torch.Generator().manual_seed(seed))
        # The arm's IK solutions along the plan (the robot mesh the reward casts against), then the
        # candidates' rewards at every denoising step.
        return [
            q.copy() for _, q in policy.planner._ik_warm_start
        ], policy.last_plan.candidate_rewards.clone()

    policy.reset()
    first_q, first_rewards = plan_of(batch)
    for seed in (1, 2):  # another episode in between
        policy.reset()
        plan_of(other, seed)
        plan_of(other, seed + 10)
    policy.reset()
    again_q, again_rewards = plan_of(batch)
    for q, q_first in zip(again_q, first_q, strict=True):
        np.testing.assert_array_equal(q, q_first)
    torch.testing.assert_close(again_rewards, first_rewards, rtol=0, atol=0)
