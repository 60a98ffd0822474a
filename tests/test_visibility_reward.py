"""The visibility reward against a brute-force reference and the paper's formulas."""

from pathlib import Path

import numpy as np
import pytest
import trimesh

from lerobot_egoavflow.geometry import (
    PinholeCamera,
    camera_pose9_from_transform,
    camera_pose9_to_transform,
    gripper_pose10_from_transform,
    gripper_pose10_to_transform,
    make_transform,
    rot6d_to_matrix,
    rotvec_to_matrix,
)
from lerobot_egoavflow.planning.raycasting import MeshOcclusion, StepwiseMeshOcclusion, segment_far_parameter
from lerobot_egoavflow.planning.visibility_reward import (
    _UNCLIPPED_REACH,
    RewardConfig,
    VisibilityReward,
    _addition_threshold,
    _rotations_tm33,
    compose_rotations,
    perturb_camera_poses,
    perturbed_centres,
    r_close,
    r_margin,
    r_safe,
    r_vis,
)

CAMERA = PinholeCamera(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
EPS = 0.01


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_marker_cam of an optical-frame camera at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, (1.0, 0.0, 0.0))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=-1), eye)


# --- brute-force reference: one union mesh per step, trimesh's nearest hit, a distance comparison --------


def reference_blocked(
    mesh: trimesh.Trimesh | None, origins_n3: np.ndarray, targets_n3: np.ndarray
) -> np.ndarray:
    """Blocked = the first surface hit along c -> q lies closer than |q - c| - EPS."""
    out = np.zeros(len(origins_n3), dtype=bool)
    if mesh is None or len(mesh.faces) == 0:
        return out
    lengths = np.linalg.norm(targets_n3 - origins_n3, axis=-1)
    live = np.flatnonzero(lengths > EPS)
    dirs = (targets_n3[live] - origins_n3[live]) / lengths[live, None]
    locations, index_ray, _ = mesh.ray.intersects_location(origins_n3[live], dirs, multiple_hits=False)
    for loc, i in zip(locations, live[index_ray], strict=True):
        out[i] = np.linalg.norm(loc - origins_n3[i]) < lengths[i] - EPS
    return out


def reference_in_fov(T_marker_cam: np.ndarray, q: np.ndarray, margin_px: float) -> bool:
    p = T_marker_cam[:3, :3].T @ (q - T_marker_cam[:3, 3])
    if p[2] <= 0:
        return False
    u = CAMERA.fx * p[0] / p[2] + CAMERA.cx
    v = CAMERA.fy * p[1] / p[2] + CAMERA.cy
    return margin_px <= u < CAMERA.width - margin_px and margin_px <= v < CAMERA.height - margin_px


def reference_visibility(scene, robot_tv3, robot_f3, q, T_all, margin_px) -> np.ndarray:
    """Brute-force r^vis of poses ``(*B, T, 4, 4)``: explicit projection, union mesh per step, nearest hit."""
    T, N = q.shape[:2]
    expected = np.zeros((*T_all.shape[:-3], T, N), dtype=bool)
    for t in range(T):
        meshes = [] if scene is None else [scene]
        if robot_tv3 is not None:
            meshes.append(trimesh.Trimesh(robot_tv3[t], robot_f3, process=False))
        union = trimesh.util.concatenate(meshes) if meshes else None
        poses = T_all[..., t, :, :].reshape(-1, 4, 4)
        blocked = reference_blocked(
            union, np.repeat(poses[:, :3, 3], N, axis=0), np.tile(q[t], (len(poses), 1))
        )
        fov = np.array([reference_in_fov(P, qi, margin_px) for P in poses for qi in q[t]])
        expected[..., t, :] = (fov & ~blocked).reshape(*T_all.shape[:-3], N)
    return expected


def thin_wall(rng, centre, normal, thickness):
    size = rng.uniform(0.04, 0.15, size=2)
    wall = trimesh.creation.box([size[0], size[1], thickness])
    z = normal / np.linalg.norm(normal)
    x = np.cross(z, rng.normal(size=3))
    x /= np.linalg.norm(x)
    wall.apply_transform(make_transform(np.stack([x, np.cross(z, x), z], axis=-1), centre))
    return wall


