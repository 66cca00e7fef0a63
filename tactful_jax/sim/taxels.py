"""Taxel sensing in pure JAX: 1062 resistive taxels that feel contact patches.

Geometry. Each taxel is a point on its hand link's collision surface with an outward normal
(`mjcf/rh56_taxels.csv`). Its signed distance to every object (trilinear in the object's grid
SDF, in the object's frame) and to the bin (analytic: floor plane and wall boxes) says how far
into a surface it is. The skin is `skin_thickness_m` thick: a taxel within that distance of a
surface (or inside it) is *loaded*, with weight w = skin - sdf > 0, so a contact patch loads
every neighbouring taxel it covers, not one.

Force. The simulator's normal contact force on each hand link (from the constraint solver) is
shared among that link's loaded taxels in proportion to w: pressed statically, the sum over a
link's taxels equals the simulator's normal contact force on that link. A link in contact on a
side without taxels reads nothing; loaded taxels on a link without contact read nothing.

Sensor. `SensorConfig` switches and `SensorParams` (a pytree, randomisable) model a resistive
array: per-taxel gain and offset, Gaussian noise, saturation at full scale, 12-bit quantisation
(0..4095), dead taxels, and a latency of n control steps.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jax.scipy.ndimage import map_coordinates
from mujoco import mjx

from tactful_jax.assets import mjcf_path
from tactful_jax.geometry.transforms import quat_to_mat
from tactful_jax.sim import hand as hand_lib
from tactful_jax.sim.objects import load_object
from tactful_jax.sim.scene import BinSpec, Scene

FULL_SCALE_COUNTS = 4095


@dataclasses.dataclass(frozen=True)
class TaxelConfig:
    """Static taxel-model settings."""

    skin_thickness_m: float = 0.0015
    """Distance from a surface within which a taxel is loaded (elastomer skin)."""
    max_points: int = 128
    """Tactile points reported per step (active taxels beyond it are counted as overflow)."""
    active_threshold_n: float = 0.2
    """A taxel whose (sensed) force exceeds this is active and joins the tactile cloud; above the
    sensor model's offset + 3 sigma noise so that noise alone lights nothing."""

    def __post_init__(self):
        if self.skin_thickness_m <= 0 or self.max_points < 1:
            raise ValueError(f"bad taxel config {self}")


@dataclasses.dataclass(frozen=True, eq=False)
class TaxelModel:
    """Static data of the taxel model for one scene."""

    config: TaxelConfig
    link_body: np.ndarray  # [T] scene body id of each taxel's link
    link_index: np.ndarray  # [T] index into hand_body_ids
    pos_local_m: np.ndarray  # [T, 3]
    normal_local: np.ndarray  # [T, 3]
    hand_body_ids: np.ndarray  # [L] scene body ids of the hand links (hand.HAND_BODIES order)
    geom_hand_link: np.ndarray  # [ngeom] hand-link index of each geom, -1 if not on the hand
    object_body_ids: np.ndarray  # [n_obj]
    sdf: np.ndarray  # [n_obj, NX, NY, NZ] padded grids (padding copies the edge value)
    sdf_lower_m: np.ndarray  # [n_obj, 3]
    sdf_upper_m: np.ndarray  # [n_obj, 3] position of the last real grid node
    sdf_resolution_m: float
    bin: BinSpec

    @property
    def num_taxels(self) -> int:
        return len(self.link_body)


@struct.dataclass
class TaxelReading:
    """One step's taxel sensing (before the sensor model)."""

    force_n: jax.Array  # [T] normal force per taxel (N)
    pos_m: jax.Array  # [T, 3] world positions
    normal: jax.Array  # [T, 3] world outward normals
    sdf_m: jax.Array  # [T] signed distance to the nearest surface (m)
    touched: jax.Array  # [T] int32: object index, n_obj for the bin, -1 none (privileged)
    link_force_n: jax.Array  # [L] simulator normal contact force per hand link (N)


