"""Safety guards for commands sent to the real arms, shared by the deploy loop, the env and the robots.

A command is a joint target per arm. :class:`ArmGuard` checks one arm's target against its joint
limits, a per-step joint-velocity cap and a workspace box for its end effector in the marker frame;
:class:`RigGuard` adds the minimum clearance between two arms' posed meshes. A refused command is
never modified into something else: :class:`SafeTargets` holds the last target that passed (the IK
failure rule as well), and every refusal is logged with its reason.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from lerobot_egoavflow.robots.config import RobotConfig
from lerobot_egoavflow.robots.kinematics import RobotKinematics

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Refusal:
    """Why one arm's command was refused."""

    arm: str  # name of the arm the command was for (both arms' names joined for a clearance refusal)
    check: str  # "non_finite", "joint_limits", "velocity", "workspace", "clearance" or "ik_failure"
    reason: str  # human-readable detail: which joint or axis, the value and the bound

    def __str__(self) -> str:
        return f"{self.arm}: {self.check}: {self.reason}"


class CommandRefusedError(RuntimeError):
    """Raised by robots asked to send a command that a guard refused; nothing was sent."""

    def __init__(self, refusals: list[Refusal]):
        self.refusals = list(refusals)
        super().__init__("command refused, nothing sent: " + "; ".join(str(r) for r in self.refusals))


@dataclass
class ArmGuardConfig:
    # Margin kept inside the URDF joint limits, radians (a target within it of a limit is refused).
    joint_margin_rad: float = 0.0
    # Largest joint change per command, rad per joint (one value for all joints or one per joint);
    # None: the arm's velocity limits times one control period (`RobotConfig.max_joint_step`).
    max_step_rad: float | tuple[float, ...] | None = None
    # Box the end effector (the config's tool link) must stay in, marker frame, metres; None: no box.
    workspace_min: tuple[float, float, float] | None = None
    workspace_max: tuple[float, float, float] | None = None


class ArmGuard:
    """Checks of one arm's joint targets (``(DOF,)``, ``robot_config.joint_names`` order)."""

    def __init__(
        self,
        robot_config: RobotConfig,
        config: ArmGuardConfig | None = None,
        T_marker_base: np.ndarray | None = None,
        kinematics: RobotKinematics | None = None,
        name: str | None = None,
    ) -> None:
        """``T_marker_base``: the calibrated base pose (default the config's); ``kinematics`` is built
        on first use when a workspace box or a clearance check needs it."""
        self.robot_config = robot_config
        self.config = config or ArmGuardConfig()
        self.name = name or robot_config.name
        self.T_marker_base = (
            robot_config.T_marker_base if T_marker_base is None else np.asarray(T_marker_base)
        )
        self._kinematics = kinematics
        c = self.config
        if (c.workspace_min is None) != (c.workspace_max is None):
            raise ValueError(f"ArmGuardConfig for {self.name}: give both workspace_min and workspace_max")
        if c.workspace_min is not None and np.any(np.asarray(c.workspace_min) >= np.asarray(c.workspace_max)):
            raise ValueError(f"ArmGuardConfig for {self.name}: workspace_min must be below workspace_max")
        step = robot_config.max_joint_step() if c.max_step_rad is None else c.max_step_rad
        self.max_step = np.broadcast_to(np.asarray(step, dtype=np.float64), (robot_config.dof,)).copy()
        self.lower = robot_config.lower + c.joint_margin_rad
        self.upper = robot_config.upper - c.joint_margin_rad

    @property
    def kinematics(self) -> RobotKinematics:
        if self._kinematics is None:
            self._kinematics = RobotKinematics(self.robot_config)
        return self._kinematics

    def tool_in_marker(self, q_d: np.ndarray) -> np.ndarray:
        """End-effector position ``(3,)`` in the marker frame at ``q_d``."""
        return (self.T_marker_base @ self.kinematics.forward(q_d)[0])[:3, 3]

    def check(self, q_target_d: np.ndarray, q_current_d: np.ndarray | None = None) -> list[Refusal]:
        """Every reason to refuse ``q_target_d`` (empty: safe to send). ``q_current_d``: the measured
        joints, for the velocity cap (skipped when None)."""
        names = self.robot_config.joint_names
        q = np.asarray(q_target_d, dtype=np.float64).reshape(-1)
        if q.shape != (len(names),):
            return [Refusal(self.name, "non_finite", f"expected {len(names)} joint values, got {q.shape}")]
        if not np.all(np.isfinite(q)):
            bad = [names[i] for i in np.flatnonzero(~np.isfinite(q))]
            return [Refusal(self.name, "non_finite", f"joints {bad} are not finite")]
        refusals = []
        for i in np.flatnonzero((q < self.lower) | (q > self.upper)):
            refusals.append(
                Refusal(
                    self.name,
                    "joint_limits",
                    f"{names[i]} = {q[i]:.4f} rad outside [{self.lower[i]:.4f}, {self.upper[i]:.4f}]",
                )
            )
        if q_current_d is not None:
            step = np.abs(q - np.asarray(q_current_d, dtype=np.float64).reshape(-1))
            for i in np.flatnonzero(step > self.max_step):
                refusals.append(
                    Refusal(
                        self.name,
                        "velocity",
                        f"{names[i]} would move {step[i]:.4f} rad in one step, cap {self.max_step[i]:.4f}",
                    )
                )
        c = self.config
        if c.workspace_min is not None and not refusals:
            p = self.tool_in_marker(q)
            lo, hi = np.asarray(c.workspace_min), np.asarray(c.workspace_max)
            for axis in np.flatnonzero((p < lo) | (p > hi)):
                refusals.append(
                    Refusal(
                        self.name,
                        "workspace",
                        f"{self.robot_config.tool_link} {'xyz'[axis]} = {p[axis]:.4f} m (marker frame) "
                        f"outside [{lo[axis]:.4f}, {hi[axis]:.4f}]",
                    )
                )
        return refusals


