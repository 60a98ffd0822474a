"""3D flow (paper section III-A, "Scene description via 3D flow").

A 3D flow ``F_t`` is an ``(N, 4)`` array per frame: the 3D position of each of ``N`` query points and a
tracking indicator (1 = observed in this frame, 0 = not). The converter builds it from 2D tracks
(CoTracker) and a depth image; the simulation builds it from known 3D points; the policy predicts it.

Indicator
    ``visible AND valid depth``: the tracker sees the point and the depth camera measured it (a robust
    window median, see :func:`robust_depth_at`).

Last-valid rule (:func:`hold_last_valid`)
    A point that is not observed keeps its last observed 3D position *in the frame the flow is written
    in*, with indicator 0. Before its first observation a point takes its first observed position
    (back-filled), so every position is a real measurement; a point never observed in the episode is
    all zeros with indicator 0. :func:`flow_to_frame` re-applies the rule after changing frames, so a
    held point stays fixed in the marker frame instead of riding along with the moving camera.
"""

from __future__ import annotations

import warnings

import numpy as np

from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.se3 import transform_points

DEFAULT_DEPTH_WINDOW = 5  # pixels; odd side of the square window of the robust depth
DEFAULT_DEPTH_RANGE_M = (0.1, 3.0)  # metres; D435 readings outside are rejected
DEFAULT_MIN_VALID_FRACTION = 0.3  # share of same-surface pixels a window needs for a depth reading
DEFAULT_SAME_SURFACE_M = 0.015  # metres; window pixels farther than this from the centre are another surface


