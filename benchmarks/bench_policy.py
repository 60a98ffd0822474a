"""EgoAVFlow policy benchmark: training speed, data loading with and without video, inference latency.

Figures, all measured in this run on the same synthetic data (``tests/policy_dataset.py``):

1. training steps/s of the ``small`` and ``default`` presets next to LeRobot's built-in ``diffusion``
   policy (state + flow as its environment state, no images) with U-Net widths picked to match the
   parameter count; prints the ratio EgoAVFlow / diffusion;
2. data-loader samples/s for the EgoAVFlow training dataset without video, with a 640 x 480 video
   (as ``lerobot-train`` builds it: no frame decoded), and LeRobot's plain dataset on the video
   (27 frames decoded per sample); target: the video costs under 10 %;
3. ``select_action`` latency with ``prior`` view sampling: one replan and the mean over H steps.

Usage: ``python benchmarks/bench_policy.py [--threads 2] [--device cpu|cuda]``.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets import factory
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig
from policy_dataset import make_policy_dataset

from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, STATE

REPO_ID = "egoavflow/bench"
KEYS = (STATE, FLOW, CAMERA_POSE, ACTION)
ENV_STATE = "observation.environment_state"


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def steps_per_second(policy, batch, steps: int, device: str, rounds: int = 3) -> float:
    """Training steps/s, best of ``rounds`` rounds of ``steps`` steps (the CPU is shared)."""
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    policy.train()

    def step():
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if hasattr(policy, "update"):
            policy.update()

    step()  # warm-up
    best = 0.0
    for _ in range(rounds):
        sync(device)
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        sync(device)
        best = max(best, steps / (time.perf_counter() - t0))
    return best


def diffusion_like(cfg: EgoAVFlowConfig, target_params: int, device: str) -> DiffusionPolicy:
    """LeRobot's diffusion policy on state + flow with the U-Net width closest to ``target_params``."""
    from lerobot.configs import FeatureType, PolicyFeature

    best = None
    for width in (8, 16, 32, 64, 96, 128, 192, 256, 384, 512):
        dcfg = DiffusionConfig(
            n_obs_steps=cfg.n_obs_steps,
            horizon=cfg.horizon,
            n_action_steps=cfg.n_action_steps,
            down_dims=(width, 2 * width, 4 * width),
            diffusion_step_embed_dim=min(128, 2 * width),
            device=device,
        )
        dcfg.input_features = {
            STATE: PolicyFeature(FeatureType.STATE, (10,)),
            ENV_STATE: PolicyFeature(FeatureType.ENV, (4 * cfg.n_points,)),
        }
        dcfg.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (19,))}
        policy = DiffusionPolicy(dcfg)
        gap = abs(n_params(policy) - target_params)
        if best is None or gap < best[0]:
            best = (gap, policy)
    return best[1].to(device)


def bench_training(bank, dataset_meta, device: str) -> None:
    print("\n== training steps/s (same batches; diffusion: state + flow as environment state)")
    for preset, batch_size, steps in (("small", 32, 5), ("default", 8, 1)):
        cfg = EgoAVFlowConfig(preset=preset, device=device, view_sampling="prior")
        policy = make_policy(cfg, ds_meta=dataset_meta)
        idx = torch.randint(0, len(bank[STATE]), (batch_size,), generator=torch.Generator().manual_seed(0))
        batch = {k: bank[k][idx].to(device) for k in KEYS}
        ours = steps_per_second(policy, batch, steps, device)
        baseline = diffusion_like(cfg, n_params(policy), device)
        h = cfg.n_obs_steps
        dbatch = {
            STATE: batch[STATE][:, :h],
            ENV_STATE: batch[FLOW][:, :h].flatten(2),
            ACTION: batch[ACTION],
            "action_is_pad": torch.zeros(batch[ACTION].shape[:2], dtype=torch.bool, device=device),
        }
        theirs = steps_per_second(baseline, dbatch, steps, device)
        print(
            f"{preset:>8} (batch {batch_size}): egoavflow {n_params(policy) / 1e6:6.2f} M params "
            f"{ours:7.2f} steps/s | diffusion {n_params(baseline) / 1e6:6.2f} M params {theirs:7.2f} steps/s"
            f" | ratio {ours / theirs:.2f}"
        )
        del policy, baseline


