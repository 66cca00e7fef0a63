"""Shipped completion weights (`tactful_jax/perception/pretrained/<name>/`): nothing is downloaded.

A weights folder holds `config.json` (the `PerceptionConfig` it was trained with),
`manifest.json` (the command and commit that made it, its training steps) and `checkpoints/`
with the EMA parameters (orbax). `tactful perception-export` writes one from a training run.
It may also hold `sampler/`, a distilled in-loop sampler for these weights (`SamplerConfig`,
manifest and the student denoiser's EMA parameters; `tactful perception-export-sampler`).
"""

from __future__ import annotations

from pathlib import Path

import jax

from tactful_jax import checkpoints
from tactful_jax.config_utils import build_config
from tactful_jax.perception.train import PerceptionConfig, init_params

PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
DEFAULT_WEIGHTS = "default"


def available() -> list[str]:
    return sorted(p.name for p in PRETRAINED_DIR.glob("*") if (p / "config.json").is_file())


def load_weights(path: str | Path) -> tuple[PerceptionConfig, dict]:
    """(config, EMA params) from a weights folder written by `perception-export`."""
    path = Path(path)
    config = build_config(PerceptionConfig, checkpoints.read_config(path))
    _, params = checkpoints.restore_latest(path, init_params(config, jax.random.PRNGKey(0)))
    return config, params


SAMPLER_DIR = "sampler"


def load_sampler(path: str | Path, teacher: dict):
    """(SamplerConfig, student params) of the distilled sampler in weights folder `path`, or None
    when it has none. `teacher` (the folder's params) is the template of the student's tree."""
    from tactful_jax.perception.sampler import SamplerConfig, student_subtree

    folder = Path(path) / SAMPLER_DIR
    if not (folder / "config.json").is_file():
        return None
    config = build_config(SamplerConfig, checkpoints.read_config(folder))
    _, params = checkpoints.restore_latest(folder, student_subtree(teacher))
    return config, params


def weights_path(name: str = DEFAULT_WEIGHTS) -> Path:
    """The folder of the shipped weights called `name`."""
    if name not in available():
        raise checkpoints.CheckpointError(f"no shipped perception weights {name!r}; available: {available()}")
    return PRETRAINED_DIR / name


def load_pretrained(name: str = DEFAULT_WEIGHTS) -> tuple[PerceptionConfig, dict]:
    """The shipped weights called `name`."""
    return load_weights(weights_path(name))


def manifest(path: str | Path) -> dict:
    """How a weights folder was made: {"trained_by": {"commands", "commit"}, "steps", "commit"}
    (an early single-"command" record is read as a one-command list)."""
    made = checkpoints.read_manifest(path)
    trained = made.get("trained_by", {})
    if "command" in trained and "commands" not in trained:
        made["trained_by"] = {"commands": [trained["command"]], **{k: v for k, v in trained.items() if k != "command"}}
    return made


def load_run_or_weights(path: str | Path) -> tuple[PerceptionConfig, dict]:
    """(config, EMA params) from a `perception-train` run folder (its newest checkpoint) or from an
    exported weights folder."""
    path = Path(path)
    if not (path / "metrics.jsonl").is_file():
        return load_weights(path)
    from tactful_jax.perception.train import init_state

    config = build_config(PerceptionConfig, checkpoints.read_config(path))
    _, state = checkpoints.restore_latest(path, init_state(config))
    return config, state.ema_params
