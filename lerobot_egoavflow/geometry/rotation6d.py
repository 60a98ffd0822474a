"""The continuous 6D rotation representation of Zhou et al. (CVPR 2019).

A rotation is written as its first two columns ``[R[:, 0], R[:, 1]]`` (6 numbers). Decoding runs
Gram-Schmidt: ``x = a1 / |a1|``, ``z = (x cross a2) / |.|``, ``y = z cross x``. Any 6-vector whose two
halves are not parallel decodes to a valid rotation, which is why diffusion models predict it.
Both numpy and torch inputs are accepted (the policy decodes its samples on the tensor side).
"""

from __future__ import annotations

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor


def matrix_to_rot6d(R: ArrayLike) -> ArrayLike:
    """``(..., 3, 3)`` rotation matrices to ``(..., 6)``: column 0 then column 1."""
    cols = R[..., :, :2]
    return (
        torch.cat([cols[..., 0], cols[..., 1]], dim=-1)
        if isinstance(R, torch.Tensor)
        else np.concatenate([cols[..., 0], cols[..., 1]], axis=-1)
    )


def rot6d_to_matrix(r6: ArrayLike, eps: float = 1e-9) -> ArrayLike:
    """``(..., 6)`` to ``(..., 3, 3)`` by Gram-Schmidt (columns x, y, z)."""
    if isinstance(r6, torch.Tensor):
        a1, a2 = r6[..., :3], r6[..., 3:6]
        x = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(eps)
        z = torch.linalg.cross(x, a2, dim=-1)
        z = z / z.norm(dim=-1, keepdim=True).clamp_min(eps)
        y = torch.linalg.cross(z, x, dim=-1)
        return torch.stack([x, y, z], dim=-1)
    r6 = np.asarray(r6, dtype=np.float64)
    a1, a2 = r6[..., :3], r6[..., 3:6]
    x = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), eps)
    z = np.cross(x, a2)
    z = z / np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), eps)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)
