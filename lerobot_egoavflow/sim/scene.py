"""The MuJoCo scene: a table with the ChArUco board, the manipulation arm (the WidowX AI from Trossen's
MJCF by default, or the WidowX 250 from its URDF) and the Z1 + D435 from its URDF, task fixtures
(static) and task objects (free bodies).

Frames. MuJoCo's ``world`` has z up with the table top at ``z = 0``. The marker frame is the board's
(``docs/frames.md``: origin at the board corner, z into the table), so ``T_world_marker`` is a half
turn about x. Each arm's base is placed at ``T_world_marker @ config.T_marker_base``, the same
calibration the policy and the sampler use.

Geometry. The URDFs' visual and collision geometry are identical boxes and cylinders; the scene keeps
one copy (coloured, colliding). The WidowX AI's MJCF has both kinds: its STL meshes are what cameras
and lines of sight see (in the arm's group, touching nothing), its capsules and boxes are what
collides (``GROUP_COLLISION``, left out of every ray cast). Geom groups tell the ray caster what is
what (``GROUP_*``). Contacts
(``contype``/``conaffinity`` bits): objects touch the scene, each other and the camera arm but not the
WidowX, which holds them with a weld instead (see :meth:`SimScene.engage_grasp`); both arms touch
the scene and each other; no arm touches itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import trimesh

from lerobot_egoavflow.board import BoardSpec
from lerobot_egoavflow.geometry.se3 import invert_transform, make_transform, matrix_to_quat_xyzw
from lerobot_egoavflow.robots.config import (
    DEFAULT_MANIPULATION_ARM,
    MANIPULATION_ARMS,
    Z1_D435,
    RobotConfig,
    get_robot_config,
)

# Geom groups (MuJoCo has six): what the ray caster may include or leave out.
GROUP_SCENE = 0  # table, board, fixtures
GROUP_OBJECT = 1  # the task's movable objects
GROUP_WIDOWX = 2  # the manipulation arm
GROUP_Z1 = 3  # the camera arm (and the camera body)
GROUP_HAND = 4  # the simulated human hand (demonstrations only)
GROUP_COLLISION = 5  # collision-only shapes of an arm whose meshes are its visual geometry (never seen)

# Contact bits.
_BIT_SCENE, _BIT_OBJECT, _BIT_WIDOWX, _BIT_Z1 = 1, 2, 4, 8
_CONTACTS = {
    GROUP_SCENE: (_BIT_SCENE, _BIT_OBJECT | _BIT_WIDOWX | _BIT_Z1),
    GROUP_OBJECT: (_BIT_OBJECT, _BIT_SCENE | _BIT_OBJECT | _BIT_Z1),
    GROUP_WIDOWX: (_BIT_WIDOWX, _BIT_SCENE | _BIT_Z1),
    GROUP_Z1: (_BIT_Z1, _BIT_SCENE | _BIT_WIDOWX),
    GROUP_HAND: (0, 0),
}

# World (z up) from marker (z into the table): a half turn about x.
T_WORLD_MARKER = make_transform(np.diag([1.0, -1.0, -1.0]), np.zeros(3))
T_MARKER_WORLD = invert_transform(T_WORLD_MARKER)

WIDOWX_PREFIX = "wx/"
Z1_PREFIX = "z1/"

_GEOM_TYPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
}


@dataclass(frozen=True)
class Geom:
    """A primitive in its body's frame (MuJoCo sizes: box half extents, cylinder radius + half length)."""

    kind: str  # "box" | "cylinder" | "sphere" | "capsule"
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)  # intrinsic x-y-z rotation, radians
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)

    def __post_init__(self):
        if self.kind not in _GEOM_TYPES:
            raise ValueError(f"Geom.kind must be one of {sorted(_GEOM_TYPES)}, got {self.kind!r}")


@dataclass(frozen=True)
class Fixture:
    """Static furniture (shelf, crate, drawer ...), its geoms placed in the world frame."""

    name: str
    geoms: tuple[Geom, ...]


@dataclass(frozen=True)
class ObjectModel:
    """A movable task object (one free body)."""

    name: str
    geoms: tuple[Geom, ...]  # in the object frame (origin at the bottom centre, z up when upright)
    mass: float  # kg
    friction: float = 1.0  # sliding friction against the scene


