"""The bin scene: hand + bin + a chosen set of library objects composed into one MJX model.

What is simulated: the hand as a free body welded to a mocap target (the commanded flange pose),
its 12 joints under 6 position actuators with the distal joints coupled; the objects as free
bodies; the bin as a floor plane with walls (boxes for the hand, inward planes for the objects).
What is approximated: the UR10e arm is not stepped by MJX (a deep kinematic tree is slow there);
its joint angles follow the commanded flange pose by damped least-squares IK with its joint and
speed limits (`ur10e.solve_ik`), and its links are checked kinematically. The kinematic tree is
at most 4 bodies deep (world > palm > thumb_prox > thumb_mid > thumb_dist).

Contacts are explicit pairs only: hand <-> object pieces, hand <-> floor and wall boxes,
object hulls <-> floor and wall planes, object hulls <-> other objects' hulls.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from tactful_jax.assets import mjcf_path
from tactful_jax.geometry.transforms import axis_angle_to_quat, quat_mul, quat_rotate
from tactful_jax.sim import hand as hand_lib
from tactful_jax.sim import ur10e
from tactful_jax.sim.objects import PAPER_OBJECTS, check_object_names, load_object

EE_OFFSET_M = np.array([0.0, 0.0, hand_lib.PALM_CENTER_Z_M])  # end-effector centre in the flange frame
FINGER_REACH_M = hand_lib.FINGER_BASE_Z_M + max(sum(v) for v in hand_lib.FINGER_LEN_M.values()) + 0.01
TOOL_DOWN_QUAT = np.array([0.0, 1.0, 0.0, 0.0])  # hand z (fingers) pointing to world -z


@dataclasses.dataclass(frozen=True)
class BinSpec:
    """The bin's known bounds."""

    center_m: tuple[float, float] = (0.70, 0.0)
    """Centre of the floor in the arm base frame (m); the floor's top is at z = 0."""
    inner_half_m: tuple[float, float] = (0.25, 0.20)
    """Inner half extents in x and y (m)."""
    wall_height_m: float = 0.15
    wall_thickness_m: float = 0.01

    def __post_init__(self):
        if min(self.inner_half_m) <= 0 or self.wall_height_m <= 0 or self.wall_thickness_m <= 0:
            raise ValueError(f"bin dimensions must be positive, got {self}")

    @property
    def lower_m(self) -> np.ndarray:
        return np.array([self.center_m[0] - self.inner_half_m[0], self.center_m[1] - self.inner_half_m[1], 0.0])

    @property
    def upper_m(self) -> np.ndarray:
        return np.array(
            [
                self.center_m[0] + self.inner_half_m[0],
                self.center_m[1] + self.inner_half_m[1],
                self.wall_height_m,
            ]
        )


