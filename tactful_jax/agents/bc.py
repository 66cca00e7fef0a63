"""Behaviour cloning: regress expert actions with the PPO actor and its observation normaliser.

The paper's L_BC (MSE between the actor's deterministic action tanh(mean) and the expert's).
The same `make_policy_networks` factory and the same running-statistics normaliser (over the
privileged observation, whose prefix is the policy's) as PPO, so `BCResult.params["actor"]` and
`BCResult.normalizer` initialise the PPO actor directly.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.training.acme import running_statistics
from flax import struct

from tactful_jax.agents import losses
from tactful_jax.agents.ppo import add_to_normalizer, init_normalizer, normalize_observations
from tactful_jax.agents.rollout import Demos
from tactful_jax.networks import PolicyConfig, PolicyNetworks


@dataclasses.dataclass(frozen=True)
class BCConfig:
    policy: PolicyConfig = PolicyConfig()
    epochs: int = 20
    batch_size: int = 256
    learning_rate: float = 3e-4
    weight_decay: float = 1e-4
    validation_fraction: float = 0.1
    seed: int = 0
    target_max: float = 1.0
    """The expert actions are fit clipped to +-target_max (both losses are against the clipped ones; 1: as
    given). The actor's mean action is tanh of its network's output, which reaches +-1 only at infinity:
    a command at the bound (the heuristic's are, in a third of their entries) drives that output without
    limit. Below 1 the output the fit wants is finite, atanh(target_max) (2.1 at 0.97). Measured (README,
    CPU, 09d19dd): the heuristic's BC'd actor does not saturate (pre-tanh means 0.8 on average at 1), and
    0.97 left its KL after one PPO step at lr 1e-4 as it was (0.023 against 0.021). No config sets it."""
    dagger_rounds: int = 0
    """DAgger rounds after the fit on the demonstrations (`agents.dagger`; 0: the paper's BC alone). Each
    rolls out `demo_envs` scenes for `demo_steps`, a scene driven by the expert with probability
    dagger_beta ** r in round r and by the last fit's actor otherwise, the expert labelling every step;
    BC is then fitted afresh on the demonstrations and every round's samples (`tactful pretrain-bc`)."""
    dagger_beta: float = 0.5
    """The expert's share of DAgger's scenes in round 1 (round r: dagger_beta ** r)."""
    dagger_warm_start: bool = False
    """Fit round r's BC from the last fit (its actor, and its normaliser kept as it is) for
    `dagger_warm_epochs` on all the data, instead of afresh for `epochs` (False, classic DAgger). A
    fresh fit's time grows with the data (the first DAgger run's fit 1, 198 k samples, 20 epochs: ~100 s
    on an H200, README); a warm one's is warm_epochs / epochs of that. The normaliser stays the first
    fit's, the demonstrations' statistics: a new one would move the fitted actor's inputs under it."""
    dagger_warm_epochs: int = 5
    """Epochs of a warm-started DAgger refit (`dagger_warm_start`)."""

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1 or not 0.0 <= self.validation_fraction < 1.0:
            raise ValueError("epochs and batch_size must be >= 1, validation_fraction in [0, 1)")
        if not 0.0 < self.target_max <= 1.0:
            raise ValueError(f"target_max must lie in (0, 1], got {self.target_max}")
        if self.dagger_rounds < 0 or not 0.0 <= self.dagger_beta <= 1.0:
            raise ValueError(f"dagger_rounds must be >= 0 and dagger_beta in [0, 1], got {self.dagger_rounds}, "
                             f"{self.dagger_beta}")  # fmt: skip
        if self.dagger_warm_epochs < 1:
            raise ValueError(f"dagger_warm_epochs must be >= 1, got {self.dagger_warm_epochs}")


@struct.dataclass
class BCResult:
    params: dict  # {"actor": ..., "critic": ...} (critic untouched, freshly initialised)
    normalizer: running_statistics.RunningStatisticsState
    train_loss: jax.Array  # [epochs]
    val_loss: jax.Array  # [epochs]


CHUNK = 4096  # rows a step of the normaliser's pass and of the validation loss (bounded memory)


def _chunks(index: jax.Array, size: int) -> tuple[jax.Array, jax.Array]:
    """`index` [n] padded to whole chunks: indices [c, size] and their weights (0 = padding)."""
    n = index.shape[0]
    pad = -n % size
    idx = jnp.concatenate([index, jnp.zeros(pad, index.dtype)]).reshape(-1, size)
    return idx, (jnp.arange(n + pad) < n).astype(jnp.float32).reshape(-1, size)


def validation_split(n: int, fraction: float, seed: int) -> tuple[jax.Array, jax.Array]:
    """(validation indices, training indices) of n samples: sample i is held out when a uniform draw
    keyed by (seed, i) falls under `fraction`. The draw of a sample depends on its index alone, so
    samples appended after the first n (DAgger's rounds after the demonstrations) never move an
    earlier one between the sets: a later fit's validation loss is measured on samples no earlier fit
    trained on, and its demonstrations' share is the same samples as the first fit's."""
    key = jax.random.PRNGKey(seed)
    held = jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i)))(jnp.arange(n)) < fraction
    return jnp.nonzero(held)[0], jnp.nonzero(~held)[0]


