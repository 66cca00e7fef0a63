"""The in-loop sampler, distilled: a k-step (default one-step) student of the many-step DDIM.

Few-step DDIM on the completion model is fast but poor (its 4-step clouds score ~3x the 64-step
Chamfer), and the many-step sampler is far too slow for the RL loop. Knowledge distillation
(Luhman & Luhman 2021) closes the gap: deterministic DDIM is a function noise -> cloud, so a
student can regress it. Here:

- A fixed bank of teacher pairs is drawn once: a partial view's encoder features (the encoder is
  frozen, so they are computed once, not at every training step), its normalised truth, the
  noise z [G, 3] and the teacher's `teacher_steps` DDIM sample x0(z) from that noise.
- The student is the completion model's own denoiser, initialised from the teacher, run for
  `student_steps` DDIM steps from the same z (the whole chain is differentiated). Its loss is the
  mean squared error to x0(z) (point i of the student's cloud to point i of the teacher's) plus
  `chamfer_weight` x Chamfer-L2 to the truth, so it is pulled onto the surface as well as onto the
  teacher.
- The encoder is the teacher's, frozen (the policy's c_t does not change); only the denoiser
  trains. The student's parameters are the denoiser subtree; `merge` puts them into the
  teacher's tree, so `complete(network, merge(teacher, student), ..., steps=student_steps)` is the
  in-loop sampler.

As everywhere in perception, clouds are in the normalised frame (`networks.normalise`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from tactful_jax.geometry import chamfer_distance
from tactful_jax.perception import train
from tactful_jax.perception.data import ObjectBank, make_object_bank, sample_views
from tactful_jax.perception.diffusion import ddim_from
from tactful_jax.perception.networks import CompletionModel, check_denoiser_dtype, normalise
from tactful_jax.perception.train import PerceptionConfig


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """A distilled in-loop sampler and its training run."""

    student_steps: int = 1
    """DDIM steps of the distilled sampler (the chain trained end to end)."""
    teacher_steps: int = 64
    """DDIM steps of the teacher whose samples are regressed."""
    pairs: int = 32768
    """Teacher (view, noise, sample) pairs drawn once before training."""
    pair_chunk: int = 1024
    """Pairs drawn per teacher call (bounds the teacher's memory)."""
    batch_size: int = 128
    steps: int = 4000
    learning_rate: float = 3e-4
    warmup_steps: int = 200
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    ema_decay: float = 0.995
    chamfer_weight: float = 1.0
    """Weight of the Chamfer-to-truth term next to the teacher regression (0: pure distillation)."""
    seed: int = 1
    denoiser_dtype: str = "float32"
    """Compute dtype of the student when it runs in the env (see `NetworkConfig.denoiser_dtype`)."""

    def __post_init__(self):
        check_denoiser_dtype(self.denoiser_dtype)
        if self.student_steps < 1 or self.teacher_steps < 1:
            raise ValueError("student_steps and teacher_steps must be >= 1")
        if self.pairs < 1 or self.pair_chunk < 1 or self.batch_size < 1 or self.steps < 1:
            raise ValueError("pairs, pair_chunk, batch_size and steps must be >= 1")
        if self.pairs % self.pair_chunk:
            raise ValueError(f"pairs ({self.pairs}) must be a multiple of pair_chunk ({self.pair_chunk})")
        if self.batch_size > self.pairs:
            raise ValueError(f"batch_size ({self.batch_size}) exceeds pairs ({self.pairs})")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.chamfer_weight < 0:
            raise ValueError(f"chamfer_weight must be >= 0, got {self.chamfer_weight}")


@struct.dataclass
class TeacherPairs:
    features: jax.Array  # [P, C] the frozen encoder's features of the normalised partial views
    truth: jax.Array  # [P, G, 3] normalised dense truth
    noise: jax.Array  # [P, G, 3]
    sample: jax.Array  # [P, G, 3] the teacher's DDIM sample from `noise`


@struct.dataclass
class SamplerState:
    params: dict  # the student's denoiser subtree {"params": {"denoiser": ...}}
    ema_params: dict
    opt_state: optax.OptState
    step: jax.Array
    key: jax.Array


def student_subtree(params: dict) -> dict:
    """The denoiser part of a completion model's parameters (what the student trains)."""
    return {"params": {"denoiser": params["params"]["denoiser"]}}


def merge(teacher: dict, student: dict) -> dict:
    """The teacher's tree with its denoiser replaced by the student's: `complete` runs it."""
    if set(student) != {"params"} or set(student["params"]) != {"denoiser"}:
        raise ValueError(f"student parameters must be {{'params': {{'denoiser': ...}}}}, got keys {list(student)}")
    return {"params": {**teacher["params"], "denoiser": student["params"]["denoiser"]}}


def teacher_pairs(
    perception: PerceptionConfig, teacher: dict, config: SamplerConfig, key: jax.Array, bank: ObjectBank | None = None
) -> TeacherPairs:
    """Draw `config.pairs` partial views of the training objects and the teacher's samples."""
    bank = bank if bank is not None else make_object_bank(perception.train_objects, perception.views.spacing_m)
    model = CompletionModel(perception.network)
    g = perception.completion_points

    def chunk(teacher, k):
        k_view, k_noise = jax.random.split(k)
        views = sample_views(k_view, bank, perception.views, config.pair_chunk)
        x, centre = normalise(views.points, views.mask, perception.network.scale_m)
        truth = (views.gt - centre[:, None]) / perception.network.scale_m
        features = model.apply(teacher, x, views.mask, method=CompletionModel.encode)
        z = jax.random.normal(k_noise, (config.pair_chunk, g, 3))
        sample = ddim_from(model, teacher, z, features, config.teacher_steps)
        return TeacherPairs(features, truth, z, sample)

    keys = jax.random.split(key, config.pairs // config.pair_chunk)
    out = jax.jit(lambda t, ks: jax.lax.map(lambda k: chunk(t, k), ks))(teacher, keys)
    return jax.tree.map(lambda a: a.reshape(config.pairs, *a.shape[2:]), out)


def distill_loss(perception: PerceptionConfig, config: SamplerConfig, teacher: dict, student: dict, batch):
    """(total, (regression, chamfer)) of the student's `student_steps` chain on a batch of pairs."""
    model = CompletionModel(perception.network)
    params = merge(jax.lax.stop_gradient(teacher), student)
    out = ddim_from(model, params, batch.noise, batch.features, config.student_steps)
    regression = jnp.mean((out - batch.sample) ** 2)
    chamfer = jnp.mean(jax.vmap(lambda a, b: chamfer_distance(a, b).total)(out, batch.truth))
    return regression + config.chamfer_weight * chamfer, (regression, chamfer)


def make_optimizer(config: SamplerConfig) -> optax.GradientTransformation:
    """The completion model's optimiser (warm-up, cosine decay, clipped AdamW) with this config's
    learning rate, schedule, decay and clipping."""
    return train.make_optimizer(config)


def init_state(config: SamplerConfig, teacher: dict) -> SamplerState:
    """The student starts as the teacher's denoiser (its one-step sample is the teacher's)."""
    params = student_subtree(teacher)
    opt_state = make_optimizer(config).init(params)
    return SamplerState(params, params, opt_state, jnp.zeros((), jnp.int32), jax.random.PRNGKey(config.seed))


def load_run(run, teacher: dict) -> tuple[SamplerConfig, int, SamplerState]:
    """(config, step, state) of the newest checkpoint of a `perception-distill` run folder."""
    from tactful_jax import checkpoints
    from tactful_jax.config_utils import build_config

    config = build_config(SamplerConfig, checkpoints.read_config(run))
    step, state = checkpoints.restore_latest(run, init_state(config, teacher))
    return config, step, state


def make_train_step(perception: PerceptionConfig, config: SamplerConfig):
    """A jitted `(state, teacher, pairs, num_steps) -> (state, [loss, regression, chamfer] means)`;
    each step's minibatch is drawn from `pairs` without replacement. Teacher and pairs are
    arguments, not closed-over constants (a GPU bank is ~1 GiB)."""
    optimizer = make_optimizer(config)

    def one(teacher, pairs, state: SamplerState):
        k_batch, k_next = jax.random.split(state.key)
        idx = jax.random.choice(k_batch, pairs.features.shape[0], (config.batch_size,), replace=False)
        batch = jax.tree.map(lambda a: a[idx], pairs)
        (loss, parts), grads = jax.value_and_grad(
            lambda p: distill_loss(perception, config, teacher, p, batch), has_aux=True
        )(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = optax.incremental_update(params, state.ema_params, 1.0 - config.ema_decay)
        return SamplerState(params, ema, opt_state, state.step + 1, k_next), jnp.stack([loss, *parts])

    def run(state: SamplerState, teacher: dict, pairs: TeacherPairs, num_steps: int):
        state, logs = jax.lax.scan(lambda s, _: one(teacher, pairs, s), state, None, length=num_steps)
        return state, jnp.mean(logs, axis=0)

    return jax.jit(run, static_argnums=3)
