"""Distillation, the NumPy student and the hardware loop against the simulated robot."""

import dataclasses
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tactful_jax.agents import distill as ds
from tactful_jax.agents import heuristic, rollout
from tactful_jax.agents.guard import GuardConfig, guard_from_json
from tactful_jax.checkpoints import CheckpointError
from tactful_jax.cli.config import load_config
from tactful_jax.config_utils import build_config
from tactful_jax.deploy import runtime as rt
from tactful_jax.deploy import student as nps
from tactful_jax.deploy.interfaces import ArmState, SafetyError, SensorError, TactileFrame
from tactful_jax.deploy.sim_robot import SimRobot
from tactful_jax.envs import BinSearchEnv
from tactful_jax.geometry.point_buffer import insert_points, make_point_buffer
from tactful_jax.sim import taxels as tx

SMALL = ds.StudentConfig(frames=2, hidden=(32,), cloud_features=8)


@pytest.fixture(scope="module")
def env():
    return BinSearchEnv(load_config("smoke", {"target": "cube"}))


@pytest.fixture(scope="module")
def student(env):
    return ds.make_student(env, SMALL)


def _constant_params(student, action):
    """A student that always outputs `action` (zero weights, bias atanh(action))."""
    params = ds.init_params(student, jax.random.PRNGKey(0))
    params[-1] = {"w": jnp.zeros_like(params[-1]["w"]), "b": jnp.arctanh(jnp.asarray(action, jnp.float32))}
    return params


def test_numpy_student_equals_jax(env, student, tmp_path):
    params = ds.init_params(student, jax.random.PRNGKey(1))
    params = [{"w": p["w"] * 3.0, "b": p["b"] + 0.1} for p in params]  # outputs away from 0
    ds.export(tmp_path, env, student, params)
    loaded = nps.load_artefact(tmp_path)
    x = np.random.default_rng(0).normal(size=(5, student.config.frames, student.frame_size)).astype(np.float32)
    want = np.asarray(ds.apply(params, jnp.asarray(x.reshape(5, -1))))
    got = np.stack([loaded.act(w) for w in x])
    assert np.abs(want).max() > 0.1
    np.testing.assert_allclose(got, want, atol=2e-5)
    # Cloud features: NumPy on the valid prefix equals JAX on the masked buffer (and the empty cloud).
    rng = np.random.default_rng(2)
    for count in (0, 1, 37):
        pts = np.zeros((student.capacity, 3), np.float32)
        pts[:count] = rng.uniform(student.workspace_lower, student.workspace_upper, (count, 3))
        mask = np.arange(student.capacity) < count
        j = np.asarray(ds.cloud_features(student, jnp.asarray(pts), jnp.asarray(mask)))
        n = nps.cloud_features(pts, count, student.workspace_lower, student.workspace_upper, loaded.rff_w,
                               loaded.rff_b, student.capacity)  # fmt: skip
        np.testing.assert_allclose(n, j, atol=1e-5)
        assert (np.abs(n).sum() > 0) == (count > 0)
    # The artefact says where each taxel value comes from, in the vendor's order.
    assert len(loaded.config["taxel_order"]) == 1062 and loaded.config["taxel_order"][0].startswith("little_tip")


