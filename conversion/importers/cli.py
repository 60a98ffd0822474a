"""``egoavflow-import``: one recording's tool outputs -> one canonical raw episode.

::

    egoavflow-import --src RECORDING --out RAW/EPISODE [--hands hamer|wilor|egoavflow-pkl|canonical]
                     [--tracks cotracker|egoavflow-zarr|canonical] [--trajectory tum|droid-pth|...]
                     [--track-resolution 256x256] [--start-frame 100] [--max-gap-s 0.5] [--task TEXT]

Formats not given are detected from the file names and printed. ``RAW/board.json`` is written with
the public setup's board when missing. Exit status 0 on success, 2 with one error line otherwise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lerobot_egoavflow.board import BOARD_FILE, BoardSpec
from lerobot_egoavflow.errors import RawFormatError

from . import ImportOptions, import_episode
from .frames import FRAME_FORMATS
from .hands import HAND_FORMATS
from .tracks import TRACK_FORMATS
from .trajectory import TRAJECTORY_FORMATS


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 256x256, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="egoavflow-import",
        description="Write one canonical raw episode (docs/raw_format.md) from what HaMeR, WiLoR, "
        "CoTracker3, "
        "DROID-SLAM, ORB-SLAM3, MASt3R-SLAM, Aria MPS, Record3D and the public EgoAVFlow pipeline write.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="formats:\n"
        + "\n".join(
            f"  --{kind} {k}: {v}"
            for kind, table in (
                ("frames", FRAME_FORMATS),
                ("hands", HAND_FORMATS),
                ("tracks", TRACK_FORMATS),
                ("trajectory", TRAJECTORY_FORMATS),
            )
            for k, v in table.items()
        ),
    )
    p.add_argument("--src", type=Path, required=True, help="folder with the recording and the tools' outputs")
    p.add_argument("--out", type=Path, required=True, help="episode folder to write (inside the raw folder)")
    p.add_argument("--frames", choices=sorted(FRAME_FORMATS), help="colour/depth layout (default: detected)")
    p.add_argument("--hands", choices=sorted(HAND_FORMATS), help="hand format (default: detected)")
    p.add_argument("--tracks", choices=sorted(TRACK_FORMATS), help="track format (default: detected)")
    p.add_argument(
        "--trajectory", choices=sorted(TRAJECTORY_FORMATS), help="trajectory format (default: detected)"
    )
    p.add_argument("--hands-path", type=Path, help="hands file or folder (default: the format's usual name)")
    p.add_argument("--tracks-path", type=Path, help="tracks file (default: the format's usual name)")
    p.add_argument("--trajectory-path", type=Path, help="trajectory file (default: the format's usual name)")
    p.add_argument("--track-resolution", type=_size, help="WxH the tracker ran at (rescaled to the images)")
    p.add_argument(
        "--cotracker-mode", choices=["offline", "online"], default="offline", help="visibility cut"
    )
    p.add_argument(
        "--trajectory-convention", choices=["c2w", "w2c"], default="c2w", help="matrices: pose direction"
    )
    p.add_argument("--droid-stride", type=int, default=3, help="droid-pth: the demo's --stride")
    p.add_argument("--device-to-camera", type=Path, help="aria-mps: 4x4 T_device_cam (.npy or JSON)")
    p.add_argument("--max-gap-s", type=float, default=0.5, help="longest trajectory gap interpolated, s")
    p.add_argument("--start-frame", type=int, default=0, help="first recorded frame kept (skips warm-up)")
    p.add_argument("--task", help="task string (default: from the recorder's metadata)")
    p.add_argument("--fps", type=float, help="frame rate (default: from the metadata or timestamps)")
    p.add_argument("--depth-scale", type=float, help="metres per depth unit (default: metadata, 0.001)")
    p.add_argument("--gripper-threshold", type=float, help="per-episode gripper threshold, m")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    opts = ImportOptions(
        frames=args.frames,
        hands=args.hands,
        tracks=args.tracks,
        trajectory=args.trajectory,
        hands_path=args.hands_path,
        tracks_path=args.tracks_path,
        trajectory_path=args.trajectory_path,
        track_resolution=args.track_resolution,
        cotracker_mode=args.cotracker_mode,
        trajectory_convention=args.trajectory_convention,
        droid_stride=args.droid_stride,
        device_to_camera=args.device_to_camera,
        max_gap_s=args.max_gap_s,
        start_frame=args.start_frame,
        task=args.task,
        fps=args.fps,
        depth_scale=args.depth_scale,
        gripper_threshold_m=args.gripper_threshold,
    )
    try:
        result = import_episode(args.src, args.out, opts)
    except RawFormatError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    board = args.out.parent / BOARD_FILE
    if not board.exists():
        from lerobot_egoavflow.conversion.raw_format import write_board

        write_board(args.out.parent, BoardSpec())
        print(f"wrote {board} (the public setup's board; edit it if yours differs)")
    print(f"formats: {result.describe()}")
    refit = (
        f", hands refitted to the real intrinsics: {result.hand_refit_rms_px:.2f} px RMS"
        if result.hand_refit_rms_px
        else ""
    )
    print(f"wrote {result.out}: {result.num_frames} frames{refit}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
