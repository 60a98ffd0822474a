"""2D point tracks as CoTracker3 and the public EgoAVFlow code hold them -> (T, N, 2) image pixels.

Tracks are rescaled from the resolution they were computed at: the EgoAVFlow zarr's 256 x 256, the
``video_hw`` saved with CoTracker's outputs, or ``--track-resolution``. CoTracker's own outputs do not
say which video size they belong to and a downscaled video's tracks still lie inside the image, so a
CoTracker file without ``video_hw`` needs ``--track-resolution`` (one error says so). Visible track
points outside the image by more than :data:`OUTSIDE_TOLERANCE_PX` give one error naming the probable
resolution mismatch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_egoavflow.errors import RawFormatError
from lerobot_egoavflow.geometry.camera import PinholeCamera

TRACK_FORMATS = {
    "cotracker": "CoTracker3 predictor outputs saved with torch.save (.pt) or np.savez (.npz): pred_tracks "
    "(B, T, N, 2), pred_visibility (B, T, N), optional queries (B, N, 3) as (t, x, y), video_hw (H, W) of "
    "the tracked video (else --track-resolution)",
    "egoavflow-zarr": "the public EgoAVFlow code's zarr: dift_pixel_tracking_sequence (N, T, 3) "
    "[x, y, visibility] at its tracking resolution (256 x 256)",
    "canonical": "cotracker.npz of the raw layout (tracks (T, N, 2), visibility (T, N))",
}
COTRACKER_THRESHOLD = {"offline": 0.9, "online": 0.6}  # float visibility cut (CoTracker's own)
EGOAVFLOW_TRACKING_WH = (256, 256)  # the public code's tracking resolution
OUTSIDE_TOLERANCE_PX = 4.0  # visible points may lie this far outside the image (sub-pixel drift)
ZARR_TRACKS_KEY = "dift_pixel_tracking_sequence"


@dataclass
class Tracks:
    tracks: np.ndarray  # (T, N, 2) pixels (u, v) of the colour images
    visibility: np.ndarray  # (T, N) bool


def _fail(file: str, field: str, reason: str) -> RawFormatError:
    return RawFormatError(None, file, field, reason)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        if path.suffix in (".pt", ".pth"):
            import torch

            data = torch.load(path, map_location="cpu", weights_only=True)
            if not isinstance(data, dict):
                raise _fail(path.name, "-", "must hold a dict of tensors")
            return {k: np.asarray(v.numpy() if hasattr(v, "numpy") else v) for k, v in data.items()}
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except RawFormatError:
        raise
    except Exception as e:  # numpy/zip/torch raise many types for damaged files
        raise _fail(path.name, "-", f"unreadable ({type(e).__name__}: {e})") from e


def read_cotracker(
    path: Path, mode: str = "offline"
) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    """``pred_tracks`` (B, T, N, 2) and ``pred_visibility`` (B, T, N) of one video (B = 1), and the
    ``(W, H)`` of the video they were tracked on when the file says (``video_hw``, see the saving
    snippet in docs/raw_format.md); CoTracker's outputs do not say it themselves.

    Float visibilities are cut at CoTracker's threshold of ``mode``; with ``queries`` (t, x, y), an
    online run's points are hidden before their query frame (the tracker has not seen them yet).
    """
    a = _arrays(path)
    for key in ("pred_tracks", "pred_visibility"):
        if key not in a:
            alt = {"pred_tracks": "tracks", "pred_visibility": "visibility"}[key]
            if alt not in a:
                raise _fail(path.name, key, f"missing array (found {sorted(a)})")
            a[key] = a[alt]
    tracks = np.asarray(a["pred_tracks"], dtype=np.float64)
    vis = np.asarray(a["pred_visibility"])
    if tracks.ndim == 4:
        if tracks.shape[0] != 1:
            raise _fail(path.name, "pred_tracks", f"batch of {tracks.shape[0]} videos, expected 1")
        tracks = tracks[0]
    if vis.ndim == 4 and vis.shape[-1] == 1:
        vis = vis[..., 0]
    if vis.ndim == 3:
        vis = vis[0]
    if tracks.ndim != 3 or tracks.shape[-1] != 2 or vis.shape != tracks.shape[:2]:
        raise _fail(
            path.name,
            "pred_tracks",
            f"shapes {tracks.shape} / {vis.shape}, expected (1, T, N, 2) / (1, T, N)",
        )
    if not np.isfinite(tracks).all():
        raise _fail(path.name, "pred_tracks", "NaN or inf values")
    if vis.dtype != bool:
        vis = vis > COTRACKER_THRESHOLD[mode] if np.issubdtype(vis.dtype, np.floating) else vis != 0
    if "queries" in a and mode == "online":
        q = np.asarray(a["queries"]).reshape(-1, 3)
        if len(q) == tracks.shape[1]:
            vis = vis & (np.arange(len(tracks))[:, None] >= np.rint(q[:, 0])[None, :])
    video_wh = None
    if "video_hw" in a:
        hw = np.asarray(a["video_hw"]).reshape(-1)
        video_wh = (int(hw[-1]), int(hw[-2]))
    return tracks, vis, video_wh


def read_egoavflow_zarr(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``dift_pixel_tracking_sequence`` (N, T, 3) from the public code's episode zarr."""
    try:
        import zarr
    except ImportError as e:  # pragma: no cover - zarr is a dependency
        raise _fail(path.name, "-", "reading zarr needs zarr (pip install 'zarr>=2.18,<4')") from e
    try:
        group = zarr.open_group(str(path), mode="r")
        seq = np.asarray(group[ZARR_TRACKS_KEY][...], dtype=np.float64)
    except KeyError as e:
        raise _fail(path.name, ZARR_TRACKS_KEY, "missing array") from e
    except Exception as e:  # zarr raises many types for damaged stores
        raise _fail(path.name, "-", f"unreadable zarr ({type(e).__name__}: {e})") from e
    if seq.ndim != 3 or seq.shape[2] != 3:
        raise _fail(path.name, ZARR_TRACKS_KEY, f"shape {seq.shape}, expected (N, T, 3)")
    if not np.isfinite(seq).all():
        raise _fail(path.name, ZARR_TRACKS_KEY, "NaN or inf values")
    return seq[..., :2].transpose(1, 0, 2), seq[..., 2].T > 0.5


