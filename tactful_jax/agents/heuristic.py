"""The heuristic exploration policy (the paper's baseline, TactoFind-like), jitted and batched.

It sees what the learned policy sees (`obs["state"]`: the newest observation's end-effector pose
and taxel readings) plus its own memory, never object poses or the privileged observation:

1. **Sweep**: a raster over the bin at a low height (rows `row_spacing_m` apart; lawn-mower, or
   with `one_way_rows` every row towards +x with the palm facing it), hand open so that the
   fingers brush whatever stands in the bin.
2. On contact (any taxel above `contact_threshold` of full scale) away from objects already
   explored, remember where, and **explore** it: visit `probes` poses on a ring around the contact
   at two heights, descending onto each, with a full grasp (close, open) at even probes and a
   partial grasp plus a wrist turn at odd ones.
   The ring is centred on the object's x, y as estimated from where the hand touches it (the
   running mean of the contact point: the active taxels' mean position by forward kinematics of
   the observed hand pose and angles), and cycled.
3. After `explore_steps` (or, with `stall_steps`, once the tactile cloud has not grown for that
   many steps), mark the place explored and resume the sweep where it left off; when the
   raster ends it starts again (with `revisit`, exploring every object again). With
   `max_objects` the sweep stops once that many objects were found and the last is refined until
   the episode ends (for an env that scores the whole tactile cloud as one reconstruction, where
   a second object's points spoil the first's).

Everything is fixed-shape (`lax` selects on a typed `HeuristicState`), so a batch of scenes runs
as one `vmap`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tactful_jax.geometry.transforms import mat_to_quat, quat_to_mat
from tactful_jax.sim import hand as hand_lib
from tactful_jax.sim import ur10e
from tactful_jax.sim.kinematics import (
    HandKinematics,
    link_actuators,
    make_hand_kinematics,
    palm_from_ee,
    taxel_positions,
)
from tactful_jax.sim.scene import EE_OFFSET_M, FINGER_REACH_M

SWEEP, EXPLORE = 0, 1
DEFLECT_SKIP_STEPS = 10
"""`HeuristicConfig.deflect_skip`: a probe is not skipped within this many steps of its start (the
back-off of the skip before takes a few steps to free the hand)."""
SWEEP_STILL_M = 0.02
"""`HeuristicConfig.sweep_stall_steps`: sweeping, the hand counts as held in place while it stays
within this of where it was when it last moved so far (a sweep moves it 2-10 mm a step)."""


@dataclasses.dataclass(frozen=True)
class HeuristicConfig:
    workspace_lower: tuple[float, float, float]
    workspace_upper: tuple[float, float, float]
    history: int
    obs_size: int = 2171
    num_taxels: int = 1062
    taxel_offset: int = 21
    """Index of f_t inside one observation (after p 9, j 6, h 6)."""
    max_translation_m: float = 0.01
    sweep_height_m: float = 0.06
    row_spacing_m: float = 0.08
    """Rows at most this far apart. Sweeping with the palm ahead, the open hand's finger pads span
    6.8 cm across (the thumb rides above the walls' top), so at `make_heuristic`'s 0.10 only an
    object narrower than 3.2 cm could pass between two rows (the paper's three are 6 cm across or more)."""
    sweep_margin_m: float = 0.06
    """Keep the raster this far inside the bin (or, without bin bounds, the workspace box)."""
    bin_lower_m: tuple[float, float] | None = None
    bin_upper_m: tuple[float, float] | None = None
    """The bin's inner walls in x, y (the raster is laid out inside them when given)."""
    wall_height_m: float = 0.15
    """Travel between distant targets happens above this height, so the hand clears the walls."""
    tip_offset_m: float = 0.0
    """Height of the end-effector centre above the open hand's fingertips: every height in this
    config (sweep, probes, travel) is a fingertip height, the commanded EE height adds this.
    `make_heuristic` sets the hand's (0.143 m): without it a sweep at 6 cm drives the fingers
    into the floor."""
    travel_clearance_m: float = 0.12
    """Travel between distant targets happens this far above the walls."""
    backoff_threshold: float = 1.01
    """A taxel above this fraction of full scale means pressing too hard: below the walls' top,
    retreat straight up for the step (above 1: off). `make_heuristic` sets 0.3, well below the
    40 N link-force limit."""
    link_backoff: float = 0.0
    """The readings (fractions of full scale) of one hand link's taxels summing above this also
    mean pressing too hard (0: off; needs `kinematics` for the taxels' links). A link's contact
    force is spread over its touching taxels, so a finger pressed flat onto an object reached the
    40 N limit with no taxel above 0.17 of full scale (CPU diagnosis, no benchmark line).
    `make_heuristic` sets 1.5 (15 N at the nominal 10 N full scale)."""
    low_speed: float = 1.0
    """Fraction of the largest step used below the walls' top (inside the bin), except upwards:
    an arm driven at full speed into an object sees a one-step force spike well past the safety limit before any
    taxel reading can trigger the retreat. `make_heuristic` sets 0.25."""
    touch_speed: float = 1.0
    """Fraction of the largest step while a taxel reads contact. `make_heuristic` sets 0.2."""
    low_turn_speed: float = 1.0
    """Fraction of the largest wrist turn (about world z: aiming the palm, the odd probes' wrist
    motion) used below the walls' top (1: uncapped). `low_speed` caps the translation only: at the
    full 0.05 rad a step an open hand's fingertip taxels, 0.10-0.12 m from the turn's axis (forward
    kinematics, tool down), move 5-6 mm a step, twice the capped translation (2.5 mm). All three force
    stops of a 4-scene CPU trace of the static experiment (seed 23, `safety_stops.jsonl`, 6068860) came
    in one step (to 50-75 N) while the wrist turned at full rate, distal links into the cup. Not yet
    measured on the GPU. `HeuristicTuning.low_turn_speed`."""
    open_speed: float = 1.0
    """Fraction of the hand's largest opening step used to open it while exploring (closing is
    guarded instead: `guarded_grasp`). A finger swinging open at full rate met a cup's wall with 54.5 N
    in one step from none (`benchmarks/safety_stops.py`, seed 7, episode 9). `HeuristicTuning.open_speed`."""
    contact_threshold: float = 0.02
    explore_steps: int = 120
    stall_steps: int = 0
    """End an exploration early once the tactile cloud has not grown for this many steps (0: off):
    no new point while the probes go round means the object is covered as far as this ring reaches
    (or it rolled away), and the time is better spent finding the others. The heuristic sees the
    cloud grow as a change of c_t between the history's two newest observations (the embedding is
    a function of the stored points alone), so it needs a history of at least 2."""
    probes: int = 6
    probe_radius_m: float = 0.05
    probe_heights_m: tuple[float, float] = (0.03, 0.07)
    explored_radius_m: float = 0.08
    max_explored: int = 4
    max_objects: int = 0
    """Objects explored before the sweep stops: the last one is then refined (its probe ring
    cycled) until the episode ends. 0: no limit. An env that scores the whole cloud as one
    reconstruction (`per_object=False`) has a second object's points spoil the first's:
    `make_heuristic` sets 1 there."""
    revisit: bool = False
    """When the raster ends, forget the explored places, so that the next pass explores every
    object again (refining each reconstruction). `make_heuristic` sets it for a per-object env."""
    wall_clearance_m: float = 0.0
    """Below the walls' top, every target keeps the end-effector centre this far inside the bin's
    inner walls in x and y, so that the fingers (which reach past the palm when curled) never
    close on a wall: a grasp there gave 36-110 N on a finger link where no taxel reads (CPU
    diagnosis of 6 episodes, 3 safety stops). `make_heuristic` sets 0.09."""
    max_rotation_rad: float = 0.05
    """The env's largest rotation per step (action 1)."""
    aim_palm: bool = False
    """While exploring, turn the wrist so that the palm faces the object (and, with
    `one_way_rows`, while sweeping, the rows' direction). `make_heuristic` sets it."""
    one_way_rows: bool = False
    """Sweep every row towards +x, returning above the walls' top, so that the palm can face the
    way the hand moves (a lawn-mower would turn it 180 degrees each row). `make_heuristic` sets it."""
    open_wall_clearance_m: float = 0.05
    """A probe whose grasp pose `wall_clearance_m` would pull off its ring (an object by a wall)
    goes in with the hand open, as close as this to the walls (the open hand's half width)."""
    open_sweep: bool = False
    """Sweep as close as `open_wall_clearance_m` to the walls once the hand is open (observed
    hand angles all below `open_hand_max`), not the grasp's `wall_clearance_m`. At the grasp's
    9 cm the rows started 1 cm past the faces of objects standing by the -x wall and ended short
    of those by the +x wall: 2 of the 5 columns of placements were seldom touched (the targets of
    2 of the 12 CPU eval scenes never, a third's in one of two runs). `make_heuristic` sets it."""
    guarded_grasp: bool = False
    """While a grasp closes, each actuated angle holds (hand action 0) once a taxel on a link it
    moves reads contact: the fingers close onto the object, not through it (needs `kinematics`).
    Closing blindly, the position servos squeeze on. Objects moved 2-9 cm (some tipped or
    lifted), mostly while explored, and their earlier points no longer lay on them: the target's
    Chamfer rose from 0.022-0.033 m to 0.06-0.11 m in 4 of 12 CPU eval scenes (an ad-hoc trace of
    3 of them, no benchmark line). `make_heuristic` sets it."""
    deflect_backoff_m: float = 0.0
    """The hand pushed off its commanded pose by more than this (m) also means pressing too hard
    (0: off): `weld_deflection`, where the observed end-effector centre (p_t) is against where the
    arm's joints (j_t) put it, the wrist force sensor's reading in effect. Taxels cover the pads, not
    the backs and sides of the links: a ring finger's proximal link swept into a static cylinder
    rose from 13 to 40 N in 15 steps with its taxels reading nothing (`benchmarks/safety_stops.py`,
    static objects, seed 13, CPU). `HeuristicTuning.deflect_backoff_m`."""
    deflect_explore: bool = False
    """Sweeping, a deflection past `deflect_backoff_m` with no taxel reading also starts an
    exploration, centred where the hand is: something stands in the way (a static object met with a
    finger's back or flank, where no taxel reads), and the probe ring turns the pads to it. Without
    it the hand backs off, comes down on the same spot and backs off again. Needs `deflect_backoff_m`."""
    deflect_skip: bool = False
    """Exploring, a deflection past `deflect_backoff_m` also ends the probe: the next pose of the ring
    follows at once (at most one skip per probe: not within `DEFLECT_SKIP_STEPS` of a probe's start).
    Without it the hand backs off and descends on the same blocked pose until the probe's time runs
    out. Needs `deflect_backoff_m`."""
    sweep_stall_steps: int = 0
    """Sweeping, a hand held within `SWEEP_STILL_M` of one place for this many steps gives up its
    waypoint and heads for the next (0: off). A static object under a waypoint (the raster's row
    ends lie on the placement grid's outer columns, x 0.5 and 0.9) or in the way of one holds the
    hand off it for good: it comes down onto the object, is pushed off (or presses) and backs off,
    the same five steps to the end of the episode. Traced on this CPU (seed 21, scenes 58 and 100
    of `raw_heuristic_h200_4f8ca08_static_sweep_seed21/`, the reflex on): both hands held over a
    distractor at the first waypoint from step ~300 to 2000, the target never touched.
    `HeuristicTuning.sweep_stall_steps`."""
    wall_touch_m: float = 0.0
    """Sweeping or exploring, a taxel within this of a bin wall's inner plane (x or y, below the
    walls' top) is the wall, not an object (0: off): its reading starts no exploration and moves no
    explored centre, and the contact is located at the other active taxels only (it still slows the
    hand and still backs it off when pressing). The open sweep's fingers reach past the palm's
    `open_wall_clearance_m` to the walls: a CPU trace (seed 21, the reflex on) started two explorations
    of the +y wall at the last row's start, ~480 steps. Needs `bin_lower_m` and `kinematics`.
    `HeuristicTuning.wall_touch_m`."""
    open_hand_max: float = 0.1
    """The hand counts as open while every observed actuated angle is below this fraction of its range."""
    kinematics: HandKinematics | None = None
    """The hand's kinematics: with it, a contact is located where the active taxels are (forward
    kinematics from p_t and h_t, as the robot would), not at the end-effector centre, which is a
    hand's length from the fingertips. `make_heuristic` sets the scene's."""
    hand_ranges: tuple[tuple[float, float], ...] = hand_lib.ACTUATOR_RANGES
    """Range of each actuated hand angle (h_t is normalised to it)."""

    def __post_init__(self):
        if self.stall_steps < 0:
            raise ValueError(f"HeuristicConfig.stall_steps must be >= 0 (0: off), got {self.stall_steps}")
        if self.stall_steps > 0 and self.history < 2:
            raise ValueError("HeuristicConfig.stall_steps needs a history of at least 2 observations "
                             f"(it compares the two newest clouds), got {self.history}")  # fmt: skip
        if self.explore_steps < 1:
            raise ValueError(f"HeuristicConfig.explore_steps must be >= 1, got {self.explore_steps}")
        if self.probes < 1:
            raise ValueError(f"HeuristicConfig.probes must be >= 1, got {self.probes}")
        if not 0 < self.low_turn_speed <= 1:
            raise ValueError(f"HeuristicConfig.low_turn_speed must be a fraction in (0, 1], got {self.low_turn_speed}")
        if not self.wall_touch_m >= 0:
            raise ValueError(f"HeuristicConfig.wall_touch_m must be >= 0 (m; 0: off), got {self.wall_touch_m}")
        if self.wall_touch_m > 0 and self.bin_lower_m is None:
            raise ValueError("HeuristicConfig.wall_touch_m needs the bin's walls (bin_lower_m, bin_upper_m)")
        if self.wall_touch_m > 0 and self.kinematics is None:
            raise ValueError("HeuristicConfig.wall_touch_m needs the hand's kinematics (where each taxel is)")
        if self.sweep_stall_steps < 0:
            raise ValueError(f"HeuristicConfig.sweep_stall_steps must be >= 0 (0: off), got {self.sweep_stall_steps}")
        if not self.deflect_backoff_m >= 0:
            raise ValueError(f"HeuristicConfig.deflect_backoff_m must be >= 0 (0: off), got {self.deflect_backoff_m}")
        for name in ("deflect_explore", "deflect_skip"):
            if getattr(self, name) and not self.deflect_backoff_m > 0:
                raise ValueError(f"HeuristicConfig.{name} reads the deflection: it needs deflect_backoff_m > 0 "
                                 f"(got {self.deflect_backoff_m})")  # fmt: skip
        if not 0 < self.sweep_height_m < self.wall_height_m:
            raise ValueError(f"HeuristicConfig.sweep_height_m {self.sweep_height_m} must lie between the floor (0) and "
                             f"the walls' top ({self.wall_height_m} m): the sweep searches inside the bin")  # fmt: skip
        if self.link_backoff > 0 and self.kinematics is None:
            raise ValueError("HeuristicConfig.link_backoff needs kinematics (the taxels' links)")
        if self.guarded_grasp and self.kinematics is None:
            raise ValueError("HeuristicConfig.guarded_grasp needs kinematics (which links each finger moves)")
        clearance = sweep_clearance(self)
        if self.bin_lower_m is not None and self.sweep_margin_m < clearance - 1e-9:
            raise ValueError(
                f"HeuristicConfig.sweep_margin_m {self.sweep_margin_m} is less than the sweep's wall clearance "
                f"{clearance} ({'open_wall_clearance_m' if self.open_sweep else 'wall_clearance_m'}): "
                "the raster's waypoints by the walls could never be reached"
            )


@struct.dataclass
class HeuristicState:
    phase: jax.Array  # [] int32 SWEEP / EXPLORE
    waypoint: jax.Array  # [] int32 next raster waypoint
    timer: jax.Array  # [] int32 steps into the exploration
    contact: jax.Array  # [3] where the explored contact was (m)
    centre: jax.Array  # [2] running mean of the contact's x, y while touching the object (m)
    touches: jax.Array  # [] int32 steps touching during this exploration
    stall: jax.Array  # [] int32 steps of this exploration since the tactile cloud last grew
    objects: jax.Array  # [] int32 explorations started
    explored: jax.Array  # [max_explored, 3]
    explored_mask: jax.Array  # [max_explored] bool
    anchor: jax.Array  # [3] where the sweeping hand last moved SWEEP_STILL_M from (m)
    still: jax.Array  # [] int32 steps sweeping within SWEEP_STILL_M of anchor
    # the tuning knobs (SWEEP_KNOBS), from the config: in the state so that scenes of one batch may
    # differ in them (`sweep`: several tunings in one compiled rollout)
    explore_steps: jax.Array  # [] int32
    stall_steps: jax.Array  # [] int32 (0: off)
    low_speed: jax.Array  # [] float32
    open_speed: jax.Array  # [] float32
    probes: jax.Array  # [] int32
    deflect_backoff_m: jax.Array  # [] float32 (0: off)
    deflect_explore: jax.Array  # [] bool
    deflect_skip: jax.Array  # [] bool
    sweep_stall_steps: jax.Array  # [] int32 (0: off)
    wall_touch_m: jax.Array  # [] float32 (0: off)
    low_turn_speed: jax.Array  # [] float32 (1: uncapped)


SWEEP_KNOBS = ("explore_steps", "stall_steps", "low_speed", "open_speed", "probes", "deflect_backoff_m",
               "deflect_explore", "deflect_skip", "sweep_stall_steps", "wall_touch_m", "low_turn_speed")  # fmt: skip
"""The config's fields its state carries, and act reads from the state: tunings that differ only in
these run as one compiled policy (`sweep`)."""


def sweep_clearance(config: HeuristicConfig) -> float:
    """How close to the bin's inner walls (x, y) the sweep may take the end-effector centre (m)."""
    if config.wall_clearance_m <= 0:
        return 0.0
    return config.open_wall_clearance_m if config.open_sweep else config.wall_clearance_m


def raster(config: HeuristicConfig) -> np.ndarray:
    """Waypoints over the bin (NumPy, static): [n, 3] metres. The rows (along x) are spread
    evenly from one margin to the other in y, at most `row_spacing_m` apart."""
    if config.bin_lower_m is not None:
        lo = np.asarray(config.bin_lower_m[:2]) + config.sweep_margin_m
        hi = np.asarray(config.bin_upper_m[:2]) - config.sweep_margin_m
    else:
        lo = np.asarray(config.workspace_lower[:2]) + config.sweep_margin_m
        hi = np.asarray(config.workspace_upper[:2]) - config.sweep_margin_m
    n_rows = int(np.ceil((hi[1] - lo[1]) / config.row_spacing_m - 1e-6)) + 1
    ys = np.linspace(lo[1], hi[1], max(n_rows, 1))
    z = config.sweep_height_m + config.tip_offset_m
    pts = []
    for i, y in enumerate(ys):
        if config.one_way_rows:  # every row towards +x, back above the walls' top
            up = config.wall_height_m + 0.02 + config.tip_offset_m
            y_next = ys[(i + 1) % len(ys)]
            pts += [(lo[0], y, z), (hi[0], y, z), (hi[0], y, up), (lo[0], y_next, up)]
        else:
            xs = (lo[0], hi[0]) if i % 2 == 0 else (hi[0], lo[0])
            pts += [(xs[0], y, z), (xs[1], y, z)]
    return np.asarray(pts, np.float32)


def init_state(config: HeuristicConfig) -> HeuristicState:
    return HeuristicState(
        phase=jnp.int32(SWEEP),
        waypoint=jnp.int32(0),
        timer=jnp.int32(0),
        contact=jnp.zeros(3),
        centre=jnp.zeros(2),
        touches=jnp.int32(0),
        stall=jnp.int32(0),
        objects=jnp.int32(0),
        explored=jnp.zeros((config.max_explored, 3)),
        explored_mask=jnp.zeros(config.max_explored, bool),
        anchor=jnp.full(3, jnp.inf),
        still=jnp.int32(0),
        explore_steps=jnp.int32(config.explore_steps),
        stall_steps=jnp.int32(config.stall_steps),
        low_speed=jnp.float32(config.low_speed),
        open_speed=jnp.float32(config.open_speed),
        probes=jnp.int32(config.probes),
        deflect_backoff_m=jnp.float32(config.deflect_backoff_m),
        deflect_explore=jnp.bool_(config.deflect_explore),
        deflect_skip=jnp.bool_(config.deflect_skip),
        sweep_stall_steps=jnp.int32(config.sweep_stall_steps),
        wall_touch_m=jnp.float32(config.wall_touch_m),
        low_turn_speed=jnp.float32(config.low_turn_speed),
    )


def sweep(configs) -> tuple[HeuristicConfig, HeuristicState]:
    """Several heuristics as one: (the first config, their initial states stacked [len(configs)]).
    `act` with that config on a scene whose state is the i-th acts as `act` with configs[i], so one
    compiled rollout evaluates every tuning (`tactful eval --sweep`). The configs may differ only in
    SWEEP_KNOBS (and their kinematics, which must be the same hand's)."""
    configs = list(configs)
    if not configs:
        raise ValueError("heuristic.sweep needs at least one config")
    base = configs[0]
    keep = [f.name for f in dataclasses.fields(HeuristicConfig) if f.name not in (*SWEEP_KNOBS, "kinematics")]
    for i, c in enumerate(configs[1:], 1):
        differ = [n for n in keep if getattr(c, n) != getattr(base, n)]
        if differ:
            raise ValueError(f"heuristic.sweep: config {i} differs from the first in {differ}; a sweep varies only "
                             f"{list(SWEEP_KNOBS)} (one compiled policy)")  # fmt: skip
    return base, jax.tree.map(lambda *x: jnp.stack(x), *[init_state(c) for c in configs])


def _newest_ee(config: HeuristicConfig, policy_obs: jax.Array):
    """(the newest observation [obs_size], its end-effector centre [3] m: p_t's box mapping undone)."""
    o = policy_obs[(config.history - 1) * config.obs_size : config.history * config.obs_size]
    lo, hi = jnp.asarray(config.workspace_lower), jnp.asarray(config.workspace_upper)
    return o, lo + (o[:3] + 1.0) * 0.5 * (hi - lo)


def _newest(config: HeuristicConfig, policy_obs: jax.Array):
    """(ee [3], taxels [N], palm direction [2], taxel positions [N, 3] or None, hand angles h_t [6])."""
    o, ee = _newest_ee(config, policy_obs)
    taxels = o[config.taxel_offset : config.taxel_offset + config.num_taxels]
    hand = o[config.taxel_offset - len(config.hand_ranges) : config.taxel_offset]  # h_t, just before f_t
    return ee, taxels, palm_direction(o[3:9]), _taxel_world(config, o, ee, hand), hand


def weld_deflection(config: HeuristicConfig, policy_obs: jax.Array) -> jax.Array:
    """[] metres the hand is pushed off its commanded pose, from the newest observation: the
    observed end-effector centre (p_t) against the arm's flange pose (forward kinematics of j_t)
    carrying the end-effector offset. The simulated hand follows the flange through a soft weld, so
    a force on it shows as this offset, as a wrist force sensor would read it on the robot."""
    o, ee = _newest_ee(config, policy_obs)
    pos, quat = ur10e.flange_pose(o[9:15] * (2 * jnp.pi))
    return jnp.linalg.norm(ee - (pos + quat_to_mat(quat) @ jnp.asarray(EE_OFFSET_M, jnp.float32)))


def cloud_grew(config: HeuristicConfig, policy_obs: jax.Array) -> jax.Array:
    """[] bool: the tactile cloud's embedding c_t differs between the history's two newest
    observations (new points were stored), or the older one is not yet valid."""
    d, k = config.obs_size, config.history
    start = config.taxel_offset + config.num_taxels  # c_t follows f_t
    new, old = policy_obs[(k - 1) * d + start : k * d], policy_obs[(k - 2) * d + start : (k - 1) * d]
    return jnp.any(new != old) | (policy_obs[k * d + k - 2] <= 0)


def _taxel_world(config: HeuristicConfig, o: jax.Array, ee: jax.Array, h: jax.Array) -> jax.Array | None:
    """[N, 3] the taxels' positions (forward kinematics of the observed hand pose and angles), or None
    without kinematics."""
    if config.kinematics is None:
        return None
    r = jnp.asarray(config.hand_ranges)
    actuated = r[:, 0] + h * (r[:, 1] - r[:, 0])
    rot = euler_matrix(o[3:9])
    pos, _ = taxel_positions(config.kinematics, palm_from_ee(config.kinematics, ee, rot), mat_to_quat(rot), actuated)
    return pos


def _contact_point(config: HeuristicConfig, ee: jax.Array, taxels: jax.Array, pos: jax.Array | None) -> jax.Array:
    """Where the hand touches: the reading-weighted mean of the active taxels' positions `pos`, or the
    end-effector centre without kinematics or contact."""
    if pos is None:
        return ee
    w = jnp.where(taxels > config.contact_threshold, taxels, 0.0)
    total = jnp.sum(w)
    return jnp.where(total > 0, w @ pos / jnp.where(total > 0, total, 1.0), ee)


def on_walls(config: HeuristicConfig, wall_touch_m: jax.Array, points: jax.Array) -> jax.Array:
    """[...] bool: `points` [..., 3] within `wall_touch_m` of (or past) a bin wall's inner plane in x or
    y, below the walls' top (`HeuristicConfig.wall_touch_m`; all False when it is 0 or there is no bin)."""
    if config.bin_lower_m is None:
        return jnp.zeros(points.shape[:-1], bool)
    lo, hi = jnp.asarray(config.bin_lower_m[:2]), jnp.asarray(config.bin_upper_m[:2])
    gap = jnp.min(jnp.concatenate([points[..., :2] - lo, hi - points[..., :2]], axis=-1), axis=-1)
    return (wall_touch_m > 0) & (gap < wall_touch_m) & (points[..., 2] < config.wall_height_m)


def euler_matrix(sin_cos: jax.Array) -> jax.Array:
    """R = Rz(yaw) Ry(pitch) Rx(roll) [3, 3] from p_t's sin and cos of roll, pitch, yaw."""
    (sr, sp, sy), (cr, cp, cy) = sin_cos[:3], sin_cos[3:6]
    return jnp.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])  # fmt: skip


