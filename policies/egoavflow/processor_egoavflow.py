"""Pre- and post-processors of the EgoAVFlow policy: LeRobot's standard steps with EgoAVFlow's statistics,
and the two steps that run the policy on the ``egoavflow_rig`` through ``lerobot-rollout``.

Mean-std normalisation of state, flow, camera pose and action, with two adjustments made to the
statistics (not to the steps, so ``lerobot-train`` / ``lerobot-eval`` can override the steps by key):

* the flow indicator channel gets mean 0 and std 1, i.e. it is never normalised;
* the flow's statistics are per channel (x, y, z shared by the N interchangeable query points, as
  LeRobot computes them; per-point ``(N, 4)`` statistics are pooled), and every std is floored at
  ``config.min_std``.

LeRobot's rollout hands a policy only the robot's camera images and its scalar ``*.pos`` features (as
``observation.state``), and maps the policy's output back onto the robot's ``*.pos`` actions. The
EgoAVFlow policy reads 3D flow, a gripper pose and a camera pose and plans 19-D poses, so two stateful
steps translate, active only when the rig's raw features are there (training and ``lerobot-eval``
batches pass through untouched):

* :class:`EgoAVFlowLivePerceptionStep` (first preprocessor step): the rig's joints, colour and depth
  into ``observation.flow`` / ``observation.state`` / ``observation.camera_pose`` with
  :class:`~lerobot_egoavflow.perception.live_perception.LivePerception` (its tracker lives across ticks
  and restarts on ``reset()``, i.e. at every episode start), plus the depth with both arms masked out
  on every ``integrate_every``-th tick as ``observation.images.depth``, which the policy fuses into its
  scene TSDF (``policy.reset()`` clears it with the episode);
* :class:`EgoAVFlowJointTargetsStep` (last postprocessor step): the 19-D plan step into both arms' joint
  targets by IK, warm-started from the joints measured this tick, each joint's step capped below the
  rig's guard (the guards themselves run in the rig).

A postprocessor sees only the action, so the perception step leaves what the IK needs (the measured
joints, the calibration) in a :class:`RigSession` both steps look up by ``robot_id``; the rig closes the
tick there after sending (:func:`finish_rig_tick`), which logs the tick's timing.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
    make_default_pre_post_processors,
)

from lerobot_egoavflow.features import ACTION, ACTION_DIM, CAMERA_POSE, DEPTH, FLOW, FLOW_INDICATOR, STATE
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.pose_vector import camera_pose9_to_transform, gripper_pose10_to_transform
from lerobot_egoavflow.geometry.se3 import invert_transform
from lerobot_egoavflow.robots.kinematics import IKConfig

from .configuration_egoavflow import EgoAVFlowConfig

logger = logging.getLogger(__name__)

NORMALISED_KEYS = (STATE, FLOW, CAMERA_POSE, ACTION)


def _as_array(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=np.float64)


def _pooled_flow_stats(mean: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel ``(4,)`` flow statistics (pooling per-point ``(N, 4)`` ones), indicator mean 0 std 1."""
    if mean.shape != std.shape or mean.shape[-1:] != (4,) or mean.ndim not in (1, 2):
        raise ValueError(
            f"stats of '{FLOW}' must have shape (4,) or (N, 4), got {mean.shape} and {std.shape}"
        )
    if mean.ndim == 2:  # equal counts per point: pool the first two moments
        second_moment = (std**2 + mean**2).mean(axis=0)
        mean = mean.mean(axis=0)
        std = np.sqrt(np.maximum(second_moment - mean**2, 0.0))
    mean, std = mean.copy(), std.copy()
    mean[FLOW_INDICATOR], std[FLOW_INDICATOR] = 0.0, 1.0
    return mean, std