def loader_rate(dataset, n_samples: int) -> float:
    """Samples/s of one pass over the same ``n_samples`` random samples (batch 8, no workers)."""
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0)).tolist()
    order = (order * (n_samples // len(order) + 1))[:n_samples]
    loader = torch.utils.data.DataLoader(dataset, batch_size=8, sampler=order, num_workers=0)
    t0 = time.perf_counter()
    seen = sum(len(batch[STATE]) for batch in loader)
    return seen / (time.perf_counter() - t0)


def bench_loading(root_plain: Path, root_video: Path, n_samples: int, rounds: int = 3) -> None:
    print(f"\n== data loader samples/s (num_workers=0, batch 8, best of {rounds} interleaved rounds)")
    policy_cfg = EgoAVFlowConfig(preset="small", device="cpu")

    def training_dataset(root: Path):
        return factory.make_dataset(
            TrainPipelineConfig(DatasetConfig(REPO_ID, root=str(root)), policy=policy_cfg)
        )

    plain, video = training_dataset(root_plain), training_dataset(root_video)
    meta = LeRobotDataset(REPO_ID, root=root_video).meta
    trap = LeRobotDataset(
        REPO_ID, root=root_video, delta_timestamps=factory.resolve_delta_timestamps(policy_cfg, meta)
    )
    for dataset in (plain, video, trap):
        dataset[0]  # warm-up (opens files, decoders)
    without = with_video = 0.0
    for _ in range(rounds):
        without = max(without, loader_rate(plain, n_samples))
        with_video = max(with_video, loader_rate(video, n_samples))
    decoded = loader_rate(trap, max(16, n_samples // 8))
    print(f"egoavflow training dataset, no video in the dataset : {without:8.1f} samples/s")
    print(
        f"egoavflow training dataset, 640x480 video           : {with_video:8.1f} samples/s"
        f" (video costs {100 * (1 - with_video / without):+.1f} %, target < 10 %)"
    )
    print(
        f"plain LeRobotDataset, video decoded (27 frames)     : {decoded:8.1f} samples/s"
        f" ({without / decoded:.1f}x slower than without video)"
    )


def bench_inference(bank, dataset_meta, device: str) -> None:
    print("\n== select_action latency, prior view sampling (batch 1)")
    for preset in ("small", "default"):
        cfg = EgoAVFlowConfig(preset=preset, device=device, view_sampling="prior")
        policy = make_policy(cfg, ds_meta=dataset_meta).eval()
        obs = {k: bank[k][:1, cfg.n_obs_steps - 1].to(device) for k in (STATE, FLOW, CAMERA_POSE)}
        policy.select_action(dict(obs))  # warm-up
        policy.reset()
        times = []
        for _ in range(cfg.n_action_steps):
            sync(device)
            t0 = time.perf_counter()
            policy.select_action(dict(obs))
            sync(device)
            times.append(time.perf_counter() - t0)
        print(
            f"{preset:>8}: replan (pi_r -> f -> pi_v, {cfg.num_inference_steps} DDIM steps each) "
            f"{1e3 * times[0]:8.1f} ms | mean over H={cfg.n_action_steps} steps "
            f"{1e3 * sum(times) / len(times):8.1f} ms"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--loader-samples", type=int, default=96, help="samples read per loader figure")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    logging.disable(logging.WARNING)
    tmp = Path(tempfile.mkdtemp(prefix="bench_policy_"))
    try:
        print(f"device {args.device}, {args.threads} CPU threads; writing the synthetic datasets ...")
        root_plain, root_video = tmp / "plain", tmp / "video"
        make_policy_dataset(root_plain, n_episodes=4, n_frames=48, repo_id=REPO_ID)
        make_policy_dataset(
            root_video, n_episodes=4, n_frames=48, video=True, image_hw=(480, 640), repo_id=REPO_ID
        )
        cfg = EgoAVFlowConfig(preset="small", device="cpu")
        meta = LeRobotDataset(REPO_ID, root=root_plain).meta
        dataset = LeRobotDataset(
            REPO_ID, root=root_plain, delta_timestamps=factory.resolve_delta_timestamps(cfg, meta)
        )
        policy = make_policy(cfg, ds_meta=dataset.meta)
        preprocessor, _ = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
        samples = torch.utils.data.default_collate([dataset[i] for i in range(len(dataset))])
        bank = preprocessor({k: samples[k] for k in KEYS})
        bank = {k: bank[k].cpu() for k in KEYS}
        del policy
        bench_loading(root_plain, root_video, args.loader_samples)
        bench_inference(bank, dataset.meta, args.device)
        bench_training(bank, dataset.meta, args.device)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
