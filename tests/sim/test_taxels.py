import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from tactful_jax import sim
from tactful_jax.geometry import quat_to_mat
from tactful_jax.sim import hand, objects, press
from tactful_jax.sim import taxels as tx

PRESS_DEPTHS_M = np.array([0.5, 1.0, 2.0, 3.0, 4.0]) * 1e-3


@pytest.fixture(scope="module")
def cube_scene():
    return sim.make_scene(sim.SceneConfig(objects=("cube",)))


@pytest.fixture(scope="module")
def pressed(cube_scene):
    """Index fingertip pressed onto the cube (MuJoCo C datas, MJX datas batched over depths)."""
    c_datas, batch, n_steps = press.fingertip_press(cube_scene, PRESS_DEPTHS_M)
    run = jax.jit(jax.vmap(lambda x: sim.physics_steps(cube_scene, x, n_steps)))
    return c_datas, run(batch)


def test_fingertip_press_lights_a_patch_and_sums_to_mujoco_c_force(cube_scene, pressed):
    scene = cube_scene
    model = tx.make_taxel_model(scene)
    c_datas, mjx_data = pressed
    readings = jax.jit(jax.vmap(lambda dd: tx.sense(model, dd, *sim.object_poses(scene, dd))))(mjx_data)
    layout = hand.load_taxel_layout(sim.scene.mjcf_path("rh56_taxels.csv"))
    on_tip = layout.link == "index_dist"
    body = scene.mj_model.body("index_dist").id
    sums, c_forces = [], []
    for i, dc in enumerate(c_datas):
        f = np.asarray(readings.force_n[i])
        active = f > 1e-3
        assert active[on_tip].sum() >= 4, active[on_tip].sum()  # a patch, not one taxel
        assert not active[~on_tip].any()  # nothing elsewhere
        tip_patch = np.flatnonzero(on_tip & active)
        names = {layout.patches[layout.patch[t]].name for t in tip_patch}
        assert names <= {"index_tip"}, names
        # Neighbours: the active taxels of the 3x3 tip grid form a connected set.
        cells = {(layout.row[t], layout.col[t]) for t in tip_patch}
        assert _connected(cells)
        sums.append(f[on_tip].sum())
        c_forces.append(press.c_link_normal_force(scene.mj_model, dc, body))
    sums, c_forces = np.array(sums), np.array(c_forces)
    assert np.all(np.diff(c_forces) > 0) and np.all(np.diff(sums) > 0)  # deeper press, more force
    rel = np.abs(sums - c_forces) / c_forces
    assert rel.max() < 0.05, (sums, c_forces)


