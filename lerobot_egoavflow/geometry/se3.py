"""SE(3) helpers on numpy arrays, batched over any leading dimensions.

``T_a_b`` maps points in frame ``b`` to frame ``a``. Rotations are 3x3 matrices; quaternions are
``(x, y, z, w)`` as DROID-SLAM and the TUM format write them.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations ``(..., 3, 3)`` and translations ``(..., 3)`` into ``(..., 4, 4)``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T_a_b: np.ndarray) -> np.ndarray:
    """Return ``T_b_a`` using the rigid-body structure (no general matrix inverse)."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    R_t = np.swapaxes(T_a_b[..., :3, :3], -1, -2)
    t = T_a_b[..., :3, 3]
    return make_transform(R_t, -np.einsum("...ij,...j->...i", R_t, t))


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Map points ``p_b`` of shape ``(..., 3)`` into frame ``a``.

    A single ``T_a_b`` ``(4, 4)`` applies to every point. A batch ``(*B, 4, 4)`` applies to points
    ``(*B, *K, 3)``: its batch dimensions must lead the points' dimensions.
    """
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    p_b = np.asarray(p_b, dtype=np.float64)
    n_point_dims = p_b.ndim - 1 - (T_a_b.ndim - 2)
    if n_point_dims < 0:
        raise ValueError(f"points {p_b.shape} have fewer leading dims than transforms {T_a_b.shape}")
    expand = (slice(None),) * (T_a_b.ndim - 2) + (None,) * n_point_dims
    R = T_a_b[..., :3, :3][expand]
    t = T_a_b[..., :3, 3][expand]
    return np.einsum("...ij,...j->...i", R, p_b) + t


def quat_xyzw_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` in ``x, y, z, w`` order to rotation matrices; normalises first."""
    return Rotation.from_quat(np.asarray(q_xyzw, dtype=np.float64)).as_matrix()


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` to unit quaternions ``(x, y, z, w)`` with ``w >= 0``.

    A matrix that is not quite orthonormal gives the quaternion of the nearest rotation.
    """
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return q * np.where(q[..., 3:4] < 0, -1.0, 1.0)


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle vectors ``(..., 3)`` (angle = norm, radians) to rotation matrices."""
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix()


def interpolate_rotation(R_a: np.ndarray, R_b: np.ndarray, s: float | np.ndarray) -> np.ndarray:
    """The rotation a fraction ``s`` (scalar or ``(K,)``) of the geodesic from ``R_a`` to ``R_b``."""
    ends = Rotation.from_matrix(
        np.stack([np.asarray(R_a, dtype=np.float64), np.asarray(R_b, dtype=np.float64)])
    )
    return Slerp([0.0, 1.0], ends)(s).as_matrix()


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray | None = None) -> np.ndarray:
    """Geodesic angle (radians) of ``R_a`` or, with ``R_b``, of the relative rotation ``R_a^T R_b``.

    The trace formula rather than ``Rotation.from_matrix(R).magnitude()``: the pairwise batches of
    the marker-frame consensus are 5x faster without scipy's re-orthonormalisation, and the angles
    compared there are degrees, far above the formula's ~1e-8 rad resolution near zero.
    """
    R = np.asarray(R_a, dtype=np.float64)
    if R_b is not None:
        R = np.swapaxes(R, -1, -2) @ np.asarray(R_b, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))
