"""Synthetic raw episodes with known ground truth, for tests and the demo until real recordings exist.

Each episode is a pick-and-place seen by a moving head camera: a cube on a table beside a ChArUco
board, picked up by a hand, carried and put down. Colour and depth images are ray cast (table plane,
the cube, the hand's joints as spheres); the board is drawn into the colour images by warping
``board.generateImage`` with the board plane's homography (:func:`draw_board`), so the converter has
to detect it like in a real recording. The tools' outputs are simulated with their typical errors:

* HaMeR: keypoints that project right but sit at a wrong depth (the hand scaled about the camera
  centre by a few percent, HaMeR's size/depth ambiguity), with noise, occasional missed frames;
* CoTracker: the projections of fixed points on the cube and the table, with pixel noise, and their
  true visibility (in view, facing the camera, not occluded at their pixel or its neighbours);
* DROID-SLAM: the camera trajectory in a random world frame, at a chosen scale, with small noise;
* D435 depth: noise growing with distance squared, 1 mm quantisation, dropouts, 0 = no measurement.

The ground truth (camera, gripper and point trajectories in the marker frame, gripper state, point
visibility) is returned for comparison.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lerobot_egoavflow.board import BoardSpec, draw_board
from lerobot_egoavflow.conversion.raw_format import RawEpisode, write_board, write_raw_episode
from lerobot_egoavflow.geometry.camera import D435_COLOR, PinholeCamera
from lerobot_egoavflow.geometry.se3 import (
    invert_transform,
    make_transform,
    rotvec_to_matrix,
    transform_points,
)

DOWN_MARKER = np.array([0.0, 0.0, 1.0])  # gravity in the marker frame (the board's z points into the table)


@dataclass
class SyntheticConfig:
    width: int = 640  # image width; the D435 intrinsics are scaled to it
    fps: float = 30.0  # frame rate written to meta.json
    task: str = "pick up the cube and put it down to the right"  # task string
    cube_size_m: float = 0.04  # side of the cube
    open_aperture_m: float = 0.10  # thumb-index tip distance with an open hand
    closed_aperture_m: float = 0.04  # ... holding the cube
    close_threshold_m: float = 0.06  # the threshold that defines the true gripper state
    joint_radius_m: float = 0.008  # hand joints are rendered as spheres of this radius
    slam_scale: float = 1.0  # SLAM units per metre (1 = metric trajectory)
    slam_noise_m: float = 0.0003  # SLAM position noise (per frame, in metres before scaling)
    slam_noise_deg: float = 0.03  # SLAM rotation noise
    depth_noise_at_half_m: float = 0.001  # depth noise sigma at 0.5 m (grows with depth squared)
    depth_dropout: float = 0.02  # share of pixels without a depth measurement
    hamer_depth_error: float = 0.08  # sigma of HaMeR's relative depth (and size) error
    hamer_keypoint_noise_m: float = 0.002  # per-keypoint noise of HaMeR
    hand_miss_rate: float = 0.05  # share of frames where HaMeR finds no hand
    track_noise_px: float = 0.3  # CoTracker pixel noise
    image_noise: float = 2.0  # colour noise sigma (0..255)
    # Part of the task's timeline (0 = start, 1 = end) the frames cover: fewer frames over a shorter
    # part keep a real recording's motion per frame.
    timeline: tuple[float, float] = (0.0, 1.0)
    board: BoardSpec = field(default_factory=BoardSpec)  # the board drawn into the images

    @property
    def camera(self) -> PinholeCamera:
        return (
            D435_COLOR if self.width == D435_COLOR.width else D435_COLOR.scaled(self.width / D435_COLOR.width)
        )


@dataclass
class SyntheticGroundTruth:
    """What the converter should recover for one episode (all in the marker frame)."""

    name: str  # episode folder name
    T_marker_cam: np.ndarray  # (T, 4, 4)
    T_marker_gripper: np.ndarray  # (T, 4, 4) gripper-equivalent pose of the hand
    closed: np.ndarray  # (T,) 1 where the true aperture is below the threshold
    points: np.ndarray  # (T, N, 3) query points
    visible: np.ndarray  # (T, N) bool, in view, facing the camera and not occluded
    T_world_marker: np.ndarray  # (4, 4) SLAM world frame (before scaling)
    slam_scale: float  # SLAM units per metre


# ---------------------------------------------------------------------------------------------- drawing


def look_at(position_m3: np.ndarray, target_m3: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """``T_marker_cam`` of a camera at ``position`` looking at ``target``, image down along gravity."""
    z = target_m3 - position_m3
    z = z / np.linalg.norm(z)
    x = np.cross(DOWN_MARKER, z)
    if np.linalg.norm(x) < 1e-6:  # looking straight along gravity: image x along the marker's x
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-1) @ rotvec_to_matrix(np.array([0.0, 0.0, roll_rad]))
    return make_transform(R, position_m3)


# ---------------------------------------------------------------------------------------------- the scene


def hand_keypoints(aperture_m: float) -> np.ndarray:
    """21 OpenPose keypoints in the gripper-equivalent frame, thumb and index tips ``aperture_m`` apart.

    Joints 2..8 lie in the frame's z = 0 plane with the midpoint of joints 2 and 5 at the origin and
    ``J2 - J5`` along +y, so the converter's construction recovers this frame exactly.
    """
    a = aperture_m / 2
    return np.array(
        [
            [-0.075, -0.01, 0.02],  # 0 wrist
            [-0.035, 0.022, 0.012],  # 1 thumb CMC
            [0.0, 0.025, 0.0],  # 2 thumb MCP
            [0.035, 0.5 * (0.025 + a), 0.0],  # 3 thumb IP
            [0.075, a, 0.0],  # 4 thumb tip
            [0.0, -0.025, 0.0],  # 5 index MCP
            [0.03, -0.5 * (0.025 + a) - 0.003, 0.0],  # 6 index PIP
            [0.055, -a - 0.002, 0.0],  # 7 index DIP
            [0.075, -a, 0.0],  # 8 index tip
            [-0.005, -0.045, 0.012],  # 9 middle MCP
            [0.03, -0.05, 0.022],  # 10
            [0.05, -0.052, 0.032],  # 11
            [0.065, -0.052, 0.04],  # 12 middle tip
            [-0.01, -0.062, 0.022],  # 13 ring MCP
            [0.02, -0.066, 0.032],  # 14
            [0.038, -0.067, 0.04],  # 15
            [0.05, -0.066, 0.046],  # 16 ring tip
            [-0.017, -0.076, 0.03],  # 17 pinky MCP
            [0.005, -0.08, 0.038],  # 18
            [0.02, -0.081, 0.044],  # 19
            [0.03, -0.08, 0.048],  # 20 pinky tip
        ]
    )


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _interp_path(s: np.ndarray, knots: list[tuple[float, np.ndarray]]) -> np.ndarray:
    """Piecewise smooth interpolation between ``(time, value)`` knots (``s`` in [0, 1])."""
    out = np.empty((len(s), *np.shape(knots[0][1])))
    for i, si in enumerate(s):
        for (s0, v0), (s1, v1) in itertools.pairwise(knots):
            if si <= s1 or (s1 == knots[-1][0]):
                out[i] = v0 + (v1 - v0) * _smoothstep((si - s0) / max(s1 - s0, 1e-9))
                break
    return out


@dataclass
class _Scene:
    T_marker_cam: np.ndarray  # (T, 4, 4)
    T_marker_gripper: np.ndarray  # (T, 4, 4)
    aperture: np.ndarray  # (T,)
    T_marker_cube: np.ndarray  # (T, 4, 4)
    points_cube: np.ndarray  # (Nc, 3) query points in the cube frame
    normals_cube: np.ndarray  # (Nc, 3) their outward normals
    points_table: np.ndarray  # (Nt, 3) query points on the table (marker frame)


def _make_scene(rng: np.random.Generator, n_frames: int, cfg: SyntheticConfig, n_points: int) -> _Scene:
    s = np.linspace(*cfg.timeline, n_frames)
    half = cfg.cube_size_m / 2
    yaw = rng.uniform(-0.4, 0.4)
    pick = np.array([rng.uniform(0.26, 0.32), rng.uniform(0.04, 0.10), -half])
    place = pick + np.array([rng.uniform(-0.04, 0.04), rng.uniform(0.10, 0.15), 0.0])
    lift = np.array([0.0, 0.0, -rng.uniform(0.06, 0.10)])
    R_cube = rotvec_to_matrix(np.array([0.0, 0.0, yaw]))
    # The hand grasps from above and behind: fingers (x) pointing down and away from the viewer.
    x_g = np.array([0.0, 0.35, 1.0]) / np.linalg.norm([0.0, 0.35, 1.0])
    y_g = R_cube[:, 0]
    z_g = np.cross(x_g, y_g)
    z_g /= np.linalg.norm(z_g)
    y_g = np.cross(z_g, x_g)
    R_g = np.stack([x_g, y_g, z_g], axis=-1)
    grasp_offset = 0.075 * x_g  # the cube sits between the fingertips
    cube_knots = [
        (0.0, pick),
        (0.35, pick),
        (0.45, pick + lift),
        (0.62, place + lift),
        (0.72, place),
        (1.0, place),
    ]
    cube_pos = _interp_path(s, cube_knots)
    start = pick - grasp_offset + np.array([-0.05, -0.12, -0.10])
    end = place - grasp_offset + np.array([0.03, -0.10, -0.12])
    grip_pos = cube_pos - grasp_offset
    approach = _interp_path(s, [(0.0, start), (0.25, pick - grasp_offset), (1.0, pick - grasp_offset)])
    retreat = _interp_path(s, [(0.0, place - grasp_offset), (0.82, place - grasp_offset), (1.0, end)])
    grip_pos = np.where((s < 0.25)[:, None], approach, grip_pos)
    grip_pos = np.where((s > 0.82)[:, None], retreat, grip_pos)
    wobble = 0.15 * np.sin(2 * np.pi * (s * rng.uniform(0.5, 1.0) + rng.uniform()))
    R_grip = np.stack([R_g @ rotvec_to_matrix(np.array([w, 0.0, 0.0])) for w in wobble])
    # The hand may only wobble while it does not hold the cube, so the grasp stays rigid.
    holding = (s >= 0.25) & (s <= 0.82)
    R_grip[holding] = R_g
    ap = _interp_path(
        s,
        [
            (0.0, np.array(cfg.open_aperture_m)),
            (0.25, np.array(cfg.open_aperture_m)),
            (0.33, np.array(cfg.closed_aperture_m)),
            (0.74, np.array(cfg.closed_aperture_m)),
            (0.82, np.array(cfg.open_aperture_m)),
            (1.0, np.array(cfg.open_aperture_m)),
        ],
    )
    T_marker_gripper = make_transform(R_grip, grip_pos)
    T_marker_cube = make_transform(np.broadcast_to(R_cube, (n_frames, 3, 3)), cube_pos)

    # Head: looks at the hand's work area from about 0.6 m, above and in front, moving gently.
    phase = rng.uniform(0, 2 * np.pi, size=3)
    freq = rng.uniform(0.5, 1.2, size=3)
    base = np.array([0.20, -0.30, -0.48]) + rng.uniform(-0.03, 0.03, size=3)
    amp = np.array([0.08, 0.04, 0.04])
    pos = base + amp * np.sin(2 * np.pi * freq * s[:, None] + phase)
    target = (
        0.5 * np.array([0.16, 0.14, 0.0]) + 0.5 * cube_pos + 0.02 * np.sin(4 * np.pi * s[:, None] + phase)
    )
    roll = 0.05 * np.sin(2 * np.pi * s + phase[0])
    T_marker_cam = np.stack([look_at(p, q, r) for p, q, r in zip(pos, target, roll, strict=True)])

    n_table = max(1, n_points // 3)
    n_cube = n_points - n_table
    inset = half - 0.009
    top = np.array([[-inset, -inset], [inset, -inset], [inset, inset], [-inset, inset]])
    cube_pts, cube_normals = [], []
    for i in range(n_cube):
        if i < 4:
            cube_pts.append([top[i, 0], top[i, 1], -half])
            cube_normals.append([0.0, 0.0, -1.0])
        else:  # the face towards the viewer (-y), then the others
            face = [(1, -1.0), (0, -1.0), (0, 1.0), (1, 1.0)][(i - 4) % 4]
            p = rng.uniform(-inset, inset, size=3)
            p[face[0]] = face[1] * half
            n = np.zeros(3)
            n[face[0]] = face[1]
            cube_pts.append(p)
            cube_normals.append(n)
    table = np.column_stack(
        [rng.uniform(0.2, 0.38, n_table), rng.uniform(-0.05, 0.3, n_table), np.zeros(n_table)]
    )
    return _Scene(
        T_marker_cam, T_marker_gripper, ap, T_marker_cube, np.array(cube_pts), np.array(cube_normals), table
    )


def _table_texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A fixed wood-like texture on the table plane, RGB 0..255 (float32)."""
    g = 0.5 + 0.25 * np.sin(40 * x + 7 * np.sin(13 * y)) + 0.15 * np.sin(90 * y + 3 * x)
    base = np.array([150.0, 120.0, 90.0], dtype=np.float32)
    return base * (0.75 + 0.5 * g.astype(np.float32))[..., None]


