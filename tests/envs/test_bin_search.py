import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

from tactful_jax import sim
from tactful_jax.cli.config import load_config
from tactful_jax.envs import OBS_SIZE, OBS_SIZES, BinSearchEnv, RewardTuning, TaskConfig, randomize_model
from tactful_jax.sim.scene import EE_OFFSET_M, FINGER_REACH_M

B = 2
PENALTY = 2.5  # the module's env subtracts it when an episode fails


@pytest.fixture(scope="module")
def env():
    # Smoke config with a looser success rule so that a short scripted press can succeed.
    cfg = load_config("smoke", {"target": "cube", "success_chamfer_m": 0.06, "success_steps": 3})
    return BinSearchEnv(cfg, reward_weights=RewardTuning(failure_penalty=PENALTY).weights(cfg.taxels.max_points))


@pytest.fixture(scope="module")
def fns(env):
    traces = {"step": 0}

    def step(s, a):
        traces["step"] += 1
        return env.step(s, a)

    return jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(step)), traces


def _leaves(tree):
    return [(x.shape, x.dtype, getattr(x, "weak_type", False)) for x in jax.tree.leaves(tree)]


def test_sizes_identical_trees_and_no_retrace(env, fns):
    reset, step, traces = fns
    k = env.config.history
    assert OBS_SIZE == 2171 and env.action_size == 12
    assert env.observation_size == {"state": (k * 2171 + k,), "privileged_state": (k * 2171 + k + 7,)}
    s0 = reset(jax.random.split(jax.random.PRNGKey(0), B))
    s1 = step(s0, jnp.zeros((B, 12)))
    s2 = step(s1, jnp.zeros((B, 12)))
    assert jax.tree.structure(s0) == jax.tree.structure(s1)
    assert _leaves(s0) == _leaves(s1)
    assert traces["step"] == 1
    assert s2.obs["state"].shape == (B, k * 2171 + k)
    for leaf in jax.tree.leaves(s2.obs):
        assert np.isfinite(np.asarray(leaf)).all()
    # History: the mask fills from the newest slot; observations land in order.
    assert np.asarray(s0.pipeline_state.history_mask).sum(axis=1).tolist() == [1] * B
    assert np.asarray(s2.pipeline_state.history_mask).sum(axis=1).tolist() == [3] * B
    np.testing.assert_array_equal(s2.pipeline_state.history[:, -2], s1.pipeline_state.history[:, -1])


def test_critic_sees_only_the_target_pose(env, fns):
    reset, _, _ = fns
    s = reset(jax.random.split(jax.random.PRNGKey(1), B))
    ts = s.pipeline_state
    obs = s.obs
    np.testing.assert_array_equal(obs["privileged_state"][:, :-7], obs["state"])
    np.testing.assert_array_equal(obs["privileged_state"][:, -7:], ts.target_pose_noisy)
    sim0 = jax.tree.map(lambda x: x[0], ts.sim)
    target = int(ts.target[0])
    key = jax.random.PRNGKey(7)
    base = env._noisy_target_pose(sim0, target, key)
    true = np.asarray(sim.object_positions(env.scene, sim0))[target]
    assert np.linalg.norm(np.asarray(base[:3]) - true) <= env.config.pose_noise_m + 1e-6
    qpos = sim0.data.qpos
    for i, adr in enumerate(env.scene.object_qpos_adr):
        moved = sim0.replace(data=sim0.data.replace(qpos=qpos.at[adr : adr + 3].add(0.05)))
        out = env._noisy_target_pose(moved, target, key)
        if i == target:
            assert not np.allclose(out, base)
        else:  # moving a distractor changes nothing the critic sees
            np.testing.assert_array_equal(out, base)


