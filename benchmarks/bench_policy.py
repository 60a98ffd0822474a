"""EgoAVFlow policy benchmark: training speed, data loading with and without video, inference latency.

Figures, all measured in this run on the same synthetic data (``tests/policy_dataset.py``):

1. training steps/s of the ``small`` and ``default`` presets next to LeRobot's built-in ``diffusion``
   policy (state + flow as its environment state, no images) with U-Net widths picked to match the
   parameter count, each with its FLOPs per sample (``FlopCounterMode``, forward + backward), its
   achieved FLOP/s, and the fp32 GEMM rate of its own matrix-product shapes run alone (the arithmetic
   ceiling); ratios EgoAVFlow / diffusion, and EgoAVFlow's step against the same three models run as
   three separate transformers (one per model, the same weights and loss: what the stacked
   transformer replaced); on CUDA also with bf16 autocast (``--policy.use_amp``);
   ``--profile``: a step's time per sub-model and per op class (torch.profiler);
2. data-loader samples/s for the EgoAVFlow training dataset without video, with a 640 x 480 video
   (as ``lerobot-train`` builds it: no frame decoded), and LeRobot's plain dataset on the video
   (27 frames decoded per sample); target: the video costs under 10 %;
3. ``select_action`` latency with ``prior`` view sampling: one replan and the mean over H steps.

Usage: ``python benchmarks/bench_policy.py [--threads 2] [--device cpu|cuda] [--only training] [--profile]
[--compile [MODES]]`` (``--compile``: also the step with the policy's ``compile_training`` switch, the
first step's compile time from a cold and a warm inductor cache, and its achieved / GEMM rate).
"""

from __future__ import annotations

import argparse
import copy
import logging
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import ClassVar

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets import factory
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.optim import AdamWConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig
from lerobot_egoavflow.policies.egoavflow.flow_model import FlowModel
from lerobot_egoavflow.policies.egoavflow.modeling_egoavflow import _ema_decay_fn
from lerobot_egoavflow.policies.egoavflow.robot_policy import RobotPolicy
from lerobot_egoavflow.policies.egoavflow.view_policy import ViewPolicy
from policy_dataset import make_policy_dataset
from torch.optim.swa_utils import AveragedModel

from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, STATE

REPO_ID = "egoavflow/bench"
KEYS = (STATE, FLOW, CAMERA_POSE, ACTION)
ENV_STATE = "observation.environment_state"


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


class GemmRecorder(TorchDispatchMode):
    """Records every matrix product and convolution a step runs (op, argument shapes, other arguments)."""

    OPS: ClassVar[set] = {
        torch.ops.aten.mm.default,
        torch.ops.aten.addmm.default,
        torch.ops.aten.bmm.default,
        torch.ops.aten.convolution.default,
        torch.ops.aten.convolution_backward.default,
    }

    def __init__(self):
        super().__init__()
        self.calls: list[tuple] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in self.OPS:
            spec = tuple(("tensor", tuple(a.shape)) if isinstance(a, torch.Tensor) else a for a in args)
            self.calls.append((func, spec))
        return func(*args, **(kwargs or {}))


def gemm_replay(calls: list[tuple], device: str) -> tuple[int, Callable[[], None]]:
    """The step's own matrix products and convolutions, replayed back to back on random operands: what
    the machine's GEMM reaches on these shapes, the ceiling of the step's arithmetic. Returns the
    replay's FLOPs (FlopCounterMode) and the replay."""
    tensors: dict[tuple, torch.Tensor] = {}  # one random operand per shape, shared by the calls

    def operand(a):
        if isinstance(a, tuple) and a[:1] == ("tensor",):
            return tensors.setdefault(a[1], torch.randn(a[1], device=device))
        return a

    replay = [(func, [operand(a) for a in spec]) for func, spec in calls]

    def run() -> None:
        for func, args in replay:
            func(*args)

    with FlopCounterMode(display=False) as counter:
        run()
    return counter.get_total_flops(), run


