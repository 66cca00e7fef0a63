"""The tactile bin-search task: find and reconstruct a named target among distractors by touch.

A Brax `Env`: `reset(rng)`, `step(state, action)`, `observation_size`, `action_size`. The Brax
`State.pipeline_state` holds a typed `TaskState` (no string-keyed task state); `State.obs` is a
dict with `state` (the policy's input: the last k observations, flattened, then their validity
mask) and `privileged_state` (the same plus the target's approximate pose, for the critic).

Per-step observation o_t (2171, in this order, normalised):
  p_t (9)   end-effector centre in the workspace box mapped to [-1, 1] (3), sin (3) and cos (3)
            of the flange's xyz Euler angles;
  j_t (6)   UR10e joint angles / 2 pi;
  h_t (6)   actuated hand joint angles mapped to [0, 1] over their ranges;
  f_t (1062) sensed taxel readings / 4095 (vendor order);
  c_t (1088) embedding of the accumulated tactile cloud by the `embedder` given to the env: the
            frozen, learned perception encoder (`tactful_jax.agents.make_env` wires the shipped
            one). Without one, a fixed placeholder: random Fourier features (seed 0) of the cloud
            in bin coordinates, mean- and max-pooled over valid points (544 + 544), accumulated
            as points are stored (the buffer only appends), so each point is featurised once.

Reconstruction: the accumulated cloud, or with `shape_completion` its completion by the
`completer` (once the cloud has `completion_min_points`), compared every `recon_every` steps
with the target's ground-truth surface at its true pose. Two ways to score it:

- whole cloud (`per_object=False`): the cloud is completed as one and is the agent's
  reconstruction of the target. Identification (the failure rule): the object whose ground truth
  at its true pose is nearest the cloud in Chamfer, with confidence margin `identify_margin_m`
  over the next. Touching any distractor puts its points into the target's reconstruction.
- per object (`per_object=True`): as on the robot, where the cloud is split into one cluster
  per touched object (objects in the bin stand apart; `tactful_jax.perception.cluster`), each
  object is reconstructed from its own points. The env assigns every stored point to the object
  whose surface is nearest (privileged, the scoring's stand-in for the robot's clustering). The
  target's reconstruction gives the reward and success; a distractor is *mistaken for the
  target* when its reconstruction is nearer the target's shape stood in its place (best of four
  yaws) than its own shape at its true pose, by `identify_margin_m`, while below
  `success_chamfer_m`; `success_steps` such steps in a row are the failure. So exploring a
  distractor is a detour, not a loss, unless its reconstruction is ambiguous.

Chamfer-L2 to a shape at its pose: accuracy (cloud to surface) is the mean |SDF| of the cloud's
points in the shape's grid (exact surface up to interpolation, no sampling bias); completeness
(surface to cloud) the mean distance of the shape's ground-truth samples to their nearest point:
`gt_points` for the target's reward and success, the coarser `identify_gt_points` for the
identification. Per object, `identify_per_step` distractors are identified each step, in turn.
The nearest-neighbour search is tiled (`chamfer_chunk`: 512 on accelerators, 256 on the CPU).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from flax import struct

from tactful_jax.envs.rewards import RewardTuning, RewardWeights, tactile_reward
from tactful_jax.geometry import (
    PointBuffer,
    VoxelGrid,
    VoxelGridSpec,
    insert_points,
    make_point_buffer,
    make_voxel_grid,
    mark_voxels,
    nearest_distance,
    quat_mul,
    quat_rotate,
    quat_to_mat,
)
from tactful_jax.sim import hand as hand_lib
from tactful_jax.sim import scene as sim
from tactful_jax.sim import taxels as tx
from tactful_jax.sim import ur10e
from tactful_jax.sim.objects import check_distinct, load_object

OBS_SIZES = {"p": 9, "j": 6, "h": 6, "f": hand_lib.NUM_TAXELS, "c": 1088}
OBS_SIZE = sum(OBS_SIZES.values())  # 2171
TAXEL_OFFSET = OBS_SIZES["p"] + OBS_SIZES["j"] + OBS_SIZES["h"]  # 21: where f_t starts in o_t
ACTION_SIZE = 12
SAFETY_RULES = ("workspace", "arm_bin", "force")
"""The safety rules (`_safety_violation`): the tool outside the workspace box, an arm link into the
bin's walls, a hand link's force over the limit; metrics `safety_<rule>`, `safety_<rule>_rate` in a
summary (`agents.rollout.summarise`)."""
Embedder = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]
"""(points [N, 3], mask [N], workspace_lower [3], workspace_upper [3]) -> c_t [1088]."""
Completer = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
"""(key, points [N, 3], mask [N]) -> dense completed cloud [G, 3], world frame."""
PRIVILEGED_SIZE = 7  # target position (3) + orientation quaternion (4), noisy


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Static task configuration (shapes and switches: changing it recompiles)."""

    scene: sim.SceneConfig = sim.SceneConfig()
    taxels: tx.TaxelConfig = tx.TaxelConfig()
    sensor: tx.SensorConfig = tx.SensorConfig()
    randomize_sensor: bool = True
    """Draw the sensor model's parameters (gain, offset, noise, dead taxels) at every reset."""
    sensor_ranges: tx.SensorRanges = tx.SensorRanges()
    target: str | None = None
    """Target object name (must be in the scene); None draws a target index at every reset."""
    history: int = 10
    """k: observations the policy sees."""
    horizon: int = 2000
    """T: steps before time-out."""
    point_capacity: int = 2048
    novelty_m: float = 0.005
    voxel_m: float = 0.01
    gt_points: int = 1024
    """Ground-truth surface points of the target used for its Chamfer (reward, success, metric)."""
    identify_gt_points: int = 256
    """Ground-truth points per object (target included, so all compete at one resolution) for the
    identification test behind the failure rule. Coarser than `gt_points` because it is scored
    against every object each step: it is what makes the full step cheap next to physics."""
    identify_per_step: int = 1
    """Per object: distractors whose identification (own shape, and the target's at four yaws) is
    recomputed each step, cycling through them; the others keep their last values, so with n
    objects each is at most ceil((n - 1) / identify_per_step) - 1 steps old. n - 1 (or more)
    recomputes all every step; the target's own Chamfer is recomputed every step regardless."""
    chamfer_chunk: int | str | None = "auto"
    """Tile size of the scoring's nearest-neighbour search (`geometry.nearest_distance`); None: all
    pairs in one fused reduction (no loops; memory O(N M) on the CPU); "auto": 512 on accelerators,
    256 on the CPU (the backend at env construction). Not None on the GPU: inside the task step
    XLA's compile of the fused reductions did not finish in 180 s at 4096 scenes (H200, jax 0.11),
    the tiled scoring compiles in 5-7 s (`benchmarks/task_compile.py`); task step / physics alone
    is 1.14 with tiles of 512 there (1024-8192 scenes, 512 stored points)."""
    recon_every: int = 1
    """Recompute the reconstruction's Chamfer every n steps (kept in between). Under `vmap` the
    `lax.cond` becomes a select and both branches run, so this saves time only unbatched."""
    shape_completion: bool = False
    """Score the reconstruction on the completed cloud (needs a `completer`), else on the raw one."""
    completion_min_points: int = 16
    """Below this many points the raw cloud is scored even with shape completion."""
    per_object: bool = False
    """Reconstruct and identify each touched object from its own points (see the module
    docstring); False scores the whole cloud as the target's reconstruction."""
    success_chamfer_m: float = 0.02
    success_steps: int = 10
    identify_margin_m: float = 0.005
    """Confidence margin: a distractor is 'identified' when its Chamfer beats every other object's
    by this much while below success_chamfer_m, for success_steps steps (then: failure)."""
    pose_noise_m: float = 0.10
    """Largest error of the critic's target position (uniform in a ball)."""
    pose_noise_rad: float = 0.3
    """Largest error of the critic's target yaw."""
    workspace_margin_m: float = 0.05
    """Workspace: the bin grown by this in x and y, from below the floor to workspace_top_m."""
    workspace_top_m: float = 0.55
    max_contact_force_n: float = 40.0
    """A hand link force above this is a safety violation."""
    unstable_qvel: float = 1e3
    """|qvel| above this (or NaN) marks the simulation unstable: the scene is reset and counted."""

    def __post_init__(self):
        errors = []
        if self.history < 1:
            errors.append(f"history (k) must be >= 1, got {self.history}")
        if self.horizon < 1:
            errors.append(f"horizon must be >= 1, got {self.horizon}")
        if self.point_capacity < 1 or self.gt_points < 1 or self.identify_gt_points < 1:
            errors.append("point_capacity, gt_points and identify_gt_points must be >= 1")
        if self.completion_min_points < 1:
            errors.append(f"completion_min_points must be >= 1, got {self.completion_min_points}")
        if self.recon_every < 1 or self.success_steps < 1 or self.identify_per_step < 1:
            errors.append("recon_every, success_steps and identify_per_step must be >= 1")
        chunk = self.chamfer_chunk
        if not (
            chunk is None or chunk == "auto" or (isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1)
        ):
            errors.append(f"chamfer_chunk must be a tile size >= 1, None or 'auto', got {chunk!r}")
        try:
            check_distinct(self.scene.objects)
        except ValueError as e:
            errors.append(str(e))
        if self.target is not None and self.target not in self.scene.objects:
            errors.append(f"target {self.target!r} is not in the scene's objects {list(self.scene.objects)}")
        if errors:
            raise ValueError("bad task config: " + "; ".join(errors))


