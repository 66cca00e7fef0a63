"""Training and evaluation of the completion model (encoder + diffusion denoiser).

The training step is one jitted function of a typed `TrainState`: draw a batch of partial views
on device, normalise, take an AdamW step on the v-prediction loss, update the EMA weights (the
ones used for sampling and shipped). `train_steps` scans several steps per call. File I/O
(checkpoints, logs) belongs to the caller (the CLI); `state` holds everything needed to resume
exactly.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from tactful_jax.geometry import chamfer_distance
from tactful_jax.perception.data import ObjectBank, ViewConfig, make_object_bank, sample_view, sample_views
from tactful_jax.perception.diffusion import complete, diffusion_loss
from tactful_jax.perception.networks import CompletionModel, NetworkConfig, normalise
from tactful_jax.sim.objects import HELD_OUT_OBJECTS, PAPER_OBJECTS, check_object_names


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """Everything that defines a completion model and its training run."""

    network: NetworkConfig = NetworkConfig()
    views: ViewConfig = ViewConfig()
    train_objects: tuple[str, ...] = PAPER_OBJECTS
    """Objects the completion model is trained on; the others stay held out."""
    eval_objects: tuple[str, ...] = PAPER_OBJECTS + HELD_OUT_OBJECTS
    batch_size: int = 64
    steps: int = 20000
    learning_rate: float = 1e-3
    warmup_steps: int = 500
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    seed: int = 0
    loop_sampler_steps: int = 4
    """DDIM steps of the in-loop sampler."""
    eval_sampler_steps: int = 64
    """DDIM steps of the evaluation sampler."""
    completion_points: int = 1024
    """Points in a completed cloud."""
    init_from: str = ""
    """Fine-tune: start from these weights (a shipped name such as "default", or a weights or run
    folder) instead of fresh parameters; the optimiser, schedule and step start afresh. The
    network and cloud sizes must be the same as theirs."""

    def __post_init__(self):
        check_object_names(self.train_objects)
        check_object_names(self.eval_objects)
        if self.batch_size < 1 or self.steps < 1 or self.warmup_steps < 0:
            raise ValueError("batch_size and steps must be >= 1, warmup_steps >= 0")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.loop_sampler_steps < 1 or self.eval_sampler_steps < 1 or self.completion_points < 1:
            raise ValueError("sampler steps and completion_points must be >= 1")


@struct.dataclass
class TrainState:
    params: dict
    ema_params: dict
    opt_state: optax.OptState
    step: jax.Array  # [] int32
    key: jax.Array


def make_optimizer(config: PerceptionConfig) -> optax.GradientTransformation:
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, config.learning_rate, max(config.warmup_steps, 1), max(config.steps, config.warmup_steps + 1)
    )
    return optax.chain(
        optax.clip_by_global_norm(config.grad_clip),
        optax.adamw(schedule, weight_decay=config.weight_decay),
    )


def init_params(config: PerceptionConfig, key: jax.Array) -> dict:
    """Fresh encoder + denoiser parameters for this config's sizes."""
    n, g = config.views.partial_points, config.views.gt_points
    dummy = (jnp.zeros((1, n, 3)), jnp.ones((1, n), bool), jnp.zeros((1, g, 3)), jnp.zeros(1))
    return CompletionModel(config.network).init(key, *dummy)


def init_state(config: PerceptionConfig, key: jax.Array | None = None, params: dict | None = None) -> TrainState:
    """A step-0 state: fresh parameters, or `params` (fine-tuning; see `initial_params`)."""
    key = jax.random.PRNGKey(config.seed) if key is None else key
    k_init, k_next = jax.random.split(key)
    params = init_params(config, k_init) if params is None else params
    opt_state = make_optimizer(config).init(params)
    return TrainState(params, params, opt_state, jnp.zeros((), jnp.int32), k_next)


