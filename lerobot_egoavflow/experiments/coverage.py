"""Coverage of fixed viewpoints (paper section V-A): can any single camera keep a task visible?

For fixed views ``v`` and the steps ``t`` of one demonstration, ``k_{v,t}`` is the share of the N
query points visible from ``v`` at ``t`` (unobstructed line of sight AND inside the image), and the
coverage of a view is ``C_v = mean_t 1[k_{v,t} >= 0.7]``. The paper's figure shows the views sorted
by coverage, ``k_{v,t}`` as a heatmap over views and time, and the visibility of the best fixed view
(highest ``C_v``) against the best view at each step (``max_v k_{v,t}``): the gap is what a moving
camera can win.

The pure functions work on a boolean visibility array ``visible_vtn`` (views x steps x points).
:func:`demonstration_coverage` fills it from the simulation: a scripted demonstration (the oracle
of :mod:`lerobot_egoavflow.sim.oracle`) is played in the env, and after every step each fixed view's
visibility of the true query points is ray cast in the true MuJoCo geometry, the demonstrating WidowX
included and the camera arm left out (fixed cameras stand on tripods around the table).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

DEFAULT_THRESHOLD = 0.7  # the paper's "visible" share of query points


# ---------------------------------------------------------------------------------------------- metrics
def visible_share(visible_vtn: np.ndarray) -> np.ndarray:
    """``k_{v,t}``: share of visible query points per view and step, ``(V, T)`` in [0, 1]."""
    visible_vtn = np.asarray(visible_vtn)
    if visible_vtn.ndim != 3 or visible_vtn.shape[-1] == 0:
        raise ValueError(
            f"visible_share: expected a (views, steps, points) array, got shape {visible_vtn.shape}"
        )
    return visible_vtn.astype(np.float64).mean(axis=-1)


def coverage(k_vt: np.ndarray, threshold: float = DEFAULT_THRESHOLD) -> np.ndarray:
    """``C_v = mean_t 1[k_{v,t} >= threshold]``, ``(V,)`` in [0, 1]."""
    k_vt = np.asarray(k_vt, dtype=np.float64)
    if k_vt.ndim != 2 or k_vt.shape[1] == 0:
        raise ValueError(
            f"coverage: expected a (views, steps) array with at least one step, got {k_vt.shape}"
        )
    # A small tolerance so that e.g. 0.7 computed as 7/10 in floating point counts as 0.7.
    return (k_vt >= threshold - 1e-9).mean(axis=1)


def views_by_coverage(c_v: np.ndarray) -> np.ndarray:
    """View indices sorted by descending coverage (ties keep index order)."""
    return np.argsort(-np.asarray(c_v, dtype=np.float64), kind="stable")


def best_view_curves(k_vt: np.ndarray, c_v: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """``(best fixed view, its k over time (T,), per-step best k (T,), per-step best view (T,))``.

    The best fixed view has the highest coverage, ties broken by the higher mean ``k``.
    """
    k_vt = np.asarray(k_vt, dtype=np.float64)
    c_v = np.asarray(c_v, dtype=np.float64)
    best = int(np.lexsort((-k_vt.mean(axis=1), -c_v))[0])
    return best, k_vt[best], k_vt.max(axis=0), k_vt.argmax(axis=0)


@dataclass
class CoverageResult:
    """Everything the coverage figure and ``results.json`` need, for one task."""

    task: str
    seed: int  # the demonstration's episode seed
    threshold: float
    points: str  # which query points k counts: "object" (the env's success test) or "all" N
    n_object_points: int  # the first query points are the object's, the rest the goal's
    visible_vtn: np.ndarray  # (V, T, N) bool: every query point's visibility, per view and step
    T_world_cam_v44: np.ndarray  # (V, 4, 4) the fixed views (MuJoCo world frame, optical frame)
    views: str  # where the views come from: "library" (the Z1's reachable views) or "ring"
    demo_success: bool  # whether the scripted demonstration achieved the task

    @property
    def counted_vtn(self) -> np.ndarray:
        """The visibility of the query points k counts."""
        return self.visible_vtn[..., : self.n_object_points] if self.points == "object" else self.visible_vtn

    @property
    def k_vt(self) -> np.ndarray:
        return visible_share(self.counted_vtn)

    @property
    def c_v(self) -> np.ndarray:
        return coverage(self.k_vt, self.threshold)

    def summary(self) -> dict:
        """JSON-ready numbers: coverage per view, the best fixed view and the per-step best."""
        k, c = self.k_vt, self.c_v
        best, k_best, k_step_best, step_best_view = best_view_curves(k, c)
        return {
            "task": self.task,
            "seed": self.seed,
            "threshold": self.threshold,
            "points": self.points,
            "views": self.views,
            "n_views": int(k.shape[0]),
            "n_steps": int(k.shape[1]),
            "n_points": int(self.counted_vtn.shape[2]),
            "coverage": c.tolist(),
            "views_by_coverage": views_by_coverage(c).tolist(),
            "best_fixed_view": best,
            "best_fixed_view_coverage": float(c[best]),
            "best_fixed_view_mean_k": float(k_best.mean()),
            "per_step_best_coverage": float(np.mean(k_step_best >= self.threshold - 1e-9)),
            "per_step_best_mean_k": float(k_step_best.mean()),
            "per_step_best_view_changes": int(np.count_nonzero(np.diff(step_best_view))),
            "views_full_throughout": int(np.count_nonzero(np.all(k >= 1.0, axis=1))),
            "demo_success": self.demo_success,
        }

    def save(self, path: Path) -> None:
        """Write the raw visibility and the views (``.npz``) so every number can be recomputed."""
        np.savez_compressed(
            path,
            visible_vtn=self.visible_vtn,
            T_world_cam_v44=self.T_world_cam_v44,
            meta=np.array(
                [
                    self.task,
                    str(self.seed),
                    repr(self.threshold),
                    self.points,
                    str(self.n_object_points),
                    self.views,
                    str(self.demo_success),
                ]
            ),
        )

    @classmethod
    def load(cls, path: Path) -> CoverageResult:
        with np.load(path) as z:
            task, seed, threshold, points, n_object, views, success = (str(x) for x in z["meta"])
            return cls(
                task=task,
                seed=int(seed),
                threshold=float(threshold),
                points=points,
                n_object_points=int(n_object),
                visible_vtn=z["visible_vtn"].astype(bool),
                T_world_cam_v44=z["T_world_cam_v44"],
                views=views,
                demo_success=success == "True",
            )


# ---------------------------------------------------------------------------------------------- views
@dataclass(frozen=True)
class CoverageConfig:
    views: str = "library"  # "library": every Z1-reachable library view; "ring": tripod views around the task
    threshold: float = DEFAULT_THRESHOLD  # share of visible points that counts as "visible"
    points: str = "object"  # "object": the object's query points (the env's success test); "all": all N
    seed: int = 10_000  # episode seed of the demonstration (outside the evaluation seeds)
    max_views: int | None = None  # keep only this many library views (evenly spaced indices); None: all
    # The ring (views="ring"):
    n_azimuth: int = 6  # camera directions around the task area
    heights: tuple[float, ...] = (0.15, 0.5)  # camera heights above the table, metres (one ring each)
    radius: float = 0.75  # horizontal distance from the task centre, metres
    azimuth_offset_deg: float = 15.0  # first direction, from world +x, counter-clockwise
    look_at_height: float = 0.08  # height of the point the ring's views look at, metres

    def __post_init__(self):
        if self.views not in ("library", "ring"):
            raise ValueError(f"CoverageConfig.views must be 'library' or 'ring', got {self.views!r}")
        if self.points not in ("all", "object"):
            raise ValueError(f"CoverageConfig.points must be 'all' or 'object', got {self.points!r}")
        if self.n_azimuth < 1 or not self.heights:
            raise ValueError("CoverageConfig: need at least one azimuth and one height")
        if not 0.0 < self.threshold <= 1.0:
            raise ValueError(f"CoverageConfig.threshold must be in (0, 1], got {self.threshold}")


def ring_views(center_w3: np.ndarray, config: CoverageConfig = CoverageConfig()) -> np.ndarray:
    """Fixed views on rings around ``center`` (world frame, z up), each looking at it: ``(V, 4, 4)``.

    Ordered height-major (every azimuth of the first height, then the next height).
    """
    from lerobot_egoavflow.sim.viewpoints import look_at_world

    center = np.asarray(center_w3, dtype=np.float64)
    target = np.array([center[0], center[1], config.look_at_height])
    az = np.deg2rad(config.azimuth_offset_deg) + 2 * np.pi * np.arange(config.n_azimuth) / config.n_azimuth
    views = []
    for h in config.heights:
        for a in az:
            position = np.array(
                [center[0] + config.radius * np.cos(a), center[1] + config.radius * np.sin(a), h]
            )
            views.append(look_at_world(position, target))
    return np.stack(views)


def task_center(task) -> np.ndarray:
    """Midpoint of the task's start and goal slots (world frame)."""
    return 0.5 * (task.start_slot.T_world_slot[:3, 3] + task.goal_slot.T_world_slot[:3, 3])


