import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from tactful_jax import sim
from tactful_jax.sim import hand, object_positions, ur10e

BATCH = 4  # as in conftest.py


@pytest.fixture(scope="module")
def start(batched):
    reset, _, _ = batched
    return reset(jax.random.split(jax.random.PRNGKey(0), BATCH))


def test_scene_counts(scene):
    m = scene.mj_model
    assert m.nmocap == 1 and m.nu == 6 and m.neq == 7  # 6 couplings + the hand weld
    assert m.nq == 7 + 12 + 7 * scene.num_objects
    assert [m.actuator(i).name for i in range(m.nu)] == list(hand.HAND_ACTUATORS)
    # Shallow tree: world > palm > thumb_prox > thumb_mid > thumb_dist.
    depth = np.zeros(m.nbody, int)
    for b in range(1, m.nbody):
        depth[b] = depth[m.body_parentid[b]] + 1
    assert depth.max() == 4
    assert m.npair > 0 and np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)


def test_resets_never_overlap_and_start_safe(scene):
    reset = jax.jit(jax.vmap(lambda k: sim.reset(scene, k)))
    states = reset(jax.random.split(jax.random.PRNGKey(1), 256))
    pos = np.asarray(object_positions(scene, states))  # [B, n, 3]
    r = scene.object_footprint_m
    gap = scene.config.placement_gap_m
    lo, hi = scene.config.bin.lower_m, scene.config.bin.upper_m
    for i in range(scene.num_objects):
        assert np.all(pos[:, i, :2] - r[i] >= lo[:2] - 1e-6) and np.all(pos[:, i, :2] + r[i] <= hi[:2] + 1e-6)
        for j in range(i + 1, scene.num_objects):
            d = np.linalg.norm(pos[:, i, :2] - pos[:, j, :2], axis=1)
            assert np.all(d >= r[i] + r[j] + gap - 1e-6)
    # Random placements really vary.
    assert pos[:, 0, 0].std() > 0.05
    # The whole hand starts above the bin walls, the arm inside its limits.
    xpos = np.asarray(states.data.geom_xpos)
    hand_geoms = [scene.mj_model.geom(g).id for g in hand.HAND_GEOMS]
    assert xpos[:, hand_geoms, 2].min() > scene.config.bin.wall_height_m
    q = np.asarray(states.arm_q)
    assert np.all(q >= ur10e.JOINT_LOWER_RAD) and np.all(q <= ur10e.JOINT_UPPER_RAD)
    # The IK start pose is reached: simulated palm at the arm's flange.
    flange = np.asarray(jax.vmap(ur10e.flange_pose)(states.arm_q)[0])
    np.testing.assert_allclose(np.asarray(states.data.xpos[:, scene.mj_model.body("palm").id]), flange, atol=1e-4)


