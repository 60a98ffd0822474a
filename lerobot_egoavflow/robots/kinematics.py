"""Batched forward / inverse kinematics and posed collision meshes for the robot models.

Built on pytorch-kinematics (FK of the whole URDF tree, Jacobian-based ``PseudoInverseIK``);
numpy float64 in and out so callers never see torch. The posed mesh is the robot's URDF visuals
(boxes and cylinders, or the vendor's STL meshes), meshed once, then posed for a batch of
configurations by one FK call and one einsum: the visibility reward ray-casts it once per replan
for the 24 predicted poses, as the conservative planning mesh (``mesh="planning"``,
:mod:`lerobot_egoavflow.robots.planning_mesh`) where the visuals are detailed meshes.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import pytorch_kinematics as pk
import torch
import trimesh
from pytorch_kinematics.urdf_parser_py.urdf import URDF, Box, Cylinder, Mesh
from scipy.spatial.transform import Rotation

from lerobot_egoavflow.geometry import make_transform, rotation_angle
from lerobot_egoavflow.robots.config import RobotConfig
from lerobot_egoavflow.robots.planning_mesh import PlanningMeshConfig, planning_mesh

# The meshes RobotKinematics can pose: the URDF visuals as they are, or the planning cover of them.
MESH_KINDS = ("visual", "planning")


@dataclass(frozen=True)
class IKConfig:
    # A goal counts as reached only within these tolerances (position m, geodesic rotation rad).
    pos_tolerance: float = 1e-3
    rot_tolerance: float = 1e-2
    # Random restarts per goal, drawn uniformly within the joint limits, besides the warm start.
    num_retries: int = 8
    # Damped least-squares iterations per solve (pytorch-kinematics stops earlier when every goal has
    # converged or stopped improving).
    max_iterations: int = 40
    # Step size; 1.0 is a full Gauss-Newton step (0.2 converges far less often, see the reference).
    lr: float = 1.0
    # Levenberg-Marquardt damping proportional to the squared error (stabilises large first steps).
    lm_damping: float = 0.1
    # Iterations without improvement before a goal's restarts are abandoned.
    no_improvement_patience: int = 6
    # Solve rounds with random restarts: goals still unsolved after a round get fresh ones (cheap,
    # since only the few failures are re-solved; a goal that cannot be reached costs every round).
    rounds: int = 3
    # With a warm start, round one iterates it alone (a control loop's goals move little between
    # replans); random restarts join only for the goals it misses. Without one, every round restarts.
    warm_start_alone_first: bool = True
    # Seed of the random restarts, so that a solve is reproducible.
    seed: int = 0


@dataclass
class IKResult:
    # Best joint configuration per goal (B, DOF), always within the joint limits. For a goal that did
    # not converge it is the best attempt: do not command it without checking `converged`.
    q: np.ndarray
    # Whether FK of `q` reaches the goal within the tolerances (B,).
    converged: np.ndarray
    # Distance between FK(q) and the goal position, metres (B,).
    position_error: np.ndarray
    # Geodesic angle between FK(q) and the goal orientation, radians (B,).
    rotation_error: np.ndarray


@contextmanager
def torch_threads(num_threads: int | None) -> Iterator[None]:
    """Run the block with ``num_threads`` torch intra-op threads (None: leave the setting alone).

    FK and IK tensors are tiny (a few hundred 4x4 matrices): a second thread only adds
    synchronisation, and on a loaded 2-core machine it waits for the other core (warm-started IK of
    24 poses: 11-15 ms with one thread, 63-255 ms with two). The previous setting is restored after.
    """
    previous = torch.get_num_threads()
    if num_threads is None or num_threads == previous:
        yield
        return
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _strip_mujoco_element(urdf_xml: str) -> str:
    """Remove the ``<mujoco>`` extension element, which the URDF parser would report as unknown."""
    root = ET.fromstring(urdf_xml)
    for element in root.findall("mujoco"):
        root.remove(element)
    return ET.tostring(root, encoding="unicode")


def _load_mesh(geometry: Mesh, description, link: str) -> trimesh.Trimesh:
    """A URDF mesh visual (STL / OBJ / PLY by absolute path), scaled, as one triangle mesh."""
    try:
        mesh = trimesh.load(geometry.filename, force="mesh")
    except (OSError, ValueError) as err:
        raise ValueError(
            f"{description}: link {link!r}: cannot read mesh {geometry.filename} ({err})"
        ) from err
    if geometry.scale is not None:
        mesh.apply_scale(np.asarray(geometry.scale, dtype=np.float64))
    return mesh


def _origin_transform(origin) -> np.ndarray:
    if origin is None:
        return np.eye(4)
    R = Rotation.from_euler("xyz", origin.rpy).as_matrix()  # URDF rpy: fixed axes x, y, z
    return make_transform(R, np.asarray(origin.xyz, dtype=np.float64))


class RobotKinematics:
    """Kinematics of one ``RobotConfig``'s URDF.

    Joint arrays ``q_bd`` are ``(B, DOF)`` in ``config.joint_names`` order (a single ``(DOF,)`` is
    taken as ``B = 1``); poses are ``T_base_link`` ``(B, 4, 4)`` in the URDF base frame. Finger
    joints are not part of ``q``: pass ``finger_b`` (per-jaw position, metres) where it matters.
    """

    def __init__(
        self,
        config: RobotConfig,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
        ik_config: IKConfig | None = None,
        cylinder_sections: int = 16,
        num_threads: int | None = 1,
        mesh: str = "visual",
        planning_mesh_config: PlanningMeshConfig | None = None,
    ) -> None:
        """``num_threads``: torch intra-op threads while computing FK / IK (see :func:`torch_threads`).

        ``mesh``: what ``posed_vertices`` / ``faces`` describe: ``"visual"``, the URDF visuals as they
        are (the vendor's STL meshes included); ``"planning"``, each visual with more than
        ``planning_mesh_config.max_exact_faces`` triangles replaced by its conservative convex cover
        (:func:`~lerobot_egoavflow.robots.planning_mesh.planning_mesh`), for ray casting per replan.
        """
        if mesh not in MESH_KINDS:
            raise ValueError(f"{config.name}: mesh must be one of {MESH_KINDS}, got {mesh!r}")
        self.mesh_kind = mesh
        self.planning_mesh_config = planning_mesh_config or PlanningMeshConfig()
        self.config = config
        self.num_threads = num_threads
        self.dtype = dtype
        self.device = torch.device(device)
        self.ik_config = ik_config or IKConfig()
        self._rng = np.random.default_rng(self.ik_config.seed)
        path = config.urdf_path
        try:
            urdf_xml = _strip_mujoco_element(config.urdf_xml())
            self._urdf = URDF.from_xml_string(urdf_xml)
        except (ET.ParseError, ValueError, KeyError) as err:
            raise ValueError(f"{path}: not a valid URDF ({err})") from err
        self._urdf_xml = urdf_xml
        self.chain = pk.build_chain_from_urdf(urdf_xml).to(dtype=dtype, device=self.device)
        self._check_against_urdf(path)

        chain_joints = self.chain.get_joint_parameter_names()
        known = (*config.joint_names, *config.gripper_joint_names)
        self._arm_columns = [chain_joints.index(j) for j in config.joint_names]
        self._finger_columns = [chain_joints.index(j) for j in config.gripper_joint_names]
        extra = set(chain_joints) - set(known)
        if extra:
            raise ValueError(
                f"{path}: joints {sorted(extra)} are in the URDF but not in config {config.name!r}"
            )
        self._n_chain_joints = len(chain_joints)
        joint_types = {j.name: j.joint_type for j in self.chain.get_joints()}
        self._revolute = np.array(
            [joint_types[j] == "revolute" for j in config.joint_names], dtype=np.float64
        )
        self.link_names: list[str] = self.chain.get_frame_names(exclude_fixed=False)
        self._link_index = {name: i for i, name in enumerate(self.link_names)}
        self._reach: dict[str, tuple[np.ndarray, float]] = {}
        self._ik_solvers: dict[tuple[str, int], tuple[pk.PseudoInverseIK, list[int]]] = {}
        self._build_link_meshes(cylinder_sections)

    # ------------------------------------------------------------------ model checks
    def _check_against_urdf(self, path) -> None:
        """The config repeats the URDF's joint numbers; refuse to run if the two disagree."""
        cfg = self.config
        if self._urdf.get_root() != cfg.base_link:
            raise ValueError(f"{path}: root link is {self._urdf.get_root()!r}, config says {cfg.base_link!r}")
        links = {link.name for link in self._urdf.links}
        for field_name in ("tool_link", "camera_link"):
            link = getattr(cfg, field_name)
            if link is not None and link not in links:
                raise ValueError(f"{path}: config field {field_name} names link {link!r}, not in the URDF")
        joints = {j.name: j for j in self._urdf.joints}
        for i, name in enumerate(cfg.joint_names):
            if name not in joints or joints[name].limit is None:
                raise ValueError(f"{path}: config joint {name!r} is not a limited joint of the URDF")
            limit = joints[name].limit
            if not np.isclose(limit.lower, cfg.joint_lower[i]) or not np.isclose(
                limit.upper, cfg.joint_upper[i]
            ):
                raise ValueError(
                    f"{path}: joint {name!r} limits ({limit.lower}, {limit.upper}) differ from config "
                    f"{cfg.name!r} ({cfg.joint_lower[i]}, {cfg.joint_upper[i]})"
                )
            if not np.isclose(limit.velocity, cfg.velocity_limits[i]):
                raise ValueError(f"{path}: joint {name!r} velocity {limit.velocity} differs from the config")

    # ------------------------------------------------------------------ forward kinematics
    def _as_q(self, q_bd: np.ndarray) -> np.ndarray:
        q = np.atleast_2d(np.asarray(q_bd, dtype=np.float64))
        if q.ndim != 2 or q.shape[1] != self.config.dof:
            raise ValueError(f"{self.config.name}: q must be (B, {self.config.dof}), got {np.shape(q_bd)}")
        return q

    def _chain_q(self, q: np.ndarray, finger_b: np.ndarray | float | None) -> torch.Tensor:
        th = np.zeros((q.shape[0], self._n_chain_joints))
        th[:, self._arm_columns] = q
        if self._finger_columns:
            if finger_b is None:
                finger_b = self.config.gripper_range[1]
            th[:, self._finger_columns] = np.broadcast_to(
                np.asarray(finger_b, dtype=np.float64), q.shape[:1]
            )[:, None]
        return torch.as_tensor(th, dtype=self.dtype, device=self.device)

    def _fk_tensor(self, q: np.ndarray, finger_b=None) -> np.ndarray:
        """All frames ``(B, L, 4, 4)`` in ``self.link_names`` order."""
        with torch.no_grad(), torch_threads(self.num_threads):
            T_lb44 = self.chain.forward_kinematics_tensor(self._chain_q(q, finger_b))
        return T_lb44.cpu().numpy().astype(np.float64).transpose(1, 0, 2, 3)

    def forward(self, q_bd: np.ndarray, link: str | None = None, finger_b=None) -> np.ndarray:
        """``T_base_link`` ``(B, 4, 4)`` of ``link`` (default: the tool link)."""
        link = link or self.config.tool_link
        if link not in self._link_index:
            raise KeyError(f"{self.config.name}: no link {link!r}; links are {self.link_names}")
        return self._fk_tensor(self._as_q(q_bd), finger_b)[:, self._link_index[link]]

    def forward_all(self, q_bd: np.ndarray, finger_b=None) -> dict[str, np.ndarray]:
        """``T_base_link`` ``(B, 4, 4)`` of every link."""
        T_bl44 = self._fk_tensor(self._as_q(q_bd), finger_b)
        return {name: T_bl44[:, i] for i, name in enumerate(self.link_names)}

    # ------------------------------------------------------------------ inverse kinematics
    def _solver(self, link: str, n_seeds: int) -> tuple[pk.PseudoInverseIK, list[int]]:
        """The (cached) solver for ``link`` with ``n_seeds`` starts per goal, and its columns in ``q``."""
        key = (link, n_seeds)
        if key not in self._ik_solvers:
            serial = pk.build_serial_chain_from_urdf(self._urdf_xml, link).to(
                dtype=self.dtype, device=self.device
            )
            serial_joints = serial.get_joint_parameter_names()
            missing = [j for j in serial_joints if j not in self.config.joint_names]
            if missing:
                raise ValueError(f"{self.config.name}: IK to {link!r} would move non-arm joints {missing}")
            columns = [self.config.joint_names.index(j) for j in serial_joints]
            cfg = self.ik_config
            limits = torch.tensor(np.stack([self.config.lower, self.config.upper], axis=1)[columns])
            solver = pk.PseudoInverseIK(
                serial,
                pos_tolerance=cfg.pos_tolerance,
                rot_tolerance=cfg.rot_tolerance,
                retry_configs=torch.zeros((n_seeds, len(columns)), dtype=self.dtype),
                joint_limits=limits.to(self.dtype),
                max_iterations=cfg.max_iterations,
                lr=cfg.lr,
                lm_damping=cfg.lm_damping,
                early_stopping_any_converged=True,
                early_stopping_no_improvement="all",
                early_stopping_no_improvement_patience=cfg.no_improvement_patience,
                # Unconstrained steps, then revolute joints wrapped by 2 pi and clipped here: clamping
                # every step traps restarts at the limits, and the library's clamp-and-refine pass
                # costs ten more iterations on every goal.
                clamp_to_limits=False,
                enforce_joint_limits=False,
            )
            self._ik_solvers[key] = (solver, columns)
        return self._ik_solvers[key]

    def reach_bound(self, link: str | None = None) -> tuple[np.ndarray, float]:
        """A sound reachability test for ``link``: ``(centre (3,), radius)`` in the base frame.

        The centre is the first moving joint's origin (fixed in the base frame); no configuration puts
        ``link`` farther from it than the summed lengths of the joint offsets after it (triangle
        inequality; a prismatic joint adds its largest travel). Goals beyond it are unreachable.
        """
        link = link or self.config.tool_link
        if link not in self._reach:
            names = self._urdf.get_chain(self.config.base_link, link, joints=True, links=False)
            joints = [self._urdf.joint_map[name] for name in names]
            first = next((i for i, j in enumerate(joints) if j.type != "fixed"), None)
            if first is None:
                centre, radius = self.forward(self.config.home, link)[0, :3, 3], 0.0
            else:
                centre = self.forward(self.config.home, joints[first].child)[0, :3, 3]
                radius = 0.0
                for joint in joints[first + 1 :]:
                    radius += float(np.linalg.norm(joint.origin.xyz)) if joint.origin is not None else 0.0
                for joint in joints[first:]:
                    if joint.type == "prismatic":
                        radius += max(abs(joint.limit.lower), abs(joint.limit.upper))
            self._reach[link] = (centre, radius)
        return self._reach[link]

    def inverse(
        self,
        T_base_tool_b44: np.ndarray,
        q_init_bd: np.ndarray | None = None,
        link: str | None = None,
        rng: np.random.Generator | None = None,
    ) -> IKResult:
        """Joint configurations reaching ``T_base_tool_b44`` (B, 4, 4), the pose of ``link`` (default tool).

        Every goal starts from ``q_init_bd`` (the previous solution in a control loop; the home pose
        when None) plus ``num_retries`` random restarts, for up to ``rounds`` rounds on the goals still
        unsolved. Results are checked by FK here, not taken from the solver's bookkeeping:
        ``converged`` is True only within the tolerances, and among converged restarts the one
        closest to the start wins, so consecutive solutions stay smooth.

        The restarts draw from ``rng``, default this instance's stream, which every call advances: pass
        a fresh generator where a result must depend on the call's inputs alone.
        """
        rng = self._rng if rng is None else rng
        link = link or self.config.tool_link
        T_goal = np.asarray(T_base_tool_b44, dtype=np.float64)
        if T_goal.ndim == 2:
            T_goal = T_goal[None]
        if T_goal.ndim != 3 or T_goal.shape[1:] != (4, 4):
            raise ValueError(f"{self.config.name}: goals must be (B, 4, 4), got {np.shape(T_base_tool_b44)}")
        if not np.all(np.isfinite(T_goal)):
            raise ValueError(f"{self.config.name}: IK goals contain NaN or inf")
        R_goal = T_goal[:, :3, :3]
        bad = np.abs(R_goal @ np.swapaxes(R_goal, -1, -2) - np.eye(3)).max(axis=(-2, -1)) > 1e-6
        bad |= np.linalg.det(R_goal) < 0
        if np.any(bad):
            raise ValueError(
                f"{self.config.name}: IK goals {np.flatnonzero(bad)[:10].tolist()} are not rigid transforms "
                "(rotation block not orthonormal with determinant +1)"
            )
        B = T_goal.shape[0]
        q_start = self.config.home[None].repeat(B, 0) if q_init_bd is None else self._as_q(q_init_bd)
        if q_start.shape[0] != B:
            raise ValueError(f"{self.config.name}: {q_start.shape[0]} initial configs for {B} goals")
        q_start = np.clip(q_start, self.config.lower, self.config.upper)

        result = IKResult(
            q=q_start.copy(),
            converged=np.zeros(B, dtype=bool),
            position_error=np.full(B, np.inf),
            rotation_error=np.full(B, np.inf),
        )
        score = np.full(B, np.inf)
        # Goals outside the sound reach bound are not worth a solve: report them as they stand.
        centre, radius = self.reach_bound(link)
        in_reach = np.linalg.norm(T_goal[:, :3, 3] - centre, axis=-1) <= radius
        if not np.all(in_reach):
            out = ~in_reach
            T_start = self.forward(q_start[out], link)
            result.position_error[out] = np.linalg.norm(T_start[:, :3, 3] - T_goal[out, :3, 3], axis=-1)
            result.rotation_error[out] = rotation_angle(T_start[:, :3, :3], T_goal[out, :3, :3])
        todo = np.flatnonzero(in_reach)
        warm_alone = q_init_bd is not None and self.ik_config.warm_start_alone_first
        for round_idx in range(self.ik_config.rounds + int(warm_alone)):
            if todo.size == 0:
                break
            n_random = 0 if warm_alone and round_idx == 0 else self.ik_config.num_retries
            q, converged, pos_err, rot_err, round_score = self._solve_round(
                link, T_goal[todo], result.q[todo], q_start[todo], n_random, rng
            )
            better = round_score < score[todo]
            idx = todo[better]
            result.q[idx], result.converged[idx] = q[better], converged[better]
            result.position_error[idx], result.rotation_error[idx] = pos_err[better], rot_err[better]
            score[idx] = round_score[better]
            todo = np.flatnonzero(~result.converged & in_reach)
        return result

    def _solve_round(
        self,
        link: str,
        T_goal: np.ndarray,
        q_seed: np.ndarray,
        q_start: np.ndarray,
        n_random: int,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One batched solve from ``q_seed`` (best so far) plus ``n_random`` fresh random restarts.

        Returns the best FK-verified candidate per goal: q, converged, errors and its ranking score.
        """
        R = n_random
        solver, columns = self._solver(link, R + 1)
        B = T_goal.shape[0]
        lower, upper = self.config.lower[columns], self.config.upper[columns]
        seeds_brd = np.empty((B, R + 1, len(columns)))
        seeds_brd[:, 0] = q_seed[:, columns]
        seeds_brd[:, 1:] = rng.uniform(lower, upper, size=(B, R, len(columns)))
        solver.initial_config = torch.as_tensor(seeds_brd, dtype=self.dtype, device=self.device)
        goal = pk.Transform3d(matrix=torch.as_tensor(T_goal, dtype=self.dtype, device=self.device))
        with torch.no_grad(), torch_threads(self.num_threads):
            solution = solver.solve(goal)
        cand_brd = solution.solutions.cpu().numpy().astype(np.float64)
        # A revolute joint's angle is defined modulo 2 pi: shift it towards the middle of its range
        # (FK unchanged), then clip whatever is still outside; clipped candidates fail the check below.
        centre = (lower + upper) / 2
        cand_brd = (
            cand_brd + 2 * np.pi * np.round((centre - cand_brd) / (2 * np.pi)) * self._revolute[columns]
        )
        cand_brd = np.clip(cand_brd, lower, upper)

        q_cand = np.repeat(q_start[:, None], R + 1, axis=1)
        q_cand[:, :, columns] = cand_brd
        T_cand = self.forward(q_cand.reshape(B * (R + 1), -1), link).reshape(B, R + 1, 4, 4)
        pos_err = np.linalg.norm(T_cand[..., :3, 3] - T_goal[:, None, :3, 3], axis=-1)
        rot_err = rotation_angle(T_cand[..., :3, :3], T_goal[:, None, :3, :3])
        ok = (pos_err <= self.ik_config.pos_tolerance) & (rot_err <= self.ik_config.rot_tolerance)
        # Converged candidates rank by joint motion from the start (< 1e3), the others after them by
        # their error in units of the tolerances.
        joint_move = np.abs(q_cand - q_start[:, None]).sum(-1)
        score = np.where(
            ok,
            joint_move,
            1e3 + pos_err / self.ik_config.pos_tolerance + rot_err / self.ik_config.rot_tolerance,
        )
        best = np.argmin(score, axis=1)
        rows = np.arange(B)
        return (
            q_cand[rows, best],
            ok[rows, best],
            pos_err[rows, best],
            rot_err[rows, best],
            score[rows, best],
        )

    # ------------------------------------------------------------------ posed meshes
    def _build_link_meshes(self, sections: int) -> None:
        """Mesh every visual (box, cylinder, mesh file) once in its link's frame (for ``mesh="planning"``
        its cover, about a second for the WidowX AI's STL visuals)."""
        vertices, faces, vertex_link, face_link = [], [], [], []
        self._primitives: list[tuple[str, trimesh.Trimesh]] = []
        n_vertices = 0
        for link in self._urdf.links:
            for visual in link.visuals:
                geometry = visual.geometry
                if isinstance(geometry, Box):
                    mesh = trimesh.creation.box(extents=geometry.size)
                elif isinstance(geometry, Cylinder):
                    mesh = trimesh.creation.cylinder(
                        radius=geometry.radius, height=geometry.length, sections=sections
                    )
                elif isinstance(geometry, Mesh):
                    mesh = _load_mesh(geometry, self.config.urdf_path, link.name)
                else:
                    raise ValueError(
                        f"{self.config.urdf_path}: link {link.name!r} has a {type(geometry).__name__} "
                        "visual; only boxes, cylinders and mesh files are supported"
                    )
                mesh.apply_transform(_origin_transform(visual.origin))
                if self.mesh_kind == "planning":
                    mesh = planning_mesh(mesh, self.planning_mesh_config)
                self._primitives.append((link.name, mesh))
                v_link = np.asarray(mesh.vertices)
                vertices.append(v_link)
                faces.append(np.asarray(mesh.faces) + n_vertices)
                vertex_link.append(np.full(len(v_link), self._link_index[link.name]))
                face_link.append(np.full(len(mesh.faces), self._link_index[link.name]))
                n_vertices += len(v_link)
        self._vertices_link_v3 = np.concatenate(vertices)
        self._faces = np.concatenate(faces).astype(np.int64)
        self._vertex_link = np.concatenate(vertex_link)
        self._face_link = np.concatenate(face_link)

    @property
    def primitive_meshes(self) -> list[tuple[str, trimesh.Trimesh]]:
        """Each visual (box, cylinder, mesh file; with ``mesh="planning"`` its cover) as
        ``(link name, mesh in its link's frame)``, URDF order."""
        return self._primitives

    @property
    def faces(self) -> np.ndarray:
        """Triangles ``(F, 3)`` indexing ``posed_vertices``; the same for every configuration."""
        return self._faces

    @property
    def face_link_index(self) -> np.ndarray:
        """Index into ``link_names`` of the link each face belongs to ``(F,)`` (e.g. to skip the fingers)."""
        return self._face_link

    @property
    def vertex_link_index(self) -> np.ndarray:
        """Index into ``link_names`` of the link each vertex belongs to ``(V,)``."""
        return self._vertex_link

    @property
    def link_vertices(self) -> np.ndarray:
        """Unposed vertices ``(V, 3)``, each in its own link's frame."""
        return self._vertices_link_v3

    def posed_vertices(
        self, q_bd: np.ndarray, T_marker_base: np.ndarray | None = None, finger_b=None
    ) -> np.ndarray:
        """Vertices ``(B, V, 3)`` of the whole robot posed at ``q_bd``, in the base frame (or the
        marker frame when ``T_marker_base`` is given)."""
        T_bl44 = self._fk_tensor(self._as_q(q_bd), finger_b)
        if T_marker_base is not None:
            T_bl44 = np.asarray(T_marker_base, dtype=np.float64) @ T_bl44
        T_bv44 = T_bl44[:, self._vertex_link]
        return np.einsum("bvij,vj->bvi", T_bv44[..., :3, :3], self._vertices_link_v3) + T_bv44[..., :3, 3]

    def posed_mesh(
        self, q_bd: np.ndarray, T_marker_base: np.ndarray | None = None, finger_b=None
    ) -> list[trimesh.Trimesh]:
        """One ``trimesh.Trimesh`` per configuration (base frame, or marker frame with ``T_marker_base``)."""
        vertices_bv3 = self.posed_vertices(q_bd, T_marker_base, finger_b)
        return [trimesh.Trimesh(v, self._faces, process=False, validate=False) for v in vertices_bv3]

    # ------------------------------------------------------------------ sampling
    def random_joints(self, n: int, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
        """``n`` configurations uniform within the joint limits shrunk by ``margin`` rad on each side."""
        return rng.uniform(self.config.lower + margin, self.config.upper - margin, size=(n, self.config.dof))

    def reachable_random_poses(
        self, n: int, rng: np.random.Generator, link: str | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(q (n, DOF), T_base_link (n, 4, 4))``: reachable goals, from FK of random joints in limits."""
        q = self.random_joints(n, rng)
        return q, self.forward(q, link)
