"""Conversion throughput: frames/s for 640x480 RGBD episodes with video encoding, and where time goes.

Synthetic raw episodes (PNG colour and depth, as a RealSense recorder writes them) are generated first
(not timed), then converted end to end with ``convert_raw_dir`` (decode, board detection, alignment,
hand and flow, LeRobot video encoding, merge) three times in the same invocation:

1. ``--workers 1`` as the CLI runs it: two threads and the next episode converted while the current
   one is encoded (prefetch). Printed against real time (30 frames/s).
2. ``--workers 1 --threads 1 --encoder-threads 1 --no-prefetch``: one core's worth of work, stage by
   stage (the split is only meaningful without overlap).
3. ``--workers 2 --threads 1 --encoder-threads 1``: two such workers on two episodes at a time,
   printed as a ratio to run 2 (scaling across episodes).
4. ``egoavflow-convert-sharded --executor local`` (datatrove) with 1 and 2 workers, one task per
   two episodes, each printed as a ratio to the process pool of the same worker count (runs 2 and 3).

Wall-clock figures depend on what else runs on the machine, so the load average and the CPU time per
frame are printed with them. Not a test: nothing is asserted.

    python benchmarks/bench_conversion.py [--episodes 4] [--frames 90] [--vcodec libsvtav1] [--raw-dir DIR]
                                          [--importers]

``--importers`` adds the share of ``egoavflow-import`` (HaMeR refit, CoTracker rescaling, a TUM file
with lost frames) in importing and converting the same episodes.
"""

from __future__ import annotations

import argparse
import logging
import os
import resource
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner per video otherwise
os.environ.setdefault("HF_HUB_OFFLINE", "1")

REAL_TIME_FPS = 30.0
STAGES = {
    "decoding": ("decode",),
    "board detection": ("board_detection",),
    "unprojection (+ hand, alignment)": ("unprojection", "hand", "alignment"),
    "encoding (LeRobot writer)": ("encoding",),
}


def run(raw: Path, out: Path, workers: int, vcodec: str, depth: bool, one_thread: bool) -> dict:
    from lerobot_egoavflow.conversion.convert import ConversionOptions
    from lerobot_egoavflow.conversion.dataset_writer import convert_raw_dir

    usage0 = _cpu_seconds()
    start = time.perf_counter()
    report = convert_raw_dir(
        raw,
        "bench/egoavflow",
        out,
        ConversionOptions(threads=1) if one_thread else None,
        workers=workers,
        depth=depth,
        progress=False,
        vcodec=vcodec,
        encoder_threads=1 if one_thread else None,
        prefetch=not one_thread,
        log=lambda m: None,
    )
    wall = time.perf_counter() - start
    if not report.ok:
        raise SystemExit(f"conversion failed: {report.failures}")
    cpu = _cpu_seconds() - usage0
    if workers > 1:  # workers are children of the fork server: add the CPU they report
        cpu += sum(v for k, v in report.timings_s.items() if k.endswith("_cpu"))
    return {"wall": wall, "cpu": cpu, "frames": report.frames_now, "timings": report.timings_s}