def random_scene(rng, T=3, N=5):
    """A small scene: a thin wall across the view, a box, a moving robot box, camera trajectories."""
    target = rng.uniform(-0.1, 0.1, size=3)
    eye = target + rng.normal(size=3) * 0.2 + np.array([0.0, 0.0, 0.8])
    view = target - eye
    thickness = rng.choice([0.001, 0.003, 0.02])
    wall = thin_wall(rng, eye + rng.uniform(0.4, 0.8) * view, view + rng.normal(size=3) * 0.3, thickness)
    box = trimesh.creation.box(rng.uniform(0.03, 0.12, size=3))
    box.apply_transform(
        make_transform(rotvec_to_matrix(rng.normal(size=3)), target + rng.normal(size=3) * 0.08)
    )
    scene = trimesh.util.concatenate([wall, box])

    q = target + rng.normal(size=(T, N, 3)) * 0.08
    wall_normal = wall.face_normals[np.argmax(wall.face_normals @ -view)]
    behind = wall.centroid - wall_normal * (thickness / 2 + rng.uniform(0.0, 0.03, size=(T, 1)))
    q[:, 0] = behind  # on the far side of the wall (some closer than EPS to its back face)
    tri = box.triangles[rng.integers(len(box.faces), size=T)]
    bary = rng.dirichlet(np.ones(3), size=T)
    q[:, 1] = np.einsum("tk,tkj->tj", bary, tri)  # exactly on the box surface
    q[:, 2] = eye - view * rng.uniform(0.05, 0.3, size=(T, 1))  # behind the camera (nominal pose)

    robot = trimesh.creation.box(rng.uniform(0.02, 0.1, size=3))
    robot_tv3 = np.stack(
        [
            trimesh.transform_points(
                robot.vertices,
                make_transform(
                    rotvec_to_matrix(rng.normal(size=3)),
                    eye + rng.uniform(0.2, 0.9) * view + rng.normal(size=3) * 0.06,
                ),
            )
            for _ in range(T)
        ]
    )
    M = 2
    eyes = eye + rng.normal(size=(M, T, 3)) * 0.05
    T_cam = np.stack([np.stack([look_at(eyes[m, t], target) for t in range(T)]) for m in range(M)])
    return scene, robot_tv3, robot.faces, q, T_cam


@pytest.mark.slow
def test_r_vis_matches_brute_force_on_1000_random_scenes():
    rng = np.random.default_rng(1234)
    config = RewardConfig(n_perturb=2, sigma_pos=0.05, sigma_rot=0.2, margin_px=3.0, surface_eps=EPS)
    counts = {
        "fov_out": 0,
        "scene_blocked": 0,
        "robot_blocked": 0,
        "visible": 0,
        "behind_wall": 0,
        "segments": 0,
    }
    for _ in range(1000):
        scene, robot_tv3, robot_f3, q, T_cam = random_scene(rng)
        T, N = q.shape[:2]
        reward = VisibilityReward(CAMERA, config)
        reward.prepare(q, np.zeros((T, 10)), robot_tv3, robot_f3, scene)
        T_all = perturb_camera_poses(T_cam, reward._dpos, reward._dR)  # (M, 1 + J, T, 4, 4)
        got = reward.visibility(T_all)

        expected = np.zeros_like(got)
        expected_scene_only, expected_robot_only = np.zeros_like(got), np.zeros_like(got)
        for t in range(T):
            robot_t = trimesh.Trimesh(robot_tv3[t], robot_f3, process=False)
            union = trimesh.util.concatenate([scene, robot_t])
            poses = T_all[:, :, t].reshape(-1, 4, 4)
            c = np.repeat(poses[:, :3, 3], N, axis=0)
            targets = np.tile(q[t], (len(poses), 1))
            blocked_union = reference_blocked(union, c, targets)
            blocked_scene = reference_blocked(scene, c, targets)
            blocked_robot = reference_blocked(robot_t, c, targets)
            fov = np.array([reference_in_fov(P, qi, config.margin_px) for P in poses for qi in q[t]])
            expected[:, :, t] = (fov & ~blocked_union).reshape(got.shape[0], got.shape[1], N)
            expected_scene_only[:, :, t] = (fov & ~blocked_scene).reshape(got.shape[0], got.shape[1], N)
            expected_robot_only[:, :, t] = (fov & ~blocked_robot).reshape(got.shape[0], got.shape[1], N)

            # The two engines also agree segment by segment, in view or not, the robot's with clipped
            # and with unclipped rays (the reward's, for cameras near the points).
            np.testing.assert_array_equal(reward._scene.segments_blocked(c, targets, EPS), blocked_scene)
            steps = np.full(len(c), t)
            np.testing.assert_array_equal(
                reward._robot.segments_blocked(c, targets, steps, EPS), blocked_robot
            )
            tfar = segment_far_parameter(np.linalg.norm(targets - c, axis=-1), EPS)
            np.testing.assert_array_equal(
                reward._robot.rays_blocked_unclipped(c, targets - c, tfar, steps), blocked_robot
            )
            counts["fov_out"] += int((~fov).sum())
            counts["scene_blocked"] += int((fov & blocked_scene).sum())
            counts["robot_blocked"] += int((fov & blocked_robot & ~blocked_scene).sum())
            counts["visible"] += int((fov & ~blocked_union).sum())
            counts["behind_wall"] += int(blocked_scene.reshape(-1, N)[:, 0].sum())
            counts["segments"] += len(c)
        np.testing.assert_array_equal(got, expected)
        # Either occluder alone.
        reward.prepare(q, np.zeros((T, 10)), scene_mesh=scene)
        np.testing.assert_array_equal(reward.visibility(T_all), expected_scene_only)
        reward.prepare(q, np.zeros((T, 10)), robot_tv3, robot_f3)
        np.testing.assert_array_equal(reward.visibility(T_all), expected_robot_only)
    # Every case occurs often enough for the agreement to mean something.
    for key in ("fov_out", "scene_blocked", "robot_blocked", "visible", "behind_wall"):
        assert counts[key] > 0.02 * counts["segments"], counts


