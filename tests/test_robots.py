"""Robot models: known FK answers, IK round trips, joint limits, posed meshes, rays and MuJoCo."""

import dataclasses
import importlib.resources
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from trimesh.ray.ray_pyembree import RayMeshIntersector

from lerobot_egoavflow.geometry import rotation_angle, transform_points
from lerobot_egoavflow.robots import (
    DEFAULT_MANIPULATION_ARM,
    MANIPULATION_ARMS,
    WIDOWX_250S,
    WIDOWX_AI,
    Z1_D435,
    IKConfig,
    RobotConfig,
    RobotKinematics,
    get_robot_config,
)

torch.set_num_threads(1)
ROBOTS = [WIDOWX_AI, WIDOWX_250S, Z1_D435]
# The links each finger joint moves, per arm with a gripper (left, right).
FINGER_LINKS = {
    "wx250s": ("left_finger_link", "right_finger_link"),
    "widowx_ai": ("carriage_left", "carriage_right"),
}


@pytest.fixture(scope="module", params=ROBOTS, ids=lambda c: c.name)
def kin(request) -> RobotKinematics:
    return RobotKinematics(request.param)


@pytest.fixture(scope="module")
def widowx() -> RobotKinematics:
    return RobotKinematics(WIDOWX_250S)


@pytest.fixture(scope="module")
def widowx_ai() -> RobotKinematics:
    return RobotKinematics(WIDOWX_AI)


# ---------------------------------------------------------------- elementary transforms, by hand
def _rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