def test_reset_and_step_trees_identical_and_no_retrace(scene, batched, start):
    _, step, traces = batched
    zero = jnp.zeros((BATCH, 12))
    s_reset = jax.eval_shape(lambda: start)
    s_step = jax.eval_shape(step, start, zero)
    assert jax.tree.structure(s_reset) == jax.tree.structure(s_step)
    for a, b in zip(jax.tree.leaves(s_reset), jax.tree.leaves(s_step), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    s = step(start, zero)
    s = step(s, zero + 0.1)
    jax.block_until_ready(s)
    assert traces["step"] == 1


def test_objects_dropped_come_to_rest_inside_the_bin(scene, batched, start):
    _, step, _ = batched
    # Drop every object from 3 cm above its resting pose.
    qpos = start.data.qpos
    for adr in scene.object_qpos_adr:
        qpos = qpos.at[:, adr + 2].add(0.03)
    s = start.replace(data=start.data.replace(qpos=qpos))
    for _ in range(30):  # 1.5 s
        s = step(s, jnp.zeros((BATCH, 12)))
    pos0 = np.asarray(object_positions(scene, start))
    pos = np.asarray(object_positions(scene, s))
    assert np.isfinite(np.asarray(s.data.qpos)).all()
    lo, hi = scene.config.bin.lower_m, scene.config.bin.upper_m
    assert np.all(pos >= lo - 1e-3) and np.all(pos <= hi)
    assert np.abs(pos[..., 2] - pos0[..., 2]).max() < 0.005  # back on the floor, upright
    assert np.abs(pos[..., :2] - pos0[..., :2]).max() < 0.02  # no explosion or wandering
    assert np.abs(np.asarray(s.data.qvel)[:, 19:]).max() < 0.05  # at rest


def test_commanded_delta_pose_reached_in_free_space(scene, batched, start):
    _, step, _ = batched
    action = jnp.zeros((BATCH, 12)).at[:, 0].set(0.5).at[:, 2].set(-0.5).at[:, 5].set(0.4)
    s = start
    p0 = np.asarray(jax.vmap(ur10e.flange_pose)(start.arm_q)[0])
    for _ in range(5):
        s = step(s, action)
    for _ in range(10):  # settle
        s = step(s, jnp.zeros((BATCH, 12)))
    p_cmd, q_cmd = jax.vmap(ur10e.flange_pose)(s.arm_q)
    # Arm (IK) reached the commanded displacement ...
    np.testing.assert_allclose(np.asarray(p_cmd) - p0, np.tile([0.025, 0.0, -0.025], (BATCH, 1)), atol=2e-4)
    # ... and the simulated hand tracks the arm's flange.
    palm = scene.mj_model.body("palm").id
    np.testing.assert_allclose(np.asarray(s.data.xpos[:, palm]), np.asarray(p_cmd), atol=2e-3)
    dots = np.abs(np.sum(np.asarray(s.data.xquat[:, palm]) * np.asarray(q_cmd), axis=-1))
    assert np.all(dots > np.cos(0.01 / 2))  # within 10 mrad


def test_hand_targets_clipped_to_ranges_and_actions_counted(scene, batched, start):
    _, step, _ = batched
    s = start
    for _ in range(30):
        s = step(s, jnp.zeros((BATCH, 12)).at[:, 6:].set(3.0))
    np.testing.assert_allclose(np.asarray(s.data.ctrl), np.tile(scene.actuator_upper, (BATCH, 1)), atol=1e-6)
    assert np.all(np.asarray(s.clipped_actions) == 30 * 6)
    # Fingers flexed, with the distal joints following the coupling.
    q = np.asarray(jax.vmap(lambda st: sim.hand_joint_angles(scene, st))(s))
    names = list(hand.HAND_JOINTS)
    j1, j2 = q[:, names.index("index_j1")], q[:, names.index("index_j2")]
    assert np.all(j1 > 1.0)
    np.testing.assert_allclose(j2, hand.FINGER_COUPLING * j1, atol=0.03)


def test_mjx_matches_mujoco_c_on_a_scripted_motion(scene, batched, start):
    """30 control steps (300 physics steps): lowering, turning and closing the hand, objects resting."""
    _, step, _ = batched
    m = scene.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(start.data.qpos[0], np.float64)
    d.mocap_pos[:] = np.asarray(start.data.mocap_pos[0])
    d.mocap_quat[:] = np.asarray(start.data.mocap_quat[0])
    d.ctrl[:] = np.asarray(start.data.ctrl[0])
    mujoco.mj_forward(m, d)
    s = start
    worst = 0.0
    for t in range(30):
        a = jnp.zeros((BATCH, 12)).at[:, 2].set(-0.6).at[:, 5].set(0.5 * np.sin(t / 5)).at[:, 6:].set(0.4)
        s = step(s, a)
        d.mocap_pos[:] = np.asarray(s.data.mocap_pos[0])
        d.mocap_quat[:] = np.asarray(s.data.mocap_quat[0])
        d.ctrl[:] = np.asarray(s.data.ctrl[0])
        for _ in range(scene.config.substeps):
            mujoco.mj_step(m, d)
        worst = max(worst, np.abs(np.asarray(s.data.qpos[0]) - d.qpos).max())
    assert worst < 2e-3, worst


def test_bad_scene_configs_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown object name.*'mug'"):
        sim.SceneConfig(objects=("cube", "mug"))
    with pytest.raises(ValueError, match="empty"):
        sim.SceneConfig(objects=())
    with pytest.raises(ValueError, match="bin too small"):
        sim.make_scene(sim.SceneConfig(objects=("cube",) * 5, bin=sim.BinSpec(inner_half_m=(0.1, 0.1))))
    with pytest.raises(ValueError, match="multiple of timestep"):
        sim.SceneConfig(timestep_s=0.004, control_dt_s=0.05)
    with pytest.raises(ValueError, match="positive"):
        sim.BinSpec(inner_half_m=(0.2, -0.1))
    with pytest.raises(ValueError, match="max_hull_vertices"):
        sim.SceneConfig(max_hull_vertices=3)
    for bad in (0.0, -1.0, float("nan"), "1000"):
        with pytest.raises(ValueError, match="object_mass_scale must be a positive number"):
            sim.SceneConfig(object_mass_scale=bad)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="max_geom_pairs must be -1"):
            sim.SceneConfig(max_geom_pairs=bad)


