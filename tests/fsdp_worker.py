"""One rank of the FSDP2 check in ``tests/test_policy_distributed.py`` (run by ``torchrun``, gloo).

Three copies of one policy train on the same batch for a few AdamW steps: an unsharded reference whose
gradients are averaged over the ranks by hand (an all-reduce, what data parallelism computes), and two
copies sharded with torch's ``fully_shard`` over every ``StackedBlock`` and the
``StackedDiffusionTransformer`` (the policy's and the EMA's), one eager and one with
``compile_training``. Each rank writes ``fsdp_rank<r>.json`` in the working directory (the ranks share
torchrun's stdout, where their lines can interleave): the losses of the three, whether every parameter
of the sharded copies is a DTensor, how many graphs dynamo compiled, and how far their gathered full
state dicts (keys and values) lie from the reference's.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import torch
import torch.distributed as dist
from lerobot_egoavflow.policies.egoavflow.diffusion_transformer import (
    StackedBlock,
    StackedDiffusionTransformer,
)
from test_policy_numerics import reference_batch, tiny_policy  # the script's folder is on sys.path
from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict
from torch.distributed.fsdp import fully_shard
from torch.distributed.tensor import DTensor

STEPS = 3


def shard(policy) -> None:
    """``fully_shard`` as accelerate's TRANSFORMER_BASED_WRAP with both classes named (docs/policy.md)."""
    for module in list(policy.modules()):
        if isinstance(module, StackedBlock):
            fully_shard(module)
    for module in list(policy.modules()):
        if isinstance(module, StackedDiffusionTransformer):
            fully_shard(module)


def main() -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo")
    world = dist.get_world_size()
    torch.manual_seed(0)
    reference = tiny_policy()
    reference.config.use_ema = True
    reference = type(reference)(reference.config)  # rebuilt with its EMA copy
    reference.train()
    copies = {"eager": copy.deepcopy(reference), "compiled": copy.deepcopy(reference)}
    copies["compiled"].config.compile_training = True
    for policy in copies.values():
        shard(policy)
    policies = {"reference": reference, **copies}
    optimizers = {k: torch.optim.AdamW(p.parameters(), lr=1e-3) for k, p in policies.items()}
    batch = reference_batch(reference)
    losses: dict[str, list[float]] = {k: [] for k in policies}
    for _ in range(STEPS):
        for name, policy in policies.items():
            loss, _ = policy.forward(batch)
            loss.backward()
            if name == "reference":
                for p in (p for p in policy.parameters() if p.grad is not None):  # the EMA's have none
                    dist.all_reduce(p.grad)
                    p.grad /= world
            optimizers[name].step()
            optimizers[name].zero_grad()
            policy.update()  # the EMA, as lerobot-train calls it after each optimizer step
            losses[name].append(loss.item())
    want = reference.state_dict()
    out: dict = {"rank": dist.get_rank(), "world": world, "losses": losses, "n_keys": len(want)}
    out["compiled_graphs"] = int(torch._dynamo.utils.counters["stats"]["unique_graphs"])
    for name, policy in copies.items():
        full = get_model_state_dict(policy, options=StateDictOptions(full_state_dict=True))
        out[name] = {
            "all_dtensor": all(isinstance(p, DTensor) for p in policy.models.parameters()),
            "same_keys": sorted(full) == sorted(want),
            "max_abs_diff": max(
                (full[k].float() - want[k].float()).abs().max().item()
                for k in want
                if want[k].is_floating_point()
            ),
        }
    Path(f"fsdp_rank{out['rank']}.json").write_text(json.dumps(out))
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