def _render(
    cfg: SyntheticConfig,
    camera: PinholeCamera,
    rays_hw3: np.ndarray,
    T_marker_cam: np.ndarray,
    T_marker_cube: np.ndarray,
    joints_cam_k3: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Ray cast one frame: colour (H, W, 3) uint8 and true planar depth (H, W) metres (inf = no hit)."""
    H, W = camera.height, camera.width
    T_cam_marker = invert_transform(T_marker_cam)
    depth = np.full((H, W), np.inf)
    # Table: the plane z = 0 of the marker frame (float32 over the full image, the costly part).
    n_cam = T_cam_marker[:3, 2].astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = np.float32(n_cam @ T_cam_marker[:3, 3]) / (rays_hw3 @ n_cam)
    hit = t_plane > 0
    depth[hit] = t_plane[hit]
    t_hit = np.where(hit, t_plane, np.float32(0))[..., None]
    R, p = T_marker_cam[:3, :3].astype(np.float32), T_marker_cam[:3, 3].astype(np.float32)
    xy = (rays_hw3 * t_hit) @ R[:2].T + p[:2]
    rgb = np.where(hit[..., None], _table_texture(xy[..., 0], xy[..., 1]), np.float32(90.0))
    rgb = draw_board(np.clip(rgb, 0, 255).astype(np.uint8), camera, T_cam_marker, cfg.board).astype(
        np.float32
    )

    # Cube: slab test in the cube frame (rays keep their parameter = planar depth in a rigid change).
    half = cfg.cube_size_m / 2
    T_cube_cam = invert_transform(T_marker_cube) @ T_marker_cam
    corners = np.array([[i, j, k] for i in (-half, half) for j in (-half, half) for k in (-half, half)])
    uv, z = camera.project(transform_points(invert_transform(T_cube_cam), corners))
    if np.all(z > 0):
        u0, v0 = np.clip(np.floor(uv.min(axis=0)).astype(int) - 1, 0, [W, H])
        u1, v1 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + 2, 0, [W, H])
        if u1 > u0 and v1 > v0:
            d = rays_hw3[v0:v1, u0:u1] @ T_cube_cam[:3, :3].T
            o = T_cube_cam[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (-half - o) / d, (half - o) / d
            t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
            t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
            face = np.argmax(np.minimum(t1, t2), axis=-1)
            sub = depth[v0:v1, u0:u1]
            on = (t_near <= t_far) & (t_near > 0) & (t_near < sub)
            sub[on] = t_near[on]
            shade = np.array([0.8, 0.95, 1.1])[face]
            colour = np.array([200.0, 40.0, 35.0]) * shade[..., None]
            rgb[v0:v1, u0:u1][on] = colour[on]

    # Hand: one sphere per joint (ray from the camera origin, rays scaled to z = 1).
    r = cfg.joint_radius_m
    for c in joints_cam_k3:
        if c[2] <= r:
            continue
        (uc, vc), _ = camera.project(c)
        rad = camera.fx * r / (c[2] - r) + 2
        u0, u1 = int(max(0, np.floor(uc - rad))), int(min(W, np.ceil(uc + rad) + 1))
        v0, v1 = int(max(0, np.floor(vc - rad))), int(min(H, np.ceil(vc + rad) + 1))
        if u1 <= u0 or v1 <= v0:
            continue
        d = rays_hw3[v0:v1, u0:u1]
        a = np.sum(d * d, axis=-1)
        b = d @ c
        disc = b * b - a * (c @ c - r * r)
        on = disc >= 0
        t = (b - np.sqrt(np.where(on, disc, 0.0))) / a
        sub = depth[v0:v1, u0:u1]
        on &= (t > 0) & (t < sub)
        sub[on] = t[on]
        rgb[v0:v1, u0:u1][on] = np.array([225.0, 180.0, 150.0]) * (0.85 + 0.15 * rng.uniform())
    rgb = cv2.GaussianBlur(rgb.astype(np.float32), (3, 3), 0.6)
    rgb += np.float32(cfg.image_noise) * rng.standard_normal(rgb.shape, dtype=np.float32)
    return np.clip(rgb + 0.5, 0, 255).astype(np.uint8), depth


def _sensor_depth(depth_hw: np.ndarray, cfg: SyntheticConfig, rng: np.random.Generator) -> np.ndarray:
    """True depth to D435-like uint16 millimetres: noise, quantisation, dropouts, range limits."""
    z = depth_hw.astype(np.float32)
    noise = rng.standard_normal(z.shape, dtype=np.float32) * np.float32(cfg.depth_noise_at_half_m / 0.25)
    with np.errstate(invalid="ignore"):
        d = z + noise * z * z
        mm = np.where(np.isfinite(d) & (d > 0.1) & (d < 6.0), np.rint(d * 1000.0), 0.0)
    mm[rng.random(mm.shape, dtype=np.float32) < cfg.depth_dropout] = 0
    return mm.astype(np.uint16)


def make_synthetic_episode(
    n_frames: int, seed: int, config: SyntheticConfig | None = None, n_points: int = 6, name: str = ""
) -> tuple[RawEpisode, SyntheticGroundTruth]:
    """One synthetic raw episode and its ground truth."""
    cfg = config or SyntheticConfig()
    rng = np.random.default_rng(seed)
    camera = cfg.camera
    scene = _make_scene(rng, n_frames, cfg, n_points)
    rays = camera.pixel_rays().astype(np.float32)
    rgb = np.empty((n_frames, camera.height, camera.width, 3), dtype=np.uint8)
    depth = np.empty((n_frames, camera.height, camera.width), dtype=np.uint16)
    keypoints_gt = np.empty((n_frames, 21, 3))
    points = np.empty((n_frames, n_points, 3))
    visible = np.zeros((n_frames, n_points), dtype=bool)
    for t in range(n_frames):
        T_cam_marker = invert_transform(scene.T_marker_cam[t])
        joints_marker = transform_points(scene.T_marker_gripper[t], hand_keypoints(scene.aperture[t]))
        joints_cam = transform_points(T_cam_marker, joints_marker)
        keypoints_gt[t] = joints_cam
        rgb[t], true_depth = _render(
            cfg, camera, rays, scene.T_marker_cam[t], scene.T_marker_cube[t], joints_cam, rng
        )
        depth[t] = _sensor_depth(true_depth, cfg, rng)
        cube_pts = transform_points(scene.T_marker_cube[t], scene.points_cube)
        points[t] = np.concatenate([cube_pts, scene.points_table])
        normals = np.concatenate(
            [
                scene.normals_cube @ scene.T_marker_cube[t][:3, :3].T,
                np.tile(-DOWN_MARKER, (len(scene.points_table), 1)),
            ]
        )
        p_cam = transform_points(T_cam_marker, points[t])
        uv, z = camera.project(p_cam)
        facing = np.sum(normals * (scene.T_marker_cam[t][:3, 3] - points[t]), axis=1) > 0
        inside = camera.in_image(uv, margin_px=3.0) & (z > 0)
        # Unoccluded at the point's pixel and its 8 neighbours: a tracker reports points on an
        # occluding edge as hidden, and a noisy track may land on either side of it.
        unoccluded = np.ones(len(z), dtype=bool)
        for du in (-1, 0, 1):
            for dv in (-1, 0, 1):
                ui = np.clip(np.rint(uv[:, 0]) + du, 0, camera.width - 1).astype(int)
                vi = np.clip(np.rint(uv[:, 1]) + dv, 0, camera.height - 1).astype(int)
                unoccluded &= np.abs(true_depth[vi, ui] - z) < 0.006
        visible[t] = inside & facing & unoccluded

    # CoTracker: projections with noise (positions also where the point is hidden, as CoTracker does).
    p_cam_all = transform_points(invert_transform(scene.T_marker_cam), points)
    tracks, _ = camera.project(p_cam_all)
    tracks = np.nan_to_num(tracks) + rng.normal(0.0, cfg.track_noise_px, tracks.shape)

    # HaMeR: the hand right in the image but at a wrong depth (scaled about the camera centre), noisy.
    scale = 1.0 + rng.normal(0.0, cfg.hamer_depth_error, n_frames)
    keypoints = keypoints_gt * scale[:, None, None]
    keypoints += rng.normal(0.0, cfg.hamer_keypoint_noise_m, keypoints.shape)
    hand_valid = rng.uniform(size=n_frames) >= cfg.hand_miss_rate
    hand_valid[0] = True
    keypoints[~hand_valid] = 0.0

    # DROID-SLAM: the trajectory in a random world frame, scaled, with small noise.
    T_world_marker = make_transform(rotvec_to_matrix(rng.normal(0.0, 1.0, 3)), rng.uniform(-1.0, 1.0, 3))
    T_world_cam = T_world_marker @ scene.T_marker_cam
    noise_R = rotvec_to_matrix(rng.normal(0.0, np.deg2rad(cfg.slam_noise_deg), (n_frames, 3)))
    T_world_cam[:, :3, :3] = T_world_cam[:, :3, :3] @ noise_R
    T_world_cam[:, :3, 3] += rng.normal(0.0, cfg.slam_noise_m, (n_frames, 3))
    T_world_cam[:, :3, 3] *= cfg.slam_scale

    episode = RawEpisode(
        task=cfg.task,
        fps=cfg.fps,
        camera=camera,
        depth_scale=0.001,
        rgb=rgb,
        depth=depth,
        keypoints_3d=keypoints,
        hand_valid=hand_valid,
        is_right=np.ones(n_frames, dtype=bool),
        tracks=tracks,
        visibility=visible.copy(),
        T_world_cam=T_world_cam,
        name=name,
    )
    truth = SyntheticGroundTruth(
        name=name,
        T_marker_cam=scene.T_marker_cam,
        T_marker_gripper=scene.T_marker_gripper,
        closed=(scene.aperture < cfg.close_threshold_m).astype(np.float64),
        points=points,
        visible=visible,
        T_world_marker=T_world_marker,
        slam_scale=cfg.slam_scale,
    )
    return episode, truth


def write_synthetic_raw(
    raw_dir: str | Path,
    n_episodes: int,
    n_frames: int,
    seed: int = 0,
    config: SyntheticConfig | None = None,
    n_points: int = 6,
    rgb_format: str = "png",
) -> list[SyntheticGroundTruth]:
    """Write ``board.json`` and ``n_episodes`` synthetic episodes (``episode_000``, ...) to ``raw_dir``."""
    cfg = config or SyntheticConfig()
    raw = Path(raw_dir)
    write_board(raw, cfg.board)
    truths = []
    for i in range(n_episodes):
        name = f"episode_{i:03d}"
        episode, truth = make_synthetic_episode(n_frames, seed * 1000 + i, cfg, n_points, name)
        write_raw_episode(raw / name, episode, rgb_format=rgb_format)
        truths.append(truth)
    return truths


def main(argv: list[str] | None = None) -> None:
    """``python -m lerobot_egoavflow.sim.synthetic_recording --out RAW``: write synthetic raw episodes."""
    import argparse

    p = argparse.ArgumentParser(description="Write synthetic raw EgoAVFlow episodes with known ground truth.")
    p.add_argument("--out", type=Path, required=True, help="raw folder to create")
    p.add_argument("--episodes", type=int, default=3, help="number of episodes")
    p.add_argument("--frames", type=int, default=60, help="frames per episode")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--width", type=int, default=640, help="image width (640 or 320)")
    p.add_argument("--slam-scale", type=float, default=1.0, help="SLAM units per metre")
    p.add_argument("--mp4", action="store_true", help="write rgb.mp4 instead of PNG frames")
    args = p.parse_args(argv)
    cfg = SyntheticConfig(width=args.width, slam_scale=args.slam_scale)
    write_synthetic_raw(
        args.out, args.episodes, args.frames, args.seed, cfg, rgb_format="mp4" if args.mp4 else "png"
    )
    print(f"wrote {args.episodes} synthetic episodes to {args.out}")


if __name__ == "__main__":
    main()
