"""Orbax checkpoints with the resolved config saved beside them.

A run folder holds `config.json` (the resolved config, written once) and `checkpoints/<step>/`
(orbax). `restore_latest` needs a template pytree (e.g. a freshly initialised state) so the
restored arrays get the right structure, shapes and dtypes; a missing or empty folder is a clear
error, never a silent fresh start.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp


def config_to_dict(config) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


class CheckpointError(ValueError):
    """A checkpoint that should exist does not, or does not fit the template."""


def _abstract(x) -> bool:
    return isinstance(x, jax.ShapeDtypeStruct)


def _empty(x) -> bool:
    return 0 in np.shape(x)  # arrays, scalars and abstract arrays alike


def _put_back(restored, template):
    """A restored leaf as the template's: its empty array back; where the template is abstract
    (orbax then restores host arrays), on the device like an array template's."""
    if not _abstract(template):
        return template if _empty(template) else restored
    return jax.device_put(np.zeros(template.shape, template.dtype) if _empty(template) else restored)


def _fill_empty(tree):
    """Orbax cannot store zero-size arrays (e.g. MJX's empty `act`): store a 1-element stand-in;
    `restore_latest` puts the template's empty array back."""
    return jax.tree.map(lambda x: np.zeros((1,), x.dtype) if _empty(x) else x, tree)


def _manager(run_dir: Path, max_to_keep: int | None) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(Path(run_dir).resolve() / "checkpoints", options=options)


def save(run_dir: str | Path, step: int, state, config=None, max_to_keep: int | None = 3, extra: dict | None = None):
    """Save `state` at `step` (blocking until written) and the config JSON once."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if config is not None:
        (run_dir / "config.json").write_text(json.dumps(config_to_dict(config), indent=2))
    if extra is not None:
        (run_dir / "manifest.json").write_text(json.dumps(extra, indent=2))
    with _manager(run_dir, max_to_keep) as mngr:
        mngr.save(int(step), args=ocp.args.StandardSave(_fill_empty(jax.device_get(state))), force=True)
        mngr.wait_until_finished()


def latest_step(run_dir: str | Path) -> int | None:
    path = Path(run_dir) / "checkpoints"
    if not path.is_dir():
        return None
    with ocp.CheckpointManager(path.resolve()) as mngr:
        return mngr.latest_step()


def restore_latest(run_dir: str | Path, template, step: int | None = None):
    """(step, state) of the newest (or the given) checkpoint in `run_dir`. `template` gives the
    structure, shapes and dtypes: arrays, or abstract ones (`jax.eval_shape(init, key)`, which builds
    nothing)."""
    path = Path(run_dir) / "checkpoints"
    if not path.is_dir():
        raise CheckpointError(f"no checkpoints in {run_dir} (expected {path})")
    with ocp.CheckpointManager(path.resolve()) as mngr:
        step = mngr.latest_step() if step is None else step
        if step is None or step not in mngr.all_steps():
            raise CheckpointError(f"checkpoint step {step} not found in {path}; have {sorted(mngr.all_steps())}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _fill_empty(template))
        try:
            state = mngr.restore(step, args=ocp.args.StandardRestore(abstract))
        except (ValueError, KeyError) as e:
            raise CheckpointError(f"checkpoint {path / str(step)} does not fit this config: {e}") from e
        state = jax.tree.map(_put_back, state, template)
    return step, state


def read_config(run_dir: str | Path) -> dict:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise CheckpointError(f"{run_dir} has no config.json: not a tactful run folder")
    return json.loads(path.read_text())


def read_manifest(run_dir: str | Path) -> dict:
    """The run's provenance (`manifest.json`: commands and commit), {} when there is none."""
    path = Path(run_dir) / "manifest.json"
    return json.loads(path.read_text()) if path.is_file() else {}