def test_all_segments_in_view_match_brute_force():
    """When every segment is in view and longer than eps, all go to Embree (no ray is dropped)."""
    rng = np.random.default_rng(11)
    config = RewardConfig(n_perturb=2, sigma_pos=0.01, sigma_rot=0.01, surface_eps=EPS)
    all_in_view, blocked = 0, 0
    for _ in range(20):
        scene, robot_tv3, robot_f3, q, T_cam = random_scene(rng)
        q = q.copy()
        q[:, 2] = q[:, 3] + rng.normal(size=(len(q), 3)) * 0.01  # in front of the camera, not behind it
        reward = VisibilityReward(CAMERA, config)
        reward.prepare(q, np.zeros((len(q), 10)), robot_tv3, robot_f3, scene)
        T_all = perturb_camera_poses(T_cam, reward._dpos, reward._dR)
        expected = reference_visibility(scene, robot_tv3, robot_f3, q, T_all, config.margin_px)
        np.testing.assert_array_equal(reward.visibility(T_all), expected)
        if reference_visibility(None, None, None, q, T_all, config.margin_px).all():
            assert reward.queried_rays["scene"] == expected.size
            all_in_view += 1
            blocked += int((~expected).sum())
    assert all_in_view >= 3 and blocked > 0, (all_in_view, blocked)


def test_segments_shorter_than_eps_are_never_blocked():
    """A point within eps of the camera is visible through a wall and from inside the robot."""
    eye = np.array([0.0, 0.0, 1.0])
    T_cam = look_at(eye, np.zeros(3))[None, None]  # looking down -z
    wall = trimesh.creation.box([1.0, 1.0, 0.001]).apply_translation([0.0, 0.0, 1.0 - 0.003])
    robot = trimesh.creation.box([0.2, 0.2, 0.2]).apply_translation(eye)  # the camera inside it
    q = np.array([[[0.0, 0.0, 1.0 - 0.006], [0.0, 0.0, 1.0 - 0.3], [0.001, 0.0, 1.0 - 0.008]]])
    reward = VisibilityReward(CAMERA, RewardConfig(n_perturb=0, surface_eps=EPS))
    for robot_tv3, robot_f3, scene in [(None, None, wall), (robot.vertices[None], robot.faces, None)]:
        reward.prepare(q, np.zeros((1, 10)), robot_tv3, robot_f3, scene)
        got = reward.visibility(T_cam)
        np.testing.assert_array_equal(got, [[[True, False, True]]])
        np.testing.assert_array_equal(got, reference_visibility(scene, robot_tv3, robot_f3, q, T_cam, 3.0))


