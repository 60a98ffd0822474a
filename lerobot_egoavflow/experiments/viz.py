"""``egoavflow-viz``: a rerun recording of one simulated episode and a PNG snapshot of one replan.

The recording (rerun's file sink, offline; open it with ``rerun FILE.rrd``) shows, on the ``step``
timeline, in MuJoCo's world frame (z up):

* ``world/scene``: the table, board and fixtures; ``world/bodies/*``: the WidowX, the Z1 and the
  object, posed at every step;
* ``world/camera``: the D435 (pinhole frustum, and its ray-cast image when rendered);
* ``world/flow/observed``: the tracked query points (green: indicator 1, red: 0) and their trails;
* ``world/los``: the lines of sight from the camera to the true query points, green when visible,
  red when blocked or outside the image (the paper's method figure);
* ``world/plan/*``, logged at each replan: the predicted 3D flow (f), the predicted gripper path
  (pi_r), the chosen camera trajectory with frusta, and the SVDD candidates at every denoising step
  (``candidates/k{k}``) as paths and frusta coloured by reward (viridis, low to high);
* ``metrics/*``: visible fraction, R_vis per step, the chosen plan's reward terms.

The snapshot (matplotlib 3D) shows one replan the same way: scene and robots, the final SVDD
candidates' frusta coloured by reward, the chosen trajectory, the predicted flow, and the lines of
sight from the best and the worst candidate at one horizon step to the predicted query points,
coloured by the visibility the reward computes (the paper's viewpoints B and A).

"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import trimesh

from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.pose_vector import camera_pose9_to_transform
from lerobot_egoavflow.geometry.se3 import transform_points

DEFAULT_EPISODE_LENGTH = 80  # control steps, as egoavflow-benchmark and the env config
GREEN = (60, 200, 70)
RED = (230, 50, 40)
GOLD = (250, 200, 40)


# ---------------------------------------------------------------------------------------------- meshes
def geom_mesh(model: mujoco.MjModel, g: int, sections: int = 20) -> trimesh.Trimesh | None:
    """The primitive of MuJoCo geom ``g`` as a mesh in the geom's own frame (None for unsupported types)."""
    kind, size = model.geom_type[g], model.geom_size[g]
    G = mujoco.mjtGeom
    if kind == G.mjGEOM_BOX:
        return trimesh.creation.box(extents=2.0 * size)
    if kind == G.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=size[0], height=2.0 * size[1], sections=sections)
    if kind == G.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=3, radius=size[0])
    if kind == G.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(height=2.0 * size[1], radius=size[0], count=[sections, sections // 2])
    if kind == G.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        mesh.apply_scale(size)
        return mesh
    return None


def _geom_local_transform(model: mujoco.MjModel, g: int) -> np.ndarray:
    """``T_body_geom`` from the model (geom_pos, geom_quat)."""
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, model.geom_quat[g])
    T = np.eye(4)
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = model.geom_pos[g]
    return T


def geoms_in_groups(model: mujoco.MjModel, groups: tuple[int, ...]) -> list[int]:
    return [g for g in range(model.ngeom) if int(model.geom_group[g]) in groups]


def world_mesh(model: mujoco.MjModel, data: mujoco.MjData, geoms: list[int]) -> trimesh.Trimesh:
    """The listed geoms posed as in ``data`` (after a kinematics pass), one mesh in the world frame."""
    parts = []
    for g in geoms:
        mesh = geom_mesh(model, g)
        if mesh is None:
            continue
        T = np.eye(4)
        T[:3, :3] = data.geom_xmat[g].reshape(3, 3)
        T[:3, 3] = data.geom_xpos[g]
        mesh.apply_transform(T)
        parts.append(mesh)
    return trimesh.util.concatenate(parts) if parts else trimesh.Trimesh()


# ---------------------------------------------------------------------------------------------- geometry
def frustum_segments(T_world_cam: np.ndarray, camera: PinholeCamera, depth: float = 0.06) -> np.ndarray:
    """The 8 edges of a camera frustum of ``depth`` metres, ``(8, 2, 3)`` world points."""
    w, h = camera.width, camera.height
    corners_px = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
    corners_cam = np.stack(
        [
            (corners_px[:, 0] - camera.cx) / camera.fx * depth,
            (corners_px[:, 1] - camera.cy) / camera.fy * depth,
            np.full(4, depth),
        ],
        axis=1,
    )
    c = transform_points(T_world_cam, corners_cam)
    o = T_world_cam[:3, 3]
    return np.array([[o, c[i]] for i in range(4)] + [[c[i], c[(i + 1) % 4]] for i in range(4)])


def reward_colours(rewards: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Viridis colours ``(n, 3)`` uint8 for rewards, low (purple) to high (yellow)."""
    from matplotlib import colormaps

    r = np.asarray(rewards, dtype=np.float64)
    lo = float(np.min(r)) if lo is None else lo
    hi = float(np.max(r)) if hi is None else hi
    x = (r - lo) / (hi - lo) if hi > lo else np.full_like(r, 0.5)
    return (colormaps["viridis"](np.clip(x, 0.0, 1.0))[:, :3] * 255).astype(np.uint8)


def plan_in_world(plan, b: int = 0) -> dict[str, np.ndarray]:
    """A plan's trajectories in the world frame: camera poses, gripper path, flow, candidates."""
    from lerobot_egoavflow.sim.scene import T_WORLD_MARKER

    out = {
        "T_world_cam_t44": T_WORLD_MARKER @ camera_pose9_to_transform(plan.viewpoints[b].double().numpy()),
        "gripper_t3": transform_points(T_WORLD_MARKER, plan.actions[b, :, :3].double().numpy()),
        "flow_tn3": transform_points(T_WORLD_MARKER, plan.future_flow[b, :, :, :3].double().numpy()),
    }
    if plan.candidates is not None:
        cand = plan.candidates[:, b].double().numpy()  # (K, M, T, 9)
        out["T_world_cand_kmt44"] = T_WORLD_MARKER @ camera_pose9_to_transform(cand)
        out["cand_rewards_km"] = plan.candidate_rewards[:, b].double().numpy()
        out["chosen_k"] = plan.chosen[:, b].numpy()
    return out


def planned_visibility(
    policy, plan, scene_mesh: trimesh.Trimesh, poses_marker_mt9: np.ndarray, b: int = 0
) -> np.ndarray:
    """r^vis (M, T, N) of camera trajectories against the predicted query points and the scene mesh
    (no robot mesh), computed by the policy's reward code (:class:`VisibilityReward`)."""
    from lerobot_egoavflow.planning.visibility_reward import RewardConfig, VisibilityReward

    reward = VisibilityReward(policy.camera, RewardConfig(margin_px=policy.config.reward.margin_px))
    reward.prepare(
        plan.future_flow[b, :, :, :3].double().numpy(),
        plan.actions[b, :, :10].double().numpy(),
        None,
        None,
        scene_mesh,
    )
    return reward.visibility(camera_pose9_to_transform(poses_marker_mt9))


# ---------------------------------------------------------------------------------------------- rerun
class EpisodeRecorder:
    """An ``on_step`` callback for :meth:`PolicyRunner.run_episode` that logs to a rerun recording."""

    def __init__(self, env, policy, path: Path, frustum_depth: float = 0.06):
        import rerun as rr

        from lerobot_egoavflow.sim.scene import GROUP_SCENE

        self.rr = rr
        self.env, self.policy = env, policy
        self.rec = rr.RecordingStream("egoavflow_viz")
        self.rec.save(str(path))
        self.frustum_depth = frustum_depth
        self.camera = env.camera
        self.trail: list[np.ndarray] = []
        self.snapshots: list[dict] = []  # per replan: the state it was planned from (for the PNG)
        self._prev: dict | None = None
        m = env.scene.model
        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        data = mujoco.MjData(m)
        mujoco.mj_kinematics(m, data)
        for g in geoms_in_groups(m, (GROUP_SCENE,)):
            self._log_mesh(f"world/scene/geom_{g}", g, world=data)
        # Moving bodies: meshes once in the body frame, a transform per step.
        self.bodies = sorted(
            {
                int(m.geom_bodyid[g])
                for g in range(m.ngeom)
                if int(m.geom_group[g]) != GROUP_SCENE and int(m.geom_bodyid[g]) != 0
            }
        )
        for body in self.bodies:
            for g in [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) == body]:
                self._log_mesh(f"{self._body_path(body)}/geom_{g}", g)
        rec.log(
            "world/camera/pinhole",
            rr.Pinhole(
                focal_length=[self.camera.fx, self.camera.fy],
                principal_point=[self.camera.cx, self.camera.cy],
                width=self.camera.width,
                height=self.camera.height,
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.1,
            ),
            static=True,
        )

    def _body_path(self, body: int) -> str:
        name = self.env.scene.model.body(body).name or f"body_{body}"
        return "world/bodies/" + name.replace("/", "_")

    def _log_mesh(self, path: str, g: int, world: mujoco.MjData | None = None) -> None:
        m = self.env.scene.model
        mesh = geom_mesh(m, g)
        if mesh is None:
            return
        if world is not None:
            T = np.eye(4)
            T[:3, :3] = world.geom_xmat[g].reshape(3, 3)
            T[:3, 3] = world.geom_xpos[g]
        else:
            T = _geom_local_transform(m, g)
        mesh.apply_transform(T)
        rgba = (np.clip(m.geom_rgba[g], 0, 1) * 255).astype(np.uint8)
        self.rec.log(
            path,
            self.rr.Mesh3D(
                vertex_positions=mesh.vertices,
                triangle_indices=mesh.faces,
                vertex_normals=mesh.vertex_normals,
                albedo_factor=rgba,
            ),
            static=True,
        )

    def __call__(self, t: int, obs: dict, info: dict, plan, replanned: bool) -> None:
        rr, rec, env = self.rr, self.rec, self.env
        from lerobot_egoavflow.sim.scene import T_WORLD_MARKER

        if replanned and self._prev is not None:
            # Still on the previous step's time: the plan was made from that step's observation.
            self.snapshots.append({**self._prev, "plan": plan})
            self._log_plan(plan)
        rec.set_time("step", sequence=t)
        d = env.scene.data
        for body in self.bodies:
            rec.log(
                self._body_path(body),
                rr.Transform3D(translation=d.xpos[body], mat3x3=d.xmat[body].reshape(3, 3)),
            )
        T_world_cam = env.T_world_cam()
        rec.log("world/camera", rr.Transform3D(translation=T_world_cam[:3, 3], mat3x3=T_world_cam[:3, :3]))
        if "pixels" in obs:
            rec.log("world/camera/pinhole/image", rr.Image(obs["pixels"]["ego"]))
        flow = np.asarray(obs["flow"], dtype=np.float64)
        observed = transform_points(T_WORLD_MARKER, flow[:, :3])
        self.trail.append(observed)
        colours = np.where(flow[:, 3:4] > 0.5, GREEN, RED).astype(np.uint8)
        rec.log("world/flow/observed", rr.Points3D(observed, colors=colours, radii=0.006))
        if len(self.trail) > 1:
            rec.log(
                "world/flow/observed_trail",
                rr.LineStrips3D(np.stack(self.trail, axis=1), radii=0.002, colors=(90, 200, 90)),
            )
        true_points = env.task_spec.points_world(env.object_pose_world())
        visible = np.asarray(info["visible"], dtype=bool)
        rec.log(
            "world/los",
            rr.LineStrips3D(
                [[T_world_cam[:3, 3], p] for p in true_points],
                colors=np.where(visible[:, None], GREEN, RED).astype(np.uint8),
                radii=0.0015,
            ),
        )
        rec.log("metrics/visible_fraction", rr.Scalars(float(info["visible_fraction"])))
        rec.log("metrics/r_vis", rr.Scalars(float(info["r_vis"])))
        self._prev = {"t": t, "qpos": d.qpos.copy(), "info": dict(info), "T_world_cam": T_world_cam}

    def _log_plan(self, plan) -> None:
        rr, rec = self.rr, self.rec
        w = plan_in_world(plan)
        rec.log(
            "world/plan/flow",
            rr.LineStrips3D(np.transpose(w["flow_tn3"], (1, 0, 2)), radii=0.003, colors=(40, 140, 255)),
        )
        rec.log("world/plan/gripper", rr.LineStrips3D([w["gripper_t3"]], radii=0.003, colors=(240, 120, 30)))
        T_cam = w["T_world_cam_t44"]
        rec.log("world/plan/chosen/path", rr.LineStrips3D([T_cam[:, :3, 3]], radii=0.004, colors=GOLD))
        frusta = np.concatenate([frustum_segments(T, self.camera, self.frustum_depth) for T in T_cam[::4]])
        rec.log("world/plan/chosen/frusta", rr.LineStrips3D(frusta, radii=0.0015, colors=GOLD))
        if "T_world_cand_kmt44" in w:
            T_kmt, r_km = w["T_world_cand_kmt44"], w["cand_rewards_km"]
            lo, hi = float(r_km.min()), float(r_km.max())
            j = min(self.policy.config.n_action_steps, T_kmt.shape[2]) - 1
            for k in range(T_kmt.shape[0]):
                colours = reward_colours(r_km[k], lo, hi)
                rec.log(
                    f"world/plan/candidates/k{k}/paths",
                    rr.LineStrips3D(T_kmt[k, :, :, :3, 3], radii=0.0015, colors=colours),
                )
                segs = np.stack(
                    [frustum_segments(T, self.camera, self.frustum_depth) for T in T_kmt[k, :, j]]
                )
                rec.log(
                    f"world/plan/candidates/k{k}/frusta",
                    rr.LineStrips3D(
                        segs.reshape(-1, 2, 3), radii=0.001, colors=np.repeat(colours, 8, axis=0)
                    ),
                )
        for name, value in plan.reward_terms.items():
            rec.log(f"metrics/plan_{name}", rr.Scalars(float(value[0])))
        if plan.reward is not None:
            rec.log("metrics/plan_reward", rr.Scalars(float(plan.reward[0])))

    def close(self) -> None:
        self.rec.flush()


# ---------------------------------------------------------------------------------------------- snapshot
class _Box:
    """The drawn region of a 3D axes; matplotlib does not clip 3D lines, so they are clipped here."""

    def __init__(self, lo_3: np.ndarray, hi_3: np.ndarray):
        self.lo, self.hi = lo_3, hi_3

    def inside(self, p_n3: np.ndarray) -> np.ndarray:
        return np.all((p_n3 >= self.lo) & (p_n3 <= self.hi), axis=-1)

    def line(self, ax, p_n3: np.ndarray, **kw) -> None:
        """A polyline broken where it leaves the box."""
        p = np.where(self.inside(p_n3)[:, None], p_n3, np.nan)
        ax.plot(*p.T, **kw)

    def segments(self, ax, segs_s23: np.ndarray, **kw) -> None:
        """Line segments, those with an end outside the box left out."""
        from mpl_toolkits.mplot3d.art3d import Line3DCollection

        keep = self.inside(segs_s23).all(axis=1)
        if keep.any():
            ax.add_collection3d(Line3DCollection(segs_s23[keep], **kw))


def _los_segments(c_3: np.ndarray, q_n3: np.ndarray) -> np.ndarray:
    return np.stack([np.broadcast_to(c_3, q_n3.shape), q_n3], axis=1)


def plot_replan(env, policy, snapshot: dict, path: Path, horizon_step: int | None = None) -> dict:
    """The PNG of one replan (see the module docstring); returns the numbers drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from lerobot_egoavflow.sim.scene import GROUP_SCENE

    green, red = "#92D050", "#E82A27"  # the paper's lines of sight
    plan = snapshot["plan"]
    m = env.scene.model
    data = mujoco.MjData(m)
    data.qpos[:] = snapshot["qpos"]
    mujoco.mj_kinematics(m, data)
    w = plan_in_world(plan)
    T = w["T_world_cam_t44"].shape[0]
    j = min(policy.config.n_action_steps, T) - 1 if horizon_step is None else int(horizon_step)
    scene_marker = env.static_scene_mesh()
    T_now = snapshot["T_world_cam"]
    true_points = env.task_spec.points_world(_object_pose(env, data))
    seen = np.asarray(snapshot["info"]["visible"], dtype=bool)

    # The task area: the fixtures, both arms' bases and the camera now (a wild plan may leave it).
    scene_geoms = [
        g for g in geoms_in_groups(m, (GROUP_SCENE,)) if g not in (env.scene.table_geom, env.scene.board_geom)
    ]
    fixtures = world_mesh(m, data, scene_geoms)
    keep = np.concatenate(
        [
            fixtures.bounds,
            T_now[:3, 3][None],
            env.scene.wx.T_world_base[:3, 3][None],
            env.scene.z1.T_world_base[:3, 3][None],
        ]
    )
    lo, hi = keep.min(0) - 0.1, keep.max(0) + 0.1
    centre, half = (lo + hi) / 2, float(np.max(hi - lo)) / 2
    box = _Box(
        np.array([centre[0] - half, centre[1] - half, 0.0]),
        np.array([centre[0] + half, centre[1] + half, 0.8 * half]),
    )

    fig = plt.figure(figsize=(12, 7.5))
    ax = fig.add_axes((0.0, 0.0, 0.78, 0.95), projection="3d")
    moving = [g for g in range(m.ngeom) if int(m.geom_group[g]) != GROUP_SCENE]
    for geoms, alpha in ((scene_geoms, 0.18), (moving, 0.55)):
        for g in geoms:
            mesh = world_mesh(m, data, [g])
            if len(mesh.faces):
                polys = Poly3DCollection(
                    mesh.vertices[mesh.faces], facecolor=m.geom_rgba[g, :3], edgecolor="none"
                )
                polys.set_alpha(alpha)
                ax.add_collection3d(polys)
    info = {"t": snapshot["t"], "horizon_step": j}
    if "T_world_cand_kmt44" in w:
        # The denoising step where the candidates differ most (the last ones often coincide).
        r_km = w["cand_rewards_km"]
        k = int(np.argmax(r_km.max(axis=1) - r_km.min(axis=1)))
        rewards = r_km[k]
        T_cand = w["T_world_cand_kmt44"][k]  # (M, T, 4, 4)
        colours = reward_colours(rewards) / 255.0
        for mi in range(len(rewards)):
            box.segments(
                ax, frustum_segments(T_cand[mi, j], policy.camera), colors=[colours[mi]], linewidths=1.2
            )
            box.line(ax, T_cand[mi, :, :3, 3], color=colours[mi], lw=0.8, alpha=0.8)
        sm = plt.cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(rewards.min(), rewards.max()))
        cax = fig.add_axes((0.82, 0.25, 0.02, 0.5))
        fig.colorbar(
            sm, cax=cax, label=f"SVDD candidate reward (x0-hat at denoising step {k + 1} of {len(r_km)})"
        )
        # Lines of sight from the best (B) and the worst (A) candidate at step j to the predicted points.
        vis = planned_visibility(
            policy, plan, scene_marker, plan.candidates[k, 0].double().numpy()
        )  # (M, T, N)
        best, worst = int(np.argmax(rewards)), int(np.argmin(rewards))
        n_points = vis.shape[-1]
        summary = []
        # B's label above its camera, A's below (the two are often a few centimetres apart); their
        # rewards in a caption, since mplot3d draws the lines over any text placed in the scene.
        lines = (("B", "best", best, "-", 0.03, "bottom"), ("A", "worst", worst, ":", -0.03, "top"))
        for label, which, mi, ls, dz, va in lines:
            c = T_cand[mi, j, :3, 3]
            segs = _los_segments(c, w["flow_tn3"][j])
            colors = [green if v else red for v in vis[mi, j]]
            box.segments(ax, segs, colors=colors, linewidths=1.3, linestyles=ls)
            if box.inside(c):
                ax.text(c[0], c[1], c[2] + dz, label, fontsize=9, fontweight="bold", va=va)
            summary.append(
                f"{label} ({'solid' if ls == '-' else 'dotted'}): the {which} candidate, reward "
                f"{rewards[mi]:.2f}, {int(vis[mi, j].sum())} of {n_points} predicted points visible"
            )
        fig.text(0.5, 0.06, ";   ".join(summary), ha="center", fontsize=9)
        info.update(
            denoising_step=k,
            best_reward=float(rewards[best]),
            worst_reward=float(rewards[worst]),
            best_visible=int(vis[best, j].sum()),
            worst_visible=int(vis[worst, j].sum()),
        )
    else:
        vis = planned_visibility(policy, plan, scene_marker, plan.viewpoints[0].double().numpy()[None])
        segs = _los_segments(w["T_world_cam_t44"][j, :3, 3], w["flow_tn3"][j])
        box.segments(ax, segs, colors=[green if v else red for v in vis[0, j]], linewidths=1.3)
    # The chosen trajectory, the predicted flow and gripper path; the camera and the query points now.
    T_cam = w["T_world_cam_t44"]
    box.line(ax, T_cam[:, :3, 3], color="#FBD35A", lw=3.0, label="chosen camera trajectory")
    box.segments(ax, frustum_segments(T_cam[j], policy.camera), colors="#C99A00", linewidths=2.0)
    for n in range(w["flow_tn3"].shape[1]):
        box.line(
            ax, w["flow_tn3"][:, n], color="#2878FF", lw=1.5, label="predicted 3D flow" if n == 0 else None
        )
    box.line(ax, w["gripper_t3"], color="#F07820", lw=1.5, ls="--", label="predicted gripper path")
    box.segments(ax, frustum_segments(T_now, env.camera), colors="k", linewidths=1.5)
    box.segments(
        ax,
        _los_segments(T_now[:3, 3], true_points),
        colors=[green if v else red for v in seen],
        linewidths=0.8,
        alpha=0.6,
    )
    ax.scatter(
        *true_points.T,
        color=["#2CA02C" if v else "#D62728" for v in seen],
        s=18,
        depthshade=False,
        label="query points now (green: visible)",
    )
    ax.set_xlim(box.lo[0], box.hi[0])
    ax.set_ylim(box.lo[1], box.hi[1])
    ax.set_zlim(box.lo[2], box.hi[2])
    ax.set_box_aspect((1, 1, 0.4))
    ax.view_init(elev=28, azim=-62)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(loc="upper left", fontsize=8)
    title = (
        f"EgoAVFlow replan at step {snapshot['t']} ({plan.view_sampling}), task '{env.task}': "
        f"lines of sight at horizon step {j + 1} (green visible, red blocked / outside the image)"
    )
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return info


def _object_pose(env, data: mujoco.MjData) -> np.ndarray:
    return env.scene.object_pose(env._obj, data)


# ---------------------------------------------------------------------------------------------- CLI
@dataclass
class VizResult:
    rrd: Path
    png: Path | None
    record: dict  # the episode's benchmark record
    snapshot: dict | None  # what the PNG shows


def record_episode(
    runner,
    out_rrd: Path,
    seed: int = 0,
    method: str = "egoavflow",
    fixed_view: int | None = None,
    png: Path | None = None,
    replan_index: int = 1,
) -> VizResult:
    """Run one episode with ``runner`` (a :class:`~.benchmark.rollout.PolicyRunner`), log it to
    ``out_rrd`` and, with ``png``, draw replan number ``replan_index`` (0 = the first; clipped)."""
    out_rrd.parent.mkdir(parents=True, exist_ok=True)
    recorder = EpisodeRecorder(runner.env, runner.policy, out_rrd)
    record = runner.run_episode(seed, method, fixed_view, on_step=recorder)
    recorder.close()
    shown = None
    if png is not None and recorder.snapshots:
        snap = recorder.snapshots[min(replan_index, len(recorder.snapshots) - 1)]
        png.parent.mkdir(parents=True, exist_ok=True)
        shown = plot_replan(runner.env, runner.policy, snap, png)
    return VizResult(out_rrd, png if shown is not None else None, record, shown)


@dataclass
class EpisodeSetup:
    """What ``egoavflow-viz`` runs: the policy and the env settings of the episode it records."""

    policy_path: Path
    episode_length: int
    wx_start_pose: list | None  # the WidowX's start gripper pose (None: the env's home)


def results_episode_setup(results: Path, task: str, episode_length: int | None = None) -> EpisodeSetup:
    """The episode of an ``egoavflow-benchmark`` folder's evaluation: its policy for ``task``, its
    episode length and the WidowX start pose it evaluated from (``<task>/state.json``), so that a seed
    recorded here is the folder's episode of that seed."""
    from lerobot_egoavflow.experiments.benchmark.stages import trained_policy_dir

    task_dir = results / task
    policy_path = trained_policy_dir(task_dir / "train")
    config_path, state_path = results / "config.json", task_dir / "state.json"
    for path in (config_path, state_path):
        if not path.is_file():
            raise ValueError(
                f"egoavflow-viz: {path} is missing: {results} is not a benchmark folder with {task}"
            )
    config = json.loads(config_path.read_text())
    state = json.loads(state_path.read_text())
    if config.get("start_pose", "demonstrations") == "home":
        start = None
    elif "start_pose" in state:
        start = state["start_pose"]["gripper_pose"]
    else:
        raise ValueError(
            f"egoavflow-viz: {state_path}: no 'start_pose' (the benchmark's evaluation of {task} has not run)"
        )
    if episode_length is None:
        episode_length = int(config.get("episode_length", DEFAULT_EPISODE_LENGTH))
    return EpisodeSetup(policy_path, episode_length, start)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="egoavflow-viz", description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--policy-path", type=Path, help="a pretrained_model folder (lerobot-train checkpoint)")
    src.add_argument(
        "--results",
        type=Path,
        help="an egoavflow-benchmark folder: its policy for --task, its episode length and WidowX start "
        "pose (the folder's episode of --seed)",
    )
    p.add_argument("--task", default="spray", choices=["spray", "doll", "toilet_paper", "towel"])
    p.add_argument(
        "--method", default="egoavflow", choices=["egoavflow", "hvi"], help="view sampling: svdd / prior"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--episode-length",
        type=int,
        default=None,
        help="control steps (default: the --results folder's, else 80)",
    )
    p.add_argument("--out", type=Path, default=Path("outputs/viz/episode.rrd"), help="the rerun recording")
    p.add_argument("--png", type=Path, default=None, help="also write a snapshot of one replan here")
    p.add_argument("--replan", type=int, default=1, help="which replan the PNG shows (0 = the first)")
    p.add_argument(
        "--no-images", action="store_true", help="do not render the camera images into the recording"
    )
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: OMP_NUM_THREADS, else 1, as egoavflow-benchmark's evaluation)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import torch

    from lerobot_egoavflow.experiments.benchmark.rollout import PolicyRunner, evaluation_threads
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv

    try:
        torch.set_num_threads(evaluation_threads(args.threads))
        if args.results is not None:
            setup = results_episode_setup(args.results, args.task, args.episode_length)
        else:
            length = DEFAULT_EPISODE_LENGTH if args.episode_length is None else args.episode_length
            setup = EpisodeSetup(args.policy_path, length, None)
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    if not (setup.policy_path / "config.json").is_file():
        print(
            f"egoavflow-viz: {setup.policy_path} is not a pretrained_model folder (no config.json)",
            file=sys.stderr,
        )
        return 2
    env = EgoAVFlowEnv(
        args.task,
        pixels=not args.no_images,
        episode_length=setup.episode_length,
        wx_start_pose=setup.wx_start_pose,
    )
    runner = PolicyRunner(setup.policy_path, env, device=args.device)
    result = record_episode(runner, args.out, args.seed, args.method, png=args.png, replan_index=args.replan)
    rec = result.record
    print(
        f"{args.task} seed {args.seed} ({args.method}): success {rec['success']}, failure {rec['failure']}, "
        f"mean R_vis {rec['r_vis_mean']:.3f}, {len(rec['replans'])} replans -> {result.rrd}"
        + (f", {result.png}" if result.png else "")
    )
    print(f"open it with: rerun {result.rrd}")
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "EpisodeRecorder",
    "EpisodeSetup",
    "VizResult",
    "frustum_segments",
    "geom_mesh",
    "main",
    "plan_in_world",
    "planned_visibility",
    "plot_replan",
    "record_episode",
    "results_episode_setup",
    "reward_colours",
    "world_mesh",
]