def run_sharded(raw: Path, out: Path, workers: int, vcodec: str, depth: bool) -> dict:
    """The same conversion as datatrove tasks (``egoavflow-convert-sharded --executor local``)."""
    from lerobot_egoavflow.conversion.convert import ConversionOptions
    from lerobot_egoavflow.conversion.dataset_writer import WriterOptions
    from lerobot_egoavflow.conversion.sharded import convert_sharded_local

    n_episodes = sum(1 for d in raw.iterdir() if d.is_dir())
    writer = WriterOptions(video=True, depth=depth, vcodec=vcodec, encoder_threads=1)
    start = time.perf_counter()
    report = convert_sharded_local(
        raw, "bench/egoavflow", out, ConversionOptions(threads=1), writer, shards=max(1, n_episodes // 2),
        workers=workers,
    )  # fmt: skip
    wall = time.perf_counter() - start
    if not report.ok:
        raise SystemExit(f"conversion failed: {report.failures}")
    return {"wall": wall, "frames": report.frames_now}


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def start_workers() -> float:
    """Start the ``--workers`` fork server (it imports LeRobot once per conversion run); seconds taken."""
    from concurrent.futures import ProcessPoolExecutor

    from lerobot_egoavflow.conversion.dataset_writer import worker_context

    start = time.perf_counter()
    with ProcessPoolExecutor(2, mp_context=worker_context()) as pool:
        [f.result() for f in [pool.submit(os.getpid) for _ in range(2)]]
    return time.perf_counter() - start


def print_run(label: str, r: dict, workers: int) -> None:
    fps = r["frames"] / r["wall"]
    cpu_ms = 1000.0 * r["cpu"] / r["frames"]
    print(f"\n{label}: {r['frames']} frames in {r['wall']:.1f} s = {fps:.1f} frames/s")
    print(f"  ratio to real time ({REAL_TIME_FPS:.0f} fps): {fps / REAL_TIME_FPS:.2f}", end="")
    print(f" ({fps / workers:.1f} frames/s per worker)" if workers > 1 else "")
    print(
        f"  CPU {cpu_ms:.1f} ms/frame: {2000.0 / cpu_ms:.1f} frames/s if 2 cores were ours "
        f"(ratio {2000.0 / cpu_ms / REAL_TIME_FPS:.2f}); load average now {os.getloadavg()[0]:.1f}"
    )


def print_stages(r: dict) -> None:
    t = r["timings"]
    staged_cpu = 0.0
    print(f"  {'stage':<34} {'wall ms/frame':>13} {'CPU ms/frame':>13}")
    for name, keys in STAGES.items():
        wall = sum(t.get(k, 0.0) for k in keys)
        cpu = sum(t.get(f"{k}_cpu", 0.0) for k in keys)
        staged_cpu += cpu
        print(f"  {name:<34} {1000 * wall / r['frames']:>13.1f} {1000 * cpu / r['frames']:>13.1f}")
    rest = max(0.0, r["cpu"] - staged_cpu)
    print(f"  {'merge, checks':<34} {'':>13} {1000 * rest / r['frames']:>13.1f}")


def write_tool_outputs(episode_dir: Path, src: Path) -> None:
    """A canonical episode rewritten as the tools leave it: the frames (linked), HaMeR's stacked outputs
    with the network's focal length and the image centre, CoTracker's ``torch.save`` at 256 x 256 with
    ``video_hw``, ORB-SLAM3's TUM file with every tenth frame lost (as in tests/test_importers.py)."""
    import json
    import shutil

    import numpy as np
    import torch
    from lerobot_egoavflow.conversion.importers.hands import network_focal_length

    from lerobot_egoavflow.geometry.camera import PinholeCamera

    for sub in ("rgb", "depth"):
        (src / sub).mkdir(parents=True, exist_ok=True)
        for p in (episode_dir / sub).iterdir():
            (src / sub / p.name).hardlink_to(p)
    shutil.copy(episode_dir / "meta.json", src / "meta.json")
    cam = PinholeCamera.from_dict(json.loads((episode_dir / "meta.json").read_text())["camera"])
    wh = (cam.width, cam.height)
    hands = np.load(episode_dir / "hamer.npz")
    kp, valid = hands["keypoints_3d"].astype(np.float64), hands["valid"]
    focal = network_focal_length(wh)
    rel = kp - kp[:, :1]
    uv, _ = cam.project(np.where(valid[:, None, None], kp, np.nan))
    n = (np.nan_to_num(uv) - np.array(wh) / 2.0) / focal
    cam_t = np.zeros((len(kp), 3))
    for i in np.flatnonzero(valid):  # the virtual camera's translation (least squares over the joints)
        A = np.zeros((42, 3))
        A[0::2, 0], A[0::2, 2], A[1::2, 1], A[1::2, 2] = 1.0, -n[i, :, 0], 1.0, -n[i, :, 1]
        b = np.empty(42)
        b[0::2], b[1::2] = n[i, :, 0] * rel[i, :, 2] - rel[i, :, 0], n[i, :, 1] * rel[i, :, 2] - rel[i, :, 1]
        cam_t[i] = np.linalg.lstsq(A, b, rcond=None)[0]
    np.savez(
        src / "hamer.npz",
        pred_keypoints_3d=rel,
        pred_cam_t_full=cam_t,
        is_right=hands["is_right"],
        valid=valid,
        focal_length=focal,
        img_size=np.array(wh),
    )
    tracks = np.load(episode_dir / "cotracker.npz")
    t256 = (tracks["tracks"] + 0.5) * np.array([256 / cam.width, 256 / cam.height]) - 0.5
    torch.save(
        {
            "pred_tracks": torch.from_numpy(t256[None].astype(np.float32)),
            "pred_visibility": torch.from_numpy(tracks["visibility"][None]),
            "video_hw": torch.tensor([256, 256]),
        },
        src / "cotracker.pt",
    )
    rows = np.loadtxt(episode_dir / "slam.txt")
    kept = [i for i in range(len(rows)) if i % 10 != 5]
    fps = json.loads((episode_dir / "meta.json").read_text())["fps"]
    np.savetxt(src / "CameraTrajectory.txt", np.column_stack([np.array(kept) / fps, rows[kept]]), fmt="%.9f")


def importer_share(raw: Path, tmp: Path, vcodec: str) -> None:
    """Import every episode from its tools' outputs (egoavflow-import), convert the result, and print
    the importers' share of the whole (target: under 10 %)."""
    from lerobot_egoavflow.conversion.importers import import_episode
    from lerobot_egoavflow.conversion.raw_format import list_episode_dirs, read_board, write_board

    tools, imported = tmp / "tools", tmp / "imported"
    write_board(imported, read_board(raw))
    for ep in list_episode_dirs(raw):
        write_tool_outputs(ep, tools / ep.name)
    import evo.tools.file_interface  # noqa: F401  (imported once per process, like the converter's libraries)

    start = time.perf_counter()
    for src in sorted(tools.iterdir()):
        import_episode(src, imported / src.name)
    import_s = time.perf_counter() - start
    conv = run(imported, tmp / "from-import", 1, vcodec, False, one_thread=False)
    share = import_s / (import_s + conv["wall"])
    print(
        f"\nimporters (HaMeR refit, CoTracker 256 -> image, TUM with 10 % lost): {import_s:.2f} s for "
        f"{conv['frames']} frames, conversion {conv['wall']:.1f} s: importers' share {share:.1%} "
        f"(import / conversion = {import_s / conv['wall']:.3f}; target < 10 %)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4, help="synthetic episodes (even, for 2 workers)")
    parser.add_argument("--frames", type=int, default=90, help="frames per episode")
    parser.add_argument("--vcodec", default="libsvtav1", help="RGB codec (LeRobot's default is libsvtav1)")
    parser.add_argument("--depth", action="store_true", help="also encode the depth video")
    parser.add_argument("--no-scaling", action="store_true", help="only run 1 (the CLI's default)")
    parser.add_argument("--importers", action="store_true", help="also: the importers' share of the time")
    parser.add_argument(
        "--raw-dir", type=Path, default=None, help="keep (or reuse) the synthetic raw data here"
    )
    args = parser.parse_args()
    logging.disable(logging.WARNING)

    import cv2
    import datasets
    import torch

    from lerobot_egoavflow.sim.synthetic_recording import write_synthetic_raw

    datasets.disable_progress_bars()
    with tempfile.TemporaryDirectory() as tmp:
        raw = args.raw_dir or Path(tmp) / "raw"
        t0 = time.perf_counter()
        if not (raw / "board.json").is_file():
            write_synthetic_raw(raw, args.episodes, args.frames, seed=0)
        print(
            f"generated {args.episodes} x {args.frames} frames of 640x480 RGBD "
            f"in {time.perf_counter() - t0:.1f} s"
        )
        print(f"cpu cores: {os.cpu_count()}, codec: {args.vcodec}, depth video: {args.depth}")
        print(f"load average before: {os.getloadavg()[0]:.1f} (other processes share these cores)")

        import lerobot.datasets.aggregate
        import lerobot.datasets.lerobot_dataset  # noqa: F401

        def convert(name: str, workers: int, one_thread: bool) -> dict:
            return run(raw, Path(tmp) / name, workers, args.vcodec, args.depth, one_thread)

        default = convert("default", 1, one_thread=False)
        print_run("1. --workers 1 (2 threads, prefetch)", default, 1)
        if args.importers:
            importer_share(raw, Path(tmp), args.vcodec)
        if args.no_scaling:
            return

        cv2.setNumThreads(1)  # as in every --workers process
        torch.set_num_threads(1)
        single = convert("single", 1, one_thread=True)
        print_run("2. --workers 1 --threads 1 --encoder-threads 1 --no-prefetch", single, 1)
        print_stages(single)

        start_s = start_workers()
        pair = convert("pair", 2, one_thread=True)
        print_run("3. --workers 2 --threads 1 --encoder-threads 1", pair, 2)
        scaling = single["wall"] / pair["wall"]
        print(f"\nscaling across episodes, run 3 vs run 2 (same invocation): {scaling:.2f}x")
        print(
            f"  (the worker fork server, started once per conversion run, took {start_s:.1f} s more; "
            f"with it: {single['wall'] / (pair['wall'] + start_s):.2f}x)"
        )
        print(f"run 1 vs run 2: {single['wall'] / default['wall']:.2f}x")

        print("\n4. datatrove local executor (egoavflow-convert-sharded), against the pool above:")
        for workers, pool in ((1, single), (2, pair)):
            r = run_sharded(raw, Path(tmp) / f"sharded{workers}", workers, args.vcodec, args.depth)
            fps, pool_fps = r["frames"] / r["wall"], pool["frames"] / pool["wall"]
            print(
                f"  {workers} worker(s): {fps:.1f} frames/s, pool {pool_fps:.1f} frames/s: "
                f"ratio {fps / pool_fps:.2f}x (load average {os.getloadavg()[0]:.1f})"
            )


if __name__ == "__main__":
    main()
