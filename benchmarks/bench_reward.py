"""Visibility-reward and scene-reconstruction throughput, as ratios against baselines measured in this run.

1. Reward throughput (segment tests / s) against Embree's raw ``OCCLUDED`` query on the same rays,
   the ceiling of any exact method built on these BVHs (target >= 70 %).
2. Against a straightforward loop in the public code's structure: a new intersector for the union of
   scene and robot meshes at every horizon step and a Python loop over candidates and points, one
   ray at a time (target >= 20x faster).
3. TSDF integration frames / s for 640x480 depth (reported; the paper runs nvblox on a GPU).
With ``--arm-mesh``, also the WidowX AI's planning mesh (``RobotKinematics(..., mesh="planning")``)
   against its full STL mesh and the WidowX 250's boxes: the cost of one replan's robot part (pose
   24 configurations, build the reward's robot BVH, one reward call) as ratios, and how often the
   planning mesh and the STLs agree on a ray (cameras around random arm poses) and on the reward's
   segments.

Run: ``python benchmarks/bench_reward.py [--repeats 200] [--threads 1] [--skip-loop] [--stages]
[--spread 0.3] [--arm-mesh]``. ``--stages`` adds where the reward call's time goes, stage by stage (its module
functions wrapped with ``time.perf_counter``); ``--spread`` scatters the candidates so that most look
away (the throughput still counts every segment test, traced or not).
"""

from __future__ import annotations

import argparse
import functools
import time

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

import lerobot_egoavflow.planning.visibility_reward as visibility_reward
from lerobot_egoavflow.geometry import (
    D435_COLOR,
    camera_pose9_from_transform,
    camera_pose9_to_transform,
    make_transform,
)
from lerobot_egoavflow.planning.raycasting import occluded_query, segment_far_parameter
from lerobot_egoavflow.planning.scene_reconstruction import TSDFVolume
from lerobot_egoavflow.planning.visibility_reward import RewardConfig, VisibilityReward, perturb_camera_poses

# The reward call's stages: the module-level functions it runs, in order (see --stages).
STAGES = (
    "_rotations_tm33",
    "compose_rotations",
    "_segments_in_view",
    "_clear_scene_blocked",
    "_clear_robot_blocked",
    "_count_per_pose",
    "r_margin",
    "r_safe",
)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    return make_transform(np.stack([x, np.cross(z, x), z], axis=-1), eye)


def table_scene() -> trimesh.Trimesh:
    """A table with a bowl-like sphere, boxes and a cylinder: about 11k triangles."""
    parts = [trimesh.creation.box([1.2, 0.8, 0.02]).apply_translation([0.0, 0.0, -0.01])]
    parts.append(trimesh.creation.icosphere(subdivisions=4, radius=0.06).apply_translation([0.12, 0.1, 0.06]))
    parts.append(
        trimesh.creation.cylinder(radius=0.04, height=0.2, sections=64).apply_translation([-0.15, 0.05, 0.1])
    )
    for x, y, s in [(0.0, -0.15, 0.08), (0.2, -0.05, 0.05), (-0.05, 0.2, 0.1)]:
        parts.append(trimesh.creation.box([s, s, s]).apply_translation([x, y, s / 2]))
    parts.append(
        trimesh.creation.icosphere(subdivisions=5, radius=0.03).apply_translation([-0.2, -0.2, 0.03])
    )
    return trimesh.util.concatenate(parts)


def robot_meshes(T: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, str]:
    """The WidowX posed along a smooth joint path (the project's kinematics), or a stand-in arm."""
    try:
        from lerobot_egoavflow.robots import WIDOWX_250S, RobotKinematics

        kin = RobotKinematics(WIDOWX_250S)
        q0, q1 = kin.random_joints(2, rng, margin=0.5)
        q = q0 + np.linspace(0.0, 1.0, T)[:, None] * (q1 - q0)
        T_marker_base = make_transform(np.eye(3), np.array([0.0, -0.35, 0.0]))
        return (
            kin.posed_vertices(q, T_marker_base),
            kin.faces,
            f"WidowX 250 ({len(kin.faces)} faces per pose)",
        )
    except Exception as err:  # the robots module is optional for this benchmark
        link = trimesh.creation.capsule(height=0.25, radius=0.03, count=[16, 16])
        poses = [
            make_transform(np.eye(3), np.array([0.1 * np.sin(t / 4), -0.2, 0.15 + 0.05 * np.cos(t / 5)]))
            for t in range(T)
        ]
        verts = np.stack([trimesh.transform_points(link.vertices, P) for P in poses])
        return verts, link.faces, f"capsule stand-in ({len(link.faces)} faces; robots module: {err})"


