"""Distil the teacher into a small student that sees only what the hardware gives (DAgger).

The student (`tactful_jax.deploy.student` documents its input and runs it in NumPy) sees the
last `frames` hardware frames: tool pose, arm and hand joints, the raw 12-bit taxel frame in
the vendor's order and features of the tactile cloud it builds itself. It never sees the learned
point-cloud embedding, the critic's pose or anything privileged.

DAgger (Ross et al. 2011): in round i, each scene's episode is driven by the teacher with
probability beta_i = beta * beta_decay**i and by the student otherwise; at every step the
teacher labels what the student saw with its own action; the student is refitted (MSE on the
tanh outputs) on everything gathered so far. Sensor randomisation: the env's sensor model draws
gain, offset, noise and dead taxels per episode (`TaskConfig.randomize_sensor`), frames are
12-bit quantised, and with `randomize_latency` every episode sees its frames a random 0..
`max_latency_steps` control steps late.

The teacher is any policy `(policy_state, obs_state, key) -> (action, policy_state)` on the env's
own observation: a trained PPO actor, BC, or the heuristic.

A recurrent student (`StudentConfig.recurrent`: a GRU before the output) carries its state through
the rollout; its rounds keep whole episodes of some scenes, and `fit` runs truncated
backpropagation through time over them (`_fit_sequences`).

With a run folder, every round leaves its samples (`rounds/<r>.npz`, as soon as its rollout ends)
and then the student (orbax, `checkpoint/` at step = rounds done) there, and `distill` on a folder
that holds them resumes after the last saved round (from the samples of a round cut off in its
fit, and from the fit's last kept epoch in `rounds/<r>.fit/`, `_FitProgress`), with the result of a run that never
stopped (a GPU call cut off at its time limit loses at most the rollout or the fit's last ~30 s).
`history.json` holds the rounds' log: once every round is done, `checkpoint/` and it are all a
folder needs to be evaluated and exported (the round samples, ~0.7 GB a round, only serve further
rounds), so a finished run moves between machines small.

Evaluation (`evaluate`) keeps nothing but the final metrics: the rounds' rollouts bring every
step's inputs to the host (~3.5 MB a step for 256 scenes, 3.5 GB for 128 scenes x 2000 steps),
an evaluation only whether every episode has ended.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tactful_jax import checkpoints, sim
from tactful_jax.agents.guard import HARDWARE_OBS, GuardConfig, guard_constants
from tactful_jax.agents.rollout import broadcast_batch, chunk_sizes, chunked, episode_results, hold_finished, summarise
from tactful_jax.config_utils import build_config
from tactful_jax.deploy import student as np_student
from tactful_jax.envs.bin_search import BinSearchEnv
from tactful_jax.sim import hand as hand_lib
from tactful_jax.sim import taxels as tx
from tactful_jax.sim.scene import BinSpec


@dataclasses.dataclass(frozen=True)
class StudentConfig:
    frames: int = 3
    """Hardware frames the student sees (oldest first)."""
    frame_offsets: tuple[int, ...] | None = None
    """How many control steps back each of those frames is, oldest first, strictly decreasing to 0
    (the newest frame): e.g. (40, 10, 2, 1, 0) shows the student where the hand was and what it
    touched 0.5 and 2 s ago, a view of its own past that the last few frames lack (the heuristic
    teacher acts on memory: its sweep row, how long it has explored a contact). None: the last
    `frames` frames (frames - 1, ..., 0). Given, `frames` must equal its length."""
    hidden: tuple[int, ...] = (256, 256)
    cloud_features: int = 32
    """F: random Fourier features of the cloud (mean- and max-pooled: 2F values, plus 7)."""
    rff_scale: float = 3.0
    bin_margin_m: float = 0.003
    """On the robot, contact points this close to the known bin are dropped."""
    max_latency_steps: int = 2
    recurrent: int = 0
    """H > 0: a GRU cell of H units between the last hidden layer and the output
    (`deploy.student`), so the student remembers its whole episode (the heuristic teacher's sweep
    row, how long it has explored a contact). A round then keeps whole episodes of every
    `record_every`-th scene (instead of every `record_every`-th step of all scenes: as many samples),
    and `fit` runs truncated backpropagation through time over them, `sequence` steps at a time,
    carrying the state from one piece to the next. 0: the feed-forward MLP."""
    sequence: int = 50
    """A recurrent student's backpropagation window (control steps; 50: 2.5 s at 20 Hz)."""
    memory_targets: int = 0
    """M > 0 (a recurrent student only): the GRU state also predicts the teacher's memory, M values
    a step (`make_rollout`'s `teacher_memory`; the heuristic's: `heuristic.memory_features`),
    through a linear head used in training only (never exported). Supervised at every step, the
    state must hold what the teacher remembers, its probe timer included, so a fit in short pieces
    need not find a 480-step count from the actions alone (benchmarks/recurrent_memory.py).
    0: actions only."""
    guard: GuardConfig = GuardConfig()
    """With `enabled`, the action the student steps (in DAgger rounds, evaluations and the exported
    artefact) is its network's passed through the contact reflexes; its labels stay the teacher's."""

    def __post_init__(self):
        if self.frames < 1 or self.cloud_features < 1 or not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"bad student config: frames, cloud_features and hidden sizes must be >= 1: {self}")
        if self.recurrent < 0 or self.sequence < 1:
            raise ValueError(f"bad student config: recurrent must be >= 0 and sequence >= 1: {self}")
        if self.memory_targets < 0 or (self.memory_targets and not self.recurrent):
            raise ValueError(f"bad student config: memory_targets must be >= 0, and > 0 only with a recurrent "
                             f"student (the GRU state predicts them): {self}")  # fmt: skip
        if self.max_latency_steps < 0:
            raise ValueError(f"max_latency_steps must be >= 0, got {self.max_latency_steps}")
        if self.frame_offsets is not None:  # checked, and a JSON list made a tuple
            object.__setattr__(self, "frame_offsets", np_student.frame_offsets(self.frames, self.frame_offsets))

    @property
    def offsets(self) -> tuple[int, ...]:
        """Steps back of the frames the student sees, oldest first."""
        return np_student.frame_offsets(self.frames, self.frame_offsets)