class Trainer:
    """One training step as ``lerobot-train`` runs it: forward (under autocast when ``amp``), backward,
    gradient clipping, LeRobot's AdamW preset, the policy's ``update()`` hook."""

    def __init__(self, policy, batch, device: str, amp: bool = False, preset=None):
        self.policy, self.batch, self.device, self.amp = policy, batch, device, amp
        preset = policy.config.get_optimizer_preset() if preset is None else preset
        self.optimizer = preset.build(policy.get_optim_params())
        self.clip = preset.grad_clip_norm
        policy.train()

    def forward_backward(self) -> None:
        with torch.autocast(torch.device(self.device).type, dtype=torch.bfloat16, enabled=self.amp):
            loss, _ = self.policy.forward(self.batch)
        loss.backward()

    def step(self) -> None:
        self.forward_backward()
        self.optimizer_step()
        self.optimizer.zero_grad()

    def optimizer_step(self) -> None:
        """Gradient clipping, the AdamW step and the EMA update (the gradients are left in place)."""
        torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.clip)
        self.optimizer.step()
        if hasattr(self.policy, "update"):
            self.policy.update()

    def flops_and_gemms(self) -> tuple[int, list[tuple]]:
        """FLOPs of one forward + backward (FlopCounterMode) and its matrix products and convolutions."""
        with FlopCounterMode(display=False) as counter:
            self.forward_backward()
        recorder = GemmRecorder()
        with recorder:
            self.forward_backward()
        self.optimizer.zero_grad()
        return counter.get_total_flops(), recorder.calls


def interleaved_rates(
    runs: dict[str, Callable[[], None]], repeats: dict[str, int], device: str, rounds: int = 3
):
    """Calls/s of each run, best of ``rounds`` rounds interleaved across runs, so a change of the shared
    machine's load hits all of them alike."""
    for run in runs.values():
        run()  # warm-up
    best = dict.fromkeys(runs, 0.0)
    for _ in range(rounds):
        for name, run in runs.items():
            sync(device)
            t0 = time.perf_counter()
            for _ in range(repeats[name]):
                run()
            sync(device)
            best[name] = max(best[name], repeats[name] / (time.perf_counter() - t0))
    return best


class PerModelPolicy(torch.nn.Module):
    """EgoAVFlow's training step with one transformer per model, run one after the other: the same
    weights (converted from ``policy``), losses, optimiser and EMA as the policy's stacked step."""

    def __init__(self, policy):
        super().__init__()
        cfg = self.config = policy.config
        n = cfg.n_points
        self.models = torch.nn.ModuleDict(
            {"robot": RobotPolicy(cfg, n), "flow": FlowModel(cfg, n), "view": ViewPolicy(cfg, n)}
        )
        self.models.load_state_dict(policy.models.member_state_dict())
        self.models.to(next(policy.parameters()).device)
        self.ema = AveragedModel(
            self.models, multi_avg_fn=_ema_decay_fn(cfg.ema_power, cfg.ema_max_decay), use_buffers=False
        )
        self.ema.requires_grad_(False)

    def get_optim_params(self):
        return self.models.parameters()

    def update(self) -> None:
        self.ema.update_parameters(self.models)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        h, T = self.config.n_obs_steps, self.config.horizon
        state, flow, view = batch[STATE][:, :h], batch[FLOW][:, :h], batch[CAMERA_POSE][:, :h]
        gripper, camera = batch[ACTION][..., :10], batch[ACTION][..., 10:]
        conditions = FlowModel.conditions(flow, state, view, gripper)
        x0 = {"robot": gripper, "flow": FlowModel.to_sequence(batch[FLOW][:, h : h + T]), "view": camera}
        loss = sum(
            model.loss(x0[name], {k: conditions[k] for k in model.net.condition_shapes})
            for name, model in self.models.items()
        )
        return loss.mean(), {}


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
        if best is not None and gap >= best[0]:
            break  # parameters grow with the width: every wider U-Net is further away
        best = (gap, policy)
    return best[1].to(device)


def training_pair(bank, dataset_meta, preset: str, batch_size: int, device: str, amp: bool):
    """EgoAVFlow at ``preset`` and the parameter-matched diffusion policy, on the same samples."""
    cfg = EgoAVFlowConfig(preset=preset, device=device, view_sampling="prior")
    policy = make_policy(cfg, ds_meta=dataset_meta)
    idx = torch.randint(0, len(bank[STATE]), (batch_size,), generator=torch.Generator().manual_seed(0))
    batch = {k: bank[k][idx].to(device) for k in KEYS}
    baseline = diffusion_like(cfg, n_params(policy), device)
    h = cfg.n_obs_steps
    dbatch = {
        STATE: batch[STATE][:, :h],
        ENV_STATE: batch[FLOW][:, :h].flatten(2),
        ACTION: batch[ACTION],
        "action_is_pad": torch.zeros(batch[ACTION].shape[:2], dtype=torch.bool, device=device),
    }
    per_model = PerModelPolicy(policy)
    # The policy's step with LeRobot's own AdamWConfig (same hyperparameters; torch picks the
    # implementation: the for-loop one on a CPU), against the preset's fused AdamW.
    preset = cfg.get_optimizer_preset()
    lerobot_adamw = AdamWConfig(
        lr=preset.lr,
        betas=preset.betas,
        eps=preset.eps,
        weight_decay=preset.weight_decay,
        grad_clip_norm=preset.grad_clip_norm,
    )
    return (
        Trainer(policy, batch, device, amp),
        Trainer(baseline, dbatch, device, amp),
        Trainer(per_model, batch, device, amp),
        Trainer(policy, batch, device, amp, preset=lerobot_adamw),
    )


