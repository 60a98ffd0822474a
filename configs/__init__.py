"""Shipped configuration files (robot URDFs), installed as package data."""

from importlib.resources import files
from pathlib import Path


def config_path(relative: str) -> Path:
    """Absolute path of a shipped config file, e.g. ``config_path("robots/wx250s.urdf")``."""
    path = Path(str(files(__name__).joinpath(relative)))
    if not path.is_file():
        raise FileNotFoundError(f"no shipped config file {relative!r} (looked in {path.parent})")
    return path