@dataclass(frozen=True)
class SceneConfig:
    timestep: float = 0.002  # physics step, seconds (125 steps per 4 Hz control step)
    table_min_xy: tuple[float, float] = (-0.55, -0.9)  # table top extent in the world frame, metres
    table_max_xy: tuple[float, float] = (0.5, 1.05)  # reaches under the Z1 behind the WidowX
    riser_half_width: float = 0.09  # the block the Z1 stands on (its base is above the table top), metres
    table_thickness: float = 0.04
    board: BoardSpec = field(default_factory=BoardSpec)  # the printed ChArUco board on the table
    servo_bandwidth_hz: float = 25.0  # arm joint servos: critically damped at this natural frequency
    max_joint_torque: float = 400.0  # servo torque limit, N m (generous: tracking, not motor realism)
    finger_kp: float = 300.0  # finger servo gain, N / m
    joint_armature: float = 0.01  # reflected rotor inertia, kg m^2 (keeps light wrist links stable)
    weld_solref: tuple[float, float] = (0.005, 1.0)  # stiffness of the grasp weld


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    x, y, z, w = matrix_to_quat_xyzw(R)
    return np.array([w, x, y, z])


def _euler_quat(euler: tuple[float, float, float]) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, np.asarray(euler, dtype=np.float64), "XYZ")
    return q


def _add_geom(body, geom: Geom, group: int, name: str = "") -> None:
    g = body.add_geom(name=name) if name else body.add_geom()
    g.type = _GEOM_TYPES[geom.kind]
    size = np.zeros(3)
    size[: len(geom.size)] = geom.size
    g.size = size
    g.pos = np.asarray(geom.pos, dtype=np.float64)
    g.quat = _euler_quat(geom.euler)
    g.rgba = np.asarray(geom.rgba, dtype=np.float64)
    g.group = group
    g.contype, g.conaffinity = _CONTACTS[group]


def manipulation_arm(arm: str | RobotConfig) -> RobotConfig:
    """The config of a manipulation arm by name (one of ``MANIPULATION_ARMS``), or the config given."""
    if isinstance(arm, RobotConfig):
        config = arm
    elif arm not in MANIPULATION_ARMS:
        raise ValueError(f"unknown manipulation arm {arm!r}; choose one of {list(MANIPULATION_ARMS)}")
    else:
        config = get_robot_config(arm)
    if config.gripper_range is None:
        raise ValueError(f"robot {config.name!r} has no gripper: it cannot be the manipulation arm")
    return config


def _mjcf_robot_spec(config: RobotConfig, group: int) -> mujoco.MjSpec:
    """Load a vendor MJCF as it is: meshes seen, primitives colliding; its own servos and couplings go."""
    path = config.mjcf_path
    spec = mujoco.MjSpec.from_file(str(path))
    for mesh in spec.meshes:  # absolute, so that the attached copy finds them from any scene
        mesh.file = str(path.parent / mesh.file)
    for element in [*spec.actuators, *spec.equalities, *spec.sensors, *spec.tendons]:
        spec.delete(element)
    contype, conaffinity = _CONTACTS[group]
    for geom in spec.geoms:
        if geom.contype == 0 and geom.conaffinity == 0:
            geom.group = group  # visual: what the cameras and the line-of-sight tests see
        else:
            geom.group = GROUP_COLLISION
            geom.contype, geom.conaffinity = contype, conaffinity
            geom.rgba = np.array([0.9, 0.2, 0.2, 0.4])
    # The tool frame is an MJCF site; the grasp weld and the env need a body there.
    site = next((s for s in spec.sites if s.name == config.tool_link), None)
    if site is None:
        raise ValueError(f"{path}: no site or body {config.tool_link!r} (config {config.name!r} tool_link)")
    site.parent.add_body(name=config.tool_link, pos=site.pos, quat=site.quat)
    return spec


