"""The heuristic expert on synthetic observations, and demonstration windows."""

import jax.numpy as jnp
import numpy as np
import pytest

from tactful_jax.agents import heuristic as h
from tactful_jax.agents.rollout import Demos
from tactful_jax.envs.bin_search import OBS_SIZE

LO, HI = (0.35, -0.3, -0.02), (1.05, 0.3, 0.55)
CFG = h.HeuristicConfig(workspace_lower=LO, workspace_upper=HI, history=2)


def _obs(ee, touch=0.0):
    lo, hi = np.array(LO), np.array(HI)
    o = np.zeros(OBS_SIZE, np.float32)
    o[:3] = 2 * (np.asarray(ee) - lo) / (hi - lo) - 1
    o[CFG.taxel_offset + 100] = touch
    flat = np.zeros(2 * OBS_SIZE + 2, np.float32)
    flat[OBS_SIZE : 2 * OBS_SIZE] = o
    flat[-2:] = [0, 1]
    return jnp.asarray(flat)


def test_raster_covers_the_bin_inside_the_margin():
    wp = h.raster(CFG)
    assert wp.shape[1] == 3 and len(wp) % 2 == 0
    assert wp[:, 0].min() >= LO[0] + CFG.sweep_margin_m - 1e-6 and wp[:, 0].max() <= HI[0] - CFG.sweep_margin_m + 1e-6
    ys = np.unique(np.round(wp[:, 1], 6))
    np.testing.assert_allclose(np.diff(ys), CFG.row_spacing_m, atol=1e-6)  # 0.48 m wide: 7 rows, 0.08 apart


def test_raster_rows_span_both_margins_at_most_row_spacing_apart():
    import dataclasses

    for spacing, rows in ((0.10, [-0.15, -0.05, 0.05, 0.15]), (0.08, [-0.15, -0.075, 0.0, 0.075, 0.15])):
        cfg = dataclasses.replace(CFG, bin_lower_m=(0.45, -0.2), bin_upper_m=(0.95, 0.2), sweep_margin_m=0.05,
                                  row_spacing_m=spacing)  # fmt: skip
        wp = h.raster(cfg)
        np.testing.assert_allclose(np.unique(np.round(wp[:, 1], 6)), rows, atol=1e-6)
        np.testing.assert_allclose([wp[:, 0].min(), wp[:, 0].max()], [0.50, 0.90], atol=1e-6)


def _hand_obs(ee, hand):
    """`_obs` with the observed actuated hand angles h_t (fractions of their ranges) set."""
    obs = np.array(_obs(ee))
    obs[OBS_SIZE + CFG.taxel_offset - 6 : OBS_SIZE + CFG.taxel_offset] = hand
    return jnp.asarray(obs)


def test_open_handed_sweep_reaches_every_waypoint_by_the_walls():
    """With `open_sweep` the rows run `open_wall_clearance_m` from the walls once the hand is open,
    and a kinematic hand following the heuristic reaches every waypoint in turn (none is pulled
    off by a clearance: a raster 4 cm from the -x wall under the grasp's 9 cm stalled at its first
    waypoint for a whole CPU eval); a hand still closed keeps the grasp's `wall_clearance_m`; a
    raster inside a clearance it may not cross is refused."""
    import dataclasses

    import jax

    cfg = dataclasses.replace(CFG, bin_lower_m=(0.45, -0.2), bin_upper_m=(0.95, 0.2), wall_height_m=0.15,
                              wall_clearance_m=0.09, open_wall_clearance_m=0.05, sweep_margin_m=0.05,
                              row_spacing_m=0.10, one_way_rows=True, open_sweep=True)  # fmt: skip
    wp = h.raster(cfg)
    assert wp[:, 0].min() < 0.45 + 0.09 - 0.03 and np.abs(wp[:, 1]).max() > 0.2 - 0.09 + 0.03  # past the grasp's
    act = jax.jit(lambda s, o: h.act(cfg, s, o))

    def follow(hand, steps):
        s, ee, reached = h.init_state(cfg), wp[0] + np.array([0.2, 0.1, 0.1]), []
        for _ in range(steps):
            before = int(s.waypoint)
            a, s = act(s, _hand_obs(ee, hand))
            if int(s.waypoint) != before:
                reached.append(before)
            ee = ee + np.asarray(a[:3]) * cfg.max_translation_m
        return reached, ee

    reached, _ = follow(0.0, 600)
    assert reached[: len(wp)] == list(range(len(wp)))  # every waypoint, in order, once around
    reached, ee = follow(1.0, 200)  # the hand closed: held 9 cm off both walls, short of the first
    assert reached == [] and ee[0] >= 0.45 + 0.09 - 1e-3 and ee[1] >= -0.2 + 0.09 - 1e-3
    with pytest.raises(ValueError, match="sweep_margin_m"):
        dataclasses.replace(cfg, open_sweep=False)  # the rows at 5 cm, but the clearance 9 cm


def test_sweep_heads_for_the_waypoint_then_explores_a_contact_then_resumes():
    s = h.init_state(CFG)
    wp0 = h.raster(CFG)[0]
    a, s = h.act(CFG, s, _obs(wp0 + np.array([0.05, 0.0, 0.0])))
    assert int(s.phase) == h.SWEEP
    assert a[0] == -1.0 and abs(float(a[1])) < 1e-5  # full speed back towards the waypoint in x
    contact = np.array([0.6, 0.0, 0.05])
    a, s = h.act(CFG, s, _obs(contact, touch=0.5))
    assert int(s.phase) == h.EXPLORE
    np.testing.assert_allclose(s.contact, contact, atol=1e-5)
    for _ in range(CFG.explore_steps):
        a, s = h.act(CFG, s, _obs(contact))
        assert np.all(np.abs(np.asarray(a)) <= 1.0)
    assert int(s.phase) == h.SWEEP and bool(s.explored_mask[0])
    # Touching the explored place again does not restart the exploration.
    _, s2 = h.act(CFG, s, _obs(contact + np.array([0.02, 0.0, 0.0]), touch=0.5))
    assert int(s2.phase) == h.SWEEP
    _, s3 = h.act(CFG, s, _obs(contact + np.array([0.2, 0.0, 0.0]), touch=0.5))
    assert int(s3.phase) == h.EXPLORE


