"""Extrinsic calibration of the rig: the D435 on the Z1's flange and each arm's base in the marker frame.

The camera arm sees the ChArUco board (the marker frame) from several flange poses:
``T_cam_marker_i`` from the board detector, ``T_base_flange_i`` from the arm's FK. Two unknowns
tie them, the hand-eye transform ``T_flange_cam`` and the base pose ``T_marker_base``:

    T_marker_base @ T_base_flange_i @ T_flange_cam @ T_cam_marker_i = I

OpenCV solves both: ``cv2.calibrateHandEye`` for ``T_flange_cam`` from the relative motions, and
``cv2.calibrateRobotWorldHandEye`` for the two at once; :func:`calibrate_robot_world` starts from
the former, averages the base over the views and refines both by least squares on the views' pose
residuals (scipy), which the closed forms do not minimise. The same equation calibrates an arm
without a camera that holds a board (or a tag) seen by the calibrated camera: the "sensor" is then
the held board. :func:`calibrate_base_from_points` is the simpler alternative for such an arm:
its tool point touched to known board points.

:class:`RigCalibration` is the file the rig reads (JSON, metres and 4x4 matrices).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from lerobot_egoavflow.geometry.se3 import invert_transform, make_transform, rotation_angle


class CalibrationError(ValueError):
    """The views cannot determine the transforms (too few, too similar, inconsistent)."""


@dataclass
class ViewRequirements:
    # Fewest views accepted; hand-eye needs at least three, noise asks for many more.
    min_views: int = 8
    # The flange rotations must span at least this angle between some pair of views, degrees.
    min_rotation_spread_deg: float = 20.0
    # Relative motions must turn about at least two clearly different axes (a single axis leaves the
    # hand-eye translation along it undetermined): the smaller singular value of the motions' axes,
    # each weighted by its angle in radians, must reach this.
    min_axis_spread: float = 0.1
    # Positions must spread at least this far, metres (the farthest pair of flange origins).
    min_translation_spread_m: float = 0.05


@dataclass
class Residuals:
    """How well a calibration explains its views: per-view pose residuals, the RMS and the worst."""

    translation_mm: list[float]
    rotation_deg: list[float]

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.translation_mm))))

    @property
    def rms_deg(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.rotation_deg))))

    def report(self) -> str:
        worst = int(np.argmax(self.translation_mm))
        return (
            f"{len(self.translation_mm)} views: RMS {self.rms_mm:.2f} mm / {self.rms_deg:.3f} deg, "
            f"worst view {worst} {self.translation_mm[worst]:.2f} mm / {max(self.rotation_deg):.3f} deg"
        )


@dataclass
class RobotWorldResult:
    T_marker_base: np.ndarray  # (4, 4) the arm's base in the marker frame
    T_flange_sensor: np.ndarray  # (4, 4) the sensor (camera, held board) on the flange
    residuals: Residuals


def _as_stack(name: str, T_n44: np.ndarray) -> np.ndarray:
    T = np.asarray(T_n44, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"{name}: expected finite (N, 4, 4) transforms, got shape {T.shape}")
    return T


def check_views(T_base_flange_n44: np.ndarray, requirements: ViewRequirements | None = None) -> None:
    """Raise :class:`CalibrationError` naming the reason when the flange poses cannot determine a
    hand-eye calibration: too few, rotations too similar or about one axis only, positions too close."""
    req = requirements or ViewRequirements()
    T = _as_stack("T_base_flange", T_base_flange_n44)
    n = len(T)
    if n < req.min_views:
        raise CalibrationError(f"{n} views given, at least {req.min_views} are needed")
    R = Rotation.from_matrix(T[:, :3, :3])
    rotvec_n3 = (R[0].inv() * R).as_rotvec()  # motions relative to the first view
    pair_angles = np.degrees(
        [rotation_angle(T[i, :3, :3].T @ T[j, :3, :3]) for i in range(n) for j in range(i + 1, n)]
    )
    if pair_angles.max() < req.min_rotation_spread_deg:
        raise CalibrationError(
            f"views too similar: the flange rotations differ by at most {pair_angles.max():.1f} deg, "
            f"at least {req.min_rotation_spread_deg:.1f} deg is needed"
        )
    centred = rotvec_n3 - rotvec_n3.mean(axis=0)
    axis_spread = np.linalg.svd(np.vstack([rotvec_n3, centred]), compute_uv=False)[1] / math.sqrt(n)
    if axis_spread < req.min_axis_spread:
        raise CalibrationError(
            f"views too similar: the flange turns about one axis only (axis spread {axis_spread:.3f}, "
            f"at least {req.min_axis_spread:.3f} is needed); tilt the camera about a second axis"
        )
    p = T[:, :3, 3]
    spread = np.max(np.linalg.norm(p[:, None] - p[None], axis=-1))
    if spread < req.min_translation_spread_m:
        raise CalibrationError(
            f"views too similar: the flange positions lie within {spread * 1000:.0f} mm, "
            f"at least {req.min_translation_spread_m * 1000:.0f} mm is needed"
        )


def pose_residuals(
    T_marker_base: np.ndarray,
    T_flange_sensor: np.ndarray,
    T_base_flange_n44: np.ndarray,
    T_sensor_marker_n44: np.ndarray,
) -> Residuals:
    """Per view, how far ``T_marker_base T_base_flange T_flange_sensor T_sensor_marker`` is from the
    identity: the translation (mm) and rotation (deg) of that loop."""
    loop = T_marker_base @ T_base_flange_n44 @ T_flange_sensor @ T_sensor_marker_n44
    return Residuals(
        translation_mm=[float(x) for x in np.linalg.norm(loop[:, :3, 3], axis=1) * 1000],
        rotation_deg=[float(np.degrees(rotation_angle(L[:3, :3]))) for L in loop],
    )


def _average_pose(T_n44: np.ndarray) -> np.ndarray:
    return make_transform(
        Rotation.from_matrix(T_n44[:, :3, :3]).mean().as_matrix(), T_n44[:, :3, 3].mean(axis=0)
    )


def _pack(T: np.ndarray) -> np.ndarray:
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def _unpack(x6: np.ndarray) -> np.ndarray:
    return make_transform(Rotation.from_rotvec(x6[:3]).as_matrix(), x6[3:])


@dataclass
class BoardObservations:
    """The board corners behind each view's pose, for a refinement on their reprojection."""

    K: np.ndarray  # (3, 3) camera matrix of undistorted images
    points_marker: list[np.ndarray]  # per view, (k, 3) corner positions on the board, marker frame
    pixels: list[np.ndarray]  # per view, (k, 2) detected corner pixels