def test_static_objects_scene_keeps_a_fingers_contact_the_walls_crowd_out_of_24_pairs():
    """The hand in the middle of the bin, the cube 2 mm into the index fingertip: MuJoCo C has the
    contact. MJX ranks each geom-type group's pairs by bounding-sphere distance and, capped at 24, the
    bin walls' pairs (their spheres 0.22-0.27 m) outrank it, so it is culled; `configs/paper_static.json`
    (every pair, -1) keeps it, as deep as C has it."""
    import dataclasses

    from mujoco import mjx
    from mujoco.mjx._src import collision_driver

    from tactful_jax.cli.config import load_config

    task = load_config("paper_static")
    assert task.scene.max_geom_pairs == -1
    found = {}
    for pairs in (-1, 24):
        m = sim.make_scene(dataclasses.replace(task.scene, max_geom_pairs=pairs)).mj_model
        d = mujoco.MjData(m)
        hand_adr = m.jnt_qposadr[m.joint("hand_free").id]
        d.qpos[hand_adr : hand_adr + 3] = [0.70, 0.0, 0.0]  # the bin's centre (x, y)
        mujoco.mj_forward(m, d)
        finger, cube = m.geom("index_dist_g").id, m.geom("obj0_cube_g0").id
        adr = m.jnt_qposadr[m.body_jntadr[m.geom_bodyid[cube]]]
        side = d.geom_xmat[finger].reshape(3, 3)[:, 0]
        d.qpos[adr : adr + 3] += (
            d.geom_xpos[finger] - side * (m.geom_size[finger][0] + 0.03 - 0.002) - d.geom_xpos[cube]
        )
        mujoco.mj_forward(m, d)
        c_depth = [d.contact.dist[i] for i in range(d.ncon) if {*d.contact.geom[i]} == {finger, cube}]
        assert len(c_depth) >= 1  # the capsule's side on the face: MuJoCo C gives its two ends
        np.testing.assert_allclose(c_depth, -0.002, atol=1e-6)
        contact = jax.jit(collision_driver.collision)(mjx.put_model(m), mjx.put_data(m, d))._impl.contact
        geom, dist = np.asarray(contact.geom), np.asarray(contact.dist)
        found[pairs] = dist[(np.sort(geom, axis=1) == sorted((finger, cube))).all(axis=1) & (dist < 0)]
        if pairs == 24:  # what crowds it out: the 24 capsule-box pairs nearest by bounding sphere
            group = next(v for k, v in collision_driver._geom_groups(m).items() if tuple(map(int, k.types)) == (3, 6))
            g = np.array([(a, b) for a, b, _ in group])
            sphere = np.linalg.norm(d.geom_xpos[g[:, 1]] - d.geom_xpos[g[:, 0]], axis=1) - m.geom_rbound[g].sum(axis=1)
            kept = g[np.argsort(sphere)[:24]]
            assert sum("wall" in m.geom(int(b)).name for _, b in kept) == 22
            assert [finger, cube] not in kept.tolist()
    assert found[-1].size >= 1
    np.testing.assert_allclose(found[-1], -0.002, atol=1e-4)
    assert found[24].size == 0


def _quat_mat(q) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q, np.float64))
    return mat.reshape(3, 3)