WARP_GRAPH_MODES = ("warp", "warp_staged", "warp_staged_ex", "jax", "none")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static scene configuration (shapes and model: changing it recompiles)."""

    objects: tuple[str, ...] = PAPER_OBJECTS
    """Library object names placed in the bin (repeats allowed)."""
    bin: BinSpec = BinSpec()
    timestep_s: float = 0.005
    """Physics step (s)."""
    control_dt_s: float = 0.05
    """Control period (s): 20 Hz policy, control_dt / timestep physics substeps."""
    solver_iterations: int = 4
    ls_iterations: int = 6
    placement_gap_m: float = 0.01
    """Minimum clearance between object footprints at reset (m)."""
    start_clearance_m: tuple[float, float] = (0.03, 0.12)
    """Range of fingertip height above the bin walls at reset (m)."""
    start_tilt_rad: float = 0.2
    """Largest tilt of the fingers from straight down at reset."""
    max_translation_m: float = 0.01
    """End-effector translation per control step at |action| = 1."""
    max_rotation_rad: float = 0.05
    """End-effector rotation per control step at |action| = 1."""
    max_hand_rad: float = 0.1
    """Hand actuator target change per control step at |action| = 1."""
    ik_iterations: int = 3
    max_contact_points: int = 64
    """MJX keeps this many deepest contacts per step (bounds the constraint solver's size)."""
    max_geom_pairs: int = 24
    """MJX narrow-phase tests at most this many nearest pairs per geom-type group (planes exempt); -1:
    every pair. The cap culls by bounding-sphere distance, and the bin walls' spheres (radius 0.22-0.27 m)
    outrank a finger touching an object: in the capsule-box group (187 pairs: 11 finger links against the
    4 walls, the cube and the cup's 12 wall pieces) a penetrating finger-object pair is dropped (with the
    hand in the middle of the bin the walls fill 22 of the 24 places; tests/sim/test_scene.py),
    and comes back steps later 2-22 mm deep (median 7) as a one-step force spike. On 144 static-object scenes (seed 17,
    one H100, 2247382, `benchmarks/results/safety_stops.jsonl`) 38 of the heuristic's 73 force stops
    were such spikes from 0 N, 13 of 62 with -1 (the stops' median contact depth 4.9 against 2.4 mm);
    -1 cost 8 % of the physics steps/s (273 k against 296 k at 24, 4096 scenes, the same H100). The default
    stays 24 for the free-object tables measured with it; `configs/paper_static.json` sets -1."""
    max_hull_vertices: int | None = None
    """Cap on the vertices of each object mesh's collision hull (MuJoCo's `maxhullvert`; None: the
    full hull). MJX's convex-convex test checks every pair of the two hulls' edges; 24 gives the
    deformed cylinder 24 vertices and 49 edges instead of 42 and 80, up to 2.2 mm inside its
    surface (the coarse hull is inscribed; mass and inertia stay the full hull's). Physics only:
    sensing and scoring use the objects' full surfaces and SDF grids. Measured on the CPU
    (`step_profile.py`, 8 scenes) it did not pay: convex collision took 15 % longer (8.9-9.7 vs
    7.6-8.4 ms); on a GPU it is `gpu_run.sh variants`."""
    object_mass_scale: float = 1.0
    """Scales every object's mass and inertia (1: hollow 3D-printed parts, `objects.DENSITY_KG_M3`).
    The paper's experiments are on static objects; 1000 makes them so in effect (`configs/paper_static.json`):
    by weight and friction (estimated, not measured) the cube (86 kg) slides only under 400-680 N and
    the cup (52 kg) tips only past ~200 N pushed at its rim, against the hand's 40 N safety limit
    (tested in MuJoCo C: 40 N 4 cm above the centre of mass for 1 s moves each under 1 mm, 0.2-0.4 mm
    on this CPU, where the default's are swept away). At 1 the heuristic's
    targets moved a median 6.7 cm by the end of its touched time-outs (H200, bdd5384,
    `raw_heuristic_h200_bdd5384_sweep_seed11/`)."""
    impl: str = "jax"
    """MJX implementation of the physics: "jax" (MJX-JAX) or "warp" (MuJoCo Warp through MJX: needs
    the `warp-lang` package; ~4x MJX-JAX's physics steps/s on a GPU, `benchmarks/scene_speed.py`)."""
    warp_scenes: int = 0
    """Under Warp: the most scenes stepped together (one `vmap` batch). Warp keeps the contacts of
    all of them in one buffer of warp_scenes x max_contact_points; a batch that needs more drops
    contacts (`contact_overflow` tells)."""
    warp_graph_mode: str | None = None
    """Under Warp: who captures the CUDA graph of each physics step (`warp.JaxCallableGraphMode`):
    "warp" (Warp captures it and replays it while the buffers' addresses match), "warp_staged" /
    "warp_staged_ex" (Warp's graph reads and writes staging buffers, copied inside / outside the
    graph, so it replays at any address), "jax" (XLA takes the step into its own graphs), "none"
    (no graph: each kernel launched). None: MJX's default ("warp" on a GPU, "jax" on the CPU).
    Changes speed only, not results."""

    def __post_init__(self):
        object.__setattr__(self, "objects", check_object_names(self.objects))
        if self.timestep_s <= 0 or self.control_dt_s <= 0:
            raise ValueError("timestep_s and control_dt_s must be positive")
        ratio = self.control_dt_s / self.timestep_s
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"control_dt_s ({self.control_dt_s}) must be a multiple of timestep_s ({self.timestep_s})")
        if self.impl not in ("jax", "warp"):
            raise ValueError(f"unknown MJX impl {self.impl!r}: 'jax' or 'warp'")
        if self.impl == "warp" and self.warp_scenes < 1:
            raise ValueError("impl='warp' needs warp_scenes >= 1: the scenes stepped together (they share one "
                             "contact buffer of warp_scenes x max_contact_points)")  # fmt: skip
        if self.warp_graph_mode is not None and self.warp_graph_mode not in WARP_GRAPH_MODES:
            raise ValueError(f"unknown warp_graph_mode {self.warp_graph_mode!r}: one of {WARP_GRAPH_MODES} or None")
        if self.warp_graph_mode is not None and self.impl != "warp":
            raise ValueError("warp_graph_mode applies to impl='warp' only")
        scale = self.object_mass_scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"object_mass_scale must be a positive number, got {self.object_mass_scale}")
        pairs = self.max_geom_pairs
        if isinstance(pairs, bool) or not isinstance(pairs, int) or not (pairs == -1 or pairs >= 1):
            raise ValueError(f"max_geom_pairs must be -1 (every pair) or a whole number >= 1, got {pairs!r}")
        if self.max_hull_vertices is not None and self.max_hull_vertices < 4:
            raise ValueError(f"max_hull_vertices must be None or >= 4 (a hull in 3-D), got {self.max_hull_vertices}")

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt_s / self.timestep_s))