def calibrate_robot_world(
    T_base_flange_n44: np.ndarray,
    T_sensor_marker_n44: np.ndarray,
    requirements: ViewRequirements | None = None,
    corners: BoardObservations | None = None,
    lever_m: float = 0.3,
) -> RobotWorldResult:
    """``T_marker_base`` and ``T_flange_sensor`` from N views (flange poses by FK, board poses in the
    sensor frame). Refuses with :class:`CalibrationError` when the views are too few or too similar.

    The closed form (``cv2.calibrateHandEye``, then the base averaged over the views) is refined by
    least squares: on the detected corners' reprojection error when ``corners`` are given (the
    detector's own error model: a board pose from a few corners is poorly determined in depth, which
    equal weighting of the poses ignores), otherwise on the views' pose residuals, a rotation error of
    r radians counting like ``lever_m * r`` metres (about the board's distance from the camera).
    """
    T_bf = _as_stack("T_base_flange", T_base_flange_n44)
    T_sm = _as_stack("T_sensor_marker", T_sensor_marker_n44)
    if len(T_bf) != len(T_sm):
        raise CalibrationError(f"{len(T_bf)} flange poses but {len(T_sm)} board poses: one of each per view")
    if corners is not None and not len(corners.pixels) == len(corners.points_marker) == len(T_bf):
        raise CalibrationError(f"corners: {len(corners.pixels)} views of corners for {len(T_bf)} poses")
    check_views(T_bf, requirements)
    R_fs, t_fs = cv2.calibrateHandEye(
        T_bf[:, :3, :3], T_bf[:, :3, 3], T_sm[:, :3, :3], T_sm[:, :3, 3], method=cv2.CALIB_HAND_EYE_PARK
    )
    T_fs = make_transform(R_fs, t_fs.reshape(3))
    # Each view's own estimate of the base, then their average as the starting point.
    T_mb = _average_pose(invert_transform(T_bf @ T_fs @ T_sm))

    def pose_residual(x12: np.ndarray) -> np.ndarray:
        loop = _unpack(x12[:6]) @ T_bf @ _unpack(x12[6:]) @ T_sm
        rot = Rotation.from_matrix(loop[:, :3, :3]).as_rotvec() * lever_m
        return np.concatenate([rot, loop[:, :3, 3]], axis=1).reshape(-1)

    def corner_residual(x12: np.ndarray) -> np.ndarray:
        T_sensor_marker = invert_transform(_unpack(x12[:6]) @ T_bf @ _unpack(x12[6:]))
        out = []
        for T, p_k3, uv_k2 in zip(T_sensor_marker, corners.points_marker, corners.pixels, strict=True):
            p = p_k3 @ T[:3, :3].T + T[:3, 3]
            uv = p @ corners.K.T
            out.append((uv[:, :2] / uv[:, 2:] - uv_k2).reshape(-1))
        return np.concatenate(out)

    residual = pose_residual if corners is None else corner_residual
    fit = least_squares(residual, np.concatenate([_pack(T_mb), _pack(T_fs)]), method="lm")
    T_mb, T_fs = _unpack(fit.x[:6]), _unpack(fit.x[6:])
    return RobotWorldResult(T_mb, T_fs, pose_residuals(T_mb, T_fs, T_bf, T_sm))


