import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tactful_jax.assets import mjcf_path
from tactful_jax.geometry import axis_angle_to_quat, quat_mul
from tactful_jax.sim import ur10e


def test_fk_matches_mujoco_c_on_the_shipped_arm():
    m = mujoco.MjModel.from_xml_path(str(mjcf_path("ur10e.xml")))
    d = mujoco.MjData(m)
    fk = jax.jit(ur10e.frames)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(ur10e.JOINT_LOWER_RAD, ur10e.JOINT_UPPER_RAD)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        t = np.asarray(fk(jnp.asarray(q, jnp.float32)))[-1]
        np.testing.assert_allclose(t[:3, 3], d.site_xpos[0], atol=2e-5)
        np.testing.assert_allclose(t[:3, :3], d.site_xmat[0].reshape(3, 3), atol=2e-5)


def test_published_dh_reach():
    # Fully stretched (all zero): the flange is a2 + a3 out along -x of the base, d1 - d5 high.
    t = np.asarray(ur10e.frames(jnp.zeros(6)))[-1]
    np.testing.assert_allclose(t[:3, 3], [-1.18425, -(0.17415 + 0.11655), 0.1807 - 0.11985], atol=1e-5)


def test_jacobian_matches_finite_differences():
    q = jnp.asarray(ur10e.HOME_Q_RAD, jnp.float32) + 0.1
    jac = np.asarray(ur10e.jacobian(q))
    eps = 1e-3
    p0, _ = ur10e.flange_pose(q)
    for i in range(6):
        dq = jnp.zeros(6).at[i].set(eps)
        p1, _ = ur10e.flange_pose(q + dq)
        np.testing.assert_allclose((np.asarray(p1) - np.asarray(p0)) / eps, jac[:3, i], atol=2e-3)


def test_ik_reaches_commanded_delta_poses_and_respects_limits():
    solve = jax.jit(jax.vmap(lambda q, p, r: ur10e.solve_ik(q, p, r, iterations=5)))
    rng = np.random.default_rng(1)
    n = 64
    q0 = np.asarray(ur10e.HOME_Q_RAD) + rng.uniform(-0.3, 0.3, (n, 6))
    pos, quat = jax.vmap(ur10e.flange_pose)(jnp.asarray(q0, jnp.float32))
    dp = rng.uniform(-0.01, 0.01, (n, 3))
    dr = rng.uniform(-0.05, 0.05, (n, 3))
    tq = quat_mul(axis_angle_to_quat(jnp.asarray(dr, jnp.float32)), quat)
    q = solve(jnp.asarray(q0, jnp.float32), pos + dp, tq)
    err = np.asarray(jax.vmap(ur10e.pose_error)(q, pos + dp, tq))
    assert np.abs(err[:, :3]).max() < 1e-4  # 0.1 mm
    assert np.abs(err[:, 3:]).max() < 1e-3  # 1 mrad
    # Far targets from configurations at the limits: never outside them.
    q_edge = jnp.asarray(np.where(rng.random((n, 6)) < 0.5, ur10e.JOINT_LOWER_RAD, ur10e.JOINT_UPPER_RAD) * 0.999)
    far = jnp.asarray(rng.uniform(-1.5, 1.5, (n, 3)), jnp.float32)
    q = np.asarray(solve(q_edge.astype(jnp.float32), far, tq))
    assert np.all(q >= ur10e.JOINT_LOWER_RAD) and np.all(q <= ur10e.JOINT_UPPER_RAD)


def test_ik_step_is_speed_limited():
    q0 = jnp.asarray(ur10e.HOME_Q_RAD, jnp.float32)
    pos, quat = ur10e.flange_pose(q0)
    limit = jnp.asarray(ur10e.MAX_SPEED_RAD_S, jnp.float32) * 0.05
    q = ur10e.solve_ik(q0, pos + jnp.array([0.3, 0.2, -0.2]), quat, iterations=5, max_step_rad=limit)
    assert np.all(np.abs(np.asarray(q - q0)) <= np.asarray(limit) + 1e-6)