def test_fused_helpers_are_bit_identical_to_their_references():
    rng = np.random.default_rng(4)
    v = rng.normal(size=(7, 5, 9)) * rng.choice([1e-6, 1.0, 1e3], size=(7, 5, 1))
    v[0, 0, 6:9] = 0.0  # a zero second column
    np.testing.assert_array_equal(_rotations_tm33(v).transpose(1, 0, 2, 3), rot6d_to_matrix(v[..., 3:9]))
    # R_m dR_p summed (a_0 b_0 + a_1 b_1) + a_2 b_2, and c_m + dpos_p, against numpy's elementwise ops.
    R_tm33, dR_tp33 = rng.normal(size=(5, 7, 3, 3)), rng.normal(size=(5, 4, 3, 3))
    A = R_tm33.transpose(1, 0, 2, 3)[:, None, :, :, :, None]  # (M, 1, T, 3, 3, 1): [m, ., t, i, l]
    B = dR_tp33.transpose(1, 0, 2, 3)[None, :, :, None]  # (1, P, T, 1, 3, 3): [., p, t, ., l, j]
    reference = (A[..., 0, :] * B[..., 0, :] + A[..., 1, :] * B[..., 1, :]) + A[..., 2, :] * B[..., 2, :]
    np.testing.assert_array_equal(compose_rotations(R_tm33, dR_tp33), reference)
    dpos_pt3 = rng.normal(size=(4, 5, 3))
    np.testing.assert_array_equal(perturbed_centres(v[..., :3], dpos_pt3), v[:, None, :, :3] + dpos_pt3[None])
    # The in-view test's folded addition: a >= threshold exactly when a + addend >= bound, for the
    # floats next to the threshold, far from it, and the special values.
    for addend, bound in [
        (159.5, 3.0),
        (159.5, 317.0),
        (335.57, 3.0),
        (242.2, 477.0),
        (0.1, 0.3),
        (1e20, 1.0),
    ]:
        thr = _addition_threshold(addend, bound)
        near = [np.nextafter(thr, -np.inf), thr, np.nextafter(thr, np.inf)]
        a = np.array([*near, *(thr + rng.normal(size=200) * 1e-12), -np.inf, np.inf, np.nan, 0.0, -0.0])
        with np.errstate(invalid="ignore"):
            np.testing.assert_array_equal(a >= thr, a + addend >= bound)
            np.testing.assert_array_equal(a < thr, a + addend < bound)
        assert near[0] + addend < bound <= near[1] + addend


def test_robot_dop_culls_only_segments_that_miss_the_robot():
    """A segment whose ends lie beyond one face plane of its step's 26-DOP is never blocked by the
    robot, and the DOP culls more than the box (an arm fills little of its box)."""
    rng = np.random.default_rng(8)
    upper = trimesh.creation.box([0.3, 0.03, 0.03]).apply_translation([0.15, 0.0, 0.0])
    fore = trimesh.creation.box([0.03, 0.03, 0.3]).apply_translation([0.3, 0.0, 0.15])
    arm = trimesh.util.concatenate([upper, fore])  # an L-shaped arm
    poses = [make_transform(rotvec_to_matrix(rng.normal(size=3)), rng.normal(size=3) * 0.1) for _ in range(4)]
    robot = StepwiseMeshOcclusion(
        np.stack([trimesh.transform_points(arm.vertices, P) for P in poses]), arm.faces
    )
    origins, targets = rng.normal(size=(40000, 3)) * 0.4, rng.normal(size=(40000, 3)) * 0.3
    steps = rng.integers(4, size=40000)
    missed = robot.segments_miss_dop(origins, targets, steps)
    blocked = robot.segments_blocked(origins, targets, steps, EPS)
    assert not (missed & blocked).any()
    s0, s1 = robot.clip_to_step_boxes(origins, targets - origins, np.ones(len(steps)), steps)
    in_box = s1 >= s0
    assert blocked.sum() > 500 and (missed & in_box).sum() > 0.2 * in_box.sum()


def test_far_cameras_take_clipped_robot_rays_and_match_brute_force():
    """Cameras beyond the unclipped box (and some inside it, in one batch) agree with the reference."""
    rng = np.random.default_rng(21)
    config = RewardConfig(n_perturb=1, sigma_pos=0.01, sigma_rot=0.01, surface_eps=EPS)
    far_seen = 0
    for _ in range(20):
        scene, robot_tv3, robot_f3, q, T_cam = random_scene(rng)
        T = len(q)
        T_cam = T_cam.copy()
        view = T_cam[0, :, :3, 2]  # move the first candidate back along its optical axis
        T_cam[0, :, :3, 3] -= view * rng.uniform(1.0, 3.0)
        reward = VisibilityReward(CAMERA, config)
        reward.prepare(q, np.zeros((T, 10)), robot_tv3, robot_f3, scene)
        T_all = perturb_camera_poses(T_cam, reward._dpos, reward._dR)
        c = T_all[..., :3, 3].reshape(-1, 3)
        far = (c < reward._robot.unclipped_lo).any(axis=-1) | (c > reward._robot.unclipped_hi).any(axis=-1)
        far_seen += int(far.any() and not far.all())
        expected = reference_visibility(scene, robot_tv3, robot_f3, q, T_all, config.margin_px)
        np.testing.assert_array_equal(reward.visibility(T_all), expected)
    assert far_seen >= 10 and _UNCLIPPED_REACH > 0


