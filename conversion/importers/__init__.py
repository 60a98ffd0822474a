"""``egoavflow-import``: what the real tools write -> the canonical raw layout (``docs/raw_format.md``).

The converter reads one layout; this step reads the outputs of HaMeR, WiLoR, the public EgoAVFlow
pipeline, CoTracker3, DROID-SLAM, ORB-SLAM3, MASt3R-SLAM, Aria MPS and Record3D and writes that layout,
so the conversion stays one path. Each input's format is chosen explicitly or detected from the files
(:func:`detect`), and the choice is printed.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_egoavflow.errors import RawFormatError

from . import frames as fr
from . import hands as hd
from . import tracks as tk
from . import trajectory as tj


@dataclass
class ImportOptions:
    frames: str | None = None  # FRAME_FORMATS key; None: detected
    hands: str | None = None  # HAND_FORMATS key; None: detected
    tracks: str | None = None  # TRACK_FORMATS key; None: detected
    trajectory: str | None = None  # TRAJECTORY_FORMATS key; None: detected
    hands_path: Path | None = None  # file or folder of the hands; None: the format's default name
    tracks_path: Path | None = None  # file of the tracks; None: the format's default name
    trajectory_path: Path | None = None  # file of the trajectory; None: the format's default name
    track_resolution: tuple[int, int] | None = None  # (W, H) the tracker ran at; None: stated by the format
    cotracker_mode: str = "offline"  # offline | online (visibility threshold 0.9 | 0.6)
    trajectory_convention: str = "c2w"  # matrices: c2w (camera-to-world) or w2c
    droid_stride: int = tj.DROID_DEMO_STRIDE  # DROID-SLAM demo's --stride (its tstamps count strided frames)
    device_to_camera: Path | None = None  # aria-mps: 4x4 T_device_cam (.npy or JSON)
    max_gap_s: float = 0.5  # longest trajectory gap interpolated, seconds
    start_frame: int = 0  # first frame kept (drops SLAM warm-up frames)
    task: str | None = None  # task string; None: from the recorder's metadata
    fps: float | None = None  # frame rate; None: from the metadata or the timestamps
    depth_scale: float | None = None  # metres per depth unit; None: from the metadata (0.001)
    gripper_threshold_m: float | None = None  # per-episode gripper threshold written to meta.json


@dataclass
class ImportResult:
    out: Path  # the written episode folder
    formats: dict[str, str]  # input -> format used
    detected: dict[str, bool]  # input -> whether the format was detected (not given)
    paths: dict[str, Path]  # input -> file read
    num_frames: int  # frames written
    hand_refit_rms_px: float  # RMS reprojection error of the hands' refit (0 without a refit)
    seconds: float  # wall time of the import

    def describe(self) -> str:
        return ", ".join(
            f"{k}={v} ({'detected' if self.detected[k] else 'given'}: {self.paths[k].name})"
            for k, v in self.formats.items()
        )


# Default file names per format, in the order they are looked for.
_DEFAULT_PATHS = {
    "hands": {
        "hamer": ("hamer", "hamer.npz"),
        "wilor": ("wilor", "wilor.npz"),
        "egoavflow-pkl": ("data_dict.pkl",),
        "canonical": ("hamer.npz",),
    },
    "tracks": {
        "cotracker": ("cotracker.pt", "cotracker.npz", "pred_tracks.pt", "tracks.pt", "tracks.npz"),
        "egoavflow-zarr": ("episode.zarr", "data.zarr"),
        "canonical": ("cotracker.npz",),
    },
    "trajectory": {
        "tum": ("CameraTrajectory.txt", "trajectory.txt", "traj.txt"),
        "orb-keyframes": ("KeyFrameTrajectory.txt",),
        "mast3r": ("mast3r.txt",),
        "euroc": ("f_dataset-CameraTrajectory.txt", "data.csv"),
        "kitti": ("poses.txt",),
        "egoavflow-zarr": ("episode.zarr", "data.zarr"),
        "droid-pth": ("reconstruction.pth", "droid.pth"),
        "matrices": ("T_world_cam.npy", "extrinsics.npy"),
        "aria-mps": ("closed_loop_trajectory.csv",),
        "record3d": ("metadata", "metadata.json"),
        "canonical": ("slam.txt", "slam.npy"),
    },
}


def _first_existing(src: Path, names: tuple[str, ...]) -> Path | None:
    return next((src / n for n in names if (src / n).exists()), None)


def _npz_keys(path: Path) -> set[str]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return set(z.files)
    except Exception:  # not an npz: the format reader reports it
        return set()


def detect(src: Path) -> dict[str, tuple[str, Path] | None]:
    """Guess each input's format from the files in ``src`` (``None`` where nothing is recognised)."""
    out: dict[str, tuple[str, Path] | None] = {}
    if (src / "color").is_dir() and (src / "K_color.txt").is_file():
        out["frames"] = ("timestamped", src / "color")
    elif (src / "rgbd").is_dir() and ((src / "metadata").is_file() or (src / "metadata.json").is_file()):
        out["frames"] = ("record3d", src / "rgbd")
    elif (src / "rgb").is_dir() and (src / "meta.json").is_file():
        out["frames"] = ("canonical", src / "rgb")
    else:
        out["frames"] = None
    hands = None
    if (src / "data_dict.pkl").is_file():
        hands = ("egoavflow-pkl", src / "data_dict.pkl")
    elif (p := _first_existing(src, ("wilor", "wilor.npz"))) is not None:
        hands = ("wilor", p)
    elif (src / "hamer").is_dir():
        hands = ("hamer", src / "hamer")
    elif (src / "hamer.npz").is_file():
        hands = (
            "canonical" if "keypoints_3d" in _npz_keys(src / "hamer.npz") else "hamer",
            src / "hamer.npz",
        )
    out["hands"] = hands
    tracks = None
    zarrs = sorted(p for p in src.glob("*.zarr") if (p / tk.ZARR_TRACKS_KEY).exists())
    if zarrs:
        tracks = ("egoavflow-zarr", zarrs[0])
    elif (p := _first_existing(src, _DEFAULT_PATHS["tracks"]["cotracker"])) is not None:
        keys = _npz_keys(p) if p.suffix == ".npz" else {"pred_tracks"}
        tracks = ("canonical" if "tracks" in keys and "pred_tracks" not in keys else "cotracker", p)
    out["tracks"] = tracks
    traj = None
    for fmt in ("droid-pth", "aria-mps", "orb-keyframes", "tum", "mast3r", "euroc", "kitti", "matrices"):
        if (p := _first_existing(src, _DEFAULT_PATHS["trajectory"][fmt])) is not None:
            traj = (fmt, p)
            break
    if traj is None:
        zarrs = sorted(
            p
            for p in src.glob("*.zarr")
            if any((p / k).exists() for k in ("extrinsics_droid", "extrinsics_droid_all"))
        )
        traj = ("egoavflow-zarr", zarrs[0]) if zarrs else None
    if traj is None and out["frames"] is not None and out["frames"][0] == "record3d":
        traj = ("record3d", _first_existing(src, _DEFAULT_PATHS["trajectory"]["record3d"]))
    if traj is None and (p := _first_existing(src, _DEFAULT_PATHS["trajectory"]["canonical"])) is not None:
        traj = ("canonical", p)
    if traj is None and (pths := sorted(src.glob("*.pth"))):
        traj = ("droid-pth", pths[0])
    out["trajectory"] = traj
    return out


