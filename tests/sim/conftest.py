"""Session-wide compiled scene functions: every sim test shares one compile of reset and step."""

import jax
import pytest

from tactful_jax import sim

BATCH = 4


@pytest.fixture(scope="session")
def scene():
    return sim.make_scene(sim.SceneConfig())


@pytest.fixture(scope="session")
def batched(scene):
    """(reset(keys), step(states, actions)) jitted over a batch of BATCH scenes, and a trace counter."""
    traces = {"step": 0}

    def _step(state, action):
        traces["step"] += 1
        return sim.step(scene, state, action)

    reset = jax.jit(jax.vmap(lambda k: sim.reset(scene, k)))
    step = jax.jit(jax.vmap(_step))
    return reset, step, traces