def compiled_step(trainer: Trainer, mode: str, preset: str) -> Callable[[], None]:
    """The training step of a copy of ``trainer``'s policy with ``compile_training`` in ``mode``; prints
    the first step's time with the inductor cache as the run found it (empty: cold) and again after
    ``torch._dynamo.reset()`` on another copy (the compiled kernels on disk: warm)."""
    import torch._dynamo
    from torch._dynamo.utils import counters

    times = []
    for _ in range(2):
        torch._dynamo.reset()
        policy = copy.deepcopy(trainer.policy)
        policy.config = copy.copy(policy.config)
        policy.config.compile_training, policy.config.compile_mode = True, mode
        compiled = Trainer(policy, trainer.batch, trainer.device, trainer.amp)
        t0 = time.perf_counter()
        compiled.step()
        times.append(time.perf_counter() - t0)
    graphs = counters["stats"]["unique_graphs"]
    compiled.step()
    if counters["stats"]["unique_graphs"] != graphs:
        raise RuntimeError(f"compile_training (mode {mode}) compiled again at its third step")
    print(
        f"{preset:>8} compile_training (mode {mode}): the first step took {times[0]:.0f} s with the "
        f"inductor cache in {os.environ.get('TORCHINDUCTOR_CACHE_DIR')} as found, {times[1]:.0f} s "
        "after torch._dynamo.reset() (its kernels on disk)"
    )
    return compiled.step