@struct.dataclass
class SimState:
    """Dynamic state of one scene."""

    data: mjx.Data
    arm_q: jax.Array  # [6] UR10e joint angles (rad) that realise the commanded flange pose
    clipped_actions: jax.Array  # [] int32, action components outside [-1, 1] so far (clipped)


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """Static scene data: models and index tables (closed over by jitted functions)."""

    config: SceneConfig
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    object_body_ids: np.ndarray  # [n_obj]
    object_qpos_adr: np.ndarray  # [n_obj] start of each object's free-joint qpos
    object_footprint_m: np.ndarray  # [n_obj]
    hand_qpos_adr: int
    hand_joint_qpos_adr: np.ndarray  # [12] in hand_lib.HAND_JOINTS order
    actuator_lower: np.ndarray  # [6]
    actuator_upper: np.ndarray  # [6]
    mocap_id: int
    ee_site_id: int
    placement_cells: np.ndarray  # [n_cells, 2] cell centres (m)
    placement_slack_m: np.ndarray  # [2] half-size of a placement cell (m)
    warp_blank: mjx.Data | None = None
    """Under Warp: one scene's fresh data, its contact buffer sized for `warp_scenes` (`make_data`)."""

    @property
    def num_objects(self) -> int:
        return len(self.config.objects)


