"""Named experiment configurations (`configs/*.json`) -> typed, validated `TaskConfig`.

A config file overrides `TaskConfig` fields; nested sections (`scene`, `scene.bin`, `taxels`,
`sensor`, `sensor_ranges`) override the matching dataclass. Keys starting with `_` are comments.
Unknown keys are errors, never ignored.
"""

from __future__ import annotations

import json
from pathlib import Path

from tactful_jax.config_utils import build_config as _build
from tactful_jax.envs import TaskConfig

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def load_config(name_or_path: str, overrides: dict | None = None, cls=TaskConfig):
    """`smoke`, `paper`, ... (a file in configs/) or a path to a JSON file, plus CLI overrides,
    built into `cls` (a frozen config dataclass: `TaskConfig`, `PerceptionConfig`, ...)."""
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"{name_or_path}.json"
    if not path.is_file():
        known = sorted(p.stem for p in CONFIG_DIR.glob("*.json"))
        raise ValueError(f"config {name_or_path!r} not found (looked for {path}); named configs: {known}")
    raw = _deep_merge(json.loads(path.read_text()), overrides or {})
    return _build(cls, raw, "")


def _deep_merge(base: dict, overrides: dict) -> dict:
    """Overrides win; nested dicts merge key by key (so {"ppo": {"epochs": 2}} keeps the file's
    other ppo settings)."""
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def config_from_dict(cls, raw: dict):
    """Rebuild a config dataclass from its saved JSON (`config.json` beside a checkpoint)."""
    return _build(cls, raw, "")