class SurfacePoints:
    """An arm's collision surface as points fixed in its links, posed by FK for clearance checks.

    Each primitive mesh is subdivided until no edge is longer than ``spacing_m``, so every point of
    the surface lies within ``spacing_m / sqrt(3)`` of a vertex (:attr:`cover_m`, the equilateral
    triangle's worst case); the distance between two such point sets overestimates the meshes' true
    distance by at most the two cover radii, which :meth:`RigGuard.clearance` subtracts. An exact
    mesh-mesh distance (``trimesh.collision``) needs python-fcl, which is not among the project's
    dependencies; this check costs about 30 ms per command for the WidowX and the Z1 at the default
    15 mm spacing on two busy CPU cores.
    """

    def __init__(self, kinematics: RobotKinematics, spacing_m: float = 0.015) -> None:
        self.kinematics = kinematics
        by_link: dict[str, list[np.ndarray]] = {}
        for link, mesh in kinematics.primitive_meshes:
            v, _ = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=spacing_m)
            by_link.setdefault(link, []).append(np.asarray(v, dtype=np.float64))
        self.link_names = sorted(by_link)
        self.points_link = [np.concatenate(by_link[name]) for name in self.link_names]
        self.num_points = sum(len(p) for p in self.points_link)
        self.cover_m = spacing_m / np.sqrt(3.0)

    def posed(self, q_d: np.ndarray, T_marker_base: np.ndarray) -> np.ndarray:
        """Surface points ``(P, 3)`` in the marker frame at joints ``q_d``."""
        frames = self.kinematics.forward_all(np.asarray(q_d, dtype=np.float64)[None])
        posed = []
        for name, p_link in zip(self.link_names, self.points_link, strict=True):
            T = T_marker_base @ frames[name][0]
            posed.append(p_link @ T[:3, :3].T + T[:3, 3])
        return np.concatenate(posed)


