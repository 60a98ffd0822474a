"""Camera trajectories as SLAM tools write them -> one camera-to-world pose per colour frame.

Each reader returns ``(stamps, T_world_cam)`` with the stamps either in seconds of the recording's
clock or in frame indices (:class:`Trajectory.unit`); :func:`poses_at_frames` maps them onto the
colour frames, interpolating gaps (linear translation, scipy's ``Slerp`` for rotation) up to a limit
and rejecting longer ones with the frame range. Which way each file's poses go (camera-to-world or
world-to-camera) is a property of its format, stated in :data:`TRAJECTORY_FORMATS`.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_egoavflow.errors import RawFormatError
from lerobot_egoavflow.geometry.se3 import invert_transform, make_transform, quat_xyzw_to_matrix

# format -> what the file holds (shown by --help and in docs/raw_format.md).
TRAJECTORY_FORMATS = {
    "tum": "TUM text 't tx ty tz qx qy qz qw', camera-to-world, t in seconds (ORB-SLAM3 SaveTrajectoryTUM)",
    "orb-keyframes": "ORB-SLAM3 SaveKeyFrameTrajectoryTUM: TUM rows of keyframes only",
    "mast3r": "MASt3R-SLAM save_traj: TUM rows of keyframes, camera-to-world, t = frame / fps",
    "euroc": "ORB-SLAM3 EuRoC variant (TUM rows, t in ns) or a EuRoC ground-truth CSV, camera-to-world",
    "egoavflow-zarr": "the public EgoAVFlow code's zarr: extrinsics_droid (T, 4, 4) camera-to-world "
    "per frame "
    "(or extrinsics_droid_all, SLAM warm-up frames included)",
    "kitti": "KITTI poses: one 3x4 camera-to-world row per frame, no timestamps",
    "droid-pth": "DROID-SLAM demo --reconstruction_path .pth: keyframe world-to-camera 'poses' (K, 7) "
    "tx ty tz qx qy qz qw and 'tstamps' (indices of the stride-subsampled frames)",
    "matrices": ".npy (T, 4, 4) or (T, 16) text, one pose per frame (--trajectory-convention c2w | w2c)",
    "aria-mps": "Aria MPS closed_loop_trajectory.csv: T_world_device at 1 kHz, composed with "
    "--device-to-camera",
    "record3d": "Record3D metadata 'poses' rows [qx qy qz qw tx ty tz], camera-to-world in ARKit axes",
    "canonical": "slam.txt / slam.npy of the raw layout, one pose per frame",
}
# ARKit's camera looks along -z with y up; OpenCV's along +z with y down.
T_ARKIT_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
DROID_DEMO_STRIDE = 3  # DROID-SLAM demo.py's default --stride


@dataclass
class Trajectory:
    stamps: np.ndarray  # (K,) seconds or frame indices, increasing
    T_world_cam: np.ndarray  # (K, 4, 4) camera-to-world
    unit: str  # "s": the recording's clock in seconds; "frame": colour frame indices
    file: str  # file name, for error messages


def _fail(file: str, field: str, reason: str) -> RawFormatError:
    return RawFormatError(None, file, field, reason)


def _pose_rows(rows_k7: np.ndarray, file: str) -> np.ndarray:
    """``tx ty tz qx qy qz qw`` rows -> (K, 4, 4), checking finiteness and zero quaternions."""
    rows = np.asarray(rows_k7, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 7:
        raise _fail(file, "pose", f"shape {rows.shape}, expected (K, 7) tx ty tz qx qy qz qw")
    bad = ~np.isfinite(rows).all(axis=1)
    if bad.any():
        raise _fail(file, "pose", f"NaN or inf values (first at row {int(np.argmax(bad))})")
    qn = np.linalg.norm(rows[:, 3:], axis=1)
    if np.any(qn < 1e-6):
        raise _fail(file, "quaternion", f"zero quaternion at row {int(np.argmax(qn < 1e-6))}")
    return make_transform(quat_xyzw_to_matrix(rows[:, 3:] / qn[:, None]), rows[:, :3])


def _evo(reader: str, path: Path):
    try:
        from evo.tools import file_interface
    except ImportError as e:  # pragma: no cover - evo is a dependency
        raise _fail(path.name, "-", "reading this format needs evo (pip install 'evo>=1.30,<2')") from e
    try:
        return getattr(file_interface, reader)(str(path))
    except Exception as e:  # evo raises FileInterfaceException and numpy errors
        raise _fail(path.name, "-", f"unreadable trajectory ({type(e).__name__}: {e})") from e


def read_tum(path: Path, timestamps_ns: bool = False) -> Trajectory:
    """TUM text through evo (``t tx ty tz qx qy qz qw``, camera-to-world as ORB-SLAM3 and MASt3R write)."""
    traj = _evo("read_tum_trajectory_file", path)
    stamps = np.asarray(traj.timestamps, dtype=np.float64)
    if timestamps_ns:
        stamps = stamps * 1e-9
    return Trajectory(stamps, np.asarray(traj.poses_se3), "s", path.name)


def read_euroc(path: Path) -> Trajectory:
    """ORB-SLAM3's EuRoC variant (TUM rows with ns stamps) or a EuRoC ground-truth CSV (through evo)."""
    if path.suffix == ".csv":
        traj = _evo("read_euroc_csv_trajectory", path)
        return Trajectory(np.asarray(traj.timestamps), np.asarray(traj.poses_se3), "s", path.name)
    return read_tum(path, timestamps_ns=True)


