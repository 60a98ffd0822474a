"""Live perception: Lucas-Kanade tracking, its forward-backward check, the depth-consistency rule,
query-point transfer by feature matching, and the live flow against the simulation's truth."""

import functools
import importlib.util

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from lerobot_egoavflow.geometry.camera import D435_COLOR
from lerobot_egoavflow.geometry.se3 import transform_points
from lerobot_egoavflow.perception.live_flow import LOST_BY, MOTIONS, LiveFlow, LiveFlowConfig
from lerobot_egoavflow.perception.query_points import (
    QueryPointError,
    load_query_pixels,
    parse_query_pixels,
    transfer_query_pixels,
)
from lerobot_egoavflow.perception.tracker import CoTrackerOnline, track_points

CAMERA = D435_COLOR.scaled(0.5)  # 320 x 240


def _texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    """A smooth random texture (blurred noise): every window has gradients in both directions."""
    noise = np.random.default_rng(seed).uniform(0, 255, size=(h, w)).astype(np.float32)
    return cv2.normalize(cv2.GaussianBlur(noise, (0, 0), 2.0), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _shift(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(image, M, image.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def test_lk_recovers_a_known_shift():
    src = _texture()
    dst = _shift(src, 6.5, -3.25)
    uv = np.array([[100.0, 80.0], [200.0, 150.0], [160.0, 120.0]])
    found, ok = track_points(src, uv, dst)
    assert ok.all()
    np.testing.assert_allclose(found - uv, np.tile([6.5, -3.25], (3, 1)), atol=0.1)


def test_forward_backward_check_rejects_an_occluded_point():
    src = _texture()
    dst = _shift(src, 4.0, 0.0)
    cv2.rectangle(dst, (180, 130), (240, 190), 90, -1)  # a plain occluder over the second point
    uv = np.array([[100.0, 80.0], [210.0, 160.0]])
    found, ok = track_points(src, uv, dst)
    assert ok.tolist() == [True, False]
    np.testing.assert_allclose(found[0] - uv[0], [4.0, 0.0], atol=0.1)


def test_depth_consistency_marks_a_nearer_surface_occluded():
    """A static textured plane 0.6 m away; a surface 15 cm in front of a point hides it, while a 3 cm
    bump (within the public code's 10 cm rule) does not."""
    rgb = np.repeat(_texture()[..., None], 3, axis=-1)
    depth = np.full((CAMERA.height, CAMERA.width), 0.6)
    T_marker_cam = np.eye(4)
    uv = np.array([[100.0, 80.0], [220.0, 160.0]])
    flow = LiveFlow.from_pixels(CAMERA, uv, rgb, depth, T_marker_cam)
    assert flow.seen.all()
    np.testing.assert_allclose(flow.points, CAMERA.unproject(uv, np.full(2, 0.6)), atol=1e-9)
    occluded = depth.copy()
    occluded[150:171, 210:231] = 0.45  # 15 cm nearer at the second point
    out = flow.step(rgb, occluded, T_marker_cam)
    assert out[:, 3].tolist() == [1.0, 0.0]
    np.testing.assert_allclose(out[1, :3], CAMERA.unproject(uv[1], 0.6), atol=1e-9)  # held (last valid)
    bump = depth.copy()
    bump[150:171, 210:231] = 0.57
    out = flow.step(rgb, bump, T_marker_cam)
    assert out[:, 3].tolist() == [1.0, 1.0]
    assert out[1, 2] == pytest.approx(0.57, abs=1e-6)


def test_a_point_at_a_silhouette_is_measured_on_the_nearest_surface_of_its_depth_window():
    """The plane behind the second point drops away from its pixel's column on (a silhouette: its
    window's centre reads the background 30 cm behind it): the point is still seen, at its own depth,
    read on the two columns of its surface in the window, with the nearest-surface rule; without it (the
    default) it is lost, and a nearer surface beside the background (another body) does not make it
    seen."""
    rgb = np.repeat(_texture()[..., None], 3, axis=-1)
    depth = np.full((CAMERA.height, CAMERA.width), 0.6)
    T_marker_cam = np.eye(4)
    uv = np.array([[100.0, 80.0], [220.0, 160.0]])
    silhouette = depth.copy()
    silhouette[:, 220:] = 0.9
    beside = silhouette.copy()
    beside[:, 200:220] = 0.45
    for config, want in ((LiveFlowConfig(nearest_surface=True), 1.0), (LiveFlowConfig(), 0.0)):
        flow = LiveFlow.from_pixels(CAMERA, uv, rgb, depth, T_marker_cam, config)
        out = flow.step(rgb, silhouette, T_marker_cam)
        assert out[:, 3].tolist() == [1.0, want]
        np.testing.assert_allclose(out[1, :3], CAMERA.unproject(uv[1], 0.6), atol=1e-6)
    flow = LiveFlow.from_pixels(CAMERA, uv, rgb, depth, T_marker_cam, LiveFlowConfig(nearest_surface=True))
    out = flow.step(rgb, beside, T_marker_cam)
    assert out[:, 3].tolist() == [1.0, 0.0]


def test_live_flow_follows_a_known_camera_motion():
    """The camera slides 4 cm along x over a textured plane: the points stay put in the marker frame."""
    tex = _texture(480, 640)
    depth = np.full((CAMERA.height, CAMERA.width), 0.6)
    T0 = np.eye(4)
    uv = np.array([[120.0, 100.0], [200.0, 140.0]])
    img0 = cv2.resize(tex, (CAMERA.width, CAMERA.height))
    flow = LiveFlow.from_pixels(CAMERA, uv, img0, depth, T0)
    points0 = flow.points.copy()
    dx_m = 0.04
    dx_px = CAMERA.fx * dx_m / 0.6
    img1 = _shift(img0, -dx_px, 0.0)
    T1 = np.eye(4)
    T1[0, 3] = dx_m
    out = flow.step(img1, depth, T1)
    assert out[:, 3].all()
    np.testing.assert_allclose(out[:, :3], points0, atol=2e-3)


@pytest.mark.parametrize("max_jump_m", [LiveFlowConfig().max_jump_m, None])
def test_a_point_not_carried_is_not_seen_far_from_where_it_was_last_seen(max_jump_m):
    """A textured plane slides 1 cm, then 5 cm in one tick, with no gripper holding it. The slow motion is
    followed (a pushed object); the jump is not taken (it is what supports dragged along by the gripper
    passing in front look like): the point is lost by the "jump" rule and keeps its last position. Without
    the bound (``max_jump_m=None``) the same images move it."""
    tex = _texture(480, 640)
    img0 = cv2.resize(tex, (CAMERA.width, CAMERA.height))
    depth = np.full((CAMERA.height, CAMERA.width), 0.6)
    cam = np.eye(4)
    flow = LiveFlow.from_pixels(
        CAMERA, np.array([[160.0, 120.0]]), img0, depth, cam, LiveFlowConfig(max_jump_m=max_jump_m)
    )
    p0 = flow.points[0].copy()
    px_per_m = CAMERA.fx / 0.6
    out = flow.step(_shift(img0, 0.01 * px_per_m, 0.0), depth, cam)
    assert out[0, 3] == 1.0
    np.testing.assert_allclose(out[0, :3], p0 + np.array([0.01, 0, 0]), atol=2e-3)
    out = flow.step(_shift(img0, 0.06 * px_per_m, 0.0), depth, cam)
    if max_jump_m is None:
        assert out[0, 3] == 1.0
        np.testing.assert_allclose(out[0, :3], p0 + np.array([0.06, 0, 0]), atol=2e-3)
    else:
        assert out[0, 3] == 0.0 and LOST_BY[flow.lost_by[0]] == "jump"
        np.testing.assert_allclose(out[0, :3], p0 + np.array([0.01, 0, 0]), atol=2e-3)


@pytest.mark.parametrize("masked", [True, False])
def test_an_arm_passing_in_front_of_a_point_does_not_drag_it_where_its_pixels_are_masked(masked):
    """An arm 3 cm in front of a textured plane passes over the tracked point, its surface showing the
    plane's texture 1.5 cm aside (the worst case: an occluder that looks like the point's surroundings).
    Masked (the arm's pixels, as ``ArmsMask`` finds them), the point is not seen there and keeps its
    position, and is seen at it again once the arm has passed. Unmasked, the public code's 10 cm rule takes
    the arm for the point's surface and the point is seen on it, 3.4 cm off."""
    img0, depth, flow, p0 = _plane_with_a_point()
    cam = np.eye(4)
    shift_px = CAMERA.fx * 0.015 / 0.6
    arm = np.zeros(depth.shape, dtype=bool)
    arm[80:161, 110:211] = True
    img1 = np.where(arm, _shift(img0, shift_px, 0.0), img0)
    depth1 = np.where(arm, 0.57, depth)
    out = flow.step(img1, depth1, cam, None, arm if masked else None)
    error_m = np.linalg.norm(out[0, :3] - p0)
    if masked:
        assert out[0, 3] == 0.0 and LOST_BY[flow.lost_by[0]] == "no_depth"
        assert error_m < 1e-9
        out = flow.step(img0, depth, cam)
        assert out[0, 3] == 1.0
        np.testing.assert_allclose(out[0, :3], p0, atol=2e-3)
    else:
        assert out[0, 3] == 1.0 and error_m > 0.03


def test_feature_matching_transfers_query_points_through_a_homography():
    ref = np.repeat(_texture(seed=3)[..., None], 3, axis=-1)
    H = np.array([[0.95, 0.08, 12.0], [-0.06, 1.02, -8.0], [1e-4, -5e-5, 1.0]])
    img = cv2.warpPerspective(ref, H, (ref.shape[1], ref.shape[0]), borderMode=cv2.BORDER_REFLECT)
    uv_ref = np.array([[80.0, 60.0], [160.0, 120.0], [230.0, 170.0]])
    expected = cv2.perspectiveTransform(uv_ref.reshape(-1, 1, 2), H).reshape(-1, 2)
    found = transfer_query_pixels(ref, uv_ref, img)
    assert np.linalg.norm(found - expected, axis=1).max() < 2.0
    with pytest.raises(QueryPointError, match=r"feature matches|no ORB features"):
        transfer_query_pixels(ref, uv_ref, np.full_like(ref, 128))


def test_query_pixels_from_json_and_cli(tmp_path):
    path = tmp_path / "points.json"
    path.write_text('{"points": [[10, 20], [30.5, 40]]}')
    np.testing.assert_allclose(load_query_pixels(path), [[10, 20], [30.5, 40]])
    np.testing.assert_allclose(parse_query_pixels("10,20; 30.5,40"), [[10, 20], [30.5, 40]])
    path.write_text('{"points": [[10, 20, 3]]}')
    with pytest.raises(QueryPointError, match=r"points\.json: points"):
        load_query_pixels(path)
    with pytest.raises(QueryPointError, match="expected"):
        parse_query_pixels("10;20")


def test_cotracker_needs_its_checkpoint_on_disk(tmp_path):
    with pytest.raises(FileNotFoundError, match="never fetched at run time"):
        CoTrackerOnline(tmp_path / "scaled_online.pth")
    # With a checkpoint on disk but no ``cotracker`` package (it is not on PyPI), the error names it.
    pytest.importorskip("torch")
    if importlib.util.find_spec("cotracker") is None:
        (tmp_path / "scaled_online.pth").write_bytes(b"")
        with pytest.raises(ImportError, match="'cotracker' package"):
            CoTrackerOnline(tmp_path / "scaled_online.pth")


# Seeds the tracker's settings were not tuned on (benchmarks/diag_live_flow.py ran 1000-1004 for that).
HELD_OUT_SEEDS = (1005, 1006, 1007)


@functools.cache
def _live_flow_against_truth(seeds: tuple[int, ...] = HELD_OUT_SEEDS, steps: int = 40) -> tuple[float, float]:
    """Median position error while both see a point, and indicator agreement, of ``perception="live"``
    over scripted-oracle spray episodes (pooled over ``seeds``)."""
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
    from lerobot_egoavflow.sim.oracle import ScriptedOracle
    from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

    env = EgoAVFlowEnv("spray", pixels=False, perception="live", arm="widowx_ai")
    oracle = ScriptedOracle(env, "oracle")
    errors, agree, total = [], 0, 0
    for seed in seeds:
        obs, _ = env.reset(seed=seed, options=oracle.reset_options())
        oracle.reset()
        for _ in range(steps):
            truth = transform_points(T_MARKER_WORLD, env.task_spec.points_world(env.object_pose_world()))
            visible = env._last_visible
            live_seen = obs["flow"][:, 3] > 0.5
            agree += int((live_seen == visible).sum())
            total += len(visible)
            both = live_seen & visible
            errors += list(np.linalg.norm(obs["flow"][both, :3] - truth[both], axis=1))
            obs, _, terminated, truncated, _ = env.step(oracle.act())
            if terminated or truncated:
                break
    return float(np.median(errors)), agree / total


@pytest.mark.slow
def test_live_flow_meets_the_accuracy_targets_against_the_simulation_truth():
    """Issue 20's accuracy targets on seeds the tracker was not tuned on: median error under 1 cm while
    both see a point (measured 5.2 mm), and indicators agreeing on at least 95 % of the point-steps
    (measured 96.0 %; 94.3 % before the tracker masked the arms)."""
    median, agreement = _live_flow_against_truth()
    print(f"live flow: median {median * 1000:.1f} mm, agreement {agreement:.1%}")
    assert median < 0.01
    assert agreement >= 0.95


def test_a_carried_point_is_found_again_where_the_gripper_took_it():
    """A textured plane moves with the closed gripper (3 cm per tick); the point is hidden on the second
    moving tick (a nearer surface) and seen again on the third at its true position."""
    tex = _texture(480, 640)
    img0 = cv2.resize(tex, (CAMERA.width, CAMERA.height))
    depth = np.full((CAMERA.height, CAMERA.width), 0.6)
    cam = np.eye(4)
    uv = np.array([[160.0, 120.0]])
    flow = LiveFlow.from_pixels(CAMERA, uv, img0, depth, cam)
    p0 = flow.points[0].copy()

    def gripper(dx_m: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = p0 + np.array([dx_m, 0.05, 0.0])  # 5 cm beside the point
        return T

    def image(dx_m: float) -> np.ndarray:
        return _shift(img0, CAMERA.fx * dx_m / 0.6, 0.0)

    flow.step(img0, depth, cam, gripper(0.0))  # the gripper closes ...
    assert not flow.carried.any()
    flow.step(img0, depth, cam, gripper(0.0))  # ... and stays closed: the point near it is carried
    assert flow.carried.tolist() == [True]
    out = flow.step(image(0.03), depth, cam, gripper(0.03))
    assert out[0, 3] == 1.0
    np.testing.assert_allclose(out[0, :3], p0 + np.array([0.03, 0, 0]), atol=2e-3)
    hidden = depth.copy()
    hidden[100:141, 170:231] = 0.45  # a nearer surface over where the point is now
    out = flow.step(image(0.06), hidden, cam, gripper(0.06))
    assert out[0, 3] == 0.0
    np.testing.assert_allclose(out[0, :3], p0 + np.array([0.03, 0, 0]), atol=2e-3)  # last valid
    out = flow.step(image(0.09), depth, cam, gripper(0.09))
    assert out[0, 3] == 1.0 and flow.hypothesis[0] == MOTIONS.index("gripper")
    np.testing.assert_allclose(out[0, :3], p0 + np.array([0.09, 0, 0]), atol=2e-3)
    flow.step(image(0.09), depth, cam, None)  # the gripper opens: nothing is carried
    assert not flow.carried.any()


@pytest.mark.slow  # builds and steps the MuJoCo task env (~16 s)
def test_live_perception_state_and_camera_pose_match_the_simulation():
    """FK + hand-eye (identity: the sim's camera body is the optical frame) against MuJoCo's own poses."""
    from lerobot_egoavflow.perception.live_perception import GRIPPER_FRAME_OFFSET_M, LivePerception
    from lerobot_egoavflow.robots.kinematics import RobotKinematics
    from lerobot_egoavflow.sim import egoavflow_env
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
    from lerobot_egoavflow.sim.oracle import ScriptedOracle

    assert egoavflow_env.GRIPPER_FRAME_OFFSET_M == GRIPPER_FRAME_OFFSET_M
    env = EgoAVFlowEnv("spray", pixels=False)
    oracle = ScriptedOracle(env, "oracle")
    env.reset(seed=1000, options=oracle.reset_options())
    oracle.reset()
    for _ in range(3):
        obs, *_ = env.step(oracle.act())
    data = env.scene.data
    perception = LivePerception(
        env.camera,
        RobotKinematics(env.wx.config),
        RobotKinematics(env.z1.config),
        env.wx.T_marker_base,
        env.z1.T_marker_base,
        np.eye(4),
    )
    rgb, depth, _ = env._ego.render(data, env.T_world_cam(), env.z1.camera_housing_body)
    q_z1, q_wx = data.qpos[env.z1.qpos_adr], data.qpos[env.wx.qpos_adr]
    uv, _ = env.camera.project(
        transform_points(np.linalg.inv(env.T_world_cam()), env.object_pose_world()[None, :3, 3])
    )
    with pytest.raises(RuntimeError, match="before start"):
        perception.step(rgb, depth, q_z1, q_wx, float(env._gripper_closed))
    perception.start(uv, rgb, depth, q_z1)
    out = perception.step(rgb, depth, q_z1, q_wx, float(env._gripper_closed))
    np.testing.assert_allclose(out["observation.camera_pose"], obs["camera_pose"], atol=1e-4)
    np.testing.assert_allclose(out["observation.state"], obs["agent_pos"], atol=1e-4)
    assert out["observation.flow"].shape == (1, 4)


@pytest.mark.slow  # builds and steps the MuJoCo task env (~16 s)
def test_arm_mask_matches_the_rendered_arms_and_keeps_them_out_of_the_scene_mesh():
    """The Embree mask of both arms' posed URDF meshes against the renderer's own segmentation; fused
    masked depth leaves (almost) no surface on the arms, unmasked depth does."""
    from lerobot_egoavflow.perception.live_scene import LiveSceneConfig, LiveSceneMesh, robot_mask
    from lerobot_egoavflow.robots.kinematics import RobotKinematics
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
    from lerobot_egoavflow.sim.oracle import ScriptedOracle
    from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

    env = EgoAVFlowEnv("spray", pixels=False)
    oracle = ScriptedOracle(env, "oracle")
    env.reset(seed=1000, options=oracle.reset_options())
    oracle.reset()
    for _ in range(7):  # the WidowX reaches into the view (a seventh of the image is arm)
        env.step(oracle.act())
    data, model = env.scene.data, env.scene.model
    T_world_cam = env.T_world_cam()
    T_marker_cam = T_MARKER_WORLD @ T_world_cam
    _, depth, geom = env._ego.render(data, T_world_cam, env.z1.camera_housing_body)
    arm_bodies = np.concatenate([env.wx.bodies, env.z1.bodies])
    truth = (geom >= 0) & np.isin(model.geom_bodyid[np.maximum(geom, 0)], arm_bodies)
    assert truth.mean() > 0.05  # the arms are in view
    meshes = [
        RobotKinematics(arm.config).posed_mesh(data.qpos[arm.qpos_adr], arm.T_marker_base)[0]
        for arm in (env.wx, env.z1)
    ]
    mask = robot_mask(meshes, env.camera, T_marker_cam, depth, dilate_px=0)
    iou = (mask & truth).sum() / (mask | truth).sum()
    assert iou > 0.8, iou
    # The rig's mask meshes (RigSession): the visuals' convex cover masks what the visuals mask, and
    # little more.
    cover = [
        RobotKinematics(arm.config, mesh="planning").posed_mesh(data.qpos[arm.qpos_adr], arm.T_marker_base)[0]
        for arm in (env.wx, env.z1)
    ]
    cover_mask = robot_mask(cover, env.camera, T_marker_cam, depth, dilate_px=0)
    cover_iou = (cover_mask & truth).sum() / (cover_mask | truth).sum()
    print(f"arm mask IoU: visuals {iou:.3f}, their cover {cover_iou:.3f}")
    assert (mask & cover_mask).sum() >= 0.99 * mask.sum()
    assert cover_iou > 0.75, cover_iou
    cfg = LiveSceneConfig(integrate_every=1)
    masked, unmasked = LiveSceneMesh(env.camera, cfg), LiveSceneMesh(env.camera, cfg)
    masked.update(depth, T_marker_cam, meshes)
    unmasked.update(depth, T_marker_cam, [])
    arms = trimesh.util.concatenate(meshes)

    arm_surface = cKDTree(trimesh.sample.sample_surface(arms, 50000, seed=0)[0])

    def on_arms(mesh) -> float:
        return float(np.mean(arm_surface.query(mesh.vertices)[0] < 0.01))

    assert on_arms(unmasked.mesh()) > 0.01
    assert on_arms(masked.mesh()) < 0.2 * on_arms(unmasked.mesh())


def test_a_lost_carried_point_is_found_again_where_the_objects_rigid_pose_puts_it():
    """Four points near the corners of a textured square (0.6 m, before a wall at 0.9 m) carried by the
    closed gripper (3 cm per tick), the square turning 4 degrees a tick in the grasp: the fourth point,
    hidden for a tick, is found again on the next where the rigid pose fitted to the other three puts it,
    within 2 mm. Without that rule, where the gripper's motion and the other points' shift take it, it
    is not found within 5 mm."""
    tex = cv2.resize(_texture(480, 640), (CAMERA.width, CAMERA.height))
    depth = np.full((CAMERA.height, CAMERA.width), 0.9, dtype=np.float32)
    depth[92:149, 132:189] = 0.6  # the square, 57 px wide
    cam = np.eye(4)
    centre = np.array([160.0, 120.0])
    uv0 = centre + np.array([[-25.0, -25.0], [25.0, -25.0], [-25.0, 25.0], [25.0, 25.0]])

    def moved(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The image, the depth and the points' pixels after ``k`` ticks."""
        M = cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), 4.0 * k, 1.0)
        M[0, 2] += CAMERA.fx * 0.03 * k / 0.6
        size = tex.shape[::-1]
        image = cv2.warpAffine(tex, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        moved_depth = cv2.warpAffine(depth, M, size, flags=cv2.INTER_NEAREST, borderValue=0.9)
        return image, moved_depth, uv0 @ M[:, :2].T + M[:, 2]

    def gripper(k: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = CAMERA.unproject(centre, 0.6) + np.array([0.03 * k, 0.03, 0.0])
        return T

    for config, rigid in ((LiveFlowConfig(), True), (LiveFlowConfig(rigid_reacquire=False), False)):
        flow = LiveFlow.from_pixels(CAMERA, uv0, tex, depth, cam, config)
        flow.step(tex, depth, cam, gripper(0))  # the gripper closes ...
        flow.step(tex, depth, cam, gripper(0))  # ... and its neighbours are carried
        assert flow.carried.all()
        image, d, uv = moved(1)
        out = flow.step(image, d, cam, gripper(1))
        assert out[:, 3].all()
        image, d, uv = moved(2)
        u, v = np.rint(uv[3]).astype(int)
        d[v - 12 : v + 13, u - 12 : u + 13] = 0.45  # a nearer surface over the fourth point
        out = flow.step(image, d, cam, gripper(2))
        assert out[:, 3].tolist() == [1.0, 1.0, 1.0, 0.0]
        image, d, uv = moved(3)
        out = flow.step(image, d, cam, gripper(3))
        assert out[:3, 3].all()
        np.testing.assert_allclose(out[:3, :3], CAMERA.unproject(uv[:3], np.full(3, 0.6)), atol=2e-3)
        error = np.linalg.norm(out[3, :3] - CAMERA.unproject(uv[3], 0.6))
        if rigid:
            assert out[3, 3] == 1.0 and error < 2e-3
        else:  # lost, or found where it is not
            assert out[3, 3] == 0.0 or error > 5e-3


@pytest.mark.slow  # builds and steps the MuJoCo task env with live perception (~25 s)
def test_a_missed_grasp_does_not_carry_the_points_away():
    """The scripted oracle's gripper plan raised 6 cm: the gripper closes above the spray, holding
    nothing (its jaws close fully), and lifts. The tracker is told the gripper holds nothing, so no point
    is taken for carried and the object's flow stays where the object is (it would follow the empty
    gripper up if a closed gripper counted as holding)."""
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
    from lerobot_egoavflow.sim.oracle import ScriptedOracle
    from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

    env = EgoAVFlowEnv("spray", pixels=False, perception="live", arm="widowx_ai")
    oracle = ScriptedOracle(env, "oracle")
    obs, _ = env.reset(seed=1005, options=oracle.reset_options())
    oracle.reset()
    oracle._steps = [(p + np.array([0.0, 0.0, 0.06]), yaw, closed) for p, yaw, closed in oracle._steps]
    k = env.task_spec.n_object_points
    closed_steps = 0
    for _ in range(40):
        obs, _, terminated, truncated, info = env.step(oracle.act())
        assert not info["grasped"]
        assert not env._live.carried.any()
        closed_steps += int(env._gripper_closed > 0.5)
        if terminated or truncated:
            break
    assert closed_steps >= 10  # the empty gripper was closed (and moved) for a good part of the episode
    truth = transform_points(T_MARKER_WORLD, env.task_spec.points_world(env.object_pose_world()))
    error_m = np.linalg.norm(obs["flow"][:k, :3] - truth[:k], axis=1)
    assert np.all(error_m < 0.02), error_m


def _plane_with_a_point() -> tuple[np.ndarray, np.ndarray, LiveFlow, np.ndarray]:
    """A textured plane 0.6 m ahead of a static camera at the marker frame's origin and one point tracked
    at the image centre: the image, the depth, the tracker and the point's position."""
    img0 = cv2.resize(_texture(480, 640), (CAMERA.width, CAMERA.height))
    depth = np.full((CAMERA.height, CAMERA.width), 0.6)
    flow = LiveFlow.from_pixels(CAMERA, np.array([[160.0, 120.0]]), img0, depth, np.eye(4))
    return img0, depth, flow, flow.points[0].copy()


def _beside(p_3: np.ndarray, dx_m: float) -> np.ndarray:
    """A gripper pose 5 cm beside ``p_3``, moved ``dx_m`` along x."""
    T = np.eye(4)
    T[:3, 3] = p_3 + np.array([dx_m, 0.05, 0.0])
    return T


def test_a_second_grasp_moves_points_from_its_own_first_tick():
    """The gripper closes beside a textured plane (twice: the point is carried), opens, moves 30 cm away
    and closes again (holding something else) while the point is hidden, then moves on 3 cm per tick with
    the plane still. The new grasp is judged from its own pose: the point is not near it, so it is not
    carried and is seen where it is (a grasp counted from where the last one ended takes the point for
    carried and loses it)."""
    img0, depth, flow, p0 = _plane_with_a_point()
    cam = np.eye(4)

    def gripper(dx_m: float) -> np.ndarray:
        return _beside(p0, dx_m)

    flow.step(img0, depth, cam, gripper(0.0))
    flow.step(img0, depth, cam, gripper(0.0))
    assert flow.carried.tolist() == [True]
    for _ in range(3):  # open, moving away
        flow.step(img0, depth, cam, None)
    hidden = depth.copy()
    hidden[100:141, 140:181] = 0.45  # a nearer surface over the point
    out = flow.step(img0, hidden, cam, gripper(0.30))
    assert out[0, 3] == 0.0
    for dx_m in (0.33, 0.36):
        out = flow.step(img0, depth, cam, gripper(dx_m))
        assert not flow.carried.any()
        assert out[0, 3] == 1.0
        np.testing.assert_allclose(out[0, :3], p0, atol=2e-3)


def test_an_object_lifted_on_the_tick_after_the_grasp_is_followed():
    """The gripper closes beside a textured plane and lifts it 3 cm on the very next tick, the point hidden
    there, then 3 cm more with the point in view: it was taken for carried on the hidden tick and moved
    with the gripper, so it is found at +6 cm (an estimate left behind on the hidden tick is looked for
    3 cm short, and the point is measured off the plane's true position)."""
    img0, depth, flow, p0 = _plane_with_a_point()
    cam = np.eye(4)

    def gripper(dx_m: float) -> np.ndarray:
        return _beside(p0, dx_m)

    def image(dx_m: float) -> np.ndarray:
        return _shift(img0, CAMERA.fx * dx_m / 0.6, 0.0)

    flow.step(img0, depth, cam, gripper(0.0))  # the grasp
    hidden = depth.copy()
    hidden[90:151, 150:231] = 0.45  # a nearer surface over the point and its neighbourhood
    out = flow.step(image(0.03), hidden, cam, gripper(0.03))
    assert out[0, 3] == 0.0 and flow.carried.tolist() == [True]
    out = flow.step(image(0.06), depth, cam, gripper(0.06))
    assert out[0, 3] == 1.0
    np.testing.assert_allclose(out[0, :3], p0 + np.array([0.06, 0, 0]), atol=2e-3)