@struct.dataclass
class EpisodeStats:
    """Per-episode metrics, accumulated while the episode runs."""

    new_points: jax.Array
    safety_events: jax.Array
    init_distance_m: jax.Array  # Init Delta: hand (end-effector centre) to target at reset
    clipped_actions: jax.Array


@struct.dataclass
class PlaceholderFeatures:
    """Running pools of the placeholder c_t's random Fourier features over the stored points."""

    total: jax.Array  # [544] sum over the buffer's rows [:folded]
    peak: jax.Array  # [544] max over them (-1, the cosines' floor, before any)
    folded: jax.Array  # [] int32, buffer rows already pooled


@struct.dataclass
class TaskState:
    """Everything that changes during an episode, typed."""

    sim: sim.SimState
    points: PointBuffer
    voxels: VoxelGrid
    history: jax.Array  # [k, 2171] newest last
    history_mask: jax.Array  # [k] bool
    target: jax.Array  # [] int32 object index
    target_pose_noisy: jax.Array  # [7] what the critic sees
    step: jax.Array  # [] int32
    chamfer_m: jax.Array  # [] reconstruction Chamfer to the target (gt_points)
    identify_chamfer_m: jax.Array
    """[n_obj] identification Chamfers (identify_gt_points): whole cloud, the reconstruction to
    each object; per object, each distractor's reconstruction to the target's shape in its place
    (inf for the target and for untouched objects)."""
    own_chamfer_m: jax.Array  # [n_obj] per object: each distractor's reconstruction to itself (else inf)
    success_count: jax.Array  # [] consecutive steps with target Chamfer < threshold
    wrong_count: jax.Array  # [] consecutive steps with a distractor confidently identified
    sensor_params: tx.SensorParams
    sensor_state: tx.SensorState
    rng: jax.Array
    stats: EpisodeStats
    placeholder_c: PlaceholderFeatures


