"""egoavflow-viz: scene meshes against MuJoCo's own geometry, frusta against the pinhole model, and a
recorded episode (rerun file read back, PNG decoded) from a policy saved as a pretrained folder."""

from __future__ import annotations

import matplotlib.image
import mujoco
import numpy as np
import pytest
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_egoavflow.experiments.viz import frustum_segments, geom_mesh, main, reward_colours
from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, STATE
from lerobot_egoavflow.geometry.camera import D435_COLOR
from lerobot_egoavflow.geometry.se3 import invert_transform, transform_points
from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
from lerobot_egoavflow.sim.oracle import ScriptedOracle
from lerobot_egoavflow.sim.scene import GROUP_SCENE, T_MARKER_WORLD
from lerobot_egoavflow.sim.viewpoints import look_at_world

TASK = "spray"


pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def env():
    return EgoAVFlowEnv(TASK, pixels=False, episode_length=16)


def test_primitive_meshes_have_the_analytic_volumes():
    spec = mujoco.MjSpec()
    body = spec.worldbody
    for kind, size in (
        ("BOX", (0.1, 0.2, 0.3)),
        ("CYLINDER", (0.05, 0.2, 0)),
        ("SPHERE", (0.07, 0, 0)),
        ("CAPSULE", (0.03, 0.1, 0)),
    ):
        g = body.add_geom()
        g.type = getattr(mujoco.mjtGeom, f"mjGEOM_{kind}")
        g.size = np.array(size, dtype=np.float64)
    model = spec.compile()
    r = 0.03
    expected = [
        8 * 0.1 * 0.2 * 0.3,
        np.pi * 0.05**2 * 0.4,
        4 / 3 * np.pi * 0.07**3,
        np.pi * r**2 * 0.2 + 4 / 3 * np.pi * r**3,
    ]
    for g, volume in enumerate(expected):
        mesh = geom_mesh(model, g, sections=64)
        assert mesh.is_watertight
        # polygonal approximations of round shapes lose a little volume
        assert mesh.volume == pytest.approx(volume, rel=0.02 if g else 1e-9)


def test_static_scene_mesh_matches_mujoco_ray_casts(env):
    """Rays down onto the table area hit the exported mesh where MuJoCo's mj_ray hits the scene geoms."""
    mesh = env.static_scene_mesh()  # marker frame
    m = env.scene.model
    data = mujoco.MjData(m)
    mujoco.mj_kinematics(m, data)
    rng = np.random.default_rng(0)
    cfg = env.scene.config
    xy = rng.uniform(cfg.table_min_xy, cfg.table_max_xy, size=(300, 2))
    origins_w = np.concatenate([xy, np.full((300, 1), 1.0)], axis=1)
    mask = np.zeros(6, dtype=np.uint8)
    mask[GROUP_SCENE] = 1
    geomid = np.zeros(1, dtype=np.int32)
    mj_dist = np.array(
        [mujoco.mj_ray(m, data, o, np.array([0.0, 0.0, -1.0]), mask, 1, -1, geomid) for o in origins_w]
    )
    origins_m = transform_points(T_MARKER_WORLD, origins_w)
    down_m = np.tile(T_MARKER_WORLD[:3, :3] @ np.array([0.0, 0.0, -1.0]), (300, 1))
    locations, index_ray, _ = mesh.ray.intersects_location(origins_m, down_m, multiple_hits=False)
    mesh_dist = np.full(300, -1.0)
    mesh_dist[index_ray] = np.linalg.norm(locations - origins_m[index_ray], axis=1)
    assert np.all(mj_dist > 0)  # the table is under every ray
    np.testing.assert_allclose(mesh_dist, mj_dist, atol=1e-6)


def test_frustum_corners_project_to_the_image_corners():
    camera = D435_COLOR
    T_world_cam = look_at_world(np.array([0.3, -0.5, 0.4]), np.array([0.0, 0.0, 0.05]))
    segs = frustum_segments(T_world_cam, camera, depth=0.1)
    assert segs.shape == (8, 2, 3)
    np.testing.assert_allclose(segs[:4, 0], np.tile(T_world_cam[:3, 3], (4, 1)))
    uv, z = camera.project(transform_points(invert_transform(T_world_cam), segs[:4, 1]))
    np.testing.assert_allclose(z, 0.1, atol=1e-12)
    np.testing.assert_allclose(
        uv, [[0, 0], [camera.width, 0], [camera.width, camera.height], [0, camera.height]], atol=1e-9
    )