def read_kitti(path: Path) -> Trajectory:
    path_3d = _evo("read_kitti_poses_file", path)
    poses = np.asarray(path_3d.poses_se3)
    return Trajectory(np.arange(len(poses), dtype=np.float64), poses, "frame", path.name)


def read_mast3r(path: Path, fps: float) -> Trajectory:
    """MASt3R-SLAM writes ``t = frame / fps``: the stamps become frame indices."""
    traj = read_tum(path)
    return Trajectory(traj.stamps * fps, traj.T_world_cam, "frame", path.name)


def read_droid_pth(path: Path, stride: int = DROID_DEMO_STRIDE) -> Trajectory:
    """DROID-SLAM demo's reconstruction: keyframe world-to-camera poses, stamps in strided frames.

    Accepts the ``.pth`` dict (``torch.save``) or the folder of ``tstamps.npy`` / ``poses.npy`` that
    older versions of ``save_reconstruction`` write.
    """
    if path.is_dir():
        try:
            data = {k: np.load(path / f"{k}.npy") for k in ("tstamps", "poses")}
        except OSError as e:
            raise _fail(path.name, "-", f"unreadable reconstruction folder ({e})") from e
    else:
        import torch

        try:
            raw = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises many types for damaged files
            raise _fail(path.name, "-", f"unreadable ({type(e).__name__}: {e})") from e
        if not isinstance(raw, dict):
            raise _fail(path.name, "-", "must hold a dict with 'tstamps' and 'poses'")
        data = {k: np.asarray(v.numpy() if hasattr(v, "numpy") else v) for k, v in raw.items()}
    for key in ("tstamps", "poses"):
        if key not in data:
            raise _fail(path.name, key, f"missing (found {sorted(data)})")
    T_cam_world = _pose_rows(data["poses"], path.name)
    stamps = np.asarray(data["tstamps"], dtype=np.float64).reshape(-1) * stride
    if len(stamps) != len(T_cam_world):
        raise _fail(path.name, "tstamps", f"{len(stamps)} stamps for {len(T_cam_world)} poses")
    return Trajectory(stamps, invert_transform(T_cam_world), "frame", path.name)


