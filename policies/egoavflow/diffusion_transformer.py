"""The diffusion transformer shared by pi_r, f and pi_v (RDT-style, paper IV-A), and its DDPM objective.

Backbone as in RDT (Liu et al. 2024): the noisy sequence (one token per horizon step) with a prepended
timestep token goes through blocks of self-attention, cross-attention to condition tokens and a
feed-forward layer, each pre-normalised with RMSNorm; queries and keys are RMS-normalised too
(QK-norm). Each condition type (flow history, proprioception history, ...) is its own token group and
the blocks cycle through the groups, layer ``i`` attending to group ``i mod G``.

The attention is written out because ``torch.nn.MultiheadAttention`` has no QK-norm; the timestep
embedding and the noise schedulers are diffusers'.

:class:`StackedDiffusionTransformer` holds several such transformers of one width and depth (the
policy's three) with a leading member axis on their weights and runs them in one batched pass;
:class:`MemberNet` runs one member of it as a :class:`DiffusionTransformer`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F  # noqa: N812
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from torch import Tensor, nn
from torch.nn.utils import skip_init

from .configuration_egoavflow import EgoAVFlowConfig

# denoiser(x_nTD, t_n) -> model output (x0 or epsilon, per prediction_type) for n noisy sequences at t_n.
Denoiser = Callable[[Tensor, Tensor], Tensor]


class Attention(nn.Module):
    """Multi-head attention with RMS-normalised queries and keys; self-attention when ``context`` is None."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.dropout = dropout
        self.to_q = nn.Linear(dim, dim)
        self.to_kv = nn.Linear(dim, 2 * dim)
        self.q_norm = nn.RMSNorm(self.head_dim)
        self.k_norm = nn.RMSNorm(self.head_dim)
        self.to_out = nn.Linear(dim, dim)

    def context_kv(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised keys and values of ``context (B, L, D)``, each ``(B, heads, L, head_dim)``."""
        k, v = self.to_kv(context).view(context.shape[0], -1, 2, self.num_heads, self.head_dim).unbind(2)
        return self.k_norm(k.transpose(1, 2)), v.transpose(1, 2)

    def forward(
        self, x: Tensor, context: Tensor | None = None, kv: tuple[Tensor, Tensor] | None = None
    ) -> Tensor:
        """Attend from ``x (B, L, D)`` to ``context`` (``x`` itself when None), or to precomputed
        :meth:`context_kv` ``kv`` of ``B / r`` contexts, each shared by ``r`` consecutive rows of ``x``."""
        B, L, D = x.shape
        H, hd = self.num_heads, self.head_dim
        q = self.q_norm(self.to_q(x).view(B, L, H, hd).transpose(1, 2))
        k, v = self.context_kv(x if context is None else context) if kv is None else kv
        dropout = self.dropout if self.training else 0.0
        if k.shape[0] == B:
            return self.to_out(
                F.scaled_dot_product_attention(q, k, v, dropout_p=dropout).transpose(1, 2).reshape(B, L, D)
            )
        # Rows sharing a context attend to the same keys: fold them into the query axis, which is exact
        # (attention treats every query on its own) and runs one attention of batch B / r.
        Bc = k.shape[0]
        if B % Bc:
            raise ValueError(f"Attention: {B} queries cannot share {Bc} precomputed contexts")
        r = B // Bc
        q = q.view(Bc, r, H, L, hd).transpose(1, 2).reshape(Bc, H, r * L, hd)
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=dropout)
        return self.to_out(out.view(Bc, H, r, L, hd).permute(0, 2, 3, 1, 4).reshape(B, L, D))


class DiTBlock(nn.Module):
    """Self-attention over the sequence, cross-attention to one condition group, feed-forward."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm_self = nn.RMSNorm(dim)
        self.self_attn = Attention(dim, num_heads, dropout)
        self.norm_cross = nn.RMSNorm(dim)
        self.cross_attn = Attention(dim, num_heads, dropout)
        self.norm_ff = nn.RMSNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.ff = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Dropout(dropout), nn.Linear(hidden, dim)
        )

    def forward(
        self, x: Tensor, condition: Tensor | None, condition_kv: tuple[Tensor, Tensor] | None = None
    ) -> Tensor:
        x = x + self.self_attn(self.norm_self(x))
        x = x + self.cross_attn(self.norm_cross(x), condition, condition_kv)
        return x + self.ff(self.norm_ff(x))


def _adaptor(in_dim: int, out_dim: int) -> nn.Module:
    """Two-layer MLP lifting raw features to tokens (RDT's input adaptors)."""
    return nn.Sequential(nn.Linear(in_dim, out_dim), nn.GELU(approximate="tanh"), nn.Linear(out_dim, out_dim))