def actor_policy(networks: PolicyNetworks, actor: dict, normalizer: running_statistics.RunningStatisticsState,
                 clip: float | None = None):  # fmt: skip
    """The BC'd actor as a rollout policy `(state, obs_state, key) -> (action, state)`: its deterministic
    action on the policy observation, normalised (and clipped) as BC fitted it (the normaliser is the
    privileged observation's, whose prefix the policy's is)."""
    n_policy = networks.policy_obs_size

    def policy(s, obs, key):
        priv = jnp.concatenate([obs, jnp.zeros((*obs.shape[:-1], networks.critic_obs_size - obs.shape[-1]))], -1)
        return networks.mode({"actor": actor}, normalize_observations(priv, normalizer, clip)[..., :n_policy]), s

    return policy


def _sample_errors(predict, rows, actor, data, actions, chunks) -> jax.Array:
    """||predict(actor, rows) - a||^2 of the samples `chunks` (`_chunks`: indices and 0/1 weights), a
    chunk at a time (bounded memory): [chunks, size], 0 at the padding."""
    return jax.lax.map(lambda c: jnp.sum((predict(actor, rows(data, c[0])) - actions[c[0]]) ** 2, axis=-1) * c[1],
                       chunks)  # fmt: skip


def _squared_error(predict, rows, actor, data, actions, chunks) -> jax.Array:
    """The sum of `_sample_errors`."""
    return jnp.sum(_sample_errors(predict, rows, actor, data, actions, chunks))


def sample_errors(networks: PolicyNetworks, actor: dict, normalizer: running_statistics.RunningStatisticsState,
                  demos: Demos, clip: float | None = None, target_max: float = 1.0,
                  index: jax.Array | None = None) -> np.ndarray:  # fmt: skip
    """Each sample's squared action error [n] of an actor on `demos` (or on those at `index`; their
    windows are still read from all of `demos`), against the expert actions clipped to +-target_max as
    BC fits them: one compiled pass, a chunk of `CHUNK` rows at a time."""
    index = jnp.arange(len(demos.t)) if index is None else jnp.asarray(index)
    n = index.shape[0]
    if n == 0:
        raise ValueError("no samples to score")
    data, actions = jax.device_put(demos), jnp.clip(jnp.asarray(demos.action), -target_max, target_max)
    n_policy = networks.policy_obs_size

    @jax.jit
    def errors(actor, normalizer, data, actions, chunks):
        def predict(actor, o):
            return networks.mode({"actor": actor}, normalize_observations(o, normalizer, clip)[..., :n_policy])

        return _sample_errors(predict, Demos.rows, actor, data, actions, chunks)

    return np.asarray(errors(actor, normalizer, data, actions, _chunks(index, min(CHUNK, n)))).reshape(-1)[:n]


def imitation_loss(networks: PolicyNetworks, actor: dict, normalizer: running_statistics.RunningStatisticsState,
                   demos: Demos, clip: float | None = None, target_max: float = 1.0) -> float:  # fmt: skip
    """L_BC of an actor on every sample of `demos` (the mean of `sample_errors`): how far it is from
    the expert on those states."""
    return float(np.mean(sample_errors(networks, actor, normalizer, demos, clip, target_max), dtype=np.float64))


def validation_loss_by_part(networks: PolicyNetworks, fit: BCResult, demos: Demos, sizes: list[int],
                            config: BCConfig) -> list[float | None]:  # fmt: skip
    """A fit's L_BC on its validation samples (`validation_split`) within each part of `demos`, the
    parts being its first sizes[0] samples, the next sizes[1], ... (DAgger: the demonstrations, then
    each round's, the learner's states): [one per part] (None where a part has none held out). Their
    mean weighted by the held-out counts is the fit's validation loss. One pass over the held-out samples."""
    if sum(sizes) != len(demos.t):
        raise ValueError(f"parts of {sizes} samples ({sum(sizes)}) do not make up the {len(demos.t)} given")
    val = np.asarray(validation_split(len(demos.t), config.validation_fraction, config.seed)[0])
    if val.size == 0:
        return [None] * len(sizes)
    err = sample_errors(networks, fit.params["actor"], fit.normalizer, demos, config.policy.obs_clip,
                        config.target_max, val)  # fmt: skip
    part = np.searchsorted(np.cumsum(sizes), val, side="right")  # the part each held-out sample is in
    return [float(np.mean(err[part == i], dtype=np.float64)) if np.any(part == i) else None for i in range(len(sizes))]