def read_matrices(path: Path, convention: str = "c2w") -> Trajectory:
    """``(T, 4, 4)`` in ``.npy`` or ``(T, 16)`` / ``(T, 12)`` rows in text, one pose per frame."""
    try:
        m = np.load(path, allow_pickle=False) if path.suffix == ".npy" else np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as e:
        raise _fail(path.name, "-", f"unreadable ({e})") from e
    m = np.asarray(m, dtype=np.float64)
    if m.ndim == 2 and m.shape[1] in (12, 16):
        m = np.concatenate([m[:, :12], np.tile([0.0, 0.0, 0.0, 1.0], (len(m), 1))], 1).reshape(-1, 4, 4)
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        raise _fail(path.name, "-", f"shape {m.shape}, expected (T, 4, 4)")
    if not np.isfinite(m).all():
        raise _fail(path.name, "pose", "NaN or inf values")
    T = invert_transform(m) if convention == "w2c" else m
    return Trajectory(np.arange(len(T), dtype=np.float64), T, "frame", path.name)


def read_egoavflow_zarr(path: Path) -> Trajectory:
    """``extrinsics_droid`` (T, 4, 4) camera-to-world, or ``extrinsics_droid_all`` (warm-up included),
    from the public code's episode zarr."""
    try:
        import zarr

        group = zarr.open_group(str(path), mode="r")
        key = next((k for k in ("extrinsics_droid", "extrinsics_droid_all") if k in group), None)
        if key is None:
            raise _fail(path.name, "extrinsics_droid", "missing array")
        m = np.asarray(group[key][...], dtype=np.float64)
    except RawFormatError:
        raise
    except Exception as e:  # zarr raises many types for damaged stores
        raise _fail(path.name, "-", f"unreadable zarr ({type(e).__name__}: {e})") from e
    if m.ndim != 3 or m.shape[1:] != (4, 4) or not np.isfinite(m).all():
        raise _fail(path.name, key, f"shape {m.shape} or non-finite values, expected finite (T, 4, 4)")
    return Trajectory(np.arange(len(m), dtype=np.float64), m, "frame", path.name)


def read_aria_mps(path: Path, T_device_cam: np.ndarray) -> Trajectory:
    """Aria MPS ``closed_loop_trajectory.csv``: device poses (microsecond stamps) composed with the
    device -> RGB camera calibration (``T_device_cam``, e.g. from projectaria-tools'
    ``get_transform_device_sensor("camera-rgb")``), so the poses are the RGB camera's."""
    cols = ("tx_world_device", "ty_world_device", "tz_world_device")
    quat = ("qx_world_device", "qy_world_device", "qz_world_device", "qw_world_device")
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        stamps = np.array([float(r["tracking_timestamp_us"]) for r in rows]) * 1e-6
        values = np.array([[float(r[c]) for c in (*cols, *quat)] for r in rows])
    except KeyError as e:
        raise _fail(path.name, str(e.args[0]), "missing column") from e
    except (OSError, ValueError) as e:
        raise _fail(path.name, "-", f"unreadable ({e})") from e
    T_world_device = _pose_rows(values, path.name)
    return Trajectory(stamps, T_world_device @ T_device_cam, "s", path.name)


def read_record3d(path: Path) -> Trajectory:
    """Record3D's ``metadata`` JSON: ``poses`` rows ``[qx, qy, qz, qw, tx, ty, tz]`` per frame, ARKit axes."""
    try:
        meta = json.loads(path.read_text())
        rows = np.asarray(meta["poses"], dtype=np.float64)
    except KeyError as e:
        raise _fail(path.name, "poses", "missing key") from e
    except (OSError, ValueError) as e:
        raise _fail(path.name, "-", f"unreadable ({e})") from e
    if rows.ndim != 2 or rows.shape[1] != 7:
        raise _fail(path.name, "poses", f"shape {rows.shape}, expected (T, 7) qx qy qz qw tx ty tz")
    T_world_arkit = _pose_rows(np.concatenate([rows[:, 4:], rows[:, :4]], 1), path.name)
    return Trajectory(
        np.arange(len(rows), dtype=np.float64), T_world_arkit @ T_ARKIT_OPENCV, "frame", path.name
    )