def _robot_spec(config: RobotConfig, group: int, scene_cfg: SceneConfig) -> mujoco.MjSpec:
    """Load a URDF (one coloured, colliding copy of each primitive) or an MJCF; add position servos."""
    spec = _mjcf_robot_spec(config, group) if config.mjcf is not None else _urdf_robot_spec(config, group)
    for body in spec.bodies:
        body.gravcomp = 1.0  # the real arms' controllers compensate gravity too
    for joint in spec.joints:
        # The URDF's effort limits become joint torque limits; the servos here track the 4 Hz targets
        # within the speed limits instead (torque realism is not what these tasks test).
        joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE
        joint.armature = scene_cfg.joint_armature
        joint.damping = np.array([0.5, 0.0, 0.0])
    for name, lo, hi in zip(config.joint_names, config.lower, config.upper, strict=True):
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=1.0, kv=0.0)  # gains are set per joint after compiling (_tune_servos)
        act.ctrlrange = np.array([lo, hi])
        act.ctrllimited = 1
        act.forcerange = np.array([-scene_cfg.max_joint_torque, scene_cfg.max_joint_torque])
        act.forcelimited = 1
    for name in config.gripper_joint_names:
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=scene_cfg.finger_kp, kv=10.0)
        act.ctrlrange = np.array(config.gripper_range)
        act.ctrllimited = 1
    return spec


def _urdf_robot_spec(config: RobotConfig, group: int) -> mujoco.MjSpec:
    """Load a URDF, keep one (coloured, colliding) copy of each primitive."""
    spec = mujoco.MjSpec.from_string(config.urdf_path.read_text())
    for geom in list(spec.geoms):
        if geom.contype == 0 and geom.conaffinity == 0:  # the visual copy: keep the collision one
            colour = np.array(geom.rgba)
            twin = [
                g
                for g in geom.parent.geoms
                if g is not geom
                and g.contype != 0
                and np.allclose(g.pos, geom.pos)
                and np.allclose(g.size, geom.size)
            ]
            for g in twin:
                g.rgba = colour
            spec.delete(geom)
    for geom in spec.geoms:
        geom.group = group
        geom.contype, geom.conaffinity = _CONTACTS[group]
    return spec


def _base_geoms(cfg: SceneConfig, T_marker_z1_base: np.ndarray) -> list[tuple[str, Geom]]:
    """The named static geoms every task shares: table top, board, the Z1's riser (world frame)."""
    (x0, y0), (x1, y1) = cfg.table_min_xy, cfg.table_max_xy
    w, h = cfg.board.size_m
    margin = cfg.board.square_length / 2  # the paper margin draw_board paints
    geoms = [
        (
            "table",
            Geom(
                "box",
                ((x1 - x0) / 2, (y1 - y0) / 2, cfg.table_thickness / 2),
                ((x0 + x1) / 2, (y0 + y1) / 2, -cfg.table_thickness / 2),
                rgba=(0.62, 0.5, 0.38, 1.0),
            ),
        ),
        # The board lies face up: marker (x, y) -> world (x, -y).
        (
            "board",
            Geom(
                "box",
                (w / 2 + margin, h / 2 + margin, 0.0005),
                (w / 2, -h / 2, 0.0005),
                rgba=(0.92, 0.92, 0.9, 1.0),
            ),
        ),
    ]
    base_z1 = (T_WORLD_MARKER @ T_marker_z1_base)[:3, 3]
    if base_z1[2] > 1e-6:  # a riser block from the table top up to the Z1's base
        half = cfg.riser_half_width
        geoms.append(
            (
                "z1_riser",
                Geom(
                    "box",
                    (half, half, base_z1[2] / 2),
                    (base_z1[0], base_z1[1], base_z1[2] / 2),
                    rgba=(0.3, 0.3, 0.32, 1.0),
                ),
            )
        )
    return geoms


def static_scene_mesh(
    fixtures: tuple[Fixture, ...],
    config: SceneConfig | None = None,
    T_marker_z1_base: np.ndarray | None = None,
) -> trimesh.Trimesh:
    """The static scene (table, board, fixtures) as one triangle mesh in the marker frame.

    The ground truth of the environment mesh ``M^e`` the view sampler ray-casts against (the paper
    reconstructs it with nvblox); ``EgoAVFlowConfig.scene_mesh_path`` can point to it.
    """
    cfg = config or SceneConfig()
    T_z1 = Z1_D435.T_marker_base if T_marker_z1_base is None else T_marker_z1_base
    geoms = [g for _, g in _base_geoms(cfg, T_z1)]
    geoms += [g for fixture in fixtures for g in fixture.geoms]
    parts = []
    for g in geoms:
        if g.kind != "box":
            raise ValueError(f"static_scene_mesh: only box fixtures are supported, got a {g.kind}")
        q = _euler_quat(g.euler)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q)
        T_world_geom = make_transform(R.reshape(3, 3), np.asarray(g.pos))
        parts.append(
            trimesh.creation.box(extents=2 * np.asarray(g.size), transform=T_MARKER_WORLD @ T_world_geom)
        )
    return trimesh.util.concatenate(parts)