def test_surface_eps_semantics_on_thin_walls():
    """A point touching the far face of a wall thinner than eps is visible; farther behind it is not."""
    for thickness, gap, expected in [(0.004, 0.0, False), (0.004, 0.02, True), (0.02, 0.0, True)]:
        wall = trimesh.creation.box([1.0, 1.0, thickness])  # faces at z = +-thickness / 2
        occ = MeshOcclusion(wall.vertices, wall.faces)
        q = np.array([[0.1, 0.2, -thickness / 2 - gap]])
        blocked = occ.segments_blocked(np.array([[0.0, 0.0, 1.0]]), q, surface_eps=0.01)
        assert blocked[0] == expected, (thickness, gap)
    # A point on the camera-facing surface is not hidden by that surface.
    box = trimesh.creation.box([0.2, 0.2, 0.2])
    occ = MeshOcclusion(box.vertices, box.faces)
    assert not occ.segments_blocked(np.array([[0.0, 0.0, 1.0]]), np.array([[0.03, -0.05, 0.1]]), 0.01)[0]
    assert occ.segments_blocked(np.array([[0.0, 0.0, 1.0]]), np.array([[0.03, -0.05, -0.1]]), 0.01)[0]


def test_stepwise_scene_isolates_steps():
    """Step t's segments meet only the robot posed at step t, wherever the other steps are."""
    box = trimesh.creation.box([0.1, 0.1, 0.1])
    positions = np.array(
        [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [3.0, -2.0, 1.0], [0.0, 0.5, 0.0]]
    )
    occ = StepwiseMeshOcclusion(box.vertices[None] + positions[:, None], box.faces)
    c = np.array([[0.0, 0.0, 1.0]] * 5)
    q = np.array([[0.0, 0.0, -1.0]] * 5)
    np.testing.assert_array_equal(
        occ.segments_blocked(c, q, np.arange(5), 0.01), [True, False, True, False, False]
    )
    # Segments that start inside another step's box and end inside this step's box.
    c2 = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    q2 = np.array([[0.0, 0.5, 0.0], [0.5, 0.0, 0.0]])
    np.testing.assert_array_equal(occ.segments_blocked(c2, q2, np.array([4, 1]), 0.01), [True, True])
    np.testing.assert_array_equal(occ.segments_blocked(c2, q2, np.array([3, 3]), 0.01), [False, False])


