"""Robot descriptions shared by the simulation, the sampler and the hardware drivers.

One frozen ``RobotConfig`` per arm: which URDF (or a vendor's MJCF read from its installed package),
which links matter (base, tool, camera), the
actuated joints with their limits, the control rate and where the arm stands in the marker frame.
Joint numbers repeat the URDF's on purpose: drivers and samplers read them without parsing XML, and
``RobotKinematics`` checks that both agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lerobot_egoavflow.configs import config_path
from lerobot_egoavflow.geometry import make_transform


@dataclass(frozen=True)
class RobotConfig:
    # Registry key and the `robot_type` written into datasets, e.g. "wx250s".
    name: str
    # URDF file name under `configs/robots/` (located with `lerobot_egoavflow.configs.config_path`);
    # empty when the arm is described by a vendor's MJCF (`mjcf`).
    urdf: str
    # Root link of the URDF; every pose this package returns for the arm is in this frame.
    base_link: str
    # Link whose pose IK targets: the WidowX tool point, the Z1's camera optical frame.
    tool_link: str
    # Actuated arm joints, in the order of every `q` array (the URDF's chain order).
    joint_names: tuple[str, ...]
    # Lower and upper joint limits, radians, same order as `joint_names`.
    joint_lower: tuple[float, ...]
    joint_upper: tuple[float, ...]
    # Joint speed limits, rad/s (URDF `velocity`); the sampler and drivers bound steps with them.
    velocity_limits: tuple[float, ...]
    # Rest configuration the arm starts from and IK falls back to when it has no warm start, radians.
    home_qpos: tuple[float, ...]
    # Policy / control rate, Hz (the paper's 4 Hz: one predicted step every 0.25 s).
    control_hz: float = 4.0
    # Prismatic finger joints (WidowX: two jaws, each its distance from the centre line); empty if none.
    gripper_joint_names: tuple[str, ...] = ()
    # Per-jaw finger joint position (closed, open), metres; None for an arm without a gripper.
    gripper_range: tuple[float, float] | None = None
    # Camera optical frame link (x right, y down, z forward) for a camera arm; None otherwise.
    camera_link: str | None = None
    # Default placement of the base in the marker frame: translation (m) and URDF-style
    # roll-pitch-yaw (rad, fixed axes x-y-z). Calibration replaces it on real hardware.
    base_xyz_in_marker: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_rpy_in_marker: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # Interface the real arm speaks, for the hardware drivers: "dynamixel" (LeRobot's Dynamixel motor
    # bus, Interbotix servos), "trossen_arm" (Trossen's driver, Ethernet) or "unitree_z1_sdk"
    # (Unitree's `unitree_arm_interface` over UDP).
    driver: str = ""
    # Vendor's nominal reach (m) and payload (kg): sanity bounds for samplers and task design.
    reach_m: float = 0.0
    payload_kg: float = 0.0
    # Vendor's MJCF as (installed Python package, file inside it), used instead of `urdf`: the
    # kinematics read a URDF generated from it (`robots.mjcf_urdf`), the simulation loads it as is.
    mjcf: tuple[str, str] | None = None
    # The vendor driver's model name of the arm (e.g. `trossen_arm.Model.wxai_v0`); empty if none.
    vendor_model: str = ""
    # How far the gripper-equivalent frame of the dataset (the converted hand frame: between the thumb's
    # and index finger's knuckles) sits behind the tool point along the tool's x, metres: where the
    # knuckles are when the fingertips hold an object at the tool point (`T_tool_gripper`). Left out
    # of the repr: it moves no link, so the geometry caches keyed on the repr stay valid.
    gripper_frame_offset_m: float = field(default=0.0, repr=False)
    # Where the numbers come from.
    notes: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        dof = len(self.joint_names)
        for name in ("joint_lower", "joint_upper", "velocity_limits", "home_qpos"):
            if len(getattr(self, name)) != dof:
                raise ValueError(
                    f"RobotConfig {self.name!r}: field {name} has {len(getattr(self, name))} values, "
                    f"joint_names has {dof}"
                )
        lower, upper, home = self.lower, self.upper, np.asarray(self.home_qpos)
        if np.any(lower >= upper):
            raise ValueError(f"RobotConfig {self.name!r}: joint_lower must be below joint_upper")
        if np.any(home < lower) or np.any(home > upper):
            raise ValueError(f"RobotConfig {self.name!r}: home_qpos {self.home_qpos} is outside the limits")
        if np.any(np.asarray(self.velocity_limits) <= 0):
            raise ValueError(f"RobotConfig {self.name!r}: velocity_limits must be positive")
        if self.gripper_range is not None and not self.gripper_range[0] < self.gripper_range[1]:
            raise ValueError(
                f"RobotConfig {self.name!r}: gripper_range must be (closed, open) with closed < open"
            )
        if self.control_hz <= 0:
            raise ValueError(f"RobotConfig {self.name!r}: control_hz must be positive")
        if bool(self.urdf) == (self.mjcf is not None):
            raise ValueError(f"RobotConfig {self.name!r}: give exactly one of urdf and mjcf")

    @property
    def dof(self) -> int:
        """Number of actuated arm joints (fingers excluded)."""
        return len(self.joint_names)

    @property
    def lower(self) -> np.ndarray:
        return np.asarray(self.joint_lower, dtype=np.float64)

    @property
    def upper(self) -> np.ndarray:
        return np.asarray(self.joint_upper, dtype=np.float64)

    @property
    def home(self) -> np.ndarray:
        return np.asarray(self.home_qpos, dtype=np.float64)

    @property
    def urdf_path(self) -> Path:
        """Absolute path of the shipped URDF (for an MJCF arm: of the MJCF, which the URDF is made from)."""
        if self.mjcf is not None:
            return self.mjcf_path
        return config_path(f"robots/{self.urdf}")

    @property
    def mjcf_path(self) -> Path:
        """Absolute path of the vendor's MJCF inside its installed package."""
        if self.mjcf is None:
            raise ValueError(f"robot {self.name!r} is described by a URDF, not an MJCF")
        package, relative = self.mjcf
        try:
            path = Path(str(files(package).joinpath(relative)))
        except ModuleNotFoundError:
            raise ModuleNotFoundError(
                f"robot {self.name!r}: its model files come from the Python package {package!r}, which is "
                f"not installed (pip install {package})"
            ) from None
        if not path.is_file():
            raise FileNotFoundError(f"robot {self.name!r}: {path} is missing from the package {package!r}")
        return path

    def urdf_xml(self) -> str:
        """The URDF text the kinematics parse: the shipped file, or the one generated from the MJCF."""
        if self.mjcf is None:
            return self.urdf_path.read_text()
        from lerobot_egoavflow.robots.mjcf_urdf import urdf_from_mjcf

        limits = dict(zip(self.joint_names, self.velocity_limits, strict=True))
        # The MJCF has no speed limits; finger joints get the arm's slowest (they are never rate-limited).
        limits.update({name: min(self.velocity_limits) for name in self.gripper_joint_names})
        return urdf_from_mjcf(self.mjcf_path, limits)

    def model_files(self) -> list[Path]:
        """Every file the arm's geometry is read from (cache keys): the URDF, or the MJCF and its meshes."""
        if self.mjcf is None:
            return [self.urdf_path]
        mjcf = self.mjcf_path
        return [mjcf, *sorted(p for p in mjcf.parent.iterdir() if p.suffix.lower() == ".stl")]

    @property
    def T_tool_gripper(self) -> np.ndarray:
        """Gripper-equivalent pose in the tool frame, 4x4 (``T_marker_tool = T_marker_gripper @ inv(it)``)."""
        return tool_gripper_transform(self.gripper_frame_offset_m)

    @property
    def T_marker_base(self) -> np.ndarray:
        """Default pose of the base in the marker frame, 4x4."""
        R = Rotation.from_euler("xyz", self.base_rpy_in_marker).as_matrix()
        return make_transform(R, np.asarray(self.base_xyz_in_marker))

    def max_joint_step(self) -> np.ndarray:
        """Largest joint change (rad) the velocity limits allow within one control period."""
        return np.asarray(self.velocity_limits) / self.control_hz

    def finger_position(self, gripper_command: np.ndarray | float) -> np.ndarray:
        """Map the pose vector's gripper command (1 closed, 0 open) to the per-jaw finger position (m)."""
        if self.gripper_range is None:
            raise ValueError(f"robot {self.name!r} has no gripper")
        closed, opened = self.gripper_range
        cmd = np.clip(np.asarray(gripper_command, dtype=np.float64), 0.0, 1.0)
        return opened - cmd * (opened - closed)