def read_canonical(path: Path) -> Trajectory:
    """``slam.txt`` (7 columns per frame, or TUM with 8) / ``slam.npy`` of the raw layout."""
    try:
        rows = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError) as e:
        raise _fail(path.name, "-", f"unreadable ({e})") from e
    if rows.ndim == 2 and rows.shape[1] == 8:
        return read_tum(path)
    T = _pose_rows(rows, path.name)
    return Trajectory(np.arange(len(T), dtype=np.float64), T, "frame", path.name)


def poses_at_frames(
    traj: Trajectory,
    frame_times_s: np.ndarray,
    frame_indices: np.ndarray,
    fps: float,
    max_gap_s: float,
    episode: str | None = None,
) -> np.ndarray:
    """One ``T_world_cam`` per kept colour frame (``frame_indices`` count the recording's frames from
    its first, warm-up included; ``frame_times_s`` are their times).

    A frame whose time matches a pose (within a third of a frame period) takes it; a frame between
    two poses at most ``max_gap_s`` apart is interpolated (linear translation, ``Slerp`` rotation).
    Frames in longer gaps, or before the first / after the last pose, raise one RawFormatError with
    their frame range.
    """
    from scipy.spatial.transform import Rotation, Slerp

    if traj.unit == "frame":
        stamps, times, scale = traj.stamps, np.asarray(frame_indices, dtype=np.float64), 1.0 / fps
    else:
        stamps, times, scale = traj.stamps, np.asarray(frame_times_s, dtype=np.float64), 1.0
    if len(stamps) == 0:
        raise RawFormatError(episode, traj.file, "-", "no poses")
    if np.any(np.diff(stamps) <= 0):
        raise RawFormatError(episode, traj.file, "timestamp", "timestamps must increase")
    tol = (1.0 / 3.0) * (1.0 if traj.unit == "frame" else 1.0 / fps)
    j = np.clip(np.searchsorted(stamps, times), 1, max(1, len(stamps) - 1))
    lo, hi = j - 1, np.minimum(j, len(stamps) - 1)
    exact_lo, exact_hi = np.abs(times - stamps[lo]) <= tol, np.abs(times - stamps[hi]) <= tol
    inside = (times >= stamps[lo]) & (times <= stamps[hi])
    gap_s = (stamps[hi] - stamps[lo]) * scale
    ok = exact_lo | exact_hi | (inside & (gap_s <= max_gap_s + 1e-9))
    if not ok.all():
        bad = np.flatnonzero(~ok)
        run = int(np.argmax(np.diff(np.append(bad, bad[-1] + 2)) > 1))
        first, run_end, last = (int(frame_indices[bad[i]]) for i in (0, run, -1))
        where = "outside the trajectory's time span" if not inside[bad[0]] else "in a gap"
        raise RawFormatError(
            episode,
            traj.file,
            "frames",
            f"no pose for frames {first}-{run_end} ({where}, {len(bad)} frames in all, "
            f"up to frame {last}); gaps up to {max_gap_s:g} s are interpolated (--max-gap-s)",
        )
    out = np.empty((len(times), 4, 4))
    out[exact_lo] = traj.T_world_cam[lo[exact_lo]]
    take_hi = exact_hi & ~exact_lo
    out[take_hi] = traj.T_world_cam[hi[take_hi]]
    interp = ~(exact_lo | exact_hi)
    if interp.any():
        rot = Slerp(stamps, Rotation.from_matrix(traj.T_world_cam[:, :3, :3]))(times[interp])
        w = ((times[interp] - stamps[lo[interp]]) / (stamps[hi[interp]] - stamps[lo[interp]]))[:, None]
        p = (1 - w) * traj.T_world_cam[lo[interp], :3, 3] + w * traj.T_world_cam[hi[interp], :3, 3]
        out[interp] = make_transform(rot.as_matrix(), p)
    return out
