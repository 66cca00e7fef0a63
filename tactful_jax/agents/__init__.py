"""Agents and the wiring between the task and perception."""

from tactful_jax.agents.env_factory import make_env

__all__ = ["make_env"]