def bench_training(
    bank, dataset_meta, device: str, presets, amp: bool = False, rounds: int = 3, compile_modes=()
) -> None:
    precision = "bf16 autocast" if amp else "fp32"
    print(
        f"\n== training steps/s, {precision} (same batches; diffusion: state + flow as environment state;"
        f" load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)"
    )
    print(
        "FLOPs counted by FlopCounterMode (forward + backward); GEMM rate: the step's own matrix products "
        "and convolutions replayed alone, fp32, timed in the same interleaved rounds"
    )
    for preset, batch_size, steps in presets:
        ours, theirs, per_model, lerobot_adamw = training_pair(
            bank, dataset_meta, preset, batch_size, device, amp
        )
        figures, runs, repeats = {}, {}, {}
        for name, trainer in (("egoavflow", ours), ("diffusion", theirs)):
            flops, calls = trainer.flops_and_gemms()
            gemm_flops, replay = gemm_replay(calls, device)
            figures[name] = {"flops": flops, "gemm_flops": gemm_flops, "params": n_params(trainer.policy)}
            runs[name], runs[f"{name} GEMM"] = trainer.step, replay
            repeats[name] = repeats[f"{name} GEMM"] = steps
        runs["per-model"], repeats["per-model"] = per_model.step, steps
        runs["lerobot adamw"], repeats["lerobot adamw"] = lerobot_adamw.step, steps
        for mode in compile_modes:
            # The same step with the policy's compile_training switch, on a copy of the policy.
            runs[f"compiled {mode}"] = compiled_step(ours, mode, preset)
            repeats[f"compiled {mode}"] = steps
        rates = interleaved_rates(runs, repeats, device, rounds)
        for name in ("egoavflow", "diffusion"):
            f = figures[name]
            achieved = f["flops"] * rates[name]
            f["achieved"], f["gemm"] = achieved, f["gemm_flops"] * rates[f"{name} GEMM"]
            print(
                f"{preset:>8} (batch {batch_size}) {name:>9}: {f['params'] / 1e6:7.2f} M params "
                f"{rates[name]:7.2f} steps/s | {f['flops'] / batch_size / 1e9:7.3f} GFLOP/sample | "
                f"achieved {achieved / 1e9:6.1f} GFLOP/s = {achieved / f['gemm']:4.0%} of its GEMM rate "
                f"({f['gemm'] / 1e9:6.1f} GFLOP/s)"
            )
        e, d = figures["egoavflow"], figures["diffusion"]
        speed = rates["egoavflow"] / rates["diffusion"]
        print(
            f"{preset:>8} ratios egoavflow / diffusion: steps/s {speed:.2f}, "
            f"FLOPs/sample {e['flops'] / d['flops']:.2f}, achieved FLOP/s {e['achieved'] / d['achieved']:.2f}"
        )
        print(
            f"{preset:>8} egoavflow's stacked step / one transformer per model: "
            f"{rates['egoavflow'] / rates['per-model']:.2f}x the steps/s ({rates['per-model']:.2f} steps/s)"
        )
        # The weight passes alone (clipping, AdamW, EMA on the gradients of one backward), where the two
        # optimizers differ: a whole step's time at the paper size varies more from round to round on
        # a shared machine than this difference.
        ours.forward_backward()
        lerobot_adamw.forward_backward()
        passes = interleaved_rates(
            {"fused": ours.optimizer_step, "lerobot": lerobot_adamw.optimizer_step},
            dict.fromkeys(("fused", "lerobot"), max(2, steps)),
            device,
            rounds,
        )
        ours.optimizer.zero_grad()
        lerobot_adamw.optimizer.zero_grad()
        fused_s, plain_s, step_s = 1 / passes["fused"], 1 / passes["lerobot"], 1 / rates["egoavflow"]
        print(
            f"{preset:>8} clipping + AdamW + EMA alone: {1e3 * fused_s:.1f} ms with the fused AdamW, "
            f"{1e3 * plain_s:.1f} ms with LeRobot's AdamWConfig ({plain_s / fused_s:.2f}x); of the step "
            f"({1e3 * step_s:.0f} ms) {fused_s / step_s:.1%}, so the fused AdamW makes the step "
            f"{(step_s - fused_s + plain_s) / step_s:.2f}x as fast"
        )
        plain = figures["egoavflow"]["flops"] * rates["lerobot adamw"]
        print(
            f"{preset:>8} egoavflow with LeRobot's AdamWConfig (torch's default implementation): "
            f"{rates['lerobot adamw']:.2f} steps/s, achieved {plain / 1e9:.1f} GFLOP/s = "
            f"{plain / e['gemm']:.0%} of its GEMM rate; the preset's fused AdamW: "
            f"{rates['egoavflow'] / rates['lerobot adamw']:.2f}x the steps/s"
        )
        for mode in compile_modes:
            rate = rates[f"compiled {mode}"]
            achieved = e["flops"] * rate
            print(
                f"{preset:>8} egoavflow compile_training (mode {mode}): {rate:.2f} steps/s, "
                f"{rate / rates['egoavflow']:.2f}x the eager steps/s, achieved {achieved / 1e9:.1f} GFLOP/s "
                f"= {achieved / e['gemm']:.0%} of its GEMM rate (eager {e['achieved'] / e['gemm']:.0%})"
            )
        del ours, theirs, per_model, lerobot_adamw


def profiled_step(trainer: Trainer) -> None:
    """One training step with its phases labelled for the profiler."""
    from torch.profiler import record_function

    with record_function("forward+backward"):
        trainer.forward_backward()
    with record_function("optimizer"):
        torch.nn.utils.clip_grad_norm_(trainer.policy.parameters(), trainer.clip)
        trainer.optimizer.step()
        trainer.optimizer.zero_grad()
    with record_function("ema"):
        trainer.policy.update()


def profile_training(bank, dataset_meta, device: str, presets) -> None:
    """Where a step's time goes: per sub-model (forward + backward of its loss) and per op class."""
    from torch.profiler import ProfilerActivity, profile, record_function

    print("\n== profile of one training step (torch.profiler, self time per op class)")
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.startswith("cuda") else [])
    for preset, batch_size, _ in presets:
        trainer, _, _, _ = training_pair(bank, dataset_meta, preset, batch_size, device, amp=False)
        policy = trainer.policy
        net = policy.models.net
        original = net.forward

        def labelled(*args, _original=original, **kwargs):
            with record_function("model:stacked pi_r + f + pi_v"):
                return _original(*args, **kwargs)

        net.forward = labelled
        trainer.step()

        with profile(activities=activities) as prof:
            profiled_step(trainer)
        del net.forward
        events = prof.key_averages()
        total = sum(e.self_cpu_time_total for e in events)
        regions = {
            e.key: e.cpu_time_total for e in events if e.key.startswith(("model:", "forward", "optim", "ema"))
        }
        print(
            f"{preset} (batch {batch_size}): step {total / 1e3:.1f} ms CPU; "
            + ", ".join(f"{k} {v / 1e3:.1f} ms" for k, v in regions.items())
            + " (model:* is the forward only; backward runs on autograd's thread)"
        )
        classes: dict[str, float] = {}
        counts: dict[str, int] = {}
        for e in events:
            if e.key.startswith(("model:", "forward", "optim", "ema", "autograd::", "Optimizer")):
                continue
            cls = op_class(e.key)
            classes[cls] = classes.get(cls, 0.0) + e.self_cpu_time_total
            counts[cls] = counts.get(cls, 0) + e.count
        for cls, t in sorted(classes.items(), key=lambda kv: -kv[1]):
            print(f"    {cls:<34} {100 * t / total:5.1f} %  {counts[cls]:6d} calls")
        del trainer