def _trans(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


# ---------------------------------------------------------------- forward kinematics
def test_widowx_zero_pose_tool_point(widowx):
    T = widowx.forward(np.zeros((1, 6)))
    assert T.shape == (1, 4, 4)
    np.testing.assert_allclose(T[0, :3, 3], [0.458325, 0.0, 0.36065], atol=1e-6)
    np.testing.assert_allclose(T[0, :3, :3], np.eye(3), atol=1e-6)


def test_widowx_ai_zero_pose_tool_point_from_the_mjcf_numbers(widowx_ai):
    """Joint zero is the folded rest pose; the tool point is the sum of the MJCF's body offsets."""
    T = widowx_ai.forward(np.zeros(6))[0]
    x = 0.02 - 0.264 + 0.245 + 0.06775 + 0.02895 + 0.156
    z = 0.05725 + 0.04625 + 0.06 + 0.0455 - 0.0455
    np.testing.assert_allclose(T[:3, 3], [x, 0.0, z], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)
    # joint_1 turns about +y: a quarter turn stands the upper arm up and carries the elbow overhead.
    T_elbow = widowx_ai.forward(np.array([0.0, np.pi / 2, 0, 0, 0, 0]), link="link_3")[0]
    np.testing.assert_allclose(T_elbow[:3, 3], [0.02, 0.0, 0.05725 + 0.04625 + 0.264], atol=1e-5)


def test_widowx_ai_tool_point_is_where_the_fingertips_meet(widowx_ai):
    """With the jaws closed, the tool point lies between the two finger meshes, at their tips."""
    q = widowx_ai.random_joints(3, np.random.default_rng(4))
    closed = WIDOWX_AI.gripper_range[0]
    vertices = widowx_ai.posed_vertices(q, finger_b=closed)
    T_tool = widowx_ai.forward(q, finger_b=closed)
    for side in ("carriage_left", "carriage_right"):
        sel = widowx_ai.vertex_link_index == widowx_ai.link_names.index(side)
        local = transform_points(np.linalg.inv(T_tool), vertices[:, sel])  # finger points in the tool frame
        np.testing.assert_allclose(local[..., 0].max(axis=1), 0.0, atol=1.5e-3)  # tips reach the tool plane
        assert np.all(np.abs(local[..., 1]).min(axis=1) < 1.5e-3)  # the inner faces touch the centre line
        assert np.all(np.abs(local[..., 1]).max(axis=1) > 0.02)  # each finger on its own side
    centre_y = [
        transform_points(np.linalg.inv(T_tool), vertices[:, widowx_ai.vertex_link_index == i])[..., 1].mean()
        for i in (widowx_ai.link_names.index("carriage_left"), widowx_ai.link_names.index("carriage_right"))
    ]
    assert centre_y[0] > 0.01 and centre_y[1] < -0.01


def test_widowx_ai_fingers_follow_the_gripper_command(widowx_ai):
    closed, opened = WIDOWX_AI.gripper_range
    frames = widowx_ai.forward_all(np.zeros((2, 6)), finger_b=np.array([closed, opened]))
    # Each carriage starts 23 mm off the centre line and slides outwards by its joint value.
    np.testing.assert_allclose(frames["carriage_left"][:, 1, 3], [0.023 + closed, 0.023 + opened], atol=1e-9)
    np.testing.assert_allclose(
        frames["carriage_right"][:, 1, 3], [-0.023 - closed, -0.023 - opened], atol=1e-9
    )
    np.testing.assert_allclose(WIDOWX_AI.finger_position([1.0, 0.0]), [closed, opened])


def test_widowx_ai_meshes_are_the_vendor_stls(widowx_ai):
    """The posed mesh is the MJCF's visual geometry: every STL it names, at full resolution."""
    import trimesh

    mjcf_dir = WIDOWX_AI.mjcf_path.parent
    used = ["base_link", "link_1", "link_2", "link_3", "link_4", "link_5", "link_6", "camera_mount_d405"]
    used += ["carriage_left", "gripper_left", "carriage_right", "gripper_right"]
    n_faces = sum(len(trimesh.load(mjcf_dir / f"{name}.stl", force="mesh").faces) for name in used)
    assert len(widowx_ai.faces) == n_faces + 12  # plus the camera housing, a box in the MJCF
    assert WIDOWX_AI.mjcf_path.is_relative_to(Path(str(importlib.resources.files("trossen_arm_sim"))))
    assert WIDOWX_AI.model_files()[0] == WIDOWX_AI.mjcf_path and len(WIDOWX_AI.model_files()) > 10


@pytest.fixture(scope="module")
def widowx_ai_planning() -> RobotKinematics:
    return RobotKinematics(WIDOWX_AI, mesh="planning")


@pytest.mark.parametrize("cfg", [WIDOWX_250S, Z1_D435], ids=lambda c: c.name)
def test_planning_mesh_of_box_and_cylinder_arms_is_their_visual_mesh(cfg):
    """URDF boxes and cylinders are cheap already: kept exactly (a saved policy's reward is unchanged)."""
    visual, planning = RobotKinematics(cfg), RobotKinematics(cfg, mesh="planning")
    np.testing.assert_array_equal(planning.faces, visual.faces)
    np.testing.assert_array_equal(planning.link_vertices, visual.link_vertices)
    with pytest.raises(ValueError, match="mesh must be one of"):
        RobotKinematics(cfg, mesh="decimated")


def test_widowx_ai_planning_mesh_covers_every_stl_and_is_cheap(widowx_ai, widowx_ai_planning):
    """Every vertex of every STL visual lies inside its convex cover (so every surface point does),
    with under a twentieth of the triangles."""
    from lerobot_egoavflow.robots.planning_mesh import convex_cover, inside_cover

    cfg = widowx_ai_planning.planning_mesh_config
    for (link, stl), (cover_link, cover) in zip(
        widowx_ai.primitive_meshes, widowx_ai_planning.primitive_meshes, strict=True
    ):
        assert link == cover_link
        if len(stl.faces) <= cfg.max_exact_faces:
            assert cover is stl or len(cover.faces) == len(stl.faces)  # the camera housing box
            continue
        pieces = convex_cover(stl, cfg)
        assert inside_cover(stl.vertices, pieces, cfg.tolerance_m).all(), link
        # The triangle mesh of the pieces is the same polytopes: its vertices lie on their planes.
        assert inside_cover(cover.vertices, pieces, 1e-6).all(), link
    assert len(widowx_ai_planning.faces) * 20 < len(widowx_ai.faces)


def test_widowx_ai_planning_mesh_blocks_every_ray_the_stls_block(widowx_ai, widowx_ai_planning):
    """Rays from cameras around the posed arm: none the STL meshes block passes the planning mesh,
    and at least 99 % of all rays agree (measured 99.5 %, benchmarks/bench_reward.py --arm-mesh)."""
    from lerobot_egoavflow.robots.planning_mesh import ray_agreement

    rng = np.random.default_rng(3)
    q = widowx_ai.random_joints(3, rng, margin=0.2)
    stats = ray_agreement(widowx_ai, widowx_ai_planning, q, rng, cameras_per_pose=2)
    assert stats["missed"] == 0 and stats["rays_hit"] > 1000
    assert stats["agreement"] >= 0.99


def test_z1_camera_at_home_matches_hand_derivation():
    """Compose the table's joints by hand (independent of any URDF parser) and compare."""
    q1, q2, q3, q4, q5, q6 = Z1_D435.home_qpos
    T_base_cam = (
        _trans(0, 0, 0.0585) @ _rot("z", q1)
        @ _trans(0, 0, 0.045) @ _rot("y", q2)
        @ _trans(-0.35, 0, 0) @ _rot("y", q3)
        @ _trans(0.218, 0, 0.057) @ _rot("y", q4)
        @ _trans(0.07, 0, 0) @ _rot("z", q5)
        @ _trans(0.0492, 0, 0) @ _rot("x", q6)
        @ _trans(0.15, 0, 0.05) @ _trans(0.025, 0, 0)
        @ _rot("z", -math.pi / 2) @ _rot("y", 0.0) @ _rot("x", -math.pi / 2)
    )  # fmt: skip
    # The home pose is planar (q1 = q5 = q6 = 0): the same position follows from the cumulative pitch.
    x, z, pitch = 0.0, 0.0585 + 0.045, 0.0
    segments = [((-0.35, 0), q2), ((0.218, 0.057), q3), ((0.07, 0), q4), ((0.0492 + 0.15 + 0.025, 0.05), 0)]
    for (a, c), dq in segments:
        pitch += dq
        x += a * math.cos(pitch) + c * math.sin(pitch)
        z += -a * math.sin(pitch) + c * math.cos(pitch)
    np.testing.assert_allclose(T_base_cam[:3, 3], [x, 0.0, z], atol=1e-12)
    # Optical frame: z (forward) along link06's x, x (right) along -y of the base.
    np.testing.assert_allclose(T_base_cam[:3, 2], [math.cos(pitch), 0, -math.sin(pitch)], atol=1e-12)
    np.testing.assert_allclose(T_base_cam[:3, 0], [0, -1, 0], atol=1e-12)

    T = RobotKinematics(Z1_D435).forward(np.asarray(Z1_D435.home_qpos))
    np.testing.assert_allclose(T[0], T_base_cam, atol=1e-6)


def test_forward_all_and_batched_forward_agree(kin):
    q = kin.random_joints(7, np.random.default_rng(3))
    frames = kin.forward_all(q)
    assert set(frames) == set(kin.link_names)
    np.testing.assert_allclose(frames[kin.config.tool_link], kin.forward(q), atol=1e-12)
    for i in range(len(q)):
        np.testing.assert_allclose(kin.forward(q[i])[0], frames[kin.config.tool_link][i], atol=1e-12)
    with pytest.raises(ValueError, match="q must be"):
        kin.forward(np.zeros((2, 5)))
    with pytest.raises(KeyError, match="no link"):
        kin.forward(q, link="nope")


# ---------------------------------------------------------------- inverse kinematics
def test_ik_round_trip_1000_random_reachable_poses(kin):
    cfg = kin.config
    _, T_goal = kin.reachable_random_poses(1000, np.random.default_rng(11))
    result = kin.inverse(T_goal)  # starts from the home pose plus random restarts, not from q_true
    assert result.q.shape == (1000, cfg.dof)
    assert result.converged.mean() >= 0.99, result.converged.mean()
    assert np.all(result.q >= cfg.lower) and np.all(result.q <= cfg.upper)
    # Every converged answer is verified by FK, independently of the solver's own report.
    T_sol = kin.forward(result.q)
    pos_err = np.linalg.norm(T_sol[:, :3, 3] - T_goal[:, :3, 3], axis=-1)
    rot_err = rotation_angle(T_sol[:, :3, :3], T_goal[:, :3, :3])
    ok = result.converged
    assert np.all(pos_err[ok] <= 1e-3) and np.all(rot_err[ok] <= 1e-2)
    np.testing.assert_allclose(result.position_error, pos_err, atol=1e-9)
    np.testing.assert_allclose(result.rotation_error, rot_err, atol=1e-7)
    # A goal flagged as not converged really is off by more than the tolerance.
    assert np.all((pos_err[~ok] > 1e-3) | (rot_err[~ok] > 1e-2))


def test_ik_restarts_draw_from_the_generator_given():
    """Without a generator the restarts continue the instance's stream (a second call differs); with
    one seeded like the instance, a solve repeats the instance's first exactly."""
    kin = RobotKinematics(WIDOWX_250S)
    _, T_goal = kin.reachable_random_poses(30, np.random.default_rng(4))
    first = kin.inverse(T_goal)  # no warm start: every round restarts at random
    second = kin.inverse(T_goal)
    assert not np.array_equal(first.q, second.q)  # the restarts matter for these goals
    for _ in range(2):
        repeat = kin.inverse(T_goal, rng=np.random.default_rng(kin.ik_config.seed))
        np.testing.assert_array_equal(repeat.q, first.q)
        np.testing.assert_array_equal(repeat.converged, first.converged)


def test_ik_warm_start_follows_a_trajectory(kin):
    """In a control loop the previous solution seeds the next: solutions stay on the same branch."""
    rng = np.random.default_rng(5)
    lo, hi = kin.config.lower + 0.4, kin.config.upper - 0.4
    a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
    q_path = a + np.linspace(0, 1, 24)[:, None] * (b - a)
    T_path = kin.forward(q_path)
    q_prev = np.concatenate([q_path[:1], q_path[:-1]])  # each goal seeded by the step before it
    result = kin.inverse(T_path, q_init_bd=q_prev)
    assert result.converged.all()
    # The answer is the nearby solution, not another IK branch (branches differ by radians; within
    # the 1 mm / 0.01 rad tolerance the joints may still differ by a few hundredths).
    np.testing.assert_allclose(result.q, q_path, atol=0.2)


def test_ik_reports_unreachable_goals(kin):
    cfg = kin.config
    _, T_goal = kin.reachable_random_poses(6, np.random.default_rng(2))
    T_goal[:3, :3, 3] += np.array([2.0, 0.0, 0.0])  # 2 m away: beyond any configuration
    # Just past full stretch but inside the cheap reach bound, so the solver itself has to fail.
    centre, radius = kin.reach_bound()
    T_stretch = np.eye(4)
    T_stretch[:3, 3] = centre + np.array([0.99 * radius, 0.0, 0.0])
    result = kin.inverse(np.concatenate([T_goal, T_stretch[None]]))
    assert not result.converged[:3].any()
    assert np.all(result.position_error[:3] > 1.0)
    assert result.converged[3:6].all()  # the reachable goals in the same batch are still solved
    assert not result.converged[6] and result.position_error[6] > 1e-3
    assert np.all(result.q >= cfg.lower) and np.all(result.q <= cfg.upper)


def test_ik_to_another_link_and_bad_goals(widowx):
    _, T_goal = widowx.reachable_random_poses(20, np.random.default_rng(8), link="gripper_link")
    result = widowx.inverse(T_goal, link="gripper_link")
    assert result.converged.mean() >= 0.95
    T_sol = widowx.forward(result.q, link="gripper_link")
    np.testing.assert_allclose(T_sol[result.converged, :3, 3], T_goal[result.converged, :3, 3], atol=1e-3)
    with pytest.raises(ValueError, match="NaN"):
        widowx.inverse(np.full((1, 4, 4), np.nan))
    sheared = T_goal[:2].copy()
    sheared[1, 0, 1] += 0.1
    with pytest.raises(ValueError, match=r"goals \[1\] are not rigid"):
        widowx.inverse(sheared)
    with pytest.raises(ValueError, match="initial configs"):
        widowx.inverse(T_goal[:3], q_init_bd=np.zeros((2, 6)))


def test_ik_never_leaves_the_joint_limits(widowx):
    """Goals made with the elbow beyond its limit: answers stay inside, and "converged" is verified."""
    cfg = widowx.config
    q = widowx.random_joints(200, np.random.default_rng(4))
    q[:, 2] = cfg.lower[2] - 0.4  # elbow 0.4 rad past its lower limit
    T_goal = widowx.forward(q)
    result = widowx.inverse(T_goal)
    assert np.all(result.q >= cfg.lower) and np.all(result.q <= cfg.upper)
    T_sol = widowx.forward(result.q)
    ok = result.converged
    assert np.all(np.linalg.norm(T_sol[ok, :3, 3] - T_goal[ok, :3, 3], axis=-1) <= 1e-3)
    assert np.all(rotation_angle(T_sol[ok, :3, :3], T_goal[ok, :3, :3]) <= 1e-2)
    assert 0 < ok.sum() < len(q)  # some poses have another in-limit solution, some have none


# ---------------------------------------------------------------- posed meshes and rays
def test_posed_vertices_follow_fk(kin):
    q = kin.random_joints(5, np.random.default_rng(9))
    vertices = kin.posed_vertices(q)
    assert vertices.shape == (5, len(kin.link_vertices), 3)
    assert kin.faces.max() < vertices.shape[1] and kin.faces.shape[1] == 3
    frames = kin.forward_all(q)
    for link_idx in np.unique(kin.vertex_link_index):
        name = kin.link_names[link_idx]
        sel = kin.vertex_link_index == link_idx
        expected = transform_points(frames[name], np.broadcast_to(kin.link_vertices[sel], (5, sel.sum(), 3)))
        np.testing.assert_allclose(vertices[:, sel], expected, atol=1e-9)
    meshes = kin.posed_mesh(q, T_marker_base=kin.config.T_marker_base)
    np.testing.assert_allclose(
        meshes[2].vertices, transform_points(kin.config.T_marker_base, vertices[2]), atol=1e-9
    )


def test_box_corner_matches_hand_placed_corner(widowx):
    """The upper forearm box's far top corner, from the URDF's numbers, sits where FK puts it."""
    q = widowx.random_joints(3, np.random.default_rng(1))
    corner_link = np.array([0.0775 + 0.195 / 2, 0.02, 0.02])  # box centre + half extents
    T_base_link = widowx.forward(q, link="upper_forearm_link")
    corner_base = transform_points(T_base_link, np.tile(corner_link, (3, 1, 1)))
    vertices = widowx.posed_vertices(q)
    dist = np.linalg.norm(vertices - corner_base, axis=-1).min(axis=1)
    np.testing.assert_allclose(dist, 0.0, atol=1e-9)


def test_posed_arm_blocks_rays_through_its_upper_arm(widowx):
    mesh = widowx.posed_mesh(np.zeros(6))[0]
    assert isinstance(mesh.ray, RayMeshIntersector), "trimesh is not using Embree (embreex missing?)"
    T_base_upper_arm = widowx.forward(np.zeros(6), link="upper_arm_link")[0]
    mid = transform_points(T_base_upper_arm, np.array([0.04975 / 2, 0, 0.125]))  # the box's centre
    origins = mid + np.array([[0, -0.3, 0], [0.15, -0.3, 0]])  # through the arm / 15 cm beside it
    directions = np.tile([0.0, 1.0, 0.0], (2, 1))
    locations, ray_idx, _ = mesh.ray.intersects_location(origins, directions)
    blocked = np.zeros(2, dtype=bool)
    for loc, i in zip(locations, ray_idx, strict=True):
        blocked[i] |= np.linalg.norm(loc - origins[i]) < 0.6  # within the 0.6 m segment
    assert blocked.tolist() == [True, False]
    # The hit is on the box's near face: 0.0225 m (half its width) before the arm's centre line.
    first = locations[ray_idx == 0][np.argmin(np.linalg.norm(locations[ray_idx == 0] - origins[0], axis=-1))]
    np.testing.assert_allclose(first[1], -0.0225, atol=1e-9)


def test_fingers_move_with_the_gripper_command(widowx):
    q = np.zeros((2, 6))
    closed, opened = WIDOWX_250S.gripper_range
    fingers = widowx.forward_all(q, finger_b=np.array([closed, opened]))
    np.testing.assert_allclose(fingers["left_finger_link"][:, 1, 3], [closed, opened], atol=1e-9)
    np.testing.assert_allclose(fingers["right_finger_link"][:, 1, 3], [-closed, -opened], atol=1e-9)
    np.testing.assert_allclose(WIDOWX_250S.finger_position([1.0, 0.0]), [closed, opened])


# ---------------------------------------------------------------- MuJoCo
def _mujoco_model(cfg: RobotConfig) -> mujoco.MjModel:
    """MuJoCo's own reading of the arm's description: the shipped URDF, or the vendor's MJCF."""
    return mujoco.MjSpec.from_file(str(cfg.urdf_path)).compile()


def _mujoco_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation of a body, or of a site (the MJCF's tool frame), in MuJoCo's world."""
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name) >= 0:
        site = model.site(name).id
        return data.site_xpos[site], data.site_xmat[site].reshape(3, 3)
    body = model.body(name).id
    return data.xpos[body], data.xmat[body].reshape(3, 3)


def test_mujoco_loads_the_description_and_agrees_on_fk(kin):
    cfg = kin.config
    model = _mujoco_model(cfg)
    data = mujoco.MjData(model)
    names = [model.body(i).name for i in range(model.nbody)] + [
        model.site(i).name for i in range(model.nsite)
    ]
    assert cfg.tool_link in names, "bodies were fused: the URDF must keep fusestatic off"
    visual = [g for g in range(model.ngeom) if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0]
    assert len(visual) == len(kin.primitive_meshes), "visual geoms were discarded"
    q = kin.random_joints(10, np.random.default_rng(6))
    finger = None if cfg.gripper_range is None else np.linspace(*cfg.gripper_range, 10)
    T_ours = kin.forward_all(q, finger_b=finger)
    for i in range(len(q)):
        for j, name in enumerate(cfg.joint_names):
            data.qpos[model.joint(name).qposadr[0]] = q[i, j]
        for name in cfg.gripper_joint_names:
            data.qpos[model.joint(name).qposadr[0]] = finger[i]
        mujoco.mj_kinematics(model, data)
        links = [cfg.tool_link, *FINGER_LINKS.get(cfg.name, ())]
        for link in links:
            xpos, xmat = _mujoco_pose(model, data, link)
            np.testing.assert_allclose(xpos, T_ours[link][i, :3, 3], atol=1e-6)
            np.testing.assert_allclose(xmat, T_ours[link][i, :3, :3], atol=1e-6)


def test_mujoco_simulates_the_model_stably(kin):
    model = _mujoco_model(kin.config)
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    data = mujoco.MjData(model)
    assert np.all(model.body_mass[1:][model.body_dofnum[1:] > 0] > 0)
    for j, name in enumerate(kin.config.joint_names):
        data.qpos[model.joint(name).qposadr[0]] = kin.config.home_qpos[j]
    for name in kin.config.gripper_joint_names:
        data.qpos[model.joint(name).qposadr[0]] = kin.config.gripper_range[1]
    mujoco.mj_forward(model, data)
    assert data.ncon == 0, "the link geometry collides with itself at the home pose"
    mujoco.mj_step(model, data, nstep=1000)  # 2 s falling under gravity against the joint limits
    assert np.all(np.isfinite(data.qpos))
    assert data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0


# ---------------------------------------------------------------- configs
def test_configs_registry_and_placement():
    assert get_robot_config("wx250s") is WIDOWX_250S and get_robot_config("z1_d435") is Z1_D435
    assert get_robot_config("widowx_ai") is WIDOWX_AI and WIDOWX_AI.vendor_model == "wxai_v0"
    assert DEFAULT_MANIPULATION_ARM == "widowx_ai" and set(MANIPULATION_ARMS) == {"widowx_ai", "wx250s"}
    with pytest.raises(KeyError, match="known robots"):
        get_robot_config("ur5")
    for cfg in ROBOTS:
        T = cfg.T_marker_base
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)  # base up = out of the table = -z_marker
    # Both arms face the board from its near side, the Z1 behind the WidowX (where the person stood).
    np.testing.assert_allclose(WIDOWX_250S.T_marker_base[:3, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(WIDOWX_AI.T_marker_base, WIDOWX_250S.T_marker_base, atol=1e-12)
    np.testing.assert_allclose(Z1_D435.T_marker_base[:3, 0], [0, 1, 0], atol=1e-12)
    assert Z1_D435.T_marker_base[1, 3] < WIDOWX_250S.T_marker_base[1, 3] < 0.0
    assert WIDOWX_250S.control_hz == Z1_D435.control_hz == 4.0
    np.testing.assert_allclose(WIDOWX_250S.max_joint_step(), np.pi / 4)


def test_bad_configs_are_refused():
    with pytest.raises(ValueError, match="home_qpos"):
        dataclasses.replace(WIDOWX_250S, home_qpos=(0.0, 3.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="joint_lower has 5"):
        dataclasses.replace(WIDOWX_250S, joint_lower=(0.0,) * 5)
    with pytest.raises(ValueError, match=r"limits .* differ"):
        RobotKinematics(dataclasses.replace(Z1_D435, joint_upper=(*Z1_D435.joint_upper[:5], 2.0)))
    with pytest.raises(ValueError, match="tool_link"):
        RobotKinematics(dataclasses.replace(Z1_D435, tool_link="camera_depth_frame"))
    # The WidowX AI's numbers are checked against the vendor's MJCF.
    with pytest.raises(ValueError, match=r"wxai_follower.xml: joint 'joint_2' limits .* differ"):
        RobotKinematics(
            dataclasses.replace(
                WIDOWX_AI, joint_upper=(*WIDOWX_AI.joint_upper[:2], 2.0, 1.5708, 1.5708, 3.14159)
            )
        )
    with pytest.raises(ModuleNotFoundError, match="pip install no_such_vendor_pkg"):
        _ = dataclasses.replace(WIDOWX_AI, mjcf=("no_such_vendor_pkg", "arm.xml")).mjcf_path
    with pytest.raises(ValueError, match="exactly one of urdf and mjcf"):
        dataclasses.replace(WIDOWX_AI, urdf="wx250s.urdf")


def test_mjcf_outside_the_supported_subset_is_refused(tmp_path):
    from lerobot_egoavflow.robots.mjcf_urdf import urdf_from_mjcf

    path = tmp_path / "arm.xml"
    path.write_text(
        '<mujoco><compiler angle="radian"/><worldbody><body name="a"><body name="b" pos="0 0 0.1">'
        '<joint name="j" axis="0 0 1" pos="0.01 0 0" range="-1 1"/></body></body></worldbody></mujoco>'
    )
    with pytest.raises(ValueError, match=r"arm.xml: joint 'j' is off its body's origin"):
        urdf_from_mjcf(path, {"j": 1.0})
    path.write_text(path.read_text().replace(' pos="0.01 0 0"', ""))
    with pytest.raises(ValueError, match=r"arm.xml: no velocity limit given for joint 'j'"):
        urdf_from_mjcf(path, {})
    assert 'type="revolute"' in urdf_from_mjcf(path, {"j": 1.0})


def test_ik_config_tolerances_are_honoured():
    kin = RobotKinematics(WIDOWX_250S, ik_config=IKConfig(pos_tolerance=1e-5, rot_tolerance=1e-4))
    _, T_goal = kin.reachable_random_poses(50, np.random.default_rng(12))
    result = kin.inverse(T_goal)
    ok = result.converged
    assert ok.mean() > 0.9
    assert np.all(result.position_error[ok] <= 1e-5) and np.all(result.rotation_error[ok] <= 1e-4)


def test_fk_and_ik_run_single_threaded_and_restore_the_setting():
    from lerobot_egoavflow.robots.kinematics import torch_threads

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        seen = []
        with torch_threads(1):
            seen.append(torch.get_num_threads())
        assert seen == [1] and torch.get_num_threads() == 2
        with torch_threads(None):
            assert torch.get_num_threads() == 2
        kin = RobotKinematics(WIDOWX_250S)
        q, T_goal = kin.reachable_random_poses(4, np.random.default_rng(3))
        original = kin.chain.forward_kinematics_tensor

        def spy(*args, **kwargs):
            seen.append(torch.get_num_threads())
            return original(*args, **kwargs)

        kin.chain.forward_kinematics_tensor = spy
        kin.forward(q)
        assert seen[1:] == [1] and torch.get_num_threads() == 2
        assert kin.inverse(T_goal, q_init_bd=q).converged.all()
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