def test_terms_follow_the_paper_formulas():
    cam = np.array([[[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]])  # (M=1, T=2, 3)
    q = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.5]], [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    d = np.array([1.0, 0.5, 2.0, 1.0])
    np.testing.assert_allclose(r_close(cam, q), [np.exp(-d).mean()])
    np.testing.assert_allclose(r_close(cam, q, "peak", 0.3), [np.exp(-np.abs(d - 0.3)).mean()])
    a = np.array([[0.0, 0.1, 1.0], [0.0, 0.0, 1.7]])
    np.testing.assert_allclose(r_safe(cam, a, 0.1), [-(np.exp(-1.0) + np.exp(-3.0)) / 2])
    r_j = np.array([[0.5, 1.0, 0.75]])
    np.testing.assert_allclose(r_margin(r_j, 0.1), [0.5 * (1 - 0.1 * np.var([0.5, 1.0, 0.75]))])
    np.testing.assert_allclose(r_vis(np.array([[[True, False], [True, True]]])), [0.75])


def test_total_reward_composition_and_determinism():
    rng = np.random.default_rng(0)
    scene, robot_tv3, robot_f3, q, T_cam = random_scene(rng)
    T = q.shape[0]
    gripper = np.concatenate([q.mean(axis=1), np.zeros((T, 7))], axis=1)
    config = RewardConfig(lambda_close=0.5, lambda_margin=0.1, lambda_safe=1.0, n_perturb=5, seed=3)
    reward = VisibilityReward(CAMERA, config)
    reward.prepare(q, gripper, robot_tv3, robot_f3, scene)
    v = camera_pose9_from_transform(T_cam)
    total, terms = reward(v)
    np.testing.assert_allclose(
        total, terms["vis"] + 0.5 * terms["close"] + 0.1 * terms["margin"] + 1.0 * terms["safe"]
    )
    np.testing.assert_allclose(terms["vis"], r_vis(reward.visibility(camera_pose9_to_transform(v))))
    # A candidate's reward does not depend on the batch it is scored in (same seed -> same perturbations).
    total_rev, _ = reward(v[::-1])
    np.testing.assert_array_equal(total_rev[::-1], total)
    total_one, _ = reward(v[1:])
    np.testing.assert_array_equal(total_one, total[1:])
    other = VisibilityReward(CAMERA, config)
    other.prepare(q, gripper, robot_tv3, robot_f3, scene)
    np.testing.assert_array_equal(other(v)[0], total)


def test_bad_inputs_raise_clear_errors():
    reward = VisibilityReward(CAMERA, RewardConfig())
    with pytest.raises(RuntimeError, match="prepare"):
        reward(np.zeros((1, 2, 9)))
    with pytest.raises(ValueError, match=r"query_points_tn3 must be \(T, N, 3\)"):
        reward.prepare(np.zeros((2, 3)), np.zeros((2, 10)))
    with pytest.raises(ValueError, match="gripper_pose_t10"):
        reward.prepare(np.zeros((2, 3, 3)), np.zeros((3, 10)))
    with pytest.raises(ValueError, match="robot_faces_f3"):
        reward.prepare(np.zeros((2, 3, 3)), np.zeros((2, 10)), robot_vertices_tv3=np.zeros((2, 4, 3)))
    with pytest.raises(ValueError, match="face indices"):
        reward.prepare(np.zeros((2, 3, 3)), np.zeros((2, 10)), np.zeros((2, 3, 3)), np.array([[0, 1, 3]]))
    reward.prepare(np.zeros((2, 3, 3)), np.zeros((2, 10)))
    with pytest.raises(ValueError, match=r"camera_pose_mt9 must be \(M, 2, 9\)"):
        reward(np.zeros((1, 3, 9)))
    with pytest.raises(ValueError, match="close_mode"):
        RewardConfig(close_mode="far")


def test_scene_bvh_is_reused_until_the_mesh_changes():
    wall = trimesh.creation.box([1.0, 1.0, 0.01])
    q = np.zeros((1, 1, 3))
    q[0, 0, 2] = -0.2  # behind the wall
    T_cam = look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3))[None, None]
    reward = VisibilityReward(CAMERA, RewardConfig(n_perturb=0))
    reward.prepare(q, np.zeros((1, 10)), scene_mesh=wall)
    first = reward._scene
    reward.prepare(q, np.zeros((1, 10)), scene_mesh=wall)
    assert reward._scene is first
    assert not reward.visibility(T_cam)[0, 0, 0]
    wall.apply_translation([0.0, 0.0, -1.0])  # now behind the point
    reward.prepare(q, np.zeros((1, 10)), scene_mesh=wall)
    assert reward._scene is not first
    assert reward.visibility(T_cam)[0, 0, 0]
    reward.prepare(q, np.zeros((1, 10)))
    assert reward._scene is None


def test_threaded_queries_match_single_threaded():
    rng = np.random.default_rng(5)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    origins, targets = rng.normal(size=(20000, 3)), rng.normal(size=(20000, 3)) * 0.2
    one = MeshOcclusion(sphere.vertices, sphere.faces, num_threads=1).segments_blocked(origins, targets, EPS)
    three = MeshOcclusion(sphere.vertices, sphere.faces, num_threads=3).segments_blocked(
        origins, targets, EPS
    )
    np.testing.assert_array_equal(one, three)
    assert 0.2 < one.mean() < 0.9


def test_fused_pass_reproduces_the_term_functions_exactly():
    """The reward's one-pass terms equal the paper-formula functions on the same poses, bit for bit."""
    rng = np.random.default_rng(7)
    scene, robot_tv3, robot_f3, q, T_cam = random_scene(rng)
    T = q.shape[0]
    gripper = np.concatenate([q.mean(axis=1), np.zeros((T, 7))], axis=1)
    v = camera_pose9_from_transform(T_cam)
    v = np.concatenate([v, v + rng.normal(size=v.shape) * 0.05])  # some points leave the view
    for close_mode in ("paper", "peak"):
        config = RewardConfig(n_perturb=3, close_mode=close_mode, seed=2)
        reward = VisibilityReward(CAMERA, config)
        reward.prepare(q, gripper, robot_tv3, robot_f3, scene)
        _, terms = reward(v)
        T_all = perturb_camera_poses(camera_pose9_to_transform(v), reward._dpos, reward._dR)
        vis_all = r_vis(reward.visibility(T_all))  # (M, 1 + J)
        np.testing.assert_array_equal(terms["vis"], vis_all[:, 0])
        np.testing.assert_array_equal(terms["margin"], r_margin(vis_all[:, 1:], config.lambda_var))
        np.testing.assert_array_equal(terms["close"], r_close(v[..., :3], q, close_mode, config.close_peak))
        np.testing.assert_array_equal(terms["safe"], r_safe(v[..., :3], gripper[:, :3], config.sigma_safe))
        assert 0 < terms["vis"].mean() < 1


