"""Where the shipped model files live: one resolver for a checkout and an installed wheel."""

from __future__ import annotations

import functools
from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent


@functools.cache
def mjcf_dir() -> Path:
    """The `mjcf/` folder: inside the package in a wheel, at the repository root in a checkout."""
    for candidate in (_PACKAGE_DIR / "mjcf", _PACKAGE_DIR.parent / "mjcf"):
        if (candidate / "scene_base.xml").is_file():
            return candidate
    raise FileNotFoundError(
        f"mjcf/ assets not found next to {_PACKAGE_DIR} (wheel) or in {_PACKAGE_DIR.parent} (checkout); "
        "reinstall the package or run `tactful build-assets`"
    )


def mjcf_path(*parts: str) -> Path:
    """Path of a shipped asset, e.g. `mjcf_path('objects', 'cube.xml')`; errors if missing."""
    path = mjcf_dir().joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(f"asset {'/'.join(parts)} not found in {mjcf_dir()}")
    return path
