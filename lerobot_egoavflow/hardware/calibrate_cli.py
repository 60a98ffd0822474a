"""``egoavflow-calibrate``: the rig's extrinsics from recorded views of the ChArUco board.

A views folder holds ``views.json`` and the images it names::

    {"camera": {"fx": .., "fy": .., "cx": .., "cy": .., "width": .., "height": ..},
     "z1_views": [{"image": "z1_000.png", "q": [6 joint angles, rad]}, ...],
     "widowx_touches": [{"q": [6 joint angles], "board_point": [x, y, z]}, ...]}

``z1_views``: the D435's colour images at several Z1 poses (the board in view, the camera tilted
about at least two axes); they give the camera's mount on the flange and the Z1's base in the
marker frame. ``widowx_touches``: the WidowX's tool point touched to known board points (marker
frame, m); they give its base. The result is written as a :class:`RigCalibration` where the
``egoavflow_rig`` robot reads it (LeRobot's calibration folder, ``--robot-id``), with the residual
report. ``lerobot-calibrate --robot.type=egoavflow_rig`` records such a folder on the rig and runs the
same solve.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import cv2
import numpy as np

from lerobot_egoavflow.board import BoardSpec
from lerobot_egoavflow.conversion.marker_frame import BoardDetector
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.robots import RobotKinematics, get_robot_config
from lerobot_egoavflow.robots.calibration import (
    BoardObservations,
    CalibrationError,
    RigCalibration,
    ViewRequirements,
    calibrate_base_from_points,
    calibrate_robot_world,
)

logger = logging.getLogger(__name__)

VIEWS_FILE = "views.json"
Z1_FLANGE = "link06"


def default_calibration_path(robot_id: str | None) -> Path:
    """Where the ``egoavflow_rig`` robot with ``robot_id`` reads its calibration (LeRobot's folder)."""
    from lerobot.utils.constants import HF_LEROBOT_CALIBRATION, ROBOTS

    return HF_LEROBOT_CALIBRATION / ROBOTS / "egoavflow_rig" / f"{robot_id}.json"


def _field(data: dict, name: str, path: Path):
    if name not in data:
        raise CalibrationError(f"{path}: field {name} is missing")
    return data[name]


def solve_views(
    folder: Path,
    widowx_model: str = "widowx_ai",
    board: BoardSpec | None = None,
    requirements: ViewRequirements | None = None,
) -> RigCalibration:
    """Detect the board in the folder's Z1 views and solve the rig's transforms (see module doc)."""
    path = Path(folder) / VIEWS_FILE
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CalibrationError(f"{path}: cannot read the views ({err})") from err
    camera = PinholeCamera.from_dict(_field(data, "camera", path))
    detector = BoardDetector(board or BoardSpec(), camera)
    z1 = get_robot_config("z1_d435")
    kin_z1 = RobotKinematics(z1)
    T_bf, T_cm, points, pixels, skipped = [], [], [], [], []
    for i, view in enumerate(_field(data, "z1_views", path)):
        image_path = path.parent / view["image"]
        bgr = cv2.imread(str(image_path))
        if bgr is None:
            raise CalibrationError(f"{path}: z1_views[{i}].image {image_path} cannot be read")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        found = detector.detect(rgb)
        if found is None:
            skipped.append(view["image"])
            continue
        corners, ids, _, _ = detector.detector.detectBoard(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        obj, img = detector.board.matchImagePoints(corners, ids)
        T_bf.append(kin_z1.forward(np.asarray(view["q"], dtype=np.float64), link=Z1_FLANGE)[0])
        T_cm.append(found.T_cam_marker)
        points.append(obj.reshape(-1, 3).astype(np.float64))
        pixels.append(img.reshape(-1, 2).astype(np.float64))
    if skipped:
        logger.warning("board not found in %d views: %s", len(skipped), ", ".join(skipped))
    if not T_bf:
        raise CalibrationError(f"{path}: the board was found in none of the z1_views")
    cam = calibrate_robot_world(
        np.stack(T_bf), np.stack(T_cm), requirements, corners=BoardObservations(camera.K, points, pixels)
    )
    residuals = {"z1_hand_eye": cam.residuals.report()}
    touches = data.get("widowx_touches", [])
    if touches:
        kin_wx = RobotKinematics(get_robot_config(widowx_model))
        q = np.array([t["q"] for t in touches], dtype=np.float64)
        fit = calibrate_base_from_points(
            kin_wx.forward(q)[:, :3, 3], np.array([t["board_point"] for t in touches], dtype=np.float64)
        )
        T_widowx = fit.T_marker_base
        residuals["widowx_touches"] = (
            f"{len(touches)} points: RMS {np.sqrt(np.mean(np.square(fit.residuals_mm))):.2f} mm, "
            f"worst {max(fit.residuals_mm):.2f} mm"
        )
    else:
        T_widowx = get_robot_config(widowx_model).T_marker_base
        residuals["widowx_touches"] = "none recorded: the model's default base placement is kept"
    return RigCalibration(
        T_marker_widowx_base=np.asarray(T_widowx).tolist(),
        T_marker_z1_base=cam.T_marker_base.tolist(),
        T_flange_cam=cam.T_flange_sensor.tolist(),
        residuals=residuals,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="egoavflow-calibrate", description=__doc__.split("\n\n")[0])
    parser.add_argument("views", type=Path, help=f"folder with {VIEWS_FILE} and the images it names")
    parser.add_argument("--robot-id", default=None, help="the egoavflow_rig's --robot.id (names the file)")
    parser.add_argument("--output", type=Path, default=None, help="write here instead of LeRobot's folder")
    parser.add_argument("--widowx-model", default="widowx_ai", help="kinematic model of the WidowX")
    parser.add_argument("--min-views", type=int, default=ViewRequirements.min_views)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        calib = solve_views(
            args.views, args.widowx_model, requirements=ViewRequirements(min_views=args.min_views)
        )
    except CalibrationError as err:
        print(f"egoavflow-calibrate: refused: {err}", file=sys.stderr)
        return 2
    out = calib.save(args.output or default_calibration_path(args.robot_id))
    for name, report in calib.residuals.items():
        print(f"{name}: {report}")
    print(f"saved {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
