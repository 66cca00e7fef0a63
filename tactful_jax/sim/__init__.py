"""Simulation: robot and object assets, the MJX bin scene, differential IK."""

from tactful_jax.sim.scene import (
    BinSpec,
    Scene,
    SceneConfig,
    SimState,
    apply_action,
    ee_center,
    hand_joint_angles,
    make_scene,
    object_poses,
    object_positions,
    object_quats,
    physics_steps,
    reset,
    step,
)

__all__ = [
    "BinSpec",
    "Scene",
    "SceneConfig",
    "SimState",
    "apply_action",
    "ee_center",
    "hand_joint_angles",
    "make_scene",
    "object_poses",
    "object_positions",
    "object_quats",
    "physics_steps",
    "reset",
    "step",
]
