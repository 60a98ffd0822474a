"""One inductor cache folder per running process, for ``compile_training``.

Processes that compile into one ``TORCHINDUCTOR_CACHE_DIR`` at the same time (the ranks of a
multi-process run, two runs on one machine) can read a kernel another is still writing and fail with
``ImportError: ... file too short``. Each process here takes the first free numbered slot under
torch's default folder and holds it, by an exclusive lock, until it exits: no two running processes
share one, and a later run reuses a finished run's slot, so its compiled kernels (a warm cache).
"""

from __future__ import annotations

import os
from pathlib import Path

SLOTS = 64  # slots tried before falling back to a folder of this process's own id
_held: dict[str, object] = {}  # the open lock file of this process's slot (kept open: the lock)


def own_inductor_cache_dir(root: str | Path | None = None) -> str:
    """Set ``TORCHINDUCTOR_CACHE_DIR`` to a folder under ``root`` (default: torch's default cache
    folder) that no other running process uses; returns the folder.

    A folder other than ``root`` given in the environment is kept as it is (shared knowingly). torch's
    default counts as unset: importing LeRobot's policies already writes it there.
    """
    if root is None:
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir

        root = default_cache_dir()
    root = Path(root)
    given = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if given and Path(given) != root:
        return given
    folder = None
    try:
        import fcntl
    except ImportError:  # no POSIX locks: a folder per process (a cold cache every run)
        folder = root / f"egoavflow-pid{os.getpid()}"
    else:
        for slot in range(SLOTS):
            candidate = root / f"egoavflow-slot{slot}"
            candidate.mkdir(parents=True, exist_ok=True)
            lock = open(candidate / ".lock", "a")  # noqa: SIM115 (held open for the process's life)
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                lock.close()
                continue
            _held["lock"], folder = lock, candidate
            break
        folder = folder or root / f"egoavflow-pid{os.getpid()}"
    folder.mkdir(parents=True, exist_ok=True)
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(folder)
    return str(folder)
