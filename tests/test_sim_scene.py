"""The MuJoCo scene and the ray-cast camera: frames, servos, grasp weld, line of sight, images."""

import mujoco
import numpy as np
import pytest
import torch
from lerobot_egoavflow.conversion.marker_frame import BoardDetector

from lerobot_egoavflow.geometry import (
    D435_COLOR,
    invert_transform,
    make_transform,
    rotation_angle,
    transform_points,
)
from lerobot_egoavflow.robots.config import WIDOWX_250S, WIDOWX_AI, Z1_D435
from lerobot_egoavflow.robots.kinematics import RobotKinematics
from lerobot_egoavflow.sim.camera_render import RayCastCamera, points_in_view, segment_visible
from lerobot_egoavflow.sim.scene import (
    GROUP_COLLISION,
    GROUP_WIDOWX,
    T_MARKER_WORLD,
    T_WORLD_MARKER,
    Fixture,
    Geom,
    ObjectModel,
    SimScene,
    static_scene_mesh,
)
from lerobot_egoavflow.sim.tasks import TASK_NAMES, Task
from lerobot_egoavflow.sim.viewpoints import look_at_world

torch.set_num_threads(1)

BOX = ObjectModel("box", (Geom("box", (0.02, 0.02, 0.02), (0.0, 0.0, 0.02)),), 0.1)
WALL = Fixture("wall", (Geom("box", (0.1, 0.005, 0.1), (0.3, -0.4, 0.1)),))


@pytest.fixture(scope="module")
def scene():
    sc = SimScene((WALL,), (BOX,))
    sc.set_arm_qpos(sc.wx, sc.arm_config.home, sc.arm_config.gripper_range[1])
    sc.set_arm_qpos(sc.z1, Z1_D435.home)
    sc.set_object_pose("box", make_transform(np.eye(3), [0.3, -0.6, 0.0]))
    mujoco.mj_forward(sc.model, sc.data)
    return sc


def test_bases_stand_upright_where_the_marker_calibration_puts_them(scene):
    for arm in (scene.wx, scene.z1):
        np.testing.assert_allclose(arm.T_marker_base, arm.config.T_marker_base, atol=1e-12)
        np.testing.assert_allclose(arm.T_world_base[:3, 2], [0, 0, 1], atol=1e-12)


def test_the_widowx_ai_is_the_default_arm_and_the_wx250s_selectable(scene):
    assert scene.arm_config is WIDOWX_AI and scene.wx.config is WIDOWX_AI
    assert SimScene((), (BOX,), arm="wx250s").wx.config is WIDOWX_250S
    with pytest.raises(ValueError, match="unknown manipulation arm 'z1_d435'"):
        SimScene((), (BOX,), arm="z1_d435")


def test_widowx_ai_meshes_are_seen_and_its_primitives_collide(scene):
    """The STL meshes block lines of sight but touch nothing; the MJCF's capsules and boxes collide but
    no ray cast sees them."""
    m = scene.model
    wx_geoms = np.flatnonzero(np.isin(m.geom_bodyid, scene.wx.bodies))
    meshes = wx_geoms[m.geom_type[wx_geoms] == mujoco.mjtGeom.mjGEOM_MESH]
    assert len(meshes) == 12
    assert np.all(m.geom_group[meshes] == GROUP_WIDOWX)
    assert np.all((m.geom_contype[meshes] == 0) & (m.geom_conaffinity[meshes] == 0))
    primitives = wx_geoms[m.geom_group[wx_geoms] == GROUP_COLLISION]
    assert len(primitives) > 10 and np.all(m.geom_contype[primitives] != 0)
    assert set(wx_geoms) == set(meshes) | set(primitives) | {
        g for g in wx_geoms if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX and m.geom_group[g] == GROUP_WIDOWX
    }
    # A ray across the upper arm (link_3's mesh) from the side hits a WidowX mesh, never a primitive.
    d = mujoco.MjData(m)
    d.qpos[:] = scene.data.qpos
    mujoco.mj_kinematics(m, d)
    link_3 = m.body("wx/link_3")
    centre = d.xpos[link_3.id] + d.xmat[link_3.id].reshape(3, 3) @ np.array([0.13, 0.0, 0.06])
    side = d.xmat[link_3.id].reshape(3, 3)[:, 1]
    origin = centre + 0.3 * side
    from lerobot_egoavflow.sim.camera_render import segment_blockers

    hit = segment_blockers(m, d, origin, (centre - 0.3 * side)[None])[0]
    assert hit >= 0 and m.geom_group[hit] == GROUP_WIDOWX and m.geom_bodyid[hit] == link_3.id
    assert m.geom_type[hit] == mujoco.mjtGeom.mjGEOM_MESH


