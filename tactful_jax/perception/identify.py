"""Identification without ground-truth poses: align each library object to a cloud, score, decide.

For every library object and every initial orientation (the 24 rotations of the cube, optionally
composed with fixed offsets for more starts), point-to-point ICP aligns the object's model points
to the cloud: each cloud point is matched to its nearest model point, then the rigid transform
is solved in closed form (Kabsch with reflection guard). The object's score is its best aligned
residual in metres *above the sampling floor*:

  `one_way`   mean distance of cloud points to the aligned model (for raw partial clouds: a
              partial view lies on the object but does not cover it), minus `floor_factor` x the
              model's point spacing;
  `symmetric` Chamfer-L2 between cloud and aligned model (for completed, whole-object clouds),
              minus `floor_factor` x (cloud spacing + model spacing).

Point spacing is the mean nearest-neighbour distance within a set. Two independent samples of one
surface are ~0.75-0.95 x (sum of spacings) apart in Chamfer (measured on the library at 128-1024
points), so subtracting the floor makes scores, and `reject_m`, mean the same at any density.

Confidence is a softmax of -score / temperature over the library plus a "none of these" entry
whose score is `reject_m`: a cloud that fits nothing well gives low confidence to every object.
A real robot needs nothing else (no object pose).
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tactful_jax.geometry import chamfer_distance, nearest_distance
from tactful_jax.perception.networks import masked_centroid
from tactful_jax.sim.objects import check_object_names, load_object

MODES = ("one_way", "symmetric")


@dataclasses.dataclass(frozen=True)
class IdentifyConfig:
    """ICP identification settings."""

    model_points: int = 256
    """Model points per library object."""
    iterations: int = 40
    offsets: int = 2
    """Copies of the 24 cube rotations, each composed with a fixed offset rotation: 24 * offsets starts."""
    temperature_m: float = 0.0005
    reject_m: float = 0.0
    """Score of the "none of these" entry: an object must fit at least as well as two samples of
    one surface fit each other (`floor_factor` x their spacings) to beat it."""
    floor_factor: float = 0.7
    mode: str = "symmetric"

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"identification mode must be one of {MODES}, got {self.mode!r}")
        if self.model_points < 3 or self.iterations < 1 or self.offsets < 1:
            raise ValueError("model_points >= 3, iterations >= 1 and offsets >= 1 required")
        if self.temperature_m <= 0 or self.floor_factor < 0:
            raise ValueError("temperature_m must be > 0 and floor_factor >= 0")


@struct.dataclass
class Library:
    """Model points of the library objects, object frames."""

    points: jax.Array  # [n_obj, M, 3]
    names: tuple[str, ...] = struct.field(pytree_node=False)


@struct.dataclass
class Identification:
    scores: jax.Array  # [n_obj] best aligned residual above the sampling floor, per object (m)
    confidence: jax.Array  # [n_obj] softmax over objects and "none"
    none_confidence: jax.Array  # []
    best: jax.Array  # [] int32 index of the best-scoring object
    rotation: jax.Array  # [n_obj, 3, 3] best alignment per object (model -> world)
    translation: jax.Array  # [n_obj, 3]


def make_library(names, model_points: int = 256, seed: int = 1) -> Library:
    """Farthest-point subsets of the library objects' surface samples (NumPy, once)."""
    names = check_object_names(names)
    out = []
    for i, name in enumerate(names):
        s = load_object(name).surface_points
        chosen = [int(np.random.default_rng(seed + i).integers(len(s)))]
        dist = np.linalg.norm(s - s[chosen[0]], axis=1)
        for _ in range(model_points - 1):
            chosen.append(int(np.argmax(dist)))
            dist = np.minimum(dist, np.linalg.norm(s - s[chosen[-1]], axis=1))
        out.append(s[chosen])
    return Library(jnp.asarray(np.stack(out), jnp.float32), names)


def initial_rotations(offsets: int = 2) -> np.ndarray:
    """The 24 proper signed-permutation matrices, times `offsets` fixed offsets: [24 * offsets, 3, 3]."""
    group = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((-1.0, 1.0), repeat=3):
            r = np.zeros((3, 3))
            r[np.arange(3), perm] = signs
            if np.linalg.det(r) > 0:
                group.append(r)
    mats = []
    for k in range(offsets):
        # Offset k: rotation by k * 45 deg / offsets about the (1, 1, 1) diagonal, and a tilt.
        ang = np.pi / 4 * k / offsets
        axis = np.ones(3) / np.sqrt(3)
        kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        off = np.eye(3) + np.sin(ang) * kx + (1 - np.cos(ang)) * kx @ kx
        mats += [g @ off for g in group]
    return np.stack(mats).astype(np.float32)


