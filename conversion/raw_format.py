"""The raw episode layout: what the recording tools leave on disk (documented in ``docs/raw_format.md``).

::

    RAW/
      board.json                 ChArUco board (BoardSpec)
      <episode>/
        meta.json                task, fps, camera intrinsics, depth_scale
        rgb.mp4 | rgb/000000.png colour frames
        depth/000000.png         uint16 depth aligned to colour, 0 = no measurement
        hamer.npz | hamer/       hand keypoints (camera frame) or HaMeR's native outputs
        cotracker.npz | .pt      2D tracks and visibility
        slam.txt | slam.npy      DROID-SLAM camera-to-world trajectory (or TUM text)

:func:`read_raw_episode` validates everything and raises :class:`RawFormatError` naming the episode,
the file, the field and the reason; :func:`write_raw_episode` writes the canonical variant.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image

from lerobot_egoavflow.board import BOARD_FILE, BoardSpec
from lerobot_egoavflow.errors import RawFormatError
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.se3 import make_transform, matrix_to_quat_xyzw, quat_xyzw_to_matrix

N_HAND_KEYPOINTS = 21  # OpenPose hand order (HaMeR's output)
# CoTracker thresholds its visibility at 0.9 in offline mode; float visibilities are cut the same way.
COTRACKER_VISIBILITY_THRESHOLD = 0.9
META_FILE = "meta.json"
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_NOT_DECODED = np.array([167, 61, 229])  # first-pixel marker of a frame not decoded (see decode_into)


def write_board(raw_dir: str | Path, board: BoardSpec) -> Path:
    path = Path(raw_dir) / BOARD_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(board.to_dict(), indent=2) + "\n")
    return path


def read_board(raw_dir: str | Path) -> BoardSpec:
    path = Path(raw_dir) / BOARD_FILE
    if not path.is_file():
        raise RawFormatError(None, str(path), "-", "missing file (the ChArUco board description)")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RawFormatError(None, str(path), "-", f"not valid JSON ({e})") from e
    if not isinstance(d, dict):
        raise RawFormatError(None, str(path), "-", "must be a JSON object")
    try:
        return BoardSpec.from_dict(d, file=str(path))
    except TypeError as e:
        raise RawFormatError(None, str(path), "-", str(e)) from e


@dataclass
class RawEpisode:
    """One recording with the outputs of HaMeR, CoTracker and DROID-SLAM, all ``T`` frames long."""

    task: str  # language description of the task
    fps: float  # recording frame rate
    camera: PinholeCamera  # colour intrinsics (depth is aligned to colour)
    depth_scale: float  # metres per depth unit (0.001 for the D435)
    rgb: np.ndarray  # (T, H, W, 3) uint8
    depth: np.ndarray  # (T, H, W) uint16, 0 = no measurement
    keypoints_3d: np.ndarray  # (T, 21, 3) hand keypoints in the camera frame, metres, OpenPose order
    hand_valid: np.ndarray  # (T,) bool, a hand was detected
    is_right: np.ndarray  # (T,) bool, the detected hand is a right hand
    tracks: np.ndarray  # (T, N, 2) tracked pixels (u, v)
    visibility: np.ndarray  # (T, N) bool, tracker visibility
    T_world_cam: np.ndarray  # (T, 4, 4) SLAM camera-to-world poses (scale possibly not metric)
    name: str = ""  # episode folder name
    gripper_threshold_m: float | None = None  # per-episode override of the gripper closing threshold
    meta_extra: dict[str, Any] = field(default_factory=dict)  # other keys found in meta.json

    @property
    def num_frames(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.tracks.shape[1])

    def depth_m(self) -> np.ndarray:
        """Depth in metres as float32, 0 where there is no measurement (one pass, no uint16 -> float copy)."""
        return np.multiply(self.depth, np.float32(self.depth_scale), dtype=np.float32)


# ---------------------------------------------------------------------------------------------- reading


def list_episode_dirs(raw_dir: str | Path) -> list[Path]:
    """Episode folders of a raw directory (every sub-folder not starting with '.' or '_'), sorted by name."""
    raw = Path(raw_dir)
    if not raw.exists():
        raise RawFormatError(None, str(raw), "-", "raw directory does not exist")
    if not raw.is_dir():
        raise RawFormatError(None, str(raw), "-", "is a file, not the raw directory")
    return sorted(p for p in raw.iterdir() if p.is_dir() and not p.name.startswith((".", "_")))


def broken_episode_links(raw_dir: str | Path) -> list[RawFormatError]:
    """One error per symbolic link in the raw directory whose target does not exist.

    Such a link is most likely an episode stored on a disk that is not mounted: it is reported rather
    than left out without a word, as a plain file would be.
    """
    errors = []
    for p in sorted(Path(raw_dir).iterdir()):
        if p.is_symlink() and not p.exists() and not p.name.startswith((".", "_")):
            errors.append(RawFormatError(p.name, p.name, "-", f"broken symbolic link (to {os.readlink(p)})"))
    return errors


class _Reader:
    """Reads one episode folder, turning every problem into a RawFormatError."""

    def __init__(self, episode_dir: Path, threads: int = 1):
        self.dir = episode_dir
        self.name = episode_dir.name
        self.threads = max(1, threads)

    def load_frames(
        self,
        folder: str,
        files: list[Path],
        flags: int,
        frame_shape: tuple[int, ...],
        dtype,
        check: Callable[[np.ndarray, str], None],
    ) -> np.ndarray:
        """Decode ``files`` straight into one ``(T, *frame_shape)`` array, on ``threads`` threads
        (OpenCV's decoders release the GIL).

        Each image is decoded into its own row of the array (``cv2.imread``'s ``dst``): no per-frame
        image is allocated and copied, which costs as much as the PNG decoding itself once an episode's
        frames no longer fit the allocator's reusable memory. ``check(img, file)`` raises the error of
        an image that does not fit its row.
        """
        out = np.empty((len(files), *frame_shape), dtype=dtype)

        def put(i: int) -> None:
            self.decode_into(f"{folder}/{files[i].name}", files[i], flags, out[i], check)

        if self.threads == 1 or len(files) < 2:
            for i in range(len(files)):
                put(i)
        else:
            with ThreadPoolExecutor(self.threads) as pool:
                list(pool.map(put, range(len(files))))
        return out

    def decode_into(
        self, file: str, path: Path, flags: int, dst: np.ndarray, check: Callable[[np.ndarray, str], None]
    ) -> None:
        """``cv2.imread(path, dst)``, each failure turned into one RawFormatError naming the file.

        With ``dst``, OpenCV raises on a size or type other than ``dst``'s, but leaves ``dst`` as it was,
        without a sign, for some unreadable files (no decoder, a truncated header). So the first pixel is
        set to an improbable value first; when it is still there, the file is decoded again on its own,
        which tells a failure from an image that happens to start with that value. ``check`` says what
        is wrong with an image that does not fit ``dst``.
        """
        first = dst.reshape(-1)[: dst.shape[2] if dst.ndim == 3 else 1]
        first[:] = _NOT_DECODED[: first.size]
        try:
            cv2.imread(str(path), dst, flags)
            fits = True
        except cv2.error:
            fits = False
        if fits and not np.array_equal(first, _NOT_DECODED[: first.size]):
            self.verify_image(file, path)
            return
        img = cv2.imread(str(path), flags)
        if img is None:
            raise self.fail(file, "-", "unreadable image")
        check(img, file)
        if img.shape != dst.shape or img.dtype != dst.dtype:
            raise self.fail(
                file, "-", f"decoded as {img.dtype} {img.shape}, expected {dst.dtype} {dst.shape}"
            )
        self.verify_image(file, path)
        dst[...] = img

    def verify_image(self, file: str, path: Path) -> None:
        """Fail on a damaged image file that OpenCV decoded in part.

        ``cv2.imread`` into ``dst`` returns what libpng or libjpeg could read of a truncated or corrupt
        file and only logs the error. Pillow checks it instead: a PNG's chunk CRCs and its end
        (``verify()``, no decompression), a JPEG by decoding it in full (``load()``, which fails on a
        truncated file; JPEG has no checksum, so a flipped bit that still decodes cannot be found).
        """
        try:
            with Image.open(path) as img:
                if img.format == "PNG":
                    img.verify()
                else:
                    img.load()
        except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
            raise self.fail(file, "-", f"corrupt or truncated image ({e})") from e

    def fail(self, file: str, field: str, reason: str) -> RawFormatError:
        return RawFormatError(self.name, file, field, reason)

    def require_one(self, *names: str) -> Path:
        for n in names:
            if (self.dir / n).exists():
                return self.dir / n
        raise self.fail(" | ".join(names), "-", "missing file")

    # -- meta.json
    def meta(self) -> dict[str, Any]:
        path = self.dir / META_FILE
        if not path.is_file():
            raise self.fail(META_FILE, "-", "missing file")
        try:
            meta = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise self.fail(META_FILE, "-", f"not valid JSON ({e})") from e
        if not isinstance(meta, dict):
            raise self.fail(META_FILE, "-", "must be a JSON object")
        for key in ("task", "fps", "camera"):
            if key not in meta:
                raise self.fail(META_FILE, key, "missing key")
        if not isinstance(meta["task"], str) or not meta["task"].strip():
            raise self.fail(META_FILE, "task", "must be a non-empty string")
        for key in ("fps", "depth_scale"):
            value = meta.get(key, 0.001)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise self.fail(META_FILE, key, f"must be a number, got {value!r}")
            if value <= 0:
                raise self.fail(META_FILE, key, f"must be positive, got {value!r}")
        cam = meta["camera"]
        if not isinstance(cam, dict):
            raise self.fail(META_FILE, "camera", "must be an object with fx, fy, cx, cy, width, height")
        try:
            camera = PinholeCamera.from_dict(cam)
        except (KeyError, TypeError, ValueError) as e:
            raise self.fail(META_FILE, "camera", str(e)) from e
        values = [camera.fx, camera.fy, camera.cx, camera.cy]
        if not all(math.isfinite(v) for v in values) or camera.fx <= 0 or camera.fy <= 0:
            raise self.fail(META_FILE, "camera", f"invalid intrinsics {cam}")
        if camera.width <= 0 or camera.height <= 0:
            raise self.fail(META_FILE, "camera", f"invalid image size {camera.width}x{camera.height}")
        threshold = meta.get("gripper_threshold_m")
        if threshold is not None and (
            not isinstance(threshold, int | float) or not math.isfinite(threshold) or threshold <= 0
        ):
            raise self.fail(META_FILE, "gripper_threshold_m", f"must be a positive number, got {threshold!r}")
        meta["_camera"] = camera
        return meta

    # -- images
    def frame_files(self, folder: Path) -> list[Path]:
        files = [p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES]
        numbered = []
        for p in files:
            if not re.fullmatch(r"\d+", p.stem):
                raise self.fail(f"{folder.name}/{p.name}", "-", "frame files must be named by frame number")
            numbered.append((int(p.stem), p))
        numbered.sort()
        if not numbered:
            raise self.fail(f"{folder.name}/", "-", "no frames found")
        for expected, (index, p) in enumerate(numbered):
            if index != expected:
                missing = f"{folder.name}/{expected:06d}{p.suffix}"
                raise self.fail(missing, "-", f"missing frame {expected} (frames must be numbered from 0)")
        return [p for _, p in numbered]

    def rgb(self, camera: PinholeCamera) -> np.ndarray:
        path = self.require_one("rgb.mp4", "rgb")
        if path.is_dir():
            # Decoded as RGB by the codec (no BGR -> RGB pass over the frame afterwards).
            shape = (camera.height, camera.width, 3)
            files = self.frame_files(path)

            def check(img: np.ndarray, file: str) -> None:
                self.check_size(img, camera, file)

            return self.load_frames("rgb", files, cv2.IMREAD_COLOR_RGB, shape, np.uint8, check)
        return self.decode_video(path, camera)

    def decode_video(self, path: Path, camera: PinholeCamera) -> np.ndarray:
        """Every frame of ``rgb.mp4``, failing on a frame the decoder could not decode cleanly.

        FFmpeg conceals damaged frames (it fills them from their neighbours) and only logs the error,
        so its error-level log lines are captured (from all threads: the frame threads decode) and a
        frame flagged corrupt, or fewer frames than the container declares, fail the file. A damaged
        bit stream that still parses (H.264 carries no checksum) cannot be told from a clean one.
        """
        import av
        import av.logging

        frames = []
        level = av.logging.get_level()
        av.logging.set_level(av.logging.ERROR)
        try:
            with av.logging.Capture(local=False) as logs, av.open(str(path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                declared = int(stream.frames or 0)
                for frame in container.decode(stream):
                    if frame.is_corrupt:
                        raise self.fail(path.name, "-", f"frame {len(frames)} is corrupt")
                    frames.append(self.check_size(frame.to_ndarray(format="rgb24"), camera, path.name))
        except (av.error.FFmpegError, IndexError) as e:
            raise self.fail(path.name, "-", f"unreadable video ({e})") from e
        finally:
            av.logging.set_level(level)
        errors = [msg.strip() for lvl, _, msg in logs if lvl <= av.logging.ERROR]
        if errors:
            raise self.fail(path.name, "-", f"corrupt video ({len(errors)} decoder errors: {errors[0]})")
        if not frames:
            raise self.fail(path.name, "-", "video has no frames")
        if declared and len(frames) != declared:
            raise self.fail(path.name, "-", f"{len(frames)} frames decoded, the file declares {declared}")
        return np.stack(frames)

    def check_size(self, img: np.ndarray, camera: PinholeCamera, file: str) -> np.ndarray:
        if img.shape[:2] != (camera.height, camera.width):
            raise self.fail(
                file,
                "-",
                f"image is {img.shape[1]}x{img.shape[0]}, "
                f"meta.json camera says {camera.width}x{camera.height}",
            )
        return img

    def depth(self, camera: PinholeCamera) -> np.ndarray:
        folder = self.dir / "depth"
        if not folder.is_dir():
            raise self.fail("depth/", "-", "missing folder")

        def check(img: np.ndarray, file: str) -> None:
            if img.dtype != np.uint16 or img.ndim != 2:
                raise self.fail(
                    file, "-", f"depth must be single-channel uint16, got {img.dtype} {img.shape}"
                )
            self.check_size(img, camera, file)

        shape = (camera.height, camera.width)
        files = self.frame_files(folder)
        depth = self.load_frames("depth", files, cv2.IMREAD_UNCHANGED, shape, np.uint16, check)
        if not depth.any():
            raise self.fail("depth/", "-", "all depth images are zero (no measurement at all)")
        return depth

    # -- arrays
    def load_arrays(self, path: Path) -> dict[str, np.ndarray]:
        try:
            if path.suffix == ".pt":
                import torch

                data = torch.load(path, map_location="cpu", weights_only=True)
                if not isinstance(data, dict):
                    raise self.fail(path.name, "-", "must hold a dict of tensors")
                return {k: np.asarray(v.numpy() if hasattr(v, "numpy") else v) for k, v in data.items()}
            if path.suffix == ".npy":
                return {"trajectory": np.load(path, allow_pickle=False)}
            with np.load(path, allow_pickle=False) as npz:
                return {k: npz[k] for k in npz.files}
        except RawFormatError:
            raise
        except Exception as e:  # numpy/zip/torch raise many types for damaged files
            raise self.fail(path.name, "-", f"unreadable ({type(e).__name__}: {e})") from e

    def get(self, arrays: dict[str, np.ndarray], file: str, *keys: str) -> np.ndarray:
        for k in keys:
            if k in arrays:
                return arrays[k]
        raise self.fail(file, " | ".join(keys), f"missing array (found {sorted(arrays)})")

    def finite(self, a: np.ndarray, file: str, field: str, rows: np.ndarray | None = None) -> None:
        if not np.issubdtype(a.dtype, np.number) and a.dtype != bool:
            raise self.fail(file, field, f"must be numeric, got dtype {a.dtype}")
        checked = a if rows is None else a[rows]
        bad = ~np.isfinite(checked.astype(np.float64))
        if bad.any():
            frame = (
                int(np.argwhere(bad)[0][0])
                if rows is None
                else int(np.flatnonzero(rows)[np.argwhere(bad)[0][0]])
            )
            raise self.fail(file, field, f"{int(bad.sum())} NaN or inf values (first at frame {frame})")

    def hands(self, n_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if (self.dir / "hamer").is_dir() and not (self.dir / "hamer.npz").exists():
            return self.hands_per_frame(self.dir / "hamer", n_frames)
        path = self.require_one("hamer.npz", "hamer")
        arrays = self.load_arrays(path)
        if "keypoints_3d" in arrays:
            kp = arrays["keypoints_3d"].astype(np.float64)
            is_right = np.asarray(self.get(arrays, path.name, "is_right")).astype(bool)
            valid = arrays.get("valid")
        else:
            kp = self.get(arrays, path.name, "keypoints_3d", "pred_keypoints_3d").astype(np.float64)
            cam_t = self.get(arrays, path.name, "pred_cam_t_full").astype(np.float64)
            is_right = np.asarray(self.get(arrays, path.name, "is_right")).astype(bool)
            if cam_t.shape != (kp.shape[0], 3):
                raise self.fail(
                    path.name, "pred_cam_t_full", f"shape {cam_t.shape}, expected ({kp.shape[0]}, 3)"
                )
            valid = arrays.get("valid")
            kp = _hamer_to_camera(kp, cam_t, is_right)
        if kp.ndim != 3 or kp.shape[1:] != (N_HAND_KEYPOINTS, 3):
            raise self.fail(path.name, "keypoints_3d", f"shape {kp.shape}, expected (T, 21, 3)")
        T = kp.shape[0]
        if valid is None:
            valid = np.isfinite(kp).all(axis=(1, 2)) & (np.abs(kp).sum(axis=(1, 2)) > 0)
        valid = np.asarray(valid).astype(bool).reshape(-1)
        if valid.shape != (T,) or is_right.reshape(-1).shape != (T,):
            raise self.fail(
                path.name, "valid/is_right", f"shapes {valid.shape}/{is_right.shape}, expected ({T},)"
            )
        self.finite(kp, path.name, "keypoints_3d", rows=valid)
        if not valid.any():
            raise self.fail(path.name, "valid", "no frame has a hand detection")
        kp[~valid] = 0.0
        return kp, valid, is_right.reshape(-1)

    def hands_per_frame(self, folder: Path, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``hamer/000000.npz`` per frame (a missing file means no detection in that frame)."""
        files = {int(p.stem): p for p in folder.glob("*.npz") if re.fullmatch(r"\d+", p.stem)}
        kp = np.zeros((n, N_HAND_KEYPOINTS, 3))
        valid = np.zeros(n, dtype=bool)
        is_right = np.zeros(n, dtype=bool)
        for t, p in sorted(files.items()):
            if t >= n:
                raise self.fail(f"hamer/{p.name}", "-", f"frame {t} beyond the {n} colour frames")
            a = self.load_arrays(p)
            k = (
                self.get(a, f"hamer/{p.name}", "pred_keypoints_3d")
                .astype(np.float64)
                .reshape(-1, N_HAND_KEYPOINTS, 3)
            )
            c = self.get(a, f"hamer/{p.name}", "pred_cam_t_full").astype(np.float64).reshape(-1, 3)
            r = np.asarray(self.get(a, f"hamer/{p.name}", "is_right")).astype(bool).reshape(-1)
            if not (len(k) == len(c) == len(r)):
                raise self.fail(
                    f"hamer/{p.name}", "-", "pred_keypoints_3d, pred_cam_t_full, is_right disagree"
                )
            if len(k) == 0:
                continue
            pick = int(np.argmax(r)) if r.any() else 0  # the first right hand, else the first hand
            kp[t] = _hamer_to_camera(k[pick : pick + 1], c[pick : pick + 1], r[pick : pick + 1])[0]
            self.finite(kp[t], f"hamer/{p.name}", "pred_keypoints_3d")
            valid[t], is_right[t] = True, r[pick]
        if not valid.any():
            raise self.fail("hamer/", "-", "no frame has a hand detection")
        return kp, valid, is_right

    def tracks(self) -> tuple[np.ndarray, np.ndarray]:
        path = self.require_one("cotracker.npz", "cotracker.pt")
        arrays = self.load_arrays(path)
        tracks = np.asarray(self.get(arrays, path.name, "tracks", "pred_tracks"), dtype=np.float64)
        vis = np.asarray(self.get(arrays, path.name, "visibility", "pred_visibility"))
        if tracks.ndim == 4:
            if tracks.shape[0] != 1:
                raise self.fail(path.name, "tracks", f"batch of {tracks.shape[0]} videos, expected 1")
            tracks = tracks[0]
        if vis.ndim == 4 and vis.shape[-1] == 1:  # some CoTracker versions keep a trailing axis
            vis = vis[..., 0]
        if vis.ndim == 3:
            if vis.shape[0] != 1:
                raise self.fail(path.name, "visibility", f"batch of {vis.shape[0]} videos, expected 1")
            vis = vis[0]
        if tracks.ndim != 3 or tracks.shape[-1] != 2:
            raise self.fail(path.name, "tracks", f"shape {tracks.shape}, expected (T, N, 2) or (1, T, N, 2)")
        if vis.shape != tracks.shape[:2]:
            raise self.fail(path.name, "visibility", f"shape {vis.shape}, expected {tracks.shape[:2]}")
        if tracks.shape[1] == 0:
            raise self.fail(path.name, "tracks", "no query points")
        self.finite(tracks, path.name, "tracks")
        if vis.dtype != bool:
            self.finite(vis, path.name, "visibility")
            vis = vis > COTRACKER_VISIBILITY_THRESHOLD if np.issubdtype(vis.dtype, np.floating) else vis != 0
        return tracks, vis

    def trajectory(self) -> np.ndarray:
        path = self.require_one("slam.txt", "slam.npy")
        if path.suffix == ".npy":
            traj = np.asarray(self.load_arrays(path)["trajectory"], dtype=np.float64)
        else:
            try:
                traj = np.loadtxt(path, comments="#", ndmin=2, dtype=np.float64)
            except ValueError as e:
                raise self.fail(path.name, "-", f"unreadable numbers ({e})") from e
        if traj.ndim != 2 or traj.shape[1] not in (7, 8):
            raise self.fail(
                path.name, "-", f"shape {traj.shape}, expected (T, 7) tx ty tz qx qy qz qw or TUM (T, 8)"
            )
        if traj.shape[1] == 8:
            stamps = traj[:, 0]
            if np.any(np.diff(stamps) <= 0):
                raise self.fail(path.name, "timestamp", "timestamps must increase")
            traj = traj[:, 1:]
        self.finite(traj, path.name, "pose")
        qnorm = np.linalg.norm(traj[:, 3:7], axis=1)
        if np.any(qnorm < 1e-6):
            raise self.fail(
                path.name, "quaternion", f"zero quaternion at frame {int(np.argmax(qnorm < 1e-6))}"
            )
        return make_transform(quat_xyzw_to_matrix(traj[:, 3:7]), traj[:, :3])


def probe_raw_episode(episode_dir: str | Path) -> tuple[float, PinholeCamera, int]:
    """``(fps, camera, number of tracked points)`` from meta.json and the tracks, without reading images."""
    reader = _Reader(Path(episode_dir))
    meta = reader.meta()
    tracks, _ = reader.tracks()
    return float(meta["fps"]), meta["_camera"], int(tracks.shape[1])


def _hamer_to_camera(kp_k213: np.ndarray, cam_t_k3: np.ndarray, is_right_k: np.ndarray) -> np.ndarray:
    """HaMeR's right-hand-model keypoints to camera-frame keypoints: mirror left hands in x, add cam_t."""
    sign = np.where(np.asarray(is_right_k, dtype=bool), 1.0, -1.0)
    kp = np.array(kp_k213, dtype=np.float64)
    kp[..., 0] *= sign[:, None]
    return kp + cam_t_k3[:, None, :]


def read_raw_episode(episode_dir: str | Path, threads: int = 1) -> RawEpisode:
    """Read and validate one episode folder (image files are decoded on ``threads`` threads).

    Raises:
        RawFormatError: a file is missing or unreadable, an array has the wrong shape, NaN or inf,
            frame counts disagree between rgb, depth, hands, tracks and trajectory, or the depth is all zero.
    """
    reader = _Reader(Path(episode_dir), threads)
    if not reader.dir.is_dir():
        raise reader.fail(str(reader.dir), "-", "episode folder does not exist")
    meta = reader.meta()
    camera: PinholeCamera = meta["_camera"]
    rgb = reader.rgb(camera)
    T = rgb.shape[0]
    depth = reader.depth(camera)
    kp, valid, is_right = reader.hands(T)
    tracks, vis = reader.tracks()
    T_world_cam = reader.trajectory()
    counts = {
        "rgb": T,
        "depth/": depth.shape[0],
        "hamer": kp.shape[0],
        "cotracker": tracks.shape[0],
        "slam": T_world_cam.shape[0],
    }
    for file, n in counts.items():
        if n != T:
            summary = ", ".join(f"{k} {v}" for k, v in counts.items())
            raise reader.fail(file, "frames", f"has {n} frames, the colour stream {T} ({summary})")
    known = {"task", "fps", "camera", "depth_scale", "gripper_threshold_m", "_camera"}
    return RawEpisode(
        task=meta["task"].strip(),
        fps=float(meta["fps"]),
        camera=camera,
        depth_scale=float(meta.get("depth_scale", 0.001)),
        rgb=rgb,
        depth=depth,
        keypoints_3d=kp,
        hand_valid=valid,
        is_right=is_right,
        tracks=tracks,
        visibility=vis,
        T_world_cam=T_world_cam,
        name=reader.name,
        gripper_threshold_m=meta.get("gripper_threshold_m"),
        meta_extra={k: v for k, v in meta.items() if k not in known},
    )


# ---------------------------------------------------------------------------------------------- writing


def write_raw_episode(episode_dir: str | Path, episode: RawEpisode, rgb_format: str = "png") -> Path:
    """Write ``episode`` in the canonical layout (``rgb/*.png`` or ``rgb.mp4``, ``hamer.npz``, ...)."""
    if rgb_format not in ("png", "mp4"):
        raise ValueError(f"rgb_format must be 'png' or 'mp4', got {rgb_format!r}")
    out = Path(episode_dir)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    meta: dict[str, Any] = {
        "task": episode.task,
        "fps": episode.fps,
        "camera": episode.camera.to_dict(),
        "depth_scale": episode.depth_scale,
        **episode.meta_extra,
    }
    if episode.gripper_threshold_m is not None:
        meta["gripper_threshold_m"] = episode.gripper_threshold_m
    (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    if rgb_format == "png":
        (out / "rgb").mkdir(exist_ok=True)
        for t, img in enumerate(episode.rgb):
            cv2.imwrite(str(out / "rgb" / f"{t:06d}.png"), img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        _encode_mp4(out / "rgb.mp4", episode.rgb, episode.fps)
    for t, d in enumerate(episode.depth):
        cv2.imwrite(
            str(out / "depth" / f"{t:06d}.png"), d.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 1]
        )
    np.savez(
        out / "hamer.npz",
        keypoints_3d=episode.keypoints_3d.astype(np.float32),
        valid=episode.hand_valid.astype(bool),
        is_right=episode.is_right.astype(bool),
    )
    np.savez(out / "cotracker.npz", tracks=episode.tracks.astype(np.float32), visibility=episode.visibility)
    traj = np.concatenate(
        [episode.T_world_cam[:, :3, 3], matrix_to_quat_xyzw(episode.T_world_cam[:, :3, :3])], 1
    )
    np.savetxt(out / "slam.txt", traj, fmt="%.9f", header="tx ty tz qx qy qz qw (camera-to-world)")
    return out


def _encode_mp4(path: Path, rgb_thw3: np.ndarray, fps: float) -> None:
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height = rgb_thw3.shape[2], rgb_thw3.shape[1]
        stream.pix_fmt = "yuv444p"
        stream.options = {"crf": "4", "preset": "veryfast"}
        for img in rgb_thw3:
            container.mux(
                stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24"))
            )
        container.mux(stream.encode(None))
