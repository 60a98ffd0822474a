"""The gymnasium env and its LeRobot registration (``--env.type=egoavflow``)."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env
from lerobot.envs.utils import env_to_policy_features, preprocess_observation

from lerobot_egoavflow import features as feat
from lerobot_egoavflow.envs.configuration_egoavflow_env import EgoAVFlowEnvConfig
from lerobot_egoavflow.geometry import (
    PinholeCamera,
    camera_pose9_from_transform,
    gripper_pose10_from_transform,
)
from lerobot_egoavflow.geometry.se3 import invert_transform, make_transform, transform_points
from lerobot_egoavflow.sim.egoavflow_env import T_TOOL_GRIPPER, EgoAVFlowEnv
from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

torch.set_num_threads(1)
SMALL = dict(image_size=(60, 80), render_size=(60, 80))


@pytest.fixture(scope="module")
def env():
    e = EgoAVFlowEnv("spray", episode_length=12, **SMALL)
    yield e
    e.close()


def hold_action(env: EgoAVFlowEnv) -> np.ndarray:
    """Stay where the arms are: the current gripper and camera poses as targets."""
    sc = env.scene
    T_gripper = T_MARKER_WORLD @ sc.body_pose(env.wx.tool_body) @ T_TOOL_GRIPPER
    T_cam = T_MARKER_WORLD @ env.T_world_cam()
    return np.concatenate(
        [gripper_pose10_from_transform(T_gripper, 0.0), camera_pose9_from_transform(T_cam)]
    ).astype(np.float32)


def test_gymnasium_env_checker_passes(env):
    check_env(env, skip_render_check=False)


def test_same_seed_gives_the_same_episode(env):
    rng = np.random.default_rng(3)

    def rollout(seed):
        obs, _ = env.reset(seed=seed)
        a0 = hold_action(env)
        out = [obs]
        for _ in range(4):
            a = a0.copy()
            a[:3] += rng_actions.normal(0.0, 0.03, 3).astype(np.float32)
            a[10:13] += rng_actions.normal(0.0, 0.03, 3).astype(np.float32)
            out.append(env.step(a)[0])
        return out

    rng_actions = np.random.default_rng(7)
    first = rollout(11)
    rng_actions = np.random.default_rng(7)
    second = rollout(11)
    for o1, o2 in zip(first, second, strict=True):
        for key in ("agent_pos", "flow", "camera_pose"):
            np.testing.assert_array_equal(o1[key], o2[key])
        np.testing.assert_array_equal(o1["pixels"]["ego"], o2["pixels"]["ego"])
    other, _ = env.reset(seed=12)
    assert not np.array_equal(other["flow"], first[0]["flow"])  # another seed, another start
    del rng


def test_observation_matches_the_simulator_state(env):
    obs, info = env.reset(seed=5)
    sc = env.scene
    T_marker_gripper = T_MARKER_WORLD @ sc.body_pose(env.wx.tool_body) @ T_TOOL_GRIPPER
    np.testing.assert_allclose(
        obs["agent_pos"], gripper_pose10_from_transform(T_marker_gripper, 0.0), atol=1e-6
    )
    np.testing.assert_allclose(
        obs["camera_pose"], camera_pose9_from_transform(T_MARKER_WORLD @ env.T_world_cam()), atol=1e-6
    )
    points = env.task_spec.points_world(env.object_pose_world())
    np.testing.assert_allclose(obs["flow"][:, :3], transform_points(T_MARKER_WORLD, points), atol=1e-6)
    np.testing.assert_array_equal(obs["flow"][:, 3], info["visible"].astype(np.float32))


def test_flow_indicator_is_line_of_sight_and_in_image_checked_ray_by_ray(env):
    """An independent check: one mj_ray per point and the pinhole in-image test."""
    env.reset(seed=2)
    a = hold_action(env)
    for t in range(6):
        a[10:13] += np.float32(0.04) * np.array([1.0, -0.5, 0.3], dtype=np.float32) * (1 if t < 3 else -2)
        obs, _, _, _, info = env.step(a)
        T_world_cam = env.T_world_cam()
        points = env.task_spec.points_world(env.object_pose_world())
        cam: PinholeCamera = env.camera
        uv, z = cam.project(transform_points(invert_transform(T_world_cam), points))
        geomid = np.zeros(1, dtype=np.int32)
        expected = []
        for p, (u, v), zi in zip(points, uv, z, strict=True):
            vec = p - T_world_cam[:3, 3]
            d = mujoco.mj_ray(
                env.scene.model,
                env.scene.data,
                T_world_cam[:3, 3],
                vec,
                None,
                1,
                env.z1.camera_housing_body,
                geomid,
            )
            los = d < 0 or d * np.linalg.norm(vec) >= np.linalg.norm(vec) - 0.01
            expected.append(bool(los and zi > 0 and 0 <= u < cam.width and 0 <= v < cam.height))
        np.testing.assert_array_equal(info["visible"], expected)
        np.testing.assert_array_equal(obs["flow"][:, 3] > 0.5, expected)
        k = env.task_spec.n_object_points
        assert info["visible_fraction"] == pytest.approx(np.mean(expected[:k]))
        in_image = (
            (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        )
        assert info["in_image_fraction"] == pytest.approx(np.mean(in_image[:k]))


def test_unseen_points_keep_their_last_seen_position(env):
    obs, _ = env.reset(seed=4)
    a = hold_action(env)
    a[10:19] = camera_pose9_from_transform(
        T_MARKER_WORLD @ make_transform(np.diag([1.0, -1.0, -1.0]), [0.08, -0.6, 0.6])
    )
    seen = obs["flow"].copy()
    for _ in range(3):
        obs, _, _, _, info = env.step(a)  # the camera turns away (straight down, beside the table)
    hidden = ~info["visible"]
    assert hidden.any()
    # The object has not moved, so held positions equal the last seen ones.
    np.testing.assert_allclose(obs["flow"][hidden, :3], seen[hidden, :3], atol=2e-3)
    assert np.all(obs["flow"][hidden, 3] == 0)


def test_unreachable_targets_are_flagged_and_joint_motion_stays_within_speed_limits(env):
    env.reset(seed=1)
    a = hold_action(env)
    q0 = env._wx_target.copy()
    a[:3] = [2.0, 2.0, -1.0]  # far beyond the WidowX's reach
    obs, _, _, _, info = env.step(np.clip(a, env.action_space.low, env.action_space.high))
    assert info["gripper_unreachable"] and not info["camera_unreachable"]
    assert np.all(np.abs(env._wx_target - q0) <= env.wx.config.max_joint_step() + 1e-9)
    assert env.observation_space.contains(obs)


def test_bad_actions_get_one_clear_error(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="19 finite"):
        env.step(np.zeros(18, dtype=np.float32))
    bad = hold_action(env)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="19 finite"):
        env.step(bad)


def test_render_shows_overview_and_camera_view_side_by_side(env):
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (60, 160, 3) and frame.dtype == np.uint8
    assert frame[:, :80].std() > 5 and frame[:, 80:].std() > 5


def test_doing_nothing_is_a_grasp_failure_at_truncation():
    e = EgoAVFlowEnv("spray", episode_length=3, pixels=False, **SMALL)
    e.reset(seed=0)
    a = hold_action(e)
    for _ in range(3):
        _, reward, terminated, truncated, info = e.step(a)
    assert truncated and not terminated
    assert info["failure"] == "grasp_failure" and not info["is_success"]
    assert reward == pytest.approx(info["r_vis"]) and reward == pytest.approx(np.mean(info["visible"]))
    assert "pixels" not in e.observation_space.spaces


def test_env_config_features_are_the_dataset_contract():
    cfg = EgoAVFlowEnvConfig(task="doll", observation_height=120, observation_width=160)
    policy_features = env_to_policy_features(cfg)
    contract = feat.dataset_features(n_points=6, image_hw=(120, 160), video=True)
    assert set(policy_features) == set(contract)
    for key, spec in contract.items():
        shape = tuple(spec["shape"])
        if spec["dtype"] == "video":
            shape = (shape[2], shape[0], shape[1])  # policies see images channel-first
        assert tuple(policy_features[key].shape) == shape, key
    depth_cfg = EgoAVFlowEnvConfig(task="doll", depth=True, pixels=False)
    assert feat.DEPTH in env_to_policy_features(depth_cfg) and feat.IMAGE not in env_to_policy_features(
        depth_cfg
    )
    with pytest.raises(ValueError, match=r"env\.task"):
        EgoAVFlowEnvConfig(task="laundry")


def test_the_arm_is_the_widowx_ai_unless_the_config_picks_the_wx250s(env):
    assert env.arm == "widowx_ai" and env.wx.config.mjcf is not None
    assert EgoAVFlowEnvConfig(task="spray").gym_kwargs["arm"] == "widowx_ai"
    assert EgoAVFlowEnvConfig(task="spray", arm="wx250s").gym_kwargs["arm"] == "wx250s"
    with pytest.raises(ValueError, match=r"--env\.arm must be one of \['widowx_ai', 'wx250s'\]"):
        EgoAVFlowEnvConfig(task="spray", arm="ur5")
    old = EgoAVFlowEnv("spray", episode_length=2, pixels=False, arm="wx250s", **SMALL)
    try:
        assert old.wx.config.name == "wx250s" and old.library is not env.library
        obs, _ = old.reset(seed=0)
        _, _, _, _, info = old.step(hold_action(old))
        assert not info["gripper_unreachable"] and old.observation_space.contains(obs)
    finally:
        old.close()


def test_lerobot_builds_the_env_by_type_and_its_observations_map_to_dataset_keys():
    cfg = EnvConfig.get_choice_class("egoavflow")(
        task="spray",
        episode_length=5,
        observation_height=60,
        observation_width=80,
        render_height=60,
        render_width=80,
    )
    envs = make_env(cfg, n_envs=1)
    vec = envs["egoavflow"][0]
    try:
        obs, _ = vec.reset(seed=[0])
        assert vec.call("_max_episode_steps")[0] == 5
        assert vec.call("task_description")[0] == "put the spray bottle from the shelf into the crate"
        assert vec.unwrapped.metadata["render_fps"] == 4
        batch = preprocess_observation(obs)
        assert batch[feat.STATE].shape == (1, 10)
        assert batch[feat.FLOW].shape == (1, 6, 4)
        assert batch[feat.CAMERA_POSE].shape == (1, 9)
        assert batch[feat.IMAGE].shape == (1, 3, 60, 80) and batch[feat.IMAGE].max() <= 1.0
        action = np.repeat(hold_action(vec.envs[0].unwrapped)[None], 1, axis=0)
        for _ in range(5):
            obs, _, _, truncated, info = vec.step(action)
        assert truncated[0] and not info["final_info"]["is_success"][0]
    finally:
        vec.close()


def test_depth_observation_reaches_the_dataset_depth_key():
    cfg = EgoAVFlowEnvConfig(task="spray", depth=True, observation_height=60, observation_width=80)
    e = gym.make(cfg.gym_id, **cfg.gym_kwargs)
    try:
        obs, _ = e.reset(seed=0)
        assert obs["depth"].shape == (60, 80, 1) and obs["depth"].dtype == np.float32
        batch = preprocess_observation(
            {
                k: v[None] if isinstance(v, np.ndarray) else {kk: vv[None] for kk, vv in v.items()}
                for k, v in obs.items()
            }
        )
        pre, _ = cfg.get_env_processors()
        out = pre(batch)
        assert out[feat.DEPTH].shape == (1, 1, 60, 80)
        assert float(out[feat.DEPTH].max()) > 0.1  # metres
    finally:
        e.close()


def test_arm_starts_at_the_reachable_pose_given_as_start_pose(env):
    """``wx_start_pose``: a pose the WidowX can reach (posed here by forward kinematics from known
    joints) is where every episode starts; an unreachable one gives the nearest reachable start."""
    sc = env.scene
    q_known = env.wx_config.home + np.array([0.3, 0.2, -0.2, 0.2, 0.4, -0.2])
    sc.set_arm_qpos(env.wx, q_known, 0.03)
    mujoco.mj_kinematics(sc.model, sc.data)
    T_marker_gripper = T_MARKER_WORLD @ sc.body_pose(env.wx.tool_body) @ T_TOOL_GRIPPER
    pose = gripper_pose10_from_transform(T_marker_gripper, 1.0)
    started = EgoAVFlowEnv("spray", episode_length=4, wx_start_pose=pose, **SMALL)
    obs, _ = started.reset(seed=0)
    assert np.linalg.norm(obs["agent_pos"][:3] - pose[:3]) < 0.005
    np.testing.assert_allclose(obs["agent_pos"][3:9], pose[3:9], atol=0.02)
    assert obs["agent_pos"][9] == 0.0  # the gripper starts open whatever the pose's gripper value
    far = pose.copy()
    far[:3] = [0.078, -0.9, -0.2]  # 0.7 m behind the WidowX's base: out of reach
    q_far = started.wx_start_from_pose(far)
    lower, upper = started.wx.config.lower, started.wx.config.upper
    assert np.all(q_far >= lower) and np.all(q_far <= upper)
    with pytest.raises(ValueError, match="wx_start_pose must be 10 finite numbers"):
        EgoAVFlowEnv("spray", episode_length=4, wx_start_pose=[0.0] * 9, **SMALL)
    started.close()


def test_sight_categories_name_the_blocking_geoms_group():
    from lerobot_egoavflow.sim.egoavflow_env import SIGHT_CATEGORIES, sight_categories
    from lerobot_egoavflow.sim.scene import GROUP_HAND, GROUP_OBJECT, GROUP_SCENE, GROUP_WIDOWX, GROUP_Z1

    geom_group = np.array([GROUP_SCENE, GROUP_OBJECT, GROUP_WIDOWX, GROUP_Z1, GROUP_HAND])
    in_view = np.array([True, True, True, True, True, True, False, False])
    blocker = np.array([-1, 0, 1, 2, 3, 4, -1, 2])
    names = [SIGHT_CATEGORIES[i] for i in sight_categories(in_view, blocker, geom_group)]
    assert names == [
        "visible",
        "scene",
        "object",
        "widowx",
        "z1",
        "scene",
        "outside_image",
        "outside_image",
    ]


def test_object_sight_agrees_with_the_flow_indicator_and_mj_ray(env):
    """Visible exactly where the env's indicator says so; a hidden point's category is the group of
    the geom one mj_ray per point hits first; an object moved behind the shelf is hidden by the scene."""
    from lerobot_egoavflow.sim.camera_render import geomgroup_mask
    from lerobot_egoavflow.sim.egoavflow_env import SIGHT_CATEGORIES
    from lerobot_egoavflow.sim.scene import GROUP_OBJECT, GROUP_SCENE, GROUP_WIDOWX, GROUP_Z1

    name_of_group = {GROUP_SCENE: "scene", GROUP_OBJECT: "object", GROUP_WIDOWX: "widowx", GROUP_Z1: "z1"}
    seen = geomgroup_mask()  # every group a camera sees (collision-only shapes are not among them)
    k = env.task_spec.n_object_points
    model, data = env.scene.model, env.scene.data

    def by_ray() -> list[str]:
        T_world_cam = env.T_world_cam()
        points = env.task_spec.points_world(env.object_pose_world())[:k]
        uv, z = env.camera.project(transform_points(invert_transform(T_world_cam), points))
        names = []
        for p, (u, v), zi in zip(points, uv, z, strict=True):
            if not (zi > 0 and 0 <= u < env.camera.width and 0 <= v < env.camera.height):
                names.append("outside_image")
                continue
            geomid = np.zeros(1, dtype=np.int32)
            vec = p - T_world_cam[:3, 3]
            d = mujoco.mj_ray(
                model, data, T_world_cam[:3, 3], vec, seen, 1, env.z1.camera_housing_body, geomid
            )
            clear = d < 0 or d >= 1.0 - 0.01 / np.linalg.norm(vec)
            names.append("visible" if clear else name_of_group[int(model.geom_group[geomid[0]])])
        return names

    for seed in range(3):
        _, info = env.reset(seed=seed)
        a = hold_action(env)
        for _ in range(4):
            sight = env.object_sight()
            assert [SIGHT_CATEGORIES[i] for i in sight] == by_ray()
            np.testing.assert_array_equal(sight == 0, info["visible"][:k])
            a[10:13] += np.float32(0.05) * np.array([1.0, -0.5, 0.3], dtype=np.float32)
            _, _, _, _, info = env.step(a)
    # The object pushed along the line of sight to the far side of a scene geom in the image.
    env.reset(seed=0)
    cam = env.T_world_cam()[:3, 3]
    T_world_obj = env.object_pose_world().copy()
    ray = T_world_obj[:3, 3] - cam
    scene_geoms = [g for g in range(model.ngeom) if model.geom_group[g] == GROUP_SCENE]
    off_ray = [
        np.linalg.norm(np.cross(data.geom_xpos[g] - cam, ray)) / np.linalg.norm(ray) for g in scene_geoms
    ]
    # The scene geom nearest the line of sight that keeps the pushed object inside the image.
    for g in np.asarray(scene_geoms)[np.argsort(off_ray)]:
        T_world_obj[:3, 3] = cam + 1.6 * (data.geom_xpos[g] - cam)
        env.scene.set_object_pose(env._obj, T_world_obj)
        env.scene.forward()
        if "outside_image" not in by_ray():
            break
    assert [SIGHT_CATEGORIES[i] for i in env.object_sight()] == ["scene"] * k == by_ray()
    np.testing.assert_array_equal(env.perfect_flow_observation()[:, 3], 1.0)


def test_perfect_tracking_is_the_true_points_all_seen(env):
    """Where the env's camera sees a point, its flow observation and the perfect tracker's agree."""
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        perfect = env.perfect_flow_observation()
        assert perfect.shape == obs["flow"].shape and perfect.dtype == obs["flow"].dtype
        points = env.task_spec.points_world(env.object_pose_world())
        np.testing.assert_allclose(perfect[:, :3], transform_points(T_MARKER_WORLD, points), atol=1e-6)
        np.testing.assert_array_equal(perfect[:, 3], 1.0)
        seen = info["visible"]
        np.testing.assert_allclose(perfect[seen, :3], obs["flow"][seen, :3], atol=1e-6)