def test_view_planner_scores_as_one_visibility_reward_per_element_and_keeps_the_scene_bvh():
    from lerobot_egoavflow.planning.view_planner import ViewPlanner

    rng = np.random.default_rng(3)
    T, N, M = 4, 6, 5
    q_btn3 = rng.uniform(-0.1, 0.1, (2, T, N, 3))
    gripper_bt10 = np.zeros((2, T, 10))
    gripper_bt10[..., :3] = rng.uniform(-0.2, 0.2, (2, T, 3))
    poses = np.stack(
        [
            look_at(np.array([0.3 * np.cos(a), 0.3 * np.sin(a), -0.4]), np.zeros(3))
            for a in np.linspace(0, 3, M)
        ]
    )
    cameras_bmt9 = np.broadcast_to(camera_pose9_from_transform(poses)[None, :, None], (2, M, T, 9)).copy()
    board = trimesh.creation.box([0.1, 0.1, 0.01], transform=make_transform(np.eye(3), [0.05, 0.0, -0.15]))
    config = RewardConfig(n_perturb=2)
    planner = ViewPlanner(CAMERA, config, use_robot_mesh=False)
    planner.set_scene_mesh(board)
    rewards, terms = planner.reward(q_btn3, gripper_bt10)(cameras_bmt9)
    for b in range(2):
        reference = VisibilityReward(CAMERA, config)
        reference.prepare(q_btn3[b], gripper_bt10[b], scene_mesh=board)
        expected, expected_terms = reference(cameras_bmt9[b])
        np.testing.assert_array_equal(rewards[b], expected)
        np.testing.assert_array_equal(terms["vis"][b], expected_terms["vis"])
    assert 0 < terms["vis"].min() < terms["vis"].max() <= 1  # the board hides some points from some poses
    scenes = [reward._scene for reward in planner._rewards]
    planner.reward(q_btn3, gripper_bt10)
    assert [reward._scene for reward in planner._rewards] == scenes  # same mesh: BVH kept
    config.lambda_close = 0.9  # a changed parameter makes new rewards
    planner.reward(q_btn3, gripper_bt10)
    assert planner._rewards[0].config.lambda_close == 0.9


def test_the_reward_poses_the_widowx_ai_unless_a_checkpoint_names_its_arm():
    """New policies cast against the paper's arm; a saved checkpoint keeps the arm it was trained with."""
    from checkpoint_fixture import FIXTURE_DIR
    from lerobot.configs import PreTrainedConfig
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig

    from lerobot_egoavflow.planning.view_planner import ViewPlanner
    from lerobot_egoavflow.robots import DEFAULT_MANIPULATION_ARM

    assert EgoAVFlowConfig().robot == DEFAULT_MANIPULATION_ARM == "widowx_ai"
    assert ViewPlanner(CAMERA, RewardConfig()).robot == "widowx_ai"
    assert PreTrainedConfig.from_pretrained(FIXTURE_DIR).robot == "wx250s"


@pytest.fixture(scope="module")
def seeded_env_arm():  # builds a task env (about 10 s): its one test is marked slow
    """The sim env's WidowX AI on a seeded state: the observed gripper pose, the env's tool pose and
    link poses (marker frame), its joint angles and its commanded finger position."""
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
    from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

    env = EgoAVFlowEnv("spray", pixels=False, render_mode=None, image_size=(60, 80))
    try:
        obs, _ = env.reset(seed=7)
        # A second, different pose: the gripper moved 5 cm forward and 3 cm down, closed.
        T_marker_gripper = gripper_pose10_to_transform(obs["agent_pos"])[0]
        target = T_marker_gripper.copy()
        target[:3, 3] += T_marker_gripper[:3, :3] @ np.array([0.05, 0.0, 0.0]) + np.array([0.0, 0.0, 0.03])
        action = np.concatenate([gripper_pose10_from_transform(target, 1.0), obs["camera_pose"]])
        for _ in range(3):
            obs, *_ = env.step(action)
        sc = env.scene
        links = {
            sc.model.body(b).name.removeprefix(env.wx.prefix): T_MARKER_WORLD @ sc.body_pose(b)
            for b in env.wx.bodies
        }
        yield {
            "gripper_10": np.asarray(obs["agent_pos"], dtype=np.float64),
            "T_marker_tool": T_MARKER_WORLD @ sc.body_pose(env.wx.tool_body),
            "links": links,
            "q": sc.data.qpos[env.wx.qpos_adr].copy(),
            "fingers": sc.data.qpos[env.wx.finger_qpos_adr[:1]].copy(),
            "T_marker_base": env.wx.T_marker_base,
            "T_tool_gripper": env.T_tool_gripper,
        }
    finally:
        env.close()


