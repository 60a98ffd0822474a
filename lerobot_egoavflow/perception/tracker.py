"""Online 2D point tracking: OpenCV's pyramidal Lucas-Kanade with a forward-backward check.

Each point is tracked from the last image it was seen in (its template) to the live image, starting
from a predicted pixel (:func:`track_points`' ``guess_n2``): on a rig the camera's own motion is known
(Z1 kinematics + hand-eye), so projecting the point's last 3D position into the new view removes most
of the image motion and leaves LK only the scene's. A track is kept when the backward track from the
found pixel returns within ``fb_max_px`` of where it started (the standard forward-backward error,
Kalal et al. 2010), which rejects points that were occluded or slid along an edge.

CoTracker3's online model, where its checkpoint is on disk, is the learned alternative
(:class:`CoTrackerOnline`); it is never downloaded at run time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


@dataclass(frozen=True)
class LKConfig:
    window_px: int = 21  # side of LK's search window at each pyramid level
    levels: int = 3  # pyramid levels above the full image
    iterations: int = 30  # iterations per level
    epsilon: float = 0.01  # convergence threshold, pixels
    fb_max_px: float = 1.0  # forward-backward error above which a track is dropped
    min_eigen: float = 1e-3  # LK's minimum eigenvalue threshold (textureless windows are dropped)


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 grey image from RGB ``(H, W, 3)`` or grey ``(H, W)``."""
    image = np.ascontiguousarray(image)
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def track_points(
    source_gray: np.ndarray,
    source_uv_n2: np.ndarray,
    target_gray: np.ndarray,
    guess_n2: np.ndarray | None = None,
    config: LKConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Track ``source_uv_n2`` from ``source_gray`` to ``target_gray``; returns ``(uv_n2, ok_n)``.

    ``guess_n2`` is where each point is expected in the target (default: where it was). ``ok`` is
    LK's status, a finite result inside the image, and the forward-backward check.
    """
    cfg = config or LKConfig()
    uv, status, fb = track_points_fb(source_gray, source_uv_n2, target_gray, guess_n2, cfg)
    return uv, status & (fb <= cfg.fb_max_px)


def track_points_fb(
    source_gray: np.ndarray,
    source_uv_n2: np.ndarray,
    target_gray: np.ndarray,
    guess_n2: np.ndarray | None = None,
    config: LKConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`track_points` before its forward-backward check: ``(uv_n2, status_n, fb_error_px_n)``,
    ``status`` being LK's status both ways and a finite result inside the image."""
    cfg = config or LKConfig()
    src = np.asarray(source_uv_n2, dtype=np.float32).reshape(-1, 1, 2)
    n = len(src)
    if n == 0:
        return np.empty((0, 2)), np.empty(0, dtype=bool), np.empty(0)
    guess = src.copy() if guess_n2 is None else np.asarray(guess_n2, dtype=np.float32).reshape(-1, 1, 2)
    guess = np.where(np.isfinite(guess), guess, src)
    lk = {
        "winSize": (cfg.window_px, cfg.window_px),
        "maxLevel": cfg.levels,
        "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.iterations, cfg.epsilon),
        "minEigThreshold": cfg.min_eigen,
    }
    fwd, st_f, _ = cv2.calcOpticalFlowPyrLK(
        source_gray, target_gray, src, guess.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk
    )
    back, st_b, _ = cv2.calcOpticalFlowPyrLK(
        target_gray, source_gray, fwd, src.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk
    )
    fwd, back = fwd.reshape(-1, 2).astype(np.float64), back.reshape(-1, 2).astype(np.float64)
    h, w = target_gray.shape[:2]
    inside = np.all(np.isfinite(fwd), axis=1) & (fwd[:, 0] >= 0) & (fwd[:, 0] <= w - 1)
    inside &= (fwd[:, 1] >= 0) & (fwd[:, 1] <= h - 1)
    fb = np.linalg.norm(back - src.reshape(-1, 2), axis=1)
    status = (st_f.reshape(-1) == 1) & (st_b.reshape(-1) == 1) & inside
    return fwd, status, np.where(np.isfinite(fb), fb, np.inf)


class CoTrackerOnline:
    """CoTracker3's online predictor from a checkpoint on disk (``torch.hub`` would download it).

    Needs the ``cotracker`` package (facebookresearch/co-tracker, installed from its repository) and its
    ``scaled_online.pth``. Fed a sliding window of frames, it returns each query's pixel and visibility.
    """

    def __init__(self, checkpoint: str | Path, device: str = "cpu"):
        path = Path(checkpoint)
        if not path.is_file():
            raise FileNotFoundError(
                f"CoTracker3 checkpoint {path} not found: download scaled_online.pth once (it is never "
                "fetched at run time) and pass its path, or use the default Lucas-Kanade tracker"
            )
        try:
            from cotracker.predictor import CoTrackerOnlinePredictor
        except ImportError as e:
            raise ImportError(
                "CoTracker3 online needs the 'cotracker' package: pip install "
                "git+https://github.com/facebookresearch/co-tracker (or use the Lucas-Kanade tracker)"
            ) from e
        self.model = CoTrackerOnlinePredictor(checkpoint=str(path)).to(device)
        self.device = device
        self._frames: list[np.ndarray] = []
        self._queries = None

    def start(self, rgb: np.ndarray, uv_n2: np.ndarray) -> None:
        """Queries ``(N, 2)`` in the first frame ``rgb``."""
        import torch

        uv = torch.as_tensor(np.asarray(uv_n2, dtype=np.float32))
        self._queries = torch.cat([torch.zeros(len(uv), 1), uv], dim=1)[None].to(self.device)  # (1, N, 3)
        self._frames = [np.asarray(rgb)]
        self._first = True

    def step(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The queries' pixels ``(N, 2)`` and visibility ``(N,)`` in ``rgb`` (CoTracker's online window)."""
        import torch

        if self._queries is None:
            raise RuntimeError("CoTrackerOnline.step before start()")
        self._frames.append(np.asarray(rgb))
        window = self._frames[-2 * self.model.step :]
        video = torch.as_tensor(np.stack(window)).permute(0, 3, 1, 2)[None].float().to(self.device)
        tracks, visibility = self.model(video_chunk=video, is_first_step=self._first, queries=self._queries)
        self._first = False
        if tracks is None:  # the model's first window is not full yet
            return np.full((self._queries.shape[1], 2), np.nan), np.zeros(self._queries.shape[1], dtype=bool)
        return tracks[0, -1].cpu().numpy().astype(np.float64), visibility[0, -1].cpu().numpy().astype(bool)