def _hulls(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    """{mesh name: its collision hull's vertices} (MuJoCo's hull graph, which MJX collides)."""
    out = {}
    for i in range(m.nmesh):
        v = m.mesh_vert[m.mesh_vertadr[i] : m.mesh_vertadr[i] + m.mesh_vertnum[i]]
        g = m.mesh_graph[m.mesh_graphadr[i] :]
        out[m.mesh(i).name] = v[g[2 + g[0] : 2 + 2 * g[0]]]
    return out


def test_coarse_collision_hulls_lie_inside_the_full_ones_and_settle(scene, start):
    from scipy.spatial import ConvexHull

    from tactful_jax.sim.scene import build_spec

    full, _ = build_spec(sim.SceneConfig())
    coarse, _ = build_spec(sim.SceneConfig(max_hull_vertices=24))
    full_m, coarse_m = full.compile(), coarse.compile()
    full_h, coarse_h = _hulls(full_m), _hulls(coarse_m)
    assert len(full_h["obj1_deformed_cylinder_m0"]) > 24  # the cap changes something
    # The same bodies: mass, centre of mass and inertia are the full hulls'.
    for field in ("body_mass", "body_ipos", "body_inertia"):
        np.testing.assert_allclose(getattr(coarse_m, field), getattr(full_m, field), rtol=1e-6, atol=1e-9)
    for name, hv in coarse_h.items():
        assert len(hv) <= 24, name
        i = full_m.mesh(name).id  # both in the full mesh's frame (MuJoCo recentres meshes on their own centroid)
        rot = lambda m, v, i=i: v @ _quat_mat(m.mesh_quat[i]).T + m.mesh_pos[i]  # noqa: E731
        hv, full = rot(coarse_m, hv), rot(full_m, full_h[name])
        eq = ConvexHull(full).equations  # n . x + d <= 0 inside
        assert np.max(hv @ eq[:, :3].T + eq[:, 3]) < 1e-7, name  # inscribed: no collision outside the surface
        eq_c = ConvexHull(hv).equations
        outside = np.max(full @ eq_c[:, :3].T + eq_c[:, 3], axis=1)  # distance past the coarse hull
        assert np.max(outside) < 0.003, (name, np.max(outside))  # the documented bound, 2.2 mm + margin
    # MuJoCo C, from a reset of the full scene (same bodies and joints): objects dropped on the
    # coarse hulls come to rest inside the bin.
    d = mujoco.MjData(coarse_m)
    for field in ("qpos", "ctrl", "mocap_pos", "mocap_quat"):
        getattr(d, field)[:] = np.asarray(getattr(start.data, field)[0])
    for _ in range(400):  # 2 s
        mujoco.mj_step(coarse_m, d)
    adr = scene.object_qpos_adr
    pos = d.qpos[adr[:, None] + np.arange(3)]
    bin_spec = scene.config.bin
    assert np.isfinite(d.qpos).all() and np.abs(d.qvel).max() < 0.05
    assert np.all(np.abs(pos[:, :2] - np.asarray(bin_spec.center_m[:2])) < np.asarray(bin_spec.inner_half_m)), pos


def test_object_mass_scale_holds_objects_against_the_safety_limit_force(scene, start):
    """MuJoCo C, from a reset: each object pushed sideways with the 40 N safety limit, 4 cm above its
    centre of mass, for 1 s. At the default mass (52-104 g) it is swept away; at object_mass_scale
    1000 it stays put (under 1 mm, no tipping), and only the objects' mass and inertia changed."""
    from tactful_jax.sim.scene import build_spec

    light = build_spec(sim.SceneConfig())[0].compile()
    heavy = build_spec(sim.SceneConfig(object_mass_scale=1000.0))[0].compile()
    ids = scene.object_body_ids
    np.testing.assert_allclose(heavy.body_mass[ids], 1000 * light.body_mass[ids], rtol=1e-6)
    np.testing.assert_allclose(heavy.body_inertia[ids], 1000 * light.body_inertia[ids], rtol=1e-6)
    np.testing.assert_allclose(heavy.body_ipos, light.body_ipos, atol=1e-9)
    others = np.setdiff1d(np.arange(light.nbody), ids)
    np.testing.assert_array_equal(heavy.body_mass[others], light.body_mass[others])
    adr = scene.object_qpos_adr
    moved = {}
    for label, m in (("light", light), ("heavy", heavy)):
        d = mujoco.MjData(m)
        for field in ("qpos", "ctrl", "mocap_pos", "mocap_quat"):
            getattr(d, field)[:] = np.asarray(getattr(start.data, field)[0])
        for _ in range(200):  # settle 1 s
            mujoco.mj_step(m, d)
        before = d.qpos[adr[:, None] + np.arange(7)].copy()
        push = np.array([40.0, 0.0, 0.0])  # in +x, 4 cm above the centre of mass: the force there plus its moment
        d.xfrc_applied[ids] = np.concatenate([push, np.cross([0.0, 0.0, 0.04], push)])
        for _ in range(200):  # 1 s
            mujoco.mj_step(m, d)
        after = d.qpos[adr[:, None] + np.arange(7)]
        moved[label] = np.linalg.norm(after[:, :3] - before[:, :3], axis=1)
        tilt = 2 * np.arccos(np.clip(np.abs(np.sum(after[:, 3:] * before[:, 3:], axis=1)), 0, 1))
        moved[label + "_tilt"] = tilt
    assert np.all(moved["light"] > 0.05), moved
    assert np.all(moved["heavy"] < 0.001) and np.all(moved["heavy_tilt"] < 0.01), moved