@pytest.mark.parametrize("config", [WIDOWX_AI, WIDOWX_250S, Z1_D435], ids=lambda c: c.name)
def test_mujoco_links_match_the_robots_kinematics(scene, config):
    """The attached URDF / MJCF in MuJoCo and pytorch-kinematics agree on the tool / camera frame."""
    if config is WIDOWX_250S:
        scene = SimScene((WALL,), (BOX,), arm="wx250s")
    arm = scene.z1 if config is Z1_D435 else scene.wx
    kin = RobotKinematics(config)
    d = mujoco.MjData(scene.model)
    q = kin.random_joints(5, np.random.default_rng(0), margin=0.1)
    for qi in q:
        d.qpos[arm.qpos_adr] = qi
        mujoco.mj_kinematics(scene.model, d)
        body = arm.camera_body if config.camera_link else arm.tool_body
        T_mj = scene.body_pose(body, d)
        T_pk = arm.T_world_base @ kin.forward(qi)[0]
        np.testing.assert_allclose(T_mj[:3, 3], T_pk[:3, 3], atol=1e-6)
        assert rotation_angle(T_mj[:3, :3], T_pk[:3, :3]) < 1e-6


def test_servos_reach_their_targets_within_one_control_step():
    sc = SimScene((), (BOX,))
    sc.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    wx = sc.arm_config
    sc.set_arm_qpos(sc.wx, wx.home, wx.gripper_range[1])
    sc.set_arm_qpos(sc.z1, Z1_D435.home)
    rng = np.random.default_rng(1)
    for _ in range(4):
        q_wx = np.clip(sc.arm_qpos(sc.wx) + rng.uniform(-0.7, 0.7, 6), wx.lower + 0.3, wx.upper - 0.3)
        q_z1 = np.clip(
            sc.arm_qpos(sc.z1) + rng.uniform(-0.7, 0.7, 6), Z1_D435.lower + 0.3, Z1_D435.upper - 0.3
        )
        sc.data.ctrl[sc.wx.actuators] = q_wx
        sc.data.ctrl[sc.z1.actuators] = q_z1
        mujoco.mj_step(sc.model, sc.data, nstep=125)
        assert np.abs(sc.arm_qpos(sc.wx) - q_wx).max() < 2e-3
        assert np.abs(sc.arm_qpos(sc.z1) - q_z1).max() < 2e-3


def test_weld_grasp_holds_the_object_where_it_was_and_releases_it():
    sc = SimScene((), (BOX,))
    q = np.array([0.0, 0.2, 0.3, 0.0, -0.5, 0.0])
    sc.set_arm_qpos(sc.wx, q, 0.03)
    sc.set_arm_qpos(sc.z1, Z1_D435.home)
    mujoco.mj_forward(sc.model, sc.data)
    T_tool = sc.body_pose(sc.wx.tool_body)
    sc.set_object_pose("box", T_tool @ make_transform(np.eye(3), [0.0, 0.0, -0.02]))
    mujoco.mj_forward(sc.model, sc.data)
    T_tool_obj = invert_transform(T_tool) @ sc.object_pose("box")
    sc.engage_grasp("box")
    mujoco.mj_step(sc.model, sc.data, nstep=50)
    assert sc.grasped("box")
    for dq in ([0.4, 0, 0, 0, 0, 0], [0.4, -0.2, 0.1, 0.3, 0.2, 0.5]):
        sc.data.ctrl[sc.wx.actuators] = q + np.array(dq)
        mujoco.mj_step(sc.model, sc.data, nstep=250)
        T_now = invert_transform(sc.body_pose(sc.wx.tool_body)) @ sc.object_pose("box")
        assert np.linalg.norm(T_now[:3, 3] - T_tool_obj[:3, 3]) < 2e-3  # rides along within 2 mm
    z_held = sc.object_pose("box")[2, 3]
    sc.release_grasp("box")
    mujoco.mj_step(sc.model, sc.data, nstep=250)
    assert sc.object_pose("box")[2, 3] < z_held - 0.05  # it falls once released