class ArmHandle:
    """Indices of one attached arm in the compiled model."""

    def __init__(self, model: mujoco.MjModel, config: RobotConfig, prefix: str, T_world_base: np.ndarray):
        self.config = config
        self.prefix = prefix
        self.T_world_base = T_world_base
        self.T_marker_base = T_MARKER_WORLD @ T_world_base
        joint_ids = [model.joint(prefix + j).id for j in config.joint_names]
        self.qpos_adr = np.array([model.jnt_qposadr[j] for j in joint_ids])
        self.dof_adr = np.array([model.jnt_dofadr[j] for j in joint_ids])
        self.actuators = np.array([model.actuator(prefix + j).id for j in config.joint_names])
        self.finger_qpos_adr = np.array(
            [model.jnt_qposadr[model.joint(prefix + j).id] for j in config.gripper_joint_names], dtype=int
        )
        self.finger_actuators = np.array(
            [model.actuator(prefix + j).id for j in config.gripper_joint_names], dtype=int
        )
        self.tool_body = model.body(prefix + config.tool_link).id
        self.camera_body = model.body(prefix + config.camera_link).id if config.camera_link else -1
        # The body holding the camera's housing: rays start on its front face, so they skip it.
        self.camera_housing_body = int(model.body_parentid[self.camera_body]) if config.camera_link else -1
        bodies = [b for b in range(model.nbody) if model.body(b).name.startswith(prefix)]
        self.bodies = np.array(bodies)