def make_taxel_model(scene: Scene, config: TaxelConfig = TaxelConfig()) -> TaxelModel:
    layout = hand_lib.load_taxel_layout(mjcf_path("rh56_taxels.csv"))
    m = scene.mj_model
    hand_ids = np.array([m.body(b).id for b in hand_lib.HAND_BODIES])
    index_of = {b: i for i, b in enumerate(hand_lib.HAND_BODIES)}
    geom_link = np.full(m.ngeom, -1)
    for i, b in enumerate(hand_ids):
        geom_link[m.geom_bodyid == b] = i
    assets = [load_object(n) for n in scene.config.objects]
    res = {a.sdf_resolution_m for a in assets}
    if len(res) != 1:
        raise ValueError(f"library SDF grids differ in resolution: {sorted(res)}")
    shape = np.max([a.sdf.shape for a in assets], axis=0)
    grids = np.stack([np.pad(a.sdf, [(0, s - n) for s, n in zip(shape, a.sdf.shape, strict=True)], mode="edge")
                      for a in assets])  # fmt: skip
    lower = np.stack([a.sdf_lower_m for a in assets])
    upper = lower + (np.array([a.sdf.shape for a in assets]) - 1) * res.copy().pop()
    return TaxelModel(
        config=config,
        link_body=np.array([m.body(link).id for link in layout.link]),
        link_index=np.array([index_of[link] for link in layout.link]),
        pos_local_m=layout.pos_m.astype(np.float32),
        normal_local=layout.normal.astype(np.float32),
        hand_body_ids=hand_ids,
        geom_hand_link=geom_link,
        object_body_ids=scene.object_body_ids,
        sdf=grids.astype(np.float32),
        sdf_lower_m=lower.astype(np.float32),
        sdf_upper_m=upper.astype(np.float32),
        sdf_resolution_m=float(res.pop()),
        bin=scene.config.bin,
    )


def taxel_frames(model: TaxelModel, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """World positions [T, 3] and outward normals [T, 3] of every taxel (forward kinematics)."""
    rot = data.xmat[model.link_body]  # [T, 3, 3]
    pos = data.xpos[model.link_body] + jnp.einsum("tij,tj->ti", rot, model.pos_local_m)
    return pos, jnp.einsum("tij,tj->ti", rot, model.normal_local)


def object_sdf(model: TaxelModel, obj_pos: jax.Array, obj_quat: jax.Array, points: jax.Array) -> jax.Array:
    """Signed distance (m, negative inside) of `points` [P, 3] to each object: [n_obj, P].

    Object poses: `obj_pos` [n_obj, 3], `obj_quat` [n_obj, 4]. Outside an object's grid the
    distance to the grid box is added to the clamped grid value (a lower bound far away).
    """
    return shape_sdf(model, jnp.arange(model.sdf.shape[0]), obj_pos, obj_quat, points)


def shape_sdf(model: TaxelModel, shape: jax.Array, pos: jax.Array, quat: jax.Array, points: jax.Array) -> jax.Array:
    """Signed distance (m) of `points` [P, 3] to the scene's object shapes `shape` [K] (indices,
    may repeat) each placed at its own pose (`pos` [K, 3], `quat` [K, 4]): [K, P]. E.g. the
    target's shape stood where a distractor is. Trilinear in the stacked grids, indexed by shape
    (an exact integer coordinate), so only the values around each point are gathered, never a
    whole grid per pose."""
    grids = jnp.asarray(model.sdf)
    lower_all, upper_all = jnp.asarray(model.sdf_lower_m), jnp.asarray(model.sdf_upper_m)

    def one(s, p, q):
        local = (points - p) @ quat_to_mat(q)  # R^T (x - p), row vectors
        clamped = jnp.clip(local, lower_all[s], upper_all[s])
        coords = ((clamped - lower_all[s]) / model.sdf_resolution_m).T
        layer = jnp.full(points.shape[0], s, points.dtype)
        inside = map_coordinates(grids, [layer, *coords], order=1, mode="nearest")
        return inside + jnp.linalg.norm(local - clamped, axis=-1)

    return jax.vmap(one)(jnp.asarray(shape, jnp.int32), pos, quat)


def _box_sdf(points, centre, half):
    q = jnp.abs(points - centre) - half
    return jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(jnp.max(q, axis=-1), 0.0)


def bin_sdf(b: BinSpec, points: jax.Array, floor_plane: bool = True) -> jax.Array:
    """Signed distance (m) of `points` [P, 3] to the bin: its floor and wall boxes.

    The floor is the z = 0 plane as simulated (`floor_plane`), or else a 1 cm slab under the bin's
    footprint (for checks of the arm, whose base stands beside the bin at floor level).
    """
    cx, cy = b.center_m
    hx, hy = b.inner_half_m
    h, t = b.wall_height_m, b.wall_thickness_m
    walls = [
        ((cx + hx + t / 2, cy, h / 2), (t / 2, hy + t, h / 2)),
        ((cx - hx - t / 2, cy, h / 2), (t / 2, hy + t, h / 2)),
        ((cx, cy + hy + t / 2, h / 2), (hx + t, t / 2, h / 2)),
        ((cx, cy - hy - t / 2, h / 2), (hx + t, t / 2, h / 2)),
    ]
    if floor_plane:
        floor = points[:, 2]
    else:
        floor = _box_sdf(points, jnp.array([cx, cy, -0.005]), jnp.array([hx + t, hy + t, 0.005]))
    d = [floor] + [_box_sdf(points, jnp.asarray(c), jnp.asarray(s)) for c, s in walls]
    return jnp.min(jnp.stack(d), axis=0)


def link_normal_forces(model: TaxelModel, data: mjx.Data) -> jax.Array:
    """[L] total normal contact force (N) on each hand link, from the solver's contact forces.

    Pyramidal cones (our scenes): a condim-3 contact's normal force is the sum of its 4 edge forces.
    """
    if data.impl == mjx.Impl.WARP:
        return _warp_link_normal_forces(model, data)
    return _per_link(model, data._impl.contact.geom, contact_normal_forces(data))


def contact_normal_forces(data: mjx.Data) -> jax.Array:
    """[N] normal force (N) of each of MJX's (JAX implementation) contacts, 0 where inactive;
    its geoms are `data._impl.contact.geom` [N, 2]. Pyramidal cones: the sum of a condim-3
    contact's 4 edge forces."""
    c = data._impl.contact
    adr = np.asarray(c.efc_address)
    if not np.all(np.asarray(c.dim) == 3):
        raise ValueError("taxel forces expect condim-3 contacts (pyramidal cone)")
    rows = adr[:, None] + np.arange(4)[None]
    return jnp.sum(data._impl.efc_force[np.maximum(rows, 0)], axis=1) * (adr >= 0)


def _per_link(model: TaxelModel, geom: jax.Array, force: jax.Array) -> jax.Array:
    """[L] sum of `force` [N] over the hand links of each contact's geoms `geom` [N, 2] (a contact
    loads the hand link on either side)."""
    geom_link = jnp.asarray(model.geom_hand_link)
    n_links = len(model.hand_body_ids)
    total = jnp.zeros(n_links + 1)
    for side in (0, 1):
        link = geom_link[geom[:, side]]
        total = total.at[jnp.where(link >= 0, link, n_links)].add(force)
    return total[:n_links]


def _warp_link_normal_forces(model: TaxelModel, data: mjx.Data) -> jax.Array:
    """`link_normal_forces` of one scene under MuJoCo Warp. Its contacts live in a buffer shared by
    the batch (seen whole inside `vmap`); the scene's own constraint rows (`efc`, the first `nefc`)
    name the contact each pyramid edge belongs to (`efc.id`), so each row's force goes to the hand
    links of that contact's geoms."""
    i = data._impl
    rows = jnp.arange(i.efc__force.shape[-1])
    mine = (rows < jnp.reshape(i.nefc, ())) & (i.efc__type == int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL))
    geom = i.contact__geom[jnp.where(mine, i.efc__id, 0)]  # [njmax, 2]
    return _per_link(model, geom, jnp.where(mine, i.efc__force, 0.0))


