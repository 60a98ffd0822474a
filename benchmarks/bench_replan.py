"""SVDD's cost over plain DDIM for the view policy pi_v, and the full replan latency, measured in one run.

1. pi_v alone: SVDD against plain DDIM (target <= 1.3x).

SVDD runs one forward pass of batch ``B * M`` per DDIM step where plain DDIM runs one of batch ``B``,
plus M reward evaluations per step. The denoiser is the project's pi_v transformer
(``lerobot_egoavflow.policies.egoavflow.view_policy.ViewPolicy``, untrained weights: the cost does
not depend on them) at the ``small`` and ``default`` presets, or a transformer stand-in of the same
size when the policy package cannot be built. The reward is the real visibility reward on the
``bench_reward`` scene (M = 10, K = 10, J = 5 by default).

2. The full replan (``EgoAVFlowPolicy.predict_action_chunk``: pi_r, then f, then pi_v with the robot
   posed by IK and the ``bench_reward`` scene as occluders) with ``view_sampling="svdd"`` against
   ``"prior"``, on a synthetic dataset's statistics (untrained weights), per preset.

Run: ``python benchmarks/bench_replan.py [--presets small default] [--threads 2] [--device cpu]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from diffusers import DDIMScheduler
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_reward import make_problem

from lerobot_egoavflow.geometry import D435_COLOR
from lerobot_egoavflow.planning.svdd_sampler import ddim_sample, svdd_sample
from lerobot_egoavflow.planning.visibility_reward import RewardConfig, VisibilityReward

PRESETS = {"small": (64, 4, 4), "default": (512, 12, 16)}


class StandInDenoiser(nn.Module):
    """Cross-attention transformer of pi_v's size (self-attention over the T samples, cross-attention
    to the condition tokens), used only when the policy package is unavailable."""

    def __init__(self, dim: int, layers: int, heads: int, horizon: int, n_cond: int):
        super().__init__()
        self.inp = nn.Linear(9, dim)
        self.t_embed = nn.Embedding(1000, dim)
        self.cond = nn.Parameter(torch.randn(1, n_cond, dim) * 0.02)
        layer = nn.TransformerDecoderLayer(
            dim, heads, 4 * dim, dropout=0.0, batch_first=True, norm_first=True
        )
        self.net = nn.TransformerDecoder(layer, layers)
        self.out = nn.Linear(dim, 9)

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        h = self.inp(x) + self.t_embed(t)[:, None]
        return self.out(self.net(h, self.cond.expand(len(x), -1, -1)))


def build_view_denoiser(preset: str, horizon: int, n_points: int, n_obs: int, device):
    """``(make_denoiser(repeats) -> denoiser, scheduler, description)``."""
    try:
        from lerobot_egoavflow.policies.egoavflow.configuration_egoavflow import EgoAVFlowConfig
        from lerobot_egoavflow.policies.egoavflow.view_policy import ViewPolicy

        config = EgoAVFlowConfig(preset=preset, horizon=horizon, n_obs_steps=n_obs)
        view = ViewPolicy(config, n_points=n_points).to(device).eval()
        g = torch.Generator().manual_seed(0)
        conditions = ViewPolicy.conditions(
            torch.randn(1, n_obs, n_points, 4, generator=g).to(device),
            torch.randn(1, n_obs, 9, generator=g).to(device),
            torch.randn(1, horizon, 10, generator=g).to(device),
        )
        return (
            lambda repeats: view.denoiser(conditions, repeats=repeats),
            view.sample_scheduler,
            f"pi_v ViewPolicy '{preset}' {config.hidden_dim}/{config.num_layers}/{config.num_heads}",
        )
    except Exception as err:  # the policy package is developed separately
        dim, layers, heads = PRESETS[preset]
        model = StandInDenoiser(dim, layers, heads, horizon, n_cond=n_obs * 2 + horizon).to(device).eval()
        scheduler = DDIMScheduler(
            num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=False
        )
        return (
            lambda repeats: model,
            scheduler,
            f"stand-in transformer {dim}/{layers}/{heads} (policy package unavailable: {err})",
        )


def median_time(fn, repeats: int) -> float:
    return interleaved([fn], repeats)[0]


def interleaved(fns, repeats: int) -> list[float]:
    """Median time of each function, after one warm-up call, run in turn so all see the same load."""
    for fn in fns:
        fn()
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, ts in zip(fns, times, strict=True):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
    return [float(np.median(ts)) for ts in times]


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--presets", nargs="+", default=["small", "default"], choices=sorted(PRESETS))
    parser.add_argument("--candidates", type=int, default=10)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--perturb", type=int, default=5)
    parser.add_argument("--horizon", type=int, default=24)
    parser.add_argument("--points", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--skip-policy", action="store_true", help="skip the full-replan figures")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    M, K, T = args.candidates, args.steps, args.horizon

    scene, robot_tv3, robot_f3, _, q, gripper, v = make_problem(M, T, args.points)
    reward = VisibilityReward(D435_COLOR, RewardConfig(n_perturb=args.perturb))
    t_prepare = median_time(lambda: reward.prepare(q, gripper, robot_tv3, robot_f3, scene), 3)  # scene cached
    centre = torch.as_tensor(v.mean(axis=0), dtype=torch.float32)

    def reward_fn(x0_hat):  # model space -> metres: candidates around the bench cameras
        x = (x0_hat.detach().cpu().double() * 0.05 + centre.double()).numpy()
        return reward(x.reshape(-1, T, 9))[0].reshape(x0_hat.shape[:2])

    print(f"M={M} K={K} J={args.perturb} T={T}, torch threads {args.threads}, device {device}")
    print(f"reward prepare per replan (scene BVH kept): {t_prepare * 1e3:.1f} ms")
    for preset in args.presets:
        bench_preset(preset, args, reward_fn, device)
    if not args.skip_policy:
        bench_full_replan(args, device)


def bench_preset(preset: str, args, reward_fn, device) -> None:
    M, K, T = args.candidates, args.steps, args.horizon
    make_denoiser, scheduler, name = build_view_denoiser(preset, T, args.points, 3, device)
    single, batched = make_denoiser(1), make_denoiser(M)
    x1 = torch.randn(1, T, 9, device=device)
    xm = torch.randn(M, T, 9, device=device)
    with torch.no_grad():
        t_one, t_many = interleaved(
            [
                lambda: single(x1, torch.full((1,), 50, device=device)),
                lambda: batched(xm, torch.full((M,), 50, device=device)),
            ],
            5,
        )

    def ddim():
        with torch.no_grad():
            ddim_sample(
                single,
                scheduler,
                (1, T, 9),
                K,
                eta=1.0,
                generator=torch.Generator().manual_seed(0),
                device=device,
            )

    def svdd(fn):
        svdd_sample(
            batched, scheduler, fn, (1, T, 9), M, K, generator=torch.Generator().manual_seed(0), device=device
        )

    t_ddim, t_svdd, t_svdd0 = interleaved(
        [ddim, lambda: svdd(reward_fn), lambda: svdd(lambda x: torch.zeros(x.shape[:2]))], args.repeats
    )
    print(f"\n{name}")
    print(
        f"  one forward pass: batch 1 {t_one * 1e3:.1f} ms, batch {M} {t_many * 1e3:.1f} ms "
        f"({t_many / t_one:.2f}x)"
    )
    print(
        f"  plain DDIM pi_v: {t_ddim * 1e3:.0f} ms; SVDD pi_v: {t_svdd * 1e3:.0f} ms "
        f"(SVDD without the reward: {t_svdd0 * 1e3:.0f} ms)"
    )
    print(f"  SVDD / DDIM: {t_svdd / t_ddim:.2f}x (target <= 1.3x)")
    # SVDD runs one pass of batch 1 and K - 1 of batch M (its last step lands on the output), DDIM K of
    # batch 1: the ratio is about (1 + (K - 1) c) / K for c = cost(batch M) / cost(batch 1). The target
    # needs c <= (1.3 K - 1) / (K - 1), i.e. hardware on which a batch of M costs about one of 1 (a
    # GPU); a CPU does M times the arithmetic, and gets at best its batch-1 inefficiency back.
    c = t_many / t_one
    print(
        f"  forward passes alone predict {(1 + (K - 1) * c) / K:.2f}x; 1.3x needs batch {M} <= "
        f"{(1.3 * K - 1) / (K - 1):.2f}x batch 1 (here {c:.2f}x; {M}x the arithmetic)"
    )


def bench_full_replan(args, device) -> None:
    """``predict_action_chunk`` latency, SVDD against prior view sampling, per preset."""
    import logging
    import shutil
    import tempfile

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    try:
        from lerobot.datasets import factory
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot.policies.factory import make_policy, make_pre_post_processors
        from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig
        from policy_dataset import make_policy_dataset

        from lerobot_egoavflow.features import CAMERA_POSE, FLOW, STATE
    except Exception as err:
        print(f"\nfull replan: skipped ({err})")
        return
    from bench_reward import table_scene

    logging.disable(logging.WARNING)
    repo_id = "egoavflow/bench_replan"
    tmp = Path(tempfile.mkdtemp(prefix="bench_replan_"))
    try:
        make_policy_dataset(tmp / "ds", n_episodes=2, n_frames=48, repo_id=repo_id)
        meta = LeRobotDataset(repo_id, root=tmp / "ds").meta
        base = EgoAVFlowConfig(preset="small", device=str(device))
        dataset = LeRobotDataset(
            repo_id, root=tmp / "ds", delta_timestamps=factory.resolve_delta_timestamps(base, meta)
        )
        preprocessor, _ = make_pre_post_processors(base, dataset_stats=meta.stats)
        sample = torch.utils.data.default_collate([dataset[0]])
        batch = preprocessor({k: sample[k] for k in (STATE, FLOW, CAMERA_POSE)})
        batch = {k: batch[k].to(device) for k in (STATE, FLOW, CAMERA_POSE)}
        scene = table_scene()
        print(
            f"\nfull replan (pi_r -> f -> pi_v), batch 1, M={args.candidates} K={args.steps} J={args.perturb}"
        )
        for preset in args.presets:
            policies = []
            for mode in ("prior", "svdd"):
                cfg = EgoAVFlowConfig(
                    preset=preset,
                    device=str(device),
                    view_sampling=mode,
                    num_candidates=args.candidates,
                    num_inference_steps=args.steps,
                    reward=RewardConfig(n_perturb=args.perturb),
                )
                policy = make_policy(cfg, ds_meta=meta).eval()
                policy.set_scene_mesh(scene)
                policies.append(policy)

            def replan(policy):
                policy.predict_action_chunk(dict(batch), generator=torch.Generator().manual_seed(0))

            t_prior, t_svdd = interleaved([lambda p=p: replan(p) for p in policies], args.repeats)
            print(
                f"  {preset:>8}: prior {t_prior * 1e3:.0f} ms, svdd {t_svdd * 1e3:.0f} ms "
                f"(svdd / prior {t_svdd / t_prior:.2f}x)"
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
