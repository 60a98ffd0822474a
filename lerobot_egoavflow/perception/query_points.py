"""Where the query points are in the first frame: given as pixels, or transferred from a reference image.

On a rig the operator clicks the ``N`` query points once on a reference image of the object (the
paper annotates six points on the object and the goal); at run time they are found again in the live
first frame by feature matching: ORB keypoints of both images, matched with a ratio test, a
homography fitted with RANSAC (a good model for a roughly planar patch or a small change of view),
and the reference pixels mapped through it.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np


class QueryPointError(ValueError):
    """Query points cannot be read or found; the message names the file or image and the reason."""


def load_query_pixels(path: str | Path) -> np.ndarray:
    """Pixels ``(N, 2)`` from a JSON file: ``[[u, v], ...]`` or ``{"points": [[u, v], ...]}``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise QueryPointError(f"{path}: cannot read query points ({e})") from e
    points = data.get("points") if isinstance(data, dict) else data
    uv = np.asarray(points, dtype=np.float64) if points is not None else np.empty((0,))
    if uv.ndim != 2 or uv.shape[1] != 2 or len(uv) == 0 or not np.all(np.isfinite(uv)):
        raise QueryPointError(f"{path}: points: expected a non-empty list of [u, v] pixels, got {points!r}")
    return uv


def parse_query_pixels(text: str) -> np.ndarray:
    """Pixels ``(N, 2)`` from a command-line string ``"u,v;u,v;..."``."""
    try:
        uv = np.array([[float(c) for c in p.split(",")] for p in text.split(";") if p.strip()])
    except ValueError as e:
        raise QueryPointError(f"query points {text!r}: expected 'u,v;u,v;...' ({e})") from e
    if uv.ndim != 2 or uv.shape[1] != 2 or len(uv) == 0:
        raise QueryPointError(f"query points {text!r}: expected 'u,v;u,v;...'")
    return uv


def transfer_query_pixels(
    reference_rgb: np.ndarray,
    reference_uv_n2: np.ndarray,
    image_rgb: np.ndarray,
    n_features: int = 2000,
    ratio: float = 0.75,
    ransac_px: float = 3.0,
    min_inliers: int = 12,
) -> np.ndarray:
    """The reference image's query pixels found in ``image_rgb`` (``(N, 2)``), by ORB + homography.

    Raises :class:`QueryPointError` when too few features match (another object, too little texture).
    """
    orb = cv2.ORB_create(nfeatures=n_features)
    gray_ref = cv2.cvtColor(np.ascontiguousarray(reference_rgb), cv2.COLOR_RGB2GRAY)
    gray_img = cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2GRAY)
    kp_ref, des_ref = orb.detectAndCompute(gray_ref, None)
    kp_img, des_img = orb.detectAndCompute(gray_img, None)
    if des_ref is None or des_img is None:
        raise QueryPointError("query point transfer: no ORB features in the reference or the live image")
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(des_ref, des_img, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    if len(good) < min_inliers:
        raise QueryPointError(
            f"query point transfer: {len(good)} feature matches, at least {min_inliers} needed "
            "(is the object in view?)"
        )
    src = np.float32([kp_ref[m.queryIdx].pt for m in good])
    dst = np.float32([kp_img[m.trainIdx].pt for m in good])
    H, inliers = cv2.findHomography(src, dst, cv2.RANSAC, ransac_px)
    if H is None or int(inliers.sum()) < min_inliers:
        n = 0 if inliers is None else int(inliers.sum())
        raise QueryPointError(f"query point transfer: {n} RANSAC inliers, at least {min_inliers} needed")
    uv = np.asarray(reference_uv_n2, dtype=np.float64).reshape(-1, 1, 2)
    return cv2.perspectiveTransform(uv, H).reshape(-1, 2)