@pytest.mark.slow
def test_the_planner_poses_the_arm_the_env_runs_for_the_same_gripper_pose(seeded_env_arm):
    """Known answer: from the env's observed gripper-equivalent pose, the planner's IK puts the tool point
    where the env's WidowX AI has it, and its reward mesh is the arm's planning mesh at the env's joints."""
    from lerobot_egoavflow.planning.view_planner import ViewPlanner
    from lerobot_egoavflow.robots import get_robot_config

    s = seeded_env_arm
    robot = get_robot_config("widowx_ai")
    np.testing.assert_allclose(s["T_tool_gripper"], robot.T_tool_gripper)  # one offset, the arm's
    assert robot.gripper_frame_offset_m == 0.04
    planner = ViewPlanner(CAMERA, RewardConfig(), robot="widowx_ai")
    vertices_tv3, faces = planner.robot_mesh(s["gripper_10"][None], 0)
    q = planner._ik_warm_start[0][1]
    kin = planner._kinematics
    T_marker_tool = s["T_marker_base"] @ kin.forward(q)[0]
    # IK tolerance: 1 mm, 0.01 rad; the 10-D observation is float32.
    np.testing.assert_allclose(T_marker_tool[:3, 3], s["T_marker_tool"][:3, 3], atol=1.5e-3)
    np.testing.assert_allclose(T_marker_tool[:3, :3], s["T_marker_tool"][:3, :3], atol=0.015)
    # Every link of the arm the reward poses sits where the env's MuJoCo body is.
    T_base_links = kin.forward_all(q, s["fingers"])
    shared = sorted(set(T_base_links) & set(s["links"]))
    assert len(shared) >= 7, shared
    for name in shared:
        np.testing.assert_allclose(
            (s["T_marker_base"] @ T_base_links[name][0])[:3, 3],
            s["links"][name][:3, 3],
            atol=3e-3,
            err_msg=name,
        )
    # The reward's occluder: the planning mesh posed at the env's own joint angles (same fingers).
    fingers = robot.finger_position(s["gripper_10"][9:10])
    expected = kin.posed_vertices(s["q"][None], s["T_marker_base"], fingers)
    assert vertices_tv3.shape == expected.shape and len(faces) > 0
    np.testing.assert_allclose(vertices_tv3, expected, atol=4e-3)
    # Posed as the tool pose itself (offset 0, the legacy planning), the arm falls 4 cm short.
    legacy = ViewPlanner(CAMERA, RewardConfig(), robot="widowx_ai", gripper_frame_offset_m=0.0)
    legacy.robot_mesh(s["gripper_10"][None], 0)
    T_legacy = s["T_marker_base"] @ legacy._kinematics.forward(legacy._ik_warm_start[0][1])[0]
    assert np.linalg.norm(T_legacy[:3, 3] - s["T_marker_tool"][:3, 3]) == pytest.approx(0.04, abs=2e-3)


def test_policies_plan_with_the_arms_offset_and_old_checkpoints_with_none():
    """A new config records the arm's offset in config.json; one saved without the key loads with 0."""
    import json
    import tempfile

    from checkpoint_fixture import FIXTURE_DIR
    from lerobot.configs import PreTrainedConfig
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig

    assert "gripper_frame_offset_m" not in json.loads((FIXTURE_DIR / "config.json").read_text())
    assert PreTrainedConfig.from_pretrained(FIXTURE_DIR).gripper_frame_offset_m == 0.0
    overridden = PreTrainedConfig.from_pretrained(
        FIXTURE_DIR, cli_overrides=["--gripper_frame_offset_m=0.02"]
    )
    assert overridden.gripper_frame_offset_m == 0.02  # the caller's override wins over the legacy value
    cfg = EgoAVFlowConfig()
    assert (
        cfg.gripper_frame_offset_m == 0.04 and EgoAVFlowConfig(robot="wx250s").gripper_frame_offset_m == 0.04
    )
    with tempfile.TemporaryDirectory() as tmp:
        cfg.save_pretrained(tmp)
        assert json.loads((Path(tmp) / "config.json").read_text())["gripper_frame_offset_m"] == 0.04
        assert PreTrainedConfig.from_pretrained(tmp) == cfg