class RigGuard:
    """The guards of several arms together, plus a minimum clearance between pairs of them."""

    def __init__(
        self,
        arms: Mapping[str, ArmGuard],
        clearance_pairs: tuple[tuple[str, str], ...] = (),
        min_clearance_m: float = 0.05,
        spacing_m: float = 0.015,
    ) -> None:
        """``arms`` by name (the keys of the targets passed to :meth:`check`); ``clearance_pairs``: the
        arm pairs whose posed meshes must stay ``min_clearance_m`` apart."""
        self.arms = dict(arms)
        for pair in clearance_pairs:
            missing = [a for a in pair if a not in self.arms]
            if missing:
                raise ValueError(
                    f"clearance pair {pair}: unknown arms {missing}; arms are {sorted(self.arms)}"
                )
        self.clearance_pairs = tuple(clearance_pairs)
        self.min_clearance_m = min_clearance_m
        self._surfaces = {
            name: SurfacePoints(self.arms[name].kinematics, spacing_m)
            for pair in clearance_pairs
            for name in pair
        }

    def clearance(self, a: str, b: str, q_a: np.ndarray, q_b: np.ndarray, up_to_m: float = np.inf) -> float:
        """A lower bound on the distance (m) between arms ``a`` and ``b``'s surfaces at those joints,
        or ``up_to_m`` when they are at least that far apart (the query stops there, which keeps it
        fast: a nearest-neighbour search between far-apart sets visits most of the tree)."""
        cover = self._surfaces[a].cover_m + self._surfaces[b].cover_m
        p_a = self._surfaces[a].posed(q_a, self.arms[a].T_marker_base)
        p_b = self._surfaces[b].posed(q_b, self.arms[b].T_marker_base)
        reach = up_to_m + cover
        # Only the points of each set within `reach` of the other's bounding box can be that close.
        p_a = p_a[np.all((p_a > p_b.min(0) - reach) & (p_a < p_b.max(0) + reach), axis=1)]
        p_b = p_b[
            np.all(
                (p_b > p_a.min(0, initial=np.inf) - reach) & (p_b < p_a.max(0, initial=-np.inf) + reach),
                axis=1,
            )
        ]
        if len(p_a) == 0 or len(p_b) == 0:
            return float(up_to_m)
        d, _ = cKDTree(p_b).query(p_a, k=1, distance_upper_bound=reach)
        return float(min(d.min() - cover, up_to_m))

    def check(
        self, q_targets: Mapping[str, np.ndarray], q_currents: Mapping[str, np.ndarray] | None = None
    ) -> list[Refusal]:
        """Every reason to refuse the targets (one per arm in ``q_targets``); empty: safe to send."""
        refusals = []
        for name, q in q_targets.items():
            if name not in self.arms:
                refusals.append(Refusal(name, "non_finite", f"no guard for arm {name!r}"))
                continue
            found = self.arms[name].check(q, None if q_currents is None else q_currents.get(name))
            refusals += [replace(r, arm=name) for r in found]  # named by this rig's key for the arm
        if refusals:
            return refusals
        for a, b in self.clearance_pairs:
            if a in q_targets and b in q_targets:
                d = self.clearance(a, b, q_targets[a], q_targets[b], up_to_m=self.min_clearance_m)
                if d < self.min_clearance_m:
                    refusals.append(
                        Refusal(
                            f"{a}+{b}",
                            "clearance",
                            f"arms {d * 1000:.1f} mm apart, minimum {self.min_clearance_m * 1000:.1f} mm",
                        )
                    )
        return refusals


class SafeTargets:
    """The last targets that passed the guards; what a control loop sends when a new one is refused.

    :meth:`step` takes the new targets (and, per arm, whether IK converged for them) and returns the
    targets to send: the new ones when every check passes, otherwise the last safe ones (the measured
    joints before the first safe target), with the refusals, each logged with its reason.
    """

    def __init__(self, guard: RigGuard, q_start: Mapping[str, np.ndarray]) -> None:
        self.guard = guard
        self.last_safe = {k: np.asarray(v, dtype=np.float64).copy() for k, v in q_start.items()}

    def step(
        self,
        q_targets: Mapping[str, np.ndarray],
        ik_converged: Mapping[str, bool] | None = None,
        q_currents: Mapping[str, np.ndarray] | None = None,
    ) -> tuple[dict[str, np.ndarray], list[Refusal]]:
        failed = [name for name, ok in (ik_converged or {}).items() if not ok]
        refusals = [
            Refusal(name, "ik_failure", "IK did not converge; holding the last safe target")
            for name in failed
        ]
        if not refusals:
            refusals = self.guard.check(q_targets, q_currents if q_currents is not None else self.last_safe)
        for refusal in refusals:
            logger.warning("refused: %s", refusal)
        if refusals:
            return {k: v.copy() for k, v in self.last_safe.items()}, refusals
        self.last_safe.update({k: np.asarray(v, dtype=np.float64).copy() for k, v in q_targets.items()})
        return {k: v.copy() for k, v in self.last_safe.items()}, []
