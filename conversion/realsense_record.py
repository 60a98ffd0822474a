"""``egoavflow-record``: egocentric RGB-D from a RealSense (or a recording of one) into a raw episode.

::

    egoavflow-record --out RAW/EPISODE --task "pick up the cube" [--duration 60] [--frames N]
                     [--width 640 --height 480 --fps 30] [--serial SN] [--from-file rec.db3|rec.bag]

Depth is aligned to colour with ``rs.align``; the colour intrinsics and the depth scale are read
from the device (or the recording), each frame's colour timestamp is kept (``meta.json``
``frame_timestamps_s``, seconds of the device clock). ``--from-file`` plays a ROS bag or the rosbag2
``.db3`` that librealsense 2.59 writes, frame by frame (not in real time). Ctrl-C stops after the
frame being written: the episode then holds every complete frame and its ``meta.json``. The hands,
tracks and trajectory are added by running the tools on the episode (``docs/raw_format.md``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lerobot_egoavflow.geometry.camera import PinholeCamera

from .raw_format import META_FILE


@dataclass
class RecordOptions:
    out: Path  # episode folder to write
    task: str  # task string for meta.json
    from_file: Path | None = None  # play this recording instead of a live camera
    real_time: bool = False  # from_file: play at the recorded pace (as a live camera delivers frames)
    frames: int | None = None  # stop after this many frames (None: until the end / duration / Ctrl-C)
    duration_s: float | None = None  # stop after this many seconds of recording time
    width: int = 640  # live colour and depth stream size
    height: int = 480
    fps: int = 30  # live stream rate
    serial: str | None = None  # live: the camera's serial number (None: the first one)
    progress: bool = True  # tqdm progress bar
    timeout_ms: int = 5000  # wait for a frame at most this long


@dataclass
class RecordResult:
    out: Path
    num_frames: int  # complete colour + depth frames written
    camera: PinholeCamera
    depth_scale: float
    interrupted: bool  # stopped by Ctrl-C
    frame_numbers: list[int] = field(default_factory=list)  # the colour frames' numbers (device counter)


def _require_rs():
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise SystemExit(
            "egoavflow-record needs pyrealsense2: pip install 'lerobot_policy_egoavflow[realsense]'"
        ) from e
    return rs


def record(opts: RecordOptions) -> RecordResult:
    """Record one episode (see the module docstring); returns what was written."""
    from tqdm.auto import tqdm

    rs = _require_rs()
    out = Path(opts.out)
    if (out / META_FILE).exists():
        raise FileExistsError(f"{out} already holds an episode ({META_FILE}); choose another --out")
    cfg = rs.config()
    if opts.from_file is not None:
        if not Path(opts.from_file).is_file():
            raise FileNotFoundError(f"{opts.from_file}: no such recording")
        cfg.enable_device_from_file(str(opts.from_file), repeat_playback=False)
    else:
        if opts.serial:
            cfg.enable_device(opts.serial)
        cfg.enable_stream(rs.stream.depth, opts.width, opts.height, rs.format.z16, opts.fps)
        cfg.enable_stream(rs.stream.color, opts.width, opts.height, rs.format.rgb8, opts.fps)
    pipeline = rs.pipeline()
    profile = pipeline.start(cfg)
    device = profile.get_device()
    if opts.from_file is not None:
        device.as_playback().set_real_time(opts.real_time)
    colour = profile.get_stream(rs.stream.color).as_video_stream_profile()
    intr = colour.get_intrinsics()
    camera = PinholeCamera(intr.fx, intr.fy, intr.ppx, intr.ppy, intr.width, intr.height)
    depth_scale = float(device.first_depth_sensor().get_depth_scale())
    fps = float(colour.fps())
    align = rs.align(rs.stream.color)

    stop = {"now": False}
    previous = signal.getsignal(signal.SIGINT)

    def on_sigint(signum, frame):  # finish the frame being written, then stop
        stop["now"] = True

    signal.signal(signal.SIGINT, on_sigint)
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    stamps: list[float] = []
    numbers: list[int] = []
    bar = tqdm(total=opts.frames, desc="recording", unit="fr", disable=not opts.progress)
    try:
        while not stop["now"] and (opts.frames is None or len(stamps) < opts.frames):
            ok, frames = pipeline.try_wait_for_frames(opts.timeout_ms)
            if not ok:
                if opts.from_file is not None:
                    break  # end of the recording
                raise RuntimeError(f"no frame from the camera within {opts.timeout_ms} ms")
            frames = align.process(frames)
            c, d = frames.get_color_frame(), frames.get_depth_frame()
            if not c or not d:
                continue
            t_s = c.get_timestamp() / 1000.0
            if opts.duration_s is not None and stamps and t_s - stamps[0] > opts.duration_s:
                break
            rgb = np.asanyarray(c.get_data())
            depth = np.asanyarray(d.get_data())
            if rgb.shape[:2] != (camera.height, camera.width) or depth.shape != rgb.shape[:2]:
                raise RuntimeError(f"frame sizes {rgb.shape} / {depth.shape} differ from the colour stream's")
            i = len(stamps)
            # Colour arrives as rgb8 (bgr8 from some devices); PNGs are written BGR as OpenCV expects.
            bgr = rgb if c.get_profile().format() == rs.format.bgr8 else np.ascontiguousarray(rgb[..., ::-1])
            cv2.imwrite(str(out / "rgb" / f"{i:06d}.png"), bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            cv2.imwrite(str(out / "depth" / f"{i:06d}.png"), depth, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            stamps.append(t_s)
            numbers.append(int(c.get_frame_number()))
            bar.update(1)
    finally:
        bar.close()
        pipeline.stop()
        signal.signal(signal.SIGINT, previous)
        _write_meta(out, opts, camera, depth_scale, fps, stamps, numbers, device, rs)
    return RecordResult(out, len(stamps), camera, depth_scale, stop["now"], numbers)


def _write_meta(out, opts, camera, depth_scale, fps, stamps, numbers, device, rs) -> None:
    # Frames beyond the last complete one (both files written) are removed: a stop mid-frame leaves none.
    for sub in ("rgb", "depth"):
        for p in (out / sub).glob("*.png"):
            if int(p.stem) >= len(stamps):
                p.unlink()
    info: dict[str, Any] = {}
    for key in ("name", "serial_number", "firmware_version"):
        option = getattr(rs.camera_info, key)
        if device.supports(option):
            info[key] = device.get_info(option)
    meta = {
        "task": opts.task,
        "fps": fps,
        "camera": camera.to_dict(),
        "depth_scale": depth_scale,
        "frame_timestamps_s": stamps,
        "frame_numbers": numbers,
        "recorded_with": {"device": info, "from_file": str(opts.from_file) if opts.from_file else None},
    }
    tmp = out / f".{META_FILE}.tmp"
    tmp.write_text(json.dumps(meta, indent=2) + "\n")
    tmp.replace(out / META_FILE)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="egoavflow-record",
        description="Record egocentric RGB-D from a RealSense (depth aligned to colour) into a raw episode.",
    )
    p.add_argument("--out", type=Path, required=True, help="episode folder to write (RAW/EPISODE)")
    p.add_argument("--task", required=True, help="task string stored in meta.json")
    p.add_argument("--from-file", type=Path, help="play a .bag / .db3 recording instead of a live camera")
    p.add_argument("--real-time", action="store_true", help="--from-file: play at the recorded pace")
    p.add_argument("--frames", type=int, help="stop after this many frames")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--width", type=int, default=640, help="live stream width")
    p.add_argument("--height", type=int, default=480, help="live stream height")
    p.add_argument("--fps", type=int, default=30, help="live stream frame rate")
    p.add_argument("--serial", help="serial number of the camera to use")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    opts = RecordOptions(
        out=args.out,
        task=args.task,
        from_file=args.from_file,
        real_time=args.real_time,
        frames=args.frames,
        duration_s=args.duration,
        width=args.width,
        height=args.height,
        fps=args.fps,
        serial=args.serial,
        progress=not args.no_progress,
    )
    t0 = time.perf_counter()
    try:
        result = record(opts)
    except (FileExistsError, FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    how = "stopped by Ctrl-C" if result.interrupted else "done"
    print(
        f"{how}: {result.num_frames} frames in {result.out} ({time.perf_counter() - t0:.1f} s), camera "
        f"{result.camera.width}x{result.camera.height} fx {result.camera.fx:.2f}, "
        f"depth scale {result.depth_scale:g}"
    )
    return 0 if result.num_frames else 1


if __name__ == "__main__":
    sys.exit(main())
