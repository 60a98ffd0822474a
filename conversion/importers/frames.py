"""Colour + depth recordings as recorders leave them -> the raw layout's numbered frames.

* ``canonical``: ``meta.json``, ``rgb/000000.png``, ``depth/000000.png`` (the raw layout itself);
* ``timestamped``: the public EgoAVFlow recorder's ``color/<timestamp>.png``, ``depth/<timestamp>.png``,
  ``K_color.txt``, ``association.txt`` (TUM ``associate.py`` lines ``t_rgb rgb_file t_depth depth_file``;
  without it, each colour frame takes the depth frame nearest in time), ``metadata.json``;
* ``record3d``: Record3D's export, ``metadata`` (JSON, K column-major, ``w``/``h``, ``dw``/``dh``,
  ``fps``), ``rgbd/<i>.jpg`` and ``rgbd/<i>.depth`` (float32 metres at ``dw x dh``, upsampled to the
  colour size by nearest neighbour, written as uint16 millimetres).

Frames are not decoded where they can be linked (same PNG/JPEG, new name); a start frame drops the
recording's warm-up (the public recorder records frames for SLAM before each demonstration).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lerobot_egoavflow.errors import RawFormatError
from lerobot_egoavflow.geometry.camera import PinholeCamera

FRAME_FORMATS = {
    "canonical": "meta.json + rgb/000000.png + depth/000000.png (the raw layout)",
    "timestamped": "color/<timestamp>.png + depth/<timestamp>.png + K_color.txt [+ association.txt, "
    "metadata.json] (the public EgoAVFlow recorder)",
    "record3d": "Record3D export: metadata + rgbd/<i>.jpg + rgbd/<i>.depth (float32 m, lower resolution)",
}
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
RECORD3D_DEPTH_SCALE = 0.001  # Record3D's float metres are written as uint16 millimetres


@dataclass
class FrameSource:
    """Where each kept frame's colour and depth come from, and the camera."""

    camera: PinholeCamera  # colour intrinsics
    fps: float  # frame rate
    depth_scale: float  # metres per depth unit of the written depth PNGs
    rgb_files: list[Path]  # per kept frame
    depth_files: list[Path]  # per kept frame (PNG uint16, or Record3D .depth)
    times_s: np.ndarray  # (T,) per kept frame, the recording's clock
    indices: np.ndarray  # (T,) per kept frame, counted from the recording's first frame
    n_source_frames: int  # frames of the whole recording (warm-up included)
    meta: dict[str, Any] = field(default_factory=dict)  # task and other keys from the recorder's metadata
    depth_wh: tuple[int, int] | None = None  # Record3D: the depth maps' size (upsampled when written)


def _fail(file: str, field: str, reason: str) -> RawFormatError:
    return RawFormatError(None, file, field, reason)


def _numbered(folder: Path, pattern: str = r"\d+") -> list[Path]:
    files = [
        p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES and re.fullmatch(pattern, p.stem)
    ]
    return sorted(files, key=lambda p: int(p.stem))


def _stamped(folder: Path) -> list[tuple[float, Path]]:
    out = []
    for p in folder.iterdir():
        if p.suffix.lower() not in _IMAGE_SUFFIXES:
            continue
        try:
            out.append((float(p.stem), p))
        except ValueError:
            raise _fail(f"{folder.name}/{p.name}", "-", "file name is not a timestamp") from None
    return sorted(out)


def _image_wh(path: Path) -> tuple[int, int]:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise _fail(f"{path.parent.name}/{path.name}", "-", "unreadable image")
    return int(img.shape[1]), int(img.shape[0])


def read_k_color(path: Path, wh: tuple[int, int]) -> PinholeCamera:
    """``K_color.txt``: a header line then the 3x3 matrix (or ``fx fy cx cy``)."""
    numbers: list[float] = []
    for line in path.read_text().splitlines():
        try:
            numbers += [float(v) for v in line.replace(",", " ").split()]
        except ValueError:
            continue  # the header
    if len(numbers) == 9:
        K = np.array(numbers).reshape(3, 3)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    elif len(numbers) == 4:
        fx, fy, cx, cy = numbers
    else:
        raise _fail(path.name, "-", f"{len(numbers)} numbers, expected a 3x3 matrix or fx fy cx cy")
    return PinholeCamera(fx, fy, cx, cy, *wh)


def read_canonical_frames(src: Path, start: int) -> FrameSource:
    from lerobot_egoavflow.conversion.raw_format import META_FILE

    try:
        meta = json.loads((src / META_FILE).read_text())
        camera = PinholeCamera.from_dict(meta["camera"])
    except (OSError, ValueError, KeyError) as e:
        raise _fail(META_FILE, "camera", f"unreadable ({e})") from e
    rgb, depth = _numbered(src / "rgb"), _numbered(src / "depth")
    if len(rgb) != len(depth):
        raise _fail("depth/", "frames", f"{len(depth)} depth frames, {len(rgb)} colour frames")
    fps = float(meta["fps"])
    n = len(rgb)
    times = np.asarray(meta.get("frame_timestamps_s", np.arange(n) / fps), dtype=np.float64)
    keep = np.arange(start, n)
    extra = {k: v for k, v in meta.items() if k not in ("camera", "fps", "depth_scale", "frame_timestamps_s")}
    return FrameSource(
        camera,
        fps,
        float(meta.get("depth_scale", 0.001)),
        [rgb[i] for i in keep],
        [depth[i] for i in keep],
        times[keep],
        keep,
        n,
        extra,
    )


