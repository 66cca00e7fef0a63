"""Build typed, frozen config dataclasses from JSON-like dicts; unknown keys are errors."""

from __future__ import annotations

import dataclasses


def build_config(cls, overrides: dict, where: str = ""):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in overrides.items():
        if key.startswith("_"):
            continue
        if key not in fields:
            raise ValueError(f"unknown config key {where}{key!r}; {cls.__name__} has {sorted(fields)}")
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = build_config(type(default), value, f"{where}{key}.")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)