def sense(model: TaxelModel, data: mjx.Data, obj_pos: jax.Array, obj_quat: jax.Array) -> TaxelReading:
    """Taxel forces, world positions and touched bodies for one scene's MJX state."""
    with jax.named_scope("taxels"):
        pos, normal = taxel_frames(model, data)
        d_obj = object_sdf(model, obj_pos, obj_quat, pos)  # [n_obj, T]
        d_all = jnp.concatenate([d_obj, bin_sdf(model.bin, pos)[None]], axis=0)  # [n_obj + 1, T]
        sdf = jnp.min(d_all, axis=0)
        weight = jnp.maximum(model.config.skin_thickness_m - sdf, 0.0)
        link = jnp.asarray(model.link_index)
        n_links = len(model.hand_body_ids)
        link_weight = jax.ops.segment_sum(weight, link, num_segments=n_links)
        link_force = link_normal_forces(model, data)
        share = weight / jnp.where(link_weight > 0, link_weight, 1.0)[link]
        force = link_force[link] * share
        touched = jnp.where(weight > 0, jnp.argmin(d_all, axis=0), -1).astype(jnp.int32)
    return TaxelReading(force_n=force, pos_m=pos, normal=normal, sdf_m=sdf, touched=touched,
                        link_force_n=link_force)  # fmt: skip


