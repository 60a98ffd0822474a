"""The command guards refuse each kind of bad command with its reason, and pass good ones unchanged."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lerobot_egoavflow.geometry import make_transform
from lerobot_egoavflow.geometry.se3 import invert_transform
from lerobot_egoavflow.robots import RobotKinematics, get_robot_config
from lerobot_egoavflow.robots.guards import ArmGuard, ArmGuardConfig, RigGuard, SafeTargets, SurfacePoints

WX, Z1 = get_robot_config("wx250s"), get_robot_config("z1_d435")


@pytest.fixture(scope="module")
def kin():
    return {"wx": RobotKinematics(WX), "z1": RobotKinematics(Z1)}


@pytest.fixture(scope="module")
def rig(kin):
    tool = (WX.T_marker_base @ kin["wx"].forward(WX.home)[0])[:3, 3]
    box = ArmGuardConfig(workspace_min=tuple(tool - 0.05), workspace_max=tuple(tool + 0.05))
    arms = {"wx": ArmGuard(WX, box, kinematics=kin["wx"]), "z1": ArmGuard(Z1, kinematics=kin["z1"])}
    return RigGuard(arms, (("wx", "z1"),), min_clearance_m=0.05)


def _home():
    return {"wx": WX.home.copy(), "z1": Z1.home.copy()}


def test_good_command_passes(rig):
    q = _home()
    q["wx"][0] += 0.05
    assert rig.check(q, _home()) == []


def test_out_of_limits_refused(rig):
    q = _home()
    q["wx"][1] = WX.upper[1] + 0.01
    (r,) = rig.check(q)
    assert (r.arm, r.check) == ("wx", "joint_limits")
    assert "shoulder" in r.reason and "outside" in r.reason


def test_too_fast_refused(rig):
    q = _home()
    q["z1"][0] += WX.max_joint_step()[0] + 0.01  # more than pi rad/s over one 4 Hz step
    (r,) = rig.check(q, _home())
    assert (r.arm, r.check) == ("z1", "velocity")
    assert "joint1 would move" in r.reason


def test_non_finite_refused(rig):
    q = _home()
    q["wx"][2] = np.nan
    (r,) = rig.check(q)
    assert r.check == "non_finite" and "elbow" in r.reason


def test_outside_workspace_box_refused(rig):
    q = _home()
    q["wx"][0] += 0.5  # swings the gripper ~0.13 m sideways, out of the 5 cm box
    refusals = rig.check(q)
    assert refusals and {r.check for r in refusals} == {"workspace"}
    assert "ee_gripper_link" in refusals[0].reason and "marker frame" in refusals[0].reason


def test_arms_too_close_refused_and_clearance_is_a_lower_bound(rig, kin):
    # The Z1's camera 5 cm behind and above the WidowX's tool point, looking forward and down at it.
    T_marker_tool = WX.T_marker_base @ kin["wx"].forward(WX.home)[0]
    # Optical z forward (marker +y) and down (marker +z), image x to marker -x, image y down.
    R_marker_cam = np.column_stack([[-1.0, 0, 0], [0, -1.0, 1.0], [0, 1.0, 1.0]]) / [1.0, 2**0.5, 2**0.5]
    T_goal = make_transform(R_marker_cam, T_marker_tool[:3, 3] - [0, 0.035, 0.035])
    ik = kin["z1"].inverse(invert_transform(Z1.T_marker_base) @ T_goal, q_init_bd=Z1.home)
    assert ik.converged[0]
    q = {"wx": WX.home, "z1": ik.q[0]}
    (r,) = rig.check(q)
    assert (r.arm, r.check) == ("wx+z1", "clearance")
    assert "minimum 50.0 mm" in r.reason
    # Against a denser reference (6 mm spacing, every pair within 0.1 m): the guard's value is a
    # lower bound within its stated slack.
    dense = {n: SurfacePoints(kin[n], spacing_m=0.006) for n in ("wx", "z1")}
    p_wx = dense["wx"].posed(WX.home, WX.T_marker_base)
    p_z1 = dense["z1"].posed(ik.q[0], Z1.T_marker_base)
    reference = cKDTree(p_z1).query(p_wx, distance_upper_bound=0.1)[0].min() - dense["wx"].cover_m
    reference_max = reference + 2 * dense["wx"].cover_m
    bound = rig.clearance("wx", "z1", WX.home, ik.q[0])
    slack = 2 * rig._surfaces["wx"].cover_m + 2 * rig._surfaces["z1"].cover_m
    assert reference - slack <= bound <= reference_max
    assert bound < 0.05
    # At home the arms are well apart.
    assert rig.clearance("wx", "z1", WX.home, Z1.home) > 0.15


def test_ik_failure_holds_the_last_safe_target(rig, caplog):
    safe = SafeTargets(rig, _home())
    q = _home()
    q["wx"][0] += 0.05
    sent, refusals = safe.step(q, ik_converged={"wx": True, "z1": True})
    assert refusals == [] and np.allclose(sent["wx"], q["wx"])
    q2 = _home()
    q2["wx"][0] += 0.1
    with caplog.at_level(logging.WARNING):
        sent, refusals = safe.step(q2, ik_converged={"wx": False, "z1": True})
    assert [(r.arm, r.check) for r in refusals] == [("wx", "ik_failure")]
    assert np.allclose(sent["wx"], q["wx"]) and np.allclose(sent["z1"], Z1.home)
    assert "refused: wx: ik_failure" in caplog.text
    # A refused guard check holds too, and the next good command passes from the held target.
    bad = _home()
    bad["wx"][1] = 10.0
    sent, refusals = safe.step(bad)
    assert refusals[0].check == "joint_limits" and np.allclose(sent["wx"], q["wx"])