def _choose(
    kind: str, given: str | None, path: Path | None, src: Path, found: tuple[str, Path] | None
) -> tuple[str, Path, bool]:
    if given is None:
        if found is None:
            raise RawFormatError(None, str(src), kind, f"no {kind} found; name the format with --{kind}")
        fmt, p = found
        return fmt, (path or p), True
    if path is None:
        if kind == "frames":
            return given, src, False
        path = _first_existing(src, _DEFAULT_PATHS[kind][given])
        if path is None:
            names = " | ".join(_DEFAULT_PATHS[kind][given])
            raise RawFormatError(None, str(src / names), kind, f"missing file for --{kind} {given}")
    return given, path, False


def _load_T_device_cam(path: Path | None) -> np.ndarray:
    if path is None:
        raise RawFormatError(
            None,
            "closed_loop_trajectory.csv",
            "-",
            "aria-mps poses are the device's: pass --device-to-camera",
        )
    m = np.load(path) if path.suffix == ".npy" else np.asarray(json.loads(path.read_text()), dtype=np.float64)
    if np.shape(m) != (4, 4):
        raise RawFormatError(None, path.name, "-", f"shape {np.shape(m)}, expected a 4x4 T_device_cam")
    return np.asarray(m, dtype=np.float64)


def import_episode(src: str | Path, out: str | Path, options: ImportOptions | None = None) -> ImportResult:
    """Read one recording's tool outputs in ``src`` and write the canonical raw episode ``out``.

    Raises:
        RawFormatError: an input is missing, unreadable or implausible (named file, field, reason).
    """
    from lerobot_egoavflow.conversion.raw_format import META_FILE

    t0 = time.perf_counter()
    opts = options or ImportOptions()
    src, out = Path(src), Path(out)
    episode = out.name
    found = detect(src)
    chosen = {
        "frames": _choose("frames", opts.frames, None, src, found["frames"]),
        "hands": _choose("hands", opts.hands, opts.hands_path, src, found["hands"]),
        "tracks": _choose("tracks", opts.tracks, opts.tracks_path, src, found["tracks"]),
        "trajectory": _choose("trajectory", opts.trajectory, opts.trajectory_path, src, found["trajectory"]),
    }
    try:
        frames = _read_frames(chosen["frames"][0], src, opts)
        camera = frames.camera
        h_fmt, h_path, _ = chosen["hands"]
        if h_fmt in ("hamer", "wilor"):
            hands = hd.read_network_hands(h_path, h_fmt, camera, frames.indices, frames.n_source_frames)
        elif h_fmt == "egoavflow-pkl":
            hands = hd.read_egoavflow_pkl(h_path, frames.indices)
        else:
            hands = hd.read_canonical_hands(h_path, frames.indices)
        t_fmt, t_path, _ = chosen["tracks"]
        if t_fmt == "egoavflow-zarr":
            tracks_tn2, vis_tn = tk.read_egoavflow_zarr(t_path)
            res = opts.track_resolution or tk.EGOAVFLOW_TRACKING_WH
        elif t_fmt == "cotracker":
            tracks_tn2, vis_tn, video_wh = tk.read_cotracker(t_path, opts.cotracker_mode)
            res = opts.track_resolution or video_wh
            if res is None:
                raise RawFormatError(
                    None,
                    t_path.name,
                    "video_hw",
                    "CoTracker's outputs do not say which video size they were tracked at: save video_hw "
                    "with them (docs/raw_format.md) or pass --track-resolution WxH",
                )
        else:
            tracks_tn2, vis_tn, _ = tk.read_cotracker(t_path, opts.cotracker_mode)
            res = None
        if len(tracks_tn2) != frames.n_source_frames:
            raise RawFormatError(
                None,
                t_path.name,
                "frames",
                f"{len(tracks_tn2)} frames, the recording {frames.n_source_frames}",
            )
        tracks = tk.to_image_pixels(
            tracks_tn2[frames.indices], vis_tn[frames.indices], camera, t_path.name, res
        )
        traj = _read_trajectory(chosen["trajectory"][0], chosen["trajectory"][1], frames, opts)
        T_world_cam = tj.poses_at_frames(traj, frames.times_s, frames.indices, frames.fps, opts.max_gap_s)
    except RawFormatError as e:
        raise RawFormatError(episode, e.file, e.field, e.reason) from e

    task = opts.task or frames.meta.get("task")
    if not task:
        raise RawFormatError(episode, str(src), "task", "no task string in the metadata: pass --task")
    out.mkdir(parents=True, exist_ok=True)
    fr.write_frames(frames, out)
    meta = {
        "task": task,
        "fps": frames.fps,
        "camera": camera.to_dict(),
        "depth_scale": frames.depth_scale,
        "frame_timestamps_s": [float(t) for t in frames.times_s],
        "source_frame_indices": [int(i) for i in frames.indices],
        "imported_from": {k: f"{v[0]}:{v[1].name}" for k, v in chosen.items()},
    }
    if opts.gripper_threshold_m is not None:
        meta["gripper_threshold_m"] = opts.gripper_threshold_m
    (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    np.savez(
        out / "hamer.npz",
        keypoints_3d=hands.keypoints_3d.astype(np.float32),
        valid=hands.valid,
        is_right=hands.is_right,
    )
    np.savez(out / "cotracker.npz", tracks=tracks.tracks.astype(np.float32), visibility=tracks.visibility)
    from lerobot_egoavflow.geometry.se3 import matrix_to_quat_xyzw

    rows = np.concatenate([T_world_cam[:, :3, 3], matrix_to_quat_xyzw(T_world_cam[:, :3, :3])], 1)
    np.savetxt(out / "slam.txt", rows, fmt="%.9f", header="tx ty tz qx qy qz qw (camera-to-world)")
    return ImportResult(
        out=out,
        formats={k: v[0] for k, v in chosen.items()},
        detected={k: v[2] for k, v in chosen.items()},
        paths={k: v[1] for k, v in chosen.items()},
        num_frames=len(frames.indices),
        hand_refit_rms_px=hands.refit_rms_px,
        seconds=time.perf_counter() - t0,
    )


def _read_frames(fmt: str, src: Path, opts: ImportOptions) -> fr.FrameSource:
    if fmt == "timestamped":
        frames = fr.read_timestamped_frames(src, opts.start_frame, opts.fps, opts.depth_scale)
    elif fmt == "record3d":
        frames = fr.read_record3d_frames(src, opts.start_frame)
    elif fmt == "canonical":
        frames = fr.read_canonical_frames(src, opts.start_frame)
    else:
        raise RawFormatError(
            None, str(src), "frames", f"unknown format {fmt!r} (one of {sorted(fr.FRAME_FORMATS)})"
        )
    if opts.fps is not None:
        frames.fps = opts.fps
    if opts.depth_scale is not None:
        frames.depth_scale = opts.depth_scale
    return frames


def _read_trajectory(fmt: str, path: Path, frames: fr.FrameSource, opts: ImportOptions) -> tj.Trajectory:
    if fmt in ("tum", "orb-keyframes"):
        return tj.read_tum(path)
    if fmt == "mast3r":
        return tj.read_mast3r(path, frames.fps)
    if fmt == "euroc":
        return tj.read_euroc(path)
    if fmt == "kitti":
        return tj.read_kitti(path)
    if fmt == "egoavflow-zarr":
        return tj.read_egoavflow_zarr(path)
    if fmt == "droid-pth":
        return tj.read_droid_pth(path, opts.droid_stride)
    if fmt == "matrices":
        return tj.read_matrices(path, opts.trajectory_convention)
    if fmt == "aria-mps":
        return tj.read_aria_mps(path, _load_T_device_cam(opts.device_to_camera))
    if fmt == "record3d":
        return tj.read_record3d(path)
    if fmt == "canonical":
        return tj.read_canonical(path)
    raise RawFormatError(
        None, path.name, "trajectory", f"unknown format {fmt!r} (one of {sorted(tj.TRAJECTORY_FORMATS)})"
    )
