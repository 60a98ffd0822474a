"""The synthetic raw folder the conversion tests copy and damage (see the ``raw_template`` fixture).

Written once per session: four episodes of ``N_FRAMES`` frames at 320x240 with ``board.json``. A test
copies what it needs with ``copy_raw`` (``shutil.copytree``) instead of writing its own recording.
"""

from __future__ import annotations

import shutil
from pathlib import Path

N_EPISODES = 4
N_FRAMES = 6
SEED = 7
WIDTH = 320


def write_raw_template(root: Path) -> Path:
    """Write the template under ``root`` (one core: small images on a shared machine) and return it."""
    import torch

    from lerobot_egoavflow.sim.synthetic_recording import SyntheticConfig, write_synthetic_raw

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        write_synthetic_raw(root, N_EPISODES, N_FRAMES, seed=SEED, config=SyntheticConfig(width=WIDTH))
    finally:
        torch.set_num_threads(threads)
    return root


def copy_raw(template: Path, dst: Path, episodes=("episode_000", "episode_001", "episode_002")) -> Path:
    """A raw folder at ``dst`` holding the template's board and the named episodes (copies)."""
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(template / "board.json", dst / "board.json")
    for e in episodes:
        shutil.copytree(template / e, dst / e)
    return dst