@dataclass
class PointFitResult:
    T_marker_base: np.ndarray  # (4, 4)
    residuals_mm: list[float]  # per point, after the fit


def calibrate_base_from_points(
    p_base_n3: np.ndarray, p_marker_n3: np.ndarray, min_points: int = 4, min_spread_m: float = 0.05
) -> PointFitResult:
    """``T_marker_base`` from the arm's tool point (FK, base frame) touched to known board points.

    A rigid fit (Kabsch, ``scipy.spatial.transform.Rotation.align_vectors`` on the centred sets);
    refuses fewer than ``min_points`` points or points that do not span a plane ``min_spread_m`` wide
    in two directions.
    """
    p_b = np.asarray(p_base_n3, dtype=np.float64)
    p_m = np.asarray(p_marker_n3, dtype=np.float64)
    if p_b.shape != p_m.shape or p_b.ndim != 2 or p_b.shape[1] != 3:
        raise CalibrationError(f"point sets must both be (N, 3), got {p_b.shape} and {p_m.shape}")
    if len(p_b) < min_points:
        raise CalibrationError(f"{len(p_b)} touched points given, at least {min_points} are needed")
    spread = np.linalg.svd(p_m - p_m.mean(axis=0), compute_uv=False) / math.sqrt(len(p_m))
    if spread[1] < min_spread_m / 2:
        raise CalibrationError(
            f"touched points too close to a line (spread {spread[1] * 2 * 1000:.0f} mm across it, "
            f"at least {min_spread_m * 1000:.0f} mm is needed)"
        )
    c_b, c_m = p_b.mean(axis=0), p_m.mean(axis=0)
    R, _ = Rotation.align_vectors(p_m - c_m, p_b - c_b)
    T = make_transform(R.as_matrix(), c_m - R.apply(c_b))
    err = np.linalg.norm(p_b @ T[:3, :3].T + T[:3, 3] - p_m, axis=1) * 1000
    return PointFitResult(T, [float(e) for e in err])


RIG_CALIBRATION_VERSION = 1


@dataclass
class RigCalibration:
    """What the ``egoavflow_rig`` robot reads: the two bases in the marker frame and the camera mount."""

    # Base of the manipulation arm (WidowX AI) in the marker frame, 4x4.
    T_marker_widowx_base: list[list[float]]
    # Base of the camera arm (Z1) in the marker frame, 4x4.
    T_marker_z1_base: list[list[float]]
    # D435 colour optical frame on the Z1's flange (link06), 4x4.
    T_flange_cam: list[list[float]]
    # Residual reports of the solves that produced the transforms, by name.
    residuals: dict[str, str] = field(default_factory=dict)
    version: int = RIG_CALIBRATION_VERSION

    def save(self, path: str | Path) -> Path:
        """Write the JSON file (to a temporary name first, so a failed write keeps the old file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(asdict(self), indent=2))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> RigCalibration:
        """Read and validate a file written by :meth:`save`; errors name the file and the field."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise CalibrationError(f"{path}: cannot read the rig calibration ({err})") from err
        known = set(cls.__dataclass_fields__)
        if not isinstance(data, dict) or set(data) - known:
            extra = sorted(set(data) - known) if isinstance(data, dict) else type(data).__name__
            raise CalibrationError(f"{path}: unexpected fields {extra}; expected {sorted(known)}")
        if data.get("version") != RIG_CALIBRATION_VERSION:
            raise CalibrationError(
                f"{path}: field version is {data.get('version')!r}, this code reads {RIG_CALIBRATION_VERSION}"
            )
        for name in ("T_marker_widowx_base", "T_marker_z1_base", "T_flange_cam"):
            T = np.asarray(data.get(name), dtype=object)
            ok = T.shape == (4, 4)
            if ok:
                T = T.astype(np.float64)
                ok = bool(np.all(np.isfinite(T)) and np.allclose(T[3], [0, 0, 0, 1]))
                ok = ok and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
            if not ok:
                raise CalibrationError(f"{path}: field {name} is not a 4x4 rigid transform")
        return cls(**data)

    def transform(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name), dtype=np.float64)
