"""The Unitree Z1 (the camera arm) as a LeRobot robot: Unitree's SDK on hardware, MuJoCo for tests.

``backend="sdk"`` drives the real arm through ``unitree_arm_interface``, the Python binding of
Unitree's ``z1_sdk`` (built from source, it talks UDP to Unitree's ``z1_controller``; it is not on
PyPI and is imported only when this backend connects). ``backend="mujoco"`` runs the project's Z1 +
D435 model (``configs/robots/z1_d435.urdf``) under position control, with a ``d435`` MuJoCo camera at
the optical frame that :class:`~lerobot_egoavflow.hardware.mujoco_camera.MujocoCamera` renders, for
tests and dry runs without the arm; with ``mujoco_task`` the simulated Z1 stands in a sim task's scene
(:mod:`lerobot_egoavflow.hardware.task_scene`: the env's table, fixtures and object, the WidowX AI
posed from the rig's readings). Targets pass the guards before either backend sees them.
"""

from __future__ import annotations

import importlib
import logging
import math
import sys
import threading
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from lerobot.robots import Robot, RobotConfig

from lerobot_egoavflow.robots import Z1_D435
from lerobot_egoavflow.robots.guards import ArmGuard, ArmGuardConfig, RigGuard, SafeTargets

logger = logging.getLogger(__name__)

SDK_MODULE = "unitree_arm_interface"
SDK_HELP = (
    "the z1 robot's sdk backend needs Unitree's z1_sdk Python binding `unitree_arm_interface`, which is "
    "not on PyPI: clone https://github.com/unitreerobotics/z1_sdk, build it (mkdir build && cd build && "
    "cmake .. && make), then pass its lib folder as --robot.sdk_path (or add it to PYTHONPATH); "
    "Unitree's z1_controller must be running (docs/robots.md). For a run without the arm use "
    "--robot.backend=mujoco."
)


class PublishedScene(NamedTuple):
    """A running MuJoCo backend's scene for the MuJoCo camera; ``task_scene`` renders a task scene."""

    model: Any
    data: Any
    lock: threading.Lock
    task_scene: Any = None  # a RigTaskScene, or None (the plain scene's own `d435` OpenGL camera)


# Scenes of running MuJoCo backends by name, for the MuJoCo camera.
MUJOCO_SCENES: dict[str, PublishedScene] = {}


@RobotConfig.register_subclass("z1")
@dataclass
class Z1Config(RobotConfig):
    # "sdk": the real arm through unitree_arm_interface; "mujoco": the simulated arm.
    backend: str = "sdk"
    # Folder holding the built `unitree_arm_interface` module (z1_sdk/lib); None: already importable.
    sdk_path: str | None = None
    # The arm carries Unitree's gripper (the paper's camera arm does not).
    has_gripper: bool = False
    # Time to reach each commanded target, s (one policy step at 4 Hz).
    goal_time_s: float = 0.25
    # Log every command instead of sending it.
    dry_run: bool = False
    # Largest joint change per command, rad; None: the velocity limits (3.14 rad/s) x goal_time_s.
    max_step_rad: float | None = None
    # Box the camera's optical frame must stay in, marker frame, m; None: no box.
    workspace_min: tuple[float, float, float] | None = None
    workspace_max: tuple[float, float, float] | None = None
    # Base pose in the marker frame, 4x4 row-major (16 values); None: the model's default placement.
    T_marker_base: list[float] | None = None
    # Name under which the MuJoCo backend publishes its scene for `egoavflow_mujoco` cameras.
    mujoco_scene: str = "z1"
    # MuJoCo backend: a sim task (`spray`, `doll`, `toilet_paper`, `towel`) whose scene the Z1 stands
    # in (table, board, fixtures, the object, the WidowX AI posed from the rig's readings; the Z1's
    # base is that task's); None: the Z1 and a plain floor.
    mujoco_task: str | None = None
    # The object's start in its fixture, drawn as the sim env's reset(seed=...) draws it.
    mujoco_task_seed: int = 0
    cameras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.backend not in ("sdk", "mujoco"):
            raise ValueError(f"z1: backend must be 'sdk' or 'mujoco', got {self.backend!r}")
        if self.mujoco_task is not None and self.backend != "mujoco":
            raise ValueError(f"z1: mujoco_task needs backend='mujoco', got backend={self.backend!r}")