class DiffusionTransformer(nn.Module):
    """Noise prediction: ``(sample (B, T, D), timestep (B,), {group: (B, L_g, d_g)}) -> (B, T, D)``."""

    def __init__(
        self,
        sample_dim: int,
        horizon: int,
        condition_shapes: dict[str, tuple[int, int]],
        hidden_dim: int,
        num_layers: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        num_timesteps: int | None = None,
    ):
        super().__init__()
        self.condition_shapes = dict(condition_shapes)
        self.time_proj = Timesteps(hidden_dim, flip_sin_to_cos=True, downscale_freq_shift=0)
        # The sinusoidal embedding of every integer timestep, computed once (the same values time_proj
        # gives); not saved, rebuilt from the config.
        self.register_buffer(
            "time_table",
            self.time_proj(torch.arange(num_timesteps)) if num_timesteps else torch.empty(0, hidden_dim),
            persistent=False,
        )
        self.time_embed = TimestepEmbedding(hidden_dim, hidden_dim)
        self.sample_in = _adaptor(sample_dim, hidden_dim)
        self.sample_pos = nn.Parameter(torch.zeros(1, horizon + 1, hidden_dim))
        self.condition_in = nn.ModuleDict(
            {k: _adaptor(d, hidden_dim) for k, (_, d) in condition_shapes.items()}
        )
        self.condition_pos = nn.ParameterDict(
            {k: nn.Parameter(torch.zeros(1, n, hidden_dim)) for k, (n, _) in condition_shapes.items()}
        )
        self.condition_norm = nn.RMSNorm(hidden_dim)
        self.blocks = nn.ModuleList(
            DiTBlock(hidden_dim, num_heads, mlp_ratio, dropout) for _ in range(num_layers)
        )
        self.out_norm = nn.RMSNorm(hidden_dim)
        self.out = nn.Linear(hidden_dim, sample_dim)
        for pos in (self.sample_pos, *self.condition_pos.values()):
            nn.init.normal_(pos, std=0.02)
        # Zero-initialised output: the untrained network predicts zero noise (as in DiT / RDT).
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def condition_tokens(self, conditions: dict[str, Tensor]) -> list[Tensor]:
        """The token groups ``(B, L_g, hidden)`` of the conditions, in ``condition_shapes`` order."""
        missing = set(self.condition_shapes) - set(conditions)
        if missing:
            raise KeyError(f"DiffusionTransformer: condition groups {sorted(missing)} not given")
        return [
            self.condition_norm(self.condition_in[k](conditions[k]) + self.condition_pos[k])
            for k in self.condition_shapes
        ]

    def encode_conditions(self, conditions: dict[str, Tensor]) -> list[tuple[Tensor, Tensor]]:
        """Every block's cross-attention keys and values of its condition group, for :meth:`forward`'s
        ``condition_kv``: the conditions stay fixed over a whole sampling run, so they are encoded once."""
        groups = self.condition_tokens(conditions)
        return [block.cross_attn.context_kv(groups[i % len(groups)]) for i, block in enumerate(self.blocks)]

    def timestep_features(self, timestep: Tensor) -> Tensor:
        """Sinusoidal features ``(B, hidden)`` of ``timestep (B,)``: looked up for integer timesteps."""
        if not timestep.is_floating_point() and len(self.time_table):
            return self.time_table[timestep]
        return self.time_proj(timestep)

    def forward(
        self,
        sample: Tensor,
        timestep: Tensor,
        conditions: dict[str, Tensor] | None = None,
        condition_kv: list[tuple[Tensor, Tensor]] | None = None,
    ) -> Tensor:
        """Noise prediction from the conditions, or from their :meth:`encode_conditions` (``B_c`` rows,
        each shared by ``B / B_c`` consecutive samples, e.g. SVDD's candidates)."""
        groups = self.condition_tokens(conditions) if condition_kv is None else None
        t_token = self.time_embed(self.timestep_features(timestep).to(sample.dtype)).unsqueeze(1)
        x = torch.cat([t_token, self.sample_in(sample)], dim=1) + self.sample_pos
        for i, block in enumerate(self.blocks):
            group = None if groups is None else groups[i % len(groups)]
            x = block(x, group, None if condition_kv is None else condition_kv[i])
        return self.out(self.out_norm(x[:, 1:]))


