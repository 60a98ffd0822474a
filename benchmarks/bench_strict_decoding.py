"""Cost of strict image decoding: reading an episode's PNG frames with and without the file checks.

``read_raw_episode`` decodes each colour and depth PNG with OpenCV and then checks the file with
Pillow (chunk CRCs and the end chunk, see ``conversion/raw_format.py``), and the tracks' grey-level
resolution test samples 32 frame pairs. This script reads the same synthetic 640x480 episode
alternately with and without the PNG check (the baseline: the check replaced by a no-op, in the same
run), on one thread, and prints the ratio; then the tracks test's time against the episode's read.
Not a test: nothing is asserted.

    python benchmarks/bench_strict_decoding.py [--frames 30] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()

    import scipy.ndimage  # noqa: F401  (imported by the converter anyway; not part of the timing)
    from lerobot_egoavflow.conversion import raw_format
    from lerobot_egoavflow.conversion.quality import PlausibilityConfig, check_tracks

    from lerobot_egoavflow.sim.synthetic_recording import write_synthetic_raw

    with tempfile.TemporaryDirectory() as tmp:
        write_synthetic_raw(tmp, 1, args.frames, seed=3)
        episode = Path(tmp) / "episode_000"
        strict = raw_format._Reader.verify_image
        timings = {"strict": [], "baseline": []}
        for _ in range(args.repeats):
            for mode in ("baseline", "strict"):
                raw_format._Reader.verify_image = (
                    strict if mode == "strict" else (lambda self, file, path: None)
                )
                t0 = time.perf_counter()
                raw = raw_format.read_raw_episode(episode, threads=1)
                timings[mode].append(time.perf_counter() - t0)
        raw_format._Reader.verify_image = strict
        t0 = time.perf_counter()
        check_tracks("e", "cotracker", raw.tracks, raw.visibility, raw.camera, PlausibilityConfig(), raw.rgb)
        tracks_s = time.perf_counter() - t0
    base, best = min(timings["baseline"]), min(timings["strict"])
    frames = 2 * args.frames  # colour and depth
    print(f"load {os.getloadavg()[0]:.1f}; {args.frames} frames of 640x480 colour + depth PNG, one thread")
    print(f"read without the PNG check: {1000 * base / frames:.2f} ms per image (best of {args.repeats})")
    print(f"read with the PNG check:    {1000 * best / frames:.2f} ms per image")
    print(f"strict / baseline: {best / base:.3f}x")
    print(f"tracks resolution test: {1000 * tracks_s:.0f} ms, {tracks_s / best:.3f}x the episode's read")


if __name__ == "__main__":
    main()