class _SDKBackend:
    """Joint control through Unitree's ``unitree_arm_interface`` (z1_sdk's example_lowcmd pattern)."""

    def __init__(self, config: Z1Config):
        if config.sdk_path and config.sdk_path not in sys.path:
            sys.path.append(config.sdk_path)
        try:
            sdk = importlib.import_module(SDK_MODULE)
        except ImportError as err:
            raise ImportError(SDK_HELP) from err
        self.sdk = sdk
        self.arm = sdk.ArmInterface(hasGripper=config.has_gripper)
        self.arm.loopOn()
        self.arm.startTrack(sdk.ArmFSMState.JOINTCTRL)

    def read(self) -> np.ndarray:
        return np.asarray(self.arm.lowstate.getQ(), dtype=np.float64)[:6]

    def command(self, q_d: np.ndarray, goal_time_s: float) -> None:
        qd = (q_d - self.read()) / goal_time_s
        self.arm.setArmCmd(q_d, qd, np.zeros(6))

    def close(self) -> None:
        self.arm.loopOff()


def build_z1_mujoco():
    """The Z1 + D435 URDF as a MuJoCo model with position actuators and a ``d435`` camera."""
    import mujoco

    spec = mujoco.MjSpec.from_string(Z1_D435.urdf_path.read_text())
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    for name in Z1_D435.joint_names:
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=300.0, kv=20.0)
        spec.joint(name).armature = 0.01
    for body in spec.bodies:
        body.gravcomp = 1.0  # the Z1's controller compensates gravity; position gains alone would sag
    optical = spec.body(Z1_D435.camera_link)
    # A MuJoCo camera looks along its -z with y up; the optical frame looks along +z with y down.
    optical.add_camera(name="d435", quat=[0.0, 1.0, 0.0, 0.0], fovy=math.degrees(2 * math.atan(240 / 615)))
    spec.worldbody.add_light(pos=[0.5, 0.0, 1.5], dir=[0.0, 0.0, -1.0])
    floor = spec.worldbody.add_geom(
        type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.0, 2.0, 0.05], pos=[0, 0, -0.25]
    )
    floor.rgba = [0.6, 0.6, 0.55, 1.0]
    model = spec.compile()
    return model, mujoco.MjData(model)


class _MujocoBackend:
    def __init__(self, config: Z1Config):
        import mujoco

        self.mujoco = mujoco
        self.task_scene = None
        if config.mujoco_task is None:
            self.model, self.data = build_z1_mujoco()
            self.lock = threading.Lock()
            self.qpos = [self.model.joint(j).qposadr[0] for j in Z1_D435.joint_names]
            self.act = [self.model.actuator(j).id for j in Z1_D435.joint_names]
            self.data.qpos[self.qpos] = Z1_D435.home
            self.data.ctrl[self.act] = Z1_D435.home
            mujoco.mj_forward(self.model, self.data)
        else:
            from lerobot_egoavflow.hardware.task_scene import RigTaskScene

            self.task_scene = RigTaskScene(config.mujoco_task, config.mujoco_task_seed)
            self.model, self.data, self.lock = (
                self.task_scene.model,
                self.task_scene.data,
                self.task_scene.lock,
            )
            self.qpos = list(self.task_scene.z1.qpos_adr)
            self.act = list(self.task_scene.z1.actuators)
        self.name = config.mujoco_scene
        MUJOCO_SCENES[self.name] = PublishedScene(self.model, self.data, self.lock, self.task_scene)

    def read(self) -> np.ndarray:
        with self.lock:
            return self.data.qpos[self.qpos].copy()

    def command(self, q_d: np.ndarray, goal_time_s: float) -> None:
        """Ramp the position targets over ``goal_time_s`` of simulated time (as the SDK's
        trajectory does), stepping the physics."""
        with self.lock:
            q0 = self.data.ctrl[self.act].copy()
            n = max(1, round(goal_time_s / self.model.opt.timestep))
            for i in range(1, n + 1):
                self.data.ctrl[self.act] = q0 + (q_d - q0) * i / n
                self.mujoco.mj_step(self.model, self.data)
            self.mujoco.mj_step(self.model, self.data, nstep=n)  # settle

    def close(self) -> None:
        MUJOCO_SCENES.pop(self.name, None)