# ---------------------------------------------------------------------------- stacked members
class StackedLinear(nn.Module):
    """``n`` linear layers of one shape applied as one batched matrix product, weight ``(n, out, in)``."""

    def __init__(self, n: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, out_dim, in_dim))
        self.bias = nn.Parameter(torch.empty(n, out_dim))

    def forward(self, x: Tensor, members: slice = slice(None), gain: Tensor | None = None) -> Tensor:
        """``x (n, ..., in) -> (n, ..., out)``, row ``a`` through layer ``members[a]``; ``gain (n, in)``
        (a preceding RMSNorm's weight) scales the input first."""
        w, b = self.weight[members], self.bias[members]
        n = x.shape[0]
        x_2d = x.reshape(n, -1, x.shape[-1])
        if gain is not None:
            # (x * g) W^T = x (W * g)^T: the gain goes to whichever of the input and the weight is smaller.
            if x_2d.shape[1] > w.shape[1]:
                w = w * gain.unsqueeze(1)
            else:
                x_2d = x_2d * gain.unsqueeze(1)
        out = torch.baddbmm(b.unsqueeze(1), x_2d, w.transpose(1, 2))
        return out.view(*x.shape[:-1], w.shape[1])


class StackedRMSNorm(nn.Module):
    """``n`` RMSNorms of width ``dim`` (the same eps as ``nn.RMSNorm``'s default), weight ``(n, dim)``."""

    def __init__(self, n: int, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, dim))

    def forward(self, x: Tensor, members: slice = slice(None)) -> Tensor:
        w = self.weight[members]
        return F.rms_norm(x, w.shape[-1:]) * w.view(w.shape[0], *(1,) * (x.ndim - 2), w.shape[-1])

    def normalize_into(self, linear: StackedLinear, x: Tensor, members: slice = slice(None)) -> Tensor:
        """``linear(self(x))``, the norm's weight applied inside the linear layer (see its ``gain``)."""
        return linear(F.rms_norm(x, self.weight.shape[-1:]), members, gain=self.weight[members])


class StackedSelfAttention(nn.Module):
    """:class:`Attention` over its own sequence for ``n`` members, queries, keys and values from one
    fused projection."""

    def __init__(self, n: int, dim: int, num_heads: int, dropout: float):
        super().__init__()
        self.num_heads, self.head_dim, self.dropout = num_heads, dim // num_heads, dropout
        self.to_qkv = StackedLinear(n, dim, 3 * dim)
        self.q_norm = StackedRMSNorm(n, self.head_dim)
        self.k_norm = StackedRMSNorm(n, self.head_dim)
        self.to_out = StackedLinear(n, dim, dim)

    def forward(self, x_nbld: Tensor, members: slice, norm: StackedRMSNorm) -> Tensor:
        """Self-attention of ``norm(x)``."""
        n, B, L, D = x_nbld.shape
        H, hd = self.num_heads, self.head_dim
        qkv = norm.normalize_into(self.to_qkv, x_nbld, members)
        q, k, v = qkv.view(n, B, L, 3, H, hd).permute(3, 0, 1, 4, 2, 5)
        # q.k of the RMS-normalised q, k with gains g_q, g_k is that of q * g_q * g_k and k: one product.
        gain = (self.q_norm.weight[members] * self.k_norm.weight[members]).view(n, 1, 1, 1, hd)
        q, k = F.rms_norm(q, (hd,)) * gain, F.rms_norm(k, (hd,))  # (n, B, H, L, hd)
        out = F.scaled_dot_product_attention(
            q.reshape(n * B, H, L, hd),
            k.reshape(n * B, H, L, hd),
            v.reshape(n * B, H, L, hd),
            dropout_p=self.dropout if self.training else 0.0,
        )
        return self.to_out(out.view(n, B, H, L, hd).transpose(2, 3).reshape(n, B, L, D), members)