def robust_depth_at(
    depth_thw: np.ndarray,
    uv_tk2: np.ndarray,
    window: int = DEFAULT_DEPTH_WINDOW,
    depth_range_m: tuple[float, float] = DEFAULT_DEPTH_RANGE_M,
    min_valid_fraction: float = DEFAULT_MIN_VALID_FRACTION,
    same_surface_m: float = DEFAULT_SAME_SURFACE_M,
    depth_scale: float = 1.0,
    surface: str = "centre",
) -> np.ndarray:
    """Median depth in a ``window x window`` patch around each pixel, NaN where unreliable.

    Depth values of 0 (no measurement), non-finite or outside ``depth_range_m`` are ignored. Of the
    rest, only those within ``same_surface_m`` of the centre pixel (of the patch median when the centre
    has no reading) count, so a patch straddling an occluding edge measures the tracked surface, not
    its neighbour. A reading needs ``min_valid_fraction`` of the patch and the centre inside the image.
    The median of a patch on a planar surface equals its centre value, while it rejects noise and holes.
    ``surface="nearest"`` measures the patch's nearest surface instead (the readings within
    ``same_surface_m`` of its nearest reading): a thin part or a silhouette whose centre pixel reads the
    background behind it.

    Args:
        depth_thw: depth images ``(T, H, W)``, ``depth_scale`` metres per unit: metres (1.0), or the
            recorder's raw uint16 (0.001 for a RealSense), so a whole episode is never converted to
            float, only the patches read here.
        uv_tk2: pixel positions ``(T, K, 2)`` (``u`` column, ``v`` row, OpenCV convention).
    Returns:
        ``(T, K)`` depth in metres, NaN where no reliable reading exists.
    """
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd number, got {window}")
    if surface not in ("centre", "nearest"):
        raise ValueError(f"surface must be 'centre' or 'nearest', got {surface!r}")
    depth = np.asarray(depth_thw)
    uv = np.asarray(uv_tk2, dtype=np.float64)
    T, H, W = depth.shape
    if uv.shape[0] != T or uv.shape[-1] != 2:
        raise ValueError(f"uv {uv.shape} does not match depth {depth.shape}")
    with np.errstate(invalid="ignore"):
        u = np.rint(uv[..., 0])
        v = np.rint(uv[..., 1])
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u = np.where(inside, u, 0).astype(np.int64)
    v = np.where(inside, v, 0).astype(np.int64)
    half = window // 2
    offsets = np.arange(-half, half + 1)
    rows = np.clip(v[..., None, None] + offsets[:, None], 0, H - 1)  # (T, K, w, 1)
    cols = np.clip(u[..., None, None] + offsets[None, :], 0, W - 1)  # (T, K, 1, w)
    t_idx = np.arange(T)[:, None, None, None]
    patch = depth[t_idx, rows, cols].astype(np.float64).reshape(*u.shape, window * window)
    if depth_scale != 1.0:
        patch *= depth_scale
    # Clipping at the border repeats edge pixels; mask them so they are not counted twice.
    row_ok = (v[..., None] + offsets >= 0) & (v[..., None] + offsets < H)
    col_ok = (u[..., None] + offsets >= 0) & (u[..., None] + offsets < W)
    in_bounds = (row_ok[..., :, None] & col_ok[..., None, :]).reshape(patch.shape)
    lo, hi = depth_range_m
    with np.errstate(invalid="ignore"):
        ok = in_bounds & np.isfinite(patch) & (patch >= lo) & (patch <= hi)
    patch = np.where(ok, patch, np.nan)
    centre = patch[..., (window * window) // 2]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN patches: no reading at all
        if surface == "nearest":
            ref = np.nanmin(patch, axis=-1)
        else:
            ref = np.where(np.isfinite(centre), centre, np.nanmedian(patch, axis=-1))
        same_surface = np.abs(patch - ref[..., None]) <= same_surface_m
        value = np.nanmedian(np.where(same_surface, patch, np.nan), axis=-1)
    enough = same_surface.sum(-1) >= max(1, int(np.ceil(min_valid_fraction * window * window)))
    return np.where(inside & enough, value, np.nan)


def hold_last_valid(points_tn3: np.ndarray, valid_tn: np.ndarray) -> np.ndarray:
    """Apply the last-valid rule along time (axis 0) to ``(T, N, D)`` values with validity ``(T, N)``.

    Invalid entries take the most recent valid value of the same point; entries before a point's first
    valid frame take that first valid value; a point that is never valid becomes zeros.
    """
    points = np.asarray(points_tn3, dtype=np.float64)
    valid = np.asarray(valid_tn, dtype=bool)
    if points.shape[:2] != valid.shape:
        raise ValueError(f"points {points.shape} and valid {valid.shape} disagree")
    T = valid.shape[0]
    if T == 0:
        return points.copy()
    frame = np.arange(T)[:, None]
    last = np.maximum.accumulate(np.where(valid, frame, -1), axis=0)  # (T, N) index of last valid frame
    ever = valid.any(axis=0)
    first = np.argmax(valid, axis=0)  # first valid frame (0 if never valid)
    src = np.where(last >= 0, last, first[None, :])
    out = np.take_along_axis(points, src[..., None], axis=0)
    out[:, ~ever] = 0.0
    return out


def unproject_tracks(
    tracks_tn2: np.ndarray,
    visibility_tn: np.ndarray,
    depth_thw: np.ndarray,
    camera: PinholeCamera,
    window: int = DEFAULT_DEPTH_WINDOW,
    depth_range_m: tuple[float, float] = DEFAULT_DEPTH_RANGE_M,
    min_valid_fraction: float = DEFAULT_MIN_VALID_FRACTION,
    same_surface_m: float = DEFAULT_SAME_SURFACE_M,
    depth_scale: float = 1.0,
) -> np.ndarray:
    """2D tracks and depth to the camera-frame 3D flow ``(T, N, 4)`` with the last-valid rule.

    ``depth_thw`` is in units of ``depth_scale`` metres (see :func:`robust_depth_at`). Row ``t`` is in
    the camera frame of frame ``t``. Held positions (indicator 0) are held in that
    per-frame camera frame; pass the result through :func:`flow_to_frame` to hold them in a fixed
    frame instead.
    """
    tracks = np.asarray(tracks_tn2, dtype=np.float64)
    vis = np.asarray(visibility_tn, dtype=bool)
    if tracks.shape[:2] != vis.shape or tracks.shape[-1] != 2:
        raise ValueError(f"tracks {tracks.shape} and visibility {vis.shape} disagree")
    z = robust_depth_at(
        depth_thw, tracks, window, depth_range_m, min_valid_fraction, same_surface_m, depth_scale
    )
    indicator = vis & np.isfinite(z)
    points = camera.unproject(tracks, np.where(indicator, z, 0.0))
    points = hold_last_valid(points, indicator)
    return np.concatenate([points, indicator[..., None].astype(np.float64)], axis=-1)


def flow_to_frame(flow_tn4: np.ndarray, T_a_cam_t44: np.ndarray) -> np.ndarray:
    """Express a camera-frame flow in frame ``a`` (one ``T_a_cam`` per frame, or one for all).

    Observed points are transformed; unobserved ones are re-held in frame ``a`` by the last-valid rule.
    """
    flow = np.asarray(flow_tn4, dtype=np.float64)
    T = np.asarray(T_a_cam_t44, dtype=np.float64)
    if T.ndim == 2:
        T = np.broadcast_to(T, (flow.shape[0], 4, 4))
    if T.shape != (flow.shape[0], 4, 4):
        raise ValueError(f"transforms {T.shape} do not match flow {flow.shape}")
    indicator = flow[..., 3] > 0.5
    points = hold_last_valid(transform_points(T, flow[..., :3]), indicator)
    return np.concatenate([points, flow[..., 3:4]], axis=-1)