def test_reward_colours_run_from_purple_to_yellow():
    c = reward_colours(np.array([0.2, 0.5, 0.9]))
    assert c.dtype == np.uint8 and c.shape == (3, 3)
    assert c[0, 2] > c[0, 1] and c[2, 0] > 200 and c[2, 1] > 200 and c[2, 2] < 80  # viridis ends
    assert (
        reward_colours(np.array([0.3, 0.3])).tolist()[0] == reward_colours(np.array([0.3, 0.3])).tolist()[1]
    )


def _save_untrained_policy(env, path):
    """A tiny untrained EgoAVFlow policy with statistics from an oracle rollout, saved like lerobot-train."""
    from lerobot_egoavflow.policies.egoavflow import (
        EgoAVFlowConfig,
        EgoAVFlowPolicy,
        make_egoavflow_pre_post_processors,
    )

    oracle = ScriptedOracle(env)
    obs, _ = env.reset(seed=3)
    oracle.reset()
    rows = {STATE: [], FLOW: [], CAMERA_POSE: [], ACTION: []}
    for _ in range(12):
        action = oracle.act()
        rows[STATE].append(obs["agent_pos"])
        rows[FLOW].append(obs["flow"])
        rows[CAMERA_POSE].append(obs["camera_pose"])
        rows[ACTION].append(action)
        obs, *_ = env.step(action)
    stats = {k: {"mean": np.mean(v, axis=0), "std": np.std(v, axis=0) + 0.05} for k, v in rows.items()}
    n = env.task_spec.n_points
    cfg = EgoAVFlowConfig(preset="small", hidden_dim=32, num_heads=2, device="cpu")
    cfg.input_features = {
        STATE: PolicyFeature(FeatureType.STATE, (10,)),
        FLOW: PolicyFeature(FeatureType.STATE, (n, 4)),
        CAMERA_POSE: PolicyFeature(FeatureType.STATE, (9,)),
    }
    cfg.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (19,))}
    policy = EgoAVFlowPolicy(cfg, dataset_stats=stats)
    pre, post = make_egoavflow_pre_post_processors(cfg, dataset_stats=stats)
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)


@pytest.mark.slow
def test_viz_writes_a_rerun_recording_and_a_replan_snapshot(env, tmp_path, capsys):
    from rerun.experimental import RrdReader

    policy_dir = tmp_path / "pretrained_model"
    _save_untrained_policy(env, policy_dir)
    rrd, png = tmp_path / "episode.rrd", tmp_path / "replan.png"
    rc = main(
        [
            "--policy-path",
            str(policy_dir),
            "--task",
            TASK,
            "--seed",
            "1",
            "--episode-length",
            "14",
            "--out",
            str(rrd),
            "--png",
            str(png),
            "--replan",
            "1",
            "--no-images",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "2 replans" in out  # 14 steps, a replan every 12

    paths = set(RrdReader(str(rrd)).store().schema().entity_paths())
    for expected in (
        "/world/scene/geom_0",
        "/world/camera",
        "/world/flow/observed",
        "/world/los",
        "/world/plan/flow",
        "/world/plan/gripper",
        "/world/plan/chosen/path",
        "/world/plan/chosen/frusta",
        "/world/plan/candidates/k0/frusta",
        "/world/plan/candidates/k9/paths",
        "/metrics/visible_fraction",
        "/metrics/plan_vis",
    ):
        assert expected in paths, expected
    bodies = [p for p in paths if p.startswith("/world/bodies/")]
    assert (
        any("wx_" in p for p in bodies) and any("z1_" in p for p in bodies) and any(TASK in p for p in bodies)
    )

    image = matplotlib.image.imread(png)
    assert image.ndim == 3 and image.shape[0] > 400 and image.shape[1] > 600
    assert image[..., :3].std() > 0.05  # not a blank canvas

    assert main(["--policy-path", str(tmp_path / "missing"), "--out", str(rrd)]) == 2