def kabsch(src: jax.Array, dst: jax.Array, weight: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Rigid (R, t) minimising sum w ||R src + t - dst||^2; src, dst [N, 3], weight [N]."""
    w = weight / jnp.maximum(jnp.sum(weight), 1e-12)
    mu_s = jnp.sum(src * w[:, None], axis=0)
    mu_d = jnp.sum(dst * w[:, None], axis=0)
    h = ((src - mu_s) * w[:, None]).T @ (dst - mu_d)
    u, _, vt = jnp.linalg.svd(h)
    d = jnp.sign(jnp.linalg.det(vt.T @ u.T))
    r = vt.T @ jnp.diag(jnp.array([1.0, 1.0, 1.0]).at[2].set(jnp.where(d == 0, 1.0, d))) @ u.T
    return r, mu_d - r @ mu_s


def icp(model: jax.Array, cloud: jax.Array, mask: jax.Array, rot0: jax.Array, iterations: int):
    """Align model points [M, 3] to a masked cloud [N, 3] from rotation rot0: (R, t)."""
    t0 = masked_centroid(cloud, mask) - rot0 @ jnp.mean(model, axis=0)
    w = mask.astype(jnp.float32)

    def body(_, rt):
        r, t = rt
        moved = model @ r.T + t
        d2 = jnp.sum((cloud[:, None] - moved[None]) ** 2, axis=-1)
        matched = model[jnp.argmin(d2, axis=1)]
        return kabsch(matched, cloud, w)

    return jax.lax.fori_loop(0, iterations, body, (rot0, t0))


def point_spacing(points: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean distance from each valid point to its nearest other valid point; 0 for < 2 points."""
    mask = jnp.ones(points.shape[0], bool) if mask is None else mask
    d2 = jnp.sum((points[:, None] - points[None]) ** 2, axis=-1)
    d2 = jnp.where(mask[None] & ~jnp.eye(points.shape[0], dtype=bool), d2, jnp.inf)
    nn = jnp.sqrt(jnp.min(d2, axis=1))
    ok = mask & jnp.isfinite(nn)
    return jnp.sum(jnp.where(ok, nn, 0.0)) / jnp.maximum(jnp.sum(ok), 1)


def _score(model_world, cloud, mask, mode):
    if mode == "one_way":
        d = nearest_distance(cloud, model_world)
        return jnp.sum(jnp.where(mask, d, 0.0)) / jnp.maximum(jnp.sum(mask), 1)
    return chamfer_distance(cloud, model_world, mask).total


def identify(library: Library, cloud: jax.Array, mask: jax.Array, config: IdentifyConfig = IdentifyConfig()):
    """Identify one masked cloud [N, 3] against the library. An empty cloud scores inf everywhere
    (confidence all on "none")."""
    if cloud.ndim != 2 or cloud.shape[-1] != 3 or mask.shape != cloud.shape[:1]:
        raise ValueError(f"identify wants cloud [N, 3] and mask [N], got {cloud.shape}, {mask.shape}")
    rots = jnp.asarray(initial_rotations(config.offsets))

    def per_object(model):
        def per_start(r0):
            r, t = icp(model, cloud, mask, r0, config.iterations)
            return r, t, _score(model @ r.T + t, cloud, mask, config.mode)

        r, t, s = jax.vmap(per_start)(rots)
        best = jnp.argmin(s)
        return r[best], t[best], s[best]

    r, t, residual = jax.vmap(per_object)(library.points)
    model_spacing = jax.vmap(point_spacing)(library.points)
    cloud_spacing = point_spacing(cloud, mask) if config.mode == "symmetric" else 0.0
    scores = residual - config.floor_factor * (model_spacing + cloud_spacing)
    scores = jnp.where(jnp.any(mask), scores, jnp.inf)
    logits = -jnp.concatenate([scores, jnp.array([config.reject_m])]) / config.temperature_m
    conf = jax.nn.softmax(logits)
    return Identification(scores, conf[:-1], conf[-1], jnp.argmin(scores).astype(jnp.int32), r, t)