def test_memory_features_are_what_the_heuristic_remembers():
    """Hand-derived: a fresh sweep, then a probe half-way through the first ring, then a quarter
    into probe 1 of the fourth ring (past explore_steps, as the never-ending last exploration)."""
    wp = h.raster(CFG)
    lo, hi = np.array(LO), np.array(HI)
    box = lambda p: 2 * (np.asarray(p) - lo[: len(p)]) / (hi - lo)[: len(p)] - 1  # noqa: E731
    s0 = h.init_state(CFG)
    want = [0, 0, 0, 1, 0, 0, 1, 0, 0, *box([0.0, 0.0]), *box(wp[0]), 0, 0]
    np.testing.assert_allclose(h.memory_features(CFG, s0), want, atol=1e-6)
    per = CFG.explore_steps // CFG.probes  # 20 steps a probe
    s1 = s0.replace(phase=jnp.int32(h.EXPLORE), timer=jnp.int32(2 * per + per // 2), centre=jnp.asarray([0.7, 0.3]),
                    waypoint=jnp.int32(len(wp) + 3), explored_mask=jnp.asarray([True, False, False, False]),
                    objects=jnp.int32(2))  # fmt: skip
    a = 2 * np.pi * 2 / CFG.probes  # probe 2
    want = [1, 50 / 120, 0, -1, 0, np.sin(a), np.cos(a), 0, 0, 0, 1, *box(wp[3]), 0.25, 0.5]
    np.testing.assert_allclose(h.memory_features(CFG, s1), want, atol=1e-6)
    s2 = s1.replace(timer=jnp.int32(per * (3 * CFG.probes + 1) + per // 4), objects=jnp.int32(7))
    a = 2 * np.pi / CFG.probes  # probe 1 (a partial grasp), cycle 3: turned by half a probe, at 0.6 of the radius
    want = [1, 1, 1, 0, 1, np.sin(a), np.cos(a), 1, 1, 0, 1, *box(wp[3]), 0.25, 1]
    np.testing.assert_allclose(h.memory_features(CFG, s2), want, atol=1e-6)
    assert h.memory_features(CFG, s2).shape == (h.MEMORY_FEATURES,)


def test_heuristic_reads_only_the_policy_observation():
    """Perturbing everything the heuristic must not see (privileged pose, object poses) is moot by
    construction: `act` takes the policy observation alone; the same observation gives the same
    action whatever the hidden state."""
    s = h.init_state(CFG)
    obs = _obs(np.array([0.6, 0.1, 0.05]), touch=0.3)
    a1, _ = h.act(CFG, s, obs)
    a2, _ = h.act(CFG, s, obs + 0.0)
    np.testing.assert_array_equal(a1, a2)
    import inspect

    assert list(inspect.signature(h.act).parameters) == ["config", "state", "policy_obs"]


def test_demo_windows_rebuild_the_env_history():
    k, n_extra = 3, 2
    rng = np.random.default_rng(0)
    lengths = [4, 2]
    obs, extra, ep, t = [], [], [], []
    for e, n in enumerate(lengths):
        for i in range(n):
            obs.append(rng.normal(size=OBS_SIZE).astype(np.float32))
            extra.append(rng.normal(size=n_extra).astype(np.float32))
            ep.append(e)
            t.append(i)
    demos = Demos(np.stack(obs), np.stack(extra), np.zeros((len(t), 12)), np.array(ep), np.array(t), k)
    w = demos.windows()
    # Manual ring buffer like the env's: newest last, mask of valid slots.
    idx = 0
    for n in lengths:
        hist, mask = np.zeros((k, OBS_SIZE)), np.zeros(k)
        for _ in range(n):
            hist = np.concatenate([hist[1:], obs[idx][None]])
            mask = np.concatenate([mask[1:], [1.0]])
            want = np.concatenate([hist.reshape(-1), mask, extra[idx]])
            np.testing.assert_allclose(w[idx], want, atol=0)
            idx += 1


def test_heights_are_fingertip_heights_for_the_real_hand():
    """make_heuristic's sweep keeps the open hand's fingertips above the floor (and below the
    objects' tops, so they brush them) and its travel height clears the bin walls with them."""
    from tactful_jax.cli.config import load_config
    from tactful_jax.envs import BinSearchEnv
    from tactful_jax.sim.scene import EE_OFFSET_M, FINGER_REACH_M

    env = BinSearchEnv(load_config("smoke"))
    cfg = h.make_heuristic(env)
    tips_below_ee = FINGER_REACH_M - EE_OFFSET_M[2]  # straight fingers, pointing down
    assert cfg.tip_offset_m == pytest.approx(tips_below_ee)
    tip_z = h.raster(cfg)[:, 2] - tips_below_ee
    sweep = tip_z < env.config.scene.bin.wall_height_m
    assert sweep.sum() >= 4 and np.all(tip_z[sweep] > 0.01) and np.all(tip_z[sweep] < 0.06)  # above the floor,
    # below the 6 cm cube's top; the one-way rows' returns clear the walls
    assert np.all(tip_z[~sweep] > env.config.scene.bin.wall_height_m)
    travel_tip_z = cfg.wall_height_m + cfg.travel_clearance_m
    assert travel_tip_z > env.config.scene.bin.wall_height_m
    assert travel_tip_z + tips_below_ee < env.workspace_upper[2]  # and the EE stays in the workspace


def test_sweeps_low_inside_the_bin_and_backs_off_when_pressing():
    import dataclasses

    cfg = dataclasses.replace(CFG, bin_lower_m=(0.45, -0.2), bin_upper_m=(0.95, 0.2), backoff_threshold=0.3)
    wp = h.raster(cfg)
    far_along_row = wp[0] + np.array([0.3, 0.0, 0.0])  # 30 cm from the waypoint, inside the bin, at sweep height
    a, _ = h.act(cfg, h.init_state(cfg), _obs(far_along_row))
    assert a[0] == -1.0 and abs(float(a[2])) < 1e-5  # along the row, no climb to travel height
    outside = np.array([0.40, 0.25, wp[0, 2]])  # beside the bin: climb over the wall first
    a, _ = h.act(cfg, h.init_state(cfg), _obs(outside))
    assert a[2] == 1.0
    a, _ = h.act(cfg, h.init_state(cfg), _obs(far_along_row, touch=0.5))  # pressing hard: straight up
    np.testing.assert_allclose(np.asarray(a[:3]), [0.0, 0.0, 1.0])
    a, _ = h.act(cfg, h.init_state(cfg), _obs(far_along_row, touch=0.1))  # a light touch: explore it
    assert abs(float(a[0])) > 0.5  # off to its first probe, not straight up
    carried = far_along_row + np.array([0.0, 0.0, cfg.wall_height_m + 0.05])  # above the walls: an object held
    a, _ = h.act(cfg, h.init_state(cfg), _obs(carried, touch=0.5))
    assert float(a[2]) < 0.0  # no retreat out of the workspace: down to the probe


def test_moves_slowly_inside_the_bin_and_slower_while_touching():
    """A full-speed step into an object gave one-step link-force spikes of 43-125 N (limit 40 N)
    before any taxel could trigger the retreat: below the walls' top the step is capped at
    `low_speed`, and at `touch_speed` while a taxel reads contact; above the walls it is full."""
    import dataclasses

    cfg = dataclasses.replace(CFG, bin_lower_m=(0.45, -0.2), bin_upper_m=(0.95, 0.2), low_speed=0.4,
                              touch_speed=0.25, backoff_threshold=0.3)  # fmt: skip
    wp = h.raster(cfg)
    low = wp[0] + np.array([0.3, 0.0, 0.0])  # inside the bin, at sweep height, far from the waypoint
    a, _ = h.act(cfg, h.init_state(cfg), _obs(low))
    np.testing.assert_allclose(float(a[0]), -0.4, atol=1e-6)
    s = h.init_state(cfg)
    a, s = h.act(cfg, s, _obs(low, touch=0.1))  # contact: explore, at touch speed
    assert int(s.phase) == h.EXPLORE and 0.2 < float(jnp.max(jnp.abs(a[:3]))) <= 0.25 + 1e-6
    rising = np.array([wp[0, 0], wp[0, 1], wp[0, 2] - 0.05])  # below the first waypoint: straight up
    a, _ = h.act(cfg, h.init_state(cfg), _obs(rising))
    np.testing.assert_allclose(np.asarray(a[:3]), [0.0, 0.0, 1.0], atol=1e-5)  # rising at full speed
    a, _ = h.act(cfg, h.init_state(cfg), _obs(wp[0] + np.array([0.0, 0.0, 0.05])))
    np.testing.assert_allclose(float(a[2]), -0.4, atol=1e-6)  # but coming down slowly
    high = np.array([0.40, 0.25, cfg.wall_height_m + cfg.tip_offset_m + 0.05])  # above the walls
    a, _ = h.act(cfg, h.init_state(cfg), _obs(high))
    assert float(jnp.max(jnp.abs(a[:3]))) == 1.0


def _follow(cfg, s, ee, steps, touch=0.0):
    """Closed loop on a kinematic hand: the end effector moves exactly as commanded."""
    ee = np.asarray(ee, np.float64)
    path, actions = [], []
    for _ in range(steps):
        a, s = h.act(cfg, s, _obs(ee, touch=touch))
        a = np.asarray(a)
        ee = ee + a[:3] * cfg.max_translation_m
        path.append(ee.copy())
        actions.append(a)
    return s, np.stack(path), np.stack(actions)


def test_probes_keep_the_hand_off_the_walls():
    """A contact near a corner: below the walls' top every probe stays `open_wall_clearance_m`
    inside them and the hand closes only `wall_clearance_m` inside (curled fingers closing on a
    wall spiked link forces to 36-110 N)."""
    import dataclasses

    cfg = dataclasses.replace(CFG, bin_lower_m=(0.45, -0.2), bin_upper_m=(0.95, 0.2), wall_clearance_m=0.09,
                              open_wall_clearance_m=0.05, wall_height_m=0.15, explore_steps=120,
                              sweep_margin_m=0.09)  # fmt: skip
    contact = np.array([0.86, 0.12, 0.05])
    s = h.init_state(cfg)
    _, s = h.act(cfg, s, _obs(contact, touch=0.5))
    assert int(s.phase) == h.EXPLORE
    s, path, actions = _follow(cfg, s, contact, 2 * cfg.explore_steps)
    settled = path[cfg.explore_steps :]  # after the walk in from the contact
    assert settled[:, 0].max() <= 0.95 - 0.05 + 1e-3 and settled[:, 1].max() <= 0.2 - 0.05 + 1e-3
    where = np.concatenate([contact[None], path[:-1]])  # the EE when each action was chosen
    closing = np.any(actions[:, 6:] > 0, axis=1)
    assert closing.any()
    assert where[closing, 0].max() <= 0.95 - 0.09 + 0.01 and where[closing, 1].max() <= 0.2 - 0.09 + 0.01
    unclamped = dataclasses.replace(cfg, wall_clearance_m=0.0)
    s0 = h.init_state(unclamped)
    _, s0 = h.act(unclamped, s0, _obs(contact, touch=0.5))
    _, path0, _ = _follow(unclamped, s0, contact, 2 * cfg.explore_steps)
    assert path0[:, 0].max() > 0.95 - 0.05 + 0.005  # the ring alone would go there


def test_exploration_centres_on_where_the_hand_touches():
    s = h.init_state(CFG)
    first, then = np.array([0.60, 0.0, 0.05]), np.array([0.64, 0.02, 0.05])
    _, s = h.act(CFG, s, _obs(first, touch=0.5))
    for _ in range(3):
        _, s = h.act(CFG, s, _obs(then, touch=0.5))
    np.testing.assert_allclose(s.centre, (first[:2] + 3 * then[:2]) / 4, atol=1e-5)
    _, s2 = h.act(CFG, s, _obs(np.array([0.7, 0.1, 0.05])))  # not touching: no update
    np.testing.assert_allclose(s2.centre, s.centre, atol=0)


def test_grasps_open_on_the_way_in_and_close_once_settled():
    s = h.init_state(CFG)
    contact = np.array([0.6, 0.0, 0.05])
    _, s = h.act(CFG, s, _obs(contact, touch=0.5))
    per_probe = CFG.explore_steps // CFG.probes
    _, _, actions = _follow(CFG, s, contact, per_probe - 1)  # the rest of the first (full-grasp) probe
    hand = actions[:, 6:]
    frac = (np.arange(per_probe - 1) + 1.0) / per_probe  # the contact step was the probe's step 0
    np.testing.assert_array_equal(hand[frac < 0.45], -1.0)
    np.testing.assert_array_equal(hand[(frac >= 0.45) & (frac < 0.8)], 1.0)
    np.testing.assert_array_equal(hand[frac >= 0.8], -1.0)
    # open_speed: the hand opens at that fraction of the full rate, closes as before
    import dataclasses

    slow = dataclasses.replace(CFG, open_speed=0.4)
    _, s = h.act(slow, h.init_state(slow), _obs(contact, touch=0.5))
    _, _, actions = _follow(slow, s, contact, per_probe - 1)
    hand = actions[:, 6:]
    np.testing.assert_allclose(hand[frac < 0.45], -0.4, rtol=1e-6)
    np.testing.assert_array_equal(hand[(frac >= 0.45) & (frac < 0.8)], 1.0)
    np.testing.assert_allclose(hand[frac >= 0.8], -0.4, rtol=1e-6)
    sweeping, _ = h.act(slow, h.init_state(slow), _obs(np.array([0.6, 0.0, 0.3])))
    np.testing.assert_allclose(np.asarray(sweeping[6:]), -0.2, rtol=1e-6)  # the sweep's hand is unchanged


def test_tuning_speeds_are_fractions_and_name_the_method():
    assert h.label(h.HeuristicTuning(open_speed=0.5, low_speed=0.15)) == "heuristic_low_speed_0.15_open_speed_0.5"
    assert h.label(h.HeuristicTuning()) == "heuristic"
    for bad in (
        {"low_speed": 0.0},
        {"open_speed": 1.5},
        {"open_speed": "fast"},
        {"low_turn_speed": 0.0},
        {"low_turn_speed": 1.2},
    ):
        with pytest.raises(ValueError, match=f"heuristic.{next(iter(bad))} must be a fraction"):
            h.HeuristicTuning(**bad)


def test_max_objects_refines_the_last_object_and_stops_sweeping():
    import dataclasses

    cfg = dataclasses.replace(CFG, max_objects=1)
    contact = np.array([0.6, 0.0, 0.05])
    s = h.init_state(cfg)
    _, s = h.act(cfg, s, _obs(contact, touch=0.5))
    s, path, _ = _follow(cfg, s, contact, 3 * cfg.explore_steps)
    assert int(s.phase) == h.EXPLORE and int(s.objects) == 1 and not bool(s.explored_mask[0])
    assert np.abs(path[:, :2] - contact[:2]).max() < 2 * cfg.probe_radius_m  # still circling it
    far = contact + np.array([0.3, 0.0, 0.0])  # another object: ignored
    _, s2 = h.act(cfg, s.replace(phase=jnp.int32(h.SWEEP)), _obs(far, touch=0.5))
    assert int(s2.phase) == h.SWEEP
    # Without the limit the same exploration ends and the sweep resumes.
    s = h.init_state(CFG)
    _, s = h.act(CFG, s, _obs(contact, touch=0.5))
    s, _, _ = _follow(CFG, s, contact, CFG.explore_steps)
    assert int(s.phase) == h.SWEEP and int(s.objects) == 1


def test_probes_by_a_wall_go_in_open_handed_closer_to_it():
    import dataclasses

    cfg = dataclasses.replace(CFG, bin_lower_m=(0.45, -0.2), bin_upper_m=(0.95, 0.2), wall_clearance_m=0.09,
                              open_wall_clearance_m=0.05, wall_height_m=0.15, explore_steps=120,
                              sweep_margin_m=0.09)  # fmt: skip
    contact = np.array([0.88, 0.0, 0.05])  # by the +x wall, mid-y
    s = h.init_state(cfg)
    _, s = h.act(cfg, s, _obs(contact, touch=0.5))
    s, path, actions = _follow(cfg, s, contact, 2 * cfg.explore_steps)
    settled = path[cfg.explore_steps :]  # after the walk in from the contact
    assert settled[:, 0].max() > 0.95 - 0.09 + 0.02  # closer to the wall than a grasp may go ...
    assert settled[:, 0].max() <= 0.95 - 0.05 + 1e-3  # ... but not closer than the open hand's half width
    by_wall = path[:-1, 0] > 0.95 - 0.09 + 0.005
    assert by_wall.any() and np.all(actions[1:][by_wall, 6:] <= 0.0)  # never closing there
    assert np.any(actions[:, 6:] == 1.0)  # away from the wall it still grasps


def _orientation_obs(ee, quat, touch=0.0):
    """An observation whose p_t carries the flange orientation as the env writes it."""
    from tactful_jax.envs.bin_search import _euler_xyz

    flat = np.asarray(_obs(ee, touch)).copy()
    e = np.asarray(_euler_xyz(jnp.asarray(quat, jnp.float32)))
    flat[OBS_SIZE + 3 : OBS_SIZE + 9] = np.concatenate([np.sin(e), np.cos(e)])
    return jnp.asarray(flat)


def test_palm_direction_matches_the_rotated_hand_axis():
    from tactful_jax.envs.bin_search import _euler_xyz
    from tactful_jax.geometry.transforms import quat_rotate

    rng = np.random.default_rng(3)
    for q in rng.normal(size=(20, 4)):
        q = jnp.asarray(q / np.linalg.norm(q), jnp.float32)
        e = _euler_xyz(q)
        got = h.palm_direction(jnp.concatenate([jnp.sin(e), jnp.cos(e)]))
        np.testing.assert_allclose(got, quat_rotate(q, jnp.array([0.0, 1.0, 0.0]))[:2], atol=1e-5)


def test_exploring_turns_the_palm_to_face_the_object():
    """Closed loop on a kinematic wrist: the hand yaws as commanded until its palm faces the object."""
    import dataclasses

    from tactful_jax.geometry.transforms import axis_angle_to_quat, quat_mul, quat_rotate
    from tactful_jax.sim.scene import TOOL_DOWN_QUAT

    cfg = dataclasses.replace(CFG, aim_palm=True, max_rotation_rad=0.05)
    contact = np.array([0.6, 0.0, 0.05])
    s = h.init_state(cfg)
    _, s = h.act(cfg, s, _obs(contact, touch=0.5))  # the object is at the contact
    yaw, ee = 2.5, contact + np.array([0.0, -0.05, 0.0])  # 5 cm to the -y side of it, palm facing away
    for _ in range(80):
        q = quat_mul(axis_angle_to_quat(jnp.array([0.0, 0.0, yaw])), jnp.asarray(TOOL_DOWN_QUAT, jnp.float32))
        a, s = h.act(cfg, s, _orientation_obs(ee, q))
        yaw += float(a[5]) * cfg.max_rotation_rad
        s = s.replace(timer=jnp.int32(1))  # stay in the first (even, no wrist motion) probe
    palm = np.asarray(quat_rotate(q, jnp.array([0.0, 1.0, 0.0]))[:2])
    np.testing.assert_allclose(palm / np.linalg.norm(palm), [0.0, 1.0], atol=0.05)  # facing +y: the object


def test_below_the_walls_top_the_wrist_turns_at_most_low_turn_speed():
    """`low_turn_speed`: inside the bin the aiming turn is clipped to that fraction of the largest
    turn (read from the state), above the walls' top it is not, and a turn already below it passes."""
    import dataclasses

    import jax

    from tactful_jax.geometry.transforms import axis_angle_to_quat, quat_mul, quat_rotate
    from tactful_jax.sim.scene import TOOL_DOWN_QUAT

    full = dataclasses.replace(CFG, aim_palm=True, max_rotation_rad=0.05)
    capped = dataclasses.replace(full, low_turn_speed=0.3)
    act = jax.jit(lambda c, s, o: h.act(c, s, o), static_argnums=0)
    contact = np.array([0.6, 0.0, 0.05])

    def turn(c, yaw, dz=0.0, state=None):
        _, s = act(c, h.init_state(c) if state is None else state, _obs(contact, touch=0.5))  # explore here
        q = quat_mul(axis_angle_to_quat(jnp.array([0.0, 0.0, yaw])), jnp.asarray(TOOL_DOWN_QUAT, jnp.float32))
        a, _ = act(c, s.replace(timer=jnp.int32(1)), _orientation_obs(contact + [0.0, -0.05, dz], q))
        return float(a[5])

    away = turn(full, 2.5)
    assert abs(away) == 1.0  # palm facing away: the largest turn
    assert turn(capped, 2.5) == pytest.approx(0.3 * np.sign(away))
    assert turn(full, 2.5, state=h.init_state(full).replace(low_turn_speed=jnp.float32(0.3))) == pytest.approx(
        0.3 * np.sign(away))  # fmt: skip
    assert turn(capped, 2.5, dz=0.2) == away  # above the walls' top: uncapped
    p0 = np.asarray(quat_rotate(jnp.asarray(TOOL_DOWN_QUAT, jnp.float32), jnp.array([0.0, 1.0, 0.0])))
    facing = np.pi / 2 - np.arctan2(p0[1], p0[0]) + 0.005  # the palm 5 mrad off facing the object (+y)
    near = turn(full, facing)  # a small turn
    assert 0 < abs(near) < 0.3 and turn(capped, facing) == near


def test_one_way_rows_sweep_towards_plus_x_and_return_above_the_walls():
    import dataclasses

    cfg = dataclasses.replace(CFG, bin_lower_m=(0.45, -0.2), bin_upper_m=(0.95, 0.2), one_way_rows=True)
    wp = h.raster(cfg)
    legs = np.diff(np.concatenate([wp, wp[:1]]), axis=0)  # closing the loop back to the first row
    low = wp[:, 2] < cfg.wall_height_m
    for i, d in enumerate(legs):
        both_low = low[i] and low[(i + 1) % len(wp)]
        if both_low:
            assert d[0] > 0.1 and abs(d[1]) < 1e-6  # a sweep leg: along +x only
        elif abs(d[0]) > 1e-6:
            assert d[0] < 0 and not low[i] and not low[(i + 1) % len(wp)]  # back to the row start, high
    assert np.sum(low) == 2 * len(np.unique(np.round(wp[:, 1], 6)))


def test_sweeping_one_way_turns_the_palm_to_plus_x():
    import dataclasses

    from tactful_jax.geometry.transforms import axis_angle_to_quat, quat_mul, quat_rotate
    from tactful_jax.sim.scene import TOOL_DOWN_QUAT

    cfg = dataclasses.replace(CFG, bin_lower_m=(0.45, -0.2), bin_upper_m=(0.95, 0.2), one_way_rows=True,
                              aim_palm=True, max_rotation_rad=0.05)  # fmt: skip
    s, yaw, ee = h.init_state(cfg), -2.0, np.array([0.6, 0.0, 0.2])
    for _ in range(90):
        q = quat_mul(axis_angle_to_quat(jnp.array([0.0, 0.0, yaw])), jnp.asarray(TOOL_DOWN_QUAT, jnp.float32))
        a, s = h.act(cfg, s, _orientation_obs(ee, q))
        assert int(s.phase) == h.SWEEP
        yaw += float(a[5]) * cfg.max_rotation_rad
    palm = np.asarray(quat_rotate(q, jnp.array([0.0, 1.0, 0.0]))[:2])
    np.testing.assert_allclose(palm / np.linalg.norm(palm), [1.0, 0.0], atol=0.05)


def test_euler_matrix_is_the_flange_rotation():
    from tactful_jax.envs.bin_search import _euler_xyz
    from tactful_jax.geometry.transforms import quat_to_mat

    for q in np.random.default_rng(4).normal(size=(20, 4)):
        q = jnp.asarray(q / np.linalg.norm(q), jnp.float32)
        e = _euler_xyz(q)
        np.testing.assert_allclose(h.euler_matrix(jnp.concatenate([jnp.sin(e), jnp.cos(e)])), quat_to_mat(q), atol=1e-5)


def test_a_contact_is_located_at_the_active_taxels():
    """With the hand's kinematics, the explored contact is the reading-weighted mean of the active
    taxels' positions (forward kinematics at the true palm pose, which tests/sim checks against
    MuJoCo C), recovered from p_t and h_t only, not the end-effector centre."""
    import dataclasses

    import mujoco

    from tactful_jax import sim
    from tactful_jax.envs.bin_search import _euler_xyz
    from tactful_jax.sim import hand as hand_lib
    from tactful_jax.sim.kinematics import make_hand_kinematics, taxel_positions

    scene = sim.make_scene(sim.SceneConfig())
    m = scene.mj_model
    cfg = dataclasses.replace(CFG, kinematics=make_hand_kinematics(m))
    rng = np.random.default_rng(5)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    palm = np.array([0.7, 0.0, 0.3])
    act = np.array([rng.uniform(*r) for r in hand_lib.ACTUATOR_RANGES])
    world, _ = taxel_positions(cfg.kinematics, jnp.asarray(palm, jnp.float32), jnp.asarray(q, jnp.float32),
                               jnp.asarray(act, jnp.float32))  # fmt: skip
    d = mujoco.MjData(m)  # the end-effector site where MuJoCo puts it for that palm pose
    a = scene.hand_qpos_adr
    d.qpos[a : a + 3], d.qpos[a + 3 : a + 7] = palm, q
    mujoco.mj_kinematics(m, d)
    ee = d.site_xpos[scene.ee_site_id]
    obs = np.array(_obs(ee))
    o = obs[OBS_SIZE : 2 * OBS_SIZE]
    e = np.asarray(_euler_xyz(jnp.asarray(q, jnp.float32)))
    o[3:9] = np.concatenate([np.sin(e), np.cos(e)])
    r = np.array(hand_lib.ACTUATOR_RANGES)
    o[15:21] = (act - r[:, 0]) / (r[:, 1] - r[:, 0])
    o[cfg.taxel_offset : cfg.taxel_offset + cfg.num_taxels] = 0
    touched = {40: 0.6, 700: 0.2, 1000: 0.01}  # the last below contact_threshold: ignored
    for t, v in touched.items():
        o[cfg.taxel_offset + t] = v
    obs[OBS_SIZE : 2 * OBS_SIZE] = o
    _, s = h.act(cfg, h.init_state(cfg), jnp.asarray(obs))
    assert int(s.phase) == h.EXPLORE
    want = (0.6 * np.asarray(world[40]) + 0.2 * np.asarray(world[700])) / 0.8
    np.testing.assert_allclose(s.contact, want, atol=2e-4)
    np.testing.assert_allclose(s.centre, want[:2], atol=2e-4)
    assert np.linalg.norm(want - ee) > 0.03  # the EE centre would be far off


def test_revisit_forgets_explored_places_when_the_raster_ends():
    import dataclasses

    for revisit in (False, True):
        cfg = dataclasses.replace(CFG, revisit=revisit)
        n = len(h.raster(cfg))
        s = h.init_state(cfg).replace(explored_mask=jnp.array([True, False, False, False]))
        s = s.replace(waypoint=jnp.int32(n - 2))
        _, s = h.act(cfg, s, _obs(h.raster(cfg)[n - 2]))  # reach the second-to-last: no wrap yet
        assert int(s.waypoint) == n - 1 and bool(s.explored_mask[0])
        _, s = h.act(cfg, s, _obs(h.raster(cfg)[n - 1]))  # the last: the raster starts again
        assert int(s.waypoint) == 0 and bool(s.explored_mask[0]) == (not revisit)


def test_make_heuristic_explores_every_object_when_scored_per_object():
    import dataclasses
    from types import SimpleNamespace

    from tactful_jax import sim
    from tactful_jax.cli.config import load_config

    cfg = load_config("smoke")
    scene = SimpleNamespace(mj_model=sim.make_scene(cfg.scene).mj_model)
    lo, hi = np.zeros(3), np.ones(3)
    whole = h.make_heuristic(SimpleNamespace(config=cfg, scene=scene, workspace_lower=lo, workspace_upper=hi))
    per = h.make_heuristic(SimpleNamespace(config=dataclasses.replace(cfg, per_object=True), scene=scene,
                                           workspace_lower=lo, workspace_upper=hi))  # fmt: skip
    assert (whole.max_objects, whole.revisit) == (1, False)
    assert (per.max_objects, per.revisit) == (0, True)
    assert per.explore_steps == whole.explore_steps == h.HeuristicTuning().explore_steps == 240
    # null (run folders of earlier commits): the default they had, 480 steps per object, 240 whole
    legacy = h.HeuristicTuning(explore_steps=None)
    envs = [SimpleNamespace(config=c, scene=scene, workspace_lower=lo, workspace_upper=hi)
            for c in (cfg, dataclasses.replace(cfg, per_object=True))]  # fmt: skip
    assert [h.make_heuristic(e, legacy).explore_steps for e in envs] == [240, 480]
    # an experiment's tuning reaches the heuristic: `--set '{"heuristic": {...}}'`; unknown knobs are refused
    from tactful_jax.agents.experiment import ExperimentConfig

    exp = load_config("experiment_smoke", {"heuristic": {"stall_steps": 160}}, cls=ExperimentConfig)
    tuned = h.make_heuristic(SimpleNamespace(config=dataclasses.replace(cfg, per_object=True), scene=scene,
                                             workspace_lower=lo, workspace_upper=hi), exp.heuristic)  # fmt: skip
    assert (tuned.stall_steps, tuned.explore_steps, per.stall_steps) == (160, per.explore_steps, 0)
    assert (h.label(h.HeuristicTuning()), h.label(exp.heuristic)) == ("heuristic", "heuristic_stall_steps_160")
    exp = load_config("experiment_smoke", {"heuristic": {"explore_steps": 200}}, cls=ExperimentConfig)
    assert h.make_heuristic(SimpleNamespace(config=cfg, scene=scene, workspace_lower=lo, workspace_upper=hi),
                            exp.heuristic).explore_steps == 200  # fmt: skip
    # a lower sweep (the held-out torus stands 2.4 cm tall): every sweep waypoint below the walls' top moves down
    exp = load_config("experiment_smoke", {"heuristic": {"sweep_height_m": 0.02}}, cls=ExperimentConfig)
    low = h.make_heuristic(SimpleNamespace(config=cfg, scene=scene, workspace_lower=lo, workspace_upper=hi),
                           exp.heuristic)  # fmt: skip
    z_low, z_def = h.raster(low)[:, 2], h.raster(whole)[:, 2]
    swept = z_def < whole.wall_height_m + whole.tip_offset_m
    assert swept.any() and (~swept).any()
    np.testing.assert_allclose(z_def[swept] - z_low[swept], h.HeuristicTuning().sweep_height_m - 0.02, atol=1e-6)
    np.testing.assert_array_equal(z_low[~swept], z_def[~swept])
    assert h.label(exp.heuristic) == "heuristic_sweep_height_m_0.02"
    with pytest.raises(ValueError, match="sweep_height_m 0.2 must lie between the floor"):
        h.make_heuristic(SimpleNamespace(config=cfg, scene=scene, workspace_lower=lo, workspace_upper=hi),
                         h.HeuristicTuning(sweep_height_m=0.2))  # fmt: skip
    with pytest.raises(ValueError, match="unknown config key heuristic.'stall'"):
        load_config("experiment_smoke", {"heuristic": {"stall": 1}}, cls=ExperimentConfig)
    for bad, why in (({"stall_steps": -5}, "heuristic.stall_steps must be a whole number of steps >= 0"),
                     ({"sweep_stall_steps": 2.5}, "heuristic.sweep_stall_steps must be a whole number"),
                     ({"sweep_stall_steps": -1}, "heuristic.sweep_stall_steps must be a whole number"),
                     ({"wall_touch_m": -0.01}, "heuristic.wall_touch_m must be a distance >= 0"),
                     ({"wall_touch_m": True}, "heuristic.wall_touch_m must be a distance >= 0"),
                     ({"explore_steps": 0}, "heuristic.explore_steps must be >= 1"),
                     ({"probes": 0}, "heuristic.probes must be a whole number"),
                     ({"probes": 2.5}, "heuristic.probes must be a whole number"),
                     ({"sweep_height_m": 0}, "heuristic.sweep_height_m must be a height > 0"),
                     ({"sweep_height_m": None}, "heuristic.sweep_height_m must be a height > 0")):  # fmt: skip
        with pytest.raises(ValueError, match=why):
            load_config("experiment_smoke", {"heuristic": bad}, cls=ExperimentConfig)


def _cloud_obs(ee, c_new, c_old, touch=0.0):
    """`_obs` with both history slots valid and the clouds' embeddings c_t set (the older slot's
    to `c_old`, the newest's to `c_new`)."""
    obs = np.array(_obs(ee, touch))
    start = CFG.taxel_offset + CFG.num_taxels
    obs[start:OBS_SIZE] = c_old
    obs[OBS_SIZE + start : 2 * OBS_SIZE] = c_new
    obs[-2:] = [1, 1]
    return jnp.asarray(obs)


def test_cloud_grew_compares_the_two_newest_embeddings():
    c = np.linspace(-1, 1, OBS_SIZE - CFG.taxel_offset - CFG.num_taxels)
    assert not bool(h.cloud_grew(CFG, _cloud_obs((0.6, 0, 0.1), c, c)))
    c2 = c.copy()
    c2[-1] += 1e-3  # the last of c_t's values: the slice reaches the observation's end
    assert bool(h.cloud_grew(CFG, _cloud_obs((0.6, 0, 0.1), c2, c)))
    older_invalid = np.array(_cloud_obs((0.6, 0, 0.1), c, c))
    older_invalid[-2] = 0
    assert bool(h.cloud_grew(CFG, jnp.asarray(older_invalid)))  # nothing to compare with: counted as growth
    # taxels and pose changing do not count: only the cloud's embedding does
    assert not bool(h.cloud_grew(CFG, _cloud_obs((0.7, 0.1, 0.2), c, c, touch=0.5)))


def _steps_to_end_exploration(cfg, grows=()):
    """act calls after the one that starts an exploration until it ends, with the cloud growing at
    the steps in `grows`."""
    import jax

    act = jax.jit(lambda s, o: h.act(cfg, s, o))
    contact, c = np.array([0.6, 0.0, 0.05]), np.zeros(OBS_SIZE - CFG.taxel_offset - CFG.num_taxels)
    _, s = act(h.init_state(cfg), _cloud_obs(contact, c + 1, c, touch=0.5))
    assert int(s.phase) == h.EXPLORE
    for n in range(1, 2 * cfg.explore_steps):
        grown = n in grows
        _, s = act(s, _cloud_obs(contact, c + n if grown else c, c))
        c = c + n if grown else c
        if int(s.phase) == h.SWEEP:
            assert bool(s.explored_mask[0])
            return n
    raise AssertionError("the exploration never ended")


def test_a_stalled_exploration_ends_early():
    """With `stall_steps`, an exploration whose cloud stops growing ends `stall_steps` steps after
    the last growth, not after `explore_steps`; one whose cloud keeps growing (at shorter
    intervals) runs its course, as every exploration does without it."""
    import dataclasses

    cfg = dataclasses.replace(CFG, explore_steps=120, stall_steps=30)
    # the start's step counts 1 of explore_steps; the stall counts from the start
    assert _steps_to_end_exploration(cfg) == 30
    assert _steps_to_end_exploration(cfg, grows=range(25, 240, 25)) == 119
    assert _steps_to_end_exploration(cfg, grows=(25, 50, 75)) == 105  # the last growth at 75, then 30 stalled
    assert _steps_to_end_exploration(cfg, grows=(25, 50, 75, 100)) == 119  # 100 + 30 is past explore_steps
    assert _steps_to_end_exploration(dataclasses.replace(cfg, stall_steps=0)) == 119
    for bad, why in (({"stall_steps": -1}, "stall_steps must be >= 0"), ({"history": 1}, "history of at least 2"),
                     ({"explore_steps": 0}, "explore_steps must be >= 1"),
                     ({"probes": 0}, "probes must be >= 1")):  # fmt: skip
        with pytest.raises(ValueError, match=why):
            dataclasses.replace(cfg, **bad)


def test_backs_off_when_one_links_taxels_sum_past_link_backoff():
    """A link's contact force is spread over its touching taxels: 20 taxels of one finger link at
    0.1 of full scale each (none near `backoff_threshold`) press as hard as one at 2.0, so the
    heuristic retreats; the same readings spread one per link do not make it retreat."""
    import dataclasses

    from tactful_jax import sim
    from tactful_jax.sim.kinematics import make_hand_kinematics

    kin = make_hand_kinematics(sim.make_scene(sim.SceneConfig()).mj_model)
    cfg = dataclasses.replace(CFG, bin_lower_m=(0.45, -0.2), bin_upper_m=(0.95, 0.2), backoff_threshold=0.3,
                              link_backoff=1.5, kinematics=kin)  # fmt: skip
    links = np.asarray(kin.taxel_link)
    busiest = np.bincount(links).argmax()
    one_link = np.flatnonzero(links == busiest)[:20]
    spread = np.array([np.flatnonzero(links == b)[0] for b in np.unique(links)])
    assert len(one_link) == 20 and len(spread) >= 10

    def action(taxel_ids, value):
        obs = np.array(_obs(h.raster(cfg)[0] + np.array([0.3, 0.0, 0.0])))
        obs[OBS_SIZE + cfg.taxel_offset + taxel_ids] = value
        a, _ = h.act(cfg, h.init_state(cfg), jnp.asarray(obs))
        return np.asarray(a[:3])

    np.testing.assert_allclose(action(one_link, 0.1), [0.0, 0.0, 1.0])  # sum 2.0 on one link: straight up
    assert abs(action(spread[:20], 0.1)[0]) > 0.1  # at most 0.1 per link: explores
    assert not np.allclose(action(one_link[:14], 0.1), [0.0, 0.0, 1.0])  # 1.4 < 1.5 on one link: explores
    with pytest.raises(ValueError, match="kinematics"):  # a bad config is refused when made
        dataclasses.replace(cfg, kinematics=None)


@pytest.fixture(scope="module")
def hand_kinematics():
    from tactful_jax import sim
    from tactful_jax.sim.kinematics import make_hand_kinematics

    return make_hand_kinematics(sim.make_scene(sim.SceneConfig()).mj_model)


def test_link_actuators_are_the_angles_that_move_each_link(hand_kinematics):
    """Against forward kinematics: a link's taxels move when, and only when, an angle it lists
    changes (the index's links by the index alone, the palm by none)."""
    from tactful_jax.sim import hand as hand_lib
    from tactful_jax.sim.kinematics import link_actuators, taxel_positions

    kin = hand_kinematics
    moves = link_actuators(kin)
    base = jnp.asarray([0.5 * (lo + hi) for lo, hi in hand_lib.ACTUATOR_RANGES], jnp.float32)
    pos0, _ = taxel_positions(kin, jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0]), base)
    for a in range(len(hand_lib.ACTUATOR_RANGES)):
        pos, _ = taxel_positions(kin, jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0]), base.at[a].add(0.05))
        moved = np.linalg.norm(np.asarray(pos - pos0), axis=-1) > 1e-5
        for b in range(len(kin.parent)):
            on_b = np.asarray(kin.taxel_link) == b
            if on_b.any():
                assert moved[on_b].any() == moves[b, a], (hand_lib.HAND_BODIES[b], a)
    bodies = list(hand_lib.HAND_BODIES)
    assert not moves[bodies.index("palm")].any()
    np.testing.assert_array_equal(moves[bodies.index("index_dist")], [0, 0, 1, 0, 0, 0])