def palm_direction(sin_cos: jax.Array) -> jax.Array:
    """The palm normal (hand +y, the side the fingers close towards) in world x, y, from p_t's
    sin and cos of the flange's roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    return euler_matrix(sin_cos)[:2, 1]  # the second column's x and y rows


def probe_steps(explore_steps, probes):
    """Steps of one probe of the ring (at least 1): what `probe_phase` and `deflect_skip` count in."""
    return jnp.maximum(explore_steps // probes, 1)


def probe_phase(config: HeuristicConfig, timer: jax.Array, explore_steps: jax.Array | int | None = None,
                probes: jax.Array | int | None = None):  # fmt: skip
    """(probe index, ring cycle, fraction of the probe done) `timer` steps into an exploration of
    `explore_steps` with `probes` a ring (default: the config's; a state's own, traced, in `act`)."""
    explore_steps = config.explore_steps if explore_steps is None else explore_steps
    probes = config.probes if probes is None else probes
    per_probe = probe_steps(explore_steps, probes)
    return (timer // per_probe) % probes, timer // (per_probe * probes), (timer % per_probe) / per_probe


def act(config: HeuristicConfig, state: HeuristicState, policy_obs: jax.Array):
    """One step: (memory, obs["state"] [k*D + k]) -> (action [12] in [-1, 1], memory)."""
    waypoints = jnp.asarray(raster(config))
    n_wp = waypoints.shape[0]
    ee, taxels, palm, pos, hand_angles = _newest(config, policy_obs)
    touching = jnp.max(taxels) > config.contact_threshold  # anything: the hand slows
    # an object (wall_touch_m: the taxels on the walls left out): what explorations start on and learn from
    on_object = taxels if pos is None else jnp.where(on_walls(config, state.wall_touch_m, pos), 0.0, taxels)
    touch = _contact_point(config, ee, on_object, pos)
    found = jnp.max(on_object) > config.contact_threshold
    near_explored = jnp.any(
        state.explored_mask
        & (jnp.linalg.norm(state.explored[:, :2] - touch[None, :2], axis=-1) < config.explored_radius_m)
    )
    # With max_objects set, the exploration that reaches it is the last: it never ends.
    last = (config.max_objects > 0) & (state.objects >= config.max_objects)
    low = ee[2] < config.wall_height_m + config.tip_offset_m
    pushed = (state.deflect_backoff_m > 0) & (weld_deflection(config, policy_obs) > state.deflect_backoff_m) & low
    bumped = state.deflect_explore & pushed  # met, where a taxel reads or not: explore there too
    start = (state.phase == SWEEP) & (found | bumped) & ~near_explored & ~last
    phase = jnp.where(start, EXPLORE, state.phase)
    contact = jnp.where(start, touch, state.contact)
    timer = jnp.where(start, 0, state.timer)
    objects = state.objects + start.astype(jnp.int32)
    # The object's x, y: the running mean of the contact's while touching it.
    learn = (phase == EXPLORE) & found & ~start
    touches = jnp.where(start, 1, state.touches + learn.astype(jnp.int32))
    centre = jnp.where(start, touch[:2],
                       jnp.where(learn, state.centre + (touch[:2] - state.centre) / touches, state.centre))  # fmt: skip

    # Steps since the cloud last grew, while exploring (from the exploration's start).
    stall = state.stall
    if config.history >= 2:  # counted whether or not state.stall_steps ends explorations (0: off)
        stall = jnp.where(start | (phase != EXPLORE) | cloud_grew(config, policy_obs), 0, stall + 1)

    # Sweep target: the current waypoint; advance when reached, or (sweep_stall_steps) once the hand
    # has been held in one place that long: something stands on or before the waypoint.
    wp = waypoints[state.waypoint % n_wp]
    reached = jnp.linalg.norm(ee - wp) < 0.015
    moved = (phase != SWEEP) | (jnp.linalg.norm(ee - state.anchor) > SWEEP_STILL_M)
    still = jnp.where(moved, 0, state.still + 1)
    held = (state.sweep_stall_steps > 0) & (phase == SWEEP) & (still >= state.sweep_stall_steps)
    advance = (phase == SWEEP) & (reached | held)
    anchor = jnp.where(moved, ee, state.anchor)
    still = jnp.where(advance, 0, still)
    waypoint = jnp.where(advance, (state.waypoint + 1) % n_wp, state.waypoint)
    forget = config.revisit & advance & (state.waypoint + 1 >= n_wp)

    # Explore target: probe i on a ring around the object, descending within each probe; the ring
    # is cycled (each cycle turned by half a probe and alternately at 0.6 of the radius).
    probe, cycle, frac = probe_phase(config, timer, state.explore_steps, state.probes)
    ang = 2 * jnp.pi * (probe + 0.5 * (cycle % 2)) / state.probes
    radius = config.probe_radius_m * jnp.where((cycle // 2) % 2 == 1, 0.6, 1.0)
    heights = jnp.asarray(config.probe_heights_m)
    high = heights[probe % 2] + config.tip_offset_m
    z = jnp.where(frac < 0.4, high + 0.05, high)  # come in from above, then settle
    ring = centre + radius * jnp.stack([jnp.cos(ang), jnp.sin(ang)])
    probe_target = jnp.concatenate([ring, z[None]])
    target = jnp.where(phase == EXPLORE, probe_target, waypoints[waypoint % n_wp])
    # Far from the target (more than one probe ring away in x, y): travel above the walls first,
    # unless both ends are inside the bin (then the hand sweeps low between them: that is the search).
    far = jnp.linalg.norm(target[:2] - ee[:2]) > 2 * config.probe_radius_m
    if config.bin_lower_m is not None:
        blo, bhi = jnp.asarray(config.bin_lower_m[:2]), jnp.asarray(config.bin_upper_m[:2])
        inside = lambda p: jnp.all((p[:2] > blo) & (p[:2] < bhi))  # noqa: E731
        far = far & ~(inside(ee) & inside(target))
    travel_z = config.wall_height_m + config.travel_clearance_m + config.tip_offset_m
    target = target.at[2].set(jnp.where(far, jnp.maximum(target[2], travel_z), target[2]))
    near_wall = jnp.zeros((), bool)
    if config.bin_lower_m is not None and config.wall_clearance_m > 0:
        # A grasp keeps wall_clearance_m; a probe whose grasp pose would be pulled off the ring by
        # that goes in open-handed instead, as close as open_wall_clearance_m.
        below_top = target[2] < config.wall_height_m + config.tip_offset_m
        grasp_xy = jnp.clip(target[:2], blo + config.wall_clearance_m, bhi - config.wall_clearance_m)
        open_xy = jnp.clip(target[:2], blo + config.open_wall_clearance_m, bhi - config.open_wall_clearance_m)
        near_wall = below_top & (phase == EXPLORE) & jnp.any(jnp.abs(grasp_xy - target[:2]) > 1e-3)
        # Sweeping with the hand open, as close as a probe that goes in open-handed.
        open_sweep = config.open_sweep & (phase == SWEEP) & jnp.all(hand_angles < config.open_hand_max)
        kept = jnp.where(near_wall | open_sweep, open_xy, grasp_xy)
        target = target.at[:2].set(jnp.where(below_top, kept, target[:2]))
    step = (target - ee) / config.max_translation_m
    speed = jnp.where(touching, config.touch_speed, jnp.where(low, state.low_speed, 1.0))
    # Rising, nothing is in the way (the hand came down through that space): full speed unless
    # touching. The one-way rows' climbs out of the bin and back took ~110 of each row's ~250 steps.
    up_speed = jnp.where(touching, config.touch_speed, 1.0)
    translate = jnp.clip(step, -speed, jnp.stack([speed, speed, up_speed]))
    pressing = jnp.max(taxels) > config.backoff_threshold
    link = None if config.kinematics is None else jnp.asarray(config.kinematics.taxel_link)
    if config.link_backoff > 0:
        per_link = jax.ops.segment_sum(taxels, link, num_segments=len(config.kinematics.parent))
        pressing = pressing | (jnp.max(per_link) > config.link_backoff)
    pressing = pressing | pushed
    # Only below the walls' top: above them nothing is pressed on but an object the hand carries
    # (a cup hooked on a finger read 3.6 N all the way up, and the retreat drove the hand out of
    # the workspace: CPU diagnosis, no benchmark line); the hand goes on to its target instead.
    pressing = pressing & low
    translate = jnp.where(pressing, jnp.array([0.0, 0.0, 1.0]), translate)

    # Hand: opening while sweeping; in a probe a full grasp at even probes, a partial one (with a
    # wrist turn) at odd ones. The hand action is a change of the finger targets: open on the way
    # in, close once settled, open again (closing on the way in poked objects with curled fingers).
    grasp = jnp.where((frac >= 0.45) & (frac < 0.8), 1.0, -1.0)
    hand_sweep = jnp.full(6, -0.2)
    hand_explore = jnp.where(probe % 2 == 0, grasp, 0.5 * grasp) * jnp.ones(6)
    if config.guarded_grasp:
        moves = jnp.asarray(link_actuators(config.kinematics, len(config.hand_ranges)))  # [B, 6]
        link_touch = jax.ops.segment_max(taxels, link, num_segments=moves.shape[0]) > config.contact_threshold
        held = jnp.any(link_touch[:, None] & moves, axis=0)  # [6] angles whose links touch
        hand_explore = jnp.where(held & (hand_explore > 0), 0.0, hand_explore)
    hand = jnp.where(phase == EXPLORE, jnp.where(near_wall, -1.0, hand_explore), hand_sweep)
    hand = jnp.where((phase == EXPLORE) & (hand < 0), state.open_speed * hand, hand)
    wrist = jnp.where((phase == EXPLORE) & (probe % 2 == 1), jnp.sin(2 * jnp.pi * frac), 0.0)
    # Aim: turn about world z so that the palm faces the object (a grasp from the ring then closes
    # the fingers onto it, not onto air), with the wrist motion of odd probes on top once aimed.
    # Sweeping one way, the palm faces +x, where the rows go: the taxel pads meet what is in the
    # way (the backs and sides of the fingers have none, and pushed objects unnoticed).
    to_obj = centre - ee[:2]
    sweep_aim = config.one_way_rows & (phase == SWEEP)
    want = jnp.where(sweep_aim, jnp.array([1.0, 0.0]), to_obj)
    err = jnp.arctan2(palm[0] * want[1] - palm[1] * want[0], palm @ want)
    aim = jnp.clip(jnp.clip(err / config.max_rotation_rad, -1.0, 1.0) + 0.3 * wrist, -1.0, 1.0)
    aiming = config.aim_palm & (((phase == EXPLORE) & (jnp.linalg.norm(to_obj) > 0.01)) | sweep_aim)
    turn = jnp.where(low, state.low_turn_speed, 1.0)
    rotate = jnp.array([0.0, 0.0, 1.0]) * jnp.clip(jnp.where(aiming, aim, wrist), -turn, turn)
    action = jnp.concatenate([translate, rotate, hand])

    # Pushed off while exploring (deflect_skip): this probe's pose is blocked, on to the next one.
    per_probe = probe_steps(state.explore_steps, state.probes)
    skip = state.deflect_skip & pushed & (phase == EXPLORE) & ~start & (timer % per_probe >= DEFLECT_SKIP_STEPS)
    timer = jnp.where(skip, (timer // per_probe + 1) * per_probe - 1, timer)
    timer = jnp.where(phase == EXPLORE, timer + 1, 0)
    finished = (phase == EXPLORE) & (timer >= state.explore_steps)
    finished = finished | ((phase == EXPLORE) & (state.stall_steps > 0) & (stall >= state.stall_steps))
    if config.max_objects > 0:
        finished = finished & (objects < config.max_objects)
    slot = jnp.argmin(state.explored_mask)  # first free slot (or 0 when full: overwrite oldest)
    slot = jnp.where(jnp.all(state.explored_mask), jnp.int32(0), slot)
    explored = jnp.where(finished, state.explored.at[slot].set(contact), state.explored)
    explored_mask = jnp.where(finished, state.explored_mask.at[slot].set(True), state.explored_mask)
    explored_mask = explored_mask & ~forget
    phase = jnp.where(finished, SWEEP, phase)
    new = state.replace(phase=phase.astype(jnp.int32), waypoint=waypoint.astype(jnp.int32),
                        timer=timer.astype(jnp.int32), contact=contact, centre=centre, touches=touches,
                        stall=stall.astype(jnp.int32), objects=objects, explored=explored,
                        explored_mask=explored_mask, anchor=anchor, still=still.astype(jnp.int32))  # fmt: skip
    return jnp.clip(action, -1.0, 1.0), new


MEMORY_FEATURES = 16
"""Values of `memory_features`."""


def memory_features(config: HeuristicConfig, state: HeuristicState) -> jax.Array:
    """What the heuristic remembers, as MEMORY_FEATURES values in about [-1, 1], for a student
    that learns to hold it (`distill.StudentConfig.memory_targets`): exploring (0/1); the
    exploration's progress (timer / explore_steps, at most 1: with max_objects the last one never
    ends); sin and cos of the phase within the probe; the probe's parity (full or partial grasp);
    sin and cos of the probe's place on the ring; the ring cycle's two bits (half-probe turn, 0.6
    radius); the ring's centre x, y and the sweep's waypoint x, y, z (workspace box to [-1, 1]);
    the fractions of explored slots used and of explorations started (out of max_explored)."""
    t = state.timer
    probe, cycle, frac = probe_phase(config, t, state.explore_steps, state.probes)
    ang = 2 * jnp.pi * probe / state.probes
    lo, hi = jnp.asarray(config.workspace_lower), jnp.asarray(config.workspace_upper)
    box = lambda p, d: 2 * (p - lo[:d]) / (hi[:d] - lo[:d]) - 1  # noqa: E731
    waypoints = jnp.asarray(raster(config))
    n = float(config.max_explored)
    return jnp.concatenate([
        jnp.stack([
            (state.phase == EXPLORE).astype(jnp.float32),
            jnp.minimum(t / state.explore_steps, 1.0),
            jnp.sin(2 * jnp.pi * frac), jnp.cos(2 * jnp.pi * frac),
            (probe % 2).astype(jnp.float32), jnp.sin(ang), jnp.cos(ang),
            (cycle % 2).astype(jnp.float32), ((cycle // 2) % 2).astype(jnp.float32),
        ]),
        box(state.centre, 2),
        box(waypoints[state.waypoint % waypoints.shape[0]], 3),
        jnp.stack([jnp.sum(state.explored_mask) / n, jnp.minimum(state.objects, n) / n]),
    ]).astype(jnp.float32)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class HeuristicTuning:
    """The heuristic's knobs an experiment sets (`ExperimentConfig.heuristic`, e.g. `--set
    '{"heuristic": {"stall_steps": 160}}'`); `make_heuristic` derives the rest from the env."""

    explore_steps: int | None = 240
    """Steps of one exploration. 240 since the GPU sweeps of ae67612 and 4f87e34 (paired scenes, 2000
    steps, scored per object): 22.2 % success against 480's 15.9 % over 320 scenes, 47 won / 27 lost,
    exact McNemar p 0.027, the confirming sweep's new scenes alone 26 / 16, p 0.16; on 384 more scenes
    (bdd5384, seeds 11 and 13) even, 47 / 45 for 480, so over all 704 scenes 92 / 74, p 0.19, with
    fewer never-touched targets at 240 in all four (`benchmarks/results/paired_episodes.jsonl`). None:
    the default before that (480 scored per object, 240 as a whole cloud), what run folders of earlier
    commits recorded as null, so that they rebuild the teacher they had."""
    stall_steps: int = 0
    """`HeuristicConfig.stall_steps`: end an exploration once the cloud has not grown for this many
    steps (0: off; a probe of the ring is explore_steps / probes steps)."""
    sweep_height_m: float = 0.035
    """Fingertip height of the sweep (m). The paper's objects stand 6-10 cm tall; the held-out torus
    2.4 cm, under the default sweep."""
    low_speed: float = 0.25
    """`HeuristicConfig.low_speed`: the fraction of the largest step used below the walls' top (the
    sweep's rows and the probes; rising is at full speed). An open hand sweeping at 0.25 met a cube
    with 42.8 N in one step from none (`benchmarks/safety_stops.py`, seed 7, episode 2)."""
    open_speed: float = 1.0
    """`HeuristicConfig.open_speed`: the fraction of the largest opening step while exploring."""
    low_turn_speed: float = 1.0
    """`HeuristicConfig.low_turn_speed`: the fraction of the largest wrist turn used below the walls'
    top (1: uncapped, the default: every committed run folder rebuilds its teacher so). Not yet measured
    on the GPU."""
    probes: int = 6
    """`HeuristicConfig.probes`: poses on the ring an exploration visits in turn, explore_steps /
    probes steps each (a descent and a grasp). Halving explore_steps at 6 probes halved each probe
    and nearly doubled the force stops (`raw_heuristic_h200_*_sweep*`); fewer probes keep a probe's length."""

    deflect_backoff_m: float = 0.0
    """`HeuristicConfig.deflect_backoff_m`: back off once the hand is pushed this far (m) off its
    commanded pose (0: off). Off by default: on 144 static-object scenes (seed 17, H200, 289a414,
    `raw_heuristic_h200_289a414_static_sweep_seed17/`) 0.8, 1.2 and 2 mm cut the force stops from
    45 % to 32-41 % but the saved scenes timed out, and success fell from 29.9 % to 26-28 % (none
    significant: won/lost 16/21, 13/16, 13/16). Half of those stops were contacts MJX's 24-pair cap had
    culled, no reflex's to catch; with every pair (`configs/paper_static.json` since 6559ce1; H100,
    `raw_heuristic_h100_6559ce1_static_allpairs_sweep_seed17/`) 1.2 mm raised success from 25.0 % to
    30.6 % (15 won / 7 lost, p 0.13) and cut the force stops from 40 % to 26 %; seeds 19 and 21 (H200,
    4f8ca08, `raw_heuristic_h200_4f8ca08_static_sweep_seed*/`) 12 / 5 and 11 / 8, so over the three 38 / 20
    (exact McNemar p 0.025): `configs/experiment_paper_static.json` sets 0.0012. On free objects
    (`paper.json`, seed 17, H200, 4f8ca08) even, 12 / 10 (16.0 % against 14.6 %), so the default stays 0:
    every committed run folder's `experiment.json` predates the knob and rebuilds its teacher with it off."""

    deflect_explore: bool = False
    """`HeuristicConfig.deflect_explore`: sweeping, a deflection with no taxel reading starts an
    exploration there (needs deflect_backoff_m > 0). Off: on 144 static-object scenes (seed 21, H200,
    4f8ca08) on top of the reflex it tied it (33 successes each)."""
    deflect_skip: bool = False
    """`HeuristicConfig.deflect_skip`: exploring, a deflection moves on to the ring's next probe
    (needs deflect_backoff_m > 0). Off: on 144 static-object scenes (seed 21, H200, 4f8ca08) it cut the
    force stops from 22 % to 19 % on top of the reflex but the saved scenes timed out (30 successes to
    the reflex's 33); with `deflect_explore` too (seed 19) 34 to the reflex's 43."""
    sweep_stall_steps: int = 0
    """`HeuristicConfig.sweep_stall_steps`: a sweeping hand held in one place this many steps heads for
    the next waypoint (0: off). Off by default so that every committed run folder rebuilds the teacher
    it had (their `experiment.json` predate the knob). On static objects a distractor under or before
    a waypoint held the hand there to the episode's end (`HeuristicConfig.sweep_stall_steps`); over the
    three static seeds' 432 episodes with the reflex a target with both distractors in earlier raster
    rows was never touched in 74 % of them, one with none in 10 % (CPU reconstruction of the scenes'
    resets against the committed episodes, README). 40 with `wall_touch_m` 0.01, on 112 static scenes
    (seed 23, H100, 3d48582, `raw_heuristic_h100_3d48582_static_stall_wall_seed23/`): 37.5 % success
    against the reflex alone's 20.5 % (23 won / 4 lost, exact McNemar p 0.0003), never-touched targets
    0.9 % against 28.6 %; `configs/experiment_paper_static.json` sets both. Each alone, and free
    objects, not measured."""
    wall_touch_m: float = 0.0
    """`HeuristicConfig.wall_touch_m`: taxels within this of a bin wall's inner plane read the wall, not
    an object (0: off): no exploration starts on them. Measured only together with `sweep_stall_steps`
    (see there)."""

    def __post_init__(self):  # refused when the experiment is loaded, before anything runs
        for name in ("low_speed", "open_speed", "low_turn_speed"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not 0 < v <= 1:
                raise ValueError(f"heuristic.{name} must be a fraction of the largest step in (0, 1], got {v!r}")
        if not isinstance(self.sweep_height_m, (int, float)) or not self.sweep_height_m > 0:
            raise ValueError(f"heuristic.sweep_height_m must be a height > 0 (m), got {self.sweep_height_m!r}")
        if self.explore_steps is not None and self.explore_steps < 1:
            raise ValueError(
                f"heuristic.explore_steps must be >= 1 (or null: the default before 240), got {self.explore_steps}"
            )
        for name in ("stall_steps", "sweep_stall_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"heuristic.{name} must be a whole number of steps >= 0 (0: off), got {v!r}")
        if not isinstance(self.probes, int) or self.probes < 1:
            raise ValueError(f"heuristic.probes must be a whole number of ring poses >= 1, got {self.probes!r}")
        for name in ("deflect_backoff_m", "wall_touch_m"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not v >= 0:
                raise ValueError(f"heuristic.{name} must be a distance >= 0 (m; 0: off), got {v!r}")
        for name in ("deflect_explore", "deflect_skip"):
            v = getattr(self, name)
            if not isinstance(v, bool):
                raise ValueError(f"heuristic.{name} must be true or false, got {v!r}")
            if v and not self.deflect_backoff_m > 0:
                raise ValueError(f"heuristic.{name} reads the deflection: it needs deflect_backoff_m > 0, got "
                                 f"{self.deflect_backoff_m!r}")  # fmt: skip


def label(tuning: HeuristicTuning) -> str:
    """The method's name in evaluations: 'heuristic', or with its knobs that differ from the
    defaults, e.g. 'heuristic_stall_steps_160' (so a tuned baseline is never read as the baseline)."""
    changed = [f"{f.name}_{getattr(tuning, f.name)}" for f in dataclasses.fields(tuning)
               if getattr(tuning, f.name) != f.default]  # fmt: skip
    return "_".join(["heuristic", *changed])


def make_heuristic(env, tuning: HeuristicTuning | None = None) -> HeuristicConfig:
    """The heuristic's static config for a `BinSearchEnv` (workspace box, history, step size),
    with `tuning`'s knobs.

    Scored per object, it explores every object it finds (`explore_steps` each) and revisits
    them on the next pass of the raster; scored as a whole cloud, it refines the first object it
    finds until the episode ends."""
    cfg = env.config
    tuning = tuning or HeuristicTuning()
    per_object = bool(getattr(cfg, "per_object", False))
    explore_steps = tuning.explore_steps if tuning.explore_steps is not None else (480 if per_object else 240)
    return HeuristicConfig(
        workspace_lower=tuple(float(x) for x in env.workspace_lower),
        workspace_upper=tuple(float(x) for x in env.workspace_upper),
        history=cfg.history,
        max_translation_m=cfg.scene.max_translation_m,
        bin_lower_m=tuple(float(x) for x in cfg.scene.bin.lower_m[:2]),
        bin_upper_m=tuple(float(x) for x in cfg.scene.bin.upper_m[:2]),
        wall_height_m=float(cfg.scene.bin.wall_height_m),
        sweep_margin_m=0.05,
        row_spacing_m=0.10,
        open_sweep=True,
        guarded_grasp=True,
        tip_offset_m=float(FINGER_REACH_M - EE_OFFSET_M[2]),
        sweep_height_m=float(tuning.sweep_height_m),
        probe_heights_m=(0.02, 0.05),
        travel_clearance_m=0.05,
        backoff_threshold=0.3,
        link_backoff=1.5,
        max_objects=0 if per_object else 1,
        revisit=per_object,
        wall_clearance_m=0.09,
        aim_palm=True,
        one_way_rows=True,
        low_speed=float(tuning.low_speed),
        open_speed=float(tuning.open_speed),
        touch_speed=0.2,
        max_rotation_rad=float(cfg.scene.max_rotation_rad),
        explore_steps=explore_steps,
        stall_steps=tuning.stall_steps,
        probes=tuning.probes,
        deflect_backoff_m=float(tuning.deflect_backoff_m),
        deflect_explore=tuning.deflect_explore,
        deflect_skip=tuning.deflect_skip,
        sweep_stall_steps=tuning.sweep_stall_steps,
        wall_touch_m=float(tuning.wall_touch_m),
        low_turn_speed=float(tuning.low_turn_speed),
        kinematics=make_hand_kinematics(env.scene.mj_model),
    )