def fixed_views_visibility(env, T_world_cam_v44: np.ndarray, points_world_n3: np.ndarray) -> np.ndarray:
    """Visibility ``(V, N)`` of world points from each fixed view in the env's current state.

    The same tests as the env's own (:meth:`EgoAVFlowEnv.visibility`: in the image, and a segment
    test in the true geometry stopping ``los_surface_eps`` short of the point), with the camera arm
    left out of the ray cast.
    """
    from lerobot_egoavflow.sim.camera_render import geomgroup_mask, points_in_view, segment_visible
    from lerobot_egoavflow.sim.scene import GROUP_Z1

    mask = geomgroup_mask(exclude=(GROUP_Z1,))
    out = np.zeros((len(T_world_cam_v44), len(points_world_n3)), dtype=bool)
    for v, T_world_cam in enumerate(T_world_cam_v44):
        in_view = points_in_view(points_world_n3, T_world_cam, env.camera, env._margin_px)
        if in_view.any():
            los = segment_visible(
                env.scene.model,
                env.scene.data,
                T_world_cam[:3, 3],
                points_world_n3,
                geomgroup=mask,
                surface_eps=env.params.los_surface_eps,
            )
            out[v] = in_view & los
    return out


def coverage_views(env, config: CoverageConfig = CoverageConfig()) -> np.ndarray:
    """The fixed views ``(V, 4, 4)`` (world frame) the analysis ray casts from."""
    if config.views == "ring":
        return ring_views(task_center(env.task_spec), config)
    views = env.library.T_world_cam
    if config.max_views is not None and config.max_views < len(views):
        views = views[np.linspace(0, len(views) - 1, config.max_views).round().astype(int)]
    return views