def _add_bin(spec: mujoco.MjSpec, b: BinSpec) -> tuple[list[str], list[str]]:
    """Bin geoms: returns (geoms the hand collides with, geoms the objects collide with)."""
    cx, cy = b.center_m
    hx, hy = b.inner_half_m
    h, t = b.wall_height_m, b.wall_thickness_m
    wb = spec.worldbody
    common = dict(contype=0, conaffinity=0, rgba=[0.55, 0.55, 0.6, 0.35])
    wb.add_geom(name="bin_floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[hx + t, hy + t, 0.01],
                pos=[cx, cy, 0.0], **{**common, "rgba": [0.5, 0.5, 0.55, 1]})  # fmt: skip
    walls = {
        "px": ([cx + hx + t / 2, cy, h / 2], [t / 2, hy + t, h / 2], [-1, 0, 0]),
        "nx": ([cx - hx - t / 2, cy, h / 2], [t / 2, hy + t, h / 2], [1, 0, 0]),
        "py": ([cx, cy + hy + t / 2, h / 2], [hx + t, t / 2, h / 2], [0, -1, 0]),
        "ny": ([cx, cy - hy - t / 2, h / 2], [hx + t, t / 2, h / 2], [0, 1, 0]),
    }
    hand_geoms, object_geoms = ["bin_floor"], ["bin_floor"]
    for key, (pos, size, inward) in walls.items():
        wb.add_geom(name=f"bin_wall_{key}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size, **common)
        hand_geoms.append(f"bin_wall_{key}")
        inward = np.asarray(inward, float)
        plane_pos = np.asarray(pos) - inward * t / 2
        plane_pos[2] = h / 2
        # quaternion turning +z onto the inward normal
        axis = np.cross([0, 0, 1.0], inward)
        quat = np.concatenate([[np.cos(np.pi / 4)], axis / np.linalg.norm(axis) * np.sin(np.pi / 4)])
        wb.add_geom(name=f"bin_plane_{key}", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=plane_pos, quat=quat,
                    size=[h / 2, h / 2, 0.01], group=3, **{**common, "rgba": [0, 0, 0, 0]})  # fmt: skip
        object_geoms.append(f"bin_plane_{key}")
    return hand_geoms, object_geoms


def _placement_cells(config: SceneConfig, footprints: np.ndarray):
    cell = 2 * footprints.max() + config.placement_gap_m
    inner = 2 * np.asarray(config.bin.inner_half_m)
    n = np.floor(inner / cell).astype(int)
    if n.prod() < len(footprints):
        raise ValueError(
            f"bin too small for the objects: {len(footprints)} objects need cells of {cell:.3f} m "
            f"but the {inner[0]:.3f} x {inner[1]:.3f} m bin holds only {n[0]} x {n[1]} = {n.prod()}"
        )
    size = inner / n
    lo = config.bin.lower_m[:2]
    centres = np.stack(np.meshgrid(*[lo[i] + size[i] * (np.arange(n[i]) + 0.5) for i in range(2)], indexing="ij"), -1)
    return centres.reshape(-1, 2), size / 2


def _keep_full_inertia(body, name: str, scale: float = 1.0) -> None:
    """Fix an object body's mass, centre of mass and inertia to those of its full-hull model (MuJoCo
    derives a mesh's inertia from its hull, so capping the hull would otherwise lighten the object),
    mass and inertia times `scale`."""
    m = mujoco.MjSpec.from_file(str(mjcf_path("objects", f"{name}.xml"))).compile()
    i = m.body(name).id
    body.explicitinertial = True
    body.mass, body.ipos, body.iquat, body.inertia = (
        float(m.body_mass[i]) * scale,
        m.body_ipos[i].copy(),
        m.body_iquat[i].copy(),
        m.body_inertia[i] * scale,
    )


def build_spec(config: SceneConfig) -> tuple[mujoco.MjSpec, list[str]]:
    """Compose the MjSpec of a scene; returns it and the object body names."""
    spec = mujoco.MjSpec.from_file(str(mjcf_path("scene_base.xml")))
    spec.option.timestep = config.timestep_s
    spec.option.iterations = config.solver_iterations
    spec.option.ls_iterations = config.ls_iterations
    for name, value in (
        ("max_contact_points", config.max_contact_points),
        ("max_geom_pairs", config.max_geom_pairs),
    ):
        spec.add_numeric(name=name, data=[value])
    hand_bin, object_bin = _add_bin(spec, config.bin)
    body_names, hand_touch, object_touch = [], [], []
    for i, name in enumerate(config.objects):
        child = mujoco.MjSpec.from_file(str(mjcf_path("objects", f"{name}.xml")))
        frame = spec.worldbody.add_frame()
        prefix = f"obj{i}_"
        geoms = [g.name for g in child.body(name).geoms]
        if config.max_hull_vertices is not None or config.object_mass_scale != 1.0:
            _keep_full_inertia(child.body(name), name, config.object_mass_scale)
        if config.max_hull_vertices is not None:
            for mesh in child.meshes:
                mesh.maxhullvert = config.max_hull_vertices
        frame.attach_body(child.body(name), prefix, "")
        pieces = [prefix + g for g in geoms if not g.endswith("_hull")]
        hulls = [prefix + g for g in geoms if g.endswith("_hull")] or pieces
        body_names.append(prefix + name)
        hand_touch.append(pieces)
        object_touch.append(hulls)
    pair = lambda a, b: spec.add_pair(geomname1=a, geomname2=b, condim=3)  # noqa: E731
    for g in hand_lib.HAND_GEOMS:
        # The palm cannot reach into a cup or a torus: it touches objects through their hulls.
        for pieces, hulls in zip(hand_touch, object_touch, strict=True):
            for p in hulls if g == "palm_g" else pieces:
                pair(g, p)
        for b in hand_bin:
            pair(g, b)
    for i, hulls in enumerate(object_touch):
        for h in hulls:
            for b in object_bin:
                pair(b, h)
            for other in object_touch[i + 1 :]:
                for o in other:
                    pair(h, o)
    return spec, body_names


@functools.lru_cache(maxsize=8)
def make_scene(config: SceneConfig = SceneConfig()) -> Scene:
    """Build (and cache) the static scene for a configuration."""
    spec, body_names = build_spec(config)
    m = spec.compile()
    footprints = np.array([load_object(n).footprint_radius_m for n in config.objects])
    cells, slack = _placement_cells(config, footprints)
    body_ids = np.array([m.body(n).id for n in body_names])
    qpos_adr = np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in body_ids])
    act_ids = [m.actuator(a).id for a in hand_lib.HAND_ACTUATORS]
    warp_blank = None
    if config.impl == "warp":
        _check_warp()
        k = config.max_contact_points
        njmax = WARP_ROWS_PER_CONTACT * k + 64
        warp_blank = mjx.make_data(m, impl="warp", naconmax=config.warp_scenes * k, njmax=njmax)
    if config.warp_graph_mode is None:
        mjx_model = mjx.put_model(m, impl=config.impl)
    else:
        from mujoco.mjx.warp import types as mjxw_types

        mode = getattr(mjxw_types.GraphMode, config.warp_graph_mode.upper())
        mjx_model = mjx.put_model(m, impl=config.impl, graph_mode=mode)
    if warp_blank is not None:
        mjx_model = _quiet_iteration_limits(mjx_model)
    return Scene(
        config=config,
        mj_model=m,
        mjx_model=mjx_model,
        warp_blank=warp_blank,
        object_body_ids=body_ids,
        object_qpos_adr=qpos_adr,
        object_footprint_m=footprints,
        hand_qpos_adr=int(m.jnt_qposadr[m.joint("hand_free").id]),
        hand_joint_qpos_adr=np.array([m.jnt_qposadr[m.joint(j).id] for j in hand_lib.HAND_JOINTS]),
        actuator_lower=m.actuator_ctrlrange[act_ids, 0].copy(),
        actuator_upper=m.actuator_ctrlrange[act_ids, 1].copy(),
        mocap_id=int(m.body_mocapid[m.body("hand_mocap").id]),
        ee_site_id=int(m.site("ee_center").id),
        placement_cells=cells,
        placement_slack_m=slack,
    )