def tool_gripper_transform(gripper_frame_offset_m: float) -> np.ndarray:
    """``T_tool_gripper`` of a gripper-equivalent frame ``gripper_frame_offset_m`` behind the tool point
    along the tool's x (0: the gripper pose is the tool pose), 4x4."""
    return make_transform(np.eye(3), np.array([-float(gripper_frame_offset_m), 0.0, 0.0]))


_PI_EPS = math.pi - 1e-5

# WidowX 250 6DOF (Interbotix wx250s), the manipulation arm. Base on the near side of the board,
# facing the board (base +x along marker +y); base z is up, i.e. along marker -z (the board's z
# points into the table, see docs/frames.md).
WIDOWX_250S = RobotConfig(
    name="wx250s",
    urdf="wx250s.urdf",
    base_link="base_link",
    tool_link="ee_gripper_link",
    joint_names=("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"),
    joint_lower=(-_PI_EPS, -1.88496, -2.14675, -_PI_EPS, -1.74533, -_PI_EPS),
    joint_upper=(_PI_EPS, 1.98968, 1.60570, _PI_EPS, 2.14675, _PI_EPS),
    velocity_limits=(math.pi,) * 6,
    # Gripper ahead of the base, ~0.3 m out and ~0.2 m up, fingers tilted down towards the table.
    home_qpos=(0.0, -0.6, 0.6, 0.0, 0.8, 0.0),
    gripper_joint_names=("left_finger", "right_finger"),
    gripper_range=(0.015, 0.037),
    base_xyz_in_marker=(0.078, -0.20, 0.0),
    base_rpy_in_marker=(math.pi, 0.0, math.pi / 2),
    driver="dynamixel",
    gripper_frame_offset_m=0.04,
    reach_m=0.65,
    payload_kg=0.25,
    notes="Interbotix WidowX 250 6DOF; joint table from the vendor's public description.",
)