def make_problem(M: int, T: int, N: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    scene = table_scene()
    verts, faces, robot_name = robot_meshes(T, rng)
    centre = np.array([0.0, 0.0, 0.08])
    q = centre + rng.normal(size=(1, N, 3)) * 0.06 + np.linspace(0, 0.1, T)[:, None, None] * [1.0, 0.5, 0.3]
    gripper = np.zeros((T, 10))
    gripper[:, :3] = q.mean(axis=1) + np.array([0.0, 0.0, 0.1])
    eyes = np.zeros((M, T, 3))
    for m in range(M):
        phi, el = rng.uniform(0, 2 * np.pi), rng.uniform(0.4, 1.0)
        drift = np.linspace(0, 0.3, T) * rng.choice([-1, 1])
        eyes[m] = 0.6 * np.stack(
            [np.cos(el) * np.cos(phi + drift), np.cos(el) * np.sin(phi + drift), np.full(T, np.sin(el))], -1
        )
    T_cam = np.stack([np.stack([look_at(eyes[m, t], q[t].mean(0)) for t in range(T)]) for m in range(M)])
    return scene, verts, faces, robot_name, q, gripper, camera_pose9_from_transform(T_cam)


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def interleaved(fns, repeats: int) -> tuple[list[float], list[float]]:
    """Median wall-clock and CPU (this thread's) seconds of each function, run in turn so that all see
    the same machine load."""
    wall, cpu = [[] for _ in fns], [[] for _ in fns]
    for _ in range(repeats):
        for fn, w, c in zip(fns, wall, cpu, strict=True):
            c0, t0 = time.thread_time(), time.perf_counter()
            fn()
            w.append(time.perf_counter() - t0)
            c.append(time.thread_time() - c0)
    return [float(np.median(x)) for x in wall], [float(np.median(x)) for x in cpu]


def stage_breakdown(reward: VisibilityReward, v: np.ndarray, repeats: int) -> dict[str, float]:
    """Median seconds per reward call of each stage (:data:`STAGES`) and of its Embree queries, by
    wrapping the module's functions for the duration (about 1 us of overhead per wrapped call)."""
    calls: dict[str, float] = {}

    def timed(name, fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            calls[name] = calls.get(name, 0.0) + time.perf_counter() - t0
            return out

        return wrapper

    names = (*STAGES, "occluded_query")
    originals = {name: getattr(visibility_reward, name) for name in names}
    per_call: dict[str, list[float]] = {name: [] for name in (*names, "total")}
    try:
        for name, fn in originals.items():
            setattr(visibility_reward, name, timed(name, fn))
        for _ in range(repeats):
            calls.clear()
            t0 = time.perf_counter()
            reward(v)
            calls["total"] = time.perf_counter() - t0
            for name in per_call:
                per_call[name].append(calls.get(name, 0.0))
    finally:
        for name, fn in originals.items():
            setattr(visibility_reward, name, fn)
    return {name: float(np.median(x)) for name, x in per_call.items()}


def raw_rays(reward: VisibilityReward, T_all: np.ndarray):
    """The float32 rays of every segment, as the engine hands them to Embree (outside the timing)."""
    q = reward.query_points_tn3
    T, N = q.shape[:2]
    c = np.repeat(T_all[..., :3, 3].reshape(-1, 3), N, axis=0)
    target = np.tile(q.reshape(-1, 3), (len(c) // (T * N), 1))
    step = np.tile(np.repeat(np.arange(T), N), len(c) // (T * N))
    d = target - c
    tfar = segment_far_parameter(np.linalg.norm(d, axis=-1), reward.config.surface_eps)
    scene = reward._scene
    scene_rays = ((c - scene.center).astype(np.float32), d.astype(np.float32), tfar.astype(np.float32))
    robot = reward._robot
    s0, s1 = robot.clip_to_step_boxes(c, d, tfar, step)
    live = s1 >= s0  # segments that reach their step's robot box (the others cannot meet the robot)
    start = c[live] + s0[live, None] * d[live] - robot.center + robot.offset_t3[step[live]]
    robot_rays = (start.astype(np.float32), d[live].astype(np.float32), (s1 - s0)[live].astype(np.float32))
    return scene_rays, robot_rays


def public_code_loop(camera, config, scene, robot_tv3, robot_f3, q, T_all) -> np.ndarray:
    """One intersector per horizon step for scene + robot, then one ray per candidate and point."""
    M, P, T = T_all.shape[:3]
    N = q.shape[1]
    visible = np.zeros((M, P, T, N), dtype=bool)
    for t in range(T):
        union = trimesh.util.concatenate([scene, trimesh.Trimesh(robot_tv3[t], robot_f3, process=False)])
        intersector = RayMeshIntersector(union)
        for m in range(M):
            for p in range(P):
                pose = T_all[m, p, t]
                c = pose[:3, 3]
                for i in range(N):
                    p_cam = pose[:3, :3].T @ (q[t, i] - c)
                    if not camera.sees(p_cam, config.margin_px):
                        continue
                    length = np.linalg.norm(q[t, i] - c)
                    hit, _, _ = intersector.intersects_location(
                        [c], [(q[t, i] - c) / length], multiple_hits=False
                    )
                    visible[m, p, t, i] = (
                        len(hit) == 0 or np.linalg.norm(hit[0] - c) >= length - config.surface_eps
                    )
    return visible


def arm_mesh_comparison(args, scene, q, gripper, v) -> None:
    """``--arm-mesh``: replan cost and ray agreement of the WidowX AI's planning mesh (module docstring)."""
    from lerobot_egoavflow.robots import WIDOWX_250S, WIDOWX_AI, RobotKinematics
    from lerobot_egoavflow.robots.planning_mesh import ray_agreement

    rng = np.random.default_rng(7)
    T = q.shape[0]
    T_marker_base = make_transform(np.eye(3), np.array([0.0, -0.35, 0.0]))
    variants = {
        "WidowX 250 boxes": RobotKinematics(WIDOWX_250S),
        "WidowX AI full STL": RobotKinematics(WIDOWX_AI),
        "WidowX AI planning": RobotKinematics(WIDOWX_AI, mesh="planning"),
    }
    config = RewardConfig(n_perturb=args.perturb, num_threads=args.threads)
    times, visibility = {}, {}
    for name, kin in variants.items():
        q0, q1 = kin.random_joints(2, np.random.default_rng(0), margin=0.5)
        q_path = q0 + np.linspace(0.0, 1.0, T)[:, None] * (q1 - q0)
        reward = VisibilityReward(D435_COLOR, config)
        reward.prepare(q, gripper, kin.posed_vertices(q_path, T_marker_base), kin.faces, scene)  # scene BVH

        def replan(kin=kin, q_path=q_path, reward=reward):
            reward.prepare(q, gripper, kin.posed_vertices(q_path, T_marker_base), kin.faces, scene)
            reward(v)

        times[name] = best_of(replan, 3 if "full" in name else 10)
        visibility[name] = reward.visibility(
            perturb_camera_poses(camera_pose9_to_transform(v), reward._dpos, reward._dR)
        )
    base = times["WidowX 250 boxes"]
    print(
        f"\n(arm mesh) robot part of one replan (pose {T} configurations, robot BVH, one reward call), "
        "medians:"
    )
    for name, kin in variants.items():
        print(
            f"    {name:20s} {len(kin.faces):6d} faces per pose  {times[name] * 1e3:8.1f} ms  "
            f"= {times[name] / base:6.1f}x the WidowX 250's, "
            f"{times[name] / times['WidowX AI full STL']:.3f}x the full STL's"
        )
    full, planning = variants["WidowX AI full STL"], variants["WidowX AI planning"]
    q_rays = full.random_joints(args.arm_poses, rng, margin=0.2)
    stats = ray_agreement(full, planning, q_rays, rng, cameras_per_pose=5)
    print(
        f"    camera rays around {args.arm_poses} random arm poses x 5 cameras ({stats['rays']} rays, "
        f"{stats['rays_hit']} blocked by the STLs): agreement {stats['agreement']:.2%}, silhouette IoU "
        f"{stats['iou']:.3f}; STL-blocked rays the planning mesh lets through {stats['missed']}; extra "
        f"blocked rays {stats['extra']} ({stats['extra'] / max(stats['rays_hit'], 1):.1%} of the STLs')"
    )
    agree = visibility["WidowX AI full STL"] == visibility["WidowX AI planning"]
    print(
        f"    the reward's {agree.size} segments on the same arm path: visibility agrees on "
        f"{agree.mean():.2%} (visible with the STLs, hidden by the planning mesh: "
        f"{int((visibility['WidowX AI full STL'] & ~visibility['WidowX AI planning']).sum())}; the "
        f"reverse: {int((~visibility['WidowX AI full STL'] & visibility['WidowX AI planning']).sum())})"
    )


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--candidates", type=int, default=10)
    parser.add_argument("--horizon", type=int, default=24)
    parser.add_argument("--points", type=int, default=6)
    parser.add_argument("--perturb", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--skip-loop", action="store_true", help="skip the (slow) public-code-structure loop")
    parser.add_argument("--stages", action="store_true", help="time the reward call's stages")
    parser.add_argument(
        "--arm-mesh", action="store_true", help="the WidowX AI's planning mesh against its STLs"
    )
    parser.add_argument("--arm-poses", type=int, default=20, help="random arm poses for --arm-mesh's rays")
    parser.add_argument(
        "--spread",
        type=float,
        default=0.0,
        help="add N(0, spread^2) to every candidate's 9-D pose (0: all segments in view, the reference "
        "problem; 0.3: most candidates look away, their segments are dropped before Embree)",
    )
    args = parser.parse_args()
    M, T, N, J = args.candidates, args.horizon, args.points, args.perturb

    scene, robot_tv3, robot_f3, robot_name, q, gripper, v = make_problem(M, T, N)
    if args.spread > 0:
        v = v + np.random.default_rng(1).normal(size=v.shape) * args.spread
    config = RewardConfig(n_perturb=J, num_threads=args.threads)
    reward = VisibilityReward(D435_COLOR, config)
    t_first = best_of(
        lambda: VisibilityReward(D435_COLOR, config).prepare(q, gripper, robot_tv3, robot_f3, scene), 5
    )
    reward.prepare(q, gripper, robot_tv3, robot_f3, scene)
    t_prepare = best_of(lambda: reward.prepare(q, gripper, robot_tv3, robot_f3, scene), 5)
    segments = M * T * N * (1 + J)
    print(f"scene {len(scene.faces)} faces; robot {robot_name} x {T} steps")
    print(f"M={M} T={T} N={N} J={J}: {segments} segment tests per reward call, {args.threads} thread(s)")
    print(
        f"prepare: {t_first * 1e3:.2f} ms with a new scene mesh (scene + robot BVHs), "
        f"{t_prepare * 1e3:.2f} ms per later replan on the same scene (robot BVH only)"
    )

    T_all = perturb_camera_poses(camera_pose9_to_transform(v), reward._dpos, reward._dR)
    vis = reward.visibility(T_all)
    scene_rays, robot_rays = raw_rays(reward, T_all)

    def raw():
        occluded_query(reward._scene.scene, *scene_rays, args.threads)
        occluded_query(reward._robot.scene, *robot_rays, args.threads)

    # Interleaved, so that both see the same machine load; medians over the repeats.
    (t_reward, t_raw), (c_reward, c_raw) = interleaved([lambda: reward(v), raw], args.repeats)
    queried = reward.queried_rays
    print(
        f"\n(1) reward call: {t_reward * 1e3:.2f} ms = {segments / t_reward / 1e6:.2f} M segment tests/s "
        f"over all {segments} segments (all four terms; {vis.mean():.0%} of segments visible); Embree traced "
        f"{queried['scene']} of them on the scene BVH and {queried['robot']} on the robot BVH (the others: "
        "out of view, shorter than surface_eps, blocked by the scene or off their step's robot box)"
    )
    print(
        f"    raw Embree OCCLUDED on the same rays (all {len(scene_rays[2])} segments on the scene BVH, the "
        f"{len(robot_rays[2])} reaching their step's robot box on the robot BVH): {t_raw * 1e3:.2f} ms "
        f"= {segments / t_raw / 1e6:.2f} M segments/s"
    )
    print(
        f"    reward / raw throughput: {t_raw / t_reward:.0%} wall clock, {c_raw / c_reward:.0%} CPU time "
        f"(reward {c_reward * 1e3:.2f} ms, raw {c_raw * 1e3:.2f} ms of CPU; target >= 70 %)"
    )
    if args.stages:
        stages = stage_breakdown(reward, v, args.repeats)
        inside = stages.pop("occluded_query")
        total = stages.pop("total")
        print("    where a reward call's time goes (medians, wrapped stage functions):")
        for name, t in stages.items():
            print(f"      {name:22s} {t * 1e6:7.1f} us")
        print(
            f"      of which Embree          {inside * 1e6:7.1f} us\n"
            f"      rest of __call__         {(total - sum(stages.values())) * 1e6:7.1f} us "
            f"(checks, pose arrays, R_close, the total)\n"
            f"      call                     {total * 1e6:7.1f} us; outside Embree "
            f"{(total - inside) * 1e6:.1f} us"
        )

    if not args.skip_loop:
        t0 = time.perf_counter()
        ref = public_code_loop(D435_COLOR, config, scene, robot_tv3, robot_f3, q, T_all)
        t_loop = time.perf_counter() - t0
        print(
            f"\n(2) public-code-structure loop: {t_loop * 1e3:.0f} ms for the same {segments} segments "
            f"(visibility identical: {bool(np.array_equal(ref, vis))})"
        )
        print(f"    speed-up of the batched reward: {t_loop / t_reward:.0f}x (target >= 20x)")

    if args.arm_mesh:
        arm_mesh_comparison(args, scene, q, gripper, v)

    camera = D435_COLOR
    volume = TSDFVolume(voxel_size=0.01, bounds_min=(-0.5, -0.4, -0.05), bounds_max=(0.5, 0.4, 0.45))
    intersector = RayMeshIntersector(scene)
    dirs_cam = camera.pixel_rays().reshape(-1, 3)
    depths, poses = [], []
    for k in range(4):
        P = look_at(np.array([0.7 * np.cos(k), 0.7 * np.sin(k), 0.5]), np.array([0.0, 0.0, 0.05]))
        dirs = dirs_cam @ P[:3, :3].T
        loc, idx, _ = intersector.intersects_location(
            np.broadcast_to(P[:3, 3], dirs.shape), dirs, multiple_hits=False
        )
        depth = np.zeros(len(dirs))
        depth[idx] = (loc - P[:3, 3]) @ P[:3, 2]
        depths.append(depth.reshape(camera.height, camera.width))
        poses.append(P)
    n_frames = 12
    t0 = time.perf_counter()
    for k in range(n_frames):
        volume.integrate(depths[k % 4], camera, poses[k % 4])
    t_int = (time.perf_counter() - t0) / n_frames
    t0 = time.perf_counter()
    mesh = volume.extract_mesh()
    t_mesh = time.perf_counter() - t0
    n_vox = int(np.prod(volume.dims))
    print(
        f"\n(4) TSDF integration, 640x480 depth, {n_vox / 1e6:.2f} M voxels of 1 cm: "
        f"{1 / t_int:.1f} frames/s "
        f"({t_int * 1e3:.1f} ms/frame); mesh extraction {t_mesh * 1e3:.0f} ms ({len(mesh.faces)} faces)"
    )


if __name__ == "__main__":
    main()
