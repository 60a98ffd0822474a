"""``egoavflow-deploy-config``: set the rig steps' settings in a checkpoint's processor files.

``lerobot-rollout`` loads a policy's processors from the checkpoint and overrides only LeRobot's own
device and rename steps from its command line, so the rig's settings (its id, the query points, the
live camera, a rerun file) are written into ``policy_preprocessor.json`` / ``policy_postprocessor.json``
once before deploying. A checkpoint saved without the rig steps gets them (first / last step).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from lerobot.configs import PreTrainedConfig

from lerobot_egoavflow.perception.query_points import load_query_pixels, parse_query_pixels
from lerobot_egoavflow.policies.egoavflow.processor_egoavflow import (
    EgoAVFlowJointTargetsStep,
    EgoAVFlowLivePerceptionStep,
    make_egoavflow_live_steps,
)

CONFIG = "config.json"
PREPROCESSOR = "policy_preprocessor.json"
POSTPROCESSOR = "policy_postprocessor.json"
PERCEPTION_FIELDS = {f.name for f in dataclasses.fields(EgoAVFlowLivePerceptionStep)}
TARGET_FIELDS = {f.name for f in dataclasses.fields(EgoAVFlowJointTargetsStep)}


def _step_entry(pipeline: dict, registry_name: str) -> dict | None:
    return next((s for s in pipeline.get("steps", []) if s.get("registry_name") == registry_name), None)


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read the processor config ({e})") from e


def _write(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)


def configure_checkpoint(checkpoint: str | Path, **settings: Any) -> dict[str, Any]:
    """Set rig-step fields (``EgoAVFlowLivePerceptionStep`` / ``EgoAVFlowJointTargetsStep``) in a
    checkpoint, adding the steps where missing; returns the perception step's resulting config."""
    ckpt = Path(checkpoint)
    unknown = sorted(set(settings) - PERCEPTION_FIELDS - TARGET_FIELDS)
    if unknown:
        raise ValueError(
            f"{ckpt}: unknown setting(s) {unknown}; "
            f"the rig steps have {sorted(PERCEPTION_FIELDS | TARGET_FIELDS)}"
        )
    pre_path, post_path = ckpt / PREPROCESSOR, ckpt / POSTPROCESSOR
    pre, post = _read(pre_path), _read(post_path)
    perception = _step_entry(pre, "egoavflow_live_perception")
    targets = _step_entry(post, "egoavflow_joint_targets")
    if perception is None or targets is None:
        config = PreTrainedConfig.from_pretrained(ckpt)
        new_perception, new_targets = make_egoavflow_live_steps(config)
        if perception is None:
            perception = {"registry_name": "egoavflow_live_perception", "config": new_perception.get_config()}
            pre["steps"].insert(0, perception)
        if targets is None:
            targets = {"registry_name": "egoavflow_joint_targets", "config": new_targets.get_config()}
            post["steps"].append(targets)
    perception["config"].update({k: v for k, v in settings.items() if k in PERCEPTION_FIELDS})
    targets["config"].update({k: v for k, v in settings.items() if k in TARGET_FIELDS})
    EgoAVFlowLivePerceptionStep(**perception["config"])  # the fields still make a step
    EgoAVFlowJointTargetsStep(**targets["config"])
    _write(pre_path, pre)
    _write(post_path, post)
    return dict(perception["config"])


def set_replan_lead(checkpoint: str | Path, lead_steps: int | None) -> None:
    """Set the policy's ``replan_lead_steps`` in the checkpoint's ``config.json`` (None: replan in line,
    Algorithm 1 as written; k: the next plan in the background from the tick that leaves k steps)."""
    path = Path(checkpoint) / CONFIG
    config = _read(path)
    previous = config.get("replan_lead_steps")
    config["replan_lead_steps"] = lead_steps
    _write(path, config)
    try:
        PreTrainedConfig.from_pretrained(Path(checkpoint))  # one clear error for a lead the policy refuses
    except Exception as e:
        config["replan_lead_steps"] = previous
        _write(path, config)
        raise ValueError(f"{path}: field replan_lead_steps = {lead_steps} refused ({e})") from e


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="egoavflow-deploy-config", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", type=Path, help="policy folder (pretrained_model) to deploy")
    p.add_argument("--robot-id", help="the rig's --robot.id (its calibration file, the steps' session)")
    p.add_argument("--calibration", help="the rig's calibration file, if not LeRobot's for --robot-id")
    p.add_argument("--query-points", help="query pixels in the first frame, 'u,v;u,v;...'")
    p.add_argument("--query-points-json", help="a JSON file of query pixels ([[u, v], ...])")
    p.add_argument("--reference-image", help="the query pixels are in this image: found by feature matching")
    p.add_argument("--camera", help="live camera intrinsics 'fx,fy,cx,cy,width,height'")
    p.add_argument("--camera-key", help="the rig's camera feature name (default d435)")
    p.add_argument("--integrate-every", type=int, help="fuse masked depth every k-th tick (0: never)")
    p.add_argument("--slow-tick-s", type=float, help="warn when a tick takes longer, s (default 0.25)")
    p.add_argument("--rerun", help="write a rerun recording (.rrd) of each run here ('' : none)")
    p.add_argument(
        "--holding-from-jaws",
        choices=("true", "false"),
        help="a closed gripper holds an object only while its jaws stop short of closed (default true); "
        "false for a simulated gripper with no object to stop on",
    )
    p.add_argument(
        "--replan-lead",
        help="compute the next plan in the background from the tick that leaves this many steps queued "
        "(e.g. 4); 'none': replan in line (the policy's replan_lead_steps)",
    )
    args = p.parse_args(argv)
    if args.replan_lead is not None:
        lead = None if args.replan_lead.lower() == "none" else int(args.replan_lead)
        set_replan_lead(args.checkpoint, lead)
    settings: dict[str, Any] = {}
    if args.robot_id is not None:
        settings["robot_id"] = args.robot_id
    if args.calibration is not None:
        settings["calibration_path"] = str(Path(args.calibration).resolve())
    if args.query_points is not None:
        settings["query_points"] = parse_query_pixels(args.query_points).tolist()
    if args.query_points_json is not None:
        load_query_pixels(args.query_points_json)  # one clear error now rather than on the rig
        settings.update(query_points=None, query_points_path=str(Path(args.query_points_json).resolve()))
    if args.reference_image is not None:
        settings["reference_image_path"] = str(Path(args.reference_image).resolve())
    if args.camera is not None:
        values = [float(v) for v in args.camera.split(",")]
        if len(values) != 6:
            p.error("--camera: expected 'fx,fy,cx,cy,width,height'")
        settings["camera"] = values
    if args.camera_key is not None:
        settings["camera_key"] = args.camera_key
    if args.integrate_every is not None:
        settings["integrate_every"] = args.integrate_every
    if args.holding_from_jaws is not None:
        settings["holding_from_jaws"] = args.holding_from_jaws == "true"
    if args.slow_tick_s is not None:
        settings["slow_tick_s"] = args.slow_tick_s
    if args.rerun is not None:
        settings["rerun_path"] = str(Path(args.rerun).resolve()) if args.rerun else None
    config = configure_checkpoint(args.checkpoint, **settings)
    print(json.dumps(config, indent=2))


if __name__ == "__main__":
    main()
