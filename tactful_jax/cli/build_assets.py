"""`tactful build-assets`: regenerate everything in mjcf/ from the Python definitions."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tactful_jax.sim import hand, objects, ur10e
from tactful_jax.sim.scene import BinSpec


def bin_xml(spec: BinSpec = BinSpec()) -> str:
    """A standalone MJCF of the default bin (the scene builds the same geoms from its BinSpec)."""
    import mujoco

    from tactful_jax.sim.scene import _add_bin

    s = mujoco.MjSpec()
    s.modelname = "bin"
    _add_bin(s, spec)
    return s.to_xml()


def write_assets(out: Path, names=objects.OBJECT_NAMES, progress=print) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "objects").mkdir(exist_ok=True)
    (out / "rh56_hand.xml").write_text(hand.hand_xml())
    (out / "rh56_taxels.csv").write_text(hand.taxel_csv(hand.generate_taxel_layout()))
    (out / "ur10e.xml").write_text(ur10e.ur10e_xml())
    (out / "bin.xml").write_text(bin_xml())
    for name in names:
        progress(f"object {name}: mesh, collision pieces, surface sample, SDF grid")
        mesh, pieces = objects.build_object(name)
        (out / "objects" / f"{name}.xml").write_text(objects.object_xml(name, pieces, mesh.volume))
        np.savez_compressed(out / "objects" / f"{name}.npz", **objects.object_arrays(name, mesh))
