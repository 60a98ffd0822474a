"""The scripted oracle solves the tasks with its planned camera; a fixed camera loses the object.

Two seeds per task here (episodes are deterministic, so these are known answers); the 50-seed rates
are measured by ``benchmarks/bench_sim.py --seeds 50``.
"""

import itertools

import numpy as np
import pytest
import torch

from lerobot_egoavflow.geometry import invert_transform, make_transform
from lerobot_egoavflow.robots import DEFAULT_MANIPULATION_ARM, RobotKinematics, get_robot_config
from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
from lerobot_egoavflow.sim.oracle import ScriptedOracle, best_fixed_view, plan_waypoints, run_episode
from lerobot_egoavflow.sim.scene import T_WORLD_MARKER
from lerobot_egoavflow.sim.tasks import TASK_NAMES, Task, yaw_matrix

torch.set_num_threads(1)
SEEDS = (1000, 1001)
# Every test marked slow runs an episode or builds a task env (15-30 s).


def _grasp_and_place_poses(task: Task) -> np.ndarray:
    """The oracle's grasp and place tool poses (world) for the object at each corner of the start
    jitter (x, y and yaw at their extremes): ``(16, 4, 4)``."""
    cfg, slot = task.config, task.start_slot
    poses = []
    for sx, sy, syaw in itertools.product((-1.0, 1.0), repeat=3):
        offset = np.array([sx * cfg.start_jitter_xy, sy * cfg.start_jitter_xy, 0.0])
        T_obj = make_transform(
            yaw_matrix(slot.yaw + syaw * cfg.start_jitter_yaw),
            slot.T_world_slot[:3, 3] + slot.T_world_slot[:3, :3] @ offset,
        )
        waypoints = plan_waypoints(task, T_obj)
        grasp = next(i for i, w in enumerate(waypoints) if w.closed == 1.0)  # where the gripper closes
        place = next(i for i, w in enumerate(waypoints) if i > grasp and w.closed == 0.0)  # and opens
        poses += [make_transform(yaw_matrix(waypoints[i].yaw), waypoints[i].position) for i in (grasp, place)]
    return np.stack(poses)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_default_arm_reaches_every_grasp_and_goal_over_the_start_jitter(name):
    """IK (1 mm, 0.01 rad, FK-verified) reaches the grasp and the place pose of every task for the
    default arm at each extreme of the start jitter: the scripted plan never asks for a pose beyond
    the arm's joint limits (the toilet paper's goal shelf and the doll's shelf share their sites)."""
    config = get_robot_config(DEFAULT_MANIPULATION_ARM)
    kin = RobotKinematics(config)
    T_world_base = T_WORLD_MARKER @ config.T_marker_base
    ik = kin.inverse(invert_transform(T_world_base) @ _grasp_and_place_poses(Task(name)))
    assert ik.converged.all(), (np.flatnonzero(~ik.converged), ik.position_error.max())
    assert np.all(ik.q >= config.lower) and np.all(ik.q <= config.upper)


@pytest.fixture(scope="module", params=TASK_NAMES)
def env(request):
    e = EgoAVFlowEnv(request.param, pixels=False, image_size=(60, 80), render_size=(60, 80))
    yield e
    e.close()


@pytest.mark.slow
def test_oracle_with_its_planned_camera_succeeds(env):
    oracle = ScriptedOracle(env, "oracle")
    results = [run_episode(env, oracle, s) for s in SEEDS]
    assert all(r.success for r in results), [(r.seed, r.failure, r.min_visible_fraction) for r in results]
    assert all(r.success_in_image for r in results)  # the weaker criterion holds wherever success does
    assert all(
        r.failure == "none" and r.min_visible_fraction >= env.params.min_visible_fraction for r in results
    )


@pytest.mark.slow
def test_oracle_plan_places_the_object_at_the_goal_kinematically(env):
    """Rolled out without physics, the plan ends with the object resting at the goal slot."""
    oracle = ScriptedOracle(env, camera=0)  # the gripper plan only
    env.reset(seed=SEEDS[0])
    oracle.reset()
    _, T_obj = oracle.planned_states()[-1]
    T_obj = T_obj.copy()
    T_obj[2, 3] = env.task_spec.goal_slot.T_world_slot[2, 3]
    assert env.task_spec.object_at_goal(T_obj)
    assert len(plan_waypoints(env.task_spec, env.object_pose_world())) >= 8


@pytest.mark.slow
def test_best_fixed_camera_loses_sight_where_the_oracle_camera_does_not():
    e = EgoAVFlowEnv("spray", pixels=False, image_size=(60, 80), render_size=(60, 80))
    view, score = best_fixed_view(e, calibration_seeds=[2000, 2001])
    assert score[view] == score.max()
    fixed = ScriptedOracle(e, view)
    results = [run_episode(e, fixed, s) for s in (*SEEDS, 1002)]
    assert any(r.failure == "out_of_view" for r in results)
    # The same gripper plan is executed: the failure is visibility, not manipulation.
    assert all(r.failure in ("out_of_view", "none") for r in results)
    # With the WidowX AI every seed loses the object behind the shelf with it inside the image (the
    # paper's "drifts out of FoV" wording counts them as successes).
    assert [r.success_in_image for r in results] == [True, True, True]


@pytest.mark.slow
def test_failure_categories_follow_the_paper():
    """Lifted and seen throughout but cut off before placing: an object pose failure; a grasp that
    never happened: a grasp failure (the out-of-view case is the fixed camera's above)."""
    e = EgoAVFlowEnv("spray", pixels=False, image_size=(60, 80), render_size=(60, 80), episode_length=35)
    result = run_episode(e, ScriptedOracle(e, "oracle"), SEEDS[0])
    assert result.steps == 35 and result.failure == "object_pose_failure" and not result.success
    short = EgoAVFlowEnv("spray", pixels=False, image_size=(60, 80), render_size=(60, 80), episode_length=8)
    result = run_episode(short, ScriptedOracle(short, "oracle"), SEEDS[0])
    assert result.failure == "grasp_failure"