def _press_actions(env, ts, phase):
    """A scripted hand: go over the target, press down until the taxels feel it, lift, repeat."""
    ee = jax.vmap(lambda s: sim.ee_center(env.scene, s))(ts.sim)
    tgt = jax.vmap(lambda s, t: sim.object_positions(env.scene, s)[t])(ts.sim, ts.target)
    offsets = jnp.array([[0.0, 0.0], [0.012, 0.0], [-0.012, 0.0], [0.0, 0.012], [0.0, -0.012]])
    goal_xy = tgt[:, :2] + offsets[phase % 5] + jnp.array([-0.009, 0.0])  # middle finger over the target
    dxy = jnp.clip((goal_xy - ee[:, :2]) / 0.01, -1, 1)
    # Fingertips are FINGER_REACH_M - EE_OFFSET below the end-effector centre: fast until 2 cm
    # above the target's top, then slowly.
    tip_z = ee[:, 2] - (FINGER_REACH_M - EE_OFFSET_M[2])
    top = tgt[:, 2] + 0.06
    down = jnp.where(tip_z > top + 0.02, -1.0, -0.3)
    return jnp.concatenate([dxy, down[:, None], jnp.zeros((ee.shape[0], 9))], axis=1)


def test_pressing_into_the_target_gives_points_falling_chamfer_and_success(env, fns):
    reset, step, _ = fns
    s = reset(jax.random.split(jax.random.PRNGKey(2), B))
    chamfers, points, phase = [], [], jnp.zeros(B, jnp.int32)
    succeeded = np.zeros(B, bool)
    for _ in range(38):
        a = _press_actions(env, s.pipeline_state, phase)
        f = np.asarray(s.pipeline_state.history[:, -1, 21 : 21 + 1062])
        touching = f.max(axis=1) > 0.05
        a = a.at[:, 2].set(jnp.where(jnp.asarray(touching), 1.0, a[:, 2]))  # lift on contact
        phase = phase + jnp.asarray(touching, jnp.int32)
        s = step(s, a)
        succeeded |= np.asarray(s.metrics["success"]) > 0
        chamfers.append(np.asarray(s.metrics["chamfer_m"]))
        points.append(np.asarray(s.metrics["points"]))
        if succeeded.all():
            break
    chamfers = np.array(chamfers)
    assert np.array(points)[-1].min() > 0  # new tactile points
    assert not np.asarray(s.metrics["failure_safety"]).any()
    for b in range(B):
        c = chamfers[:, b][chamfers[:, b] > 0]
        assert len(c) > 2 and c[-1] < c[0]  # the reconstruction improves
    assert succeeded.all()
    _check_chamfers_against_brute_force(env, s.pipeline_state)
    _check_placeholder_c_against_numpy(env, s.pipeline_state)