def train_bc(networks: PolicyNetworks, obs: jax.Array | Demos, actions: jax.Array, config: BCConfig,
             on_epoch=None, init: BCResult | None = None, epochs: int | None = None) -> BCResult:  # fmt: skip
    """Fit the actor to (privileged obs [N, P], expert actions [N, A]) with minibatch AdamW.

    `obs` is the observations themselves or the `Demos` that rebuild them (`Demos.rows`, a
    minibatch at a time on the device: the paper's 256 x 2000 demonstration steps take 4.4 GB so
    and would take 44 GB as windows). The normaliser and the validation loss pass over the data in
    chunks of `CHUNK` rows. `on_epoch(epoch, train loss, validation loss)` after each epoch (floats:
    a progress bar; it waits for the epoch). The validation samples are `validation_split`'s.

    With `init` (an earlier fit) the actor starts from its actor and keeps its normaliser (not
    recomputed); `epochs` (default `config.epochs`) sets the fit's length and its learning-rate decay."""
    if isinstance(obs, Demos):
        data, rows, shape = jax.device_put(obs), Demos.rows, (len(obs.t), obs.window_size)
        if obs.obs.ndim != 2 or not (len(obs.obs) == len(obs.extra) == len(obs.episode) == len(obs.t)):
            raise ValueError(f"Demos fields disagree: obs {obs.obs.shape}, extra {obs.extra.shape}, "
                             f"episode {obs.episode.shape}, t {obs.t.shape}")  # fmt: skip
    else:
        data, rows, shape = jnp.asarray(obs), lambda d, i: d[i], jnp.shape(obs)
    if len(shape) != 2 or actions.ndim != 2 or shape[0] != actions.shape[0]:
        raise ValueError(f"BC wants obs [N, P] and actions [N, A] with the same N, got {shape}, {actions.shape}")
    if shape[1] != networks.critic_obs_size or actions.shape[1] != networks.actor.action_size:
        raise ValueError(
            f"BC data sizes {shape[1]}, {actions.shape[1]} do not match the networks "
            f"({networks.critic_obs_size} privileged obs, {networks.actor.action_size} actions)"
        )
    actions = jnp.asarray(actions)
    if jnp.max(jnp.abs(actions)) > 1.0:
        raise ValueError("expert actions must lie in [-1, 1] (the env's action range)")
    actions = jnp.clip(actions, -config.target_max, config.target_max)
    epochs = config.epochs if epochs is None else epochs
    if epochs < 1:
        raise ValueError(f"BC needs epochs >= 1, got {epochs}")
    key = jax.random.PRNGKey(config.seed)
    _, k_init, k_train = jax.random.split(key, 3)
    n = shape[0]
    val_idx, train_idx = validation_split(n, config.validation_fraction, config.seed)
    n_val, n_train = val_idx.shape[0], train_idx.shape[0]
    if n_train == 0:
        raise ValueError(f"BC has no training samples ({n} samples, validation_fraction {config.validation_fraction})")
    batch = min(config.batch_size, n_train)
    steps_per_epoch = max(n_train // batch, 1)
    n_policy, clip = networks.policy_obs_size, config.policy.obs_clip
    params = networks.init(k_init)
    if init is not None:
        params = {**params, "actor": init.params["actor"]}
    opt = optax.adamw(
        optax.cosine_decay_schedule(config.learning_rate, epochs * steps_per_epoch),
        weight_decay=config.weight_decay,
    )
    opt_state = opt.init(params["actor"])

    @jax.jit
    def normalizer_of(data, chunks):
        def add(state, c):
            return add_to_normalizer(state, rows(data, c[0]), config.policy, weights=c[1]), None

        return jax.lax.scan(add, init_normalizer(shape[1]), chunks)[0]

    normalizer = normalizer_of(data, _chunks(train_idx, min(CHUNK, n_train))) if init is None else init.normalizer

    def predict(actor, o):
        return networks.mode({"actor": actor}, normalize_observations(o, normalizer, clip)[..., :n_policy])

    def loss(actor, o, a):
        return losses.bc_loss(predict(actor, o), a)

    def val_loss(actor, data, actions, chunks):  # L_BC over the validation samples, a chunk at a time
        return _squared_error(predict, rows, actor, data, actions, chunks) / n_val

    val_chunks = _chunks(val_idx, min(CHUNK, max(n_val, 1)))

    @jax.jit
    def epoch(carry, k, data, actions):
        actor, opt_state = carry
        idx = train_idx[jax.random.permutation(k, n_train)[: steps_per_epoch * batch]].reshape(steps_per_epoch, batch)

        def step(c, i):
            actor, s = c
            value, g = jax.value_and_grad(loss)(actor, rows(data, i), actions[i])
            u, s = opt.update(g, s, actor)
            return (optax.apply_updates(actor, u), s), value

        (actor, opt_state), values = jax.lax.scan(step, (actor, opt_state), idx)
        val = val_loss(actor, data, actions, val_chunks) if n_val else jnp.mean(values)
        return (actor, opt_state), (jnp.mean(values), val)

    actor = params["actor"]
    train_losses, val_losses = [], []
    for i, k in enumerate(jax.random.split(k_train, epochs)):
        (actor, opt_state), (tl, vl) = epoch((actor, opt_state), k, data, actions)
        train_losses.append(tl)
        val_losses.append(vl)
        if on_epoch is not None:
            on_epoch(i, float(tl), float(vl))
    return BCResult({**params, "actor": actor}, normalizer, jnp.stack(train_losses), jnp.stack(val_losses))