class SimScene:
    """The compiled scene and handles to everything the env, the oracle and the demo player move.

    ``robots=False`` leaves both arms out (the human demonstrations); ``hand_bones`` adds the
    mocap bodies of a human hand and forearm (see :mod:`lerobot_egoavflow.sim.human_demos`);
    ``T_marker_z1_base`` places the camera arm elsewhere than its config's default (a task's);
    ``arm`` picks the manipulation arm (``"widowx_ai"`` or ``"wx250s"``), placed at its config's base.
    """

    def __init__(
        self,
        fixtures: tuple[Fixture, ...],
        objects: tuple[ObjectModel, ...],
        config: SceneConfig | None = None,
        robots: bool = True,
        hand_bones: int = 0,
        T_marker_z1_base: np.ndarray | None = None,
        arm: str | RobotConfig = DEFAULT_MANIPULATION_ARM,
    ):
        self.config = config or SceneConfig()
        self.arm_config = wx_config = manipulation_arm(arm)
        cfg = self.config
        spec = mujoco.MjSpec()
        spec.option.timestep = cfg.timestep
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.compiler.autolimits = True
        world = spec.worldbody

        T_marker_base = {
            wx_config.name: wx_config.T_marker_base,
            Z1_D435.name: Z1_D435.T_marker_base if T_marker_z1_base is None else np.asarray(T_marker_z1_base),
        }
        for name, geom in _base_geoms(cfg, T_marker_base[Z1_D435.name]):
            _add_geom(world, geom, GROUP_SCENE, name=name)
        self.board = cfg.board
        for fixture in fixtures:
            for geom in fixture.geoms:
                _add_geom(world, geom, GROUP_SCENE)

        for obj in objects:
            body = world.add_body(name=obj.name, pos=[0.0, 0.0, -1.0])
            body.add_freejoint(name=obj.name + "/free")
            for geom in obj.geoms:
                _add_geom(body, geom, GROUP_OBJECT)
            for g in body.geoms:
                g.friction = np.array([obj.friction, 0.01, 0.001])
                g.condim = 4
                g.solref = np.array([0.004, 1.0])
            body.mass = obj.mass
            body.explicitinertial = False

        self.has_robots = robots
        self.T_world_base: dict[str, np.ndarray] = {}
        if robots:
            for config, prefix in ((wx_config, WIDOWX_PREFIX), (Z1_D435, Z1_PREFIX)):
                group = GROUP_WIDOWX if prefix == WIDOWX_PREFIX else GROUP_Z1
                T_world_base = T_WORLD_MARKER @ T_marker_base[config.name]
                if T_world_base[2, 2] < 0.999:
                    raise ValueError(
                        f"robot config {config.name!r}: T_marker_base does not stand the base upright on the "
                        "table (its z axis must be the marker's -z)"
                    )
                self.T_world_base[config.name] = T_world_base
                frame = world.add_frame(pos=T_world_base[:3, 3], quat=_quat_wxyz(T_world_base[:3, :3]))
                spec.attach(_robot_spec(config, group, cfg), prefix=prefix, frame=frame)
            tool = WIDOWX_PREFIX + wx_config.tool_link
            for obj in objects:
                eq = spec.add_equality(name=f"grasp/{obj.name}")
                eq.type = mujoco.mjtEq.mjEQ_WELD
                eq.objtype = mujoco.mjtObj.mjOBJ_BODY
                eq.name1 = tool
                eq.name2 = obj.name
                eq.active = False
                eq.solref = np.asarray(cfg.weld_solref)

        self.hand_bones = hand_bones
        for i in range(hand_bones):
            body = world.add_body(name=f"hand/{i}", mocap=True, pos=[0.0, 0.0, -1.0])
            _add_geom(body, Geom("capsule", (0.008, 0.01), rgba=(0.86, 0.66, 0.55, 1.0)), GROUP_HAND)

        self.spec = spec
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.board_geom = m.geom("board").id
        self.table_geom = m.geom("table").id
        self.objects = {obj.name: obj for obj in objects}
        self.object_body = {obj.name: m.body(obj.name).id for obj in objects}
        self.object_qpos_adr = {
            obj.name: int(m.jnt_qposadr[m.joint(obj.name + "/free").id]) for obj in objects
        }
        self.object_dof_adr = {obj.name: int(m.jnt_dofadr[m.joint(obj.name + "/free").id]) for obj in objects}
        self.wx: ArmHandle | None = None
        self.z1: ArmHandle | None = None
        self.grasp_eq: dict[str, int] = {}
        if robots:
            self.wx = ArmHandle(m, wx_config, WIDOWX_PREFIX, self.T_world_base[wx_config.name])
            self.z1 = ArmHandle(m, Z1_D435, Z1_PREFIX, self.T_world_base[Z1_D435.name])
            self.grasp_eq = {name: m.equality(f"grasp/{name}").id for name in self.objects}
        self.hand_mocap = np.array(
            [m.body_mocapid[m.body(f"hand/{i}").id] for i in range(hand_bones)], dtype=int
        )
        self.hand_geom = np.array(
            [m.body_geomadr[m.body(f"hand/{i}").id] for i in range(hand_bones)], dtype=int
        )
        if robots:
            for arm in (self.wx, self.z1):
                self._tune_servos(arm)

    def _tune_servos(self, arm: ArmHandle) -> None:
        """Critically damped joint servos: ``kp = w^2 M``, ``kv = 2 w M`` with ``M`` the joint's inertia.

        A single gain for every joint is either too soft for the shoulder or unstable on the light
        wrist links at this time step; scaling by the joint-space inertia (at the home pose, armature
        included) gives every joint the same bandwidth.
        """
        m, d = self.model, mujoco.MjData(self.model)
        d.qpos[arm.qpos_adr] = arm.config.home
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        w = 2.0 * np.pi * self.config.servo_bandwidth_hz
        for a, dof in zip(arm.actuators, arm.dof_adr, strict=True):
            inertia = M[dof, dof]
            m.actuator_gainprm[a, 0] = w * w * inertia
            m.actuator_biasprm[a, 1] = -w * w * inertia
            m.actuator_biasprm[a, 2] = -2.0 * w * inertia

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        for e in self.grasp_eq.values():
            self.data.eq_active[e] = 0

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)

    def body_pose(self, body: int, data: mujoco.MjData | None = None) -> np.ndarray:
        """``T_world_body`` (4, 4) from the last kinematics pass."""
        d = self.data if data is None else data
        return make_transform(d.xmat[body].reshape(3, 3).copy(), d.xpos[body].copy())

    def object_pose(self, name: str, data: mujoco.MjData | None = None) -> np.ndarray:
        return self.body_pose(self.object_body[name], data)

    def set_object_pose(self, name: str, T_world_obj: np.ndarray, data: mujoco.MjData | None = None) -> None:
        d = self.data if data is None else data
        adr = self.object_qpos_adr[name]
        d.qpos[adr : adr + 3] = T_world_obj[:3, 3]
        d.qpos[adr + 3 : adr + 7] = _quat_wxyz(T_world_obj[:3, :3])
        dof = self.object_dof_adr[name]
        d.qvel[dof : dof + 6] = 0.0

    def set_arm_qpos(self, arm: ArmHandle, q: np.ndarray, finger: float | None = None) -> None:
        """Place an arm (and its servo targets) at ``q``; fingers at ``finger`` metres per jaw."""
        self.data.qpos[arm.qpos_adr] = q
        self.data.qvel[arm.dof_adr] = 0.0
        self.data.ctrl[arm.actuators] = q
        if finger is not None and len(arm.finger_qpos_adr):
            self.data.qpos[arm.finger_qpos_adr] = finger
            self.data.ctrl[arm.finger_actuators] = finger

    def arm_qpos(self, arm: ArmHandle, data: mujoco.MjData | None = None) -> np.ndarray:
        d = self.data if data is None else data
        return d.qpos[arm.qpos_adr].copy()

    # ------------------------------------------------------------------ grasp
    def engage_grasp(self, name: str) -> None:
        """Weld object ``name`` to the WidowX tool frame where it is now (a kinematic grasp).

        The weld's relative pose is the object's current pose in the tool frame, so engaging it
        does not move the object; the fingers are closed on the object by the caller.
        """
        e = self.grasp_eq[name]
        T_tool_obj = invert_transform(self.body_pose(self.wx.tool_body)) @ self.object_pose(name)
        # eq_data: anchor (3, in body 2), relpos (3, body 2's anchor in body 1), relquat (4), torquescale
        self.model.eq_data[e, 0:3] = 0.0
        self.model.eq_data[e, 3:6] = T_tool_obj[:3, 3]
        self.model.eq_data[e, 6:10] = _quat_wxyz(T_tool_obj[:3, :3])
        self.model.eq_data[e, 10] = 1.0
        self.data.eq_active[e] = 1

    def release_grasp(self, name: str) -> None:
        self.data.eq_active[self.grasp_eq[name]] = 0

    def grasped(self, name: str) -> bool:
        return bool(self.data.eq_active[self.grasp_eq[name]]) if self.grasp_eq else False

    # ------------------------------------------------------------------ hand (demonstrations)
    def set_hand_bones(self, start_k3: np.ndarray, end_k3: np.ndarray, radius_k: np.ndarray) -> None:
        """Pose the hand's capsules from bone end points (world frame); unused bones go under the table."""
        k = len(start_k3)
        if k > self.hand_bones:
            raise ValueError(f"{k} bones, the scene has {self.hand_bones}")
        d, m = self.data, self.model
        for i in range(self.hand_bones):
            mid = self.hand_mocap[i]
            if i >= k:
                d.mocap_pos[mid] = (0.0, 0.0, -1.0)
                continue
            a, b = start_k3[i], end_k3[i]
            axis = b - a
            length = float(np.linalg.norm(axis))
            z = axis / length if length > 1e-9 else np.array([0.0, 0.0, 1.0])
            helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
            x = np.cross(helper, z)
            x /= np.linalg.norm(x)
            R = np.stack([x, np.cross(z, x), z], axis=-1)
            d.mocap_pos[mid] = 0.5 * (a + b)
            d.mocap_quat[mid] = _quat_wxyz(R)
            g = self.hand_geom[i]
            m.geom_size[g, 0] = radius_k[i]
            m.geom_size[g, 1] = max(0.5 * length, 1e-4)
            m.geom_rbound[g] = 0.5 * length + radius_k[i]
