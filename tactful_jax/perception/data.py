"""Training data for shape completion, generated on the fly: tactile-like partial views.

A partial view imitates what the hand's accumulated tactile cloud looks like on one object:
points on a few surface patches around random contact centres, at the taxel spacing (a 5 mm
Poisson-disk subset of the surface, as the point buffer's novelty rule leaves it), with
sensor-like noise, covering a random 20-50 % of the surface (or any range, also log-uniformly),
at a random pose in the bin.
It comes paired with the object's dense ground-truth surface at the same pose.

Everything after `make_object_bank` (NumPy, once) is a pure function of a key, so a batch is
`jax.vmap(sample_views, in_axes=(0, None, None))` and needs no disk.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tactful_jax.geometry import quat_rotate
from tactful_jax.sim.objects import check_object_names, load_object


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    """How partial views are drawn."""

    partial_points: int = 512
    """Capacity of a partial cloud (valid points are masked)."""
    gt_points: int = 1024
    """Dense ground-truth points per view."""
    spacing_m: float = 0.005
    """Taxel spacing: partial points come from a Poisson-disk subset of the surface at this radius."""
    coverage: tuple[float, float] = (0.2, 0.5)
    """Fraction of the (spacing-thinned) surface covered, drawn uniformly (or see below)."""
    coverage_log_uniform: bool = False
    """Draw the coverage log-uniformly in `coverage` (as many views at 2-5 % as at 20-50 %, say),
    for models that must also complete the sparse clouds of early exploration."""
    max_patches: int = 4
    """Contact patches per view: 1..max_patches, drawn uniformly."""
    noise_m: float = 0.001
    """Standard deviation of the Gaussian noise on partial points (per axis)."""
    position_low_m: tuple[float, float, float] = (0.35, -0.25, 0.0)
    position_high_m: tuple[float, float, float] = (0.85, 0.25, 0.1)
    """Object positions are uniform in this box (the bin, world frame)."""

    def __post_init__(self):
        lo, hi = self.coverage
        if not 0.0 < lo <= hi <= 1.0:
            raise ValueError(f"coverage must satisfy 0 < low <= high <= 1, got {self.coverage}")
        if self.partial_points < 1 or self.gt_points < 1 or self.max_patches < 1:
            raise ValueError("partial_points, gt_points and max_patches must be >= 1")
        if self.spacing_m <= 0 or self.noise_m < 0:
            raise ValueError(f"spacing_m must be > 0 and noise_m >= 0, got {self.spacing_m}, {self.noise_m}")


@struct.dataclass
class ObjectBank:
    """Library objects as padded arrays (object frames)."""

    surface: jax.Array  # [n_obj, S, 3] dense surface samples
    thinned: jax.Array  # [n_obj, P, 3] taxel-spacing subset, padded
    thinned_mask: jax.Array  # [n_obj, P] bool
    names: tuple[str, ...] = struct.field(pytree_node=False)


@struct.dataclass
class PartialView:
    """One training pair: a partial tactile-like cloud and the dense truth, both in the world frame."""

    points: jax.Array  # [N, 3]
    mask: jax.Array  # [N] bool
    gt: jax.Array  # [G, 3]
    object_index: jax.Array  # [] int32 into the bank
    coverage: jax.Array  # [] fraction of the thinned surface inside the view (before capacity)
    position: jax.Array  # [3] object origin
    quat: jax.Array  # [4] object orientation [w, x, y, z]


def poisson_disk_subset(points: np.ndarray, radius: float, seed: int = 0) -> np.ndarray:
    """Greedy Poisson-disk subset (NumPy): keep a point when it is >= radius from every kept one."""
    order = np.random.default_rng(seed).permutation(len(points))
    kept: list[int] = []
    best = np.full(len(points), np.inf)
    for i in order:
        if best[i] >= radius:
            kept.append(i)
            best = np.minimum(best, np.linalg.norm(points - points[i], axis=1))
    return points[np.sort(kept)]


def make_object_bank(names, spacing_m: float = 0.005) -> ObjectBank:
    """Load library objects into padded arrays (NumPy work, once)."""
    names = check_object_names(names)
    surface = np.stack([load_object(n).surface_points for n in names]).astype(np.float32)
    thinned = [poisson_disk_subset(s, spacing_m) for s in surface]
    cap = max(len(t) for t in thinned)
    pad = np.zeros((len(names), cap, 3), np.float32)
    mask = np.zeros((len(names), cap), bool)
    for i, t in enumerate(thinned):
        pad[i, : len(t)], mask[i, : len(t)] = t, True
    return ObjectBank(jnp.asarray(surface), jnp.asarray(pad), jnp.asarray(mask), tuple(names))


def random_quat(key: jax.Array) -> jax.Array:
    """Uniform random rotation (Shoemake), [w, x, y, z]."""
    q = jax.random.normal(key, (4,))
    return q / jnp.linalg.norm(q)


def _take_first(valid: jax.Array, order: jax.Array, capacity: int):
    """Indices of the first `capacity` valid entries in `order` (rank order), with their mask."""
    ranked_valid = valid[order]
    pos = jnp.cumsum(ranked_valid) - 1
    slot = jnp.where(ranked_valid & (pos < capacity), pos, capacity)
    idx = jnp.zeros(capacity + 1, jnp.int32).at[slot].set(order.astype(jnp.int32))[:capacity]
    filled = jnp.zeros(capacity + 1, bool).at[slot].set(True)[:capacity]
    return idx, filled


def sample_coverage(key: jax.Array, config: ViewConfig) -> jax.Array:
    """[] a view's surface fraction: uniform in `config.coverage`, or log-uniform."""
    lo, hi = config.coverage
    if config.coverage_log_uniform:
        return jnp.exp(jax.random.uniform(key, minval=np.log(lo), maxval=np.log(hi)))
    return jax.random.uniform(key, minval=lo, maxval=hi)