def randomize_model(model, key: jax.Array, friction=(0.6, 1.2), mass=(0.8, 1.2), actuator_gain=(0.8, 1.2)):
    """Domain randomisation of an `mjx.Model` as a pure function of (model, key).

    Scales every geom's sliding friction, every body's mass (and inertia) and the hand's position
    actuators' gain (kp, with the matching bias so they still hold their target).
    """
    k_f, k_m, k_a = jax.random.split(key, 3)
    u = lambda k, r, shape: jax.random.uniform(k, shape, minval=r[0], maxval=r[1])  # noqa: E731
    fr = model.geom_friction.at[:, 0].multiply(u(k_f, friction, model.geom_friction.shape[:1]))
    scale = u(k_m, mass, model.body_mass.shape)
    gain = u(k_a, actuator_gain, (model.nu,))
    gainprm = model.actuator_gainprm.at[:, 0].multiply(gain)
    biasprm = model.actuator_biasprm.at[:, 1].multiply(gain)
    return model.tree_replace(
        {
            "geom_friction": fr,
            "body_mass": model.body_mass * scale,
            "body_inertia": model.body_inertia * scale[:, None],
            "actuator_gainprm": gainprm,
            "actuator_biasprm": biasprm,
        }
    )


def _euler_xyz(quat):
    r = quat_to_mat(quat)
    roll = jnp.arctan2(r[2, 1], r[2, 2])
    pitch = jnp.arcsin(jnp.clip(-r[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(r[1, 0], r[0, 0])
    return jnp.stack([roll, pitch, yaw])


class BinSearchEnv(Env):
    """The TACTFUL task as a Brax environment (batch it with `jax.vmap` or Brax's wrappers)."""

    def __init__(
        self,
        config: TaskConfig = TaskConfig(),
        reward_weights: RewardWeights | None = None,
        embedder: Embedder | None = None,
        completer: Completer | None = None,
    ):
        if config.shape_completion and completer is None:
            raise ValueError("shape_completion=True needs a completer (see tactful_jax.agents.make_env)")
        self.config = config
        self.embedder = embedder
        self.completer = completer
        self.scene = sim.make_scene(config.scene)
        self.taxel_model = tx.make_taxel_model(self.scene, config.taxels)
        b = config.scene.bin
        lo = b.lower_m - np.array([config.workspace_margin_m, config.workspace_margin_m, 0.02])
        hi = np.array([*(b.upper_m[:2] + config.workspace_margin_m), config.workspace_top_m])
        self.workspace_lower, self.workspace_upper = lo.astype(np.float32), hi.astype(np.float32)
        self.voxel_spec = VoxelGridSpec(tuple(lo), tuple(hi), config.voxel_m)

        def subsample(pts, n):
            return pts[np.random.default_rng(0).choice(len(pts), n, replace=len(pts) < n)]

        surfaces = [load_object(name).surface_points for name in config.scene.objects]
        self.gt_points = np.stack([subsample(p, config.gt_points) for p in surfaces]).astype(np.float32)
        """[n_obj, G, 3] object frames; only the target's row is scored at this resolution."""
        self.identify_points = np.stack([subsample(p, config.identify_gt_points) for p in surfaces]).astype(np.float32)
        """[n_obj, Gi, 3] object frames, for the identification test."""
        chunk = config.chamfer_chunk
        if chunk == "auto":
            chunk = 256 if jax.default_backend() == "cpu" else 512
        self._nearest = functools.partial(nearest_distance, chunk=chunk)
        self.weights = reward_weights or RewardTuning().weights(config.taxels.max_points)
        rf = np.random.default_rng(0)
        self._rff_w = (rf.normal(size=(3, OBS_SIZES["c"] // 2)) * 8.0).astype(np.float32)
        self._rff_b = rf.uniform(0, 2 * np.pi, OBS_SIZES["c"] // 2).astype(np.float32)
        self._hand_ranges = np.array(hand_lib.ACTUATOR_RANGES, np.float32)

    # ------------------------------------------------------------------ Brax interface
    @property
    def observation_size(self):
        k = self.config.history
        return {"state": (k * OBS_SIZE + k,), "privileged_state": (k * OBS_SIZE + k + PRIVILEGED_SIZE,)}

    @property
    def target_names(self) -> tuple[str, ...]:
        """Object names by target index (the `target` metric): trainers break metrics down by them."""
        return tuple(self.config.scene.objects)

    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"

    def reset(self, rng: jax.Array) -> State:
        cfg = self.config
        k_sim, k_target, k_sensor, k_noise, k_next = jax.random.split(rng, 5)
        s = sim.reset(self.scene, k_sim)
        n_obj = self.scene.num_objects
        if cfg.target is None:
            target = jax.random.randint(k_target, (), 0, n_obj)
        else:
            target = jnp.asarray(cfg.scene.objects.index(cfg.target), jnp.int32)
        sensor_params = (
            tx.sample_sensor_params(k_sensor, cfg.sensor_ranges) if cfg.randomize_sensor else tx.nominal_sensor_params()
        )
        obj_pos = sim.object_positions(self.scene, s)
        ee = sim.ee_center(self.scene, s)
        ts = TaskState(
            sim=s,
            points=make_point_buffer(cfg.point_capacity),
            voxels=make_voxel_grid(self.voxel_spec),
            history=jnp.zeros((cfg.history, OBS_SIZE)),
            history_mask=jnp.zeros(cfg.history, bool),
            target=target.astype(jnp.int32),
            target_pose_noisy=self._noisy_target_pose(s, target, k_noise),
            step=jnp.zeros((), jnp.int32),
            chamfer_m=jnp.full((), jnp.inf, jnp.float32),
            identify_chamfer_m=jnp.full((n_obj,), jnp.inf, jnp.float32),
            own_chamfer_m=jnp.full((n_obj,), jnp.inf, jnp.float32),
            success_count=jnp.zeros((), jnp.int32),
            wrong_count=jnp.zeros((), jnp.int32),
            sensor_params=sensor_params,
            sensor_state=tx.sensor_init(cfg.sensor),
            rng=k_next,
            stats=EpisodeStats(
                new_points=jnp.zeros((), jnp.int32),
                safety_events=jnp.zeros((), jnp.int32),
                init_distance_m=jnp.linalg.norm(ee - obj_pos[target]),
                clipped_actions=jnp.zeros((), jnp.int32),
            ),
            placeholder_c=PlaceholderFeatures(
                total=jnp.zeros(OBS_SIZES["c"] // 2),
                peak=jnp.full(OBS_SIZES["c"] // 2, -1.0),
                folded=jnp.zeros((), jnp.int32),
            ),
        )
        ts, _, _, counts, link_force = self._sense_and_accumulate(ts)
        ts = self._push_observation(ts, counts)
        zero, no = jnp.zeros(()), jnp.zeros((), bool)
        metrics = self._metrics(ts, zero, zero, zero, zero, no, no, no, no, no, dict.fromkeys(SAFETY_RULES, no),
                                link_force)  # fmt: skip
        return State(pipeline_state=ts, obs=self._obs(ts), reward=zero, done=zero, metrics=metrics)

    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.config
        ts: TaskState = state.pipeline_state
        with jax.named_scope("control"):
            s = sim.step(self.scene, ts.sim, action)
        unstable = ~jnp.all(jnp.isfinite(s.data.qpos)) | (jnp.max(jnp.abs(s.data.qvel)) > cfg.unstable_qvel)
        # An unstable scene must not poison observations or the batch: keep the last good state;
        # the episode ends and the auto-reset wrapper starts a fresh one.
        s = sim.where(unstable, s, ts.sim)
        ts = ts.replace(sim=s, step=ts.step + 1)
        ts, new_points, new_voxels, counts, link_force = self._sense_and_accumulate(ts)
        with jax.named_scope("reconstruction"):
            due = (ts.step % cfg.recon_every) == 0
            k_recon, k_next = jax.random.split(ts.rng)
            ts = ts.replace(rng=k_next)
            target_chamfer, chamfer, own = jax.lax.cond(
                due,
                lambda: self._chamfers(ts, k_recon),
                lambda: (ts.chamfer_m, ts.identify_chamfer_m, ts.own_chamfer_m),
            )
        ts = ts.replace(chamfer_m=target_chamfer, identify_chamfer_m=chamfer, own_chamfer_m=own)
        confident_wrong = self._confidently_wrong(ts.target, chamfer, own)
        success_count = jnp.where(target_chamfer < cfg.success_chamfer_m, ts.success_count + 1, 0)
        wrong_count = jnp.where(confident_wrong, ts.wrong_count + 1, 0)
        causes = self._safety_violation(ts, link_force)
        safety = jnp.any(jnp.stack([causes[k] for k in SAFETY_RULES]))
        success = success_count >= cfg.success_steps
        failure = (wrong_count >= cfg.success_steps) | safety
        reward_terms = tactile_reward(self.weights, ts.step, cfg.horizon, new_points, new_voxels, target_chamfer,
                                      failed=failure)  # fmt: skip
        timeout = ts.step >= cfg.horizon
        done = success | failure | timeout | unstable
        ts = ts.replace(
            success_count=success_count,
            wrong_count=wrong_count,
            stats=ts.stats.replace(
                new_points=ts.stats.new_points + new_points,
                safety_events=ts.stats.safety_events + safety.astype(jnp.int32),
                clipped_actions=s.clipped_actions,
            ),
        )
        ts = self._push_observation(ts, counts)
        reward = jnp.where(unstable, 0.0, reward_terms.total)
        outcome = (success, failure & ~safety, safety, timeout & ~success & ~failure, unstable)
        metrics = self._metrics(ts, reward_terms.contact, reward_terms.explore, reward_terms.recon, reward, *outcome,
                                causes, link_force)  # fmt: skip
        return state.replace(
            pipeline_state=ts, obs=self._obs(ts), reward=reward, done=done.astype(jnp.float32), metrics=metrics
        )

    # ------------------------------------------------------------------ pieces
    def _noisy_target_pose(self, s: sim.SimState, target, key):
        k_dir, k_r, k_yaw = jax.random.split(key, 3)
        pos = sim.object_positions(self.scene, s)[target]
        quat = sim.object_quats(self.scene, s)[target]
        direction = jax.random.normal(k_dir, (3,))
        direction = direction / jnp.linalg.norm(direction)
        radius = self.config.pose_noise_m * jax.random.uniform(k_r) ** (1 / 3)  # uniform in the ball
        yaw = self.config.pose_noise_rad * jax.random.uniform(k_yaw, minval=-1.0, maxval=1.0)
        dq = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        return jnp.concatenate([pos + radius * direction, quat_mul(dq, quat)])

    def _sense_and_accumulate(self, ts: TaskState):
        cfg = self.config
        k_noise, k_next = jax.random.split(ts.rng)
        obj_pos = sim.object_positions(self.scene, ts.sim)
        obj_quat = sim.object_quats(self.scene, ts.sim)
        reading = tx.sense(self.taxel_model, ts.sim.data, obj_pos, obj_quat)
        counts, sensor_state = tx.sensor_read(cfg.sensor, ts.sensor_params, ts.sensor_state, reading.force_n, k_noise)
        # The tactile cloud comes from what the array reports (counts), as on the robot.
        sensed_n = counts / tx.FULL_SCALE_COUNTS * ts.sensor_params.full_scale_n
        pts, mask, _ = tx.tactile_points(self.taxel_model, reading, sensed_n)
        points, new_points = insert_points(ts.points, pts, mask, cfg.novelty_m)
        ee = sim.ee_center(self.scene, ts.sim)
        voxels, new_voxels = mark_voxels(self.voxel_spec, ts.voxels, ee[None])
        ts = ts.replace(points=points, voxels=voxels, sensor_state=sensor_state, rng=k_next)
        return ts, new_points, new_voxels, counts, reading.link_force_n

    def reconstruction(self, points: PointBuffer, key: jax.Array, mask: jax.Array | None = None):
        """The cloud the reconstruction is scored on: (points [M, 3], mask [M]), from the buffer's
        points (or those of them in `mask`, e.g. one object's). With shape completion, the
        completed cloud once there are enough points (else the raw cloud, padded)."""
        return self._reconstruction(points, key, mask)[:2]

    def _reconstruction(self, points: PointBuffer, key: jax.Array, mask: jax.Array | None = None):
        """`reconstruction` and the number of its leading rows that can be valid (the buffer's
        count; the completion's size once completed): the nearest-neighbour search stops there."""
        raw_mask = points.mask if mask is None else points.mask & mask
        if not self.config.shape_completion:
            return points.points, raw_mask, points.count
        dense = self.completer(key, points.points, raw_mask)
        raw_pts = points.points
        m = max(dense.shape[0], raw_pts.shape[0])
        pad = lambda x, v: jnp.concatenate([x, jnp.full((m - x.shape[0], *x.shape[1:]), v, x.dtype)])  # noqa: E731
        enough = jnp.sum(raw_mask) >= self.config.completion_min_points
        pts = jnp.where(enough, pad(dense, 0.0), pad(raw_pts, 0.0))
        mask = jnp.where(enough, pad(jnp.ones(dense.shape[0], bool), False), pad(raw_mask, False))
        return pts, mask, jnp.where(enough, dense.shape[0], points.count)

    def point_objects(self, ts: TaskState) -> jax.Array:
        """[C] object index of each stored point: the object whose surface is nearest it
        (privileged: the scoring's stand-in for the robot's clustering)."""
        obj_pos = sim.object_positions(self.scene, ts.sim)
        obj_quat = sim.object_quats(self.scene, ts.sim)
        d = tx.object_sdf(self.taxel_model, obj_pos, obj_quat, ts.points.points)  # [n_obj, C]
        return jnp.argmin(jnp.abs(d), axis=0).astype(jnp.int32)

    def _surface_chamfer(self, shape, pos, quat, gt_local, pts, mask, rows=None) -> jax.Array:
        """[K] Chamfer-L2 of one cloud (`pts` [M, 3], `mask` [M]) to library shapes `shape` [K]
        placed at `pos` [K, 3], `quat` [K, 4]: accuracy (cloud to surface) is the mean |SDF| of
        the valid points, exact up to the grid's interpolation, not limited by a sampling of the
        surface; completeness (surface to cloud) the mean distance of the shape's samples
        `gt_local` [K, G, 3] to their nearest valid point (valid points only in the first `rows`,
        when given). inf without valid points."""
        acc = jnp.abs(tx.shape_sdf(self.taxel_model, shape, pos, quat, pts))  # [K, M]
        count = jnp.sum(mask)
        acc = jnp.sum(jnp.where(mask, acc, 0.0), axis=-1) / jnp.maximum(count, 1)
        gt = quat_rotate(quat[:, None], gt_local) + pos[:, None]  # [K, G, 3]
        comp = jax.vmap(lambda g: jnp.mean(self._nearest(g, pts, mask, q_count=rows)))(gt)
        return jnp.where(count > 0, acc + comp, jnp.inf)

    def _chamfers(self, ts: TaskState, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(Chamfer of the target's reconstruction at `gt_points` [], identification Chamfers
        [n_obj], own-shape Chamfers [n_obj]) against the objects' true current poses (see
        `TaskState.identify_chamfer_m`)."""
        obj_pos = sim.object_positions(self.scene, ts.sim)
        obj_quat = sim.object_quats(self.scene, ts.sim)
        n_obj = obj_pos.shape[0]
        gt, ident = jnp.asarray(self.gt_points), jnp.asarray(self.identify_points)
        t = ts.target[None]
        none = jnp.full(n_obj, jnp.inf, jnp.float32)
        if not self.config.per_object:
            pts, mask, rows = self._reconstruction(ts.points, key)
            target = self._surface_chamfer(t, obj_pos[t], obj_quat[t], gt[t], pts, mask, rows)[0]
            every = self._surface_chamfer(jnp.arange(n_obj), obj_pos, obj_quat, ident, pts, mask, rows)
            return target, every, none
        labels = self.point_objects(ts)
        k_target, k_others = jax.random.split(key)
        pts, mask, rows = self._reconstruction(ts.points, k_target, labels == ts.target)
        target = self._surface_chamfer(t, obj_pos[t], obj_quat[t], gt[t], pts, mask, rows)[0]
        if n_obj == 1:
            return target, none, none
        # Identification only for the distractors (the target's own score is `target`), a few per
        # step in turn (`identify_per_step`); the rest keep their last values.
        k = min(self.config.identify_per_step, n_obj - 1)
        others = (ts.target + 1 + jnp.arange(n_obj - 1)) % n_obj
        sel = others[(ts.step * k + jnp.arange(k)) % (n_obj - 1)]
        keys = jax.random.split(k_others, k)
        c, m, r = jax.vmap(lambda o, kk: self._reconstruction(ts.points, kk, labels == o))(
            sel, keys
        )  # [k, M, 3], [k, M]
        yaws = jnp.arange(4) * (jnp.pi / 2)
        turn = jnp.stack([jnp.cos(yaws / 2), 0 * yaws, 0 * yaws, jnp.sin(yaws / 2)], -1)  # about the object's z

        def identify(o, c, m, r):
            own = self._surface_chamfer(o[None], obj_pos[o][None], obj_quat[o][None], ident[o][None], c, m, r)[0]
            quats = jax.vmap(lambda q: quat_mul(obj_quat[o], q))(turn)  # the target's shape in o's place
            shape, pos = jnp.broadcast_to(t, (4,)), jnp.broadcast_to(obj_pos[o], (4, 3))
            like = self._surface_chamfer(
                shape, pos, quats, jnp.broadcast_to(ident[ts.target], (4, *ident.shape[1:])), c, m, r
            )
            return jnp.min(like), own

        like, own = jax.vmap(identify)(sel, c, m, r)
        return target, ts.identify_chamfer_m.at[sel].set(like), ts.own_chamfer_m.at[sel].set(own)

    def _confidently_wrong(self, target: jax.Array, chamfer: jax.Array, own: jax.Array) -> jax.Array:
        """[] bool: this step a distractor is confidently taken for the target."""
        cfg = self.config
        if not cfg.per_object:
            best = jnp.argmin(chamfer)
            second = jnp.sort(chamfer)[1] if chamfer.shape[0] > 1 else jnp.inf
            return (
                (best != target)
                & (chamfer[best] < cfg.success_chamfer_m)
                & (second - chamfer[best] > cfg.identify_margin_m)
            )
        distractor = jnp.arange(chamfer.shape[0]) != target
        mistaken = (chamfer < cfg.success_chamfer_m) & (own - chamfer > cfg.identify_margin_m)
        return jnp.any(distractor & mistaken)

    def _safety_violation(self, ts: TaskState, link_force_n: jax.Array) -> dict[str, jax.Array]:
        """Each safety rule's [] bool this step: the end-effector centre outside the workspace box
        (`workspace`), an arm link's capsule into the bin's walls (`arm_bin`), a hand link's normal
        contact force above `max_contact_force_n` (`force`)."""
        ee = sim.ee_center(self.scene, ts.sim)
        outside = jnp.any(ee < self.workspace_lower) | jnp.any(ee > self.workspace_upper)
        start, end, radius = ur10e.link_capsules(ts.sim.arm_q)
        # Arm links (not the wrist-3/flange link, which carries the hand) against the bin walls.
        t = jnp.linspace(0.0, 1.0, 8)
        samples = start[:5, None] + (end[:5, None] - start[:5, None]) * t[None, :, None]
        d = tx.bin_sdf(self.config.scene.bin, samples.reshape(-1, 3), floor_plane=False).reshape(5, 8)
        arm_hits_bin = jnp.any(d < radius[:5, None])
        force = jnp.max(link_force_n) > self.config.max_contact_force_n
        return {"workspace": outside, "arm_bin": arm_hits_bin, "force": force}

    def _observation(self, ts: TaskState, counts: jax.Array) -> jax.Array:
        s = ts.sim
        ee = sim.ee_center(self.scene, s)
        lo, hi = jnp.asarray(self.workspace_lower), jnp.asarray(self.workspace_upper)
        p_norm = 2 * (ee - lo) / (hi - lo) - 1
        _, quat = ur10e.flange_pose(s.arm_q)
        euler = _euler_xyz(quat)
        p = jnp.concatenate([p_norm, jnp.sin(euler), jnp.cos(euler)])
        j = s.arm_q / (2 * jnp.pi)
        qh = s.data.qpos[jnp.asarray(self.scene.hand_joint_qpos_adr)]
        names = list(hand_lib.HAND_JOINTS)
        act = qh[jnp.asarray([names.index(jn) for jn in hand_lib.ACTUATOR_JOINTS])]
        r = jnp.asarray(self._hand_ranges)
        h = (act - r[:, 0]) / (r[:, 1] - r[:, 0])
        f = counts / tx.FULL_SCALE_COUNTS
        if self.embedder is None:
            pooled, n = ts.placeholder_c, ts.points.count
            mean = pooled.total / jnp.maximum(n, 1)
            c = jnp.concatenate([mean, jnp.where(n > 0, pooled.peak, 0.0)])
        else:
            c = self.embedder(ts.points.points, ts.points.mask, lo, hi)
        return jnp.concatenate([p, j, h, f, c])

    def _rff(self, points: jax.Array) -> jax.Array:
        """[N, 544] the placeholder's random Fourier features of world points [N, 3]."""
        b = self.config.scene.bin
        centre = jnp.array([b.center_m[0], b.center_m[1], b.wall_height_m / 2])
        return jnp.cos((points - centre) @ jnp.asarray(self._rff_w) + jnp.asarray(self._rff_b))

    def _fold_placeholder(self, ts: TaskState, rows: int = 64) -> TaskState:
        """Pool the features of the rows stored since the last call, `rows` at a time (a loop whose
        trips, batched, follow the scene with the most new points, not the buffer's capacity)."""
        buf = ts.points

        def body(carry):
            total, peak, start = carry
            idx = start + jnp.arange(rows)
            valid = (idx < buf.count)[:, None]
            feat = self._rff(buf.points[jnp.minimum(idx, buf.capacity - 1)])
            total = total + jnp.sum(jnp.where(valid, feat, 0.0), axis=0)
            peak = jnp.maximum(peak, jnp.max(jnp.where(valid, feat, -1.0), axis=0))
            return total, peak, start + rows

        p = ts.placeholder_c
        total, peak, _ = jax.lax.while_loop(lambda c: c[2] < buf.count, body, (p.total, p.peak, p.folded))
        return ts.replace(placeholder_c=PlaceholderFeatures(total=total, peak=peak, folded=buf.count))

    def _placeholder_embedding(self, points: PointBuffer) -> jax.Array:
        """The placeholder c_t of a whole buffer at once (what the running pools equal)."""
        feat = self._rff(points.points)
        m = points.mask[:, None]
        n = jnp.maximum(jnp.sum(points.mask), 1)
        mean = jnp.sum(jnp.where(m, feat, 0.0), axis=0) / n
        mx = jnp.where(jnp.any(points.mask), jnp.max(jnp.where(m, feat, -1.0), axis=0), 0.0)
        return jnp.concatenate([mean, mx])

    def _push_observation(self, ts: TaskState, counts: jax.Array) -> TaskState:
        if self.embedder is None:
            ts = self._fold_placeholder(ts)
        o = self._observation(ts, counts)
        o = jnp.where(jnp.isfinite(o), o, 0.0)
        history = jnp.concatenate([ts.history[1:], o[None]], axis=0)
        mask = jnp.concatenate([ts.history_mask[1:], jnp.ones(1, bool)])
        return ts.replace(history=history, history_mask=mask)

    def _obs(self, ts: TaskState) -> dict:
        policy = jnp.concatenate([ts.history.reshape(-1), ts.history_mask.astype(jnp.float32)])
        return {"state": policy, "privileged_state": jnp.concatenate([policy, ts.target_pose_noisy])}

    def _metrics(self, ts, contact, explore, recon, reward, success, failure, safety, timeout, unstable, causes,
                 link_force_n):  # fmt: skip
        """This step's metrics. `causes` ({rule: [] bool}, `_safety_violation`) say which safety rules
        held (more than one may) and `link_force_max_n` is the step's largest hand-link force: an
        episode's last step says what stopped it."""
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return {
            **{f"safety_{k}": f32(v) for k, v in causes.items()},
            "link_force_max_n": f32(jnp.max(link_force_n)),
            "reward": f32(reward),
            "r_contact": f32(contact),
            "r_explore": f32(explore),
            "r_recon": f32(recon),
            "success": f32(success),
            "failure_misidentified": f32(failure),
            "failure_safety": f32(safety),
            "timeout": f32(timeout),
            "unstable": f32(unstable),
            "contact_overflow": f32(sim.contact_overflow(self.scene, ts.sim.data)),  # Warp: the batch's buffer full
            "chamfer_m": f32(jnp.where(jnp.isfinite(ts.chamfer_m), ts.chamfer_m, -1.0)),
            "init_distance_m": f32(ts.stats.init_distance_m),
            "target": f32(ts.target),
            "steps": f32(ts.step),
            "new_points": f32(ts.stats.new_points),
            "points": f32(ts.points.count),
            "point_overflow": f32(ts.points.overflow),
            "voxels_visited": f32(ts.voxels.count),
            "safety_events": f32(ts.stats.safety_events),
            "clipped_actions": f32(ts.stats.clipped_actions),
        }