def _check_placeholder_c_against_numpy(env, ts):
    """c_t (pooled as points were stored) equals the features of the whole final cloud computed at
    once in NumPy; so does pooling that cloud in two installments (half, then the rest), 2 rows at a
    time."""
    b = env.config.scene.bin
    centre = np.array([b.center_m[0], b.center_m[1], b.wall_height_m / 2])
    c = np.asarray(ts.history[:, -1, -OBS_SIZES["c"] :])
    for i in range(c.shape[0]):
        n = int(ts.points.count[i])
        assert n >= 2
        feat = np.cos((np.asarray(ts.points.points[i, :n], np.float64) - centre) @ env._rff_w + env._rff_b)
        expected = np.concatenate([feat.mean(0), feat.max(0)])
        np.testing.assert_allclose(c[i], expected, atol=2e-5)
        one = jax.tree.map(lambda x, i=i: x[i], ts)
        p = one.placeholder_c
        fresh = one.replace(placeholder_c=p.replace(total=0 * p.total, peak=0 * p.peak - 1, folded=0 * p.folded))
        part = fresh.replace(points=fresh.points.replace(count=jnp.asarray(n // 2, jnp.int32)))
        part = env._fold_placeholder(part, rows=2)
        done = env._fold_placeholder(part.replace(points=one.points), rows=2)
        assert int(done.placeholder_c.folded) == n
        pooled = done.placeholder_c
        np.testing.assert_allclose(np.asarray(pooled.total) / n, feat.mean(0), atol=2e-5)
        np.testing.assert_allclose(np.asarray(pooled.peak), feat.max(0), atol=2e-5)


def _reference_chamfer(cloud, name, rot, pos, samples):
    """Chamfer-L2 of `cloud` to library shape `name` at (rot, pos): accuracy to the exact mesh
    (trimesh), completeness from the shape's ground-truth `samples` (brute force)."""
    import trimesh

    from tactful_jax.sim.objects import load_object

    acc = np.abs(trimesh.proximity.signed_distance(load_object(name).mesh(), rot.inv().apply(cloud - pos)))
    q = rot.apply(samples) + pos
    return acc.mean() + np.linalg.norm(cloud[:, None] - q[None], axis=-1).min(0).mean()


def _check_chamfers_against_brute_force(env, ts):
    """The env's Chamfers (target at gt_points, every object at identify_gt_points) equal the
    reference over the same cloud and the objects' true poses: within 0.5 mm for the target (the
    cloud lies on it: the SDF grid's interpolation error), within 5 % for the other objects (the
    cloud is off them, partly beyond their SDF grids, where the grid's value is a bound)."""
    from scipy.spatial.transform import Rotation

    pos = np.asarray(jax.vmap(lambda s: sim.object_positions(env.scene, s))(ts.sim))
    quat = np.asarray(jax.vmap(lambda s: sim.object_quats(env.scene, s))(ts.sim))
    names = env.config.scene.objects
    assert env.gt_points.shape[1] == env.config.gt_points
    assert env.identify_points.shape[1] == env.config.identify_gt_points
    for b in range(B):
        cloud = np.asarray(ts.points.points[b])[: int(ts.points.count[b])]
        rot = lambda o, b=b: Rotation.from_quat(quat[b, o][[1, 2, 3, 0]])  # noqa: E731
        t = int(ts.target[b])
        ref = _reference_chamfer(cloud, names[t], rot(t), pos[b, t], env.gt_points[t])
        np.testing.assert_allclose(ts.chamfer_m[b], ref, atol=5e-4)
        ref = [
            _reference_chamfer(cloud, names[o], rot(o), pos[b, o], env.identify_points[o]) for o in range(len(names))
        ]
        np.testing.assert_allclose(ts.identify_chamfer_m[b][t], ref[t], atol=5e-4)
        np.testing.assert_allclose(ts.identify_chamfer_m[b], ref, rtol=0.05)


def test_leaving_the_workspace_is_a_safety_failure(env, fns):
    reset, step, _ = fns
    s = reset(jax.random.split(jax.random.PRNGKey(3), B))
    up = jnp.zeros((B, 12)).at[:, 2].set(1.0)
    failed = np.zeros(B, bool)
    T = env.config.horizon
    for _ in range(30):
        active = ~failed
        s = step(s, up)
        stop = (np.asarray(s.metrics["failure_safety"]) > 0) & (np.asarray(s.done) > 0)
        # the paper's schedule by hand, and the penalty on the stop's step alone
        m = {k: np.asarray(s.metrics[k]) for k in ("steps", "r_contact", "r_explore", "r_recon")}
        frac = m["steps"] / T
        alpha, beta, lam = 0.1 + 0.4 * frac, 0.7 - 0.6 * frac, 0.2 + 0.4 * frac
        terms = alpha * m["r_contact"] + beta * m["r_explore"] - lam * m["r_recon"]
        np.testing.assert_allclose(np.asarray(s.reward)[active], (terms - PENALTY * stop)[active], atol=1e-5)
        # the metrics name the rule it broke: the tool left the box, nothing pressed, no arm in a wall
        assert (np.asarray(s.metrics["safety_workspace"])[stop] == 1).all()
        assert (np.asarray(s.metrics["safety_force"])[stop] == 0).all()
        assert (np.asarray(s.metrics["safety_arm_bin"])[stop] == 0).all()
        failed |= stop
    assert failed.all()


def test_runs_to_the_horizon_time_out(env, fns):
    reset, step, _ = fns
    s = reset(jax.random.split(jax.random.PRNGKey(4), B))
    for t in range(env.config.horizon):
        s = step(s, jnp.zeros((B, 12)))
        if t < env.config.horizon - 1:
            assert not np.asarray(s.done).any()
    assert np.all(np.asarray(s.done) == 1) and np.all(np.asarray(s.metrics["timeout"]) == 1)
    assert np.all(np.asarray(s.metrics["steps"]) == env.config.horizon)


def test_instability_is_detected_not_propagated(env, fns):
    reset, step, _ = fns
    s = reset(jax.random.split(jax.random.PRNGKey(5), B))
    ts = s.pipeline_state
    qvel = ts.sim.data.qvel.at[0, -1].set(1e5)  # scene 0 blows up
    s = s.replace(pipeline_state=ts.replace(sim=ts.sim.replace(data=ts.sim.data.replace(qvel=qvel))))
    s = step(s, jnp.zeros((B, 12)))
    assert np.asarray(s.metrics["unstable"]).tolist() == [1.0, 0.0]
    assert np.asarray(s.done)[0] == 1 and np.asarray(s.reward)[0] == 0
    for leaf in jax.tree.leaves(s.obs):
        assert np.isfinite(np.asarray(leaf)).all()


def test_brax_training_wrappers_drive_the_env_unchanged(env):
    wrapped = brax_training.wrap(env, episode_length=3, action_repeat=1)
    s = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(6), B))
    step = jax.jit(wrapped.step)
    dones = []
    for _ in range(4):
        s = step(s, jnp.zeros((B, 12)))
        dones.append(np.asarray(s.done))
    assert np.all(dones[2] == 1)  # truncated at the episode length ...
    assert np.all(np.asarray(s.info["steps"]) == 1)  # ... and auto-reset
    assert np.all(np.asarray(s.pipeline_state.step) == 1)


def test_randomize_model_is_pure_and_in_range(env):
    m = env.scene.mjx_model
    a = randomize_model(m, jax.random.PRNGKey(0))
    b = randomize_model(m, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(a.geom_friction, b.geom_friction)
    massive = np.asarray(m.body_mass) > 0  # the world and the mocap target have none
    ratio = np.asarray(a.body_mass)[massive] / np.asarray(m.body_mass)[massive]
    assert np.all((ratio >= 0.8) & (ratio <= 1.2)) and ratio.std() > 0
    f = np.asarray(a.geom_friction)[:, 0] / np.asarray(m.geom_friction)[:, 0]
    assert np.all((f >= 0.6) & (f <= 1.2))
    np.testing.assert_allclose(
        np.asarray(a.actuator_gainprm)[:, 0] / np.asarray(m.actuator_gainprm)[:, 0],
        -np.asarray(a.actuator_biasprm)[:, 1] / -np.asarray(m.actuator_biasprm)[:, 1],
        rtol=1e-6,
    )


def test_bad_configs_raise_clear_errors():
    with pytest.raises(ValueError, match="history"):
        TaskConfig(history=0)
    with pytest.raises(ValueError, match="horizon"):
        TaskConfig(horizon=0)
    with pytest.raises(ValueError, match="unknown object"):
        load_config("smoke", {"scene": {"objects": ["cube", "kettle"]}})
    with pytest.raises(ValueError, match="not in the scene"):
        TaskConfig(target="sphere")
    with pytest.raises(ValueError, match=r"names \['sphere'\] more than once"):
        load_config("smoke", {"scene": {"objects": ["sphere", "cube", "sphere"]}})
    with pytest.raises(ValueError, match="identify_per_step"):
        TaskConfig(identify_per_step=0)
    for bad in (0, "fast", True):
        with pytest.raises(ValueError, match="chamfer_chunk"):
            TaskConfig(chamfer_chunk=bad)
    with pytest.raises(ValueError, match="unknown config key 'horizn'"):
        load_config("smoke", {"horizn": 3})
    with pytest.raises(ValueError, match="named configs"):
        load_config("no_such_config")
    paper = load_config("paper")
    assert paper.history == 10 and paper.horizon == 2000 and dataclasses.is_dataclass(paper.scene)


def test_per_object_scoring_reconstructs_each_object_from_its_own_points(env, fns):
    """per_object: points are assigned to the nearest object's surface; the target is scored on its
    own points only (a distractor's points no longer spoil it), each distractor against itself and
    against the target's shape stood in its place (best of four yaws), one distractor per step in
    turn, all equal to a NumPy brute force; and the failure rule fires only for a distractor taken
    for the target."""
    from scipy.spatial.transform import Rotation

    from tactful_jax.geometry import insert_points, make_point_buffer

    reset, _, _ = fns
    whole = env
    per = BinSearchEnv(dataclasses.replace(env.config, per_object=True))
    ts = jax.tree.map(lambda x: x[0], reset(jax.random.split(jax.random.PRNGKey(8), B)).pipeline_state)
    pos = np.asarray(sim.object_positions(env.scene, ts.sim))
    quat = np.asarray(sim.object_quats(env.scene, ts.sim))
    rot = lambda o: Rotation.from_quat(quat[o][[1, 2, 3, 0]])  # noqa: E731
    t = int(ts.target)
    d = (t + 1) % len(pos)
    rng = np.random.default_rng(0)
    # 40 surface points of the target, 25 of one distractor (world frame, at their true poses).
    from tactful_jax.sim.objects import load_object

    names = env.config.scene.objects
    pick = lambda o, n: rot(o).apply(load_object(names[o]).surface_points[rng.choice(  # noqa: E731
        len(load_object(names[o]).surface_points), n, replace=False)]) + pos[o]  # fmt: skip
    d2 = (t + 2) % len(pos)
    assert len(pos) == 3
    cloud = np.concatenate([pick(t, 40), pick(d, 25), pick(d2, 20)]).astype(np.float32)
    buf, _ = insert_points(make_point_buffer(env.config.point_capacity), jnp.asarray(cloud),
                           jnp.ones(len(cloud), bool), 1e-4)  # fmt: skip
    ts = ts.replace(points=buf)
    n = int(buf.count)
    stored = np.asarray(buf.points)[:n]
    labels = np.asarray(per.point_objects(ts))[:n]
    np.testing.assert_array_equal(labels, np.r_[np.full(40, t), np.full(25, d), np.full(20, d2)])

    def chamfer(p, shape, o, r=None, gt=False):
        samples = (env.gt_points if gt else env.identify_points)[shape]
        return _reference_chamfer(p, names[shape], r or rot(o), pos[o], samples)

    # One distractor is identified per step, in turn (identify_per_step=1): after step 1 one of
    # them is scored and the other still unknown; after step 2 both, equal to scoring all at once.
    chamfers = jax.jit(per._chamfers)  # as inside the jitted step
    first = chamfers(ts.replace(step=jnp.int32(1)), jax.random.PRNGKey(0))
    assert int(np.sum(np.isfinite(np.asarray(first[1])))) == 1
    ts2 = ts.replace(step=jnp.int32(2), identify_chamfer_m=first[1], own_chamfer_m=first[2])
    target, like, own = chamfers(ts2, jax.random.PRNGKey(0))
    every = BinSearchEnv(dataclasses.replace(per.config, identify_per_step=2))._chamfers(ts, jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(every[1:]), np.asarray([like, own]), rtol=1e-6)
    mine = stored[labels == t]
    np.testing.assert_allclose(target, chamfer(mine, t, t, gt=True), atol=5e-4)
    whole_target, _, _ = whole._chamfers(ts, jax.random.PRNGKey(0))
    assert whole_target > target + 0.01  # the distractor's points spoil the whole cloud's score
    for o in range(len(pos)):
        part = stored[labels == o]
        if o == t or not len(part):  # the target's own score is `target`; untouched objects: none
            assert np.isinf(like[o]) and np.isinf(own[o])
            continue
        np.testing.assert_allclose(own[o], chamfer(part, o, o), atol=5e-4)
        turned = [rot(o) * Rotation.from_euler("z", k * np.pi / 2) for k in range(4)]
        ref = min(chamfer(part, t, o, r) for r in turned)
        np.testing.assert_allclose(like[o], ref, atol=1e-3)
        assert like[o] > own[o] + 0.005  # the points are the distractor's: its own shape fits them better
    # The failure rule: only a distractor nearer the target's shape than its own, below threshold.
    thr, margin = per.config.success_chamfer_m, per.config.identify_margin_m
    inf = np.inf
    chamfer_of = lambda **kw: jnp.asarray([kw.get(f"o{i}", inf) for i in range(len(pos))], jnp.float32)  # noqa: E731
    assert bool(per._confidently_wrong(t, chamfer_of(**{f"o{d}": thr / 2}), chamfer_of(**{f"o{d}": thr})))
    assert not bool(per._confidently_wrong(t, chamfer_of(**{f"o{d}": thr / 2}),
                                            chamfer_of(**{f"o{d}": thr / 2 + margin / 2})))  # fmt: skip
    assert not bool(per._confidently_wrong(t, chamfer_of(**{f"o{t}": thr / 2}), chamfer_of(**{f"o{t}": thr})))


@pytest.mark.slow
def test_the_env_steps_mujoco_warp_like_mjx_jax(env, fns):
    """The same task with `scene.impl = "warp"`: the same reset, the scripted press succeeds, an
    unstable scene is held (Warp's contact buffer is shared by the batch: `sim.where`)."""
    pytest.importorskip("warp", reason="impl='warp' needs warp-lang (the dev extra installs it)")
    scene = dataclasses.replace(env.config.scene, impl="warp", warp_scenes=B)
    wenv = BinSearchEnv(dataclasses.replace(env.config, scene=scene))
    reset, step = jax.jit(jax.vmap(wenv.reset)), jax.jit(jax.vmap(wenv.step))
    keys = jax.random.split(jax.random.PRNGKey(2), B)
    s = reset(keys)
    np.testing.assert_allclose(np.asarray(s.obs["state"]), np.asarray(fns[0](keys).obs["state"]), atol=1e-5)
    phase, succeeded, first_touch = jnp.zeros(B, jnp.int32), np.zeros(B, bool), np.full(B, -1)
    for t in range(38):
        a = _press_actions(wenv, s.pipeline_state, phase)
        f = np.asarray(s.pipeline_state.history[:, -1, 21 : 21 + 1062])
        touching = f.max(axis=1) > 0.05
        first_touch = np.where((first_touch < 0) & touching, t, first_touch)
        a = a.at[:, 2].set(jnp.where(jnp.asarray(touching), 1.0, a[:, 2]))
        phase = phase + jnp.asarray(touching, jnp.int32)
        s = step(s, a)
        succeeded |= np.asarray(s.metrics["success"]) > 0
        if succeeded.all():
            break
    assert (first_touch >= 0).all() and np.asarray(s.metrics["points"]).min() > 0
    assert succeeded.all() and not np.asarray(s.metrics["failure_safety"]).any()
    assert not np.asarray(s.metrics["contact_overflow"]).any()
    # instability: scene 0 blows up and keeps its last good state, scene 1 steps on
    ts = s.pipeline_state
    qvel = ts.sim.data.qvel.at[0, -1].set(1e5)
    bad = s.replace(pipeline_state=ts.replace(sim=ts.sim.replace(data=ts.sim.data.replace(qvel=qvel))))
    nxt = step(bad, jnp.zeros((B, 12)))
    assert np.asarray(nxt.metrics["unstable"]).tolist() == [1.0, 0.0]
    np.testing.assert_array_equal(np.asarray(nxt.pipeline_state.sim.data.qpos[0]), np.asarray(ts.sim.data.qpos[0]))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(nxt.obs))