def test_segment_visible_agrees_with_single_rays_and_known_occlusions(scene):
    """mj_multiRay segment tests against mj_ray one by one, and points with an obvious answer."""
    origin = np.array([0.3, -0.7, 0.1])  # in front of the wall (y = -0.4), level with it
    points = np.array(
        [
            [0.3, -0.2, 0.1],  # behind the wall: hidden
            [0.3, -0.5, 0.1],  # in front of the wall: seen
            [0.3, -0.405 - 0.001, 0.1],  # on the wall's near face: seen (its own surface)
            [0.3, -0.395 + 0.001, 0.1],  # on the far face: the wall itself hides it
            [0.6, -0.2, 0.1],  # beside the wall: seen
        ]
    )
    vis = segment_visible(scene.model, scene.data, origin, points)
    np.testing.assert_array_equal(vis, [False, True, True, False, True])
    geomid = np.zeros(1, dtype=np.int32)
    for p, v in zip(points, vis, strict=True):
        vec = p - origin
        dist = mujoco.mj_ray(scene.model, scene.data, origin, vec, None, 1, -1, geomid)
        assert v == (dist < 0 or dist * np.linalg.norm(vec) >= np.linalg.norm(vec) - 0.01)


def test_points_in_view_is_the_pinhole_in_image_test():
    T_world_cam = look_at_world(np.array([0.0, -0.5, 0.5]), np.array([0.0, 0.0, 0.0]))
    rng = np.random.default_rng(0)
    points = rng.uniform([-0.6, -0.5, -0.2], [0.6, 0.8, 0.4], size=(500, 3))
    p_cam = (points - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    uv, z = D435_COLOR.project(p_cam)
    expected = (z > 0) & D435_COLOR.in_image(uv)
    np.testing.assert_array_equal(points_in_view(points, T_world_cam), expected)
    assert 0 < expected.sum() < len(points)


def test_depth_is_planar_distance_to_the_table():
    sc = SimScene((), (BOX,), robots=False)
    mujoco.mj_forward(sc.model, sc.data)
    cam = D435_COLOR.scaled(0.125)
    height = 0.3
    T_world_cam = make_transform(np.diag([1.0, -1.0, -1.0]), [-0.3, -0.5, height])  # looking straight down
    rgb, depth, geomid = RayCastCamera(sc.model, cam).render(sc.data, T_world_cam)
    assert rgb.shape == (cam.height, cam.width, 3) and rgb.dtype == np.uint8
    assert np.all(geomid == sc.table_geom)
    np.testing.assert_allclose(depth, height, atol=1e-5)


def test_rendered_board_is_detected_at_its_true_pose():
    """Ray-cast colour with the printed board composited: OpenCV finds the board where it is."""
    sc = SimScene((), (BOX,), robots=False)
    mujoco.mj_forward(sc.model, sc.data)
    T_world_cam = look_at_world(np.array([0.1, 0.25, 0.45]), np.array([0.078, -0.13, 0.0]))
    renderer = RayCastCamera(
        sc.model,
        D435_COLOR,
        board=sc.board,
        board_geom=sc.board_geom,
        table_geom=sc.table_geom,
        T_world_marker=T_WORLD_MARKER,
    )
    rgb, _, _ = renderer.render(sc.data, T_world_cam)
    detection = BoardDetector(sc.board, D435_COLOR).detect(rgb)
    assert detection is not None and detection.n_corners >= 6
    T_cam_marker = invert_transform(T_world_cam) @ T_WORLD_MARKER
    assert np.linalg.norm(detection.T_cam_marker[:3, 3] - T_cam_marker[:3, 3]) < 0.005
    assert np.degrees(rotation_angle(detection.T_cam_marker[:3, :3], T_cam_marker[:3, :3])) < 1.0


@pytest.mark.parametrize("name", TASK_NAMES)
def test_task_starts_inside_the_start_fixture_and_the_goal_test_accepts_the_goal_slot(name):
    task = Task(name)
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = task.sample_start(rng)
        assert task.start_slot.contains(T[:3, 3])
        assert not task.object_at_goal(T)
    assert task.object_at_goal(task.goal_slot.T_world_slot)
    tilted = task.goal_slot.T_world_slot @ make_transform(
        np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]), np.zeros(3)
    )
    assert not task.object_at_goal(tilted)  # lying on its side is not placed
    assert task.points_world(T).shape == (task.n_points, 3) and task.n_points == 6