def demonstration_coverage(
    env, config: CoverageConfig = CoverageConfig(), progress: bool = False
) -> CoverageResult:
    """Play the scripted oracle demonstration of ``env``'s task and ray cast every fixed view each step.

    Step 0 is the state after reset (the query points are annotated there), then one entry per
    control step until the episode ends. All N query points are recorded; ``config.points`` picks
    the ones k counts.
    """
    from tqdm import tqdm

    from lerobot_egoavflow.sim.oracle import ScriptedOracle

    task = env.task_spec
    views = coverage_views(env, config)
    oracle = ScriptedOracle(env)
    env.reset(seed=config.seed, options=oracle.reset_options())
    oracle.reset()

    def snapshot() -> np.ndarray:
        return fixed_views_visibility(env, views, task.points_world(env.object_pose_world()))

    steps = [snapshot()]
    info: dict = {}
    for _ in tqdm(
        range(env._max_episode_steps), desc=f"coverage {env.task}", disable=not progress, leave=False
    ):
        _, _, terminated, truncated, info = env.step(oracle.act())
        steps.append(snapshot())
        if terminated or truncated:
            break
    return CoverageResult(
        task=env.task,
        seed=config.seed,
        threshold=config.threshold,
        points=config.points,
        n_object_points=task.n_object_points,
        visible_vtn=np.stack(steps, axis=1),
        T_world_cam_v44=views,
        views=config.views,
        demo_success=bool(info.get("is_success", False)),
    )