@dataclasses.dataclass(frozen=True)
class DistillConfig:
    student: StudentConfig = StudentConfig()
    rounds: int = 4
    envs: int = 16
    steps: int = 40
    """Control steps per episode and round."""
    record_every: int = 1
    """Keep every n-th step's sample: rounds can cover whole episodes (the heuristic teacher's
    successes mostly come after step 200 of 2000) at the host memory of steps / n steps."""
    beta: float = 1.0
    """Probability that the teacher drives a scene in round 0 (then x beta_decay per round)."""
    beta_decay: float = 0.5
    epochs: int = 20
    batch_size: int = 256
    learning_rate: float = 1e-3
    learning_rate_end: float | None = None
    """With a value, each fit's learning rate falls from `learning_rate` to it along a cosine over
    the fit's epochs (`epoch_learning_rate`, set at each epoch's start); None: constant."""
    max_grad_norm: float | None = None
    """With a value, each update's gradient is clipped to this global norm before Adam; None: unclipped."""
    memory_weight: float = 1.0
    """Weight of the teacher-memory MSE (`StudentConfig.memory_targets`) beside the actions' MSE."""
    randomize_latency: bool = True
    eval_envs: int = 16
    eval_steps: int | None = None
    """Control steps of the student-vs-teacher evaluation; None: the task's horizon (whole episodes)."""
    teacher_noise: float = 0.0
    """Std of the Gaussian noise added to the teacher's action in the scenes it drives (DART, Laskey
    et al. 2017; the stepped action is clipped to [-1, 1], the label stays the teacher's clean
    action): its episodes wander off its course and the samples show how it recovers, without a
    student in the loop. 0: the teacher's action as is. Evaluations never add it."""
    init_from: str | None = None
    """A distill run folder whose newest student (`checkpoint/`) round 0 starts from instead of a
    random init; its network must be this run's (`NETWORK_FIELDS`). With `beta` < 1, round 0 is then
    a DAgger round of that student (its own states labelled by the teacher) without the rounds it
    has had being rolled out and fitted again; their samples are not aggregated (only this run's).
    Its teacher is not checked: a student of another teacher may be a deliberate start."""
    seed: int = 0

    def __post_init__(self):
        if min(self.rounds, self.envs, self.steps, self.record_every, self.epochs, self.batch_size, self.eval_envs) < 1:
            raise ValueError(
                "bad distill config: rounds, envs, steps, record_every, epochs, batch_size, eval_envs must be >= 1: "
                f"{self}"
            )
        if self.eval_steps is not None and self.eval_steps < 1:
            raise ValueError(f"bad distill config: eval_steps must be >= 1 or None (the horizon): {self.eval_steps}")
        if not self.learning_rate > 0 or not (self.learning_rate_end is None or self.learning_rate_end >= 0):
            raise ValueError(f"bad distill config: learning_rate must be > 0 and learning_rate_end >= 0 or None, "
                             f"got {self.learning_rate}, {self.learning_rate_end}")  # fmt: skip
        if self.max_grad_norm is not None and not self.max_grad_norm > 0:
            raise ValueError(f"bad distill config: max_grad_norm must be > 0 or None, got {self.max_grad_norm}")
        if not self.teacher_noise >= 0:
            raise ValueError(f"bad distill config: teacher_noise must be >= 0, got {self.teacher_noise}")
        if self.memory_weight < 0:
            raise ValueError(f"bad distill config: memory_weight must be >= 0, got {self.memory_weight}")
        if not 0 <= self.beta <= 1 or not 0 <= self.beta_decay <= 1:
            raise ValueError(f"beta and beta_decay must be in [0, 1], got {self.beta}, {self.beta_decay}")


# ----------------------------------------------------------------------------- the student


@dataclasses.dataclass(frozen=True)
class Student:
    """The student's static parts for one env: feature constants and sizes."""

    config: StudentConfig
    rff_w: np.ndarray  # [3, F]
    rff_b: np.ndarray  # [F]
    workspace_lower: np.ndarray
    workspace_upper: np.ndarray
    capacity: int
    guard: dict | None = None
    """`deploy.student.guard_action`'s constants for this env (None: no guard)."""

    @property
    def frame_size(self) -> int:
        return HARDWARE_OBS + 2 * self.config.cloud_features + 7

    @property
    def input_size(self) -> int:
        return self.config.frames * self.frame_size


NETWORK_FIELDS = ("frames", "frame_offsets", "hidden", "cloud_features", "rff_scale", "bin_margin_m", "recurrent",
                  "memory_targets")  # fmt: skip
"""StudentConfig fields that decide the student's features and parameters (the others: its
rollout's latency, its fit's sequence, its guard)."""


def make_student(env: BinSearchEnv, config: StudentConfig = StudentConfig()) -> Student:
    rng = np.random.default_rng(1)
    w = (rng.normal(size=(3, config.cloud_features)) * config.rff_scale).astype(np.float32)
    b = rng.uniform(0, 2 * np.pi, config.cloud_features).astype(np.float32)
    guard = guard_constants(env, config.guard) if config.guard.enabled else None
    return Student(config, w, b, env.workspace_lower, env.workspace_upper, env.config.point_capacity, guard)


def with_guard(env: BinSearchEnv, student: Student, guard: GuardConfig = GuardConfig(enabled=True)) -> Student:
    """`student` (same features, so the same parameters serve) with `guard` instead of its own: a
    trained student evaluated or exported with the reflexes it was not trained with."""
    return make_student(env, dataclasses.replace(student.config, guard=guard))


def guard(student: Student, action: jax.Array, frame: jax.Array) -> jax.Array:
    """The action [12] the student steps for its network's `action` and its newest `frame`."""
    return action if student.guard is None else np_student.guard_action(student.guard, action, frame, xp=jnp)


def init_params(student: Student, key: jax.Array) -> list[dict] | dict:
    """The MLP's layers [{w, b}, ...]; a recurrent student's are {"layers": ..., "gru": {gru_wi,
    gru_wh, gru_bi, gru_bh}} (`deploy.student.GRU_ARRAYS`), the last layer then reading the GRU,
    and with `memory_targets` M a "memory" head {w [H, M], b [M]} on the GRU state (training only)."""
    n_h = student.config.recurrent
    sizes = (student.input_size, *student.config.hidden)
    # ReLU layers, then the tanh output reading the last hidden layer (or the GRU's state)
    shapes = [*zip(sizes[:-1], sizes[1:], strict=True), (n_h or sizes[-1], 12)]
    params = []
    for i, (n_in, n_out) in enumerate(shapes):
        key, k = jax.random.split(key)
        std = np.sqrt(2.0 / n_in) if i < len(shapes) - 1 else 0.01 / np.sqrt(n_in)
        params.append({"w": std * jax.random.normal(k, (n_in, n_out)), "b": jnp.zeros(n_out)})
    if not n_h:
        return params
    k_i, k_h = jax.random.split(key)
    n_e = student.config.hidden[-1]
    orthogonal = jax.nn.initializers.orthogonal()
    gru = {
        "gru_wi": jax.random.normal(k_i, (n_e, 3 * n_h)) / np.sqrt(n_e),
        "gru_wh": jnp.concatenate([orthogonal(k, (n_h, n_h)) for k in jax.random.split(k_h, 3)], 1),
        "gru_bi": jnp.zeros(3 * n_h),
        "gru_bh": jnp.zeros(3 * n_h),
    }
    n_m = student.config.memory_targets
    if not n_m:
        return {"layers": params, "gru": gru}
    head = {"w": jax.random.normal(jax.random.fold_in(k_h, 1), (n_h, n_m)) / np.sqrt(n_h), "b": jnp.zeros(n_m)}
    return {"layers": params, "gru": gru, "memory": head}