def test_static_scene_mesh_blocks_the_rays_the_simulator_blocks():
    """The exported environment mesh (marker frame) and MuJoCo agree on what occludes what."""
    task = Task("spray")
    mesh = static_scene_mesh(task.fixtures)
    sc = SimScene(task.fixtures, (task.object.model,), robots=False)
    mujoco.mj_forward(sc.model, sc.data)
    rng = np.random.default_rng(0)
    origins = rng.uniform([-0.5, -0.8, 0.05], [0.5, 0.3, 0.5], size=(200, 3))
    targets = rng.uniform([-0.45, -0.4, 0.005], [0.5, 0.1, 0.25], size=(200, 3))
    sim = np.array(
        [
            segment_visible(sc.model, sc.data, o, t[None], surface_eps=0.0)[0]
            for o, t in zip(origins, targets, strict=True)
        ]
    )
    o_m, t_m = (transform_points(T_MARKER_WORLD, x) for x in (origins, targets))
    hits, rays, _ = mesh.ray.intersects_location(o_m, t_m - o_m, multiple_hits=False)
    blocked = np.zeros(len(o_m), dtype=bool)
    for p, r in zip(hits, rays, strict=True):
        blocked[r] |= np.linalg.norm(p - o_m[r]) < np.linalg.norm(t_m[r] - o_m[r]) - 1e-6
    assert 0 < sim.sum() < len(sim)
    assert (sim != ~blocked).mean() < 0.02  # ties at grazing edges aside


def test_spray_shelf_hides_the_bottle_from_above_the_widowx_shoulder():
    """With the camera arm behind the WidowX, the best fixed camera stood above and beside the
    WidowX's shoulder and saw all of the bottle under a shelf board 6 cm over it; under the spray's
    3 cm board 2 of its 4 points are left (below the 0.7 threshold), while a low view along the
    shelf's axis still sees 3. The doll's and toilet paper's fixtures keep the builders' defaults."""
    from lerobot_egoavflow.sim.tasks import crate, drawer, shelf

    task = Task("spray")
    T = task.start_slot.T_world_slot
    points = task.points_world(T)[: task.n_object_points]
    old_shelf, _ = shelf("left", task.object, "start_shelf")  # the 6 cm board
    seen = {}
    for label, fixtures in (("old", (old_shelf, task.fixtures[1])), ("new", task.fixtures)):
        sc = SimScene(fixtures, (task.object.model,), robots=False)
        sc.set_object_pose(task.object.model.name, T)
        mujoco.mj_forward(sc.model, sc.data)
        for view, camera in (
            ("shoulder", np.array([-0.13, 0.46, 0.43])),
            ("low", T[:3, 3] + [0, 0.45, 0.12]),
        ):
            seen[label, view] = int(
                segment_visible(sc.model, sc.data, camera, points, surface_eps=0.01).sum()
            )
    assert seen == {("old", "shoulder"): 4, ("new", "shoulder"): 2, ("old", "low"): 3, ("new", "low"): 3}
    doll, paper = Task("doll"), Task("toilet_paper")
    assert doll.fixtures == (
        drawer("right", doll.object, "start_drawer")[0],
        shelf("left", doll.object, "goal_shelf")[0],
    )
    assert paper.fixtures == (
        crate("left", paper.object, "start_crate")[0],
        shelf("right", paper.object, "goal_shelf")[0],
    )