def egoavflow_normalization_stats(
    dataset_stats: dict[str, dict[str, Any]] | None, min_std: float = 1e-2
) -> dict[str, dict[str, Any]] | None:
    """The dataset statistics as the EgoAVFlow policy normalises with them (see the module docstring).

    Returns a new dict; ``mean`` and ``std`` of the normalised keys become float32 arrays, other
    entries are passed through unchanged.
    """
    if dataset_stats is None:
        return None
    stats = {key: dict(value) for key, value in dataset_stats.items()}
    for key in NORMALISED_KEYS:
        if key not in stats or "mean" not in stats[key] or "std" not in stats[key]:
            continue
        mean, std = _as_array(stats[key]["mean"]), _as_array(stats[key]["std"])
        if key == FLOW:
            mean, std = _pooled_flow_stats(mean, std)
        stats[key]["mean"] = mean.astype(np.float32)
        stats[key]["std"] = np.maximum(std, min_std).astype(np.float32)
    return stats


def make_egoavflow_pre_post_processors(
    config: EgoAVFlowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Live perception -> rename -> add batch dim -> device -> normalise; unnormalise -> cpu -> joint
    targets (LeRobot's default steps between the two rig steps, which pass other inputs through).

    Args:
        config: the policy config (its features, normalisation mapping, device and ``min_std``).
        dataset_stats: the dataset's statistics, adjusted by :func:`egoavflow_normalization_stats`.
    """
    pre, post = make_default_pre_post_processors(
        config, egoavflow_normalization_stats(dataset_stats, config.min_std)
    )
    add_live_steps(pre, post, config)
    return pre, post


def make_egoavflow_live_steps(
    config: EgoAVFlowConfig, **settings: Any
) -> tuple[EgoAVFlowLivePerceptionStep, EgoAVFlowJointTargetsStep]:
    """The rig steps for a policy: its camera (scaled to the live image at run time) and replan period;
    ``settings`` set the shared fields (``robot_id``, ``gripper_open_m``, ``gripper_closed_m``) and the
    perception step's own (query points, calibration path, rerun path ...)."""
    shared = {k: settings.pop(k) for k in ("robot_id", "gripper_open_m", "gripper_closed_m") if k in settings}
    cam = config.reward_camera()
    perception = EgoAVFlowLivePerceptionStep(
        camera=[cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height],
        n_action_steps=config.n_action_steps,
        **shared,
        **settings,
    )
    return perception, EgoAVFlowJointTargetsStep(**shared)


# ---------------------------------------------------------------------------------------- the rig
# The egoavflow_rig's scalar features in its observation_features' order (the WidowX AI's six joints and
# gripper, then the Z1's six joints): lerobot-rollout packs them, in this order, into observation.state
# and expects the action back in it (tests/test_deploy.py checks them against the rig).
WIDOWX_JOINTS = tuple(f"joint_{i}" for i in range(6))
Z1_JOINTS = tuple(f"joint{i}" for i in range(1, 7))
RIG_JOINT_FEATURES = (
    *(f"widowx.{j}.pos" for j in WIDOWX_JOINTS),
    "widowx.gripper.pos",
    *(f"z1.{j}.pos" for j in Z1_JOINTS),
)
_WX, _GRIPPER, _Z1 = slice(0, 6), 6, slice(7, 13)
# The rig's IK per tick: the warm start from the joints measured this tick alone, 20 iterations. A plan
# step lies close to the measured joints, so a reachable goal converges from there in a few iterations.
# For an unreachable goal random restarts find a nearer best attempt, often on another branch far from
# the arm, which the step cap cuts short anyway; the warm start's stays on the arm's branch and the next
# tick solves again from where the arm got to (benchmarks/bench_deploy.py times both).
DEPLOY_IK = IKConfig(num_retries=0, rounds=0, max_iterations=20)
GRIPPER_COMMAND_INDEX = 9  # p_t's open (0) / closed (1) entry


def rig_calibration_path(robot_id: str | None, calibration_path: str | None = None) -> Path:
    """The rig's calibration file as ``EgoAVFlowRig`` reads it (LeRobot's calibration folder by default)."""
    if calibration_path:
        return Path(calibration_path)
    from lerobot.utils.constants import HF_LEROBOT_CALIBRATION, ROBOTS

    return HF_LEROBOT_CALIBRATION / ROBOTS / "egoavflow_rig" / f"{robot_id}.json"


@dataclass
class RigTick:
    """One control tick in flight, from the perception step to the command sent."""

    index: int  # ticks since the episode started
    start: float  # perf_counter() when perception started
    q_widowx: np.ndarray  # measured joints this tick (6,)
    q_z1: np.ndarray  # (6,)
    perception_s: float
    visible: float  # share of the query points seen this tick
    replan: bool  # the policy replans at this tick
    policy_s: float | None = None  # perception done -> IK start: normalise, the policy, unnormalise
    ik_s: float | None = None
    unreachable: tuple[str, ...] = ()  # arms whose IK returned its best attempt only


class RigSession:
    """What the two rig steps (and the rig) share for one robot id: calibration, kinematics, the tracker,
    the tick in flight and the per-tick timing log."""

    def __init__(self, key: str, step: EgoAVFlowLivePerceptionStep):
        from lerobot_egoavflow.perception.live_perception import LivePerception, LivePerceptionConfig
        from lerobot_egoavflow.robots import Z1_D435, RobotKinematics, get_robot_config
        from lerobot_egoavflow.robots.calibration import RigCalibration

        self.key = key
        self.widowx = RobotKinematics(get_robot_config(step.widowx_model), ik_config=DEPLOY_IK)
        self.z1 = RobotKinematics(Z1_D435, ik_config=DEPLOY_IK)
        path = rig_calibration_path(step.robot_id, step.calibration_path)
        link = Z1_D435.camera_link
        if path.is_file():
            calibration = RigCalibration.load(path)  # a bad file: one error naming it and the field
            self.T_marker_widowx_base = calibration.transform("T_marker_widowx_base")
            self.T_marker_z1_base = calibration.transform("T_marker_z1_base")
            # The hand-eye is calibrated on the flange (link06); LivePerception composes it on the camera
            # link of the model, so re-express it there.
            T_link06_link = (
                invert_transform(self.z1.forward(Z1_D435.home, link="link06")[0])
                @ (self.z1.forward(Z1_D435.home, link=link)[0])
            )
            self.T_link_cam = invert_transform(T_link06_link) @ calibration.transform("T_flange_cam")
        else:
            logger.warning("%s: no rig calibration at %s; the arms' default placements are used", key, path)
            self.T_marker_widowx_base = self.widowx.config.T_marker_base
            self.T_marker_z1_base = self.z1.config.T_marker_base
            self.T_link_cam = np.eye(4)
        for kinematics in (self.widowx, self.z1):  # the solver's first call is slow: make it here
            home = kinematics.config.home
            kinematics.inverse(kinematics.forward(home), home[None])
        self.step = step
        self._perception_cls, self._perception_cfg = LivePerception, LivePerceptionConfig()
        self.perception: LivePerception | None = None
        self.tick: RigTick | None = None
        self.timings: list[dict[str, float]] = []  # one entry per finished tick (bounded)
        self.recording = None
        self.reset()

    def reset(self) -> None:
        """A new episode: the tracker restarts from the query points on the next tick."""
        if self.perception is not None:
            self.perception.flow = None
        self.ticks = 0
        self.gripper_closed: float | None = None
        self.plan_visible: list[float] = []  # visibility of each tick executed from the current plan
        self.last_targets: dict[str, np.ndarray] = {}  # the joint targets sent last tick, per arm

    def live_perception(self, image_width: int):
        """The tracker for this image size (the configured intrinsics scaled to it)."""
        if self.perception is None or self.perception.camera.width != image_width:
            if self.step.camera is None:
                raise ValueError(
                    f"{EgoAVFlowLivePerceptionStep.__name__}: field camera is not set "
                    "([fx, fy, cx, cy, width, height] of the live camera)"
                )
            fx, fy, cx, cy, w, h = self.step.camera
            camera = PinholeCamera(fx, fy, cx, cy, int(w), int(h)).scaled(image_width / float(w))
            self.perception = self._perception_cls(
                camera,
                self.widowx,
                self.z1,
                self.T_marker_widowx_base,
                self.T_marker_z1_base,
                self.T_link_cam,
                self._perception_cfg,
            )
        return self.perception

    def record(self, path: str, **entities: Any) -> None:
        """Log this tick's entities to the rerun recording at ``path`` (opened on first use)."""
        import rerun as rr

        if self.recording is None:
            self.recording = rr.RecordingStream("egoavflow_deploy")
            self.recording.save(path)
            self.recording.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)  # marker frame
        self.recording.set_time("tick", sequence=len(self.timings) + (self.tick is not None))
        for name, value in entities.items():
            self.recording.log(name, value)


_SESSIONS: dict[str, RigSession] = {}
# Each rig's guard caps per arm (rad per command), registered by the rig when it connects.
_RIG_STEP_CAPS: dict[str, dict[str, np.ndarray]] = {}


def register_rig_step_caps(robot_id: str | None, caps: dict[str, np.ndarray]) -> None:
    """The rig's per-arm joint step caps (its guards'), which the joint targets then stay under."""
    _RIG_STEP_CAPS[_session_key(robot_id)] = {k: np.asarray(v, dtype=np.float64) for k, v in caps.items()}


def _session_key(robot_id: str | None) -> str:
    return str(robot_id)


def rig_session(robot_id: str | None) -> RigSession | None:
    """The session of the rig steps for ``robot_id`` (None until the first live tick)."""
    return _SESSIONS.get(_session_key(robot_id))


def finish_rig_tick(
    robot_id: str | None, observe_s: float, send_s: float, refusals: tuple[str, ...] = ()
) -> dict[str, float] | None:
    """Close the tick in flight after the rig sent its command: log its timing (a warning when it
    overran ``slow_tick_s``) and return it; None when no live tick is in flight (no policy steps)."""
    session = rig_session(robot_id)
    if session is None or session.tick is None or session.tick.ik_s is None:
        return None
    tick, session.tick = session.tick, None
    timing = {
        "tick": float(tick.index),
        "observe_s": observe_s,
        "perception_s": tick.perception_s,
        "policy_s": tick.policy_s,
        "ik_s": tick.ik_s,
        "send_s": send_s,
        "visible": tick.visible,
        "replan": float(tick.replan),
    }
    timing["total_s"] = observe_s + (time.perf_counter() - tick.start)
    if len(session.timings) < 100_000:
        session.timings.append(timing)
    ms = {k: 1000.0 * v for k, v in timing.items() if k.endswith("_s")}
    line = (
        f"{session.key} tick {tick.index}{' (replan)' if tick.replan else ''}: "
        f"observe {ms['observe_s']:.0f} ms, "
        f"perception {ms['perception_s']:.0f} ms, policy {ms['policy_s']:.0f} ms, IK {ms['ik_s']:.0f} ms, "
        f"send {ms['send_s']:.0f} ms, total {ms['total_s']:.0f} ms; visible {tick.visible:.2f}"
    )
    if tick.unreachable:
        line += f"; IK best attempt only for {', '.join(tick.unreachable)}"
    if refusals:
        line += f"; refused: {'; '.join(refusals)}"
    logger.info(line)
    if timing["total_s"] > session.step.slow_tick_s:
        logger.warning(
            "%s tick %d took %.0f ms, over the %.0f ms control period",
            session.key,
            tick.index,
            ms["total_s"],
            1000.0 * session.step.slow_tick_s,
        )
    if session.step.rerun_path:
        import rerun as rr

        session.record(
            session.step.rerun_path, **{f"timing/{k[:-2]}_ms": rr.Scalars(v) for k, v in ms.items()}
        )
    return timing


def _numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        x = x.to(torch.float64) if x.dtype != torch.uint8 else x
        return x.numpy()
    return np.asarray(x)


def _image_hwc(x: Any) -> np.ndarray:
    """One image ``(H, W, C)`` from LeRobot's ``(1, C, H, W)`` / ``(C, H, W)`` inference layout."""
    a = _numpy(x)
    if a.ndim == 4:
        a = a[0]
    return np.moveaxis(a, 0, -1) if a.ndim == 3 and a.shape[0] in (1, 3) else a


@ProcessorStepRegistry.register("egoavflow_live_perception")
@dataclass
class EgoAVFlowLivePerceptionStep(ProcessorStep):
    """The rig's joints, colour and depth -> the policy's flow, state and camera pose (module docstring)."""

    # The rig's `--robot.id`: names its calibration file and the session shared with the IK step.
    robot_id: str | None = None
    # The rig's calibration file; None: LeRobot's calibration folder/robots/egoavflow_rig/<robot_id>.json.
    calibration_path: str | None = None
    # The rig's camera feature: colour `observation.images.<key>`, depth `<key>.depth` (uint16 mm).
    camera_key: str = "d435"
    # Live camera intrinsics [fx, fy, cx, cy, width, height], scaled to the live image's width.
    camera: list[float] | None = None
    # The query points' pixels [[u, v], ...] in each episode's first frame (N = the policy's N) ...
    query_points: list[list[float]] | None = None
    # ... or a JSON file of them (`[[u, v], ...]` or `{"points": ...}`) ...
    query_points_path: str | None = None
    # ... and, when set, the pixels are in this reference image and found in the first frame by ORB.
    reference_image_path: str | None = None
    # WidowX kinematic model (a `lerobot_egoavflow.robots` name).
    widowx_model: str = "widowx_ai"
    # Gripper carriage positions (m) that mean open and closed (the rig's widowx gripper_open_m / _closed_m).
    gripper_open_m: float = 0.04
    gripper_closed_m: float = 0.0
    # The closed gripper holds an object (the tracker moves the points near it with it) only while its
    # jaws read at least 5 mm short of gripper_closed_m (live_perception.gripper_holds): a grasp that
    # missed closes them fully. False: a closed gripper always counts as holding, for a simulator whose
    # gripper has no object to stop on (trossen_arm_sim).
    holding_from_jaws: bool = True
    # Hand the depth, both arms masked out, to the policy's scene TSDF every k-th tick (and at the
    # first); 0: never.
    integrate_every: int = 4
    # Ticks between replans (the policy's n_action_steps), for the per-replan log.
    n_action_steps: int = 12
    # A tick (observation read to command sent) longer than this is logged as a warning, s.
    slow_tick_s: float = 0.25
    # Write a rerun recording (.rrd) of the live run to this file; None: no recording.
    rerun_path: str | None = None

    def __post_init__(self) -> None:
        self._policy: Any | None = None

    def attach_policy(self, policy: Any) -> None:
        """Let the per-replan log read the policy's plan (``policy.last_plan.reward``)."""
        self._policy = policy

    def get_config(self) -> dict[str, Any]:
        return asdict(self)

    def reset(self) -> None:
        """A new episode. With a rig connected in this process (it registered its guard caps), the
        session is built here, before the control loop, so its set-up does not delay the first tick."""
        session = rig_session(self.robot_id)
        if session is None and _session_key(self.robot_id) in _RIG_STEP_CAPS:
            session = self._session()
        if session is not None:
            session.reset()

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features

    def _session(self) -> RigSession:
        key = _session_key(self.robot_id)
        session = _SESSIONS.get(key)
        if session is None or session.step is not self:
            session = _SESSIONS[key] = RigSession(key, self)
        return session

    def _query_pixels(self, rgb: np.ndarray) -> np.ndarray:
        from lerobot_egoavflow.perception.query_points import load_query_pixels, transfer_query_pixels

        where = f"{type(self).__name__}"
        if self.query_points is not None:
            uv = np.asarray(self.query_points, dtype=np.float64)
            if uv.ndim != 2 or uv.shape[1] != 2 or len(uv) == 0:
                raise ValueError(
                    f"{where}: field query_points must be [[u, v], ...], got {self.query_points}"
                )
        elif self.query_points_path:
            uv = load_query_pixels(self.query_points_path)
        else:
            raise ValueError(
                f"{where}: no query points (set query_points or query_points_path, e.g. with "
                "`egoavflow-deploy-config CHECKPOINT --query-points 'u,v;u,v;...'`)"
            )
        if self.reference_image_path:
            import cv2

            reference = cv2.imread(self.reference_image_path, cv2.IMREAD_COLOR)
            if reference is None:
                raise ValueError(f"{self.reference_image_path}: cannot read the reference image")
            uv = transfer_query_pixels(cv2.cvtColor(reference, cv2.COLOR_BGR2RGB), uv, rgb)
        return uv

    def __call__(self, transition: dict) -> dict:
        obs = transition.get(TransitionKey.OBSERVATION)
        rgb_key = f"observation.images.{self.camera_key}"
        depth_key = f"{rgb_key}.depth"
        if not isinstance(obs, dict) or FLOW in obs or rgb_key not in obs or depth_key not in obs:
            return transition  # not the rig's raw observation (training, lerobot-eval): unchanged
        start = time.perf_counter()
        session = self._session()
        joints = _numpy(obs.get(STATE, np.empty(0))).reshape(-1)
        if joints.shape != (len(RIG_JOINT_FEATURES),):
            raise ValueError(
                f"{type(self).__name__}: '{STATE}' has {joints.size} values, expected the egoavflow_rig's "
                f"{len(RIG_JOINT_FEATURES)} joint positions {list(RIG_JOINT_FEATURES)} (one robot, batch 1)"
            )
        q_wx, q_z1, gripper_m = joints[_WX], joints[_Z1], float(joints[_GRIPPER])
        rgb = _image_hwc(obs[rgb_key])
        rgb = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8) if rgb.dtype != np.uint8 else rgb
        depth_m = _image_hwc(obs[depth_key]).astype(np.float64)[..., 0] / 1000.0  # RealSense z16: mm
        perception = session.live_perception(rgb.shape[1])
        if perception.flow is None:
            perception.start(self._query_pixels(rgb), rgb, depth_m, q_z1)
        if session.gripper_closed is None:  # the episode's first tick: the gripper as it is
            session.gripper_closed = float(gripper_m < 0.5 * (self.gripper_open_m + self.gripper_closed_m))
        from lerobot_egoavflow.perception.live_perception import gripper_holds

        holding = None
        if self.holding_from_jaws:
            holding = gripper_holds(session.gripper_closed, gripper_m, self.gripper_closed_m)
        out = perception.step(rgb, depth_m, q_z1, q_wx, session.gripper_closed, holding, gripper_m)
        new_obs = {k: v for k, v in obs.items() if k not in (rgb_key, depth_key)}
        for key in (STATE, FLOW, CAMERA_POSE):
            new_obs[key] = torch.as_tensor(out[key])[None]
        T_marker_cam = perception.T_marker_cam(q_z1)
        # Fused at the episode's first tick, then halfway between replans (spreading the two costs).
        k = self.integrate_every
        if k > 0 and (session.ticks == 0 or session.ticks % k == k // 2):
            from lerobot_egoavflow.perception.live_scene import LiveSceneConfig, dilate_mask

            # The tracker's mask of this tick (the jaws posed as measured), grown to the scene mesh's margin.
            mask, grown_px = perception.last_arms_mask, perception.config.mask_dilate_px
            if mask is None:
                mask = perception.arms_mask(perception.camera, T_marker_cam, depth_m, q_wx, q_z1, gripper_m)
                grown_px = 0
            mask = dilate_mask(mask, LiveSceneConfig().mask_dilate_px - grown_px)
            new_obs[DEPTH] = torch.as_tensor(np.where(mask, 0.0, depth_m), dtype=torch.float32)[None, None]
        seen = out[FLOW][:, FLOW_INDICATOR] > 0.5
        session.tick = RigTick(
            index=session.ticks,
            start=start,
            q_widowx=q_wx,
            q_z1=q_z1,
            perception_s=time.perf_counter() - start,
            visible=float(seen.mean()),
            replan=session.ticks % max(self.n_action_steps, 1) == 0,
        )
        session.ticks += 1
        if self.rerun_path:
            import rerun as rr

            colours = np.where(seen[:, None], [40, 200, 40], [220, 40, 40]).astype(np.uint8)
            session.record(
                self.rerun_path,
                **{
                    "world/camera": rr.Transform3D(
                        translation=T_marker_cam[:3, 3], mat3x3=T_marker_cam[:3, :3]
                    ),
                    "world/camera/image": rr.Pinhole(
                        focal_length=[perception.camera.fx, perception.camera.fy],
                        principal_point=[perception.camera.cx, perception.camera.cy],
                        width=perception.camera.width,
                        height=perception.camera.height,
                        camera_xyz=rr.ViewCoordinates.RDF,
                    ),
                    "world/camera/image/rgb": rr.Image(rgb),
                    "world/flow": rr.Points3D(out[FLOW][:, :3], colors=colours, radii=0.005),
                    "visibility/realised": rr.Scalars(float(seen.mean())),
                },
            )
        return {**transition, TransitionKey.OBSERVATION: new_obs}


@ProcessorStepRegistry.register("egoavflow_joint_targets")
@dataclass
class EgoAVFlowJointTargetsStep(ProcessorStep):
    """The 19-D plan step -> the rig's 13 joint targets, by IK warm-started from the measured joints."""

    # The rig's `--robot.id` (the session of the perception step).
    robot_id: str | None = None
    # Gripper carriage positions (m) commanded for open and closed (the rig's widowx settings).
    gripper_open_m: float = 0.04
    gripper_closed_m: float = 0.0
    # Each joint moves at most this share of the rig guard's step cap (registered by the rig; else the
    # velocity limit x control_period_s) from the measured joints; the guard refuses the full cap.
    max_step_fraction: float = 0.8
    # The control period, s (the paper's 4 Hz), for the cap without a registered rig.
    control_period_s: float = 0.25

    def get_config(self) -> dict[str, Any]:
        return asdict(self)

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features

    def joint_targets(self, session: RigSession, action19: np.ndarray, tick: RigTick) -> np.ndarray:
        """``(13,)`` targets in :data:`RIG_JOINT_FEATURES` order for one 19-D action (metres, marker)."""
        T_marker_gripper, command = gripper_pose10_to_transform(action19[:10])
        T_tool_gripper = session.widowx.config.T_tool_gripper
        goals = {
            "widowx": (
                session.widowx,
                invert_transform(session.T_marker_widowx_base)
                @ T_marker_gripper
                @ invert_transform(T_tool_gripper),
                tick.q_widowx,
            ),
            "z1": (
                session.z1,
                invert_transform(session.T_marker_z1_base)
                @ camera_pose9_to_transform(action19[10:19])
                @ invert_transform(session.T_link_cam),
                tick.q_z1,
            ),
        }
        q_out, unreachable = {}, []
        for arm, (kinematics, T_base_link, q_now) in goals.items():
            result = kinematics.inverse(T_base_link[None], q_now[None])
            if not result.converged[0]:
                unreachable.append(arm)  # the reachable pose nearest to the plan, as the sim env does
            cap = _RIG_STEP_CAPS.get(session.key, {}).get(arm)
            if cap is None:
                cap = self.control_period_s * np.asarray(kinematics.config.velocity_limits)
            cap = self.max_step_fraction * cap
            # The guard measures the step from the joints at send time, somewhere between this tick's
            # measurement and the last target the arm is still moving to: stay within the cap of both.
            lo, hi = q_now - cap, q_now + cap
            previous = session.last_targets.get(arm)
            if previous is not None and np.all(np.abs(previous - q_now) <= 2 * cap):
                lo, hi = np.maximum(lo, previous - cap), np.minimum(hi, previous + cap)
            # Last, the joint limits, 1e-4 rad inside: LeRobot's rollout hands the action on as float32,
            # and the guard's limits may be written to fewer digits than the model's (1.5708 for pi/2).
            limits = kinematics.config
            q_out[arm] = np.clip(np.clip(result.q[0], lo, hi), limits.lower + 1e-4, limits.upper - 1e-4)
        session.last_targets = {arm: q.copy() for arm, q in q_out.items()}
        tick.unreachable = tuple(unreachable)
        closed = float(np.asarray(command).reshape(-1)[0] >= 0.5)
        session.gripper_closed = closed
        gripper = self.gripper_closed_m if closed else self.gripper_open_m
        return np.concatenate([q_out["widowx"], [gripper], q_out["z1"]])

    def __call__(self, transition: dict) -> dict:
        action = transition.get(TransitionKey.ACTION)
        session = rig_session(self.robot_id)
        tick = None if session is None else session.tick
        if tick is None or tick.ik_s is not None or not isinstance(action, torch.Tensor):
            return transition  # no live rig tick in flight (training, lerobot-eval): unchanged
        if action.shape[-1] != ACTION_DIM or action.reshape(-1, ACTION_DIM).shape[0] != 1:
            raise ValueError(
                f"{type(self).__name__}: expected one {ACTION_DIM}-D action, got shape {tuple(action.shape)}"
            )
        start = time.perf_counter()
        tick.policy_s = start - (tick.start + tick.perception_s)
        action19 = action.detach().to(torch.float64).cpu().numpy().reshape(ACTION_DIM)
        targets = self.joint_targets(session, action19, tick)
        tick.ik_s = time.perf_counter() - start
        replanner = getattr(session.step._policy, "replanner", None)
        if replanner is not None and replanner.last is not None:  # background replanning: its swaps
            tick.replan = replanner.last["swapped_tick"] == tick.index
        if tick.replan:
            self._log_replan(session, tick)
        session.plan_visible.append(tick.visible)
        if session.step.rerun_path:
            import rerun as rr

            session.record(
                session.step.rerun_path,
                **{"world/plan": rr.Points3D(np.stack([action19[:3], action19[10:13]]), radii=0.01)},
            )
        return {**transition, TransitionKey.ACTION: torch.as_tensor(targets, dtype=torch.float32)[None]}

    @staticmethod
    def _log_replan(session: RigSession, tick: RigTick) -> None:
        reward = None
        policy = session.step._policy
        replanner = getattr(policy, "replanner", None)
        # The plan executed from this tick: the one swapped in (background replanning), else the last made.
        plan = replanner.plan if replanner is not None else getattr(policy, "last_plan", None)
        if plan is not None and plan.reward is not None:
            reward = float(plan.reward.reshape(-1)[0])
        realised = float(np.mean(session.plan_visible)) if session.plan_visible else float("nan")
        background = ""
        if replanner is not None and replanner.last is not None and tick.index > 0:
            last = replanner.last
            late = f"{last['late_ticks']:.0f} tick(s) late" if last["late_ticks"] else "on time"
            background = (
                f"; computed in {last['seconds']:.2f} s in the background from tick "
                f"{last['started_tick']:.0f}, {late}"
            )
        logger.info(
            "%s replan at tick %d: plan visibility reward %s; realised visibility of the previous plan %s "
            "(%d ticks); now %.2f%s",
            session.key,
            tick.index,
            "n/a (attach the policy: egoavflow-deploy)" if reward is None else f"{reward:.3f}",
            "n/a" if not session.plan_visible else f"{realised:.2f}",
            len(session.plan_visible),
            tick.visible,
            background,
        )
        if session.step.rerun_path and reward is not None:
            import rerun as rr

            session.record(session.step.rerun_path, **{"visibility/plan_reward": rr.Scalars(reward)})
        session.plan_visible = []


def add_live_steps(
    preprocessor: PolicyProcessorPipeline,
    postprocessor: PolicyProcessorPipeline,
    config: EgoAVFlowConfig,
    **settings: Any,
) -> None:
    """Put the rig steps into a policy's pipelines (first / last), replacing ones already there."""
    perception, targets = make_egoavflow_live_steps(config, **settings)
    preprocessor.steps = [perception, *(s for s in preprocessor.steps if not isinstance(s, type(perception)))]
    postprocessor.steps = [*(s for s in postprocessor.steps if not isinstance(s, type(targets))), targets]
