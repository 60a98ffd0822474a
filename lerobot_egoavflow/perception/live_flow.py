"""The live 3D flow ``F_t`` (paper section III-A) from the colour and depth stream and the camera's pose.

Every tick, for each query point:

1. its motion is predicted from its *support corners*: Shi-Tomasi corners seeded around it on its own
   surface (within ``support_radius_m`` in 3D), tracked frame to frame by Lucas-Kanade from a
   constant-velocity prior; the median 3D displacement of the surviving ones moves the point (a rigid
   object's query points often sit on silhouettes or thin parts where LK alone slides off);
2. the predicted position is projected into the live camera (its pose known on a rig from the Z1's
   kinematics and the hand-eye calibration): a predicted pixel and depth;
3. the last image the point was seen in (its template) is warped into the live view with the live depth
   and both camera poses (:func:`warp_to_view`), and LK refines the predicted pixel from the warped
   template to the live image, with a forward-backward check
   (:func:`~lerobot_egoavflow.perception.tracker.track_points`); a supported point may move at most
   ``max_correction_px`` from its prediction. A point LK loses is looked for at its predicted pixel;
4. the depth at the found pixel is read as the converter reads it (a robust window median,
   :func:`~lerobot_egoavflow.flow3d.robust_depth_at`) and unprojected into the marker frame;
5. depth consistency (the public EgoAVFlow code's rule): a reading more than ``max_depth_jump_m`` (10 cm)
   from the predicted depth is another surface, so the point is occluded (``same_surface_m`` for a
   point found at its prediction alone);
6. the last-valid rule of the converter (:func:`~lerobot_egoavflow.flow3d.hold_last_valid`): an unseen
   point keeps its last observed position in the marker frame, with indicator 0.

A point that has no image of its own yet (occluded when tracking started) is found by depth alone: it
counts as seen when the live depth at its predicted pixel is its predicted depth within
``same_surface_m``; its image there becomes its template. Unlike the converter, which sees the whole
episode, a live point is never back-filled from the future: before its first observation it sits at
its initial position with indicator 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from lerobot_egoavflow.flow3d import DEFAULT_DEPTH_WINDOW, hold_last_valid, robust_depth_at
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.se3 import invert_transform, transform_points

from .tracker import LKConfig, to_gray, track_points


@dataclass(frozen=True)
class LiveFlowConfig:
    lk: LKConfig = field(default_factory=LKConfig)  # the Lucas-Kanade tracker's settings
    max_depth_jump_m: float = 0.10  # measured vs predicted depth beyond this: occluded (public code: 10 cm)
    same_surface_m: float = 0.02  # a point without a template is seen when depth matches within this
    depth_window: int = DEFAULT_DEPTH_WINDOW  # robust depth window, pixels (as the converter)
    margin_px: float = 3.0  # a point this close to the border counts as outside the image
    min_supports: int = 3  # support features a query point needs for a motion prediction
    max_supports: int = 20  # support features seeded per query point
    support_radius_px: float = 25.0  # support features are seeded within this image radius ...
    support_radius_m: float = 0.04  # ... and this 3D distance of their query point (its surface)
    max_correction_px: float = 3.0  # most LK may move a support-predicted point from its prediction
    warp_template: bool = True  # warp the template into the live view (camera motion) before LK
    depth_fallback: bool = True  # a point LK loses is still seen where the depth at its predicted pixel fits


def warp_to_view(
    template_gray: np.ndarray,
    template_depth_m: np.ndarray,
    T_marker_template: np.ndarray,
    live_gray: np.ndarray,
    depth_m: np.ndarray,
    T_marker_cam: np.ndarray,
    camera: PinholeCamera,
    occlusion_m: float = 0.02,
) -> np.ndarray:
    """The template image as the live camera would see it (inverse warping with the live depth).

    Each live pixel's 3D point is looked up in the template view. Where the template did not see that
    point (no live depth, outside the template, or hidden there: the template's depth is nearer by more
    than ``occlusion_m``), the live pixel is kept, so that unknown areas neither add false edges nor
    ghosts of the occluder that Lucas-Kanade's coarse pyramid levels would lock on to.
    """
    h, w = depth_m.shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    p_live = camera.unproject(np.stack([uu, vv], axis=-1), depth_m)
    T_template_cam = invert_transform(T_marker_template) @ T_marker_cam
    uv, z = camera.project(transform_points(T_template_cam, p_live))
    missing = ~(np.asarray(depth_m) > 0) | ~(z > 0)
    map_xy = np.where(missing[..., None], -1.0, uv).astype(np.float32)
    z_template = cv2.remap(
        np.asarray(template_depth_m, dtype=np.float32),
        map_xy[..., 0],
        map_xy[..., 1],
        cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    with np.errstate(invalid="ignore"):
        missing |= ~(z_template > 0) | (z_template < z - occlusion_m)
    warped = cv2.remap(template_gray, map_xy[..., 0], map_xy[..., 1], cv2.INTER_LINEAR, borderValue=0)
    return np.where(missing, live_gray, warped).astype(np.uint8)


class LiveFlow:
    """Stateful tracker of ``N`` query points producing the dataset's ``observation.flow`` (N, 4)."""

    def __init__(
        self, camera: PinholeCamera, points_marker_n3: np.ndarray, config: LiveFlowConfig | None = None
    ):
        """``points_marker_n3``: the query points' positions when tracking starts (the annotation)."""
        self.camera = camera
        self.config = config or LiveFlowConfig()
        self.points = np.asarray(points_marker_n3, dtype=np.float64).copy()
        n = len(self.points)
        self.seen = np.zeros(n, dtype=bool)  # observed in the last tick
        self.template_gray: list[np.ndarray | None] = [None] * n  # the last image each point was seen in
        self.template_depth: list[np.ndarray | None] = [None] * n  # ... its depth image
        self.template_pose: list[np.ndarray | None] = [None] * n  # ... and its T_marker_cam
        self.template_uv = np.full((n, 2), np.nan)  # ... and its pixel there
        self.uv = np.full((n, 2), np.nan)  # pixel in the live image (NaN when not seen)
        # Support features: corners near each query point on its surface, tracked frame to frame; their
        # median 3D displacement predicts where a moved object's query point is before LK refines it.
        self.support_uv = np.empty((0, 2))  # pixel in the previous image
        self.support_p = np.empty((0, 3))  # 3D position, marker frame
        self.support_owner = np.empty(0, dtype=np.int64)  # the query point each one supports
        self._previous_gray: np.ndarray | None = None
        self._motion = np.zeros_like(self.points)  # each query point's last predicted 3D motion

    @classmethod
    def from_pixels(
        cls,
        camera: PinholeCamera,
        uv_n2: np.ndarray,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        T_marker_cam: np.ndarray,
        config: LiveFlowConfig | None = None,
    ) -> LiveFlow:
        """Start from query pixels in a first frame where every point is visible (clicked or transferred)."""
        cfg = config or LiveFlowConfig()
        uv = np.asarray(uv_n2, dtype=np.float64)
        z = robust_depth_at(np.asarray(depth_m)[None], uv[None], window=cfg.depth_window)[0]
        if not np.all(np.isfinite(z)):
            bad = np.flatnonzero(~np.isfinite(z)).tolist()
            raise ValueError(f"query points {bad}: no depth reading at their pixels in the first frame")
        flow = cls(camera, transform_points(T_marker_cam, camera.unproject(uv, z)), cfg)
        flow.step(rgb, depth_m, T_marker_cam)
        return flow

    def step(self, rgb: np.ndarray, depth_m: np.ndarray, T_marker_cam: np.ndarray) -> np.ndarray:
        """One tick: the flow ``(N, 4)`` in the marker frame (position, indicator) for this image."""
        cfg = self.config
        gray = to_gray(rgb)
        depth = np.asarray(depth_m, dtype=np.float64)
        T_cam_marker = invert_transform(T_marker_cam)
        predicted = self.points + self._support_motion(gray, depth, T_marker_cam)
        supported = np.bincount(self.support_owner, minlength=len(self.points)) >= cfg.min_supports
        guess, z_pred = self.camera.project(transform_points(T_cam_marker, predicted))
        in_view = self.camera.in_image(guess, cfg.margin_px) & (z_pred > 0)
        found = np.full_like(guess, np.nan)
        tracked = np.zeros(len(self.points), dtype=bool)
        # Points with a template: LK from the image each was last seen in (grouped by that image).
        for template in {id(t): t for t in self.template_gray if t is not None}.values():
            idx = np.flatnonzero(np.array([t is template for t in self.template_gray]) & in_view)
            if not len(idx):
                continue
            if cfg.warp_template:
                source = warp_to_view(
                    template,
                    self.template_depth[idx[0]],
                    self.template_pose[idx[0]],
                    gray,
                    depth,
                    T_marker_cam,
                    self.camera,
                )
                uv, ok = track_points(source, guess[idx], gray, guess[idx], cfg.lk)
            else:  # LK from the template itself, from the point's pixel there
                uv, ok = track_points(template, self.template_uv[idx], gray, guess[idx], cfg.lk)
            # Where the supports predict the point, LK only refines: a larger jump is LK sliding along a
            # silhouette or onto the texture's next period, and the prediction stands.
            jump_px = np.linalg.norm(uv - guess[idx], axis=1)
            ok &= ~(supported[idx] & (jump_px > cfg.max_correction_px))
            found[idx[ok]] = uv[ok]
            tracked[idx[ok]] = True
        # Points never seen or lost by LK (no texture, or the check failed): their predicted pixel, if the
        # depth there is theirs (within ``same_surface_m``).
        fresh = in_view & ~tracked
        if not cfg.depth_fallback:
            fresh &= np.array([t is None for t in self.template_gray])
        found[fresh] = guess[fresh]
        candidate = tracked | fresh
        z = np.full(len(self.points), np.nan)
        if candidate.any():
            z[candidate] = robust_depth_at(depth[None], found[candidate][None], window=cfg.depth_window)[0]
        jump = np.where(tracked, cfg.max_depth_jump_m, cfg.same_surface_m)
        with np.errstate(invalid="ignore"):
            seen = candidate & np.isfinite(z) & (np.abs(z - z_pred) <= jump)
            seen &= self.camera.in_image(found, cfg.margin_px)
        p_cam = self.camera.unproject(np.where(seen[:, None], found, 0.0), np.where(seen, z, 0.0))
        observed = transform_points(T_marker_cam, p_cam)
        self.points = hold_last_valid(
            np.stack([self.points, observed]), np.stack([np.ones_like(seen), seen])
        )[1]
        for i in np.flatnonzero(seen):
            self.template_gray[i] = gray
            self.template_depth[i] = depth
            self.template_pose[i] = np.asarray(T_marker_cam, dtype=np.float64)
        self.template_uv[seen] = found[seen]
        self.uv = np.where(seen[:, None], found, np.nan)
        self.seen = seen
        self._seed_supports(gray, depth, T_marker_cam)
        self._previous_gray = gray
        return np.concatenate([self.points, seen[:, None].astype(np.float64)], axis=1)

    def _support_motion(self, gray: np.ndarray, depth: np.ndarray, T_marker_cam: np.ndarray) -> np.ndarray:
        """Track the support features into ``gray``; per query point the median 3D displacement of its
        surviving supports (zero with fewer than ``min_supports``), ``(N, 3)``. Lost supports are dropped."""
        cfg = self.config
        motion = np.zeros_like(self.points)
        if self._previous_gray is None or len(self.support_p) == 0:
            self._motion = motion
            return motion
        # Constant velocity: each support is first expected where its query point's last motion takes it,
        # so LK starts within a fraction of the (repetitive) texture's period of the answer.
        prior = self.support_p + self._motion[self.support_owner]
        guess, z_pred = self.camera.project(transform_points(invert_transform(T_marker_cam), prior))
        uv, ok = track_points(self._previous_gray, self.support_uv, gray, guess, cfg.lk)
        z = np.full(len(uv), np.nan)
        if ok.any():
            z[ok] = robust_depth_at(depth[None], uv[ok][None], window=cfg.depth_window)[0]
        with np.errstate(invalid="ignore"):
            ok &= np.isfinite(z) & (np.abs(z - z_pred) <= cfg.max_depth_jump_m)
        p_new = transform_points(T_marker_cam, self.camera.unproject(uv[ok], z[ok]))
        delta = p_new - self.support_p[ok]
        owner = self.support_owner[ok]
        for i in range(len(self.points)):
            mine = owner == i
            if mine.sum() >= cfg.min_supports:
                motion[i] = np.median(delta[mine], axis=0)
        self.support_uv, self.support_p, self.support_owner = uv[ok], p_new, owner
        self._motion = motion
        return motion

    def _seed_supports(self, gray: np.ndarray, depth: np.ndarray, T_marker_cam: np.ndarray) -> None:
        """New support corners for every seen query point that has too few: Shi-Tomasi corners within
        ``support_radius_px`` whose 3D point lies within ``support_radius_m`` of it."""
        cfg = self.config
        counts = np.bincount(self.support_owner, minlength=len(self.points))
        h, w = gray.shape
        for i in np.flatnonzero(self.seen & (counts < cfg.max_supports // 2)):
            mask = np.zeros((h, w), dtype=np.uint8)
            cv2.circle(mask, tuple(int(np.rint(c)) for c in self.uv[i]), int(cfg.support_radius_px), 255, -1)
            corners = cv2.goodFeaturesToTrack(gray, cfg.max_supports, 0.01, 3, mask=mask)
            if corners is None:
                continue
            uv = corners.reshape(-1, 2).astype(np.float64)
            z = robust_depth_at(depth[None], uv[None], window=cfg.depth_window)[0]
            ok = np.isfinite(z)
            p = transform_points(T_marker_cam, self.camera.unproject(uv[ok], z[ok]))
            near = np.linalg.norm(p - self.points[i], axis=1) <= cfg.support_radius_m
            keep = self.support_owner != i
            self.support_uv = np.concatenate([self.support_uv[keep], uv[ok][near]])
            self.support_p = np.concatenate([self.support_p[keep], p[near]])
            self.support_owner = np.concatenate(
                [self.support_owner[keep], np.full(int(near.sum()), i, dtype=np.int64)]
            )