def to_image_pixels(
    tracks_tn2: np.ndarray,
    vis_tn: np.ndarray,
    camera: PinholeCamera,
    file: str,
    tracking_wh: tuple[int, int] | None,
) -> Tracks:
    """Rescale from ``tracking_wh`` (pixel-centre convention) to the colour image and check the bounds.

    ``tracking_wh=None``: the tracks are in the colour images' pixels (the canonical layout).
    """
    tracks = np.array(tracks_tn2, dtype=np.float64)
    if tracking_wh is not None and tuple(tracking_wh) != (camera.width, camera.height):
        sx, sy = camera.width / tracking_wh[0], camera.height / tracking_wh[1]
        tracks[..., 0] = (tracks[..., 0] + 0.5) * sx - 0.5
        tracks[..., 1] = (tracks[..., 1] + 0.5) * sy - 0.5
    seen = tracks[vis_tn]
    if len(seen):
        lo, hi = seen.min(axis=0), seen.max(axis=0)
        tol = OUTSIDE_TOLERANCE_PX
        if lo.min() < -tol or hi[0] > camera.width - 1 + tol or hi[1] > camera.height - 1 + tol:
            at = f"at {tracking_wh[0]}x{tracking_wh[1]}" if tracking_wh else "at the image size"
            raise _fail(
                file,
                "tracks",
                f"visible track points reach x {lo[0]:.0f}..{hi[0]:.0f}, y {lo[1]:.0f}..{hi[1]:.0f}, outside "
                f"the {camera.width}x{camera.height} image (read {at}): the tracks were probably computed "
                f"at another resolution; pass it with --track-resolution WxH",
            )
    return Tracks(tracks, np.asarray(vis_tn, dtype=bool))