class Z1(Robot):
    """Unitree Z1: six joints as ``joint1.pos`` .. ``joint6.pos`` (rad)."""

    config_class = Z1Config
    name = "z1"

    def __init__(self, config: Z1Config):
        super().__init__(config)
        self.config = config
        self.backend = None
        self.safe: SafeTargets | None = None
        self.last_refusals = []

    @property
    def observation_features(self) -> dict:
        return {f"{j}.pos": float for j in Z1_D435.joint_names}

    @property
    def action_features(self) -> dict:
        return {f"{j}.pos": float for j in Z1_D435.joint_names}

    @property
    def is_connected(self) -> bool:
        return self.backend is not None

    @property
    def is_calibrated(self) -> bool:
        return True  # joint zero set by Unitree; the camera mount comes from `egoavflow-calibrate`

    def calibrate(self) -> None:
        logger.info("%s: joints are calibrated by Unitree; the D435 mount: `egoavflow-calibrate`", self)

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise RuntimeError(f"{self} is already connected")
        self.backend = (
            _SDKBackend(self.config) if self.config.backend == "sdk" else _MujocoBackend(self.config)
        )
        self.configure()

    def arm_guard(self) -> ArmGuard:
        c = self.config
        step = (
            c.max_step_rad
            if c.max_step_rad is not None
            else tuple(v * c.goal_time_s for v in Z1_D435.velocity_limits)
        )
        T = None if c.T_marker_base is None else np.asarray(c.T_marker_base, dtype=np.float64).reshape(4, 4)
        scene = self.task_scene
        if scene is not None:  # the simulated arm stands where the task scene put it
            if T is not None and not np.allclose(T, scene.T_marker_z1_base, atol=1e-3):
                raise ValueError(
                    f"{self}: T_marker_base (the calibration's T_marker_z1_base) is not where the "
                    f"{c.mujoco_task!r} task scene stands the Z1: "
                    f"{scene.T_marker_z1_base[:3, 3].round(4).tolist()} "
                    "(marker frame, m); calibrate the simulated rig with the scene's placements"
                )
            T = scene.T_marker_z1_base
        cfg = ArmGuardConfig(max_step_rad=step, workspace_min=c.workspace_min, workspace_max=c.workspace_max)
        return ArmGuard(Z1_D435, cfg, T_marker_base=T, name=self.name)

    @property
    def task_scene(self):
        """The MuJoCo backend's task scene (:class:`~lerobot_egoavflow.hardware.task_scene.RigTaskScene`),
        or None."""
        return getattr(self.backend, "task_scene", None)

    def configure(self) -> None:
        self.safe = SafeTargets(RigGuard({self.name: self.arm_guard()}), {self.name: self.backend.read()})

    def get_observation(self) -> dict[str, float]:
        if not self.is_connected:
            raise RuntimeError(f"{self} is not connected")
        return {f"{j}.pos": float(v) for j, v in zip(Z1_D435.joint_names, self.backend.read(), strict=True)}

    def send_action(self, action: dict[str, float]) -> dict[str, float]:
        """Send joint targets after the guards; a refused target holds the last safe one (logged)."""
        if not self.is_connected:
            raise RuntimeError(f"{self} is not connected")
        missing = [k for k in self.action_features if k not in action]
        if missing:
            raise KeyError(f"{self}: action lacks {missing}")
        q = np.array([action[f"{j}.pos"] for j in Z1_D435.joint_names], dtype=np.float64)
        q_send, self.last_refusals = self.safe.step(
            {self.name: q}, q_currents={self.name: self.backend.read()}
        )
        sent = {f"{j}.pos": float(v) for j, v in zip(Z1_D435.joint_names, q_send[self.name], strict=True)}
        if self.config.dry_run:
            logger.info("%s dry run, not sent: %s", self, sent)
        else:
            self.backend.command(q_send[self.name], self.config.goal_time_s)
        return sent

    def disconnect(self) -> None:
        if self.backend is not None:
            backend, self.backend = self.backend, None
            backend.close()