def test_guarded_grasp_holds_each_finger_once_it_touches(hand_kinematics):
    """Closing a grasp, an angle whose links read contact holds (action 0); the others close on;
    opening is never held; without `guarded_grasp` every finger closes."""
    import dataclasses

    from tactful_jax.sim import hand as hand_lib

    kin = hand_kinematics
    cfg = dataclasses.replace(CFG, kinematics=kin, guarded_grasp=True, explore_steps=120)
    per_probe = cfg.explore_steps // cfg.probes
    links = np.asarray(kin.taxel_link)
    bodies = list(hand_lib.HAND_BODIES)

    def hand_action(link_names, frac, config=cfg):
        obs = np.array(_obs(np.array([0.6, 0.0, 0.05])))
        for name in link_names:
            obs[OBS_SIZE + cfg.taxel_offset + np.flatnonzero(links == bodies.index(name))[:3]] = 0.5
        s = h.init_state(config).replace(phase=jnp.int32(h.EXPLORE), timer=jnp.int32(int(frac * per_probe)),
                                         centre=jnp.array([0.6, 0.0]), contact=jnp.array([0.6, 0.0, 0.05]))  # fmt: skip
        a, _ = h.act(config, s, jnp.asarray(obs))
        return np.asarray(a[6:])

    np.testing.assert_allclose(hand_action([], 0.6), np.ones(6))  # probe 0 closing: a full grasp
    np.testing.assert_allclose(hand_action(["index_dist"], 0.6), [1, 1, 0, 1, 1, 1])
    np.testing.assert_allclose(hand_action(["thumb_dist", "ring_prox"], 0.6), [0, 0, 1, 1, 0, 1])
    np.testing.assert_allclose(hand_action(["palm"], 0.6), np.ones(6))  # the palm moves with no finger
    np.testing.assert_allclose(hand_action(["index_dist"], 0.9), -np.ones(6))  # opening again
    blind = dataclasses.replace(cfg, guarded_grasp=False)
    np.testing.assert_allclose(hand_action(["index_dist"], 0.6, blind), np.ones(6))
    with pytest.raises(ValueError, match="guarded_grasp needs kinematics"):
        dataclasses.replace(cfg, kinematics=None)