WARP_ROWS_PER_CONTACT = 4
"""Constraint rows of one condim-3 contact (pyramidal cone): Warp's per-scene `njmax` is this times
max_contact_points plus 64 (the hand's weld and joint limits)."""


def _check_warp() -> None:
    try:
        import warp  # noqa: F401
    except ImportError as e:
        raise ImportError("SceneConfig(impl='warp') needs MuJoCo Warp's runtime: pip install warp-lang "
                          "(tactful_jax's `warp` extra)") from e  # fmt: skip


def _quiet_iteration_limits(model: mjx.Model) -> mjx.Model:
    """Warp prints from its kernels, per scene and step, when the solver or its line search uses
    all its iterations (4 and 6 here, as under MJX-JAX, which stops there silently): that would
    flood a run's log. Its overflow warnings (contacts, constraint rows) stay on."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    opt = model.opt
    quiet = int(opt._impl.warn_overflow) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    return model.replace(opt=opt.replace(_impl=opt._impl.replace(warn_overflow=quiet)))


def make_data(scene: Scene) -> mjx.Data:
    """Fresh MJX data for one scene (under Warp, a copy of `scene.warp_blank`: its contact buffer
    is the batch's, shared by every scene that is `vmap`ped with it)."""
    return mjx.make_data(scene.mjx_model) if scene.warp_blank is None else scene.warp_blank


def where(cond: jax.Array, new, old):
    """`old` where `cond` (a scalar: call it per scene, e.g. inside `vmap`), else `new`, for any
    pytree holding MJX data (SimState, env states). Warp's contact buffer is not per scene: it
    stays `new`'s (`mjx.Data.where`), so a held scene's contacts are not its own until it steps."""
    is_data = lambda x: isinstance(x, mjx.Data)  # noqa: E731
    pick = lambda a, b: a.where(cond, b) if is_data(a) else jnp.where(cond, b, a)  # noqa: E731
    return jax.tree.map(pick, new, old, is_leaf=is_data)


def check_batch(scene: Scene | None, num_scenes: int) -> None:
    """Refuse to step more scenes together than a Warp scene's contact buffer was made for (it
    would drop contacts); anything goes under MJX-JAX (or without a scene, e.g. a toy env)."""
    if scene is not None and scene.warp_blank is not None and num_scenes > scene.config.warp_scenes:
        raise ValueError(f"{num_scenes} scenes stepped together under MuJoCo Warp, but SceneConfig.warp_scenes is "
                         f"{scene.config.warp_scenes} (its contact buffer would drop contacts): set warp_scenes >= "
                         f"{num_scenes}")  # fmt: skip


def contact_overflow(scene: Scene, data: mjx.Data) -> jax.Array:
    """Whether the step's contacts filled Warp's shared buffer (some were dropped); False under MJX-JAX."""
    if scene.warp_blank is None:
        return jnp.zeros((), bool)
    i = data._impl
    return jnp.reshape(i.nacon, ()) >= i.naconmax


# ----------------------------------------------------------------------------- reset


def _yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1)