def test_artefact_runs_without_jax(env, student, tmp_path):
    ds.export(tmp_path, env, student, ds.init_params(student, jax.random.PRNGKey(0)))
    code = f"""
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('jax', 'jaxlib', 'mujoco', 'flax', 'brax'):
            raise ImportError('blocked: ' + name)
sys.meta_path.insert(0, Block())
import numpy as np
from tactful_jax.deploy import runtime, student
s = student.load_artefact({str(tmp_path)!r})
a = s.act(np.zeros((s.frames, s.frame_size), np.float32))
assert a.shape == (12,) and not any(m.startswith('jax') for m in sys.modules)
print('ok')
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_bad_artefacts_are_refused(env, student, tmp_path):
    with pytest.raises(nps.ArtefactError, match="not a student artefact"):
        nps.load_artefact(tmp_path / "nothing")
    ds.export(tmp_path, env, student, ds.init_params(student, jax.random.PRNGKey(0)))
    loaded = nps.load_artefact(tmp_path)
    with pytest.raises(ValueError, match="student input must be"):
        loaded.act(np.zeros((student.config.frames, student.frame_size + 1)))
    meta = (tmp_path / "student.json").read_text().replace(nps.FORMAT, "other-format")
    (tmp_path / "student.json").write_text(meta)
    with pytest.raises(nps.ArtefactError, match="format"):
        nps.load_artefact(tmp_path)


def _guard_frame(g, size, z, taxels=(), xy=None):
    """A frame with the EE at height z (m) and x, y `xy` (default: the bin's centre) and the given
    (taxel, reading) pairs, the rest 0."""
    f = np.zeros(size, np.float32)
    lo, hi = np.asarray(g["workspace_lower"]), np.asarray(g["workspace_upper"])
    xy = (np.asarray(g["bin_lower_m"]) + g["bin_upper_m"]) / 2 if xy is None else xy
    f[:3] = 2 * (np.array([*xy, z]) - lo) / (hi - lo) - 1
    for i, v in taxels:
        f[nps.PROPRIO_SIZE + i] = v
    return f


def test_the_guard_holds_the_teachers_contact_reflexes(env, student):
    """Hand-derived translations for each rule (NumPy and the JAX rollout's twin), and the heuristic
    teacher's own actions pass through it unchanged (the guard only moves a student towards them)."""
    g = ds.guard_constants(env, ds.GuardConfig(enabled=True))
    link = np.asarray(g["taxel_link"])
    big = np.bincount(link).argmax()  # the link with the most taxels
    ten = np.flatnonzero(link == big)[:10]
    two = [n for n in np.unique(link) if (link == n).sum() >= 5][:2]
    spread = [i for n in two for i in np.flatnonzero(link == n)[:5]]
    top = g["wall_top_m"]
    a = np.array([0.9, -0.6, -0.8, 0.3, -0.2, 0.7, 1.0, -1.0, 0.5, 0.5, 0.5, 0.5], np.float32)
    up = a.copy()
    up[2] = 0.8
    c, step = g["wall_clearance_m"], g["max_translation_m"]
    x_lo, y_hi = g["bin_lower_m"][0] + c, g["bin_upper_m"][1] - c  # the clearance's bounds
    mid_y = (g["bin_lower_m"][1] + g["bin_upper_m"][1]) / 2
    cases = [  # (action, EE height, taxels, guarded translation[, EE x, y])
        (a, top + 0.05, (), [0.9, -0.6, -0.8]),  # above the walls, no contact: free
        (a, top - 0.05, (), [0.25, -0.25, -0.25]),  # below their top: low_speed, ...
        (up, top - 0.05, (), [0.25, -0.25, 0.8]),  # ... but not upwards
        (a, top + 0.05, [(0, 0.05)], [0.2, -0.2, -0.2]),  # touching: touch_speed, also above the walls
        (up, top + 0.05, [(0, 0.5)], [0.2, -0.2, 0.2]),  # pressing above the walls: no retreat
        (a, top - 0.05, [(0, 0.5)], [0.0, 0.0, 1.0]),  # pressing below: straight up
        (a, top - 0.05, [(i, 0.16) for i in ten], [0.0, 0.0, 1.0]),  # one link sums 1.6 > 1.5
        (a, top - 0.05, [(i, 0.16) for i in spread], [0.2, -0.2, -0.2]),  # two links of 0.8: no retreat
        (-a, top - 0.05, (), [-0.1, 0.25, 0.8], (x_lo + 0.1 * step, mid_y)),  # 1 mm to the clearance's x bound
        (-a, top - 0.05, (), [0.0, 0.25, 0.8], (x_lo - 0.02, mid_y)),  # past it: no further out, ...
        (a, top - 0.05, (), [0.25, -0.25, -0.25], (x_lo - 0.02, mid_y)),  # ... back in is free
        (-a, top - 0.05, (), [-0.25, 0.0, 0.8], (x_lo + 0.02, y_hi + 0.001)),  # past the +y bound
        (-a, top + 0.05, (), [-0.9, 0.6, 0.8], (x_lo - 0.02, y_hi + 0.001)),  # above the walls: free
    ]
    assert len(ten) == 10 and len(spread) == 10
    prepared = nps.guard_arrays(g)
    for action, z, taxels, want, *xy in cases:
        f = _guard_frame(g, student.frame_size, z, taxels, *xy)
        got = nps.guard_action(g, action, f)
        np.testing.assert_allclose(got[:3], want, atol=1e-5, err_msg=f"z {z}, taxels {taxels[:2]}, xy {xy}")
        np.testing.assert_array_equal(got[3:], action[3:])  # rotation and hand untouched
        np.testing.assert_array_equal(nps.guard_action(prepared, action, f), got)  # what NumpyStudent.act uses
        jax_got = ds.guard(ds.with_guard(env, student), jnp.asarray(action), jnp.asarray(f))
        np.testing.assert_allclose(np.asarray(jax_got), got, atol=1e-5)  # float32 against NumPy's float64
    np.testing.assert_array_equal(np.asarray(ds.guard(student, jnp.asarray(a), jnp.asarray(f))), a)  # no guard

    # The teacher's actions, sweeping and exploring, on the same frames (its o_t starts with them).
    hcfg = heuristic.make_heuristic(env)
    d, k = hcfg.obs_size, hcfg.history
    moved = 0
    for phase in (heuristic.SWEEP, heuristic.EXPLORE):
        centre = (np.asarray(g["bin_lower_m"]) + g["bin_upper_m"]) / 2  # exploring an object at the bin's centre
        hstate = dataclasses.replace(heuristic.init_state(hcfg), phase=jnp.int32(phase), centre=jnp.asarray(centre),
                                     contact=jnp.asarray([*centre, 0.03]))  # fmt: skip
        for _, z, taxels, _, *xy in cases:
            f = _guard_frame(g, student.frame_size, z, taxels, *xy)
            obs = np.zeros(k * d + k, np.float32)
            obs[(k - 1) * d : (k - 1) * d + ds.HARDWARE_OBS] = f[: ds.HARDWARE_OBS]
            obs[k * d :] = 1.0
            t, _ = heuristic.act(hcfg, hstate, jnp.asarray(obs))
            t = np.asarray(t)
            np.testing.assert_allclose(nps.guard_action(g, t, f), t, atol=1e-6, err_msg=f"phase {phase}, z {z}")
            moved += np.abs(t[:3]).max() > 0.1
    assert moved >= 8  # the teacher moved in most of them (not a trivially fixed zero action)


def test_guard_overrides_change_only_their_fields_and_bad_ones_are_refused():
    got = guard_from_json('{"link_backoff": 1.0, "touch_speed": 0.1}')
    assert got == GuardConfig(enabled=True, link_backoff=1.0, touch_speed=0.1)
    assert guard_from_json("{}") == GuardConfig(enabled=True)
    for bad, why in (('{"link_backof": 1.0}', "unknown config key guard.'link_backof'"),
                     ('{"low_speed": 0}', "low_speed must be in"), ('{"enabled": false}', "stays enabled"),
                     ('[1.0]', "a JSON object"), ("link_backoff=1", "not JSON"),
                     ('{"link_backoff": "1"}', "link_backoff must be a number")):  # fmt: skip
        with pytest.raises(ValueError, match=why):
            guard_from_json(bad)


def test_a_guarded_env_steps_with_the_guarded_action_of_its_newest_observation(env):
    """`GuardedEnv` (ExperimentConfig.guard): the env it wraps steps with the guard's action for the
    newest observation's p and f (not an older one's), `guard_changed` says whether it changed; its reset
    and step give the same metrics (a rollout's scan carries them); an experiment with the guard on
    builds its env so, one without does not."""
    from types import SimpleNamespace

    from brax.envs.base import State

    from tactful_jax.agents.experiment import ExperimentConfig
    from tactful_jax.agents.guard import GuardedEnv
    from tactful_jax.cli.learn import _env

    guarded = GuardedEnv(env, ds.GuardConfig(enabled=True))
    g = guarded.guard
    top, size = g["wall_top_m"], ds.HARDWARE_OBS
    low, high = _guard_frame(g, size, top - 0.05), _guard_frame(g, size, top + 0.05)
    hist = np.zeros((3, size + 5), np.float32)
    a = np.array([0.9, -0.6, -0.8, 0.3, -0.2, 0.7, 1.0, -1.0, 0.5, 0.5, 0.5, 0.5], np.float32)
    seen = []

    class Recorder:  # stands in for the env it wraps: records the action it steps with
        def step(self, state, action):
            seen.append(np.asarray(action))
            return state

    guarded.env = Recorder()
    for newest, older, want, changed in ((low, high, [0.25, -0.25, -0.25], 1.0), (high, low, [0.9, -0.6, -0.8], 0.0)):
        hist[:] = 0
        hist[-1, :size], hist[:-1, :size] = newest, older
        state = State(pipeline_state=SimpleNamespace(history=jnp.asarray(hist)), obs=None, reward=jnp.zeros(()),
                      done=jnp.zeros(()), metrics={})  # fmt: skip
        nxt = guarded.step(state, jnp.asarray(a))
        np.testing.assert_allclose(seen[-1][:3], want, atol=1e-6)
        np.testing.assert_array_equal(seen[-1][3:], a[3:])
        assert float(nxt.metrics["guard_changed"]) == changed
    guarded.env = env

    key = jax.random.PRNGKey(0)
    s0 = jax.eval_shape(guarded.reset, key)
    s1 = jax.eval_shape(guarded.step, s0, jax.ShapeDtypeStruct((env.action_size,), jnp.float32))
    assert s0.metrics.keys() == s1.metrics.keys() == jax.eval_shape(env.reset, key).metrics.keys() | {"guard_changed"}
    with pytest.raises(ValueError, match="not enabled"):
        GuardedEnv(env, ds.GuardConfig())

    smoke = {"task": "smoke", "perception": None}
    on = _env(build_config(ExperimentConfig, {**smoke, "guard": {"enabled": True, "touch_speed": 0.1}}))
    assert isinstance(on, GuardedEnv) and on.guard["touch_speed"] == 0.1 and on.config.horizon == env.config.horizon
    assert isinstance(_env(build_config(ExperimentConfig, smoke)), BinSearchEnv)


def test_bad_guards_are_refused(env, student, tmp_path):
    with pytest.raises(ValueError, match="low_speed must be in"):
        ds.GuardConfig(low_speed=0.0)
    with pytest.raises(ValueError, match="link_backoff must be > 0"):
        build_config(ds.DistillConfig, {"student": {"guard": {"enabled": True, "link_backoff": -1}}})
    guarded = ds.with_guard(env, student)
    params = ds.init_params(guarded, jax.random.PRNGKey(0))
    ds.export(tmp_path, env, guarded, params)
    meta = json.loads((tmp_path / "student.json").read_text())
    assert meta["guard"] == guarded.guard
    # The artefact applies it: pressing below the walls' top, the NumPy student retreats, while the
    # network alone (what ONNX computes) equals the JAX student's and does not.
    loaded = nps.load_artefact(tmp_path)
    f = _guard_frame(guarded.guard, student.frame_size, guarded.guard["wall_top_m"] - 0.05, [(0, 0.5)])
    window = np.stack([f] * student.config.frames)
    np.testing.assert_allclose(loaded.act(window)[:3], [0.0, 0.0, 1.0])
    raw = loaded.act(window, guarded=False)
    np.testing.assert_allclose(raw, np.asarray(ds.apply(params, jnp.asarray(window.reshape(-1)))), atol=2e-5)
    assert np.abs(raw[:3] - [0.0, 0.0, 1.0]).max() > 0.5
    for key, value, match in [("touch_speed", 1.5, "touch_speed must be in"),
                              ("taxel_link", [0] * 10, "taxel_link must give each"),
                              ("bin_upper_m", [0.1, 0.1], "bin_lower_m and bin_upper_m"),
                              ("wall_clearance_m", -0.01, "wall_clearance_m must be >= 0")]:  # fmt: skip
        bad = dict(meta, guard=dict(meta["guard"], **{key: value}))
        (tmp_path / "student.json").write_text(json.dumps(bad))
        with pytest.raises(nps.ArtefactError, match=match):
            nps.load_artefact(tmp_path)
    bad = dict(meta, guard={k: v for k, v in meta["guard"].items() if k != "links"})
    (tmp_path / "student.json").write_text(json.dumps(bad))
    with pytest.raises(nps.ArtefactError, match=r"guard lacks \['links'\]"):
        nps.load_artefact(tmp_path)


def test_bin_sdf_matches_the_simulator(env):
    b = env.config.scene.bin
    spec = {"center_m": b.center_m, "inner_half_m": b.inner_half_m, "wall_height_m": b.wall_height_m,
            "wall_thickness_m": b.wall_thickness_m}  # fmt: skip
    p = np.random.default_rng(0).uniform([0.3, -0.35, -0.05], [1.1, 0.35, 0.3], (500, 3)).astype(np.float32)
    np.testing.assert_allclose(nps.bin_sdf(spec, p), np.asarray(tx.bin_sdf(b, jnp.asarray(p))), atol=1e-6)


def _sequential_cloud(frames, capacity, novelty_m, threshold, spec, margin):
    """The novelty rule candidate by candidate, in float64 (the spec, independent of both buffers)."""
    stored = []
    for counts, pos in frames:
        for p in pos[(counts > threshold) & (nps.bin_sdf(spec, pos) > margin)].astype(np.float64):
            if len(stored) < capacity and all(np.linalg.norm(p - q) > novelty_m for q in stored):
                stored.append(p)
    return np.asarray(stored)


def test_the_students_cloud_grows_as_the_simulators_buffer_and_keeps_its_features():
    spec = {"center_m": [0.7, 0.0], "inner_half_m": [0.3, 0.25], "wall_height_m": 0.2, "wall_thickness_m": 0.02}
    lo, hi = np.float32([0.3, -0.35, -0.05]), np.float32([1.1, 0.35, 0.4])
    rng = np.random.default_rng(5)
    w, b = (rng.normal(size=(3, 16)) * 3).astype(np.float32), rng.uniform(0, 2 * np.pi, 16).astype(np.float32)
    capacity, novelty, thr, margin = 200, 0.005, 100.0, 0.003
    cloud = nps.TactileCloud(capacity, novelty, thr, spec, margin, encoder=(lo, hi, w, b))
    buffer = make_point_buffer(capacity)
    centres = rng.uniform([0.45, -0.2, 0.0], [0.95, 0.2, 0.15], (12, 3))
    frames, added = [], []
    for t in range(40):  # clusters of 60 taxels at 4 mm spread: conflicts within a frame and with
        # the stored points (centres come back), some below the floor or in a wall, then overflow
        pos = (centres[rng.integers(len(centres))] + rng.normal(0, 0.004, (60, 3))).astype(np.float32)
        pos[:3] = [[0.7, 0.0, -0.01], [0.385, 0.0, 0.1], [1.011, 0.1, 0.05]]  # floor, wall, wall
        counts = np.where(rng.random(60) < 0.7, rng.uniform(101, 4095, 60), rng.uniform(0, 100, 60)).astype(np.float32)
        counts[:3] = 3000.0
        frames.append((counts, pos))
        before = cloud.count
        added.append(cloud.update(counts, pos))
        assert added[-1] == cloud.count - before
        mask = (counts > thr) & (nps.bin_sdf(spec, pos) > margin)
        buffer, _ = insert_points(buffer, jnp.asarray(pos), jnp.asarray(mask), novelty)
        assert cloud.count == int(buffer.count), t
        np.testing.assert_array_equal(cloud.points[: cloud.count], np.asarray(buffer.points)[: cloud.count])
        want = nps.cloud_features(cloud.points, cloud.count, lo, hi, w, b, capacity)
        np.testing.assert_allclose(cloud.features(), want, atol=2e-6)
    ref = _sequential_cloud(frames, capacity, novelty, thr, spec, margin)
    assert cloud.count == len(ref) == capacity and 0 in added[-5:]  # it filled and then took no more
    np.testing.assert_allclose(cloud.points, ref, atol=1e-7)
    assert not np.any(nps.bin_sdf(spec, cloud.points) <= margin)
    with pytest.raises(ValueError, match="no encoder"):
        nps.TactileCloud(capacity, novelty, thr, spec, margin).features()


@pytest.fixture(scope="module")
def robot_and_loop(env, student, tmp_path_factory):
    path = tmp_path_factory.mktemp("still")
    ds.export(path, env, student, _constant_params(student, np.zeros(12)))
    return path


def _cut_fits(monkeypatch, epoch: int):
    """Fits keeping their progress stop once their epoch `epoch` is saved (KeyboardInterrupt, as a
    call's time limit would). Returns (resume: lets fits run on and has each note the epochs it
    found done, that list)."""
    save, load, resumed_at = ds._FitProgress.save, ds._FitProgress.load, []

    def save_then_stop(self, done, epochs, state):
        save(self, done, epochs, state)
        if done == epoch:
            raise KeyboardInterrupt

    def load_and_note(self, state):
        done, state = load(self, state)
        resumed_at.append(done)
        return done, state

    def resume():
        monkeypatch.setattr(ds._FitProgress, "save", save)
        monkeypatch.setattr(ds._FitProgress, "load", load_and_note)

    monkeypatch.setattr(ds._FitProgress, "save", save_then_stop)
    return resume, resumed_at


def _loop(env, path, key=0, action=None, student=None, **limits):
    if action is not None:
        path = ds.export(path.parent / f"const_{abs(hash(tuple(action)))}", env, student,
                         _constant_params(student, action))  # fmt: skip
    s = nps.load_artefact(path)
    robot = SimRobot(env, jax.random.PRNGKey(key))
    loop = rt.ControlLoop(s, robot.arm, robot.hand, robot.tactile, robot.kinematics,
                          rt.SafetyLimits.from_student(s, **limits), clock=robot.clock)  # fmt: skip
    return robot, loop, s


def test_frames_from_the_sim_robot_equal_the_env_observation(env, student, robot_and_loop):
    robot, loop, s = _loop(env, robot_and_loop)
    for _ in range(3):
        loop.tick()
        robot.clock.sleep_until(robot.time + loop.period_s)
    arm, hand = robot.arm.read(), robot.hand.read()
    f = s.frame(arm.tcp_pos, arm.flange_quat, arm.joints, hand.joints, robot.tactile.read().counts, loop.cloud)
    want = np.asarray(robot.state.pipeline_state.history[-1, : ds.HARDWARE_OBS])
    np.testing.assert_allclose(f[: ds.HARDWARE_OBS], want, atol=2e-5)


def test_loop_completes_an_episode_against_the_simulated_robot(env, robot_and_loop):
    robot, loop, _ = _loop(env, robot_and_loop)
    report = loop.run(max_ticks=env.config.horizon + 5, done=lambda: robot.done)
    assert robot.done and report.stopped is None
    assert report.ticks == env.config.horizon  # holding still: the episode times out at T
    assert robot.metrics["timeout"] == 1.0 and len(report.step_ms) == report.ticks


class _Frozen:
    """A tactile array whose frames stop arriving (the stamp stays at the first one)."""

    def __init__(self, inner, counts=None):
        self.inner, self.first, self.counts = inner, None, counts

    def read(self):
        f = self.inner.read()
        self.first = self.first if self.first is not None else f.stamp
        return TactileFrame(f.counts if self.counts is None else self.counts, self.first)


def test_stale_and_malformed_frames_stop_the_robot(env, robot_and_loop):
    robot, loop, _ = _loop(env, robot_and_loop)
    loop.tactile = _Frozen(robot.tactile)
    with pytest.raises(SensorError, match="stale taxel frame"):
        loop.run(max_ticks=20)
    # 20 Hz ticks: the frame of t = 0 is 0.05 s old at the second tick (allowed), 0.10 s at the third
    assert robot.stopped and loop.report.ticks == 2 and "stale" in loop.report.stopped
    for counts, message in ((np.zeros(1061), "shape"), (np.full(1062, 5000.0), "outside 0..4095"),
                            (np.full(1062, np.nan), "outside 0..4095"), (np.full(1062, -1.0), "outside")):  # fmt: skip
        robot, loop, _ = _loop(env, robot_and_loop)
        loop.tactile = _Frozen(robot.tactile, counts)
        with pytest.raises(SensorError, match=message):
            loop.run(max_ticks=5)
        assert robot.stopped and loop.report.ticks == 0
    robot, loop, _ = _loop(env, robot_and_loop)
    loop.tactile = _Frozen(robot.tactile, np.full(1062, 4000.0))
    with pytest.raises(SafetyError, match="excessive contact force"):
        loop.run(max_ticks=5)


def test_commands_outside_the_safety_box_are_refused(env, student, robot_and_loop):
    robot, loop, s = _loop(env, robot_and_loop)
    hi = np.asarray(loop.limits.workspace_upper)
    arm = ArmState(np.zeros(6), hi - 0.002, np.array([1.0, 0, 0, 0]), 0.0)
    loop.check_command(arm, [0, 0, 0.001], [0, 0, 0])  # inside: fine
    with pytest.raises(SafetyError, match="outside the workspace box"):
        loop.check_command(arm, [0, 0, 0.005], [0, 0, 0])
    with pytest.raises(SafetyError, match="exceeds"):
        loop.check_command(ArmState(np.zeros(6), (hi + loop.limits.workspace_lower) / 2, arm.flange_quat, 0.0),
                           [0.02, 0, 0], [0, 0, 0])  # fmt: skip
    # A student that always climbs is stopped at the box's top, never past it.
    up = np.zeros(12)
    up[2] = 0.99
    robot, loop, _ = _loop(env, robot_and_loop, action=up, student=student)
    with pytest.raises(SafetyError, match="outside the workspace box"):
        loop.run(max_ticks=200)
    assert robot.stopped and robot.arm.read().tcp_pos[2] <= hi[2]
    assert robot.metrics["failure_safety"] == 0.0  # the env never saw the tool leave the workspace


def test_the_loop_acts_at_the_students_control_rate_and_refuses_another(env, robot_and_loop):
    robot, loop, s = _loop(env, robot_and_loop)
    assert s.config["control_dt_s"] == env.config.scene.control_dt_s == 0.05
    assert loop.period_s == pytest.approx(0.05) and robot.period_s == 0.05
    loop.run(max_ticks=3)
    assert robot.time == pytest.approx(0.15)  # 3 ticks, each one control step of simulated time
    with pytest.raises(ValueError, match=r"acts every 0.05 s \(20 Hz, as trained\): at 50 Hz"):
        rt.ControlLoop(s, robot.arm, robot.hand, robot.tactile, robot.kinematics, rate_hz=50.0, clock=robot.clock)


def test_dagger_fits_the_teacher_exports_and_resumes_exactly(env, tmp_path, monkeypatch):
    monkeypatch.setattr(ds, "FIT_SAVE_EVERY_S", 0.0)  # each fit keeps its progress; a saved round drops it
    hcfg = heuristic.make_heuristic(env)
    teacher = lambda s, obs, key: heuristic.act(hcfg, s, obs)  # noqa: E731
    cfg = dataclasses.replace(ds.DistillConfig(student=SMALL), rounds=2, envs=2, steps=10, epochs=15,
                              batch_size=16, eval_envs=2)  # fmt: skip
    run = lambda c, folder: ds.distill(env, teacher, heuristic.init_state(hcfg), c, lambda r: None, folder)  # noqa: E731
    student, params, history = run(cfg, tmp_path / "whole")
    assert sorted(f.name for f in (tmp_path / "whole" / "rounds").iterdir()) == ["000.npz", "001.npz"]
    assert [h["beta"] for h in history] == [1.0, 0.5]
    # Success split by who drove each scene: the teacher drives all of round 0 (beta 1).
    assert history[0]["teacher_driven"] == 2 and history[0]["success_student_driven"] is None
    for h in history:
        n_t = h["teacher_driven"]
        split = [(n_t, h["success_teacher_driven"]), (cfg.envs - n_t, h["success_student_driven"])]
        assert sum(n * (s or 0.0) for n, s in split) == pytest.approx(cfg.envs * h["success"])
    # Cut off after round 0, then the same folder with the whole config: the same student.
    _, first, _ = run(dataclasses.replace(cfg, rounds=1), tmp_path / "cut")
    notes = []
    _, resumed, again = ds.distill(env, teacher, heuristic.init_state(hcfg), cfg, notes.append, tmp_path / "cut")
    assert notes[0] == {"resumed_after_round": 0, "samples": history[0]["samples"]}
    assert [h["samples"] for h in again] == [h["samples"] for h in history]
    for a, b in zip(jax.tree.leaves(resumed), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="another config .*envs"):
        run(dataclasses.replace(cfg, envs=3), tmp_path / "cut")
    # Cut off in round 0's fit, and only the fit's progress taken to another machine (not the
    # round's samples, 2.4 GB for distill_recurrent_long): the round is rolled out again and the
    # fit goes on from its kept epoch, to the student of the unbroken round.
    resume, resumed_at = _cut_fits(monkeypatch, 6)
    with pytest.raises(KeyboardInterrupt):
        run(dataclasses.replace(cfg, rounds=1), tmp_path / "moved")
    resume()
    (tmp_path / "moved" / "rounds" / "000.npz").unlink()
    assert (tmp_path / "moved" / "rounds" / "000.fit").is_dir()
    _, moved, _ = run(dataclasses.replace(cfg, rounds=1), tmp_path / "moved")
    assert resumed_at == [6]
    for a, b in zip(jax.tree.leaves(moved), jax.tree.leaves(first), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="holds 2 DAgger rounds, more than the 1"):
        run(dataclasses.replace(cfg, rounds=1), tmp_path / "whole")
    # A run whose round 0 starts from another run's newest student (init_from), the student driving
    # half its scenes: its loss before the fit is that student's on the round's samples.
    notes, src = [], str(tmp_path / "whole")
    warm_cfg = dataclasses.replace(cfg, rounds=1, beta=0.5, init_from=src)
    _, _, warm = ds.distill(env, teacher, heuristic.init_state(hcfg), warm_cfg, notes.append, tmp_path / "warm")
    assert notes[0] == {"init_from": src, "its_rounds": 2}
    with np.load(tmp_path / "warm" / "rounds" / "000.npz") as z:
        wx, wy = z["x"], z["y"]
    assert warm[0]["loss_before"] == pytest.approx(ds.imitation_loss(params, wx, wy), rel=1e-5)
    fresh = ds.init_params(student, jax.random.split(jax.random.PRNGKey(cfg.seed))[1])
    assert ds.imitation_loss(params, wx, wy) < 0.5 * ds.imitation_loss(fresh, wx, wy)
    # Resumed, it has its own student: its source is not read again (here it is gone).
    (tmp_path / "whole").rename(tmp_path / "whole_moved")
    notes = []
    _, _, again = ds.distill(env, teacher, heuristic.init_state(hcfg), warm_cfg, notes.append, tmp_path / "warm")
    assert again == warm and notes == [{"resumed_after_round": 0, "samples": warm[0]["samples"]}]
    (tmp_path / "whole_moved").rename(tmp_path / "whole")
    with pytest.raises(ValueError, match=r"init_from .*whole: its student's hidden differ .*hidden=\(32,\)"):
        run(dataclasses.replace(warm_cfg, student=dataclasses.replace(SMALL, hidden=(16,))), tmp_path / "bad")
    with pytest.raises(CheckpointError, match="not a tactful run folder"):
        run(dataclasses.replace(warm_cfg, init_from=str(tmp_path / "nothing")), tmp_path / "bad")
    assert history[-1]["samples"] > history[0]["samples"] > 0
    assert history[-1]["train_loss"] < 0.5 * history[0]["loss_before"]  # it learns the teacher's actions
    ds.export(tmp_path, env, student, params)
    x = np.random.default_rng(0).uniform(-1, 1, (student.config.frames, student.frame_size)).astype(np.float32)
    np.testing.assert_allclose(nps.load_artefact(tmp_path).act(x), ds.apply(params, jnp.asarray(x.reshape(-1))),
                               atol=2e-5)  # fmt: skip


def test_an_evaluation_says_how_its_episodes_ended_overall_and_per_target_object():
    """`episode_summary` against hand-computed rates: six episodes with targets 0, 0, 1, 2, 2, 1 of a
    bin of four objects (the fourth never a target, so no row for it), one ending each way."""
    f = lambda *v: np.asarray(v, np.float32)  # noqa: E731
    metrics = {"target": f(0, 0, 1, 2, 2, 1), "success": f(1, 0, 0, 1, 0, 0),
               "failure_misidentified": f(0, 1, 0, 0, 0, 0), "failure_safety": f(0, 0, 1, 0, 0, 0),
               "timeout": f(0, 0, 0, 0, 1, 0), "unstable": f(0, 0, 0, 0, 0, 1),
               # the safety stop broke two rules at once: a link's force, and an arm link in a wall
               "safety_workspace": f(0, 0, 0, 0, 0, 0), "safety_arm_bin": f(0, 0, 1, 0, 0, 0),
               "safety_force": f(0, 0, 1, 0, 0, 0), "link_force_max_n": f(3, 0, 52.5, 8, 1, 0),
               "chamfer_m": f(0.01, -1, 0.05, 0.02, 0.04, -1), "steps": f(100, 200, 300, 400, 2000, 50),
               "init_distance_m": f(0.1, 0.2, 0.3, 0.4, 0.5, 0.6), "points": f(5, 0, 7, 9, 4, 0)}  # fmt: skip
    got = ds.episode_summary(metrics, ("cube", "cylinder", "cup", "sphere"))
    want = {"success_rate": 2 / 6, "chamfer_m": 0.03, "episodes": 6, "misidentified_rate": 1 / 6,
            "safety_rate": 1 / 6, "timeout_rate": 1 / 6, "unstable_rate": 1 / 6, "steps_mean": 3050 / 6,
            "failure_rate": 2 / 6, "init_distance_m": 0.35,
            "safety_workspace_rate": 0.0, "safety_arm_bin_rate": 1 / 6, "safety_force_rate": 1 / 6,
            "chamfer_std_m": np.std([0.01, 0.05, 0.02, 0.04])}  # fmt: skip
    assert got.keys() == want.keys() | {"objects"}
    for k, v in want.items():
        assert got[k] == pytest.approx(v), k
    rows = {o["object"]: o for o in got["objects"]}
    assert list(rows) == ["cube", "cylinder", "cup"]
    # episodes, success, Chamfer, misidentified, safety, time-out, unstable, mean steps
    hand = {"cube": (2, 0.5, 0.01, 0.5, 0.0, 0.0, 0.0, 150), "cylinder": (2, 0.0, 0.05, 0.0, 0.5, 0.0, 0.5, 175),
            "cup": (2, 0.5, 0.03, 0.0, 0.0, 0.5, 0.0, 1200)}  # fmt: skip
    for name, (n, s, c, *rates, steps) in hand.items():
        r = rows[name]
        assert r["episodes"] == n and r["success_rate"] == s, name
        assert [r[k] for k in ("misidentified_rate", "safety_rate", "timeout_rate", "unstable_rate")] == rates, name
        assert r["chamfer_m"] == pytest.approx(c) and r["steps_mean"] == pytest.approx(steps), name
        stopped = {"cylinder": 0.5}.get(name, 0.0)  # the cylinder's two episodes hold the safety stop
        assert [r[f"safety_{k}_rate"] for k in ("workspace", "arm_bin", "force")] == [0.0, stopped, stopped], name
    # one row per episode, as the evaluation's episodes_<method>.jsonl has them
    objects = ("cube", "cylinder", "cup", "sphere")
    ep = rollout.episode_rows(rollout.episode_results(metrics, metrics["target"]), objects)
    assert [(r["episode"], r["target"], r["ended"], r["steps"], r["points"]) for r in ep] == [
        (0, "cube", ["success"], 100, 5),
        (1, "cube", ["misidentified"], 200, 0),
        (2, "cylinder", ["safety"], 300, 7),
        (3, "cup", ["success"], 400, 9),
        (4, "cup", ["timeout"], 2000, 4),
        (5, "cylinder", ["unstable"], 50, 0),
    ]
    assert [r["safety_rules"] for r in ep] == [[], [], ["arm_bin", "force"], [], [], []]
    assert [r["chamfer_m"] for r in ep] == pytest.approx([0.01, None, 0.05, 0.02, 0.04, None])
    assert [r["link_force_max_n"] for r in ep] == [3, 0, 52.5, 8, 1, 0]
    assert ep[3]["init_distance_m"] == pytest.approx(0.4)
    assert "first_target_point_step" not in ep[0]  # no per-step curve, no such fields
    # with the per-step Chamfer curve (NaN: no target point yet, or the episode over): when the target's
    # first point came (the steps taken by then) and the lowest Chamfer, by hand
    nan = np.nan
    curve = np.array([[nan, 0.05, 0.01, nan, nan], [nan] * 5, [0.09, 0.07, 0.08, 0.05, nan],
                      [nan, nan, nan, 0.03, 0.02], [nan, nan, 0.09, 0.08, 0.085], [nan] * 5])  # fmt: skip
    ep = rollout.episode_rows(rollout.episode_results(metrics, metrics["target"], curve), objects)
    assert [r["first_target_point_step"] for r in ep] == [2, None, 1, 4, 3, None]
    assert [r["chamfer_min_m"] for r in ep] == pytest.approx([0.01, None, 0.05, 0.02, 0.08, None])
    # and the summary's: targets touched, time-outs that never touched theirs (the last episode made one
    # here), the median first-point step and the mean lowest Chamfer of those touched, all and per object
    res = rollout.episode_results({**metrics, "timeout": f(0, 0, 0, 0, 1, 1)}, metrics["target"], curve)
    target = np.asarray(metrics["target"])
    hand = [(target >= 0, 4 / 6, 1 / 6, 2.5, 0.04), (target == 0, 0.5, 0, 2, 0.01),
            (target == 1, 0.5, 0.5, 1, 0.05), (target == 2, 1, 0, 3.5, 0.05)]  # fmt: skip
    for sel, touched, untouched, first, low in hand:
        got = rollout.summarise(res, sel)
        assert got["target_touched_rate"] == pytest.approx(touched) and got["timeout_untouched_rate"] == untouched
        assert got["first_target_point_step_median"] == first and got["chamfer_min_m"] == pytest.approx(low)
    never = rollout.summarise(res, np.arange(6) == 5)  # the cylinder episode that never touched it
    assert never["target_touched_rate"] == 0
    assert never["chamfer_min_m"] is None and never["first_target_point_step_median"] is None
    assert "target_touched_rate" not in rollout.summarise(rollout.episode_results(metrics, target), target >= 0)
    # how far each target moved (run_episodes fills it): in each row, and the median of those selected
    moved = res.replace(target_moved_m=np.array([0.001, 0.0, 0.03, 0.002, 0.05, 0.01]))
    assert [r["target_moved_m"] for r in rollout.episode_rows(moved, objects)] == pytest.approx(moved.target_moved_m)
    assert [
        rollout.summarise(moved, sel)["target_moved_m_median"] for sel in (target >= 0, target == 1)
    ] == pytest.approx([0.006, 0.02])
    assert "target_moved_m" not in ep[0] and "target_moved_m_median" not in rollout.summarise(res, target >= 0)
    # no episode gathered points: no Chamfer (None), not -1
    assert ds.episode_summary({**metrics, "chamfer_m": f(-1, -1, -1, -1, -1, -1)}, ("a", "b", "c"))["chamfer_m"] is None
    with pytest.raises(ValueError, match=r"targets \[0, 1, 2\] do not index the bin's 2 objects"):
        ds.episode_summary(metrics, ("cube", "cylinder"))


def test_evaluation_equals_the_recording_rollout_and_a_finished_run_needs_no_samples(env, student, tmp_path):
    """Evaluation's rollout (record=False) brings back only the final metrics: they equal the
    recording rollout's with the same key. A finished run's folder without
    its round samples still resumes (to evaluate), one with rounds left does not."""
    hcfg = heuristic.make_heuristic(env)
    teacher = lambda s, obs, key: heuristic.act(hcfg, s, obs)  # noqa: E731
    tstate = heuristic.init_state(hcfg)
    rollout = ds.make_rollout(env, student, teacher, 2, latency=True)
    params = ds.init_params(student, jax.random.PRNGKey(3))
    key = jax.random.PRNGKey(5)
    for beta in (1.0, 0.0):
        x_all, y_all, mask, want = ds.run_round(rollout, params, tstate, beta, 12, key)
        *nothing, got = ds.run_round(rollout, params, tstate, beta, 12, key, record=False)
        x3, y3, _, got3 = ds.run_round(rollout, params, tstate, beta, 12, key, record_every=3)
        # one step at a time (chunk 1; the default runs the 12 in one scan): the same samples
        x1, y1, _, got1 = ds.run_round(rollout, params, tstate, beta, 12, key, chunk=1)
        np.testing.assert_allclose(x1, x_all, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(y1, y_all, rtol=1e-5, atol=1e-6)
        for k in want:
            np.testing.assert_allclose(got1[k], want[k], rtol=1e-5, atol=1e-6, err_msg=k)
        assert mask is None and nothing == [None, None, None]
        assert want.keys() == got.keys() == got3.keys()
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
            np.testing.assert_array_equal(got3[k], want[k], err_msg=k)
        # every 3rd step's samples, steps 0, 3, 6, 9 (no episode ends in 12 steps: 2 rows a step)
        assert len(x_all) == 24
        np.testing.assert_array_equal(x3, x_all.reshape(12, 2, -1)[::3].reshape(8, -1))
        np.testing.assert_array_equal(y3, y_all.reshape(12, 2, -1)[::3].reshape(8, -1))
    # evaluate summarises the same episodes, named by the env's objects
    summary = ds.evaluate(rollout, params, tstate, 12, key, drive_teacher=False)
    assert summary == ds.episode_summary(got, tuple(env.config.scene.objects))
    assert sum(o["episodes"] for o in summary["objects"]) == 2 == summary["episodes"]

    cfg = dataclasses.replace(ds.DistillConfig(student=SMALL), rounds=1, envs=2, steps=4, epochs=1,
                              batch_size=4, eval_envs=2)  # fmt: skip
    _, trained, history = ds.distill(env, teacher, tstate, cfg, lambda r: None, tmp_path)
    assert json.loads((tmp_path / "history.json").read_text()) == history
    for f in (tmp_path / "rounds").iterdir():
        f.unlink()
    notes = []
    _, params2, history2 = ds.distill(env, teacher, tstate, cfg, notes.append, tmp_path)
    assert history2 == history and notes == [{"resumed_after_round": 0, "samples": history[0]["samples"]}]
    for a, b in zip(jax.tree.leaves(params2), jax.tree.leaves(trained), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # A round logged but cut off before its student was saved: the log's first rounds serve.
    (tmp_path / "history.json").write_text(json.dumps(history + [dict(history[0], round=1)]))
    assert ds.distill(env, teacher, tstate, cfg, lambda r: None, tmp_path)[2] == history
    with pytest.raises(ValueError, match=r"lacks rounds/000.npz \(further rounds train on them\)"):
        ds.distill(env, teacher, tstate, dataclasses.replace(cfg, rounds=2), lambda r: None, tmp_path)


def test_a_round_stops_at_the_step_its_last_episode_ends_inside_a_chunk(env, student):
    """Every scene ending after step 5 (forced on the host, the compiled programs unchanged): a
    chunked round keeps the samples of steps 0-5 as stepping one at a time does, not its chunk's
    rest."""
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        ds.run_round(None, None, None, 1.0, 12, jax.random.PRNGKey(0), chunk=0)
    hcfg = heuristic.make_heuristic(env)
    teacher = lambda s, obs, key: heuristic.act(hcfg, s, obs)  # noqa: E731
    rollout = ds.make_rollout(env, student, teacher, 2, latency=True)
    t = [0]

    def forced(fn):
        def run(params, carry, k):
            carry, rec = fn(params, carry, k)
            n = 1 if k.ndim == 1 else len(k)
            ended = (t[0] + np.arange(n) >= 5)[:, None] | np.asarray(rec["ended"]).reshape(n, -1)
            t[0] += n
            return carry, dict(rec, ended=ended[0] if k.ndim == 1 else ended)

        return run

    forced_rollout = rollout._replace(step=forced(rollout.step), steps=forced(rollout.steps))
    params, tstate = ds.init_params(student, jax.random.PRNGKey(3)), heuristic.init_state(hcfg)
    key = jax.random.PRNGKey(5)
    x_all, y_all, *_ = ds.run_round(rollout, params, tstate, 1.0, 12, key)
    assert len(x_all) == 24  # no episode ended in 12 steps: 2 samples a step
    for size in (12, 1):
        t[0] = 0
        x, y, *_ = ds.run_round(forced_rollout, params, tstate, 1.0, 12, key, chunk=size)
        assert t[0] == (12 if size == 12 else 6)
        np.testing.assert_allclose(x, x_all[:12], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(y, y_all[:12], rtol=1e-5, atol=1e-6)


def test_a_guarded_students_rollout_steps_the_guarded_action(env, student):
    """The rollout steps the guard's action for the network's, from the newest frame the student
    has (the NumPy guard on the recorded inputs); its labels stay the teacher's."""
    hcfg = heuristic.make_heuristic(env)
    teacher = lambda s, obs, key: heuristic.act(hcfg, s, obs)  # noqa: E731
    guarded = ds.with_guard(env, student)
    raw = np.array([0.8, -0.9, -1.0, 0.0, 0.0, 0.4, -0.5, 0.5, 0.5, 0.5, 0.5, 0.5], np.float32)
    rollout = ds.make_rollout(env, guarded, teacher, 2, latency=True)
    seen = []
    ds.run_round(rollout, _constant_params(guarded, raw), heuristic.init_state(hcfg), 0.0, 24, jax.random.PRNGKey(2),
                 record=False, on_step=lambda t, carry, rec: seen.append(jax.device_get(rec)))  # fmt: skip
    assert len(seen) == 24
    clipped = 0
    for rec in seen:
        newest = rec["x"].reshape(2, student.config.frames, -1)[:, -1]
        for b in range(2):
            want = nps.guard_action(guarded.guard, raw, newest[b])
            np.testing.assert_allclose(rec["action"][b], want, atol=1e-5)  # float32 against NumPy's float64
            clipped += not np.allclose(want, raw, atol=1e-5)
    assert clipped > 0, "the hand never went below the walls' top: nothing was guarded"
    assert any(np.abs(rec["label"][:, :12] - rec["action"]).max() > 1e-3 for rec in seen)  # labels: the teacher's


def test_teacher_noise_perturbs_the_teachers_course_not_its_labels(env, student):
    """DART: where the teacher drives, the stepped action is its label plus N(0, sigma) noise (clipped
    to [-1, 1]); the labels stay its clean actions (equal to a noiseless run's at the first step,
    the same state); the noise moves the episode off the noiseless one's course."""
    hcfg = heuristic.make_heuristic(env)
    teacher = lambda s, obs, key: heuristic.act(hcfg, s, obs)  # noqa: E731
    sigma, steps, key = 0.1, 16, jax.random.PRNGKey(3)
    recs = {}
    for noise in (0.0, sigma):
        rollout = ds.make_rollout(env, student, teacher, 2, latency=False, teacher_noise=noise)
        recs[noise] = seen = []
        params = ds.init_params(student, jax.random.PRNGKey(0))
        ds.run_round(rollout, params, heuristic.init_state(hcfg), 1.0, steps, key, record=False,
                     on_step=lambda t, carry, rec, seen=seen: seen.append(jax.device_get(rec)))  # fmt: skip
    clean = recs[0.0]
    for rec in clean:  # no noise: the teacher's own action is stepped
        np.testing.assert_allclose(rec["action"], rec["label"][:, :12], atol=1e-6)
    noisy = recs[sigma]
    np.testing.assert_array_equal(noisy[0]["label"], clean[0]["label"])
    label = np.stack([r["label"][:, :12] for r in noisy])
    action = np.stack([r["action"] for r in noisy])
    assert np.abs(action).max() <= 1.0
    inner = np.abs(label) < 1 - 4 * sigma  # where the clip cannot act
    resid = (action - label)[inner]
    assert resid.size > 50  # the heuristic's actions are mostly +-1 or 0
    assert abs(resid.mean()) < 4 * sigma / np.sqrt(resid.size)
    np.testing.assert_allclose(resid.std(), sigma, rtol=4 / np.sqrt(2 * resid.size))  # 4 standard errors
    top = label >= 1  # clipped: the noise can only pull it down
    assert top.any() and (action[top] <= 1).all() and (action[top] < 1 - 1e-3).mean() > 0.3
    later = np.stack([r["x"] for r in noisy[4:]]) - np.stack([r["x"] for r in clean[4:]])
    assert np.abs(later).max() > 1e-3, "the noise did not move the episode"
    with pytest.raises(ValueError, match="teacher_noise must be >= 0"):
        ds.DistillConfig(teacher_noise=-0.1)


def test_frame_offsets_show_the_same_past_in_training_and_on_the_robot(env, tmp_path):
    """A student that sees frames 3 and 1 steps back besides the newest: the DAgger rollout's
    inputs equal what `FrameHistory` builds on the robot from the same frames (the first frame
    standing in for the ones before it), and the artefact keeps the offsets."""
    cfg = dataclasses.replace(SMALL, frames=3, frame_offsets=[3, 1, 0])
    assert cfg.frame_offsets == (3, 1, 0) and SMALL.offsets == (1, 0)
    student = ds.make_student(env, cfg)
    hcfg = heuristic.make_heuristic(env)
    teacher = lambda s, obs, key: heuristic.act(hcfg, s, obs)  # noqa: E731
    rollout = ds.make_rollout(env, student, teacher, 2, latency=False)
    steps, fs = 6, student.frame_size
    x, *_ = ds.run_round(rollout, ds.init_params(student, jax.random.PRNGKey(0)), heuristic.init_state(hcfg), 1.0,
                           steps, jax.random.PRNGKey(4))  # fmt: skip
    x = x.reshape(steps, 2, 3, fs)
    newest = x[:, :, -1]  # the frame of step i's state, i = 0 (reset) .. steps - 1
    assert not np.array_equal(newest[0], newest[-1])
    for b in range(2):
        history = nps.FrameHistory((3, 1, 0))
        for i in range(steps):
            window = history.push(newest[i, b])
            np.testing.assert_array_equal(window, x[i, b])
            np.testing.assert_array_equal(window, newest[[max(i - 3, 0), max(i - 1, 0), i], b])
    ds.export(tmp_path, env, student, ds.init_params(student, jax.random.PRNGKey(0)))
    loaded = nps.load_artefact(tmp_path)
    assert loaded.offsets == (3, 1, 0) and loaded.new_history().offsets.tolist() == [3, 1, 0]
    meta = json.loads((tmp_path / "student.json").read_text())
    (tmp_path / "student.json").write_text(json.dumps(dict(meta, frame_offsets=[1, 3, 0])))
    with pytest.raises(nps.ArtefactError, match="frame_offsets"):
        nps.load_artefact(tmp_path)
    with pytest.raises(ValueError, match="give 2 frames, frames is 3"):
        ds.StudentConfig(frames=3, frame_offsets=(1, 0))
    with pytest.raises(ValueError, match="decrease strictly to 0"):
        ds.StudentConfig(frames=2, frame_offsets=(2, 1))


RECURRENT = dataclasses.replace(SMALL, frames=1, recurrent=6, sequence=4)


def _nonzero_gru(params, key):
    """Random non-zero biases for the GRU (init has zeros), so every term of the cell counts."""
    gru = {k: v + (0.3 * jax.random.normal(jax.random.fold_in(key, i), v.shape) if k.endswith("b") else 0.0)
           for i, (k, v) in enumerate(params["gru"].items())}  # fmt: skip
    return {"layers": [{"w": p["w"] * 3.0, "b": p["b"] + 0.1} for p in params["layers"]], "gru": gru}


def test_recurrent_student_is_flax_s_gru_and_numpy_equals_jax_with_its_memory(env, tmp_path):
    """The cell equals flax.linen.GRUCell (an independent implementation of the same equations) with
    the packed gates unpacked; the NumPy artefact carries its state through an episode like the
    JAX student's scan, and starts again from `new_memory()`."""
    import flax.linen as nn

    student = ds.make_student(env, RECURRENT)
    params = _nonzero_gru(ds.init_params(student, jax.random.PRNGKey(1)), jax.random.PRNGKey(2))
    g, n_h = params["gru"], RECURRENT.recurrent
    cut = lambda a, i: a[..., i * n_h : (i + 1) * n_h]  # noqa: E731
    ref = {"ir": {"kernel": cut(g["gru_wi"], 0), "bias": cut(g["gru_bi"], 0) + cut(g["gru_bh"], 0)},
           "iz": {"kernel": cut(g["gru_wi"], 1), "bias": cut(g["gru_bi"], 1) + cut(g["gru_bh"], 1)},
           "in": {"kernel": cut(g["gru_wi"], 2), "bias": cut(g["gru_bi"], 2)},
           "hr": {"kernel": cut(g["gru_wh"], 0)}, "hz": {"kernel": cut(g["gru_wh"], 1)},
           "hn": {"kernel": cut(g["gru_wh"], 2), "bias": cut(g["gru_bh"], 2)}}  # fmt: skip
    rng = np.random.default_rng(0)
    e, h = rng.normal(size=(4, 32)).astype(np.float32), rng.uniform(-1, 1, (4, n_h)).astype(np.float32)
    want, _ = nn.GRUCell(features=n_h).apply({"params": ref}, jnp.asarray(h), jnp.asarray(e))
    np.testing.assert_allclose(np.asarray(ds.gru_cell(g, jnp.asarray(e), jnp.asarray(h))), want, atol=1e-6)
    np.testing.assert_allclose(nps.gru_cell({k: np.asarray(v) for k, v in g.items()}, e, h), want, atol=1e-6)

    x = rng.normal(size=(7, 1, student.frame_size)).astype(np.float32)
    a_jax, h_jax = ds.apply_sequence(params, jnp.asarray(x.reshape(1, 7, -1)), jnp.zeros((1, n_h)))
    h_step, a_step = jnp.zeros((1, n_h)), []  # the scan (its layers over all steps at once) is `act` step by step
    for w in x:
        a, h_step = ds.act(params, jnp.asarray(w), h_step)
        a_step.append(a[0])
    np.testing.assert_allclose(a_jax[0], np.stack(a_step), atol=1e-6)
    np.testing.assert_allclose(h_jax, h_step, atol=1e-6)
    ds.export(tmp_path, env, student, params)
    loaded = nps.load_artefact(tmp_path)
    assert loaded.recurrent == n_h and json.loads((tmp_path / "student.json").read_text())["recurrent"] == n_h
    memory = loaded.new_memory()
    got = np.stack([loaded.act(w, memory) for w in x])
    np.testing.assert_allclose(got, a_jax[0], atol=2e-5)
    np.testing.assert_allclose(memory.h, h_jax[0], atol=2e-5)
    assert np.abs(got[-1] - got[0]).max() > 1e-3  # the state changes what it does
    np.testing.assert_allclose(loaded.act(x[0], loaded.new_memory()), got[0], atol=1e-6)
    with pytest.raises(ValueError, match=r"needs its memory of \[6\]"):
        loaded.act(x[0])
    # the fitted losses on 5 of the 7 steps: the actions' MSE, and a memory head's (training only)
    # on the NumPy student's states
    head = {"w": rng.normal(size=(n_h, 3)).astype(np.float32), "b": rng.normal(size=3).astype(np.float32)}
    y = rng.uniform(-1, 1, (1, 7, 15)).astype(np.float32)
    m = np.arange(7)[None] < 5
    memory, hs = loaded.new_memory(), []
    for w in x:
        loaded.act(w, memory)
        hs.append(np.asarray(memory.h).reshape(-1))
    want_a = np.mean((got - y[0, :, :12]) ** 2, -1)[:5].mean()
    want_m = np.mean((np.stack(hs) @ head["w"] + head["b"] - y[0, :, 12:]) ** 2, -1)[:5].mean()
    with_head = dict(params, memory={k: jnp.asarray(v) for k, v in head.items()})
    assert ds.imitation_loss(with_head, x.reshape(1, 7, -1), y, m) == pytest.approx(want_a, rel=1e-4)
    assert ds.memory_loss(with_head, x.reshape(1, 7, -1), y, m) == pytest.approx(want_m, rel=1e-4)
    assert ds.memory_loss(params, x.reshape(1, 7, -1), y, m) is None
    arrays = dict(np.load(tmp_path / "student.npz"))
    np.savez(tmp_path / "student.npz", **dict(arrays, gru_wh=arrays["gru_wh"][:, :-1]))
    with pytest.raises(nps.ArtefactError, match=r"gru_wh \[6, 17\] \(expected \[6, 18\]\)"):
        nps.load_artefact(tmp_path)
    np.savez(tmp_path / "student.npz", **{k: v for k, v in arrays.items() if k != "gru_bi"})
    with pytest.raises(nps.ArtefactError, match="missing arrays \\['gru_bi'\\]"):
        nps.load_artefact(tmp_path)


def test_recurrent_fit_learns_what_no_window_shows(env):
    """The action at t is tanh(2 x[t-3]) of an input the newest frame cannot show: the GRU fitted
    by truncated backpropagation (pieces of 4 steps, so most steps need the state carried from
    the piece before) gets it to a fraction of what the best feed-forward student can, on held-out
    episodes; labels after an episode's end (5.0, out of reach of tanh) are masked out."""

    def episodes(student, n, seed, steps=24, lag=3):
        rng = np.random.default_rng(seed)
        x = np.zeros((n, steps, student.input_size), np.float32)
        x[..., 0] = rng.normal(size=(n, steps))
        y = np.zeros((n, steps, 12), np.float32)
        y[:, lag:, 0] = np.tanh(2 * x[:, :-lag, 0])
        mask = np.arange(steps)[None] < rng.integers(steps // 2, steps + 1, n)[:, None]
        y[~mask], x[~mask] = 5.0, 0.0
        return x, y, mask

    losses = {}
    for config in (dataclasses.replace(RECURRENT, hidden=(32,), recurrent=16), SMALL):
        student = ds.make_student(env, dataclasses.replace(config, frames=1, frame_offsets=None))
        x, y, m = episodes(student, 64, 0)
        xt, yt, mt = episodes(student, 32, 1)
        params = ds.init_params(student, jax.random.PRNGKey(0))
        cfg = ds.DistillConfig(student=student.config, epochs=40, batch_size=64, learning_rate=3e-3)
        if config.recurrent:
            params, _ = ds.fit(params, x, y, cfg, jax.random.PRNGKey(1), m)
            losses["gru"] = ds.imitation_loss(params, xt, yt, mt)
            with pytest.raises(ValueError, match="a recurrent student fits episodes"):
                ds.fit(params, x[m], y[m], cfg, jax.random.PRNGKey(1))
        else:
            params, _ = ds.fit(params, x[m], y[m], dataclasses.replace(cfg, batch_size=256), jax.random.PRNGKey(1))
            losses["mlp"] = ds.imitation_loss(params, xt[mt], yt[mt])
    per_action = float(np.var(np.tanh(2 * np.random.default_rng(2).normal(size=100_000)))) / 12  # 1 of 12 moves
    assert losses["mlp"] > 0.5 * per_action  # x[t] says nothing of x[t-3]
    assert losses["gru"] < 0.05 * losses["mlp"], losses


@pytest.mark.parametrize("kind", ["mlp", "gru"])
def test_a_fit_cut_off_goes_on_from_its_last_saved_epoch(env, student, tmp_path, monkeypatch, kind):
    """A fit keeping its progress, stopped after its 3rd of 5 epochs was saved, runs only epochs
    4 and 5 when called again and ends where a fit that never stopped does; the progress of
    another fit (another key) is refused."""
    monkeypatch.setattr(ds, "FIT_SAVE_EVERY_S", 0.0)
    rng = np.random.default_rng(0)
    if kind == "gru":
        student = ds.make_student(env, dataclasses.replace(RECURRENT, hidden=(16,)))
        x = rng.normal(size=(6, 12, student.input_size)).astype(np.float32)
        y = np.tanh(rng.normal(size=(6, 12, 12))).astype(np.float32)
        m = np.arange(12)[None] < rng.integers(6, 13, 6)[:, None]
    else:
        x = rng.normal(size=(40, student.input_size)).astype(np.float32)
        y, m = np.tanh(rng.normal(size=(40, 12))).astype(np.float32), None
    cfg = ds.DistillConfig(student=student.config, epochs=5, batch_size=8, learning_rate=3e-3)
    params, key = ds.init_params(student, jax.random.PRNGKey(0)), jax.random.PRNGKey(1)
    path = tmp_path / "rounds" / "000.fit"
    curve, resumed_curve = {}, {}
    want, want_loss = ds.fit(params, x, y, cfg, key, m, on_epoch=curve.__setitem__)
    assert sorted(curve) == [0, 1, 2, 3, 4] and curve[4] == want_loss  # each epoch's loss, the last returned
    resume, resumed_at = _cut_fits(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        ds.fit(params, x, y, cfg, key, m, path)
    resume()
    got, loss = ds.fit(params, x, y, cfg, key, m, path, on_epoch=resumed_curve.__setitem__)
    assert resumed_at == [3] and loss == want_loss
    assert resumed_curve == {3: curve[3], 4: curve[4]}  # only the epochs this call ran
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="000.fit holds the progress of another fit"):
        ds.fit(params, x, y, cfg, jax.random.PRNGKey(2), m, path)


@pytest.mark.parametrize("kind", ["mlp", "gru"])
def test_a_fit_follows_its_learning_rate_schedule_and_clips_its_gradients(env, student, kind):
    """`learning_rate_end`'s cosine by hand (lr at epoch 0, halfway at epochs / 2), and a fit with
    it and `max_grad_norm` (small enough to clip every update) ends where an independent loop does:
    optax's own clip_by_global_norm + adam, its rate injected at each epoch, over the same single
    full-batch update an epoch (the order within a batch does not change its mean)."""
    cfg = ds.DistillConfig(student=student.config, epochs=4, learning_rate=1e-2, learning_rate_end=1e-3)
    got = [ds.epoch_learning_rate(cfg, e) for e in range(4)]
    np.testing.assert_allclose(got, [1e-2, 1e-3 + 9e-3 * (1 + 0.5**0.5) / 2, 5.5e-3, 1e-3 + 9e-3 * (1 - 0.5**0.5) / 2])
    assert ds.epoch_learning_rate(dataclasses.replace(cfg, learning_rate_end=None), 3) == 1e-2
    for bad in ({"learning_rate": 0.0}, {"learning_rate_end": -1e-3}, {"max_grad_norm": 0.0}):
        with pytest.raises(ValueError, match="bad distill config"):
            dataclasses.replace(cfg, **bad)
    rng = np.random.default_rng(0)
    if kind == "gru":
        student = ds.make_student(env, dataclasses.replace(RECURRENT, hidden=(16,), sequence=6))
        x = rng.normal(size=(4, 6, student.input_size)).astype(np.float32)
        y = np.tanh(rng.normal(size=(4, 6, 12))).astype(np.float32)
        m = np.ones((4, 6), bool)  # one piece (sequence >= 6) of all 4 episodes: one update an epoch
        n_h = RECURRENT.recurrent
        loss = lambda p: ds._sequence_losses(p, x, y, m, jnp.zeros((4, n_h)))[0]  # noqa: E731
    else:
        x = rng.normal(size=(16, student.input_size)).astype(np.float32)
        y, m = np.tanh(rng.normal(size=(16, 12))).astype(np.float32), None
        loss = lambda p: jnp.mean((ds.apply(p, x) - y) ** 2)  # noqa: E731
    bs = 16 if kind == "mlp" else 4 * 6  # every sample, every episode
    cfg = dataclasses.replace(cfg, student=student.config, batch_size=bs, max_grad_norm=0.01)
    params = ds.init_params(student, jax.random.PRNGKey(0))
    assert float(optax.global_norm(jax.grad(loss)(params))) > 0.05  # 5x the clip: it acts
    got, _ = ds.fit(params, x, y, cfg, jax.random.PRNGKey(1), m)
    clipped_adam = lambda learning_rate: optax.chain(optax.clip_by_global_norm(0.01), optax.adam(learning_rate))  # noqa: E731
    opt = optax.inject_hyperparams(clipped_adam)(learning_rate=1e-2)
    want, state = params, opt.init(params)
    for e in range(4):
        state.hyperparams["learning_rate"] = jnp.asarray(ds.epoch_learning_rate(cfg, e))
        updates, state = opt.update(jax.grad(loss)(want), state, want)
        want = optax.apply_updates(want, updates)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    leaves = zip(jax.tree.leaves(got), jax.tree.leaves(params), strict=True)
    moved = max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in leaves)
    assert moved > 1e-3  # it trained


def test_a_recurrent_dagger_keeps_whole_episodes_resumes_exactly_and_drives_the_robot(env, tmp_path):
    """DAgger with the GRU student: a round keeps the whole episodes of every 2nd scene with their
    masks, the state carried through them, and the teacher's memory after each step as the memory
    head's targets (here a counter beside the heuristic's: its step count / 10); the run with its
    newest student removed (as if cut off in round 1's fit) resumes from that round's kept samples
    to the same student, also from a config written before a field with its default existed; the
    exported artefact (no memory head) drives the hardware loop against the simulated robot with its
    memory."""
    import shutil

    hcfg = heuristic.make_heuristic(env)

    def teacher(s, obs, key):
        a, hs = heuristic.act(hcfg, s[0], obs)
        return a, (hs, s[1] + 1)

    count = lambda s: jnp.stack([s[1] / 10.0])  # noqa: E731
    tstate = (heuristic.init_state(hcfg), jnp.int32(0))
    cfg = dataclasses.replace(ds.DistillConfig(student=dataclasses.replace(RECURRENT, memory_targets=1)), rounds=2,
                              envs=4, steps=10, record_every=2, epochs=15, batch_size=8, eval_envs=4)  # fmt: skip
    with pytest.raises(ValueError, match="the teacher has no memory to give"):
        ds.distill(env, teacher, tstate, cfg, lambda r: None, tmp_path)
    with pytest.raises(ValueError, match=r"the teacher's memory has shape \[2\], the student's memory_targets is 1"):
        ds.distill(env, teacher, tstate, cfg, lambda r: None, tmp_path, lambda s: jnp.zeros(2))
    run = lambda: ds.distill(env, teacher, tstate, cfg, lambda r: None, tmp_path, count)  # noqa: E731
    student, trained, history = run()
    assert [h["samples"] for h in history] == [20, 40]  # scenes 0 and 2, 10 steps each (none ends), a round
    assert history[-1]["train_loss"] < 0.5 * history[0]["loss_before"]  # it learns the teacher's actions
    with np.load(tmp_path / "rounds" / "001.npz") as z:
        x, y, m = z["x"], z["y"], z["m"]
    assert x.shape == (2, 10, student.input_size) and m.dtype == bool and m.all()
    assert y.shape == (2, 10, 13)
    np.testing.assert_allclose(y[..., 12], np.broadcast_to(np.arange(1, 11) / 10, (2, 10)), atol=1e-6)
    # the head learnt the count: its MSE at most half the fresh student's (a constant's would be 0.0825)
    assert ds.memory_loss(trained, x, y, m) < 0.5 * history[0]["memory_loss_before"]
    # its state matters: the last step's action after the episode is not the one from a fresh state
    n_h = RECURRENT.recurrent
    a_seq, _ = ds.apply_sequence(trained, jnp.asarray(x), jnp.zeros((2, n_h)))
    a_fresh, _ = ds.act(trained, jnp.asarray(x[:, -1]), jnp.zeros((2, n_h)))
    assert np.abs(np.asarray(a_seq[:, -1]) - np.asarray(a_fresh)).max() > 1e-3

    # As if cut off in round 1's fit: its samples are kept (saved as its rollout ended), its student not.
    shutil.rmtree(tmp_path / "checkpoint" / "checkpoints" / "2")
    saved = json.loads((tmp_path / "checkpoint" / "config.json").read_text())
    del saved["memory_weight"]  # as written before the field existed (its default: the run's)
    (tmp_path / "checkpoint" / "config.json").write_text(json.dumps(saved))
    notes = []
    _, resumed, again = ds.distill(env, teacher, tstate, cfg, notes.append, tmp_path, count)
    timings = [{k: a[k] for k in ("seconds", "fit_seconds")} for a in again]
    assert notes[:2] == [{"resumed_after_round": 0, "samples": 20}, {"resumed_round_samples": 1}]
    assert again == [dict(h, **t) for h, t in zip(history, timings, strict=True)]
    for a, b in zip(jax.tree.leaves(resumed), jax.tree.leaves(trained), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # round 0's samples with no student saved (cut off in its fit) are another config's: refused
    shutil.rmtree(tmp_path / "checkpoint")
    with pytest.raises(ValueError, match=r"rounds/000.npz holds samples of another distill config \(epochs differ\)"):
        ds.distill(env, teacher, tstate, dataclasses.replace(cfg, epochs=3), lambda r: None, tmp_path, count)

    path = ds.export(tmp_path / "artefact", env, student, trained)
    robot, loop, s = _loop(env, path)
    assert s.recurrent == n_h and loop.memory is not None
    a, _ = ds.act(trained, jnp.asarray(x[0, 0]), jnp.zeros(n_h))
    np.testing.assert_allclose(s.act(x[0, :1].reshape(1, -1), s.new_memory()), a, atol=2e-5)
    before = loop.memory.h.copy()
    report = loop.run(max_ticks=5, done=lambda: robot.done)
    assert report.ticks == 5 and report.stopped is None and not np.array_equal(loop.memory.h, before)


def test_onnx_runtime_equals_the_numpy_student_and_the_cli_exports_it(env, tmp_path):
    """`to_onnx` of a feed-forward and of a recurrent artefact: ONNX Runtime's actions (and GRU
    state, fed back tick by tick) equal the NumPy student's over an episode of random windows;
    `tactful export-student --onnx` writes it beside the artefact from a distill run's checkpoint."""
    import onnxruntime as ort  # the dev extra installs it: a missing one fails, not skips

    from tactful_jax import checkpoints
    from tactful_jax.agents.experiment import ExperimentConfig
    from tactful_jax.cli.main import main
    from tactful_jax.deploy.onnx_export import to_onnx

    rng = np.random.default_rng(0)
    for config in (dataclasses.replace(SMALL, hidden=(32, 16)), RECURRENT):
        student = ds.make_student(env, config)
        params = ds.init_params(student, jax.random.PRNGKey(1))
        if config.recurrent:
            params = _nonzero_gru(params, jax.random.PRNGKey(2))
        else:
            params = [{"w": p["w"] * 3.0, "b": p["b"] + 0.1} for p in params]
        folder = ds.export(tmp_path / f"r{config.recurrent}", env, student, params)
        loaded = nps.load_artefact(folder)
        session = ort.InferenceSession(str(to_onnx(loaded, folder)), providers=["CPUExecutionProvider"])
        assert [i.name for i in session.get_inputs()] == (["window", "h"] if config.recurrent else ["window"])
        memory, h = loaded.new_memory(), np.zeros((1, 1, config.recurrent), np.float32)
        got, want = [], []
        for window in rng.normal(size=(6, config.frames, student.frame_size)).astype(np.float32):
            want.append(loaded.act(window, memory))
            if config.recurrent:
                a, h = session.run(None, {"window": window, "h": h})
                np.testing.assert_allclose(h[0, 0], memory.h, atol=1e-5)
            else:
                (a,) = session.run(None, {"window": window})
            got.append(a[0])
        assert np.abs(want).max() > 0.05
        np.testing.assert_allclose(got, want, atol=1e-5)

    exp = load_config("experiment_smoke", cls=ExperimentConfig)
    run = tmp_path / "run"
    run.mkdir()
    (run / "experiment.json").write_text(json.dumps(checkpoints.config_to_dict(exp)))
    from tactful_jax.cli.learn import _env

    student = ds.make_student(_env(exp), RECURRENT)
    params = _nonzero_gru(ds.init_params(student, jax.random.PRNGKey(3)), jax.random.PRNGKey(4))
    checkpoints.save(run / "checkpoint", 1, {"params": params}, ds.DistillConfig(student=RECURRENT))
    assert main(["export-student", "--run", str(run), "--out", str(run / "student"), "--onnx", "--cache-dir", ""]) == 0
    loaded = nps.load_artefact(run / "student")
    session = ort.InferenceSession(str(run / "student" / "student.onnx"), providers=["CPUExecutionProvider"])
    window = rng.normal(size=(1, student.frame_size)).astype(np.float32)
    a, _ = session.run(None, {"window": window, "h": np.zeros((1, 1, RECURRENT.recurrent), np.float32)})
    np.testing.assert_allclose(a[0], loaded.act(window, loaded.new_memory()), atol=1e-5)
    # --guard adds the contact reflexes to a student trained without them; the ONNX graph stays the network
    assert loaded.guard is None
    argv = ["export-student", "--run", str(run), "--out", str(run / "guarded"), "--guard", "--onnx", "--cache-dir", ""]
    assert main(argv) == 0
    guarded = nps.load_artefact(run / "guarded")
    assert guarded.guard == ds.with_guard(_env(exp), student).guard and guarded.guard["wall_clearance_m"] == 0.05
    session = ort.InferenceSession(str(run / "guarded" / "student.onnx"), providers=["CPUExecutionProvider"])
    a, _ = session.run(None, {"window": window, "h": np.zeros((1, 1, RECURRENT.recurrent), np.float32)})
    np.testing.assert_allclose(a[0], guarded.act(window, guarded.new_memory(), guarded=False), atol=1e-5)
    # evaluated again (distill_quality.py --evaluate, safety_stops.py --student): heuristic-taught runs only
    from tactful_jax.cli.deploy import heuristic_taught_rollout

    (run / "checkpoint" / "manifest.json").write_text(json.dumps({"teacher": "runs/exp/ppo"}))
    with pytest.raises(ValueError, match="taught by 'runs/exp/ppo': only heuristic-taught runs"):
        heuristic_taught_rollout(run, 2, guard=True)
    (run / "checkpoint" / "manifest.json").write_text(json.dumps({"teacher": "heuristic"}))
    *_, again, _, _, dcfg = heuristic_taught_rollout(run, 2, guard=True)
    assert again.guard == guarded.guard and dcfg.student == RECURRENT
    # --guard-set (distill_quality.py --evaluate, safety_stops.py --student): the guard with a field changed
    *_, tuned, _, _, _ = heuristic_taught_rollout(run, 2, guard=guard_from_json('{"link_backoff": 1.0}'))
    assert tuned.guard["link_backoff"] == 1.0 and guarded.guard["link_backoff"] == 1.5
    assert {k: v for k, v in tuned.guard.items() if k != "link_backoff"} == {
        k: v for k, v in guarded.guard.items() if k != "link_backoff"
    }


@pytest.mark.parametrize("bad", [{"rounds": 0}, {"eval_steps": 0}, {"beta": 1.5}, {"record_every": 0},
                                 {"memory_weight": -1.0}])  # fmt: skip
def test_bad_distill_configs_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        ds.DistillConfig(**bad)
    with pytest.raises(ValueError, match="memory_targets must be >= 0, and > 0 only with a recurrent student"):
        ds.StudentConfig(memory_targets=4)  # a feed-forward student has no state to hold them


def test_distill_cli_reuses_kept_evaluations_and_refuses_another_experiment(tmp_path, capsys, monkeypatch):
    from types import SimpleNamespace

    from tactful_jax import checkpoints
    from tactful_jax.cli import deploy, learn
    from tactful_jax.cli.main import main
    from tactful_jax.provenance import code_revision

    dcfg = ds.DistillConfig(rounds=2, eval_envs=3, eval_steps=5)
    parts = tmp_path / "parts"
    evaluated = []  # (sensor randomisation, who) of every evaluation actually run
    with monkeypatch.context() as m:  # undone before the CLI below, which builds a real env
        m.setattr(learn, "_env", lambda exp, over: SimpleNamespace(config=SimpleNamespace(horizon=9), **over))
        m.setattr(ds, "make_rollout", lambda env, *a: env.randomize_sensor)

        def evaluate(rollout, params, tstate, steps, key, drive_teacher):  # rollout: the randomisation
            evaluated.append((rollout, "teacher" if drive_teacher else "student"))
            return {"success_rate": 0.5 if drive_teacher else 0.25, "chamfer_m": 0.01, "episodes": 3}

        m.setattr(ds, "evaluate", evaluate)
        rows = deploy.compare(None, None, None, None, None, dcfg, parts=parts)
        assert evaluated == [(False, "teacher"), (False, "student"), (True, "teacher"), (True, "student")]
        names = [f"sensor_randomisation_{r}_{w}.json" for r in ("false", "true") for w in ("student", "teacher")]
        assert sorted(p.name for p in parts.iterdir()) == names
        ratio = [r for r in rows if r.get("metric") == "student_success_ratio"]
        assert [r["value"] for r in ratio] == [0.5, 0.5] and all(r["steps"] == 5 for r in rows)
        # The same call again: every row is kept, nothing is evaluated, the rows are the same.
        evaluated.clear()
        assert deploy.compare(None, None, None, None, None, dcfg, parts=parts) == rows and evaluated == []
        # Each evaluation names the code that ran it, kept with it: a part from an earlier commit says so.
        assert {r["measured_commit"] for r in rows if "metric" not in r} == {code_revision()}
        kept = json.loads((parts / "sensor_randomisation_false_teacher.json").read_text())
        kept["row"]["measured_commit"] = "0123abc"
        (parts / "sensor_randomisation_false_teacher.json").write_text(json.dumps(kept))
        again = deploy.compare(None, None, None, None, None, dcfg, parts=parts)
        assert [r.get("measured_commit") for r in again][:2] == ["0123abc", code_revision()] and evaluated == []
        # Another student (3 rounds): only the student is evaluated again; another evaluation
        # (eval_envs) evaluates both; a cut-off call keeps what ended before it.
        deploy.compare(None, None, None, None, None, dataclasses.replace(dcfg, rounds=3), parts=parts)
        assert evaluated == [(False, "student"), (True, "student")]
        evaluated.clear()
        deploy.compare(None, None, None, None, None, dataclasses.replace(dcfg, eval_envs=4), parts=tmp_path / "p4")
        assert len(evaluated) == 4
        evaluated.clear()
        (parts / "sensor_randomisation_true_teacher.json").unlink()
        deploy.compare(None, None, None, None, None, dataclasses.replace(dcfg, rounds=3), parts=parts)
        assert evaluated == [(True, "teacher")]
        # A heuristic teacher's tuning is in its parts' tag, the default's too: the parts above (kept
        # without one, as an older default's were) are evaluated again, then count for it; a tuned
        # teacher is another teacher
        from types import SimpleNamespace

        from tactful_jax.agents.heuristic import HeuristicTuning

        evaluated.clear()
        for tuning in (HeuristicTuning(), HeuristicTuning(), HeuristicTuning(stall_steps=160)):
            deploy.compare(SimpleNamespace(heuristic=tuning), None, None, None, None,
                           dataclasses.replace(dcfg, rounds=3), parts=parts)  # fmt: skip
        assert len(evaluated) == 8

    run = tmp_path / "run"
    checkpoints.save(run / "checkpoint", 1, {"params": [{"b": np.zeros(2)}]}, dcfg)
    (run / "checkpoint" / "manifest.json").write_text(json.dumps({"teacher": "runs/exp/ppo"}))
    argv = ["distill", "--teacher", "heuristic", "--config", "experiment_smoke", "--out", str(run), "--cache-dir", ""]
    assert main(argv) == 2
    assert "holds a distillation from another teacher or experiment ('runs/exp/ppo')" in capsys.readouterr().err
    # a call that ran there before but saved no student (cut off in round 0, its samples kept) counts too
    import shutil

    shutil.rmtree(run / "checkpoint" / "checkpoints")
    assert main(argv) == 2
    assert "holds a distillation from another teacher or experiment ('runs/exp/ppo')" in capsys.readouterr().err
    # A run saved before a config field existed (its experiment.json lacks it) goes on: the check
    # reads the saved experiment through today's ExperimentConfig; another experiment is still refused
    from tactful_jax.agents.experiment import ExperimentConfig
    from tactful_jax.cli.config import load_config

    saved = checkpoints.config_to_dict(load_config("experiment_smoke", cls=ExperimentConfig))
    del saved["heuristic"]
    (run / "experiment.json").write_text(json.dumps(saved))
    (run / "checkpoint" / "manifest.json").write_text(json.dumps({"teacher": "heuristic"}))

    class Resumed(Exception):
        pass

    monkeypatch.setattr(ds, "distill", lambda *a, **k: (_ for _ in ()).throw(Resumed()))
    with pytest.raises(Resumed):
        main(argv)
    (run / "experiment.json").write_text(json.dumps({**saved, "seed": saved["seed"] + 1}))
    assert main(argv) == 2
    assert "holds a distillation from another teacher or experiment ('heuristic')" in capsys.readouterr().err


def test_non_finite_samples_and_a_diverging_fit_are_refused(env, student, tmp_path, monkeypatch):
    """A NaN or huge input, a NaN label, or a fit whose loss stops being finite would make every
    later student NaN (a GPU run trained five rounds on NaN): each is an error naming where it is."""
    x = np.zeros((5, student.input_size), np.float32)
    y = np.zeros((5, 12), np.float32)
    fs = student.frame_size
    ds._check_samples(x, y, 0, fs)  # finite: accepted
    x[3, 7] = x[1, fs + 7] = x[1, fs + ds.HARDWARE_OBS] = np.nan  # proprio in two frames, a cloud feature
    want = (
        r"\(\|x\| > 1000\) DAgger sample at rollout step 4: 2 of 5 inputs \(frame columns \[7, 1083\]: cloud, proprio\)"
    )
    with pytest.raises(FloatingPointError, match=want):
        ds._check_samples(x, y, 4, fs)
    x[:] = 0.0
    x[2, 5] = 2e3  # finite but far outside the normalised range: refused too
    with pytest.raises(FloatingPointError, match=r"1 of 5 inputs \(frame columns \[5\]: proprio\)"):
        ds._check_samples(x, y, 4, fs)
    y[1, 10] = np.inf
    with pytest.raises(FloatingPointError, match=r"none\), 1 teacher labels \(components \[10\]\); scenes \[6\], 0 of"):
        active = np.isin(np.arange(10), [0, 6, 7, 8, 9])  # the 5 rows are scenes 0, 6, 7, 8, 9
        ds._check_samples(np.zeros_like(x), y, 2, fs, active, np.arange(10) != 6)
    cfg = dataclasses.replace(ds.DistillConfig(student=SMALL), epochs=1, batch_size=4)
    params = ds.init_params(student, jax.random.PRNGKey(0))
    huge = np.full((8, student.input_size), 3e38, np.float32)  # finite, but the first layer overflows
    with pytest.raises(FloatingPointError, match="fit diverged: loss nan at batch 0 of 2"):
        ds.fit(params, huge, np.zeros((8, 12), np.float32), cfg, jax.random.PRNGKey(1))
    # Positive weights: the hidden layer overflows to +inf, the tanh output saturates at 1, so the
    # one batch's loss is a finite 1.0 while its gradient (inf x 0) is NaN: only the parameters show it.
    pos = [{"w": jnp.full_like(p["w"], 1e-3), "b": jnp.zeros_like(p["b"])} for p in params]
    assert ds.imitation_loss(pos, huge[:4], np.zeros((4, 12), np.float32)) == 1.0
    with pytest.raises(FloatingPointError, match="last update left non-finite parameters"):
        ds.fit(pos, huge[:4], np.zeros((4, 12), np.float32), cfg, jax.random.PRNGKey(1))
    # The GRU's fit reads its losses once an epoch is queued: the first update that diverged is
    # named (episodes finite for 4 steps, the second 4-step piece overflows; every later update is
    # NaN too), and nothing of that epoch is kept.
    gru = ds.make_student(env, dataclasses.replace(RECURRENT, hidden=(8,)))
    x = np.zeros((4, 8, gru.input_size), np.float32)
    x[:, 4:] = 3e38
    cfg = dataclasses.replace(ds.DistillConfig(student=gru.config), epochs=2, batch_size=8)  # 2 episodes an update
    monkeypatch.setattr(ds, "FIT_SAVE_EVERY_S", 0.0)  # epoch 1 would be kept, were it finite
    progress = tmp_path / "000.fit"
    with pytest.raises(FloatingPointError, match=r"fit diverged: loss nan at batch 0, step 4$"):
        ds.fit(ds.init_params(gru, jax.random.PRNGKey(0)), x, np.zeros((4, 8, 12), np.float32), cfg,
               jax.random.PRNGKey(1), np.ones((4, 8), bool), progress)  # fmt: skip
    assert ds.checkpoints.latest_step(progress) is None