def test_a_sweep_state_makes_one_config_act_as_each_tuning_and_refuses_other_differences():
    """`heuristic.sweep`: the first config acting on the i-th state equals configs[i] acting on its
    own, step by step, through an exploration with contact (the probe timing of explore_steps and
    probes, the stall ending of stall_steps, low_speed, open_speed); a config differing elsewhere is
    refused."""
    import dataclasses

    import jax

    base = dataclasses.replace(CFG, low_speed=0.25, open_speed=1.0)
    tuned = [
        base,
        dataclasses.replace(base, explore_steps=100, stall_steps=7, low_speed=0.6, open_speed=0.3, sweep_stall_steps=3),
        dataclasses.replace(base, explore_steps=60, probes=3),
    ]  # 20 steps a probe as the first, 3 a ring
    cfg, states = h.sweep(tuned)
    assert cfg is base and states.explore_steps.tolist() == [120, 100, 60] and states.stall_steps.tolist() == [0, 7, 0]
    assert states.probes.tolist() == [6, 6, 3]
    swept = jax.jit(lambda s, o: h.act(cfg, s, o))
    own = [jax.jit(lambda s, o, c=c: h.act(c, s, o)) for c in tuned]
    rng = np.random.default_rng(0)
    for i, c in enumerate(tuned):
        s_sweep = jax.tree.map(lambda x, i=i: x[i], states)
        s_own = h.init_state(c)
        ee, ended = np.array([0.6, 0.0, 0.05]), None
        for t in range(130):
            touch = 0.5 if t < 20 or t % 9 == 0 else 0.0  # touching at first, then now and then
            obs = np.array(_obs(ee + rng.normal(0, 0.003, 3), touch=touch))
            # c_t (the newest observation's, and the one before's): the cloud grows every 5th step up to
            # step 40, then no more
            c = CFG.taxel_offset + CFG.num_taxels
            obs[c], obs[OBS_SIZE + c], obs[-2:] = min(t - 1, 40) // 5, min(t, 40) // 5, [t > 0, 1]
            a, s_sweep = swept(s_sweep, jnp.asarray(obs))
            b, s_own = own[i](s_own, jnp.asarray(obs))
            np.testing.assert_array_equal(a, b, err_msg=f"tuning {i}, step {t}")
            if ended is None and int(s_own.phase) == h.SWEEP:
                ended = t
        for name in ("phase", "timer", "stall", "objects", "explored_mask", "waypoint", "still"):
            np.testing.assert_array_equal(getattr(s_sweep, name), getattr(s_own, name), err_msg=name)
        # the exploration ended after explore_steps (120, 60), or 7 steps after the cloud last grew (at step 40)
        assert ended == [119, 47, 59][i], ended
    with pytest.raises(ValueError, match=r"differs from the first in \['probe_radius_m'\]"):
        h.sweep([base, dataclasses.replace(base, probe_radius_m=0.04)])