def _connected(cells):
    cells = set(cells)
    todo, seen = [next(iter(cells))], set()
    while todo:
        r, c = todo.pop()
        if (r, c) in seen:
            continue
        seen.add((r, c))
        todo += [(r + dr, c + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (r + dr, c + dc) in cells]
    return seen == cells


@pytest.mark.parametrize("name", objects.OBJECT_NAMES)
def test_object_sdf_matches_trimesh_at_random_poses(name):
    scene = sim.make_scene(sim.SceneConfig(objects=(name,)))
    model = tx.make_taxel_model(scene)
    obj = objects.load_object(name)
    rng = np.random.default_rng(3)
    pos = np.array([0.6, 0.1, 0.02])
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    local = obj.surface_points[rng.choice(len(obj.surface_points), 400)] + rng.normal(scale=0.005, size=(400, 3))
    r = np.asarray(quat_to_mat(jnp.asarray(quat)))
    world = local @ r.T + pos
    got = np.asarray(tx.object_sdf(model, jnp.asarray(pos[None], jnp.float32), jnp.asarray(quat[None], jnp.float32),
                                   jnp.asarray(world, jnp.float32)))[0]  # fmt: skip
    ref = -trimesh.proximity.signed_distance(obj.mesh(), local)
    err = np.abs(got - ref)
    assert np.median(err) < 5e-4 and np.quantile(err, 0.95) < 1.5e-3, (np.median(err), err.max())
    assert np.all(np.sign(got[np.abs(ref) > 2e-3]) == np.sign(ref[np.abs(ref) > 2e-3]))


def test_no_contact_reads_zero_and_sensor_model(scene, batched):
    reset, _, _ = batched
    states = reset(jax.random.split(jax.random.PRNGKey(5), 4))
    model = tx.make_taxel_model(scene)
    readings = jax.vmap(lambda s: tx.sense(model, s.data, sim.object_positions(scene, s), sim.object_quats(scene, s)))(
        states
    )
    assert np.all(np.asarray(readings.force_n) == 0.0) and np.isfinite(np.asarray(readings.pos_m)).all()
    assert np.all(np.asarray(readings.touched) == -1)
    cfg = tx.SensorConfig()
    nominal = tx.nominal_sensor_params()
    counts, _ = tx.sensor_read(cfg, nominal, tx.sensor_init(cfg), readings.force_n[0], jax.random.PRNGKey(0))
    assert np.all(np.asarray(counts) == 0)
    # Quantised, saturated readings are integers in [0, 4095], never NaN, even for wild inputs.
    params = tx.sample_sensor_params(jax.random.PRNGKey(1))
    wild = jnp.asarray(np.random.default_rng(0).normal(scale=20.0, size=hand.NUM_TAXELS), jnp.float32)
    counts, _ = tx.sensor_read(cfg, params, tx.sensor_init(cfg), wild, jax.random.PRNGKey(2))
    c = np.asarray(counts)
    assert not np.isnan(c).any() and c.min() >= 0 and c.max() <= 4095 and np.all(c == np.round(c))
    assert c.max() == 4095  # saturation reached
    assert np.all(c[~np.asarray(params.alive)] == 0)
    # Hand-computed: 2.5 N of a 10 N full scale at gain 1 is 1023.75 -> 1024 counts.
    one = jnp.zeros(hand.NUM_TAXELS).at[7].set(2.5)
    counts, _ = tx.sensor_read(cfg, nominal, tx.sensor_init(cfg), one, jax.random.PRNGKey(3))
    assert float(counts[7]) == 1024.0


def test_latency_delays_readings_by_n_steps():
    cfg = tx.SensorConfig(latency_steps=2, noise=False)
    params = tx.nominal_sensor_params()
    state = tx.sensor_init(cfg)
    outs = []
    for t in range(5):
        f = jnp.full(hand.NUM_TAXELS, float(t + 1))
        counts, state = tx.sensor_read(cfg, params, state, f, jax.random.PRNGKey(t))
        outs.append(float(counts[0]))
    assert outs == [0.0, 0.0, round(1 / 10 * 4095), round(2 / 10 * 4095), round(3 / 10 * 4095)]
    with pytest.raises(ValueError, match="latency"):
        tx.SensorConfig(latency_steps=-1)


def test_tactile_points_drop_bin_surfaces(cube_scene, pressed):
    model = tx.make_taxel_model(cube_scene)
    _, mjx_data = pressed
    reading = tx.sense(model, jax.tree.map(lambda x: x[-1], mjx_data), *sim.object_poses(cube_scene, jax.tree.map(
        lambda x: x[-1], mjx_data)))  # fmt: skip
    pts, mask, overflow = tx.tactile_points(model, reading)
    assert int(mask.sum()) >= 4 and int(overflow) == 0
    # Every reported point is on the cube's top face (z ~ 0.06), none on the bin.
    z = np.asarray(pts)[np.asarray(mask), 2]
    assert np.all(np.abs(z - 0.06) < 0.004)
    # Taxels near the floor are dropped: pretend every taxel touches the bin.
    as_bin = reading.replace(touched=jnp.full_like(reading.touched, 1))
    _, mask, _ = tx.tactile_points(model, as_bin)
    assert int(mask.sum()) == 0


def test_shape_sdf_places_any_shape_at_any_pose_like_scipy():
    """Any library shape stood at any pose (repeats allowed), against SciPy's trilinear
    `map_coordinates` on the same grid plus the distance to the grid box outside it."""
    from scipy.ndimage import map_coordinates as scipy_map
    from scipy.spatial.transform import Rotation

    scene = sim.make_scene(sim.SceneConfig())
    model = tx.make_taxel_model(scene)
    rng = np.random.default_rng(11)
    shape = np.array([2, 0, 2, 1])
    pos = rng.uniform([0.5, -0.1, 0.0], [0.7, 0.1, 0.05], size=(4, 3))
    quat = Rotation.random(4, random_state=1).as_quat()[:, [3, 0, 1, 2]]
    points = pos[0] + rng.normal(scale=0.06, size=(300, 3))  # inside and outside the grids
    got = np.asarray(tx.shape_sdf(model, jnp.asarray(shape), jnp.asarray(pos, jnp.float32),
                                  jnp.asarray(quat, jnp.float32), jnp.asarray(points, jnp.float32)))  # fmt: skip
    for k, s in enumerate(shape):
        local = Rotation.from_quat(quat[k][[1, 2, 3, 0]]).inv().apply(points - pos[k])
        clamped = np.clip(local, model.sdf_lower_m[s], model.sdf_upper_m[s])
        coords = ((clamped - model.sdf_lower_m[s]) / model.sdf_resolution_m).T
        ref = scipy_map(model.sdf[s], coords, order=1, mode="nearest") + np.linalg.norm(local - clamped, axis=-1)
        np.testing.assert_allclose(got[k], ref, atol=2e-6)
