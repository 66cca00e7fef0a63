"""MuJoCo Warp (`SceneConfig(impl="warp")`) against MuJoCo C: the same scene, contacts and forces.

Warp keeps the contacts of a whole batch in one buffer, so these tests also check what is per
scene and what is not: taxel forces from a scene's own constraint rows, holding finished scenes.
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

pytest.importorskip("warp", reason="SceneConfig(impl='warp') needs warp-lang (the dev extra installs it)")

from tactful_jax import sim  # noqa: E402
from tactful_jax.agents.rollout import hold_finished  # noqa: E402
from tactful_jax.sim import press  # noqa: E402
from tactful_jax.sim import taxels as tx  # noqa: E402

BATCH = 2
PRESS_DEPTHS_M = np.array([0.5, 2.0, 4.0]) * 1e-3


@pytest.fixture(scope="module")
def warp_scene():
    return sim.make_scene(sim.SceneConfig(impl="warp", warp_scenes=BATCH))


@pytest.fixture(scope="module")
def warp_fns(warp_scene):
    reset = jax.jit(jax.vmap(lambda k: sim.reset(warp_scene, k)))
    step = jax.jit(jax.vmap(lambda s, a: sim.step(warp_scene, s, a)))
    return reset, step


def test_warp_fingertip_press_forces_match_mujoco_c():
    scene = sim.make_scene(sim.SceneConfig(objects=("cube",), impl="warp", warp_scenes=len(PRESS_DEPTHS_M)))
    c_datas, batch, n = press.fingertip_press(scene, PRESS_DEPTHS_M)
    out = jax.jit(jax.vmap(lambda d: sim.physics_steps(scene, d, n)))(batch)
    model = tx.make_taxel_model(scene)
    reading = jax.jit(jax.vmap(lambda d: tx.sense(model, d, *sim.object_poses(scene, d))))(out)
    body = scene.mj_model.body("index_dist").id
    link = list(model.hand_body_ids).index(body)
    c_force = np.array([press.c_link_normal_force(scene.mj_model, d, body) for d in c_datas])
    np.testing.assert_allclose(np.asarray(reading.link_force_n)[:, link], c_force, rtol=1e-2)
    # every world's own force: the buffer holds all three presses, each reads only its own
    np.testing.assert_allclose(np.asarray(reading.force_n).sum(1), c_force, rtol=1e-2)
    others = np.delete(np.asarray(reading.link_force_n), link, axis=1)
    assert np.abs(others).max() < 1e-3 * c_force.min()
    assert not np.asarray(jax.vmap(lambda d: sim.contact_overflow(scene, d))(out)).any()


def test_a_batch_beyond_warp_scenes_is_told_it_lost_contacts():
    # room for 1 scene x 4 contacts; three presses make 5 contacts each (4 cube corners, 1 fingertip)
    scene = sim.make_scene(sim.SceneConfig(objects=("cube",), impl="warp", warp_scenes=1, max_contact_points=4))
    _, batch, _ = press.fingertip_press(scene, PRESS_DEPTHS_M, n_steps=1)
    out = jax.jit(jax.vmap(lambda d: sim.physics_steps(scene, d, 2)))(batch)
    assert np.asarray(jax.vmap(lambda d: sim.contact_overflow(scene, d))(out)).all()


def test_warp_matches_mujoco_c_on_a_scripted_motion(warp_scene, warp_fns):
    """As the MJX-JAX test: lowering, turning and closing the hand over 30 control steps."""
    reset, step = warp_fns
    scene, m = warp_scene, warp_scene.mj_model
    jax_scene = sim.make_scene(dataclasses.replace(warp_scene.config, impl="jax", warp_scenes=0))
    keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
    s = reset(keys)
    ref = jax.jit(jax.vmap(lambda k: sim.reset(jax_scene, k)))(keys)
    np.testing.assert_allclose(np.asarray(s.data.qpos), np.asarray(ref.data.qpos), atol=1e-6)  # the same reset
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.data.qpos[1], np.float64)
    d.mocap_pos[:], d.mocap_quat[:] = np.asarray(s.data.mocap_pos[1]), np.asarray(s.data.mocap_quat[1])
    d.ctrl[:] = np.asarray(s.data.ctrl[1])
    mujoco.mj_forward(m, d)
    worst = 0.0
    for t in range(30):
        a = jnp.zeros((BATCH, 12)).at[:, 2].set(-0.6).at[:, 5].set(0.5 * np.sin(t / 5)).at[:, 6:].set(0.4)
        s = step(s, a)
        d.mocap_pos[:], d.mocap_quat[:] = np.asarray(s.data.mocap_pos[1]), np.asarray(s.data.mocap_quat[1])
        d.ctrl[:] = np.asarray(s.data.ctrl[1])
        for _ in range(scene.config.substeps):
            mujoco.mj_step(m, d)
        worst = max(worst, np.abs(np.asarray(s.data.qpos[1]) - d.qpos).max())
    assert worst < 2e-3, worst


def test_holding_finished_warp_scenes_keeps_their_state_and_the_shared_buffer(warp_scene, warp_fns):
    reset, step = warp_fns
    s = reset(jax.random.split(jax.random.PRNGKey(1), BATCH))
    new = step(s, jnp.zeros((BATCH, 12)).at[:, 2].set(-1.0))
    held = jax.jit(hold_finished)(jnp.array([True, False]), new, s)
    np.testing.assert_array_equal(np.asarray(held.data.qpos[0]), np.asarray(s.data.qpos[0]))
    np.testing.assert_array_equal(np.asarray(held.data.qpos[1]), np.asarray(new.data.qpos[1]))
    force = lambda st: np.asarray(st.data._impl.efc__force)  # noqa: E731  (per scene: [B, njmax])
    np.testing.assert_array_equal(force(held), np.stack([force(s)[0], force(new)[1]]))
    # the batch's contact buffer is one leaf, not per scene: the newest step's
    np.testing.assert_array_equal(np.asarray(held.data._impl.contact__geom), np.asarray(new.data._impl.contact__geom))
    with pytest.raises(ValueError, match="warp_scenes"):
        sim.SceneConfig(impl="warp")
    with pytest.raises(ValueError, match=f"3 scenes stepped together under MuJoCo Warp.*warp_scenes is {BATCH}"):
        sim.check_batch(warp_scene, 3)
    sim.check_batch(warp_scene, BATCH)
    with pytest.raises(ValueError, match="unknown MJX impl"):
        sim.SceneConfig(impl="cuda")
    with pytest.raises(ValueError, match="unknown warp_graph_mode 'cuda'"):
        sim.SceneConfig(impl="warp", warp_scenes=1, warp_graph_mode="cuda")
    with pytest.raises(ValueError, match="impl='warp' only"):
        sim.SceneConfig(warp_graph_mode="none")


def test_warp_graph_mode_reaches_the_model_and_leaves_results_alone(warp_scene, warp_fns):
    reset, step = warp_fns
    scene = sim.make_scene(dataclasses.replace(warp_scene.config, warp_graph_mode="none"))
    assert int(scene.mjx_model.opt._impl.graph_mode) == 0 and int(warp_scene.mjx_model.opt._impl.graph_mode) != 0
    step_none = jax.jit(jax.vmap(lambda s, a: sim.step(scene, s, a)))
    s = reset(jax.random.split(jax.random.PRNGKey(2), BATCH))
    a = jnp.zeros((BATCH, 12)).at[:, 2].set(-1.0).at[:, 6:].set(0.5)
    x, y = s, s
    for _ in range(3):
        x, y = step(x, a), step_none(y, a)
    np.testing.assert_allclose(np.asarray(y.data.qpos), np.asarray(x.data.qpos), atol=1e-6)
