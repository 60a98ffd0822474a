"""``egoavflow-sim-demos``: write simulated egocentric human demonstrations in the raw format.

Example::

    egoavflow-sim-demos --task spray --episodes 150 --out RAW
    egoavflow-convert --raw-dir RAW --repo-id local/sim_spray --root DATA

Episodes are written to ``OUT/<task>_<index>`` (plus ``OUT/board.json``); each is built in a
temporary folder and renamed when complete, so an interrupted run leaves no half episode, and a
rerun skips the episodes already there (episode ``i`` is always generated from seed ``seed + i``).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_egoavflow.conversion.raw_format import META_FILE, write_board, write_raw_episode
from lerobot_egoavflow.sim.human_demos import DemoConfig, HumanDemoGenerator
from lerobot_egoavflow.sim.scene import SceneConfig, static_scene_mesh
from lerobot_egoavflow.sim.tasks import TASK_NAMES, Task


def episode_name(task: str, index: int) -> str:
    return f"{task}_{index:04d}"


def generate_demos(
    task: str,
    episodes: int,
    out: str | Path,
    seed: int = 0,
    config: DemoConfig | None = None,
    rgb_format: str = "png",
    progress: bool = True,
) -> list[Path]:
    """Write ``episodes`` demonstrations of ``task`` under ``out``; returns the episode folders."""
    if episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = config or DemoConfig()
    write_board(out, config.board)
    generator = HumanDemoGenerator(task, config)
    folders = []
    for i in tqdm(range(episodes), desc=f"{task} demos", disable=not progress, unit="episode"):
        name = episode_name(task, i)
        final = out / name
        folders.append(final)
        if (final / META_FILE).is_file():
            continue
        episode, _ = generator.generate(np.random.default_rng(seed + i), name)
        tmp = out / f".{name}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        write_raw_episode(tmp, episode, rgb_format=rgb_format)
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
    return folders


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="egoavflow-sim-demos",
        description="Simulated egocentric human demonstrations (raw format) for the egoavflow sim tasks.",
    )
    parser.add_argument("--task", required=True, choices=TASK_NAMES)
    parser.add_argument("--episodes", type=int, default=150)
    parser.add_argument("--out", required=True, help="raw directory to write (created if missing)")
    parser.add_argument("--seed", type=int, default=0, help="episode i uses seed + i")
    parser.add_argument("--fps", type=float, default=DemoConfig.fps, help="recording frame rate")
    parser.add_argument("--width", type=int, default=DemoConfig.image_width, help="image width (D435 4:3)")
    parser.add_argument("--rgb-format", choices=("png", "mp4"), default="png")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--scene-mesh",
        default=None,
        help="also write the task's static scene (marker frame) to this mesh file (.ply, .obj, .stl), "
        "for the view sampler's --policy.scene_mesh_path",
    )
    args = parser.parse_args(argv)
    if args.fps <= 0 or args.width < 32 or args.width % 4:
        parser.error("--fps must be positive and --width a multiple of 4, at least 32")
    config = DemoConfig(fps=args.fps, image_width=args.width)
    start = time.perf_counter()
    try:
        folders = generate_demos(
            args.task, args.episodes, args.out, args.seed, config, args.rgb_format, not args.quiet
        )
        if args.scene_mesh:
            task = Task(args.task)
            static_scene_mesh(task.fixtures, SceneConfig(board=config.board), task.T_marker_z1_base).export(
                args.scene_mesh
            )
    except (ValueError, OSError) as err:
        print(f"egoavflow-sim-demos: error: {err}", file=sys.stderr)
        return 1
    print(f"wrote {len(folders)} {args.task} episodes to {args.out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