# Unitree Z1 carrying a RealSense D435 on a flange bracket, the camera arm. It stands where the
# demonstrating person stood, behind the WidowX and above the table top (on a riser), facing
# the board (base +x along marker +y), base z up (marker -z): from there the head-camera
# poses of the human demonstrations are within its reach (docs/robots.md), so pi_v's viewpoints are
# executable. The simulation's tasks may move it sideways (``Task.T_marker_z1_base``).
Z1_D435 = RobotConfig(
    name="z1_d435",
    urdf="z1_d435.urdf",
    base_link="link00",
    tool_link="camera_color_optical_frame",
    joint_names=("joint1", "joint2", "joint3", "joint4", "joint5", "joint6"),
    joint_lower=(-2.61799, 0.0, -2.87979, -1.51844, -1.3439, -2.79253),
    joint_upper=(2.61799, 2.96706, 0.0, 1.51844, 1.3439, 2.79253),
    velocity_limits=(3.14,) * 6,
    home_qpos=(0.0, 0.785, -0.261, -0.523, 0.0, 0.0),
    camera_link="camera_color_optical_frame",
    base_xyz_in_marker=(0.078, -0.70, -0.25),
    base_rpy_in_marker=(math.pi, 0.0, math.pi / 2),
    driver="unitree_z1_sdk",
    reach_m=0.74,
    payload_kg=3.0,
    notes="Unitree Z1 with a RealSense D435 at link06 + (0.15, 0, 0.05); optical frame 0.025 m ahead.",
)

# Trossen WidowX AI (`wxai_v0`, follower with the standard gripper), the paper's manipulation arm and
# the default of the simulation. Kinematics and meshes are Trossen's published MJCF and STL files
# from the installed `trossen_arm_sim` package (Apache-2.0, see configs/robots/README.md). Joint
# zero is the folded rest pose (upper arm pointing back along -x), so joint_1 and joint_2 count up
# from 0. The tool link is the MJCF's `ee_site`, on the gripper's centre line where the fingertips
# meet: the gripper-equivalent pose of the paper. Each carriage slides 0 (closed, jaws touching) to
# 0.044 m (open, 88 mm jaw); the driver's single gripper joint is the left carriage.
WIDOWX_AI = RobotConfig(
    name="widowx_ai",
    urdf="",
    mjcf=("trossen_arm_sim", "assets/wxai_follower.xml"),
    base_link="base_link",
    tool_link="ee_site",
    joint_names=("joint_0", "joint_1", "joint_2", "joint_3", "joint_4", "joint_5"),
    joint_lower=(-3.05433, 0.0, 0.0, -1.5708, -1.5708, -3.14159),
    joint_upper=(3.05433, 3.14159, 2.35619, 1.5708, 1.5708, 3.14159),
    # The controller's joint limit table (`trossen_arm` reads it from the arm): 3.14 rad/s.
    velocity_limits=(3.14,) * 6,
    # The same tool pose as the WidowX 250's home: ~0.3 m ahead, ~0.2 m up, fingers tilted down.
    home_qpos=(0.0, 0.8923, 1.0752, -0.9829, 0.0, 0.0),
    gripper_joint_names=("left_carriage_joint", "right_carriage_joint"),
    gripper_range=(0.0, 0.044),
    base_xyz_in_marker=(0.078, -0.20, 0.0),
    base_rpy_in_marker=(math.pi, 0.0, math.pi / 2),
    driver="trossen_arm",
    vendor_model="wxai_v0",
    gripper_frame_offset_m=0.04,
    # Reach: summed link offsets of the MJCF from the shoulder to the tool link.
    reach_m=0.77,
    payload_kg=1.5,
    notes="Trossen WidowX AI (wxai_v0 follower); MJCF and STL meshes of trossen_arm_sim 0.2.x.",
)

ROBOT_CONFIGS: dict[str, RobotConfig] = {cfg.name: cfg for cfg in (WIDOWX_AI, WIDOWX_250S, Z1_D435)}

# The manipulation arm the simulation, the demos and the benchmark use unless told otherwise.
DEFAULT_MANIPULATION_ARM = WIDOWX_AI.name
# The arms that may take the manipulation arm's place.
MANIPULATION_ARMS = (WIDOWX_AI.name, WIDOWX_250S.name)


def get_robot_config(name: str) -> RobotConfig:
    """The shipped config of robot ``name`` ("widowx_ai", "wx250s" or "z1_d435")."""
    try:
        return ROBOT_CONFIGS[name]
    except KeyError:
        raise KeyError(f"unknown robot {name!r}; known robots: {sorted(ROBOT_CONFIGS)}") from None