def recurrent(params) -> bool:
    return isinstance(params, dict)


def apply(params: list[dict], x: jax.Array) -> jax.Array:
    """The MLP of `deploy.student.mlp_forward`, in JAX: [..., input_size] -> [..., 12] in [-1, 1]."""
    h = x
    for i, layer in enumerate(params):
        h = h @ layer["w"] + layer["b"]
        h = jnp.tanh(h) if i == len(params) - 1 else jax.nn.relu(h)
    return h


def gru_cell(gru: dict, x: jax.Array, h: jax.Array) -> jax.Array:
    """JAX twin of `deploy.student.gru_cell`: [..., E], [..., H] -> [..., H]."""
    return _gru_step(gru, x @ gru["gru_wi"] + gru["gru_bi"], h)


def _gru_step(gru: dict, gi: jax.Array, h: jax.Array) -> jax.Array:
    """The cell from its input's projection gi = x W_i + b_i [..., 3H] and the state [..., H]."""
    n_h = h.shape[-1]
    gh = h @ gru["gru_wh"] + gru["gru_bh"]
    r = jax.nn.sigmoid(gi[..., :n_h] + gh[..., :n_h])
    z = jax.nn.sigmoid(gi[..., n_h : 2 * n_h] + gh[..., n_h : 2 * n_h])
    n = jnp.tanh(gi[..., 2 * n_h :] + r * gh[..., 2 * n_h :])
    return (1.0 - z) * n + z * h


