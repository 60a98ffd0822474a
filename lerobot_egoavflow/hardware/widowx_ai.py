"""The Trossen WidowX AI as a LeRobot robot, driven by Trossen's own driver ``trossen_arm``.

The arm controller is reached over Ethernet (TCP 50001 / UDP 50000 at ``ip_address``); the same
code drives the simulator ``trossen_arm_sim`` on 127.0.0.1. Joint targets pass the guards of
:mod:`lerobot_egoavflow.robots.guards` before anything is sent; with ``dry_run`` they are only
logged.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from lerobot.robots import Robot, RobotConfig

from lerobot_egoavflow.robots import get_robot_config
from lerobot_egoavflow.robots.config import RobotConfig as ArmModel
from lerobot_egoavflow.robots.guards import ArmGuard, ArmGuardConfig, RigGuard, SafeTargets

logger = logging.getLogger(__name__)

ARM_JOINTS = tuple(f"joint_{i}" for i in range(6))


class RobotConnectionError(ConnectionError):
    """The arm controller (or simulator) did not answer; names the address and what failed."""


@RobotConfig.register_subclass("widowx_ai")
@dataclass
class WidowXAIConfig(RobotConfig):
    # Controller address (Trossen's factory default is 192.168.1.2; the simulator: 127.0.0.1).
    ip_address: str = "192.168.1.2"
    # `trossen_arm.Model` and `trossen_arm.StandardEndEffector` member names.
    model: str = "wxai_v0"
    end_effector: str = "wxai_v0_follower"
    # Gripper carriage opening (m, each carriage from the centre) that "open" and "closed" mean.
    gripper_open_m: float = 0.04
    gripper_closed_m: float = 0.0
    # Time the controller takes to reach each commanded target, s (one policy step at 4 Hz).
    goal_time_s: float = 0.25
    # Wait in `send_action` until the target is reached (scripts, tests) instead of streaming.
    blocking: bool = False
    # Log every command instead of sending it (the arm is connected and read, never moved).
    dry_run: bool = False
    # Kinematic model (a `lerobot_egoavflow.robots` name) for the workspace box; None: joint
    # limits and the step cap only, from the limits the controller reports.
    kinematic_model: str | None = "widowx_ai"
    # Largest joint change per command, rad; None: the controller's velocity limit x goal_time_s.
    max_step_rad: float | None = None
    # Box the tool point must stay in, marker frame, m (needs `kinematic_model`).
    workspace_min: tuple[float, float, float] | None = None
    workspace_max: tuple[float, float, float] | None = None
    # Base pose in the marker frame, 4x4 row-major (16 values); None: the model's default placement.
    T_marker_base: list[float] | None = None
    # Seconds `connect` waits for the controller's TCP server before giving up.
    timeout_s: float = 5.0
    # Cameras on the arm (none on the paper's rig).
    cameras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        if (self.workspace_min is not None or self.workspace_max is not None) and not self.kinematic_model:
            raise ValueError("widowx_ai: a workspace box needs kinematic_model (e.g. 'widowx_ai')")
        if not self.gripper_closed_m < self.gripper_open_m:
            raise ValueError("widowx_ai: gripper_closed_m must be below gripper_open_m")


def _driver():
    try:
        import trossen_arm
    except ImportError as err:
        raise ImportError(
            "the widowx_ai robot needs Trossen's driver: pip install 'lerobot_policy_egoavflow[hardware]' "
            "(or pip install trossen_arm)"
        ) from err
    return trossen_arm


def driver_arm_model(driver, name: str = "widowx_ai") -> ArmModel:
    """An arm description from the limits the controller reports (the arm joints, gripper apart)."""
    limits = driver.get_joint_limits()[: len(ARM_JOINTS)]
    lower = tuple(float(j.position_min) for j in limits)
    upper = tuple(float(j.position_max) for j in limits)
    return ArmModel(
        name=name,
        urdf="",
        base_link="base_link",
        tool_link="",
        joint_names=ARM_JOINTS,
        joint_lower=lower,
        joint_upper=upper,
        velocity_limits=tuple(float(j.velocity_max) for j in limits),
        home_qpos=tuple(min(max(0.0, lo), hi) for lo, hi in zip(lower, upper, strict=True)),
        driver="trossen_arm",
    )


class WidowXAI(Robot):
    """WidowX AI: 6 arm joints and the gripper, as ``joint_i.pos`` (rad) and ``gripper.pos`` (m)."""

    config_class = WidowXAIConfig
    name = "widowx_ai"

    def __init__(self, config: WidowXAIConfig):
        super().__init__(config)
        self.config = config
        self.driver = None
        self.guard: RigGuard | None = None
        self.safe: SafeTargets | None = None
        self.sent: list[dict[str, float]] = []  # every command sent (or, in a dry run, logged)

    @property
    def _motors(self) -> tuple[str, ...]:
        return (*ARM_JOINTS, "gripper")

    @property
    def observation_features(self) -> dict:
        return {f"{m}.pos": float for m in self._motors}

    @property
    def action_features(self) -> dict:
        return {f"{m}.pos": float for m in self._motors}

    @property
    def is_connected(self) -> bool:
        return self.driver is not None

    @property
    def is_calibrated(self) -> bool:
        return True  # absolute encoders, calibrated at the factory

    def calibrate(self) -> None:
        logger.info(
            "%s: the WidowX AI's joints are factory calibrated; its base in the marker frame comes "
            "from `egoavflow-calibrate` (docs/robots.md)",
            self,
        )

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise RuntimeError(f"{self} is already connected")
        ta = _driver()
        driver = ta.TrossenArmDriver()
        try:
            driver.configure(
                getattr(ta.Model, self.config.model),
                getattr(ta.StandardEndEffector, self.config.end_effector),
                self.config.ip_address,
                False,
                self.config.timeout_s,
            )
        except Exception as err:
            raise RobotConnectionError(
                f"{self}: no WidowX AI controller answers at {self.config.ip_address} ({err}); "
                "check the cable, the address (docs/robots.md, network) and that the controller is on"
            ) from err
        self.driver = driver
        self.configure()
        if calibrate and not self.is_calibrated:
            self.calibrate()

    def configure(self) -> None:
        ta = _driver()
        self._call("set all modes to position", self.driver.set_all_modes, ta.Mode.position)
        self.guard = RigGuard({self.name: self.arm_guard()})
        self.safe = SafeTargets(self.guard, {self.name: self._read()[: len(ARM_JOINTS)]})

    def arm_guard(self) -> ArmGuard:
        """This arm's guard: the kinematic model's limits (or the controller's) and the configured box."""
        c = self.config
        model = get_robot_config(c.kinematic_model) if c.kinematic_model else driver_arm_model(self.driver)
        step = c.max_step_rad
        if step is None:
            step = tuple(v * c.goal_time_s for v in model.velocity_limits)
        T = None if c.T_marker_base is None else np.asarray(c.T_marker_base, dtype=np.float64).reshape(4, 4)
        cfg = ArmGuardConfig(max_step_rad=step, workspace_min=c.workspace_min, workspace_max=c.workspace_max)
        return ArmGuard(model, cfg, T_marker_base=T, name=self.name)

    def _call(self, what: str, fn, *args):
        """A driver call; its failures (lost connection, controller error) name the arm and the call."""
        try:
            return fn(*args)
        except Exception as err:
            raise RobotConnectionError(f"{self} at {self.config.ip_address}: {what} failed: {err}") from err

    def _read(self) -> np.ndarray:
        if not self.is_connected:
            raise RuntimeError(f"{self} is not connected")
        return np.asarray(self._call("read joint positions", self.driver.get_all_positions), dtype=np.float64)

    def get_observation(self) -> dict[str, float]:
        q = self._read()
        return {f"{m}.pos": float(v) for m, v in zip(self._motors, q, strict=True)}

    def gripper_target(self, opening: float) -> float:
        """Carriage position (m) for an opening in [0 closed, 1 open]."""
        c = self.config
        return c.gripper_closed_m + float(np.clip(opening, 0.0, 1.0)) * (
            c.gripper_open_m - c.gripper_closed_m
        )

    def send_action(self, action: dict[str, float]) -> dict[str, float]:
        """Send joint targets after the guards; a refused target holds the last safe one (logged)."""
        missing = [k for k in self.action_features if k not in action]
        if missing:
            raise KeyError(f"{self}: action lacks {missing}")
        q_now = self._read()
        q = np.array([action[f"{j}.pos"] for j in ARM_JOINTS], dtype=np.float64)
        q_send, refusals = self.safe.step({self.name: q}, q_currents={self.name: q_now[: len(ARM_JOINTS)]})
        c = self.config
        gripper = float(np.clip(action["gripper.pos"], c.gripper_closed_m, c.gripper_open_m))
        goal = [*q_send[self.name].tolist(), gripper]
        sent = {f"{m}.pos": float(v) for m, v in zip(self._motors, goal, strict=True)}
        if c.dry_run:
            logger.info("%s dry run, not sent: %s", self, sent)
        else:
            self._call("set positions", self.driver.set_all_positions, goal, c.goal_time_s, c.blocking)
        self.sent.append(sent)
        self.last_refusals = refusals
        return sent

    def move_to(
        self, q_d: np.ndarray, gripper_m: float, duration_s: float = 2.0, settle_s: float = 2.0
    ) -> bool:
        """Go to ``q_d`` through steps the guards allow (bring-up, tests), linear in joint space, then
        wait up to ``settle_s`` for the joints to come within the controller's position tolerance.
        Returns whether they did."""
        q_now = self._read()
        n = len(ARM_JOINTS)
        steps = max(1, int(np.ceil(duration_s / self.config.goal_time_s)))
        for s in range(1, steps + 1):
            q = q_now[:n] + (np.asarray(q_d) - q_now[:n]) * s / steps
            g = q_now[-1] + (gripper_m - q_now[-1]) * s / steps
            self.send_action(
                {**{f"{j}.pos": float(v) for j, v in zip(ARM_JOINTS, q, strict=True)}, "gripper.pos": g}
            )
            if not self.config.blocking:
                time.sleep(self.config.goal_time_s)
        goal = np.array([*self.safe.last_safe[self.name], gripper_m])
        tolerance = np.array([j.position_tolerance for j in self.driver.get_joint_limits()])
        deadline = time.monotonic() + settle_s
        while np.any(np.abs(self._read() - goal) > tolerance):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def disconnect(self) -> None:
        if not self.is_connected:
            return
        driver, self.driver = self.driver, None
        try:
            ta = _driver()
            driver.set_all_modes(ta.Mode.idle)
        except Exception as err:  # the controller may be gone; cleanup still releases the sockets
            logger.warning("%s: could not set idle mode on disconnect: %s", self, err)
        finally:
            driver.cleanup()
