"""The diffusion transformer shared by pi_r, f and pi_v (RDT-style, paper IV-A), and its DDPM objective.

Backbone as in RDT (Liu et al. 2024): the noisy sequence (one token per horizon step) with a prepended
timestep token goes through blocks of self-attention, cross-attention to condition tokens and a
feed-forward layer, each pre-normalised with RMSNorm; queries and keys are RMS-normalised too
(QK-norm). Each condition type (flow history, proprioception history, ...) is its own token group and
the blocks cycle through the groups, layer ``i`` attending to group ``i mod G``.

The attention is written out because ``torch.nn.MultiheadAttention`` has no QK-norm; the timestep
embedding and the noise schedulers are diffusers'.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F  # noqa: N812
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from torch import Tensor, nn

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

    def loss(self, x0: Tensor, conditions: dict[str, Tensor], valid: Tensor | None = None) -> Tensor:
        """DDPM loss per sample ``(B,)``: MSE of the prediction at a random timestep, over ``valid`` steps."""
        noise = torch.randn_like(x0)
        t = torch.randint(0, self.config.num_train_timesteps, (x0.shape[0],), device=x0.device)
        noisy = self.add_noise(x0, noise, t)
        target = noise if self.prediction_type == "epsilon" else x0
        err = F.mse_loss(self.net(noisy, t, conditions), target, reduction="none").mean(dim=-1)  # (B, T)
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
