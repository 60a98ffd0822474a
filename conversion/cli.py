"""``egoavflow-convert``: raw egocentric recordings -> LeRobotDataset with 3D flow in the marker frame.

::

    egoavflow-convert --raw-dir RAW --repo-id USER/NAME [--root OUT] [--push-to-hub] [--no-video]
                      [--depth] [--workers K] [--resume]

Exit status: 0 when every episode was converted, 1 when some were skipped (each with one error line;
the others are in the dataset), 2 when nothing could be written (bad arguments, board file, output),
130 / 143 when stopped by SIGINT (Ctrl-C) / SIGTERM (the finished episodes are kept for ``--resume``).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from .convert import ConversionOptions
from .hand_to_gripper import HandToGripperConfig
from .marker_frame import AlignmentConfig
from .quality import REPORT_FILE, PlausibilityConfig, format_report
from .raw_format import RawFormatError


def _task_threshold(text: str) -> tuple[str, float]:
    task, sep, value = text.rpartition("=")
    try:
        if not sep or not task:
            raise ValueError
        return task, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected TASK=METRES, got {text!r}") from None


def _image_size(text: str) -> tuple[int, int]:
    """``WxH`` -> ``(H, W)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w <= 0 or h <= 0:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    return h, w


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="egoavflow-convert",
        description="Convert egocentric RGBD recordings with HaMeR, CoTracker and DROID-SLAM outputs into a "
        "LeRobotDataset (v3) with 3D flow, proprioception, actions and camera poses in the ChArUco "
        "marker frame.",
    )
    p.add_argument(
        "--raw-dir", type=Path, required=True, help="raw folder: board.json and one folder per episode"
    )
    p.add_argument("--repo-id", required=True, help="dataset id, USER/NAME")
    p.add_argument(
        "--root", type=Path, default=None, help="output folder (default: $HF_LEROBOT_HOME/REPO_ID)"
    )
    p.add_argument("--push-to-hub", action="store_true", help="upload the dataset with LeRobot's push_to_hub")
    p.add_argument("--private", action="store_true", help="with --push-to-hub: create a private repository")
    p.add_argument(
        "--no-video", action="store_true", help="leave out the colour video observation.images.ego"
    )
    p.add_argument("--depth", action="store_true", help="add the depth video observation.images.depth")
    p.add_argument("--workers", type=int, default=1, help="episodes converted in parallel processes")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run, or add new episodes")
    s = p.add_argument_group("dataset shape (default: what most episodes have; the others are skipped)")
    s.add_argument("--fps", type=int, default=None, help="frames per second of the dataset")
    s.add_argument("--n-points", type=int, default=None, help="query points N of observation.flow")
    s.add_argument("--image-size", type=_image_size, default=None, metavar="WxH", help="video size")
    g = p.add_argument_group("conversion")
    g.add_argument(
        "--gripper-threshold", type=float, default=0.06, help="closing distance thumb-index tip, m"
    )
    g.add_argument(
        "--task-threshold",
        type=_task_threshold,
        action="append",
        default=[],
        metavar="TASK=M",
        help="per-task gripper threshold (repeatable); meta.json's gripper_threshold_m overrides it",
    )
    g.add_argument(
        "--slam-scale",
        choices=["auto", "estimate", "metric"],
        default="auto",
        help="fit the SLAM trajectory's scale to the board (auto: when the camera moved enough)",
    )
    g.add_argument("--board-every", type=int, default=1, help="detect the board in every k-th frame")
    g.add_argument(
        "--smooth-sigma", type=float, default=0.0, help="Gaussian smoothing of the gripper, frames"
    )
    g.add_argument("--no-hand-depth", action="store_true", help="keep HaMeR's depth (no depth alignment)")
    c = p.add_argument_group("plausibility checks (limits documented in docs/dataset.md)")
    c.add_argument("--no-plausibility-checks", action="store_true", help="skip the checks below")
    c.add_argument(
        "--hand-size",
        type=float,
        nargs=2,
        default=PlausibilityConfig.hand_size_m,
        metavar=("MIN", "MAX"),
        help="wrist to middle knuckle, metres",
    )
    c.add_argument(
        "--hand-depth-ratio",
        type=float,
        default=PlausibilityConfig.hand_depth_ratio_max,
        help="largest ratio (either way) of the depth image at the hand to the hand's depth",
    )
    c.add_argument(
        "--track-outside",
        type=float,
        default=PlausibilityConfig.track_max_outside,
        help="largest share of visible track points outside the image",
    )
    c.add_argument(
        "--track-photometric-ratio",
        type=float,
        default=PlausibilityConfig.track_photometric_ratio,
        help="grey-level change along the tracks, own resolution over another, above which they are refused",
    )
    c.add_argument(
        "--slam-motion-ratio",
        type=float,
        default=PlausibilityConfig.slam_motion_ratio_max,
        help="largest ratio (either way) of the SLAM camera motion to the board's",
    )
    e = p.add_argument_group("encoding and speed")
    e.add_argument("--vcodec", default="libsvtav1", help="RGB video codec (libsvtav1, h264, hevc, ...)")
    e.add_argument("--crf", type=int, default=None, help="RGB video quality (lower is better)")
    e.add_argument("--encoder-threads", type=int, default=None, help="video encoder threads per worker")
    e.add_argument("--threads", type=int, default=2, help="decode/detection threads per worker")
    e.add_argument(
        "--no-prefetch",
        action="store_true",
        help="one worker: do not convert the next episode while encoding the current one (half the memory)",
    )
    e.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def options_from_args(args: argparse.Namespace) -> ConversionOptions:
    return ConversionOptions(
        hand=HandToGripperConfig(
            close_threshold_m=args.gripper_threshold,
            align_to_depth=not args.no_hand_depth,
            smooth_sigma_frames=args.smooth_sigma,
        ),
        alignment=AlignmentConfig(scale=args.slam_scale),
        task_gripper_thresholds=dict(args.task_threshold),
        board_every=args.board_every,
        threads=args.threads,
        plausibility=PlausibilityConfig(
            enabled=not args.no_plausibility_checks,
            hand_size_m=tuple(args.hand_size),
            hand_depth_ratio_max=args.hand_depth_ratio,
            track_max_outside=args.track_outside,
            track_photometric_ratio=args.track_photometric_ratio,
            slam_motion_ratio_max=args.slam_motion_ratio,
        ),
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints a banner for every video otherwise
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.workers < 1:
        print("error: --workers must be >= 1", file=sys.stderr)
        return 2
    from .dataset_writer import ConversionError, ConversionInterrupted, convert_raw_dir

    try:
        report = convert_raw_dir(
            args.raw_dir,
            args.repo_id,
            args.root,
            options_from_args(args),
            video=not args.no_video,
            depth=args.depth,
            workers=args.workers,
            resume=args.resume,
            push_to_hub=args.push_to_hub,
            progress=not args.no_progress,
            vcodec=args.vcodec,
            crf=args.crf,
            encoder_threads=args.encoder_threads,
            private=args.private or None,
            prefetch=not args.no_prefetch,
            fps=args.fps,
            n_points=args.n_points,
            image_hw=args.image_size,
        )
    except (RawFormatError, ConversionError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ConversionInterrupted as e:
        print(f"\n{e}", file=sys.stderr)
        return 143 if e.signal_name == "SIGTERM" else 130
    except KeyboardInterrupt:
        print("\ninterrupted before any episode was converted", file=sys.stderr)
        return 130
    print(format_report(report.episodes))  # the skipped episodes' errors were printed as they happened
    if report.failures:
        print(f"skipped {len(report.failures)} episodes (errors above): {', '.join(report.failures)}")
    if not report.written:
        print(
            f"no episode could be converted ({len(report.failures)} skipped); no dataset written",
            file=sys.stderr,
        )
        return 1
    print(
        f"{len(report.converted_now)} episodes converted now, {len(report.episodes)} in the dataset, "
        f"{len(report.failures)} skipped: {report.root} (report: {report.root / REPORT_FILE})"
    )
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
