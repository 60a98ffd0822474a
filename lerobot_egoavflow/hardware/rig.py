"""The paper's rig as one LeRobot robot: the WidowX AI manipulates, the Z1 carries the D435.

Observations are the two arms' joints (``widowx.joint_0.pos`` .., ``z1.joint1.pos`` ..) and the
camera (``d435`` colour (H, W, 3) and, with depth, ``d435.depth`` (H, W, 1) uint16 mm) through
LeRobot's own RealSense camera (a MuJoCo-rendered one for tests and dry runs). Actions are the two
arms' joint targets; before either arm moves, :class:`RigGuard` checks both together, the clearance
between the arms' posed meshes included, and a refused pair holds both arms at their last safe
targets. The extrinsics (both bases in the marker frame, the D435 on the Z1's flange) come from
``egoavflow-calibrate`` and live in LeRobot's calibration file of this robot.

Under ``lerobot-rollout`` the EgoAVFlow policy's rig steps (``processor_egoavflow``) turn these
features into the policy's and its plan into these actions; after each send the rig closes that tick
(:func:`finish_rig_tick`), which logs the tick's timing.

Simulated (``--robot.widowx.ip_address=127.0.0.1`` to ``trossen_arm_sim``, ``--robot.z1.backend=mujoco``,
an ``egoavflow_mujoco`` camera), ``--robot.z1.mujoco_task=spray`` puts the rig in that sim task's
scene (:mod:`lerobot_egoavflow.hardware.task_scene`): the rig poses the scene's WidowX AI from the
joints it reads from the controller before every render, so the D435 sees both arms and the task.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from lerobot.cameras import CameraConfig
from lerobot.cameras.realsense import RealSenseCameraConfig
from lerobot.cameras.utils import make_cameras_from_configs
from lerobot.robots import Robot, RobotConfig

from lerobot_egoavflow.hardware.widowx_ai import ARM_JOINTS, WidowXAI, WidowXAIConfig
from lerobot_egoavflow.hardware.z1 import Z1, Z1Config
from lerobot_egoavflow.policies.egoavflow.processor_egoavflow import finish_rig_tick, register_rig_step_caps
from lerobot_egoavflow.robots import Z1_D435, RobotKinematics, get_robot_config
from lerobot_egoavflow.robots.calibration import CalibrationError, RigCalibration
from lerobot_egoavflow.robots.guards import ArmGuard, ArmGuardConfig, RigGuard, SafeTargets

logger = logging.getLogger(__name__)


def _default_cameras() -> dict[str, CameraConfig]:
    return {
        "d435": RealSenseCameraConfig(
            serial_number_or_name="Intel RealSense D435", fps=30, width=640, height=480, use_depth=True
        )
    }


@RobotConfig.register_subclass("egoavflow_rig")
@dataclass
class EgoAVFlowRigConfig(RobotConfig):
    # The manipulation arm and the camera arm (their own settings: addresses, backends, dry run).
    widowx: WidowXAIConfig = field(default_factory=WidowXAIConfig)
    z1: Z1Config = field(default_factory=Z1Config)
    # The D435 on the Z1 (`lerobot-find-cameras realsense` lists serial numbers).
    cameras: dict[str, CameraConfig] = field(default_factory=_default_cameras)
    # Kinematic model of the WidowX for the clearance check (a `lerobot_egoavflow.robots` name).
    widowx_model: str = "widowx_ai"
    # Least distance between the two arms' surfaces, m.
    min_clearance_m: float = 0.05
    # Log every command instead of sending it, for both arms.
    dry_run: bool = False
    # Z1 joints (rad) the camera arm moves to on connect, in guarded steps over `ready_time_s` (e.g. a
    # view of the workspace before a rollout); None: both arms stay where they are.
    z1_ready_qpos: list[float] | None = None
    # WidowX joints (rad, 6) it moves to on connect, gripper open, before the Z1's; None: it stays.
    widowx_ready_qpos: list[float] | None = None
    ready_time_s: float = 2.0
    # Log each tick's joint targets, what the guards let through and the joints measured before sending,
    # per arm (INFO).
    log_joints: bool = False


class EgoAVFlowRig(Robot):
    config_class = EgoAVFlowRigConfig
    name = "egoavflow_rig"

    def __init__(self, config: EgoAVFlowRigConfig):
        self.rig_calibration: RigCalibration | None = None
        super().__init__(config)
        self.config = config
        config.widowx.dry_run = config.widowx.dry_run or config.dry_run
        config.z1.dry_run = config.z1.dry_run or config.dry_run
        if self.rig_calibration is not None:
            T = self.rig_calibration
            config.widowx.T_marker_base = T.transform("T_marker_widowx_base").reshape(-1).tolist()
            config.z1.T_marker_base = T.transform("T_marker_z1_base").reshape(-1).tolist()
        self.widowx = WidowXAI(config.widowx)
        self.z1 = Z1(config.z1)
        # Built on connect: LeRobot's RealSense camera looks its device up when constructed.
        self.cameras = {}
        self.safe: SafeTargets | None = None
        self.last_refusals = []
        self.refusal_count = 0  # commands refused since connect
        self._observe_s = 0.0  # duration of the last get_observation

    # LeRobot keeps motor calibrations in this file; the rig keeps its extrinsics there instead.
    def _load_calibration(self, fpath=None) -> None:
        path = self.calibration_fpath if fpath is None else fpath
        try:
            self.rig_calibration = RigCalibration.load(path)
        except CalibrationError as err:
            logger.warning("%s: ignoring the calibration file: %s", self, err)

    def _save_calibration(self, fpath=None) -> None:
        self.rig_calibration.save(self.calibration_fpath if fpath is None else fpath)

    @property
    def is_calibrated(self) -> bool:
        return self.rig_calibration is not None

    def calibrate(self) -> None:
        """Explain where the extrinsics come from; `egoavflow-calibrate` solves them from recorded views."""
        print(
            f"{self}: record the D435's views of the board at 8+ Z1 poses and the WidowX's touches of "
            f"board corners (docs/robots.md, calibration), then run `egoavflow-calibrate VIEWS "
            f"--robot-id {self.id}`; it writes {self.calibration_fpath}."
        )

    @property
    def _camera_features(self) -> dict:
        out = {}
        for key, cfg in self.config.cameras.items():
            out[key] = (cfg.height, cfg.width, 3)
            if getattr(cfg, "use_depth", False):
                out[f"{key}.depth"] = (cfg.height, cfg.width, 1)
        return out

    @property
    def observation_features(self) -> dict:
        return {
            **{f"widowx.{k}": v for k, v in self.widowx.observation_features.items()},
            **{f"z1.{k}": v for k, v in self.z1.observation_features.items()},
            **self._camera_features,
        }

    @property
    def action_features(self) -> dict:
        return {
            **{f"widowx.{k}": v for k, v in self.widowx.action_features.items()},
            **{f"z1.{k}": v for k, v in self.z1.action_features.items()},
        }

    @property
    def is_connected(self) -> bool:
        return self.widowx.is_connected and self.z1.is_connected

    def connect(self, calibrate: bool = True) -> None:
        if not self.is_calibrated:
            logger.warning(
                "%s: no calibration at %s; the arms' default placements are used",
                self,
                self.calibration_fpath,
            )
        try:
            self.z1.connect(calibrate=False)
            self.widowx.connect(calibrate=False)
            self.cameras = make_cameras_from_configs(self.config.cameras)
            for cam in self.cameras.values():
                cam.connect()
            self._check_task_scene()
            self._pose_task_scene()
            self.configure()
            if self.config.widowx_ready_qpos is not None:
                self._move_widowx_to_ready()
            if self.config.z1_ready_qpos is not None:
                self._move_z1_to_ready()
        except BaseException:
            self.disconnect()  # leave nothing half connected
            raise

    def configure(self) -> None:
        wx_model = get_robot_config(self.config.widowx_model)
        wx_guard = self.widowx.arm_guard()
        wx_guard = ArmGuard(
            wx_model,
            ArmGuardConfig(
                max_step_rad=tuple(wx_guard.max_step),
                workspace_min=self.config.widowx.workspace_min,
                workspace_max=self.config.widowx.workspace_max,
            ),
            T_marker_base=wx_guard.T_marker_base if self.config.widowx.T_marker_base else None,
            kinematics=RobotKinematics(wx_model),
        )
        guard = RigGuard(
            {"widowx": wx_guard, "z1": self.z1.arm_guard()},
            (("widowx", "z1"),),
            min_clearance_m=self.config.min_clearance_m,
        )
        q = self._joints()
        self.safe = SafeTargets(guard, q)
        # The policy's joint-target step keeps its steps under these caps.
        register_rig_step_caps(self.id, {name: g.max_step for name, g in guard.arms.items()})

    def _check_task_scene(self) -> None:
        """A simulated task scene places the WidowX's base; the calibration in use must agree."""
        scene = self.z1.task_scene
        if scene is None or self.config.widowx.T_marker_base is None:
            return
        T = np.asarray(self.config.widowx.T_marker_base, dtype=np.float64).reshape(4, 4)
        if not np.allclose(T, scene.T_marker_widowx_base, atol=1e-3):
            raise ValueError(
                f"{self}: the calibration's T_marker_widowx_base is not where the "
                f"{self.config.z1.mujoco_task!r} task scene stands the WidowX AI: "
                f"{scene.T_marker_widowx_base[:3, 3].round(4).tolist()} "
                "(marker frame, m); calibrate the simulated rig with the scene's placements"
            )

    def _pose_task_scene(self, wx_obs: dict | None = None) -> None:
        """Pose a simulated task scene's WidowX from the controller's readings (no-op on hardware)."""
        scene = self.z1.task_scene
        if scene is None:
            return
        wx_obs = self.widowx.get_observation() if wx_obs is None else wx_obs
        scene.pose_widowx(np.array([wx_obs[f"{j}.pos"] for j in ARM_JOINTS]), wx_obs["gripper.pos"])

    def _move_widowx_to_ready(self) -> None:
        """Move the WidowX to ``widowx_ready_qpos`` (gripper open) in guarded steps, then restart the
        rig's safe targets."""
        q_goal = np.asarray(self.config.widowx_ready_qpos, dtype=np.float64)
        if q_goal.shape != (len(ARM_JOINTS),):
            raise ValueError(f"{self}: widowx_ready_qpos must have {len(ARM_JOINTS)} values, got {q_goal}")
        self.widowx.move_to(q_goal, self.config.widowx.gripper_open_m, duration_s=self.config.ready_time_s)
        if self.widowx.last_refusals:
            raise RuntimeError(
                f"{self}: the move to widowx_ready_qpos was refused: {self.widowx.last_refusals}"
            )
        self._pose_task_scene()
        self.configure()

    def _move_z1_to_ready(self) -> None:
        """Ramp the Z1 to ``z1_ready_qpos`` through its guards, then restart the rig's safe targets."""
        q_goal = np.asarray(self.config.z1_ready_qpos, dtype=np.float64)
        if q_goal.shape != (len(Z1_D435.joint_names),):
            raise ValueError(f"{self}: z1_ready_qpos must have 6 values, got {q_goal}")
        q_now = self._joints()["z1"]
        steps = max(1, int(np.ceil(self.config.ready_time_s / self.config.z1.goal_time_s)))
        for s in range(1, steps + 1):
            q = q_now + (q_goal - q_now) * s / steps
            self.z1.send_action({f"{j}.pos": float(v) for j, v in zip(Z1_D435.joint_names, q, strict=True)})
            if self.z1.last_refusals:
                raise RuntimeError(f"{self}: the move to z1_ready_qpos was refused: {self.z1.last_refusals}")
        self.configure()

    def _joints(self) -> dict[str, np.ndarray]:
        wx, z1 = self.widowx.get_observation(), self.z1.get_observation()
        return {
            "widowx": np.array([wx[f"{j}.pos"] for j in ARM_JOINTS]),
            "z1": np.array([z1[f"{j}.pos"] for j in Z1_D435.joint_names]),
        }

    def T_flange_cam(self) -> np.ndarray:
        """The D435's optical frame on the Z1's flange: calibrated, else the model's nominal mount."""
        if self.rig_calibration is not None:
            return self.rig_calibration.transform("T_flange_cam")
        kin = RobotKinematics(Z1_D435)
        return np.linalg.inv(kin.forward(Z1_D435.home, link="link06")[0]) @ kin.forward(Z1_D435.home)[0]

    def get_observation(self) -> dict:
        start = time.perf_counter()
        wx_obs = self.widowx.get_observation()
        self._pose_task_scene(wx_obs)
        obs = {f"widowx.{k}": v for k, v in wx_obs.items()}
        obs.update({f"z1.{k}": v for k, v in self.z1.get_observation().items()})
        for key, cam in self.cameras.items():
            obs[key] = cam.async_read()
            if f"{key}.depth" in self._camera_features:
                obs[f"{key}.depth"] = cam.read_depth()
        self._observe_s = time.perf_counter() - start
        return obs

    def send_action(self, action: dict[str, float]) -> dict[str, float]:
        """Both arms' targets, checked together (clearance included); refused: both hold (logged)."""
        missing = [k for k in self.action_features if k not in action]
        if missing:
            raise KeyError(f"{self}: action lacks {missing}")
        start = time.perf_counter()
        q = {
            "widowx": np.array([action[f"widowx.{j}.pos"] for j in ARM_JOINTS]),
            "z1": np.array([action[f"z1.{j}.pos"] for j in Z1_D435.joint_names]),
        }
        q_now = self._joints()
        q_send, self.last_refusals = self.safe.step(q, q_currents=q_now)
        if self.config.log_joints:
            for arm in ("widowx", "z1"):
                logger.info(
                    "%s %s joints: target %s, sent %s, measured %s",
                    self.id,
                    arm,
                    np.round(q[arm], 4).tolist(),
                    np.round(q_send[arm], 4).tolist(),
                    np.round(q_now[arm], 4).tolist(),
                )
        wx_action = {f"{j}.pos": float(v) for j, v in zip(ARM_JOINTS, q_send["widowx"], strict=True)}
        wx_action["gripper.pos"] = float(action["widowx.gripper.pos"])
        z1_action = {f"{j}.pos": float(v) for j, v in zip(Z1_D435.joint_names, q_send["z1"], strict=True)}
        sent_z1 = self.z1.send_action(z1_action)
        sent_wx = self.widowx.send_action(wx_action)
        self.refusal_count += len(self.last_refusals)
        finish_rig_tick(
            self.id, self._observe_s, time.perf_counter() - start, tuple(map(str, self.last_refusals))
        )
        return {
            **{f"widowx.{k}": v for k, v in sent_wx.items()},
            **{f"z1.{k}": v for k, v in sent_z1.items()},
        }

    def disconnect(self) -> None:
        for cam in self.cameras.values():
            if cam.is_connected:
                cam.disconnect()
        self.widowx.disconnect()
        if self.z1.is_connected:
            self.z1.disconnect()