def sample_view(key: jax.Array, bank: ObjectBank, config: ViewConfig, object_index: jax.Array | None = None):
    """Draw one partial view of a bank object (random object unless `object_index` is given)."""
    k_obj, k_rot, k_pos, k_cov, k_np, k_centres, k_keep, k_noise, k_gt = jax.random.split(key, 9)
    n_obj = bank.surface.shape[0]
    if object_index is None:
        object_index = jax.random.randint(k_obj, (), 0, n_obj)
    object_index = jnp.asarray(object_index, jnp.int32)
    thin, thin_mask = bank.thinned[object_index], bank.thinned_mask[object_index]
    n_thin = jnp.sum(thin_mask)
    # Patches: contact centres on the surface; the view is the `coverage` fraction of thinned
    # points nearest to any centre (a union of discs grown together until the area is reached).
    n_patches = jax.random.randint(k_np, (), 1, config.max_patches + 1)
    centre_idx = jax.random.choice(k_centres, thin.shape[0], (config.max_patches,), p=thin_mask / n_thin)
    centres = thin[centre_idx]
    d = jnp.linalg.norm(thin[:, None] - centres[None], axis=-1)
    d = jnp.where(jnp.arange(config.max_patches)[None] < n_patches, d, jnp.inf).min(axis=1)
    d = jnp.where(thin_mask, d, jnp.inf)
    coverage = sample_coverage(k_cov, config)
    n_view = jnp.maximum(jnp.round(coverage * n_thin).astype(jnp.int32), 1)
    rank = jnp.argsort(d)
    in_view = jnp.zeros(thin.shape[0], bool).at[rank].set(jnp.arange(thin.shape[0]) < n_view)
    # Capacity: keep a random subset when the view has more points than the cloud holds.
    order = jax.random.permutation(k_keep, thin.shape[0])
    idx, mask = _take_first(in_view, order, config.partial_points)
    quat = random_quat(k_rot)
    pos = jax.random.uniform(k_pos, (3,), minval=jnp.asarray(config.position_low_m),
                             maxval=jnp.asarray(config.position_high_m))  # fmt: skip
    local = thin[idx] + config.noise_m * jax.random.normal(k_noise, (config.partial_points, 3))
    points = jnp.where(mask[:, None], quat_rotate(quat[None], local) + pos, 0.0)
    surface = bank.surface[object_index]
    gt_idx = jax.random.choice(k_gt, surface.shape[0], (config.gt_points,), replace=config.gt_points > surface.shape[0])
    gt = quat_rotate(quat[None], surface[gt_idx]) + pos
    return PartialView(points, mask, gt, object_index, n_view / n_thin, pos, quat)


def sample_views(key: jax.Array, bank: ObjectBank, config: ViewConfig, batch: int) -> PartialView:
    """A batch of views: `[batch, ...]` leaves."""
    return jax.vmap(lambda k: sample_view(k, bank, config))(jax.random.split(key, batch))