class StackedCrossAttention(nn.Module):
    """:class:`Attention` to a context for ``n`` members; each member's context has its own length, so
    each attends in its own call while the projections are batched."""

    def __init__(self, n: int, dim: int, num_heads: int, dropout: float):
        super().__init__()
        self.num_heads, self.head_dim, self.dropout = num_heads, dim // num_heads, dropout
        self.to_q = StackedLinear(n, dim, dim)
        self.to_kv = StackedLinear(n, dim, 2 * dim)
        self.q_norm = StackedRMSNorm(n, self.head_dim)
        self.k_norm = StackedRMSNorm(n, self.head_dim)
        self.to_out = StackedLinear(n, dim, dim)

    def context_kv(self, member: int, context_bld: Tensor) -> tuple[Tensor, Tensor]:
        """Member ``member``'s normalised keys and values of ``context (B, L, D)``, each
        ``(B, heads, L, head_dim)`` (as :meth:`Attention.context_kv`)."""
        B = context_bld.shape[0]
        kv = F.linear(context_bld, self.to_kv.weight[member], self.to_kv.bias[member])
        k, v = kv.view(B, -1, 2, self.num_heads, self.head_dim).unbind(2)
        k = F.rms_norm(k.transpose(1, 2), (self.head_dim,)) * self.k_norm.weight[member]
        return k, v.transpose(1, 2)

    def forward(
        self,
        x_nbld: Tensor,
        contexts: list[Tensor] | None,
        kv: list[tuple[Tensor, Tensor]] | None,
        members: slice,
        norm: StackedRMSNorm,
    ) -> Tensor:
        """Row ``a`` of ``norm(x) (n, B, L, D)`` attends to ``contexts[a] (B, L_a, D)``, or to the
        precomputed :meth:`context_kv` ``kv[a]`` of ``B / r`` contexts, each shared by ``r`` rows."""
        n, B, L, D = x_nbld.shape
        H, hd = self.num_heads, self.head_dim
        q = norm.normalize_into(self.to_q, x_nbld, members).view(n, B, L, H, hd).transpose(2, 3)
        q = self.q_norm(q, members)
        dropout = self.dropout if self.training else 0.0
        if kv is None and n > 1 and len({c.shape for c in contexts}) == 1:
            # Contexts of one length (e.g. every member on a history group): one batched attention.
            k, v = self.to_kv(torch.stack(contexts), members).view(n, B, -1, 2, H, hd).unbind(3)
            k = self.k_norm(k.transpose(2, 3), members)
            S = k.shape[-2]
            out = F.scaled_dot_product_attention(
                q.reshape(n * B, H, L, hd),
                k.reshape(n * B, H, S, hd),
                v.transpose(2, 3).reshape(n * B, H, S, hd),
                dropout_p=dropout,
            )
            return self.to_out(out.view(n, B, H, L, hd).transpose(2, 3).reshape(n, B, L, D), members)
        if kv is None:
            first = range(self.to_q.weight.shape[0])[members].start
            kv = [self.context_kv(first + a, context) for a, context in enumerate(contexts)]
        outs = []
        for a, (k, v) in enumerate(kv):
            Bc = k.shape[0]
            if Bc == B:
                outs.append(F.scaled_dot_product_attention(q[a], k, v, dropout_p=dropout))
                continue
            # Rows sharing a context attend to the same keys: fold them into the query axis (exact).
            if B % Bc:
                raise ValueError(f"StackedCrossAttention: {B} queries cannot share {Bc} precomputed contexts")
            r = B // Bc
            q_a = q[a].view(Bc, r, H, L, hd).transpose(1, 2).reshape(Bc, H, r * L, hd)
            out = F.scaled_dot_product_attention(q_a, k, v, dropout_p=dropout)
            outs.append(out.view(Bc, H, r, L, hd).transpose(1, 2).reshape(B, H, L, hd))
        out = torch.stack(outs) if n > 1 else outs[0].unsqueeze(0)
        return self.to_out(out.transpose(2, 3).reshape(n, B, L, D), members)