def tactile_points(
    model: TaxelModel, reading: TaxelReading, force_n: jax.Array | None = None
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The step's tactile cloud: active taxels' world positions, bin-surface points removed.

    Args:
      force_n: [T] forces deciding activity (default the reading's; pass sensed forces to use
        what the hardware reports).

    Returns:
      (points [K, 3], mask [K], overflow [] int32) with K = config.max_points. Taxels nearest
      the bin are dropped (the bin's surfaces are known); active taxels beyond K are counted.
    """
    force_n = reading.force_n if force_n is None else force_n
    n_obj = model.object_body_ids.shape[0]
    active = (force_n > model.config.active_threshold_n) & (reading.touched != n_obj)
    k = model.config.max_points
    (idx,) = jnp.nonzero(active, size=k, fill_value=0)
    count = jnp.sum(active)
    mask = jnp.arange(k) < count
    return reading.pos_m[idx], mask, jnp.maximum(count - k, 0).astype(jnp.int32)


# ----------------------------------------------------------------------------- sensor model


@dataclasses.dataclass(frozen=True)
class SensorConfig:
    """Which parts of the resistive-array model are on (static)."""

    gain_offset: bool = True
    noise: bool = True
    saturate: bool = True
    quantize: bool = True
    dead: bool = True
    latency_steps: int = 0
    """Readings are this many control steps old."""

    def __post_init__(self):
        if self.latency_steps < 0:
            raise ValueError(f"latency_steps must be >= 0, got {self.latency_steps}")


@struct.dataclass
class SensorParams:
    """Per-array parameters (traced, randomisable)."""

    full_scale_n: jax.Array  # [] force at 4095 counts (N)
    gain: jax.Array  # [T]
    offset_n: jax.Array  # [T]
    noise_std_n: jax.Array  # []
    alive: jax.Array  # [T] bool


@dataclasses.dataclass(frozen=True)
class SensorRanges:
    """Domain-randomisation ranges for `sample_sensor_params`."""

    full_scale_n: tuple[float, float] = (8.0, 12.0)
    gain: tuple[float, float] = (0.85, 1.15)
    offset_n: tuple[float, float] = (0.0, 0.05)
    noise_std_n: tuple[float, float] = (0.0, 0.03)
    dead_fraction: tuple[float, float] = (0.0, 0.02)


def nominal_sensor_params(num_taxels: int = hand_lib.NUM_TAXELS, full_scale_n: float = 10.0) -> SensorParams:
    return SensorParams(
        full_scale_n=jnp.asarray(full_scale_n, jnp.float32),
        gain=jnp.ones(num_taxels),
        offset_n=jnp.zeros(num_taxels),
        noise_std_n=jnp.asarray(0.0, jnp.float32),
        alive=jnp.ones(num_taxels, bool),
    )


def sample_sensor_params(key: jax.Array, ranges: SensorRanges = SensorRanges(),
                         num_taxels: int = hand_lib.NUM_TAXELS) -> SensorParams:  # fmt: skip
    """Random array parameters (pure function of the key)."""
    k_fs, k_gain, k_off, k_noise, k_frac, k_dead = jax.random.split(key, 6)
    u = lambda k, r, shape=(): jax.random.uniform(k, shape, minval=r[0], maxval=r[1])  # noqa: E731
    frac = u(k_frac, ranges.dead_fraction)
    return SensorParams(
        full_scale_n=u(k_fs, ranges.full_scale_n),
        gain=u(k_gain, ranges.gain, (num_taxels,)),
        offset_n=u(k_off, ranges.offset_n, (num_taxels,)),
        noise_std_n=u(k_noise, ranges.noise_std_n),
        alive=jax.random.uniform(k_dead, (num_taxels,)) >= frac,
    )


@struct.dataclass
class SensorState:
    history: jax.Array  # [latency + 1, T] float32 readings, newest first


def sensor_init(config: SensorConfig, num_taxels: int = hand_lib.NUM_TAXELS) -> SensorState:
    return SensorState(history=jnp.zeros((config.latency_steps + 1, num_taxels)))


def sensor_read(
    config: SensorConfig, params: SensorParams, state: SensorState, force_n: jax.Array, key: jax.Array
) -> tuple[jax.Array, SensorState]:
    """Turn true forces [T] (N) into what the array reports, `latency_steps` steps late.

    Returns (readings [T] float32: counts in 0..4095 (integers when quantising) or N-equivalent
    counts when not, new state).
    """
    f = force_n
    if config.gain_offset:
        f = f * params.gain + params.offset_n
    if config.noise:
        f = f + params.noise_std_n * jax.random.normal(key, f.shape)
    counts = f / params.full_scale_n * FULL_SCALE_COUNTS
    counts = jnp.maximum(counts, 0.0)  # a resistive array reads no negative force
    if config.saturate:
        counts = jnp.minimum(counts, FULL_SCALE_COUNTS)
    if config.quantize:
        counts = jnp.round(counts)
    if config.dead:
        counts = jnp.where(params.alive, counts, 0.0)
    history = jnp.concatenate([counts[None], state.history[:-1]], axis=0)
    return history[-1], SensorState(history=history)
