"""The hand's taxel forward kinematics against MuJoCo C's own kinematics of the scene."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tactful_jax.sim import hand as hand_lib
from tactful_jax.sim import kinematics as kin_lib
from tactful_jax.sim.taxels import make_taxel_model


def _random_hand(scene, rng):
    """A MuJoCo C data with the hand at a random pose and random actuated angles (distal joints
    through the couplings); returns (data, actuated angles)."""
    m = scene.mj_model
    d = mujoco.MjData(m)
    act = np.array([rng.uniform(*r) for r in hand_lib.ACTUATOR_RANGES])
    a = scene.hand_qpos_adr
    q = rng.normal(size=4)
    d.qpos[a : a + 3] = rng.uniform([0.4, -0.2, 0.1], [0.9, 0.2, 0.5])
    d.qpos[a + 3 : a + 7] = q / np.linalg.norm(q)
    coupled = {"thumb_j2": (1, hand_lib.THUMB_COUPLING[0]), "thumb_j3": (1, hand_lib.THUMB_COUPLING[1])}
    coupled |= {f"{f}_j2": (2 + i, hand_lib.FINGER_COUPLING) for i, f in enumerate(hand_lib.FINGERS)}
    for i, jn in enumerate(hand_lib.ACTUATOR_JOINTS):
        d.qpos[m.jnt_qposadr[m.joint(jn).id]] = act[i]
    for jn, (src, c) in coupled.items():
        d.qpos[m.jnt_qposadr[m.joint(jn).id]] = c * act[src]
    mujoco.mj_kinematics(m, d)
    return d, act


def test_taxel_positions_match_mujoco_kinematics(scene):
    kin = kin_lib.make_hand_kinematics(scene.mj_model)
    tm = make_taxel_model(scene)
    fk = jax.jit(lambda p, q, a: kin_lib.taxel_positions(kin, p, q, a))
    rng = np.random.default_rng(0)
    for _ in range(5):
        d, act = _random_hand(scene, rng)
        a = scene.hand_qpos_adr
        rot = d.xmat[tm.link_body].reshape(-1, 3, 3)
        want_pos = d.xpos[tm.link_body] + np.einsum("tij,tj->ti", rot, tm.pos_local_m)
        want_n = np.einsum("tij,tj->ti", rot, tm.normal_local)
        pos, normal = fk(jnp.asarray(d.qpos[a : a + 3], jnp.float32), jnp.asarray(d.qpos[a + 3 : a + 7], jnp.float32),
                         jnp.asarray(act, jnp.float32))  # fmt: skip
        np.testing.assert_allclose(pos, want_pos, atol=1e-5)
        np.testing.assert_allclose(normal, want_n, atol=1e-5)
        # The palm origin back from the end-effector site.
        palm_rot = d.xmat[scene.mj_model.body("palm").id].reshape(3, 3)
        palm = kin_lib.palm_from_ee(kin, jnp.asarray(d.site_xpos[scene.ee_site_id]), jnp.asarray(palm_rot))
        np.testing.assert_allclose(palm, d.qpos[a : a + 3], atol=1e-5)


def test_closing_a_finger_moves_only_its_taxels(scene):
    kin = kin_lib.make_hand_kinematics(scene.mj_model)
    p, q = jnp.zeros(3), jnp.array([1.0, 0, 0, 0])
    open_, _ = kin_lib.taxel_positions(kin, p, q, jnp.zeros(6))
    bent, _ = kin_lib.taxel_positions(kin, p, q, jnp.zeros(6).at[2].set(1.0))  # index
    moved = np.linalg.norm(np.asarray(bent - open_), axis=-1) > 1e-6
    index_links = [hand_lib.HAND_BODIES.index(b) for b in ("index_prox", "index_dist")]
    np.testing.assert_array_equal(moved, np.isin(kin.taxel_link, index_links))