def sample_object_poses(scene: Scene, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Random upright resting poses, one object per distinct cell of the bin: never overlapping.

    Returns (positions [n, 3] m, quaternions [n, 4]).
    """
    k_cell, k_jit, k_yaw = jax.random.split(key, 3)
    n = scene.num_objects
    cells = jnp.asarray(scene.placement_cells)
    chosen = jax.random.permutation(k_cell, cells.shape[0])[:n]
    slack = jnp.asarray(scene.placement_slack_m)[None, :] - jnp.asarray(scene.object_footprint_m)[:, None]
    slack = slack - 0.5 * scene.config.placement_gap_m
    xy = cells[chosen] + jax.random.uniform(k_jit, (n, 2), minval=-1.0, maxval=1.0) * slack
    pos = jnp.concatenate([xy, jnp.full((n, 1), 5e-4)], axis=1)
    return pos, _yaw_quat(jax.random.uniform(k_yaw, (n,), minval=-jnp.pi, maxval=jnp.pi))


def sample_hand_start(scene: Scene, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Random safe flange pose above the bin, fingers pointing down: (position [3], quat [4])."""
    cfg = scene.config
    k_xy, k_z, k_yaw, k_tilt = jax.random.split(key, 4)
    half = jnp.asarray(cfg.bin.inner_half_m) - 0.08
    xy = jnp.asarray(cfg.bin.center_m) + jax.random.uniform(k_xy, (2,), minval=-1.0, maxval=1.0) * half
    lo, hi = cfg.start_clearance_m
    tip_z = cfg.bin.wall_height_m + jax.random.uniform(k_z, (), minval=lo, maxval=hi)
    tilt = jax.random.uniform(k_tilt, (2,), minval=-1.0, maxval=1.0) * cfg.start_tilt_rad / jnp.sqrt(2.0)
    yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi / 2, maxval=jnp.pi / 2)
    quat = quat_mul(axis_angle_to_quat(jnp.array([tilt[0], tilt[1], 0.0])), quat_mul(_yaw_quat(yaw), TOOL_DOWN_QUAT))
    # Flange height such that the lowest point of the hand's reach is at tip_z.
    down = -quat_rotate(quat, jnp.array([0.0, 0.0, 1.0]))[2]
    z = tip_z + FINGER_REACH_M * down
    return jnp.concatenate([xy, z[None]]), quat


def reset(scene: Scene, key: jax.Array) -> SimState:
    """A fresh scene: objects at random resting poses, open hand at a random safe start."""
    k_obj, k_hand = jax.random.split(key)
    m = scene.mjx_model
    obj_pos, obj_quat = sample_object_poses(scene, k_obj)
    flange_pos, flange_quat = sample_hand_start(scene, k_hand)
    arm_q = ur10e.solve_ik(jnp.asarray(ur10e.HOME_Q_RAD, jnp.float32), flange_pos, flange_quat,
                           iterations=30, damping=1e-2)  # fmt: skip
    flange_pos, flange_quat = ur10e.flange_pose(arm_q)
    qpos = jnp.asarray(scene.mj_model.qpos0, jnp.float32)
    for i, adr in enumerate(scene.object_qpos_adr):
        qpos = qpos.at[adr : adr + 3].set(obj_pos[i]).at[adr + 3 : adr + 7].set(obj_quat[i])
    a = scene.hand_qpos_adr
    qpos = qpos.at[a : a + 3].set(flange_pos).at[a + 3 : a + 7].set(flange_quat)
    data = make_data(scene).replace(
        qpos=qpos,
        mocap_pos=jnp.zeros((m.nmocap, 3)).at[scene.mocap_id].set(flange_pos),
        mocap_quat=jnp.zeros((m.nmocap, 4)).at[scene.mocap_id].set(flange_quat),
        ctrl=jnp.asarray(scene.actuator_lower, jnp.float32),
    )
    data = mjx.forward(m, data)
    return SimState(data=data, arm_q=arm_q, clipped_actions=jnp.zeros((), jnp.int32))