OP_CLASSES = (
    (
        "matrix products (mm, addmm, bmm)",
        ("aten::mm", "aten::addmm", "aten::bmm", "aten::linear", "aten::matmul"),
    ),
    ("attention (SDPA kernels)", ("scaled_dot_product", "flash_attention", "efficient_attention")),
    ("normalisation (RMSNorm)", ("rms_norm", "rsqrt", "aten::pow", "aten::mean")),
    ("activation (GELU)", ("gelu",)),
    (
        "optimizer / EMA arithmetic",
        ("_foreach", "addcdiv", "addcmul", "lerp", "aten::sqrt", "aten::norm", "linalg"),
    ),
    (
        "copies, casts, views, allocation",
        (
            "copy",
            "_to_copy",
            "aten::to",
            "view",
            "transpose",
            "reshape",
            "empty",
            "as_strided",
            "aten::t",
            "contiguous",
            "clone",
            "unbind",
            "select",
            "slice",
            "expand",
            "permute",
            "cat",
            "stack",
            "unsqueeze",
            "squeeze",
            "flatten",
            "detach",
            "index",
        ),
    ),
)


def op_class(name: str) -> str:
    for cls, needles in OP_CLASSES:
        if any(n in name for n in needles):
            return cls
    return "other elementwise (add, mul, ...)"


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
    parser.add_argument(
        "--only", choices=("all", "training", "loading", "inference"), default="all", help="figures to run"
    )
    parser.add_argument("--profile", action="store_true", help="also profile one training step per preset")
    parser.add_argument(
        "--compile",
        nargs="?",
        const="default",
        default="",
        help="also time the step with compile_training, in these comma-separated compile modes "
        "(default: 'default'); the inductor cache starts empty unless TORCHINDUCTOR_CACHE_DIR is set",
    )
    parser.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds (best kept)")
    parser.add_argument("--presets", default="small,default", help="comma-separated presets to train")
    parser.add_argument("--small-steps", type=int, default=5, help="timed steps per round, small preset")
    parser.add_argument("--default-steps", type=int, default=1, help="timed steps per round, default preset")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    logging.disable(logging.WARNING)
    tmp = Path(tempfile.mkdtemp(prefix="bench_policy_"))
    # compile_training's first step from an empty inductor cache (cold), unless a folder other than
    # torch's default is given (importing LeRobot's policies writes the default into the environment).
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    if os.environ.get("TORCHINDUCTOR_CACHE_DIR") in (None, default_cache_dir()):
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(tmp / "inductor")
    presets = tuple(
        p
        for p in (("small", 32, args.small_steps), ("default", 8, args.default_steps))
        if p[0] in args.presets.split(",")
    )
    try:
        print(f"device {args.device}, {args.threads} CPU threads; writing the synthetic datasets ...")
        root_plain, root_video = tmp / "plain", tmp / "video"
        make_policy_dataset(root_plain, n_episodes=4, n_frames=48, repo_id=REPO_ID)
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
        if args.only in ("all", "loading"):
            make_policy_dataset(
                root_video, n_episodes=4, n_frames=48, video=True, image_hw=(480, 640), repo_id=REPO_ID
            )
            bench_loading(root_plain, root_video, args.loader_samples)
        if args.only in ("all", "inference"):
            bench_inference(bank, dataset.meta, args.device)
        if args.only in ("all", "training"):
            modes = tuple(m for m in args.compile.split(",") if m)
            bench_training(bank, dataset.meta, args.device, presets, rounds=args.rounds, compile_modes=modes)
            if args.device.startswith("cuda"):
                bench_training(bank, dataset.meta, args.device, presets, amp=True, rounds=args.rounds)
            if args.profile:
                profile_training(bank, dataset.meta, args.device, presets)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