class StackedBlock(nn.Module):
    """:class:`DiTBlock` for ``n`` members (the same layer of each member's transformer)."""

    def __init__(self, n: int, dim: int, num_heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.dropout = dropout
        self.norm_self = StackedRMSNorm(n, dim)
        self.self_attn = StackedSelfAttention(n, dim, num_heads, dropout)
        self.norm_cross = StackedRMSNorm(n, dim)
        self.cross_attn = StackedCrossAttention(n, dim, num_heads, dropout)
        self.norm_ff = StackedRMSNorm(n, dim)
        hidden = int(dim * mlp_ratio)
        self.ff = nn.ModuleDict({"0": StackedLinear(n, dim, hidden), "3": StackedLinear(n, hidden, dim)})

    def forward(
        self,
        x_nbld: Tensor,
        contexts: list[Tensor] | None,
        kv: list[tuple[Tensor, Tensor]] | None = None,
        members: slice = slice(None),
    ) -> Tensor:
        x = x_nbld + self.self_attn(x_nbld, members, self.norm_self)
        x = x + self.cross_attn(x, contexts, kv, members, self.norm_cross)
        h = F.gelu(self.norm_ff.normalize_into(self.ff["0"], x, members), approximate="tanh")
        h = F.dropout(h, self.dropout, self.training)
        return x + self.ff["3"](h, members)


class StackedDiffusionTransformer(nn.Module):
    """Several :class:`DiffusionTransformer` members of one width, depth and head count as one network
    whose weights have a leading member axis: every projection of a layer is one batched matrix
    product over the members, and so is every elementwise op, instead of one per member.

    What differs between members stays per member: the input and output layers of the sample (their
    widths differ) and the cross-attention itself (each member's condition groups have their own
    lengths). A condition group read by several members (the flow history by all three EgoAVFlow
    models) is lifted by one matrix product with the members' first-layer weights side by side.

    ``forward`` on a contiguous slice of members computes exactly what each member's
    :class:`DiffusionTransformer` computes with the same weights; :meth:`stack_states` and
    :meth:`member_states` convert between the members' state dicts and this one's.
    """

    def __init__(self, members: dict[str, DiffusionTransformer]):
        super().__init__()
        nets = list(members.values())
        first = nets[0]
        block = first.blocks[0]
        n, D = len(nets), first.out.in_features
        self.names = list(members)
        self.member_groups = [list(net.condition_shapes) for net in nets]
        shapes: dict[str, tuple[int, int]] = {}
        for net in nets:
            for key, shape in net.condition_shapes.items():
                if shapes.setdefault(key, tuple(shape)) != tuple(shape):
                    raise ValueError(f"StackedDiffusionTransformer: condition '{key}' has two shapes")
            if (net.out.in_features, len(net.blocks), net.sample_pos.shape) != (
                D,
                len(first.blocks),
                first.sample_pos.shape,
            ):
                raise ValueError("StackedDiffusionTransformer: members differ in width, depth or horizon")
        self.condition_shapes = shapes
        # Members reading each condition group, in member order (the order of the group's stacked weights).
        self.key_members = {k: [j for j, g in enumerate(self.member_groups) if k in g] for k in shapes}
        self.time_proj = first.time_proj
        self.register_buffer("time_table", first.time_table.clone(), persistent=False)
        self.time_embed = nn.ModuleDict(
            {"linear_1": StackedLinear(n, D, D), "linear_2": StackedLinear(n, D, D)}
        )
        # Layers whose weights are copied from the members below are made without drawing their init.
        self.sample_in = nn.ModuleDict(
            {name: skip_init(nn.Linear, net.sample_in[0].in_features, D) for name, net in members.items()}
        )
        self.sample_hidden = StackedLinear(n, D, D)
        self.sample_pos = nn.Parameter(torch.empty(n, *first.sample_pos.shape))
        self.condition_in = nn.ModuleDict(
            {
                k: nn.ModuleDict({"0": StackedLinear(len(js), d, D), "2": StackedLinear(len(js), D, D)})
                for k, js in self.key_members.items()
                for d in (shapes[k][1],)
            }
        )
        self.condition_pos = nn.ParameterDict(
            {k: nn.Parameter(torch.empty(len(js), 1, shapes[k][0], D)) for k, js in self.key_members.items()}
        )
        self.condition_norm = StackedRMSNorm(n, D)
        mlp_ratio = block.ff[0].out_features / D
        self.blocks = nn.ModuleList(
            StackedBlock(n, D, block.self_attn.num_heads, mlp_ratio, block.self_attn.dropout)
            for _ in first.blocks
        )
        self.out_norm = StackedRMSNorm(n, D)
        self.out = nn.ModuleDict(
            {name: skip_init(nn.Linear, D, net.out.out_features) for name, net in members.items()}
        )
        self.load_state_dict(self.stack_states({name: net.state_dict() for name, net in members.items()}))

    # ------------------------------------------------------------------ layout conversion
    def stack_states(self, states: dict[str, dict[str, Tensor]]) -> dict[str, Tensor]:
        """This network's state dict from its members' :class:`DiffusionTransformer` state dicts."""
        out: dict[str, Tensor] = {}
        stacked: dict[str, list[Tensor]] = {}
        for name in self.names:
            state = states[name]
            for key, value in state.items():
                if key.startswith("sample_in.0."):
                    out[f"sample_in.{name}.{key.removeprefix('sample_in.0.')}"] = value
                elif key.startswith("sample_in.2."):
                    stacked.setdefault(f"sample_hidden.{key.removeprefix('sample_in.2.')}", []).append(value)
                elif key.startswith("out."):
                    out[f"out.{name}.{key.removeprefix('out.')}"] = value
                elif ".self_attn.to_q." in key:
                    kv = state[key.replace(".to_q.", ".to_kv.")]
                    stacked.setdefault(key.replace(".to_q.", ".to_qkv."), []).append(torch.cat([value, kv]))
                elif ".self_attn.to_kv." not in key:
                    stacked.setdefault(key, []).append(value)
        for key, values in stacked.items():
            if len({tuple(v.shape) for v in values}) > 1:
                raise ValueError(
                    f"StackedDiffusionTransformer: '{key}' has the shapes {[tuple(v.shape) for v in values]} "
                    "in the members' weights; they must agree"
                )
            out[key] = torch.stack(values)
        return out

    def member_states(self, state: dict[str, Tensor] | None = None) -> dict[str, dict[str, Tensor]]:
        """Each member's :class:`DiffusionTransformer` state dict from this network's (default: its own)."""
        state = self.state_dict() if state is None else state
        out: dict[str, dict[str, Tensor]] = {name: {} for name in self.names}
        for key, value in state.items():
            head, _, rest = key.partition(".")
            if head in ("sample_in", "out"):
                name, _, param = rest.partition(".")
                out[name][f"{'sample_in.0' if head == 'sample_in' else 'out'}.{param}"] = value.clone()
                continue
            if head in ("condition_in", "condition_pos"):
                members = self.key_members[rest.partition(".")[0]]
            else:
                members = range(len(self.names))
            for a, j in enumerate(members):
                member = out[self.names[j]]
                if head == "sample_hidden":
                    member[f"sample_in.2.{rest}"] = value[a].clone()
                elif ".self_attn.to_qkv." in key:
                    q, kv = value[a].split([value.shape[1] // 3, 2 * value.shape[1] // 3])
                    member[key.replace(".to_qkv.", ".to_q.")] = q.clone()
                    member[key.replace(".to_qkv.", ".to_kv.")] = kv.clone()
                else:
                    member[key] = value[a].clone()
        return out

    # ------------------------------------------------------------------ computation
    def _indices(self, members: slice) -> range:
        indices = range(len(self.names))[members]
        if indices.step != 1 or not indices:
            raise ValueError(
                f"StackedDiffusionTransformer: members must be a contiguous slice, got {members}"
            )
        return indices

    def condition_tokens(
        self, conditions: dict[str, Tensor], members: slice
    ) -> dict[tuple[int, str], Tensor]:
        """The token groups ``(B, L_g, hidden)`` of each member in ``members``, keyed by (member, group)."""
        indices = self._indices(members)
        missing = {k for j in indices for k in self.member_groups[j]} - set(conditions)
        if missing:
            raise KeyError(f"DiffusionTransformer: condition groups {sorted(missing)} not given")
        tokens = {}
        for key, readers in self.key_members.items():
            rows = [a for a, j in enumerate(readers) if j in indices]
            if not rows:
                continue
            part = slice(rows[0], rows[-1] + 1)
            first, second = self.condition_in[key]["0"], self.condition_in[key]["2"]
            x = conditions[key]  # (B, L, d), read by every member in part: their first layers side by side
            B, L, d = x.shape
            w = first.weight[part]
            h = F.linear(x, w.reshape(-1, d), first.bias[part].reshape(-1))
            h = F.gelu(h, approximate="tanh").view(B, L, len(rows), -1).permute(2, 0, 1, 3)
            h = second(h, part) + self.condition_pos[key][part]
            norm = self.condition_norm.weight[readers[part]]
            h = F.rms_norm(h, norm.shape[-1:]) * norm[:, None, None]
            for a, j in enumerate(readers[part]):
                tokens[(j, key)] = h[a]
        return tokens

    def _layer_contexts(self, tokens: dict[tuple[int, str], Tensor], i: int, indices: range) -> list[Tensor]:
        return [tokens[(j, self.member_groups[j][i % len(self.member_groups[j])])] for j in indices]

    def encode_conditions(
        self, conditions: dict[str, Tensor], members: slice
    ) -> list[list[tuple[Tensor, Tensor]]]:
        """Every layer's cross-attention keys and values for each member in ``members``, for
        :meth:`forward`'s ``condition_kv`` (as :meth:`DiffusionTransformer.encode_conditions`)."""
        indices = self._indices(members)
        tokens = self.condition_tokens(conditions, members)
        return [
            [
                block.cross_attn.context_kv(j, c)
                for j, c in zip(indices, self._layer_contexts(tokens, i, indices), strict=True)
            ]
            for i, block in enumerate(self.blocks)
        ]

    def forward(
        self,
        samples: list[Tensor],
        timesteps: list[Tensor],
        conditions: dict[str, Tensor] | None = None,
        condition_kv: list[list[tuple[Tensor, Tensor]]] | None = None,
        members: slice = slice(None),
    ) -> list[Tensor]:
        """Each member's noise prediction ``(B, T, D_m)`` from its ``samples[a] (B, T, D_m)`` and
        ``timesteps[a] (B,)``; ``conditions`` holds every group the members read (a shared group once),
        or ``condition_kv`` their :meth:`encode_conditions`."""
        indices = self._indices(members)
        t = torch.stack([torch.as_tensor(ts, device=samples[0].device) for ts in timesteps])  # (n, B)
        if not t.is_floating_point() and len(self.time_table):
            features = self.time_table[t]
        else:
            features = self.time_proj(t.flatten()).view(*t.shape, -1)
        dtype = samples[0].dtype
        t_token = self.time_embed["linear_2"](
            F.silu(self.time_embed["linear_1"](features.to(dtype), members)), members
        )
        tokens_in = [
            F.linear(x, self.sample_in[self.names[j]].weight, self.sample_in[self.names[j]].bias)
            for j, x in zip(indices, samples, strict=True)
        ]
        x = self.sample_hidden(F.gelu(torch.stack(tokens_in), approximate="tanh"), members)
        x = torch.cat([t_token.unsqueeze(2), x], dim=2) + self.sample_pos[members]  # (n, B, T + 1, D)
        tokens = None if condition_kv is not None else self.condition_tokens(conditions, members)
        for i, block in enumerate(self.blocks):
            if condition_kv is None:
                x = block(x, self._layer_contexts(tokens, i, indices), None, members)
            else:
                x = block(x, None, condition_kv[i], members)
        x = self.out_norm(x, members)[:, :, 1:]
        return [
            F.linear(x[a], self.out[self.names[j]].weight, self.out[self.names[j]].bias)
            for a, j in enumerate(indices)
        ]


class MemberNet:
    """Member ``index`` of a :class:`StackedDiffusionTransformer`, called as its own
    :class:`DiffusionTransformer` (``net(sample, timestep, conditions)``, ``encode_conditions``): what
    a member's sampling reads. It holds no weights of its own."""

    def __init__(self, stacked: StackedDiffusionTransformer, index: int):
        self.stacked, self.index = stacked, index
        self.members = slice(index, index + 1)

    @property
    def condition_shapes(self) -> dict[str, tuple[int, int]]:
        return {k: self.stacked.condition_shapes[k] for k in self.stacked.member_groups[self.index]}

    def encode_conditions(self, conditions: dict[str, Tensor]) -> list[list[tuple[Tensor, Tensor]]]:
        return self.stacked.encode_conditions(conditions, self.members)

    def forward(
        self,
        sample: Tensor,
        timestep: Tensor,
        conditions: dict[str, Tensor] | None = None,
        condition_kv: list[list[tuple[Tensor, Tensor]]] | None = None,
    ) -> Tensor:
        timestep = torch.as_tensor(timestep, device=sample.device).expand(sample.shape[0])
        return self.stacked([sample], [timestep], conditions, condition_kv, self.members)[0]

    def __call__(self, *args, **kwargs) -> Tensor:
        return self.forward(*args, **kwargs)


class ConditionalDiffusion(nn.Module):
    """A ``(T, D)`` sequence model trained with DDPM and sampled with DDIM, conditioned on token groups.

    Subclasses (the three EgoAVFlow models) fix ``sample_dim`` and the condition groups.
    """

    def __init__(
        self,
        config: EgoAVFlowConfig,
        sample_dim: int,
        condition_shapes: dict[str, tuple[int, int]],
        prediction_type: str | None = None,
    ):
        super().__init__()
        self.config = config
        self.sample_dim = sample_dim
        # The network's output, "sample" (x0) or "epsilon"; None: the config's prediction_type.
        self.prediction_type = prediction_type or config.prediction_type
        self.net = DiffusionTransformer(
            sample_dim,
            config.horizon,
            condition_shapes,
            config.hidden_dim,
            config.num_layers,
            config.num_heads,
            config.mlp_ratio,
            config.dropout,
            config.num_train_timesteps,
        )
        scheduler_kwargs = {
            "num_train_timesteps": config.num_train_timesteps,
            "beta_start": config.beta_start,
            "beta_end": config.beta_end,
            "beta_schedule": config.beta_schedule,
            "clip_sample": config.clip_sample,
            "clip_sample_range": config.clip_sample_range,
            "prediction_type": self.prediction_type,
        }
        self.train_scheduler = DDPMScheduler(**scheduler_kwargs)
        self.sample_scheduler = DDIMScheduler(**scheduler_kwargs)
        # DDPMScheduler.add_noise's coefficients sqrt(alpha_bar_t), sqrt(1 - alpha_bar_t) for every t, as
        # buffers (on the model's device, not saved): add_noise recomputes and moves them at every call.
        alphas_cumprod = self.train_scheduler.alphas_cumprod
        self.register_buffer("sqrt_alpha_bar", alphas_cumprod**0.5, persistent=False)
        self.register_buffer("sqrt_one_minus_alpha_bar", (1 - alphas_cumprod) ** 0.5, persistent=False)

    def share_net(self, net: MemberNet) -> None:
        """Run on ``net``, one member of a :class:`StackedDiffusionTransformer` that owns the weights
        (this model's own transformer is dropped)."""
        del self.net
        self.net = net

    def loss(self, x0: Tensor, conditions: dict[str, Tensor], valid: Tensor | None = None) -> Tensor:
        """DDPM loss per sample ``(B,)``: MSE of the prediction at a random timestep, over ``valid`` steps."""
        noisy, t, target = self.training_sample(x0)
        return self.masked_error(self.net(noisy, t, conditions), target, valid)

    def training_sample(self, x0: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(x_t, t, target)`` of a DDPM training step: noise then timesteps drawn, in this order."""
        noise, t = self.draw_training_noise(x0)
        return self.noised(x0, noise, t)

    def draw_training_noise(self, x0: Tensor) -> tuple[Tensor, Tensor]:
        """The random part of a DDPM training step: ``(noise, t)``, noise then timesteps drawn."""
        noise = torch.randn_like(x0)
        t = torch.randint(0, self.config.num_train_timesteps, (x0.shape[0],), device=x0.device)
        return noise, t

    def noised(self, x0: Tensor, noise: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The deterministic part: ``(x_t, t, target)`` from the drawn ``noise`` and ``t``."""
        target = noise if self.prediction_type == "epsilon" else x0
        return self.add_noise(x0, noise, t), t, target

    @staticmethod
    def masked_error(prediction: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
        """MSE per sample ``(B,)`` over the ``valid (B, T)`` steps (all when None)."""
        err = F.mse_loss(prediction, target, reduction="none").mean(dim=-1)  # (B, T)
        if valid is None:
            return err.mean(dim=-1)
        valid = valid.to(err.dtype)
        return (err * valid).sum(dim=-1) / valid.sum(dim=-1).clamp_min(1.0)

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """``x_t`` of DDPM's forward process, as ``DDPMScheduler.add_noise`` computes it."""
        shape = (-1,) + (1,) * (x0.ndim - 1)
        a = self.sqrt_alpha_bar.to(x0.dtype)[t].view(shape)
        b = self.sqrt_one_minus_alpha_bar.to(x0.dtype)[t].view(shape)
        return a * x0 + b * noise

    def denoiser(self, conditions: dict[str, Tensor], repeats: int = 1) -> Denoiser:
        """``denoiser(x_nTD, t_n)`` for ``n = B * repeats`` sequences (sequence ``b * repeats + m`` is
        conditioned on row ``b``, as the SVDD sampler lays out its candidates).

        The conditions' tokens and every layer's cross-attention keys and values are computed here,
        once for the B distinct rows, and reused by every call: neither the K denoising steps nor the
        candidates recompute them.
        """
        if repeats < 1:
            raise ValueError(f"denoiser: repeats must be >= 1, got {repeats}")
        condition_kv = self.net.encode_conditions(conditions)
        B = next(iter(conditions.values())).shape[0]

        def denoise(x: Tensor, t: Tensor) -> Tensor:
            t = torch.as_tensor(t, device=x.device)
            t = t.expand(x.shape[0]) if t.ndim == 0 else t
            if repeats > 1 and x.shape[0] == B * repeats:
                # Identical candidates (SVDD's first step starts them all from the same x_K) need one pass.
                x_br, t_br = x.reshape(B, repeats, *x.shape[1:]), t.reshape(B, repeats)
                if torch.equal(x_br, x_br[:, :1].expand_as(x_br)) and torch.equal(
                    t_br, t_br[:, :1].expand_as(t_br)
                ):
                    out = self.net(x_br[:, 0], t_br[:, 0], condition_kv=condition_kv)
                    return out.repeat_interleave(repeats, dim=0)
            return self.net(x, t, condition_kv=condition_kv)

        return denoise

    @torch.no_grad()
    def sample(
        self,
        conditions: dict[str, Tensor],
        generator: torch.Generator | None = None,
        eta: float | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """DDIM sample ``(B, T, D)`` with ``num_inference_steps`` steps."""
        first = next(iter(conditions.values()))
        shape = (first.shape[0], self.config.horizon, self.sample_dim)
        if noise is None:
            noise = torch.randn(
                shape, generator=generator, device=generator.device if generator else first.device
            )
        x = noise.to(device=first.device, dtype=first.dtype)
        eta = self.config.ddim_eta if eta is None else eta
        scheduler = self.sample_scheduler
        scheduler.set_timesteps(self.config.num_inference_steps, device=first.device)
        denoise = self.denoiser(conditions)
        for t in scheduler.timesteps:
            x = scheduler.step(denoise(x, t), t, x, eta=eta, generator=generator).prev_sample
        return x
