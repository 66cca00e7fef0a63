"""Named experiment configurations (`configs/*.json`) -> typed, validated `TaskConfig`.

A config file overrides `TaskConfig` fields; nested sections (`scene`, `scene.bin`, `taxels`,
`sensor`, `sensor_ranges`) override the matching dataclass. Keys starting with `_` are comments.
Unknown keys are errors, never ignored.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from tactful_jax.envs import TaskConfig

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def _build(cls, overrides: dict, where: str):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in overrides.items():
        if key.startswith("_"):
            continue
        if key not in fields:
            raise ValueError(f"unknown config key {where}{key!r}; {cls.__name__} has {sorted(fields)}")
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = _build(type(default), value, f"{where}{key}.")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def load_config(name_or_path: str, overrides: dict | None = None) -> TaskConfig:
    """`smoke`, `paper`, ... (a file in configs/) or a path to a JSON file, plus CLI overrides."""
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"{name_or_path}.json"
    if not path.is_file():
        known = sorted(p.stem for p in CONFIG_DIR.glob("*.json"))
        raise ValueError(f"config {name_or_path!r} not found (looked for {path}); named configs: {known}")
    raw = json.loads(path.read_text())
    raw.update(overrides or {})
    return _build(TaskConfig, raw, "")