# ----------------------------------------------------------------------------- step


def physics_steps(scene: Scene, data: mjx.Data, n: int | None = None) -> mjx.Data:
    """`n` physics steps (default: one control period's substeps)."""
    n = scene.config.substeps if n is None else n
    with jax.named_scope("physics"):
        return jax.lax.fori_loop(0, n, lambda _, d: mjx.step(scene.mjx_model, d), data)


def apply_action(scene: Scene, state: SimState, action: jax.Array) -> SimState:
    """Turn a [12] action in [-1, 1] into a new arm configuration, mocap target and hand targets.

    action[:3]: flange translation (world, x max_translation_m); action[3:6]: rotation vector
    (world, x max_rotation_rad); action[6:]: hand actuator target change (x max_hand_rad).
    Components outside [-1, 1] are clipped and counted in `clipped_actions`.
    """
    cfg = scene.config
    if action.shape != (12,):
        raise ValueError(f"action must have shape (12,), got {action.shape}")
    clipped = jnp.sum(jnp.abs(action) > 1.0).astype(jnp.int32)
    action = jnp.clip(action, -1.0, 1.0)
    with jax.named_scope("ik"):
        pos, quat = ur10e.flange_pose(state.arm_q)
        target_pos = pos + action[:3] * cfg.max_translation_m
        target_quat = quat_mul(axis_angle_to_quat(action[3:6] * cfg.max_rotation_rad), quat)
        max_step = jnp.asarray(ur10e.MAX_SPEED_RAD_S, jnp.float32) * cfg.control_dt_s
        arm_q = ur10e.solve_ik(state.arm_q, target_pos, target_quat, iterations=cfg.ik_iterations,
                               max_step_rad=max_step)  # fmt: skip
        mocap_pos, mocap_quat = ur10e.flange_pose(arm_q)
    d = state.data
    ctrl = jnp.clip(d.ctrl + action[6:] * cfg.max_hand_rad, scene.actuator_lower, scene.actuator_upper)
    d = d.replace(
        mocap_pos=d.mocap_pos.at[scene.mocap_id].set(mocap_pos),
        mocap_quat=d.mocap_quat.at[scene.mocap_id].set(mocap_quat),
        ctrl=ctrl,
    )
    return state.replace(data=d, arm_q=arm_q, clipped_actions=state.clipped_actions + clipped)


def step(scene: Scene, state: SimState, action: jax.Array) -> SimState:
    """One control step: differential IK, then `substeps` physics steps."""
    state = apply_action(scene, state, action)
    return state.replace(data=physics_steps(scene, state.data))


def hand_joint_angles(scene: Scene, state: SimState) -> jax.Array:
    """[12] hand joint angles (rad) in `hand.HAND_JOINTS` order."""
    return state.data.qpos[jnp.asarray(scene.hand_joint_qpos_adr)]


def ee_center(scene: Scene, state: SimState) -> jax.Array:
    """[3] world position of the end-effector centre (palm centre) as simulated."""
    return state.data.site_xpos[scene.ee_site_id]


def object_poses(scene: Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """World poses of the objects' frames (footprint centre on their base) in an MJX data:
    (positions [..., n_obj, 3], quaternions [..., n_obj, 4])."""
    adr = jnp.asarray(scene.object_qpos_adr)[:, None]
    return data.qpos[..., adr + jnp.arange(3)], data.qpos[..., adr + 3 + jnp.arange(4)]


def object_positions(scene: Scene, state: SimState) -> jax.Array:
    """[..., n_obj, 3] world positions of the objects."""
    return object_poses(scene, state.data)[0]


def object_quats(scene: Scene, state: SimState) -> jax.Array:
    """[..., n_obj, 4] world orientations of the objects."""
    return object_poses(scene, state.data)[1]