def initial_params(config: PerceptionConfig) -> dict | None:
    """The parameters `config.init_from` names (None when it is empty), checked against the
    config: a different network or cloud size is a `ValueError` naming the fields."""
    if not config.init_from:
        return None
    from tactful_jax.perception.pretrained import available, load_run_or_weights, weights_path

    path = weights_path(config.init_from) if config.init_from in available() else config.init_from
    source, params = load_run_or_weights(path)
    sizes = lambda c: {"network": c.network, "views.partial_points": c.views.partial_points,  # noqa: E731
                       "views.gt_points": c.views.gt_points}  # fmt: skip
    ours, theirs = sizes(config), sizes(source)
    differ = [f"{k}: {ours[k]} here, {theirs[k]} in {path}" for k in ours if ours[k] != theirs[k]]
    if differ:
        raise ValueError(f"init_from {config.init_from!r} does not fit this config: " + "; ".join(differ))
    return params


def training_batch(config: PerceptionConfig, bank: ObjectBank, key: jax.Array):
    """Normalised (partial, mask, target) for one batch: the target uses the partial's centre."""
    views = sample_views(key, bank, config.views, config.batch_size)
    x, centre = normalise(views.points, views.mask, config.network.scale_m)
    target = (views.gt - centre[:, None]) / config.network.scale_m
    return x, views.mask, target


def make_train_step(config: PerceptionConfig, bank: ObjectBank | None = None):
    """A jitted `(state, num_steps) -> (state, mean loss)` running `num_steps` updates in a scan."""
    bank = bank if bank is not None else make_object_bank(config.train_objects, config.views.spacing_m)
    model = CompletionModel(config.network)
    optimizer = make_optimizer(config)

    def one(state: TrainState, _):
        k_data, k_loss, k_next = jax.random.split(state.key, 3)
        x, mask, target = training_batch(config, bank, k_data)
        loss, grads = jax.value_and_grad(lambda p: diffusion_loss(model, p, k_loss, x, mask, target))(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = optax.incremental_update(params, state.ema_params, 1.0 - config.ema_decay)
        return TrainState(params, ema, opt_state, state.step + 1, k_next), loss

    def run(state: TrainState, num_steps: int):
        state, losses = jax.lax.scan(one, state, None, length=num_steps)
        return state, jnp.mean(losses)

    return jax.jit(run, static_argnums=1)


def evaluate(
    config: PerceptionConfig,
    params,
    key: jax.Array,
    objects: tuple[str, ...] | None = None,
    views_per_object: int = 64,
    sampler_steps: int | None = None,
    coverage: tuple[float, float] | None = None,
    chunk: int = 256,
) -> dict[str, dict[str, float]]:
    """Completion and raw Chamfer against the truth on fresh (held-out) views, per object.

    Views are drawn as in training, or with their coverage uniform in `coverage` when it is given
    (so models trained on different coverage ranges are compared on the same views).
    Returns {object: {"completion_chamfer_m", "raw_chamfer_m", "completion_std_m", "raw_std_m"}}.
    """
    objects = tuple(objects or config.eval_objects)
    views_cfg = config.views
    if coverage is not None:
        views_cfg = dataclasses.replace(views_cfg, coverage=tuple(coverage), coverage_log_uniform=False)
    bank = make_object_bank(objects, views_cfg.spacing_m)
    steps = sampler_steps or config.eval_sampler_steps

    @jax.jit
    def run(key, obj):
        k_view, k_sample = jax.random.split(key)
        views = jax.vmap(lambda k: sample_view(k, bank, views_cfg, obj))(jax.random.split(k_view, chunk))
        done = complete(config.network, params, k_sample, views.points, views.mask, config.completion_points, steps)
        cd = jax.vmap(lambda c, g: chamfer_distance(c, g).total)(done, views.gt)
        raw = jax.vmap(lambda p, m, g: chamfer_distance(p, g, m).total)(views.points, views.mask, views.gt)
        return cd, raw

    out = {}
    for i, name in enumerate(objects):
        cds, raws = [], []
        for j in range((views_per_object + chunk - 1) // chunk):
            cd, raw = run(jax.random.fold_in(key, i * 1000 + j), jnp.int32(i))
            cds.append(cd)
            raws.append(raw)
        cd = jnp.concatenate(cds)[:views_per_object]
        raw = jnp.concatenate(raws)[:views_per_object]
        out[name] = {
            "completion_chamfer_m": float(jnp.mean(cd)),
            "completion_std_m": float(jnp.std(cd)),
            "raw_chamfer_m": float(jnp.mean(raw)),
            "raw_std_m": float(jnp.std(raw)),
        }
    return out