def read_timestamped_frames(
    src: Path, start: int, fps: float | None, depth_scale: float | None
) -> FrameSource:
    """The public EgoAVFlow recorder's folder (timestamps in seconds as file names)."""
    meta: dict[str, Any] = {}
    if (src / "metadata.json").is_file():
        meta = json.loads((src / "metadata.json").read_text())
    colour = _stamped(src / "color")
    if not colour:
        raise _fail("color/", "-", "no colour frames")
    if (src / "association.txt").is_file():
        pairs = []
        for k, line in enumerate((src / "association.txt").read_text().splitlines()):
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            if len(parts) < 4:
                raise _fail(
                    "association.txt", f"line {k + 1}", "expected 't_rgb rgb_file t_depth depth_file'"
                )
            pairs.append((float(parts[0]), src / parts[1], src / parts[3]))
    else:
        depth = _stamped(src / "depth")
        if not depth:
            raise _fail("depth/", "-", "no depth frames")
        d_t = np.array([t for t, _ in depth])
        pairs = []
        period = np.median(np.diff([t for t, _ in colour])) if len(colour) > 1 else 1.0
        for t, p in colour:
            j = int(np.argmin(np.abs(d_t - t)))
            if abs(d_t[j] - t) > 0.5 * period:
                raise _fail(
                    f"color/{p.name}",
                    "depth",
                    f"no depth frame within half a frame period ({d_t[j] - t:+.3f} s)",
                )
            pairs.append((t, p, depth[j][1]))
    times = np.array([t for t, _, _ in pairs])
    if fps is None:
        fps = float(meta.get("fps", 0)) or float(1.0 / np.median(np.diff(times)))
    wh = _image_wh(pairs[0][1])
    if not (src / "K_color.txt").is_file():
        raise _fail("K_color.txt", "-", "missing file (the colour intrinsics)")
    camera = read_k_color(src / "K_color.txt", wh)
    if start >= len(pairs):
        raise _fail("color/", "start_frame", f"start frame {start} beyond the {len(pairs)} frames")
    keep = np.arange(start, len(pairs))
    scale = depth_scale if depth_scale is not None else float(meta.get("depth_scale", 0.001))
    extra = {k: v for k, v in meta.items() if k in ("task",)}
    return FrameSource(
        camera,
        fps,
        scale,
        [pairs[i][1] for i in keep],
        [pairs[i][2] for i in keep],
        times[keep],
        keep,
        len(pairs),
        extra,
    )


def read_record3d_frames(src: Path, start: int) -> FrameSource:
    path = src / "metadata"
    if not path.is_file():
        path = src / "metadata.json"
    try:
        meta = json.loads(path.read_text())
        K = np.asarray(meta["K"], dtype=np.float64).reshape(3, 3).T  # stored column-major
        wh = (int(meta["w"]), int(meta["h"]))
        dwh = (int(meta["dw"]), int(meta["dh"]))
        fps = float(meta["fps"])
    except KeyError as e:
        raise _fail(path.name, str(e.args[0]), "missing key") from e
    except (OSError, ValueError) as e:
        raise _fail(path.name, "-", f"unreadable ({e})") from e
    rgb = _numbered(src / "rgbd")
    depth = [src / "rgbd" / f"{p.stem}.depth" for p in rgb]
    missing = [p.name for p in depth if not p.is_file()]
    if missing:
        raise _fail(f"rgbd/{missing[0]}", "-", f"missing depth file ({len(missing)} missing)")
    n = len(rgb)
    keep = np.arange(start, n)
    camera = PinholeCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], *wh)
    return FrameSource(
        camera,
        fps,
        RECORD3D_DEPTH_SCALE,
        [rgb[i] for i in keep],
        [depth[i] for i in keep],
        keep / fps,
        keep,
        n,
        {},
        dwh,
    )


def read_record3d_depth(path: Path, dwh: tuple[int, int]) -> np.ndarray:
    """One ``.depth`` file: float32 metres, raw or lzfse-compressed (needs the ``liblzfse`` package)."""
    data = path.read_bytes()
    n = dwh[0] * dwh[1] * 4
    if len(data) != n:
        try:
            import liblzfse
        except ImportError:
            raise _fail(
                f"rgbd/{path.name}", "-", "compressed depth: install liblzfse (pip install pyliblzfse)"
            ) from None
        data = liblzfse.decompress(data)
    if len(data) != n:
        raise _fail(f"rgbd/{path.name}", "-", f"{len(data)} bytes, expected {n} ({dwh[0]}x{dwh[1]} float32)")
    return np.frombuffer(data, dtype=np.float32).reshape(dwh[1], dwh[0])


def _place(src: Path, dst: Path) -> None:
    """Hard-link ``src`` to ``dst`` (a copy across file systems)."""
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def write_frames(frames: FrameSource, out: Path) -> None:
    """``rgb/%06d`` and ``depth/%06d.png`` in ``out`` (linked where the source files can be kept)."""
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    for t, (rgb, depth) in enumerate(zip(frames.rgb_files, frames.depth_files, strict=True)):
        suffix = ".jpg" if rgb.suffix.lower() in (".jpg", ".jpeg") else ".png"
        _place(rgb, out / "rgb" / f"{t:06d}{suffix}")
        if frames.depth_wh is None:
            _place(depth, out / "depth" / f"{t:06d}.png")
            continue
        metres = read_record3d_depth(depth, frames.depth_wh)
        up = cv2.resize(metres, (frames.camera.width, frames.camera.height), interpolation=cv2.INTER_NEAREST)
        mm = np.where(np.isfinite(up) & (up > 0), np.rint(up / RECORD3D_DEPTH_SCALE), 0)
        cv2.imwrite(str(out / "depth" / f"{t:06d}.png"), np.clip(mm, 0, 65535).astype(np.uint16))
