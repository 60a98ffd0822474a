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
   ``max_correction_px`` from its prediction. A point LK loses is looked for at its predicted pixel,
   where the image must still correlate with its template, as it was or warped into the live view;
4. the depth at the found pixel is read as the converter reads it (a robust window median,
   :func:`~lerobot_egoavflow.flow3d.robust_depth_at`) and unprojected into the marker frame;
5. depth consistency (the public EgoAVFlow code's rule): a reading more than ``max_depth_jump_m``
   (10 cm) nearer than the predicted depth is an occluder; one behind it by more than
   ``same_surface_m`` plus the 3D size of LK's correction is the background beside a silhouette; in
   both the point is not seen (``same_surface_m`` both ways for a point found at its prediction alone
   or carried). A point whose image matched its template (LK's checks, or the correlation at its
   predicted pixel) but whose window centre reads nothing or the background behind it (a thin part, a
   silhouette) can be measured on the window's nearest surface instead, and seen where that surface is
   at its predicted depth within ``same_surface_m`` (``nearest_surface``, off by default: at a low
   resolution that surface is often another part of the object);
6. a carried point not seen is looked for again where the object's own motion takes it: the rigid pose
   of the object fitted to the carried points seen this tick and to the points' layout when tracking
   started (``rigid_reacquire``), then the gripper's motion shifted by how those points moved against
   it (the object slipping and turning in the grasp), refined by LK and checked by depth
   (``_reacquire_carried``);
7. the last-valid rule of the converter (:func:`~lerobot_egoavflow.flow3d.hold_last_valid`): an unseen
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
from scipy.spatial.transform import Rotation

from lerobot_egoavflow.flow3d import DEFAULT_DEPTH_WINDOW, hold_last_valid, robust_depth_at
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.se3 import invert_transform, transform_points

from .tracker import LKConfig, to_gray, track_points, track_points_fb

# A point's motion hypotheses between ticks, in this order (``LiveFlow.hypothesis``).
MOTIONS = ("supports", "static", "gripper")
GRIPPER = MOTIONS.index("gripper")
# Why a point was not seen in the last tick (``LiveFlow.lost_by``; "seen" when it was): no hypothesis
# projects into the image; LK rejected every attempt and its predicted pixel did not match its template;
# no depth at the pixel found; the depth there is another surface's; the pixel found is at the border;
# the point found is farther than ``max_jump_m`` from where it was last seen (not carried).
LOST_BY = ("seen", "out_of_view", "lk_lost", "no_depth", "depth_jump", "edge", "jump")
# Which rules rejected a point's LK attempts in the last tick (``LiveFlow.lk_rejects``, bits).
LK_STATUS, LK_FB, LK_CORRECTION, LOW_NCC = 1, 2, 4, 8


@dataclass(frozen=True)
class LiveFlowConfig:
    lk: LKConfig = field(default_factory=LKConfig)  # the Lucas-Kanade tracker's settings
    max_depth_jump_m: float = 0.10  # measured vs predicted depth beyond this: occluded (public code: 10 cm)
    same_surface_m: float = (
        0.02  # a point found at its prediction alone is seen when depth matches within this
    )
    depth_window: int = DEFAULT_DEPTH_WINDOW  # robust depth window, pixels (as the converter)
    margin_px: float = 3.0  # a point this close to the border counts as outside the image
    min_supports: int = 3  # support features a query point needs for a motion prediction
    max_supports: int = 20  # support features seeded per query point
    support_radius_px: float = 25.0  # support features are seeded within this image radius ...
    support_radius_m: float = 0.02  # ... and this 3D distance of their query point (its surface)
    max_correction_px: float = 3.0  # most LK may move a support-predicted point from its prediction
    warp_template: bool = True  # also track from the template warped into the live view (camera motion)
    depth_fallback: bool = (
        True  # a point LK loses is still seen at its predicted pixel if image and depth fit
    )
    gripper_radius_m: float = 0.15  # points this close to the gripper may move with it (a carried object)
    patch_px: int = 15  # side of the patches whose normalised cross-correlation ranks the motion hypotheses
    min_ncc: float = 0.8  # a point LK loses is seen at its predicted pixel only above this correlation
    carried_prior_ncc: float = (
        0.1  # correlation bonus of the gripper's motion for a point near the closed gripper
    )
    carried_min_motion_m: float = 0.02  # gripper motion at a point that shows whether the point moved with it
    # An image-checked point whose window centre reads nothing or the background behind it (a thin part, a
    # silhouette) is measured on the window's nearest surface, which needs this share of the window. Off by
    # default: on the rig's 160 x 120 frames a window's nearest surface is often another part of the object
    # (a pixel there is 8 mm at 0.6 m), and the points it keeps seen doubled the median error there.
    nearest_surface: bool = False
    nearest_min_fraction: float = 0.12
    # A lost carried point is also looked for where the object's rigid pose, fitted to its seen points and
    # their layout at the start, puts it (where the fit's RMS residual is at most ``max_rigid_rms_m``).
    rigid_reacquire: bool = True
    max_rigid_rms_m: float = 0.01
    # A point not carried is seen only within this 3D distance of where it was last seen (None: no bound).
    # In the marker frame only a carried (or pushed) object moves; a reading farther off is LK, or supports
    # dragged along by the gripper passing in front, on another surface within the depth rule's 10 cm.
    # Above the 3.1 cm a 3 cm nearer reading puts a point off-centre (the public code's rule keeps that
    # seen, tests/test_perception.py).
    max_jump_m: float | None = 0.035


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


def patch_ncc(
    source_gray: np.ndarray,
    source_uv_n2: np.ndarray,
    target_gray: np.ndarray,
    target_uv_n2: np.ndarray,
    size: int,
) -> np.ndarray:
    """Normalised cross-correlation ``(N,)`` of ``size x size`` patches (sub-pixel, bilinear) around
    ``source_uv_n2`` in the source and ``target_uv_n2`` in the target; -1 where a patch has no contrast."""
    out = np.full(len(source_uv_n2), -1.0)
    for i, (a, b) in enumerate(zip(source_uv_n2, target_uv_n2, strict=True)):
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            continue
        pa = cv2.getRectSubPix(source_gray, (size, size), (float(a[0]), float(a[1]))).astype(np.float64)
        pb = cv2.getRectSubPix(target_gray, (size, size), (float(b[0]), float(b[1]))).astype(np.float64)
        pa, pb = pa - pa.mean(), pb - pb.mean()
        norm = np.sqrt((pa * pa).sum() * (pb * pb).sum())
        if norm > 1e-6:
            out[i] = float((pa * pb).sum() / norm)
    return out


class LiveFlow:
    """Stateful tracker of ``N`` query points producing the dataset's ``observation.flow`` (N, 4)."""

    def __init__(
        self, camera: PinholeCamera, points_marker_n3: np.ndarray, config: LiveFlowConfig | None = None
    ):
        """``points_marker_n3``: the query points' positions when tracking starts (the annotation)."""
        self.camera = camera
        self.config = config or LiveFlowConfig()
        self.points = np.asarray(points_marker_n3, dtype=np.float64).copy()
        self._shape = self.points.copy()  # the points' layout when tracking starts (a rigid object's)
        n = len(self.points)
        self.seen = np.zeros(n, dtype=bool)  # observed in the last tick
        self.tracked = np.zeros(n, dtype=bool)  # ... by LK (else found at its predicted pixel)
        self.hypothesis = np.zeros(n, dtype=np.int64)  # the motion hypothesis each point took (MOTIONS)
        self.carried = np.zeros(n, dtype=bool)  # near the closed gripper and moving with it
        # Diagnostics of the last tick: why each point was not seen (LOST_BY index), which rules rejected
        # its LK attempts (LK_* bits), and its measured minus predicted depth (m, NaN without a reading).
        self.lost_by = np.zeros(n, dtype=np.int64)
        self.lk_rejects = np.zeros(n, dtype=np.int64)
        self.depth_residual = np.full(n, np.nan)
        self._gripper_was_closed = False
        self.template_gray: list[np.ndarray | None] = [None] * n  # the last image each point was seen in
        self.template_depth: list[np.ndarray | None] = [None] * n  # ... its depth image
        self.template_pose: list[np.ndarray | None] = [None] * n  # ... and its T_marker_cam
        self.template_uv = np.full((n, 2), np.nan)  # ... and its pixel there
        self.uv = np.full((n, 2), np.nan)  # pixel in the live image (NaN when not seen)
        # Where each point is believed to be: its observation when seen, else moved by its chosen motion
        # (the output holds the last observation instead: the converter's last-valid rule).
        self._estimate = self.points.copy()
        # Support features: corners near each query point on its surface, tracked frame to frame; their
        # median 3D displacement predicts where a moved object's query point is before LK refines it.
        self.support_uv = np.empty((0, 2))  # pixel in the previous image
        self.support_p = np.empty((0, 3))  # 3D position, marker frame
        self.support_owner = np.empty(0, dtype=np.int64)  # the query point each one supports
        self._previous_gray: np.ndarray | None = None
        self._motion = np.zeros_like(self.points)  # each point's last 3D motion (constant velocity)
        self._T_marker_gripper: np.ndarray | None = None  # the holding gripper's pose on the last tick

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

    def step(
        self,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        T_marker_cam: np.ndarray,
        T_marker_gripper: np.ndarray | None = None,
        robot_mask_hw: np.ndarray | None = None,
    ) -> np.ndarray:
        """One tick: the flow ``(N, 4)`` in the marker frame (position, indicator) for this image.

        ``T_marker_gripper``: the manipulator's gripper pose (its FK) while the gripper is closed, else
        None. It adds the hypothesis that a point near it moves rigidly with it (a carried object), which
        the support corners cannot predict on the tick the object starts to move, and with which a
        carried point is found again after an occlusion.

        ``robot_mask_hw``: the pixels that show the robots (their posed meshes,
        :class:`~lerobot_egoavflow.perception.live_perception.ArmsMask`). They read no depth here, so that
        neither a query point nor a support corner is seen on an arm passing in front of it (the public
        code's depth rule takes a surface up to 10 cm nearer for the point's own).
        """
        cfg = self.config
        gray = to_gray(rgb)
        depth = np.asarray(depth_m, dtype=np.float64)
        if robot_mask_hw is not None:
            depth = np.where(robot_mask_hw, 0.0, depth)
        T_cam_marker = invert_transform(T_marker_cam)
        n = len(self.points)
        previous_estimate = self._estimate.copy()
        T_delta = None  # the gripper's motion since the last tick, marker frame
        if T_marker_gripper is not None and self._T_marker_gripper is not None:
            T_delta = np.asarray(T_marker_gripper, dtype=np.float64) @ invert_transform(
                self._T_marker_gripper
            )
        support_motion = self._support_motion(gray, depth, T_marker_cam, T_delta)
        supported = np.bincount(self.support_owner, minlength=n) >= cfg.min_supports
        # Motion hypotheses since the last tick (MOTIONS): the supports' (none without supports), none,
        # and the gripper's rigid motion for points near it where its pose is known.
        hypotheses = [self._estimate + support_motion, self._estimate]
        near = np.zeros(n, dtype=bool)
        if T_delta is not None:
            gripper_xyz = self._T_marker_gripper[:3, 3]
            near = np.linalg.norm(self._estimate - gripper_xyz, axis=1) <= cfg.gripper_radius_m
            carried = transform_points(T_delta, self._estimate)
            hypotheses.append(np.where(near[:, None], carried, self._estimate))
        projected = [self.camera.project(transform_points(T_cam_marker, p)) for p in hypotheses]
        guesses, depths = [uv for uv, _ in projected], [z for _, z in projected]
        # Where each point's template shows it (its last observation), seen from the live camera.
        uv_static, _ = self.camera.project(transform_points(T_cam_marker, self.points))
        best = np.full(n, -np.inf)  # the best hypothesis' patch correlation so far
        found = np.full((n, 2), np.nan)
        chosen = np.zeros(n, dtype=np.int64)
        tracked = np.zeros(n, dtype=bool)
        matched = np.zeros(n, dtype=bool)  # found at a predicted pixel whose image matches its template
        rejects = np.zeros(n, dtype=np.int64)
        warped_of: dict[int, np.ndarray] = {}  # each template warped into the live view, by id
        in_view_any = np.zeros(n, dtype=bool)
        for template in {id(t): t for t in self.template_gray if t is not None}.values():
            idx = np.flatnonzero(np.array([t is template for t in self.template_gray]))
            # The template as it was (the point's own motion) and, where asked, warped into the live
            # view (the camera's motion over a static scene).
            sources = [(template, self.template_uv[idx])]
            if cfg.warp_template:
                warped = warp_to_view(
                    template,
                    self.template_depth[idx[0]],
                    self.template_pose[idx[0]],
                    gray,
                    depth,
                    T_marker_cam,
                    self.camera,
                )
                sources.append((warped, uv_static[idx]))
                warped_of[id(template)] = warped
            for h, (guess, z_pred) in enumerate(zip(guesses, depths, strict=True)):
                in_view = self.camera.in_image(guess[idx], cfg.margin_px) & (z_pred[idx] > 0)
                # carried: the gripper's motion only
                in_view &= self.carried[idx] == (h == GRIPPER)
                in_view_any[idx] |= in_view
                for source, source_uv in sources:
                    uv, status, fb = track_points_fb(source, source_uv, gray, guess[idx], cfg.lk)
                    ok = status & (fb <= cfg.lk.fb_max_px) & in_view
                    rejects[idx] |= np.where(in_view & ~status, LK_STATUS, 0)
                    rejects[idx] |= np.where(in_view & status & (fb > cfg.lk.fb_max_px), LK_FB, 0)
                    # Where the supports predict the point, LK only refines: a larger jump is LK sliding
                    # along a silhouette or onto the texture's next period.
                    jump_px = np.linalg.norm(uv - guess[idx], axis=1)
                    # The same for a carried point and the gripper's motion.
                    predicted = supported[idx] if h == 0 else self.carried[idx] & (h == GRIPPER)
                    too_far = predicted & (jump_px > cfg.max_correction_px)
                    rejects[idx] |= np.where(ok & too_far, LK_CORRECTION, 0)
                    ok &= ~too_far
                    score = np.where(ok, patch_ncc(source, source_uv, gray, uv, cfg.patch_px), -np.inf)
                    if h == GRIPPER:  # the prior of a point near the closed gripper: it moves with it
                        score = score + cfg.carried_prior_ncc * self.carried[idx]
                    better = score > best[idx]
                    sel = idx[better]
                    best[sel], found[sel], chosen[sel], tracked[sel] = score[better], uv[better], h, True
        # Points never seen, or lost by LK: the first hypothesis' pixel whose depth is theirs (within
        # ``same_surface_m``) and, for a point with a template, whose image matches it.
        for i in np.flatnonzero(~tracked):
            for h, (guess, z_pred) in enumerate(zip(guesses, depths, strict=True)):
                if not (self.camera.in_image(guess[i : i + 1], cfg.margin_px)[0] and z_pred[i] > 0):
                    continue
                if self.carried[i] != (h == GRIPPER):
                    continue
                in_view_any[i] = True
                if self.template_gray[i] is None or self.carried[i]:
                    found[i], chosen[i] = guess[i], h
                    break
                if not cfg.depth_fallback:
                    break
                score = patch_ncc(
                    self.template_gray[i], self.template_uv[i : i + 1], gray, guess[i : i + 1], cfg.patch_px
                )[0]
                if id(self.template_gray[i]) in warped_of:  # ... or its template seen from the live view
                    warped_score = patch_ncc(
                        warped_of[id(self.template_gray[i])],
                        uv_static[i : i + 1],
                        gray,
                        guess[i : i + 1],
                        cfg.patch_px,
                    )[0]
                    score = max(score, warped_score)
                if score >= cfg.min_ncc and score > best[i]:
                    best[i], found[i], chosen[i], matched[i] = score, guess[i], h, True
                elif score < cfg.min_ncc:
                    rejects[i] |= LOW_NCC
        candidate = np.all(np.isfinite(found), axis=1)
        # A point found nowhere keeps moving as it last did (a carried point stays with the gripper).
        chosen = np.where(candidate, chosen, np.minimum(self.hypothesis, len(hypotheses) - 1))
        z_pred = np.choose(chosen, depths)
        z = np.full(n, np.nan)
        if candidate.any():
            z[candidate] = robust_depth_at(depth[None], found[candidate][None], window=cfg.depth_window)[0]
        # A point found at its prediction alone, or carried (the gripper's motion is known), must match
        # its depth within ``same_surface_m``. One LK tracked keeps the public code's rule for a nearer
        # reading (within 10 cm: the same surface, else an occluder), but a reading behind its prediction
        # is the background beside a silhouette LK slid over unless within ``same_surface_m`` plus the
        # 3D size of LK's correction (its shift in pixels at the point's depth: a move in depth as large
        # as the sideways one).
        correction_m = np.linalg.norm(found - np.stack(guesses)[chosen, np.arange(n)], axis=1)
        with np.errstate(invalid="ignore"):
            correction_m *= np.where(z_pred > 0, z_pred, 0.0) / self.camera.fx
            behind = z > z_pred
        lk_jump = np.where(
            behind,
            np.minimum(cfg.max_depth_jump_m, cfg.same_surface_m + np.nan_to_num(correction_m)),
            cfg.max_depth_jump_m,
        )
        jump = np.where(tracked & ~self.carried, lk_jump, cfg.same_surface_m)
        with np.errstate(invalid="ignore"):
            seen = candidate & np.isfinite(z) & (np.abs(z - z_pred) <= jump)
            seen &= self.camera.in_image(found, cfg.margin_px)
        lost_by = np.full(n, LOST_BY.index("depth_jump"))
        lost_by[candidate & ~np.isfinite(z)] = LOST_BY.index("no_depth")
        lost_by[~candidate] = LOST_BY.index("lk_lost")
        lost_by[~candidate & ~in_view_any] = LOST_BY.index("out_of_view")
        with np.errstate(invalid="ignore"):
            lost_by[candidate & (np.abs(z - z_pred) <= jump) & ~seen] = LOST_BY.index("edge")
        # An image-checked point whose reading is missing or behind its prediction (the background beside
        # a silhouette or a thin part) is seen where the window's nearest surface is at its predicted depth.
        retry = (
            candidate
            & ~seen
            & (tracked | matched)
            & cfg.nearest_surface
            & self.camera.in_image(found, cfg.margin_px)
        )
        with np.errstate(invalid="ignore"):
            retry &= ~(z <= z_pred + jump)
        if retry.any():
            z_near = self._nearest_surface(depth, found[retry])
            with np.errstate(invalid="ignore"):
                ok = np.abs(z_near - z_pred[retry]) <= cfg.same_surface_m
            idx = np.flatnonzero(retry)[ok]
            z[idx], seen[idx] = z_near[ok], True
        lost_by[seen] = LOST_BY.index("seen")
        p_cam = self.camera.unproject(np.where(seen[:, None], found, 0.0), np.where(seen, z, 0.0))
        observed = transform_points(T_marker_cam, p_cam)
        if cfg.max_jump_m is not None:
            far = seen & ~self.carried & (np.linalg.norm(observed - self.points, axis=1) > cfg.max_jump_m)
            seen &= ~far
            lost_by[far] = LOST_BY.index("jump")
        if T_delta is not None:
            self._reacquire_carried(gray, depth, T_marker_cam, hypotheses[GRIPPER], seen, observed, found, z)
            lost_by[seen] = LOST_BY.index("seen")
            chosen[seen & self.carried] = GRIPPER
        self.points = hold_last_valid(
            np.stack([self.points, observed]), np.stack([np.ones_like(seen), seen])
        )[1]
        self.lost_by, self.lk_rejects, self.depth_residual = lost_by, rejects, z - z_pred
        # An unseen point's estimate follows its chosen motion (a carried point is looked for where the
        # gripper took it); supports of a point that did not take their motion are on another body.
        self._estimate = np.where(seen[:, None], observed, np.stack(hypotheses)[chosen, np.arange(n)])
        self._motion = self._estimate - previous_estimate
        keep = chosen[self.support_owner] == 0
        self.support_uv, self.support_p = self.support_uv[keep], self.support_p[keep]
        self.support_owner = self.support_owner[keep]
        if T_delta is None:  # the gripper is open: nothing is carried
            self.carried[:] = False
        else:
            # A point near the closed gripper is carried until the gripper moves it noticeably and it is
            # seen where it was rather than where the gripper took it.
            e_gripper = np.linalg.norm(observed - hypotheses[GRIPPER], axis=1)
            e_static = np.linalg.norm(observed - previous_estimate, axis=1)
            moved = np.linalg.norm(hypotheses[GRIPPER] - previous_estimate, axis=1) > cfg.carried_min_motion_m
            decided = seen & near & moved
            was = np.where(self._gripper_was_closed, self.carried, near)
            newly = near & ~self.carried & ~seen
            self.carried = near & np.where(decided, e_gripper < e_static, was)
            # A point taken for carried on this tick, unseen, moved with the gripper on this tick too (a
            # lift that starts on the tick after the grasp): its estimate follows the gripper from here.
            newly &= self.carried
            self._estimate[newly], chosen[newly] = hypotheses[GRIPPER][newly], GRIPPER
            self._motion = self._estimate - previous_estimate
        self._gripper_was_closed = T_delta is not None
        for i in np.flatnonzero(seen):
            self.template_gray[i] = gray
            self.template_depth[i] = depth
            self.template_pose[i] = np.asarray(T_marker_cam, dtype=np.float64)
        self.template_uv[seen] = found[seen]
        self.uv = np.where(seen[:, None], found, np.nan)
        self.seen = seen
        self.tracked = tracked & seen
        self.hypothesis = chosen
        # Forgotten while the gripper holds nothing: the motion of a new grasp counts from its first tick,
        # not from where an earlier grasp ended.
        self._T_marker_gripper = None if T_marker_gripper is None else np.asarray(T_marker_gripper, float)
        self._seed_supports(gray, depth, T_marker_cam)
        self._previous_gray = gray
        return np.concatenate([self.points, seen[:, None].astype(np.float64)], axis=1)

    def _reacquire_carried(
        self,
        gray: np.ndarray,
        depth: np.ndarray,
        T_marker_cam: np.ndarray,
        carried_n3: np.ndarray,
        seen: np.ndarray,
        observed: np.ndarray,
        found: np.ndarray,
        z: np.ndarray,
    ) -> None:
        """Look again for the carried points not seen, where the carried object's own motion takes them.

        The gripper's motion (``carried_n3``, each point moved with it) misses how the object slips and
        turns in the grasp; the carried points seen this tick measure it: the object's rigid pose fitted
        to them and to the points' layout when tracking started (at least three, with an RMS residual of
        at most ``max_rigid_rms_m``), and the median of their observed minus gripper-moved positions (a
        shift). A lost carried point is looked for where the rigid pose puts it, then at its gripper-moved
        position shifted, each refined by LK from its template (at most ``max_correction_px``), and is
        seen where the depth there (the window's nearest surface where the centre reads nothing or the
        background) is its predicted depth within ``same_surface_m``. The shift also moves the estimate
        of a carried point still not seen. Updates ``seen``,
        ``observed``, ``found``, ``z`` and ``carried_n3`` in place.
        """
        cfg = self.config
        ref = seen & self.carried
        lost = np.flatnonzero(~seen & self.carried)
        if not ref.any() or len(lost) == 0:
            return
        shift = np.median(observed[ref] - carried_n3[ref], axis=0)
        carried_n3[lost] += shift
        candidates = [carried_n3[lost]]
        if cfg.rigid_reacquire and ref.sum() >= 3:
            a, b = observed[ref], self._shape[ref]
            R, _ = Rotation.align_vectors(a - a.mean(0), b - b.mean(0))
            rigid = R.apply(self._shape - b.mean(0)) + a.mean(0)
            if np.sqrt(np.mean(np.sum((rigid[ref] - a) ** 2, axis=1))) <= cfg.max_rigid_rms_m:
                candidates.insert(0, rigid[lost])
        T_cam_marker = invert_transform(T_marker_cam)
        resolved = np.zeros(len(lost), dtype=bool)
        for prediction in candidates:
            pending = ~resolved
            if not pending.any():
                break
            todo = lost[pending]
            guess, z_pred = self.camera.project(transform_points(T_cam_marker, prediction[pending]))
            uv = guess.copy()
            for k, i in enumerate(todo):
                if self.template_gray[i] is None or not np.all(np.isfinite(guess[k])):
                    continue
                uv_k, ok = track_points(
                    self.template_gray[i], self.template_uv[i : i + 1], gray, guess[k : k + 1], cfg.lk
                )
                if ok[0] and np.linalg.norm(uv_k[0] - guess[k]) <= cfg.max_correction_px:
                    uv[k] = uv_k[0]
            inside = self.camera.in_image(uv, cfg.margin_px) & (z_pred > 0)
            z_new = np.full(len(todo), np.nan)
            if inside.any():
                z_new[inside] = robust_depth_at(depth[None], uv[inside][None], window=cfg.depth_window)[0]
            with np.errstate(invalid="ignore"):
                far = inside & ~(np.abs(z_new - z_pred) <= cfg.same_surface_m) & ~(z_new < z_pred)
            if cfg.nearest_surface and far.any():  # nothing or the background at the centre
                z_new[far] = self._nearest_surface(depth, uv[far])
            with np.errstate(invalid="ignore"):
                ok = inside & (np.abs(z_new - z_pred) <= cfg.same_surface_m)
            if not ok.any():
                continue
            idx = todo[ok]
            p_cam = self.camera.unproject(uv[ok], z_new[ok])
            observed[idx] = transform_points(T_marker_cam, p_cam)
            seen[idx], found[idx], z[idx] = True, uv[ok], z_new[ok]
            carried_n3[idx] = prediction[pending][ok]
            resolved[np.flatnonzero(pending)[ok]] = True

    def _nearest_surface(self, depth: np.ndarray, uv_k2: np.ndarray) -> np.ndarray:
        """The depth ``(K,)`` of the nearest surface in each pixel's robust-depth window (NaN without
        ``nearest_min_fraction`` of the window on it)."""
        cfg = self.config
        return robust_depth_at(
            depth[None],
            uv_k2[None],
            window=cfg.depth_window,
            min_valid_fraction=cfg.nearest_min_fraction,
            surface="nearest",
        )[0]

    def _support_motion(
        self, gray: np.ndarray, depth: np.ndarray, T_marker_cam: np.ndarray, T_delta: np.ndarray | None
    ) -> np.ndarray:
        """Track the support features into ``gray``; per query point the median 3D displacement of its
        surviving supports (zero with fewer than ``min_supports``), ``(N, 3)``. Lost supports are dropped.

        Each support is first expected where its point's last motion takes it (constant velocity; the
        gripper's motion ``T_delta`` for a point that moved with it), so that LK starts within a fraction
        of the (repetitive) texture's period of the answer."""
        cfg = self.config
        motion = np.zeros_like(self.points)
        if self._previous_gray is None or len(self.support_p) == 0:
            return motion
        prior = self.support_p + self._motion[self.support_owner]
        if T_delta is not None:
            carried = self.hypothesis[self.support_owner] == GRIPPER
            prior[carried] = transform_points(T_delta, self.support_p[carried])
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
        return motion

    def _seed_supports(self, gray: np.ndarray, depth: np.ndarray, T_marker_cam: np.ndarray) -> None:
        """New support corners for every seen query point that has too few: Shi-Tomasi corners within
        ``support_radius_px`` whose 3D point lies within ``support_radius_m`` of it."""
        cfg = self.config
        counts = np.bincount(self.support_owner, minlength=len(self.points))
        h, w = gray.shape
        owners, corners_uv = [], []
        for i in np.flatnonzero(self.seen & (counts < cfg.max_supports // 2)):
            mask = np.zeros((h, w), dtype=np.uint8)
            cv2.circle(mask, tuple(int(np.rint(c)) for c in self.uv[i]), int(cfg.support_radius_px), 255, -1)
            corners = cv2.goodFeaturesToTrack(gray, cfg.max_supports, 0.01, 3, mask=mask)
            if corners is None:
                continue
            corners_uv.append(corners.reshape(-1, 2).astype(np.float64))
            owners.append(np.full(len(corners_uv[-1]), i, dtype=np.int64))
        if not corners_uv:
            return
        # One depth read and unprojection for every point's corners.
        uv, owner = np.concatenate(corners_uv), np.concatenate(owners)
        z = robust_depth_at(depth[None], uv[None], window=cfg.depth_window)[0]
        ok = np.isfinite(z)
        uv, owner = uv[ok], owner[ok]
        p = transform_points(T_marker_cam, self.camera.unproject(uv, z[ok]))
        near = np.linalg.norm(p - self._estimate[owner], axis=1) <= cfg.support_radius_m
        keep = ~np.isin(self.support_owner, np.unique(np.concatenate(owners)))
        self.support_uv = np.concatenate([self.support_uv[keep], uv[near]])
        self.support_p = np.concatenate([self.support_p[keep], p[near]])
        self.support_owner = np.concatenate([self.support_owner[keep], owner[near]])
