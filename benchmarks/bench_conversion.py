"""Conversion throughput: frames/s for 640x480 RGBD episodes with video encoding, and where time goes.

Synthetic raw episodes (PNG colour and depth, as a RealSense recorder writes them) are generated first
(not timed), then converted end to end with ``convert_raw_dir`` (decode, board detection, alignment,
hand and flow, LeRobot video encoding, merge). Figures are printed as ratios to real time (30 frames/s)
and, for ``--workers 2``, to the one-worker run measured in the same invocation. Not a test: nothing
is asserted.

    python benchmarks/bench_conversion.py [--episodes 4] [--frames 90] [--vcodec libsvtav1] [--raw-dir DIR]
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


def run(raw: Path, out: Path, workers: int, vcodec: str, depth: bool) -> dict:
    from lerobot_egoavflow.conversion.convert import convert_raw_dir

    usage0 = _cpu_seconds()
    start = time.perf_counter()
    report = convert_raw_dir(
        raw,
        "bench/egoavflow",
        out,
        workers=workers,
        depth=depth,
        progress=False,
        vcodec=vcodec,
        log=lambda m: None,
    )
    wall = time.perf_counter() - start
    if not report.ok:
        raise SystemExit(f"conversion failed: {report.failures}")
    cpu = _cpu_seconds() - usage0
    if workers > 1:  # workers are children of the multiprocessing fork server: add the CPU they report
        cpu += sum(v for k, v in report.timings_s.items() if k.endswith("_cpu"))
    return {"wall": wall, "cpu": cpu, "frames": report.frames_now, "timings": report.timings_s}


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children (the worker processes)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4, help="synthetic episodes (even, for 2 workers)")
    parser.add_argument("--frames", type=int, default=90, help="frames per episode")
    parser.add_argument("--vcodec", default="libsvtav1", help="RGB codec (LeRobot's default is libsvtav1)")
    parser.add_argument("--depth", action="store_true", help="also encode the depth video")
    parser.add_argument(
        "--raw-dir", type=Path, default=None, help="keep (or reuse) the synthetic raw data here"
    )
    args = parser.parse_args()
    logging.disable(logging.WARNING)

    from lerobot_egoavflow.conversion.synthetic import write_synthetic_raw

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

        results = {}
        for workers in (1, 2):
            results[workers] = r = run(raw, Path(tmp) / f"out{workers}", workers, args.vcodec, args.depth)
            fps = r["frames"] / r["wall"]
            cpu_ms = 1000.0 * r["cpu"] / r["frames"]
            print(f"\n--workers {workers}: {r['frames']} frames in {r['wall']:.1f} s = {fps:.1f} frames/s")
            print(f"  ratio to real time ({REAL_TIME_FPS:.0f} fps): {fps / REAL_TIME_FPS:.2f} (total)")
            print(f"  per worker: {fps / workers:.1f} frames/s, ratio {fps / workers / REAL_TIME_FPS:.2f}")
            print(
                f"  CPU {cpu_ms:.1f} ms/frame: {2000.0 / cpu_ms:.1f} frames/s if 2 cores were ours "
                f"(ratio {2000.0 / cpu_ms / REAL_TIME_FPS:.2f}); load average now {os.getloadavg()[0]:.1f}"
            )
            t = r["timings"]
            stages = {
                "decoding": ("decode",),
                "board detection": ("board_detection",),
                "unprojection (+ hand, alignment)": ("unprojection", "hand", "alignment"),
                "encoding (LeRobot writer)": ("encoding",),
            }
            staged_cpu = 0.0
            print(f"  {'stage':<34} {'wall ms/frame':>13} {'CPU ms/frame':>13}")
            for name, keys in stages.items():
                wall = sum(t.get(k, 0.0) for k in keys)
                cpu = sum(t.get(f"{k}_cpu", 0.0) for k in keys)
                staged_cpu += cpu
                print(f"  {name:<34} {1000 * wall / r['frames']:>13.1f} {1000 * cpu / r['frames']:>13.1f}")
            rest = max(0.0, r["cpu"] - staged_cpu)
            print(f"  {'process start, merge, checks':<34} {'':>13} {1000 * rest / r['frames']:>13.1f}")
        speedup = results[1]["wall"] / results[2]["wall"]
        print(f"\n--workers 2 vs --workers 1 (same run): {speedup:.2f}x")


if __name__ == "__main__":
    main()