# ---------------------------------------------------------------------------------------------- figure
def plot_coverage(result: CoverageResult, path: Path) -> None:
    """The paper's figure V-A: (a) the fixed views seen from above, coloured by coverage, (b) coverage
    per view sorted, (c) ``k_{v,t}`` heatmap in that order (yellow high, dark green low), (d) the
    best fixed view's ``k`` over time against the per-step best view's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k, c = result.k_vt, result.c_v
    order = views_by_coverage(c)
    best, k_best, k_step_best, step_best_view = best_view_curves(k, c)
    V, T = k.shape
    fig = plt.figure(figsize=(13, 7), constrained_layout=True)
    grid = fig.add_gridspec(2, 3, width_ratios=[1.1, 1.0, 2.0])
    ax_views = fig.add_subplot(grid[:, 0])
    ax_bar = fig.add_subplot(grid[0, 1])
    ax_heat = fig.add_subplot(grid[0, 2])
    ax_curve = fig.add_subplot(grid[1, 1:])
    cmap = plt.get_cmap("viridis")

    pos = result.T_world_cam_v44[:, :3, 3]
    look = result.T_world_cam_v44[:, :3, 2]
    size = 14 if V > 50 else 60
    drawn = order[::-1]  # the best views on top
    ax_views.scatter(
        pos[drawn, 0],
        pos[drawn, 1],
        c=c[drawn],
        cmap=cmap,
        vmin=0,
        vmax=1,
        s=size,
        lw=0.3,
        edgecolors="k",
        zorder=2,
    )
    ax_views.quiver(
        pos[best, 0],
        pos[best, 1],
        look[best, 0],
        look[best, 1],
        angles="xy",
        scale=6,
        width=0.008,
        color="#445A33",
        zorder=4,
    )
    ax_views.scatter(
        pos[best, 0],
        pos[best, 1],
        marker="*",
        s=220,
        color="#445A33",
        edgecolors="w",
        zorder=5,
        label="best fixed view",
    )
    used = np.unique(step_best_view)
    ax_views.scatter(
        pos[used, 0],
        pos[used, 1],
        marker="o",
        s=90,
        facecolors="none",
        edgecolors="#FBD35A",
        lw=1.8,
        zorder=4,
        label="per-step best views",
    )
    ax_views.set_aspect("equal")
    ax_views.legend(loc="upper left", fontsize=7)
    ax_views.set_title(f"(a) {V} fixed views ({result.views}), top view\ncolour = coverage C_v", fontsize=9)
    ax_views.set_xlabel("world x (m)")
    ax_views.set_ylabel("world y (m)")

    ranks = np.arange(V)
    ax_bar.bar(ranks, c[order], width=1.0, color=cmap(c[order]))
    ax_bar.set_xlim(-0.5, V - 0.5)
    ax_bar.set_ylim(0, 1)
    ax_bar.set_xlabel("view index (sorted by coverage)")
    ax_bar.set_ylabel(f"coverage C_v (k >= {result.threshold:g})")
    ax_bar.set_title(f"(b) coverage per fixed view (best {c[best]:.2f})", fontsize=9)

    im = ax_heat.imshow(
        k[order],
        aspect="auto",
        cmap="viridis",
        vmin=0,
        vmax=1,
        interpolation="nearest",
        extent=(-0.5, T - 0.5, V - 0.5, -0.5),
    )
    ax_heat.set_xlabel("step t (4 Hz)")
    ax_heat.set_ylabel("view index (sorted)")
    ax_heat.set_title("(c) visible share k_{v,t} of the query points", fontsize=9)
    fig.colorbar(im, ax=ax_heat, fraction=0.04)

    t = np.arange(T)
    ax_curve.plot(t, k_step_best, color="#FBD35A", lw=3.0, label="per-step best view, max_v k_{v,t}")
    ax_curve.plot(t, k_best, color="#445A33", lw=1.8, label=f"best fixed view (C = {c[best]:.2f})")
    ax_curve.axhline(result.threshold, color="0.5", ls="--", lw=1, label=f"threshold {result.threshold:g}")
    ax_curve.set_ylim(-0.02, 1.05)
    ax_curve.set_xlabel("step t (4 Hz)")
    ax_curve.set_ylabel("k")
    ax_curve.legend(loc="lower left", fontsize=8)
    changes = int(np.count_nonzero(np.diff(step_best_view)))
    ax_curve.set_title(
        f"(d) best fixed view vs per-step best view (the best view changes {changes} times)", fontsize=9
    )
    counted = "object" if result.points == "object" else "all"
    fig.suptitle(
        f"Coverage of fixed views, task '{result.task}': scripted demonstration (seed {result.seed}), "
        f"{counted} query points, true MuJoCo visibility",
        fontsize=10,
    )
    fig.savefig(path, dpi=100)
    plt.close(fig)


def config_dict(config: CoverageConfig) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}


__all__ = [
    "DEFAULT_THRESHOLD",
    "CoverageConfig",
    "CoverageResult",
    "best_view_curves",
    "config_dict",
    "coverage",
    "coverage_views",
    "demonstration_coverage",
    "fixed_views_visibility",
    "plot_coverage",
    "ring_views",
    "task_center",
    "views_by_coverage",
    "visible_share",
]
