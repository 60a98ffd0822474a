"""Egocentric human demonstrations of the sim tasks, written in the raw recording format.

A person standing at the WidowX's side of the table does the task with their right hand while a
head-mounted D435 records (paper section V: 150 egocentric videos per task). The same scene as the
env (table, board, fixtures, object; no robots) is ray cast with the hand and arm as capsules.

The hand. Its gripper-equivalent frame (the converter's construction from the OpenPose keypoints,
:func:`lerobot_egoavflow.conversion.hand_to_gripper.gripper_frame_from_keypoints`) follows the same
kind of waypoints as the scripted oracle (:func:`lerobot_egoavflow.sim.oracle.plan_waypoints`), placed
``GRIPPER_FRAME_OFFSET_M`` behind where the robot's tool point would be, with a human's variation:
per-episode speed, minimum-jerk segments, pauses, a curved carry with its own height, wrist
orientation noise, a hand size and finger curl of its own, a rest pose it comes from and returns to.
The object rides rigidly in the hand between grasp and release and is then set down upright.

The head. It leans towards the hand and sways; the gaze leads (the object before the grasp, the goal
before the hand gets there), follows with a lag, and now and then glances elsewhere; the head-mounted
camera turns only part of the way and jitters (the eyes stabilise vision, not the camera). So the
points leave the view or hide behind the hand, the arm and the fixtures at times, as in real footage.

The tools' outputs get their typical errors: HaMeR keypoints with joint noise, a depth error along
the viewing ray and missed frames; CoTracker tracks with pixel noise, dropouts and drift while a
point is hidden; DROID-SLAM poses in a world frame of their own with a slow random-walk drift; D435
depth with distance-dependent noise, 1 mm steps, holes at edges and random dropouts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from lerobot_egoavflow.board import BoardSpec
from lerobot_egoavflow.conversion.raw_format import RawEpisode
from lerobot_egoavflow.geometry.camera import D435_COLOR, PinholeCamera
from lerobot_egoavflow.geometry.se3 import (
    interpolate_rotation,
    invert_transform,
    make_transform,
    rotvec_to_matrix,
    transform_points,
)
from lerobot_egoavflow.sim.camera_render import RayCastCamera, points_in_view, segment_visible
from lerobot_egoavflow.sim.egoavflow_env import T_TOOL_GRIPPER
from lerobot_egoavflow.sim.oracle import PlanConfig, plan_waypoints
from lerobot_egoavflow.sim.scene import T_MARKER_WORLD, T_WORLD_MARKER, SceneConfig, SimScene
from lerobot_egoavflow.sim.tasks import Task, yaw_matrix, yaw_of
from lerobot_egoavflow.sim.viewpoints import look_at_world

# OpenPose hand skeleton (HaMeR's order) plus the palm, then the forearm and upper arm.
HAND_EDGES = (
    (0, 1), (1, 2), (2, 3), (3, 4),
    (0, 5), (5, 6), (6, 7), (7, 8),
    (0, 9), (9, 10), (10, 11), (11, 12),
    (0, 13), (13, 14), (14, 15), (15, 16),
    (0, 17), (17, 18), (18, 19), (19, 20),
    (5, 9), (9, 13), (13, 17), (1, 5),
)  # fmt: skip
N_BONES = len(HAND_EDGES) + 2
_FINGER_RADIUS = 0.0085
_PALM_RADIUS = 0.014
_FOREARM_RADIUS, _UPPER_ARM_RADIUS = 0.032, 0.045


@dataclass(frozen=True)
class DemoConfig:
    fps: float = 4.0  # recording rate written to meta.json (the robots' control rate; the converter keeps it)
    image_width: int = 320  # D435 colour intrinsics scaled to this width (4:3)
    internal_hz: float = 20.0  # time step of the motion model before sampling frames
    hand_speed: tuple[float, float] = (0.28, 0.45)  # per-episode mean hand speed range, m/s
    fine_speed_ratio: float = 0.6  # speed inside fixtures relative to free motion
    pause_s: tuple[float, float] = (0.2, 0.7)  # pause at grasp and release
    carry_lift: tuple[float, float] = (-0.01, 0.06)  # extra carry height over the robot plan, metres
    carry_bulge_m: float = 0.04  # std of the sideways bulge of the carry path
    wrist_noise_deg: float = 6.0  # std of the wrist orientation per waypoint
    place_noise_m: float = 0.01  # std of where the object is set down
    open_aperture_m: tuple[float, float] = (0.1, 0.13)  # thumb-index tip distance, open hand
    hand_scale: tuple[float, float] = (0.92, 1.08)  # hand size relative to the model hand
    head_height: tuple[float, float] = (0.42, 0.56)  # head above the table, metres
    head_back: tuple[float, float] = (0.46, 0.58)  # head position along world y (the WidowX's side)
    head_side: tuple[float, float] = (-0.05, 0.2)  # head position along world x
    head_lean: float = 0.2  # share of the hand's motion the head follows
    gaze_lag_s: float = 0.3  # smooth-pursuit time constant of the head
    glance_rate_hz: float = 0.12  # rate of glances away from the task
    board_look_s: tuple[float, float] = (0.6, 1.2)  # the person looks at the board when starting
    head_jitter_deg: float = 0.4  # per-frame rotational jitter of the head camera
    head_roll_deg: float = 3.0  # std of the slow head roll
    hamer_joint_noise_m: float = 0.003  # per-keypoint noise of HaMeR
    hamer_depth_noise_m: float = 0.03  # per-frame error along the viewing ray
    hamer_rotation_noise_deg: float = 2.0  # per-frame rotation error of the whole hand
    hamer_miss_rate: float = 0.04  # frames where a visible hand is not detected
    track_noise_px: float = 0.6  # CoTracker pixel noise (at 640 px width)
    track_dropout: float = 0.04  # share of visible frames reported invisible
    track_drift_px: float = 2.0  # random-walk step of a hidden point's track (at 640 px)
    slam_drift_m: float = 0.0006  # per-frame random-walk step of the SLAM position
    slam_drift_deg: float = 0.03  # ... and of its orientation
    depth_noise_at_half_m: float = 0.0012  # depth noise sigma at 0.5 m (grows with depth squared)
    depth_dropout: float = 0.015  # random pixels without a measurement
    depth_edge_dropout: float = 0.6  # share of pixels lost at depth edges (> 3 cm jumps)
    depth_range_m: tuple[float, float] = (0.16, 3.0)  # D435 range; outside reads 0
    image_noise: float = 2.0  # colour noise sigma (0..255)
    board: BoardSpec = field(default_factory=BoardSpec)

    @property
    def camera(self) -> PinholeCamera:
        return D435_COLOR.scaled(self.image_width / D435_COLOR.width)


@dataclass
class DemoGroundTruth:
    """What a perfect conversion recovers (marker frame), for tests and diagnostics."""

    T_marker_cam: np.ndarray  # (T, 4, 4)
    T_marker_gripper: np.ndarray  # (T, 4, 4) the hand's gripper-equivalent frame
    aperture: np.ndarray  # (T,) thumb-index tip distance, metres
    closed: np.ndarray  # (T,) aperture below the episode's gripper threshold
    points: np.ndarray  # (T, N, 3) query points
    visible: np.ndarray  # (T, N) in view and unobstructed
    T_slam_marker: np.ndarray  # (4, 4) the SLAM world frame (before drift)
    T_world_obj: np.ndarray  # (T, 4, 4) object poses (sim world frame)


def hand_keypoints(aperture: float, tip_x: float, curl: float = 0.0, scale: float = 1.0) -> np.ndarray:
    """21 OpenPose keypoints ``(21, 3)`` of a right hand in its gripper-equivalent frame.

    Joints 2..8 lie in the frame's z = 0 plane, joints 2 and 5 symmetric about the origin along y,
    the thumb and index tips ``aperture`` apart at ``x = tip_x``: the converter's construction
    recovers this frame exactly, and its closure test sees ``aperture``. ``curl`` (0..1) bends the
    other three fingers towards the palm; ``scale`` sizes the hand (the frame does not change).
    """
    a = aperture / 2
    kp = np.zeros((21, 3))
    kp[0] = (-0.075, -0.012, 0.022)
    kp[1] = (-0.036, 0.021, 0.012)
    kp[2] = (0.0, 0.025, 0.0)
    kp[4] = (tip_x, a, 0.0)
    kp[3] = 0.5 * (kp[2] + kp[4]) + (0.004, 0.006, 0.0)
    kp[5] = (0.0, -0.025, 0.0)
    kp[8] = (tip_x, -a, 0.0)
    kp[6] = kp[5] + (kp[8] - kp[5]) * 0.42 + (0.003, -0.004, 0.0)
    kp[7] = kp[5] + (kp[8] - kp[5]) * 0.72 + (0.002, -0.003, 0.0)
    for f, (y, x0, z0, length) in enumerate(
        ((-0.045, -0.004, 0.012, 0.085), (-0.063, -0.01, 0.02, 0.078), (-0.077, -0.018, 0.028, 0.065))
    ):
        base = 9 + 4 * f
        kp[base] = (x0, y, z0)
        for j in range(1, 4):
            s = j / 3
            bend = curl * 0.6 * s * s
            kp[base + j] = (
                x0 + length * s * np.cos(bend),
                y,
                z0 + 0.01 * s + length * s * np.sin(bend) * 0.8,
            )
    # Scale about the knuckles' midpoint (the frame's origin): the frame is unchanged.
    return kp * scale


def _bones(kp_world_213: np.ndarray, elbow: np.ndarray, shoulder: np.ndarray, scale: float):
    """Capsule end points and radii of the hand skeleton, forearm and upper arm (world frame)."""
    start = [kp_world_213[i] for i, _ in HAND_EDGES] + [kp_world_213[0], elbow]
    end = [kp_world_213[j] for _, j in HAND_EDGES] + [elbow, shoulder]
    radius = [
        (_PALM_RADIUS if (i, j) in ((5, 9), (9, 13), (13, 17), (1, 5)) or i == 0 else _FINGER_RADIUS) * scale
        for i, j in HAND_EDGES
    ]
    radius += [_FOREARM_RADIUS, _UPPER_ARM_RADIUS]
    return np.asarray(start), np.asarray(end), np.asarray(radius)


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    # Clipped again: near s = 1 the polynomial rounds to 1 + 1 ulp, which Slerp refuses.
    return np.clip(s**3 * (10 - 15 * s + 6 * s * s), 0.0, 1.0)


def _slow_noise(
    rng: np.random.Generator, t: np.ndarray, std: float, period: tuple[float, float], dims: int
) -> np.ndarray:
    """A smooth random signal ``(len(t), dims)``: a few sinusoids of random period and phase."""
    out = np.zeros((len(t), dims))
    for _ in range(3):
        f = 1.0 / rng.uniform(*period, size=dims)
        phase = rng.uniform(0, 2 * np.pi, size=dims)
        out += np.sin(2 * np.pi * f * t[:, None] + phase)
    return out * std / np.sqrt(1.5)


@dataclass
class _Motion:
    t: np.ndarray  # (S,) internal time stamps
    T_world_hand: np.ndarray  # (S, 4, 4) gripper-equivalent frame
    aperture: np.ndarray  # (S,)
    T_world_obj: np.ndarray  # (S, 4, 4)
    attention: np.ndarray  # (S, 3) where the person wants to look


class HumanDemoGenerator:
    """Simulated egocentric demonstrations of one task (see the module docstring)."""

    def __init__(self, task: str | Task, config: DemoConfig | None = None):
        self.task = task if isinstance(task, Task) else Task(task)
        self.config = config or DemoConfig()
        self.camera = self.config.camera
        self.scene = SimScene(
            self.task.fixtures,
            (self.task.object.model,),
            SceneConfig(board=self.config.board),
            robots=False,
            hand_bones=N_BONES,
        )
        self.renderer = RayCastCamera(
            self.scene.model,
            self.camera,
            board=self.scene.board,
            board_geom=self.scene.board_geom,
            table_geom=self.scene.table_geom,
            T_world_marker=T_WORLD_MARKER,
        )
        w = self.task.object.grasp_width
        # Holding: the fingertips wrap around the object a little (thumb-index gap below its width).
        self.closed_aperture = 0.8 * w
        self.gripper_threshold_m = float(np.clip(self.closed_aperture + 0.02, 0.05, 0.08))

    # ------------------------------------------------------------------ motion
    def _motion(self, rng: np.random.Generator) -> _Motion:
        cfg, task = self.config, self.task
        T_obj0 = task.sample_start(rng)
        plan = plan_waypoints(task, T_obj0, PlanConfig())
        speed = rng.uniform(*cfg.hand_speed)
        lift = rng.uniform(*cfg.carry_lift)
        carry_z = max(wp.position[2] for wp in plan)
        # Keyframes: (time, hand pose, aperture target, closed flag).
        rest = np.array([rng.uniform(0.0, 0.2), rng.uniform(0.3, 0.4), rng.uniform(0.12, 0.2)])
        rest_yaw = -np.pi / 2 + rng.normal(0.0, 0.3)
        frames: list[tuple[float, np.ndarray, bool]] = []
        t = 0.0

        def hand_pose(p_tool: np.ndarray, yaw: float) -> np.ndarray:
            wobble = rotvec_to_matrix(rng.normal(0.0, np.deg2rad(cfg.wrist_noise_deg), size=3))
            return (
                make_transform(yaw_matrix(yaw), p_tool) @ T_TOOL_GRIPPER @ make_transform(wobble, np.zeros(3))
            )

        frames.append((t, make_transform(yaw_matrix(rest_yaw), rest) @ T_TOOL_GRIPPER, False))
        t += rng.uniform(1.2, 1.8)  # the person looks at the object and the board before moving
        frames.append((t, frames[-1][1], False))
        prev = rest
        closed_prev = False
        for i, wp in enumerate(plan):
            p = wp.position.copy()
            is_carry = wp.position[2] >= carry_z - 1e-6
            if is_carry:
                p[2] += lift
            v = speed * (1.0 if wp.max_step >= 0.05 else cfg.fine_speed_ratio)
            dist = float(np.linalg.norm(p - prev))
            if is_carry and dist > 0.2 and i > 0:
                # A curved carry: a via point beside and above the straight line.
                mid = 0.5 * (prev + p) + np.array(
                    [*rng.normal(0.0, cfg.carry_bulge_m, size=2), rng.uniform(0.0, 0.04)]
                )
                t += max(0.3, np.linalg.norm(mid - prev) / v)
                frames.append((t, hand_pose(mid, wp.yaw), closed_prev))
                dist = float(np.linalg.norm(p - mid))
            t += max(0.3, dist / v)
            closed = wp.closed >= 0.5
            frames.append((t, hand_pose(p, wp.yaw), closed))
            if closed != closed_prev or wp.hold:
                t += rng.uniform(*cfg.pause_s)
                frames.append((t, frames[-1][1], closed))
            prev, closed_prev = p, closed
        t += max(0.4, np.linalg.norm(rest - prev) / speed)
        frames.append((t, make_transform(yaw_matrix(rest_yaw), rest) @ T_TOOL_GRIPPER, False))
        t += 0.5
        frames.append((t, frames[-1][1], False))

        dt = 1.0 / cfg.internal_hz
        ts = np.arange(0.0, t + 1e-9, dt)
        key_t = np.array([f[0] for f in frames])
        T_hand = np.empty((len(ts), 4, 4))
        closed_flags = np.empty(len(ts), dtype=bool)
        for k, tk in enumerate(ts):
            j = int(np.clip(np.searchsorted(key_t, tk, side="right") - 1, 0, len(frames) - 2))
            s = _min_jerk(np.array((tk - key_t[j]) / max(key_t[j + 1] - key_t[j], 1e-9)))
            T_hand[k] = _interp_pose(frames[j][1], frames[j + 1][1], float(s))
            closed_flags[k] = frames[j + 1][2] if s > 0.5 else frames[j][2]
        # Tremor: a few millimetres of fast hand noise.
        T_hand[:, :3, 3] += _slow_noise(rng, ts, 0.0015, (0.2, 0.6), 3)

        # Aperture: close over 0.4 s before the grasp keyframe is reached, open over 0.3 s.
        open_ap = rng.uniform(*cfg.open_aperture_m)
        ap_target = np.where(closed_flags, self.closed_aperture, open_ap)
        aperture = np.empty(len(ts))
        aperture[0] = open_ap
        for k in range(1, len(ts)):
            rate = dt / (0.4 if ap_target[k] < aperture[k - 1] else 0.3) * (open_ap - self.closed_aperture)
            aperture[k] = aperture[k - 1] + np.clip(ap_target[k] - aperture[k - 1], -rate, rate)

        # The object: in the hand while the hand is closed on it, then set down upright at the goal.
        T_obj = np.empty((len(ts), 4, 4))
        T_hand_obj = None
        current = T_obj0
        goal_z = task.goal_slot.T_world_slot[2, 3]
        held_any = False
        for k in range(len(ts)):
            holding = aperture[k] <= self.closed_aperture + 0.005 and closed_flags[k]
            if holding and T_hand_obj is None and not held_any:
                T_hand_obj = invert_transform(T_hand[k]) @ current
                held_any = True
            if T_hand_obj is not None and not closed_flags[k]:
                placed = T_hand[k] @ T_hand_obj
                p = placed[:3, 3] + np.array([*rng.normal(0.0, cfg.place_noise_m, size=2), 0.0])
                current = make_transform(yaw_matrix(yaw_of(placed)), np.array([p[0], p[1], goal_z]))
                T_hand_obj = None
            if T_hand_obj is not None:
                current = T_hand[k] @ T_hand_obj
            T_obj[k] = current

        attention = self._attention(rng, ts, T_hand, T_obj, closed_flags)
        return _Motion(ts, T_hand, aperture, T_obj, attention)

    def _attention(self, rng, ts, T_hand, T_obj, closed) -> np.ndarray:
        """Where the person looks: the object, then the hand, the goal ahead of the hand, glances."""
        task = self.task
        obj_centre = np.array([transform_points(T, task.object.points).mean(axis=0) for T in T_obj])
        goal = task.goal_slot.T_world_slot[:3, 3] + np.array([0.0, 0.0, 0.5 * task.object.height])
        grasp_k = int(np.argmax(closed)) if closed.any() else len(ts)
        release_k = grasp_k + int(np.argmax(~closed[grasp_k:])) if closed.any() else len(ts)
        att = obj_centre.copy()
        board_centre = transform_points(
            T_WORLD_MARKER, np.array([*[0.5 * v for v in self.config.board.size_m], 0.0])
        )
        # First the object (where the query points are picked), then a look at the board.
        t0 = rng.uniform(0.4, 0.7)
        look = (ts >= t0) & (ts < t0 + rng.uniform(*self.config.board_look_s))
        att[look] = board_centre
        for i in range(len(ts)):
            if grasp_k <= i < release_k:
                progress = (i - grasp_k) / max(release_k - grasp_k, 1)
                # Look at the carried object, and ahead at the goal for the last part of the carry.
                w = np.clip((progress - 0.55) / 0.25, 0.0, 1.0)
                att[i] = (1 - w) * obj_centre[i] + w * goal
            elif i >= release_k:
                att[i] = goal
        # Glances: short looks at another spot on the table.
        dt = ts[1] - ts[0]
        i = 0
        while i < len(ts):
            if rng.random() < self.config.glance_rate_hz * dt:
                n = int(rng.uniform(0.4, 1.0) / dt)
                spot = np.array([rng.uniform(-0.4, 0.5), rng.uniform(-0.5, 0.2), 0.0])
                att[i : i + n] = spot
                i += n
            i += 1
        return att

    def _head(self, rng: np.random.Generator, motion: _Motion) -> np.ndarray:
        """``T_world_cam`` of the head-mounted camera at the internal time steps ``(S, 4, 4)``."""
        cfg = self.config
        ts = motion.t
        dt = ts[1] - ts[0]
        head0 = np.array(
            [rng.uniform(*cfg.head_side), rng.uniform(*cfg.head_back), rng.uniform(*cfg.head_height)]
        )
        hand = motion.T_world_hand[:, :3, 3]
        lean = cfg.head_lean * (hand - hand.mean(axis=0))
        lean[:, 2] *= 0.3
        head = head0 + lean + _slow_noise(rng, ts, 0.008, (2.5, 6.0), 3)
        # The head turns towards the attention point with a lag, only part of the way (the eyes do the rest).
        alpha = 1.0 - np.exp(-dt / cfg.gaze_lag_s)
        aim = np.empty_like(motion.attention)
        aim[0] = motion.attention[0]
        for i in range(1, len(ts)):
            aim[i] = aim[i - 1] + alpha * (motion.attention[i] - aim[i - 1])
        aim = head + 0.9 * (aim - head) + _slow_noise(rng, ts, 0.02, (1.5, 4.0), 3)
        roll = _slow_noise(rng, ts, np.deg2rad(cfg.head_roll_deg), (2.0, 5.0), 1)[:, 0]
        T = np.empty((len(ts), 4, 4))
        for i in range(len(ts)):
            jitter = rotvec_to_matrix(
                np.r_[rng.normal(0.0, np.deg2rad(cfg.head_jitter_deg), size=2), roll[i]]
            )
            T[i] = look_at_world(head[i], aim[i]) @ make_transform(jitter, np.zeros(3))
        return T

    # ------------------------------------------------------------------ one episode
    def generate(self, rng: np.random.Generator, name: str = "") -> tuple[RawEpisode, DemoGroundTruth]:
        cfg, task, sc = self.config, self.task, self.scene
        cam = self.camera
        motion = self._motion(rng)
        T_world_cam_all = self._head(rng, motion)
        step = max(1, round(cfg.internal_hz / cfg.fps))
        idx = np.arange(0, len(motion.t), step)
        T = len(idx)
        H, W = cam.height, cam.width
        scale = rng.uniform(*cfg.hand_scale)
        curl = rng.uniform(0.2, 0.8)
        shoulder_offset = np.array(
            [rng.uniform(0.12, 0.2), rng.uniform(-0.08, 0.0), rng.uniform(-0.3, -0.24)]
        )
        px = cam.width / D435_COLOR.width

        rgb = np.empty((T, H, W, 3), dtype=np.uint8)
        depth = np.zeros((T, H, W), dtype=np.uint16)
        kp_cam = np.zeros((T, 21, 3))
        hand_valid = np.zeros(T, dtype=bool)
        points = np.zeros((T, task.n_points, 3))
        visible = np.zeros((T, task.n_points), dtype=bool)
        T_world_cam = T_world_cam_all[idx]
        gain = rng.uniform(0.85, 1.15)
        for f, i in enumerate(idx):
            T_hand = motion.T_world_hand[i]
            aperture = motion.aperture[i]
            tip_x = 0.055 + (aperture - self.closed_aperture) * 0.3
            kp_world = transform_points(T_hand, hand_keypoints(aperture, tip_x, curl, scale))
            shoulder = T_world_cam[f][:3, 3] + shoulder_offset
            elbow = 0.5 * (kp_world[0] + shoulder) + np.array([0.05, 0.0, -0.08])
            sc.set_hand_bones(*_bones(kp_world, elbow, shoulder, scale))
            sc.set_object_pose(task.object.model.name, motion.T_world_obj[i])
            mujoco.mj_kinematics(sc.model, sc.data)
            img, z, _ = self.renderer.render(sc.data, T_world_cam[f])
            rgb[f] = np.clip(
                img.astype(np.float32) * gain + rng.normal(0.0, cfg.image_noise, img.shape), 0, 255
            )
            depth[f] = self._sensor_depth(z, rng)
            points[f] = task.points_world(motion.T_world_obj[i])
            in_view = points_in_view(points[f], T_world_cam[f], cam)
            visible[f] = in_view & segment_visible(sc.model, sc.data, T_world_cam[f][:3, 3], points[f])
            kp_cam[f] = transform_points(invert_transform(T_world_cam[f]), kp_world)
            uv, zz = cam.project(kp_cam[f])
            hand_in_view = np.sum(cam.in_image(uv) & (zz > 0)) >= 8
            hand_valid[f] = hand_in_view and rng.random() >= cfg.hamer_miss_rate

        T_marker_cam = T_MARKER_WORLD @ T_world_cam
        T_marker_gripper = T_MARKER_WORLD @ motion.T_world_hand[idx]
        truth = DemoGroundTruth(
            T_marker_cam=T_marker_cam,
            T_marker_gripper=T_marker_gripper,
            aperture=motion.aperture[idx],
            closed=motion.aperture[idx] < self.gripper_threshold_m,
            points=transform_points(T_MARKER_WORLD, points),
            visible=visible,
            T_slam_marker=np.eye(4),
            T_world_obj=motion.T_world_obj[idx],
        )
        keypoints = self._hamer(kp_cam, hand_valid, rng)
        tracks, track_vis = self._cotracker(points, visible, T_world_cam, rng, px)
        T_slam_cam, truth.T_slam_marker = self._slam(T_marker_cam, rng)
        episode = RawEpisode(
            task=task.description,
            fps=cfg.fps,
            camera=cam,
            depth_scale=0.001,
            rgb=rgb,
            depth=depth,
            keypoints_3d=keypoints,
            hand_valid=hand_valid,
            is_right=np.ones(T, dtype=bool),
            tracks=tracks,
            visibility=track_vis,
            T_world_cam=T_slam_cam,
            name=name,
            gripper_threshold_m=self.gripper_threshold_m,
            meta_extra={"simulated": True, "sim_task": task.name},
        )
        return episode, truth

    # ------------------------------------------------------------------ sensor and tool models
    def _sensor_depth(self, z_hw: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config
        z = z_hw.astype(np.float64)
        noisy = z + rng.normal(0.0, 1.0, z.shape) * cfg.depth_noise_at_half_m * (z / 0.5) ** 2
        lo, hi = cfg.depth_range_m
        keep = (z >= lo) & (z <= hi) & (rng.random(z.shape) >= cfg.depth_dropout)
        jump = np.zeros_like(keep)
        jump[:, 1:] |= np.abs(np.diff(z, axis=1)) > 0.03
        jump[1:, :] |= np.abs(np.diff(z, axis=0)) > 0.03
        keep &= ~(jump & (rng.random(z.shape) < cfg.depth_edge_dropout))
        return np.where(keep, np.round(noisy * 1000.0), 0).clip(0, 65535).astype(np.uint16)

    def _hamer(self, kp_cam_t213: np.ndarray, valid_t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config
        out = kp_cam_t213 + rng.normal(0.0, cfg.hamer_joint_noise_m, kp_cam_t213.shape)
        centroid = kp_cam_t213.mean(axis=1, keepdims=True)
        R = rotvec_to_matrix(rng.normal(0.0, np.deg2rad(cfg.hamer_rotation_noise_deg), size=(len(out), 3)))
        out = np.einsum("tij,tkj->tki", R, out - centroid) + centroid
        ray = centroid / np.maximum(np.linalg.norm(centroid, axis=-1, keepdims=True), 1e-9)
        out += ray * rng.normal(0.0, cfg.hamer_depth_noise_m, size=(len(out), 1, 1))
        out[~valid_t] = 0.0
        return out

    def _cotracker(self, points_tn3, visible_tn, T_world_cam_t44, rng, px_scale):
        cfg, cam = self.config, self.camera
        T = visible_tn.shape[0]
        p_cam = transform_points(invert_transform(T_world_cam_t44), points_tn3)
        uv, _ = cam.project(p_cam)
        uv = np.where(np.isfinite(uv), uv, -1000.0)  # behind the camera: far outside the image
        tracks = uv + rng.normal(0.0, cfg.track_noise_px * px_scale, uv.shape)
        vis = visible_tn & (rng.random(visible_tn.shape) >= cfg.track_dropout)
        for t in range(1, T):
            hidden = ~visible_tn[t]
            tracks[t, hidden] = tracks[t - 1, hidden] + rng.normal(
                0.0, cfg.track_drift_px * px_scale, (int(hidden.sum()), 2)
            )
        return tracks, vis

    def _slam(self, T_marker_cam_t44: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """DROID-SLAM-like camera-to-world poses: a random world frame and a random-walk drift."""
        cfg = self.config
        T_slam_marker = make_transform(rotvec_to_matrix(rng.normal(0.0, 1.0, 3)), rng.normal(0.0, 0.8, 3))
        T = len(T_marker_cam_t44)
        dp = np.cumsum(rng.normal(0.0, cfg.slam_drift_m, (T, 3)), axis=0)
        dr = np.cumsum(rng.normal(0.0, np.deg2rad(cfg.slam_drift_deg), (T, 3)), axis=0)
        dp -= dp[0]
        dr -= dr[0]
        drift = np.stack([make_transform(rotvec_to_matrix(r), p) for r, p in zip(dr, dp, strict=True)])
        return T_slam_marker @ drift @ T_marker_cam_t44, T_slam_marker


def _interp_pose(T_a: np.ndarray, T_b: np.ndarray, s: float) -> np.ndarray:
    """Pose between two poses (linear position, geodesic rotation)."""
    R = interpolate_rotation(T_a[:3, :3], T_b[:3, :3], s)
    return make_transform(R, (1 - s) * T_a[:3, 3] + s * T_b[:3, 3])
