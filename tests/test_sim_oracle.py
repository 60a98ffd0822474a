"""The scripted oracle solves the tasks with its planned camera; a fixed camera loses the object.

Two seeds per task here (episodes are deterministic, so these are known answers); the 50-seed rates
are measured by ``benchmarks/bench_sim.py --seeds 50``.
"""

import pytest
import torch

from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
from lerobot_egoavflow.sim.oracle import ScriptedOracle, best_fixed_view, plan_waypoints, run_episode
from lerobot_egoavflow.sim.tasks import TASK_NAMES

torch.set_num_threads(1)
SEEDS = (1000, 1001)
pytestmark = pytest.mark.slow  # every test here runs an episode or builds a task env (15-30 s)


@pytest.fixture(scope="module", params=TASK_NAMES)
def env(request):
    e = EgoAVFlowEnv(request.param, pixels=False, image_size=(60, 80), render_size=(60, 80))
    yield e
    e.close()


def test_oracle_with_its_planned_camera_succeeds(env, request):
    if env.task == "towel":
        # With the WidowX AI, seed 1001's grasp under the shelf is out of reach within its joint limits
        # (joint_3 at its +pi/2 limit; IK's best 7.2 mm / 2.6 deg), so the towel is lifted tilted into
        # the board's shadow and no library view keeps it in sight. Strict: passes only once the towel's
        # shelf or grasp is moved inside the arm's reach.
        request.node.add_marker(
            pytest.mark.xfail(strict=True, reason="towel grasp out of the WidowX AI's reach")
        )
    oracle = ScriptedOracle(env, "oracle")
    results = [run_episode(env, oracle, s) for s in SEEDS]
    assert all(r.success for r in results), [(r.seed, r.failure, r.min_visible_fraction) for r in results]
    assert all(r.success_in_image for r in results)  # the weaker criterion holds wherever success does
    assert all(
        r.failure == "none" and r.min_visible_fraction >= env.params.min_visible_fraction for r in results
    )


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


def test_failure_categories_follow_the_paper():
    """Lifted and seen throughout but cut off before placing: an object pose failure; a grasp that
    never happened: a grasp failure (the out-of-view case is the fixed camera's above)."""
    e = EgoAVFlowEnv("spray", pixels=False, image_size=(60, 80), render_size=(60, 80), episode_length=35)
    result = run_episode(e, ScriptedOracle(e, "oracle"), SEEDS[0])
    assert result.steps == 35 and result.failure == "object_pose_failure" and not result.success
    short = EgoAVFlowEnv("spray", pixels=False, image_size=(60, 80), render_size=(60, 80), episode_length=8)
    result = run_episode(short, ScriptedOracle(short, "oracle"), SEEDS[0])
    assert result.failure == "grasp_failure"