def test_backs_off_when_the_hand_is_pushed_off_its_commanded_pose():
    """MuJoCo C places the hand where the arm's joints put the flange (as the env's reset does):
    the heuristic reads no deflection there from p_t and j_t, and the hand's free joint shifted by
    (3, 0, 4) mm reads 5 mm; past deflect_backoff_m it retreats straight up, below it (or off) not.
    deflect_explore and deflect_skip act on that reading, read from the state in a sweep."""
    import dataclasses

    import jax
    import mujoco

    from tactful_jax import sim
    from tactful_jax.sim import ur10e

    scene = sim.make_scene(sim.SceneConfig())
    m = scene.mj_model
    d = mujoco.MjData(m)
    q = ur10e.HOME_Q_RAD + np.array([0.1, 0.2, -0.3, 0.1, 0.05, 0.4])  # some pose, not the seed
    pos, quat = (np.asarray(x, np.float64) for x in ur10e.flange_pose(jnp.asarray(q, jnp.float32)))

    def observed(shift):
        a = scene.hand_qpos_adr
        d.qpos[a : a + 3], d.qpos[a + 3 : a + 7] = pos + shift, quat
        mujoco.mj_forward(m, d)
        ee = d.site_xpos[scene.ee_site_id].copy()
        obs = np.array(_obs(ee))
        obs[OBS_SIZE + 9 : OBS_SIZE + 15] = q / (2 * np.pi)
        return ee, jnp.asarray(obs)

    ee, obs0 = observed(np.zeros(3))
    _, obs5 = observed(np.array([0.003, 0.0, 0.004]))
    np.testing.assert_allclose(float(h.weld_deflection(CFG, obs0)), 0.0, atol=2e-5)
    np.testing.assert_allclose(float(h.weld_deflection(CFG, obs5)), 0.005, atol=2e-5)
    # a bin around that pose, its walls above it: the hand sweeps low there
    cfg = dataclasses.replace(CFG, bin_lower_m=tuple(ee[:2] - 0.3), bin_upper_m=tuple(ee[:2] + 0.3),
                              wall_height_m=float(ee[2]) + 0.1, sweep_height_m=float(ee[2]) - 0.05)  # fmt: skip

    def move(obs, backoff):
        c = dataclasses.replace(cfg, deflect_backoff_m=backoff)
        return np.asarray(h.act(c, h.init_state(c), obs)[0][:3])

    np.testing.assert_allclose(move(obs5, 0.004), [0.0, 0.0, 1.0])  # pushed 5 mm off, past 4: straight up
    assert not np.allclose(move(obs5, 0.006), [0.0, 0.0, 1.0])  # within 6 mm: on to the waypoint
    assert not np.allclose(move(obs5, 0.0), [0.0, 0.0, 1.0])  # off
    assert not np.allclose(move(obs0, 0.004), [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="deflect_backoff_m"):
        h.HeuristicTuning(deflect_backoff_m=-0.001)
    with pytest.raises(ValueError, match="deflect_backoff_m"):
        dataclasses.replace(cfg, deflect_backoff_m=-0.001)

    # deflect_explore: sweeping, pushed with no taxel reading starts an exploration centred where the hand is
    def explore(obs, backoff, on, state=None):
        c = dataclasses.replace(cfg, deflect_backoff_m=backoff, deflect_explore=on)
        return h.act(c, state if state is not None else h.init_state(c), obs)[1]

    s = explore(obs5, 0.004, True)
    assert int(s.phase) == h.EXPLORE and int(s.objects) == 1
    np.testing.assert_allclose(np.asarray(s.centre), ee[:2] + [0.003, 0.0], atol=2e-5)  # the observed EE
    assert int(explore(obs5, 0.004, False).phase) == h.SWEEP  # off: only backs off
    assert int(explore(obs5, 0.006, True).phase) == h.SWEEP  # within 6 mm: not met
    assert int(explore(obs0, 0.004, True).phase) == h.SWEEP
    c = dataclasses.replace(cfg, deflect_backoff_m=0.004, deflect_explore=True)
    seen = h.init_state(c).replace(explored=jnp.asarray([[*ee[:2], 0.0]] * c.max_explored, jnp.float32),
                                   explored_mask=jnp.ones(c.max_explored, bool))  # fmt: skip
    assert int(explore(obs5, 0.004, True, seen).phase) == h.SWEEP  # an explored place is not explored again

    # deflect_skip: exploring, pushed ends the probe (the timer jumps to the next probe's start), but not
    # within DEFLECT_SKIP_STEPS of a probe's start
    per_probe = cfg.explore_steps // cfg.probes

    def timer_after(obs, into, on):
        c = dataclasses.replace(cfg, deflect_backoff_m=0.004, deflect_skip=on)
        s = h.init_state(c).replace(phase=jnp.int32(h.EXPLORE), timer=jnp.int32(2 * per_probe + into),
                                    centre=jnp.asarray(ee[:2], jnp.float32))  # fmt: skip
        return int(h.act(c, s, obs)[1].timer)

    assert timer_after(obs5, 15, True) == 3 * per_probe
    assert timer_after(obs5, 15, False) == 2 * per_probe + 16
    assert timer_after(obs0, 15, True) == 2 * per_probe + 16
    assert timer_after(obs5, h.DEFLECT_SKIP_STEPS - 1, True) == 2 * per_probe + h.DEFLECT_SKIP_STEPS
    assert timer_after(obs5, h.DEFLECT_SKIP_STEPS, True) == 3 * per_probe
    # in a sweep both knobs come from the state: the first config (all off) acts as the tuned one
    both = dataclasses.replace(cfg, deflect_backoff_m=0.004, deflect_explore=True, deflect_skip=True)
    first, states = h.sweep([dataclasses.replace(cfg, deflect_backoff_m=0.0), both])
    tuned = jax.tree.map(lambda x: x[1], states)
    assert int(h.act(first, tuned, obs5)[1].phase) == h.EXPLORE
    exploring = tuned.replace(phase=jnp.int32(h.EXPLORE), timer=jnp.int32(2 * per_probe + 15),
                              centre=jnp.asarray(ee[:2], jnp.float32))  # fmt: skip
    assert int(h.act(first, exploring, obs5)[1].timer) == 3 * per_probe
    for name in ("deflect_explore", "deflect_skip"):
        with pytest.raises(ValueError, match=f"{name} reads the deflection"):
            h.HeuristicTuning(**{name: True})
        with pytest.raises(ValueError, match=f"{name} reads the deflection"):
            dataclasses.replace(cfg, **{name: True})
        with pytest.raises(ValueError, match=f"heuristic.{name} must be true or false"):
            h.HeuristicTuning(deflect_backoff_m=0.001, **{name: 1})


def test_a_sweeping_hand_held_in_one_place_gives_up_its_waypoint():
    """`sweep_stall_steps`: a static object under the first waypoint holds the hand 3 cm above it
    (descending onto it, backing off, the 5-step cycle traced on the CPU); after that many steps
    within `SWEEP_STILL_M` the sweep heads for the next waypoint, and not before, not when off, and
    never while the hand moves as commanded."""
    import dataclasses

    import jax

    cfg = dataclasses.replace(CFG, low_speed=0.25, sweep_stall_steps=12)
    wp = h.raster(cfg)
    act = jax.jit(lambda c, s, o: h.act(c, s, o), static_argnums=0)
    cycle = [0.03, 0.0275, 0.025, 0.0225, 0.02]  # metres above the waypoint, over and over

    def held(c, steps):
        s, waypoints = h.init_state(c), []
        for t in range(steps):
            _, s = act(c, s, _obs(wp[0] + np.array([0.002, -0.001, cycle[t % 5]])))
            waypoints.append(int(s.waypoint))
        return s, waypoints

    s, waypoints = held(cfg, 30)
    # step 0 anchors the place, steps 1..12 count it: the 13th call (index 12) moves on; held on (this
    # hand does not move), the count starts again there
    assert waypoints == [0] * 12 + [1] * 12 + [2] * 6, waypoints
    assert int(s.still) == 5
    _, off = held(dataclasses.replace(cfg, sweep_stall_steps=0), 60)
    assert off == [0] * 60
    # moving as commanded along the raster (a kinematic hand): the same actions, knob on or off
    start = wp[0] + np.array([0.0, 0.0, 0.2])
    _, path_on, a_on = _follow(cfg, h.init_state(cfg), start, 400)
    _, path_off, a_off = _follow(dataclasses.replace(cfg, sweep_stall_steps=0), h.init_state(cfg), start, 400)
    np.testing.assert_array_equal(a_on, a_off)
    assert np.linalg.norm(path_on[-1] - start) > 0.1
    # a hand creeping 2.5 mm a step is not held: 30 steps from the waypoint's row start, still heading for it
    s = h.init_state(cfg)
    for t in range(30):
        _, s = act(cfg, s, _obs(wp[0] + np.array([0.3 - 0.0025 * t, 0.0, 0.0])))
    assert int(s.waypoint) == 0 and int(s.still) < 8


def test_taxels_on_a_bin_wall_start_no_exploration_and_move_no_centre(hand_kinematics):
    """`wall_touch_m`: a taxel within it of a wall's inner plane (below the walls' top) reads the wall:
    alone it starts no exploration (it does with the knob off, or above the walls' top), beside an
    object's taxel the contact is that taxel's position alone, and exploring it leaves the centre be;
    pressing the wall still backs the hand off."""
    import dataclasses

    import jax

    ee = np.array([0.7, 0.0, 0.1])
    base = dataclasses.replace(CFG, kinematics=hand_kinematics, backoff_threshold=0.8, touch_speed=0.2)
    obs0 = np.array(_obs(ee))
    o = obs0[OBS_SIZE : 2 * OBS_SIZE]
    o[3:9] = [0, 0, 1, 1, 1, 0]  # sin, cos of the Euler angles: turned 90 degrees about z, fingers along +y
    pos = np.asarray(h._taxel_world(base, jnp.asarray(o), jnp.asarray(ee, jnp.float32), jnp.asarray(o[15:21])))
    low = pos[:, 2] < base.wall_height_m
    i = int(np.flatnonzero(low)[np.argmax(pos[low, 1])])  # the taxel nearest the +y wall
    j = int(np.flatnonzero(low & (pos[:, 1] < pos[i, 1] - 0.03))[0])  # one 3 cm or more inside it
    wall_y = pos[i, 1] + 0.008
    cfg = dataclasses.replace(base, bin_lower_m=(0.2, -0.4), bin_upper_m=(1.2, float(wall_y)), wall_touch_m=0.01)
    off = dataclasses.replace(cfg, wall_touch_m=0.0)
    act = jax.jit(lambda c, s, x: h.act(c, s, x), static_argnums=0)

    def obs(readings, dz=0.0):
        x = obs0.copy()
        x[OBS_SIZE : 2 * OBS_SIZE] = o
        x[OBS_SIZE : OBS_SIZE + 3] = 2 * (ee + [0, 0, dz] - np.array(LO)) / (np.array(HI) - np.array(LO)) - 1
        t = OBS_SIZE + cfg.taxel_offset
        x[t : t + cfg.num_taxels] = 0
        for k, v in readings.items():
            x[t + k] = v
        return jnp.asarray(x)

    a, s = act(cfg, h.init_state(cfg), obs({i: 0.5}))
    assert int(s.phase) == h.SWEEP and int(s.objects) == 0
    free, _ = act(cfg, h.init_state(cfg), obs({}))  # nothing read: the sweep's full step
    assert np.max(np.abs(a[:3])) <= 0.2 + 1e-6 < np.max(np.abs(free[:3]))  # the wall still slows the hand
    _, s = act(off, h.init_state(off), obs({i: 0.5}))
    assert int(s.phase) == h.EXPLORE
    np.testing.assert_allclose(s.contact, pos[i], atol=1e-5)
    _, s = act(off, h.init_state(off).replace(wall_touch_m=jnp.float32(0.01)), obs({i: 0.5}))
    assert int(s.phase) == h.SWEEP  # the state's knob, not the config's (a sweep's tunings differ in it)
    _, s = act(cfg, h.init_state(cfg), obs({i: 0.5}, dz=0.25))  # above the walls' top: not the wall
    assert int(s.phase) == h.EXPLORE
    np.testing.assert_allclose(s.contact, pos[i] + [0, 0, 0.25], atol=1e-5)
    _, s = act(off, h.init_state(off), obs({i: 0.5, j: 0.25}))
    np.testing.assert_allclose(s.contact, (0.5 * pos[i] + 0.25 * pos[j]) / 0.75, atol=1e-5)
    _, s = act(cfg, h.init_state(cfg), obs({i: 0.5, j: 0.25}))
    assert int(s.phase) == h.EXPLORE
    np.testing.assert_allclose(s.contact, pos[j], atol=1e-5)
    a, s2 = act(cfg, s, obs({i: 0.9}))  # exploring, the wall pressed past backoff_threshold
    np.testing.assert_allclose(s2.centre, s.centre, atol=1e-7)
    assert int(s2.touches) == int(s.touches) and float(a[2]) == 1.0
    _, s3 = act(off, s.replace(wall_touch_m=jnp.float32(0.0)), obs({i: 0.5}))  # the knob is the state's
    assert np.linalg.norm(s3.centre - s.centre) > 0.015 and int(s3.touches) == int(s.touches) + 1
    far = dataclasses.replace(cfg, bin_upper_m=(1.2, float(pos[i, 1] + 0.012)))  # 12 mm from the wall: an object
    _, s = act(far, h.init_state(far), obs({i: 0.5}))
    assert int(s.phase) == h.EXPLORE
    with pytest.raises(ValueError, match="wall_touch_m needs the bin's walls"):
        dataclasses.replace(base, wall_touch_m=0.01)
    with pytest.raises(ValueError, match="wall_touch_m needs the hand's kinematics"):
        dataclasses.replace(cfg, kinematics=None)