def act(params, x: jax.Array, h: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One step of any student: (input [..., input_size], state [..., H]) -> (action [..., 12], state).
    A feed-forward student's state is empty ([..., 0]) and passes through."""
    if not recurrent(params):
        return apply(params, x), h
    e = x
    for layer in params["layers"][:-1]:
        e = jax.nn.relu(e @ layer["w"] + layer["b"])
    h = gru_cell(params["gru"], e, h)
    out = params["layers"][-1]
    return jnp.tanh(h @ out["w"] + out["b"]), h


def apply_sequence(params, x: jax.Array, h0: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A student over time: x [B, T, input] from state h0 [B, H] -> (actions [B, T, 12], final state).
    `act` step by step, with the layers that do not recur (the MLP, the GRU's input projection, the
    output) applied to all steps at once: only the cell's recurrence is scanned."""
    if not recurrent(params):
        return apply(params, x), h0
    hs, h = _states(params, x, h0)
    out = params["layers"][-1]
    return jnp.tanh(hs @ out["w"] + out["b"]), h


def _states(params, x: jax.Array, h0: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A recurrent student's GRU states over time: x [B, T, input] -> (states [B, T, H], final state)."""
    e = x
    for layer in params["layers"][:-1]:
        e = jax.nn.relu(e @ layer["w"] + layer["b"])
    gru = params["gru"]

    def body(h, gi):
        h = _gru_step(gru, gi, h)
        return h, h

    h, hs = jax.lax.scan(body, h0, jnp.swapaxes(e @ gru["gru_wi"] + gru["gru_bi"], 0, 1))
    return jnp.swapaxes(hs, 0, 1), h


def cloud_features(student: Student, points: jax.Array, mask: jax.Array) -> jax.Array:
    """JAX twin of `deploy.student.cloud_features` on a masked cloud [C, 3]."""
    lo, hi = jnp.asarray(student.workspace_lower), jnp.asarray(student.workspace_upper)
    u = 2 * (points - lo) / (hi - lo) - 1
    feat = jnp.cos(u @ jnp.asarray(student.rff_w) + jnp.asarray(student.rff_b))
    m = mask[:, None]
    count = jnp.sum(mask)
    n = jnp.maximum(count, 1)
    mean = jnp.sum(jnp.where(m, feat, 0.0), 0) / n
    mx = jnp.max(jnp.where(m, feat, -jnp.inf), 0)
    centroid = jnp.sum(jnp.where(m, u, 0.0), 0) / n
    spread = jnp.sqrt(jnp.maximum(jnp.sum(jnp.where(m, u * u, 0.0), 0) / n - centroid**2, 0.0))
    nn = jnp.log1p(count) / np.log1p(student.capacity)
    g = jnp.concatenate([mean, mx, nn[None], centroid, spread])
    return jnp.where(count > 0, g, 0.0)


def hardware_frame(student: Student, state) -> jax.Array:
    """The frame the student sees for an env state (its newest observation's p, j, h, f)."""
    ts = state.pipeline_state
    newest = ts.history[-1, :HARDWARE_OBS]
    return jnp.concatenate([newest, cloud_features(student, ts.points.points, ts.points.mask)])


# ----------------------------------------------------------------------------- DAgger


class Rollout(NamedTuple):
    """The DAgger rollout over a fixed number of scenes (`make_rollout`)."""

    init: Callable  # (key, teacher_state, beta) -> carry
    step: Callable  # (params, carry, key) -> (carry, record)
    steps: Callable  # (params, carry, keys [K, 2]) -> (carry, records [K, ...]): K steps in one program
    frame_size: int  # an input is `frames` frames of this size, oldest first
    objects: tuple[str, ...] = ()  # the bin's objects (a scene's target indexes them)


def make_rollout(env: BinSearchEnv, student: Student, teacher, num_envs: int, latency: bool,
                 teacher_memory: Callable | None = None, teacher_noise: float = 0.0) -> Rollout:  # fmt: skip
    """The jitted DAgger rollout over `num_envs` scenes (each runs one episode, then holds).

    carry: (env state, teacher state, frames [B, max offset + 1 + L, D] newest last, delay [B],
    teacher_drives [B], finished [B], the student's state [B, H] (H = 0 for a feed-forward one)).
    `step` returns (carry, record) with what the student saw, the teacher's label, whether the
    scene was still running and the action stepped (the student's, or the teacher's where it
    drives). The student acts (and so updates its state) in every scene, also where the teacher
    drives; `ended` [B]: whether the scene's episode has ended after the step. `steps` runs K
    steps in one compiled scan and returns their records stacked (one transfer, no host round trip
    a step; an evaluation's compile is a recording round's). With `teacher_memory` (teacher state
    -> [M]), a label is the teacher's action then its memory after the step ([12 + M]:
    `StudentConfig.memory_targets`). With `teacher_noise` > 0 the teacher's stepped action gets
    that much Gaussian noise (`DistillConfig.teacher_noise`), its label none.
    """
    if not teacher_noise >= 0:
        raise ValueError(f"teacher_noise must be >= 0, got {teacher_noise}")
    sim.check_batch(env.scene, num_envs)
    lag = student.config.max_latency_steps
    offsets = np.asarray(student.config.offsets)
    ring_len = int(offsets[0]) + 1 + lag

    def init(key, teacher_state, beta):
        k_reset, k_delay, k_drive = jax.random.split(key, 3)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
        f0 = jax.vmap(lambda s: hardware_frame(student, s))(state)
        ring = jnp.repeat(f0[:, None], ring_len, axis=1)
        delay = jax.random.randint(k_delay, (num_envs,), 0, lag + 1) if latency else jnp.zeros(num_envs, jnp.int32)
        drive = jax.random.uniform(k_drive, (num_envs,)) < beta
        tstate = broadcast_batch(teacher_state, num_envs)
        memory = jnp.zeros((num_envs, student.config.recurrent))
        return state, tstate, ring, delay, drive, jnp.zeros(num_envs, bool), memory

    def window(ring, delay):  # the frames `offsets` steps before the newest one the student has (delay late)
        return ring[ring_len - 1 - delay - offsets].reshape(-1)

    def step(params, carry, key):
        state, tstate, ring, delay, drive, finished, memory = carry
        x = jax.vmap(window)(ring, delay)
        a_student, memory = act(params, x, memory)
        if student.guard is not None:  # the reflexes read the newest frame the student has
            newest = x.reshape(num_envs, len(offsets), -1)[:, -1]
            a_student = jax.vmap(lambda a, f: guard(student, a, f))(a_student, newest)
        a_teacher, tstate = jax.vmap(teacher)(tstate, state.obs["state"], jax.random.split(key, num_envs))
        a_drive = a_teacher
        if teacher_noise:  # its own key (fold_in): the teacher's draws are those of a run without noise
            noise = jax.random.normal(jax.random.fold_in(key, 1), a_teacher.shape, a_teacher.dtype)
            a_drive = jnp.clip(a_teacher + teacher_noise * noise, -1.0, 1.0)
        action = jnp.where(drive[:, None], a_drive, a_student)
        nxt = jax.vmap(env.step)(state, action)
        nxt = hold_finished(finished, nxt, state)
        f = jax.vmap(lambda s: hardware_frame(student, s))(nxt)
        ring = jnp.concatenate([ring[:, 1:], f[:, None]], axis=1)
        label = jnp.clip(a_teacher, -1.0, 1.0)
        if teacher_memory is not None:
            label = jnp.concatenate([label, jax.vmap(teacher_memory)(tstate)], axis=-1)
        ended = finished | (nxt.done > 0)
        record = {"x": x, "label": label, "active": ~finished, "action": action, "ended": ended}
        return (nxt, tstate, ring, delay, drive, ended, memory), record

    @jax.jit
    def steps(params, carry, keys):
        return jax.lax.scan(lambda c, k: step(params, c, k), carry, keys)

    return Rollout(jax.jit(init), jax.jit(step), steps, student.frame_size, tuple(env.config.scene.objects))


def run_round(rollout: Rollout, params, teacher_state, beta: float, steps: int, key: jax.Array,
              record: bool = True, record_every: int = 1, on_step: Callable | None = None,
              chunk: int = 50):  # fmt: skip
    """(inputs, labels, mask, final metrics {name: [B]}, `teacher_drove` [B] bool among them) of one
    round. A feed-forward student's
    samples are those of steps 0, record_every, 2 record_every, ... of the running scenes (the
    others stay on the device): inputs [N, input], labels [N, 12], mask None. A recurrent
    student's are the whole episodes of scenes 0, record_every, 2 record_every, ...: inputs
    [S, steps, input], labels [S, steps, 12] and mask [S, steps] (the scene still ran; inputs
    after its end are 0). With record=False (evaluation) all three are None.

    The steps run `chunk` at most at a time (`chunk_sizes`) in one compiled scan
    (`Rollout.steps`), the records coming to the host once a chunk; the episodes are those of
    stepping one at a time (the same keys and step function; equal to float rounding, tested over
    12 steps: a long episode's contacts may part them). `on_step(t, carry, record)`, if
    given, is called on the host after step t (0-based) with the carry after it (see
    `make_rollout`) and that step's record; the rollout is unchanged by it (it steps one at a time)."""
    chunk_sizes(steps, chunk)  # a bad chunk fails before the reset compiles
    k_init, k_run = jax.random.split(key)
    carry = start = rollout.init(k_init, teacher_state, beta)
    drive = np.asarray(start[4])  # who drives each scene: fixed for the round
    episodes = recurrent(params)
    scenes = np.arange(0, len(drive), record_every) if episodes else None
    xs, ys, ms = [], [], []
    keys = jax.random.split(k_run, steps)

    # an evaluation needs no inputs
    fetch = (lambda rec: rec) if record else (lambda rec: {"ended": rec["ended"]})  # noqa: E731
    one = lambda c, k: rollout.step(params, c, k)  # noqa: E731
    many = lambda c, k: rollout.steps(params, c, k)  # noqa: E731
    each = None if on_step is None else (lambda t, c, rec, host: on_step(t, c, rec))
    for i, carry, rec in chunked(one, many, start, keys, chunk, fetch, each):  # noqa: B007 (read after it)
        if record and episodes:
            active, x, y = (np.asarray(rec[n][scenes]) for n in ("active", "x", "label"))
            _check_samples(x[active], y[active], i, rollout.frame_size, active, drive[scenes])
            xs.append(np.where(active[:, None], x, 0.0))
            ys.append(np.where(active[:, None], y, 0.0))
            ms.append(active)
        elif record and i % record_every == 0:
            active = np.asarray(rec["active"])
            xs.append(np.asarray(rec["x"])[active])
            ys.append(np.asarray(rec["label"])[active])
            _check_samples(xs[-1], ys[-1], i, rollout.frame_size, active, drive)
        if bool(np.all(np.asarray(rec["ended"]))):
            break
    metrics = {**{k: np.asarray(v) for k, v in carry[0].metrics.items()}, "teacher_drove": drive}
    if not record:
        return None, None, None, metrics
    if not episodes:
        return np.concatenate(xs), np.concatenate(ys), None, metrics
    pad = steps - len(xs)  # every scene ended before `steps`: the rest is no sample
    x, y, m = (np.stack(a, 1) for a in (xs, ys, ms))
    x, y, m = (np.pad(a, [(0, 0), (0, pad)] + [(0, 0)] * (a.ndim - 2)) for a in (x, y, m))
    return x.astype(np.float32), y.astype(np.float32), m, metrics


INPUT_BOUND = 1e3
"""The student's inputs are normalised to about [-1, 1] (recorded rounds: at most 1.0); one beyond
this comes from a broken state. A huge finite input is as bad as a NaN: the hidden layers overflow
to inf and the gradients to NaN while the tanh output, and so the loss, stays finite."""


def _check_samples(x: np.ndarray, y: np.ndarray, step: int, frame_size: int, active=None, drive=None) -> None:
    """A non-finite or out-of-range sample would make every later student NaN: refuse it, naming
    where it is (which parts of a frame: proprioception, taxels, cloud features; which action
    components; with the rows' scene mask `active` [B] and `drive` [B], which scenes and who drove them)."""
    with np.errstate(invalid="ignore"):
        bad_x = ~(np.abs(x) <= INPUT_BOUND)
    bad_y = ~np.isfinite(y)
    if bad_x.any() or bad_y.any():
        rows = bad_x.any(1) | bad_y.any(1)
        where = "" if active is None else (
            f"; scenes {np.nonzero(active)[0][rows][:12].tolist()}, "
            f"{int(np.sum(drive[active][rows]))} of them driven by the teacher"
        )  # fmt: skip
        offset = np.nonzero(bad_x.any(0))[0] % frame_size
        parts = sorted({"proprio" if o < np_student.PROPRIO_SIZE else "taxels" if o < HARDWARE_OBS else "cloud"
                        for o in offset.tolist()})  # fmt: skip
        raise FloatingPointError(
            f"non-finite or out-of-range (|x| > {INPUT_BOUND:g}) DAgger sample at rollout step {step}: "
            f"{int(bad_x.any(1).sum())} of {len(x)} inputs "
            f"(frame columns {np.unique(offset)[:12].tolist()}: {', '.join(parts) or 'none'}), "
            f"{int(bad_y.any(1).sum())} teacher labels (components {np.nonzero(bad_y.any(0))[0].tolist()}){where}"
        )


def _sequence_losses(params, x, y, m, h0):
    """Masked MSEs of a recurrent student over sequences from state h0: (actions' MSE, the
    teacher-memory head's MSE (0 without one), final state). y: [B, T, 12 (+ M)]."""
    hs, h = _states(params, x, h0)
    out = params["layers"][-1]
    n = jnp.maximum(jnp.sum(m), 1)
    masked_mean = lambda err: jnp.sum(jnp.where(m, jnp.mean(err, -1), 0.0)) / n  # noqa: E731
    loss = masked_mean((jnp.tanh(hs @ out["w"] + out["b"]) - y[..., :12]) ** 2)
    if "memory" not in params:
        return loss, jnp.zeros(()), h
    head = params["memory"]
    return loss, masked_mean((hs @ head["w"] + head["b"] - y[..., 12:]) ** 2), h


def _sequence_loss(params, x, y, m, h0, memory_weight: float = 1.0):
    """The fitted loss: actions' MSE + memory_weight x the memory head's; (loss, (final state,
    actions' MSE))."""
    loss, memory, h = _sequence_losses(params, x, y, m, h0)
    return loss + memory_weight * memory, (h, loss)


def epoch_learning_rate(config: DistillConfig, epoch: int) -> float:
    """The learning rate of a fit's `epoch` (0-based): `learning_rate`, or with `learning_rate_end`
    the cosine lr_end + (lr - lr_end) (1 + cos(pi epoch / epochs)) / 2 (lr at epoch 0, lr_end
    after the last)."""
    lr, end = config.learning_rate, config.learning_rate_end
    return lr if end is None else end + (lr - end) * 0.5 * (1.0 + math.cos(math.pi * epoch / config.epochs))


def _optimizer(config: DistillConfig) -> optax.GradientTransformation:
    """Adam's direction, the gradient clipped to `max_grad_norm` first if set; an update steps
    -epoch_learning_rate times it (`_step`), so one compiled update serves every epoch's rate
    (with a constant rate: optax.adam's update, which is the same chain)."""
    clip = [] if config.max_grad_norm is None else [optax.clip_by_global_norm(config.max_grad_norm)]
    return optax.chain(*clip, optax.scale_by_adam())


def _step(opt: optax.GradientTransformation, g, opt_state, params, lr):
    """(params, opt_state) after one update of `opt` (`_optimizer`) at learning rate `lr`."""
    updates, opt_state = opt.update(g, opt_state, params)
    return optax.apply_updates(params, jax.tree.map(lambda u: -lr * u, updates)), opt_state


FIT_SAVE_EVERY_S = 30.0
"""A fit with a progress file saves its state at the end of an epoch at most this often."""


class _FitProgress:
    """A fit's state (parameters, optimiser state) kept in the folder `path` (`checkpoints`, step =
    epochs done) at the end of its epochs, at most every FIT_SAVE_EVERY_S seconds, so a fit cut off
    (a GPU call's time limit) goes on from its last kept epoch with the result of one that never
    stopped: each epoch's key is drawn from the fit's key up front. Its manifest names the fit it
    belongs to (its config, samples' shape and key); another fit's is refused. None: nothing kept."""

    def __init__(self, path: Path | None, config: DistillConfig, x: np.ndarray, key: jax.Array):
        self.path = None if path is None else Path(path)
        self.tag = {"config": _resume_key(config), "samples": list(x.shape),
                    "key": np.asarray(jax.random.key_data(key)).tolist()}  # fmt: skip
        self.saved = time.monotonic()

    def load(self, state):
        """(epochs done, state) kept for this fit, or (0, state) if none is."""
        if self.path is None or checkpoints.latest_step(self.path) is None:
            return 0, state
        if checkpoints.read_manifest(self.path) != self.tag:
            raise ValueError(f"{self.path} holds the progress of another fit (config, samples or key "
                             "differ); remove it or use another --out")  # fmt: skip
        return checkpoints.restore_latest(self.path, state)

    def save(self, done: int, epochs: int, state) -> None:
        """After epoch `done` of `epochs` (not after the last: the round's checkpoint follows)."""
        if self.path is None or done >= epochs or time.monotonic() - self.saved < FIT_SAVE_EVERY_S:
            return
        checkpoints.save(self.path, done, state, max_to_keep=1, extra=self.tag)
        self.saved = time.monotonic()


def _fit_sequences(params, x, y, m, config: DistillConfig, key: jax.Array, progress: Path | None = None,
                   on_epoch: Callable | None = None):  # fmt: skip
    """Truncated backpropagation through time: each minibatch of episodes runs from the zero state
    in pieces of `sequence` steps, one update a piece, the state carried (not differentiated)
    into the next; pieces past every episode's end are skipped. A minibatch holds
    batch_size / sequence episodes, so an update sees about batch_size steps as in the MLP's fit."""
    opt = _optimizer(config)
    opt_state = opt.init(params)
    n, steps = x.shape[:2]
    seq = config.student.sequence
    bs = min(max(config.batch_size // seq, 1), n)
    pad = -steps % seq
    if pad:
        x, y, m = (np.pad(a, [(0, 0), (0, pad)] + [(0, 0)] * (a.ndim - 2)) for a in (x, y, m))
    n_h = params["gru"]["gru_wh"].shape[0]
    kept = _FitProgress(progress, config, x, key)
    done, (params, opt_state) = kept.load((params, opt_state))

    @jax.jit
    def update(params, opt_state, xb, yb, mb, h, lr):
        (total, (h, loss)), g = jax.value_and_grad(_sequence_loss, has_aux=True)(params, xb, yb, mb, h,
                                                                                 config.memory_weight)  # fmt: skip
        params, opt_state = _step(opt, g, opt_state, params, lr)
        return params, opt_state, total, loss, jax.lax.stop_gradient(h)

    for e, k in enumerate(jax.random.split(key, config.epochs)[done:], done):
        perm = np.asarray(jax.random.permutation(k, n))
        lr = jnp.float32(epoch_learning_rate(config, e))
        losses, totals, where = [], [], []
        for i in range(n // bs):
            idx = np.sort(perm[i * bs : (i + 1) * bs])
            h = jnp.zeros((bs, n_h))
            for t in range(0, steps + pad, seq):
                mb = m[idx, t : t + seq]
                if not mb.any():
                    break  # masks only end: every later piece is empty too
                xb, yb = jnp.asarray(x[idx, t : t + seq]), jnp.asarray(y[idx, t : t + seq])
                params, opt_state, total, loss, h = update(params, opt_state, xb, yb, jnp.asarray(mb), h, lr)
                losses.append(loss)  # the actions' (a memory head's is only fitted)
                totals.append(total)
                where.append(f"batch {i}, step {t}")
        losses = _epoch_losses(losses, where, totals)
        if on_epoch is not None:
            on_epoch(e, float(np.mean(losses)) if losses else float("nan"))
        kept.save(e + 1, config.epochs, (params, opt_state))
    _check_finite(params)
    return params, float(np.mean(losses)) if losses else float("nan")


def _epoch_losses(losses: list, where: list[str], totals: list | None = None) -> list[float]:
    """An epoch's update losses (device scalars) as floats, read once the epoch is queued: reading
    each as it comes would stop the host from gathering the next minibatch while the device runs
    the update. The first non-finite of `totals` (what was differentiated; the losses themselves if
    None) fails the fit, named by its `where`, before the epoch's state can be kept."""
    got = np.asarray(jax.device_get(losses if totals is None else losses + totals), np.float64)
    checked = got[len(losses) :] if totals is not None else got
    bad = np.flatnonzero(~np.isfinite(checked))
    if bad.size:
        raise FloatingPointError(f"student fit diverged: loss {checked[bad[0]]} at {where[bad[0]]}")
    return got[: len(losses)].tolist()


def _check_finite(params) -> None:
    if not all(bool(jnp.all(jnp.isfinite(p))) for p in jax.tree.leaves(params)):  # the last update is not in `losses`
        raise FloatingPointError("student fit diverged: its last update left non-finite parameters")


def fit(params, x: np.ndarray, y: np.ndarray, config: DistillConfig, key: jax.Array, mask: np.ndarray | None = None,
        progress: Path | None = None, on_epoch: Callable | None = None):  # fmt: skip
    """Refit the student on (x, y) for `epochs`; returns (params, the last epoch's mean MSE of the
    actions). A recurrent student's samples are episodes with their `mask` (`run_round`), fitted by
    `_fit_sequences` (with the memory head's MSE, `memory_weight`, when it has one). With
    `progress` (a file), the fit's state is kept there as it goes and a fit cut off goes on from it
    (`_FitProgress`). `on_epoch(epoch, its mean MSE of the actions)` is called after each epoch this
    call fits (0-based; a resumed fit's from the first epoch it runs)."""
    if recurrent(params):
        n_y = 12 + config.student.memory_targets
        if mask is None or x.ndim != 3 or mask.shape != x.shape[:2] or y.shape != (*x.shape[:2], n_y):
            got = f"{list(x.shape)}, {list(y.shape)}, {None if mask is None else list(mask.shape)}"
            raise ValueError(f"a recurrent student fits episodes: inputs [S, T, input], labels [S, T, {n_y}] "
                             f"(12 actions + {config.student.memory_targets} memory targets) and mask [S, T], "
                             f"got {got}")  # fmt: skip
        if ("memory" in params) != bool(config.student.memory_targets):
            raise ValueError(f"the student's parameters {'have' if 'memory' in params else 'lack'} a memory head, "
                             f"its config asks for memory_targets={config.student.memory_targets}")  # fmt: skip
        return _fit_sequences(params, x, y, mask, config, key, progress, on_epoch)
    opt = _optimizer(config)
    opt_state = opt.init(params)
    n = len(x)
    bs = min(config.batch_size, n)
    kept = _FitProgress(progress, config, x, key)
    done, (params, opt_state) = kept.load((params, opt_state))

    @jax.jit
    def update(params, opt_state, xb, yb, lr):
        loss, g = jax.value_and_grad(lambda p: jnp.mean((apply(p, xb) - yb) ** 2))(params)
        return *_step(opt, g, opt_state, params, lr), loss

    for e, k in enumerate(jax.random.split(key, config.epochs)[done:], done):
        perm = np.asarray(jax.random.permutation(k, n))
        lr = jnp.float32(epoch_learning_rate(config, e))
        losses = []
        for i in range(n // bs):
            idx = perm[i * bs : (i + 1) * bs]
            params, opt_state, loss = update(params, opt_state, jnp.asarray(x[idx]), jnp.asarray(y[idx]), lr)
            losses.append(loss)
        losses = _epoch_losses(losses, [f"batch {i} of {n // bs}" for i in range(len(losses))])
        if on_epoch is not None:
            on_epoch(e, float(np.mean(losses)))
        kept.save(e + 1, config.epochs, (params, opt_state))
    _check_finite(params)
    return params, float(np.mean(losses))


def sample_losses(params, x, y, mask=None) -> tuple[float, float | None]:
    """(actions' MSE, the memory head's MSE on the teacher-memory targets y[..., 12:], None for a
    student without one) on (x, y), in one pass; a recurrent student's on its episodes from the zero state."""
    if not recurrent(params):
        return float(jnp.mean((apply(params, jnp.asarray(x)) - jnp.asarray(y)) ** 2)), None
    n_h = params["gru"]["gru_wh"].shape[0]
    loss, memory, _ = jax.jit(_sequence_losses)(params, jnp.asarray(x), jnp.asarray(y), jnp.asarray(mask),
                                                jnp.zeros((len(x), n_h)))  # fmt: skip
    return float(loss), float(memory) if "memory" in params else None


def imitation_loss(params, x, y, mask=None) -> float:
    """The actions' MSE of `sample_losses`."""
    return sample_losses(params, x, y, mask)[0]


def memory_loss(params, x, y, mask) -> float | None:
    """The memory head's MSE of `sample_losses` (None without one)."""
    return sample_losses(params, x, y, mask)[1]


RESUME_FREE = ("rounds", "eval_envs", "eval_steps")
"""DistillConfig fields a resumed run may change: they do not alter the rounds already run."""


def _resume(run_dir: Path, config: DistillConfig, params):
    """(rounds done, params, xs, ys, ms, history) saved in `run_dir`; (0, params, [], [], [], [])
    if none (ms: a recurrent student's masks, else Nones).
    A folder made with another config (beyond RESUME_FREE) or holding more rounds than asked is
    refused, as is one whose round files do not match its checkpoint."""
    done = checkpoints.latest_step(run_dir / "checkpoint")
    if done is None:
        return 0, params, [], [], [], []
    # the saved config with today's defaults for fields added since it was written
    saved = checkpoints.config_to_dict(build_config(DistillConfig, checkpoints.read_config(run_dir / "checkpoint")))
    diff = _config_diff(saved, config)
    if diff:
        raise ValueError(f"{run_dir} holds a distillation with another config ({', '.join(diff)} differ); "
                         "use another --out or the same config")  # fmt: skip
    if done > config.rounds:
        raise ValueError(f"{run_dir} holds {done} DAgger rounds, more than the {config.rounds} asked for")
    _, state = checkpoints.restore_latest(run_dir / "checkpoint", {"params": params})
    log = run_dir / "history.json"
    history = json.loads(log.read_text()) if log.is_file() else []
    if len(history) < done:  # more is a round logged, then cut off before its student was saved
        raise ValueError(f"{log} logs {len(history)} rounds, its checkpoint {done}")
    history = history[:done]
    if done == config.rounds:  # nothing left to train: the samples are not needed
        return done, state["params"], [], [], [], history
    files = [run_dir / "rounds" / f"{r:03d}.npz" for r in range(done)]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise ValueError(f"{run_dir} has a checkpoint after round {done} but lacks rounds/{', '.join(missing)} "
                         "(further rounds train on them)")  # fmt: skip
    xs, ys, ms = [], [], []
    for f in files:
        with np.load(f) as z:
            xs.append(z["x"])
            ys.append(z["y"])
            ms.append(z["m"] if "m" in z.files else None)
    return done, state["params"], xs, ys, ms, history


def _resume_key(config: DistillConfig) -> dict:
    """The config a resumed run must share with its folder (all but RESUME_FREE)."""
    return {k: v for k, v in checkpoints.config_to_dict(config).items() if k not in RESUME_FREE}


def _config_diff(saved: dict, config: DistillConfig) -> list[str]:
    """The fields (beyond RESUME_FREE) in which a saved config dict differs from `config`."""
    want = _resume_key(config)
    return sorted(k for k in set(saved) | set(want) if k not in RESUME_FREE and saved.get(k) != want.get(k))


def _save_samples(run_dir: Path, config: DistillConfig, r: int, x, y, m, metrics: dict) -> None:
    """Round r's samples and the rollout's success and drivers (written whole, then renamed), before
    its fit: a call cut off in the fit leaves them for the next (`_pending_samples`)."""
    folder = run_dir / "rounds"
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f"{r:03d}.tmp.npz"
    np.savez(tmp, x=x, y=y, success=metrics["success"], teacher_drove=metrics["teacher_drove"],
             config=json.dumps(_resume_key(config)), **({} if m is None else {"m": m}))  # fmt: skip
    tmp.replace(folder / f"{r:03d}.npz")


def _pending_samples(run_dir: Path, config: DistillConfig, r: int):
    """(x, y, mask, metrics) of round r's rollout if a call was cut off after it (in its fit), else
    None. Samples of another config are refused; a file without its config (written after its fit
    by code before this) is rolled out again and overwritten."""
    f = run_dir / "rounds" / f"{r:03d}.npz"
    if not f.is_file():
        return None
    with np.load(f) as z:
        if "config" not in z.files:
            return None
        diff = _config_diff(json.loads(str(z["config"])), config)
        if diff:
            raise ValueError(f"{f} holds samples of another distill config ({', '.join(diff)} differ); use another "
                             "--out or the same config")  # fmt: skip
        metrics = {"success": z["success"], "teacher_drove": z["teacher_drove"]}
        return z["x"], z["y"], z["m"] if "m" in z.files else None, metrics


def _save_round(run_dir: Path, config: DistillConfig, r: int, params, history: list[dict]) -> None:
    """After round r's fit: the rounds' log, then the student (its samples are saved before the fit)."""
    log = run_dir / "history.tmp.json"
    log.write_text(json.dumps(history, indent=1))
    log.replace(run_dir / "history.json")
    checkpoints.save(run_dir / "checkpoint", r + 1, {"params": params}, config, max_to_keep=2)


def _init_from(config: DistillConfig, params, log) -> dict | list:
    """The newest student of the run folder `config.init_from` (`params`: a fresh init, the template)."""
    src = Path(config.init_from)
    saved = build_config(DistillConfig, checkpoints.read_config(src / "checkpoint")).student
    diff = [f for f in NETWORK_FIELDS if getattr(saved, f) != getattr(config.student, f)]
    if diff:
        raise ValueError(f"init_from {src}: its student's {', '.join(diff)} differ from this run's "
                         f"({', '.join(f'{f}={getattr(saved, f)!r}' for f in diff)})")  # fmt: skip
    step, state = checkpoints.restore_latest(src / "checkpoint", {"params": params})
    log({"init_from": str(src), "its_rounds": step})  # no "round" key: not a round's row (cli.deploy)
    return state["params"]


def distill(env: BinSearchEnv, teacher, teacher_state, config: DistillConfig = DistillConfig(), log=print,
            run_dir=None, teacher_memory: Callable | None = None):  # fmt: skip
    """DAgger. Returns (student, params, history: one dict per round). With `run_dir`, each round
    is saved there and a folder holding saved rounds is resumed (module docstring).
    `teacher_memory` (teacher state -> [M]) gives a student with `memory_targets` M its targets."""
    _check_teacher_memory(config.student, teacher_memory, teacher_state)
    student = make_student(env, config.student)
    key = jax.random.PRNGKey(config.seed)
    key, k_init = jax.random.split(key)
    params = init_params(student, k_init)
    start, xs, ys, ms, history = 0, [], [], [], []
    if run_dir is not None:
        run_dir = Path(run_dir)
        start, params, xs, ys, ms, history = _resume(run_dir, config, params)
        if start:
            log({"resumed_after_round": start - 1, "samples": history[-1]["samples"]})
    if config.init_from is not None and not start:  # a resumed run has its own student (its source may be gone)
        params = _init_from(config, params, log)
    rollout = make_rollout(env, student, teacher, config.envs, config.randomize_latency,
                           teacher_memory if config.student.memory_targets else None, config.teacher_noise)  # fmt: skip
    for r in range(config.rounds):
        key, k_roll, k_fit = jax.random.split(key, 3)
        if r < start:  # the keys of a saved round are drawn again, so a resumed run matches
            continue
        t0 = time.perf_counter()
        beta = config.beta * config.beta_decay**r
        pending = _pending_samples(run_dir, config, r) if run_dir is not None and r == start else None
        if pending is not None:  # the last call was cut off in this round's fit: the same samples
            x, y, mask, metrics = pending
            log({"resumed_round_samples": r})
        else:
            x, y, mask, metrics = run_round(rollout, params, teacher_state, beta, config.steps, k_roll,
                                            record_every=config.record_every)  # fmt: skip
            if run_dir is not None:
                _save_samples(run_dir, config, r, x, y, mask, metrics)
        loss_before, memory_before = sample_losses(params, x, y, mask)  # on the states this student (mix) visited
        xs.append(x)
        ys.append(y)
        ms.append(mask)
        seqs = mask is not None
        progress = run_dir / "rounds" / f"{r:03d}.fit" if run_dir is not None else None
        t_fit = time.perf_counter()
        curve = [None] * config.epochs  # the epochs' losses (None: fitted by an earlier call, cut off)
        params, loss = fit(params, np.concatenate(xs), np.concatenate(ys), config, k_fit,
                           np.concatenate(ms) if seqs else None, progress,
                           on_epoch=curve.__setitem__)  # fmt: skip
        samples = int(sum(a.sum() for a in ms)) if seqs else int(sum(len(a) for a in xs))
        drove, won = metrics["teacher_drove"], metrics["success"]
        row = {"round": r, "beta": beta, "samples": samples, "loss_before": loss_before,
               "train_loss": loss, "success": float(won.mean()), "teacher_driven": int(drove.sum()),
               "success_teacher_driven": float(won[drove].mean()) if drove.any() else None,
               "success_student_driven": float(won[~drove].mean()) if (~drove).any() else None,
               "seconds": (t_end := time.perf_counter()) - t0, "fit_seconds": t_end - t_fit,
               "epoch_losses": curve}  # fmt: skip
        if memory_before is not None:  # the memory head's MSE on this round's samples before and after its fit
            row["memory_loss_before"] = memory_before
            row["memory_loss"] = memory_loss(params, x, y, mask)
        history.append(row)
        if run_dir is not None:
            _save_round(run_dir, config, r, params, history)
            shutil.rmtree(progress, ignore_errors=True)  # the round's student is saved: its fit is done
        log(row)
    return student, params, history


def _check_teacher_memory(config: StudentConfig, teacher_memory, teacher_state) -> None:
    """A student with memory_targets needs a teacher memory of that many values a step."""
    if not config.memory_targets:
        return
    if teacher_memory is None:
        raise ValueError(f"the student predicts {config.memory_targets} teacher-memory targets (memory_targets) but "
                         "the teacher has no memory to give (teacher_memory; the heuristic's is "
                         "heuristic.memory_features): set memory_targets 0")  # fmt: skip
    shape = jax.eval_shape(teacher_memory, teacher_state).shape
    if shape != (config.memory_targets,):
        raise ValueError(f"the teacher's memory has shape {list(shape)}, the student's memory_targets is "
                         f"{config.memory_targets}")  # fmt: skip


def evaluate(rollout: Rollout, params, teacher_state, steps: int, key, drive_teacher: bool) -> dict:
    """Success and Chamfer of the student (or the teacher) on the episodes of `rollout`
    (`make_rollout`; one compile serves both, on the same scenes for the same key)."""
    *_, m = run_round(rollout, params, teacher_state, 1.0 if drive_teacher else 0.0, steps, key, record=False)
    return episode_summary(m, rollout.objects)


def episode_summary(metrics: dict, objects: tuple[str, ...]) -> dict:
    """`rollout.summarise` of an evaluation's final `metrics` ({name: [B]}) over all its episodes and
    per target object (`objects`, which `target` indexes)."""
    res = episode_results(metrics, metrics["target"])
    target = res.target
    if target.size and not 0 <= target.min() <= target.max() < len(objects):
        raise ValueError(f"episode targets {sorted(set(target.tolist()))} do not index the bin's {len(objects)} "
                         f"objects {list(objects)}")  # fmt: skip
    out = summarise(res, np.ones(len(target), bool))
    out["objects"] = [{"object": name, **summarise(res, target == i)} for i, name in enumerate(objects)
                      if (target == i).any()]  # fmt: skip
    return out


# ----------------------------------------------------------------------------- export


def taxel_order() -> list[str]:
    """The vendor's taxel order as `patch[row,col]` names (1062)."""
    from tactful_jax.assets import mjcf_path

    layout = hand_lib.load_taxel_layout(mjcf_path("rh56_taxels.csv"))
    names = [p.name for p in hand_lib.vendor_patches()]
    return [f"{names[p]}[{r},{c}]" for p, r, c in zip(layout.patch, layout.row, layout.col, strict=True)]


def export(path, env: BinSearchEnv, student: Student, params, provenance: dict | None = None) -> Path:
    """Write the NumPy artefact (see `tactful_jax.deploy.student`)."""
    cfg = env.config
    b: BinSpec = cfg.scene.bin
    full_scale = float(tx.nominal_sensor_params().full_scale_n)
    config = {
        "frames": student.config.frames,
        "frame_offsets": list(student.config.offsets),
        "workspace_lower": [float(v) for v in student.workspace_lower],
        "workspace_upper": [float(v) for v in student.workspace_upper],
        "hand_ranges": [list(map(float, r)) for r in hand_lib.ACTUATOR_RANGES],
        "hand_target_ranges": [
            [float(lo), float(hi)] for lo, hi in zip(env.scene.actuator_lower, env.scene.actuator_upper, strict=True)
        ],
        "action_scale": [cfg.scene.max_translation_m, cfg.scene.max_rotation_rad, cfg.scene.max_hand_rad],
        "control_dt_s": cfg.scene.control_dt_s,
        "cloud_capacity": student.capacity,
        "novelty_m": cfg.novelty_m,
        "threshold_counts": cfg.taxels.active_threshold_n / full_scale * tx.FULL_SCALE_COUNTS,
        "bin": {
            "center_m": list(b.center_m),
            "inner_half_m": list(b.inner_half_m),
            "wall_height_m": b.wall_height_m,
            "wall_thickness_m": b.wall_thickness_m,
        },  # fmt: skip
        "bin_margin_m": student.config.bin_margin_m,
        "taxel_order": taxel_order(),
        "observation": "p 9, j 6, h 6, raw taxel frame 1062 / 4095, cloud features 2F + 7 (deploy/student.py)",
        "provenance": provenance or {},
        "guard": student.guard,
    }
    seq = recurrent(params)
    layers = [(np.asarray(p["w"]), np.asarray(p["b"])) for p in (params["layers"] if seq else params)]
    gru = {k: np.asarray(v) for k, v in params["gru"].items()} if seq else None
    return np_student.save_artefact(path, config, layers, student.rff_w, student.rff_b, gru)


__all__ = ["DistillConfig", "GuardConfig", "Rollout", "Student", "StudentConfig", "act", "apply", "apply_sequence",
           "cloud_features", "distill", "evaluate", "export", "gru_cell", "hardware_frame", "imitation_loss",
           "guard", "guard_constants", "init_params", "make_student", "memory_loss", "run_round", "sample_losses",
           "with_guard"]  # fmt: skip
