"""The distilled student in plain NumPy: features, tactile cloud, forward pass, artefact I/O.

This module imports NumPy and the standard library only (no JAX, no MuJoCo), so that a robot
computer runs it from the exported artefact alone. `tactful_jax.agents.distill` trains the same
network in JAX and checks, in the tests, that both give the same numbers.

Student input. One *frame* (`frame_size` values) is what the hardware gives at a tick:

  p (9)    tool-centre point (end-effector centre) in the workspace box mapped to [-1, 1] (3),
           sin (3) and cos (3) of the flange's xyz Euler angles;
  j (6)    UR10e joint angles / 2 pi;
  h (6)    the hand's six actuated joint angles mapped to [0, 1] over their ranges;
  f (1062) the raw 12-bit taxel frame / 4095, in the vendor's order;
  g (2F+7) features of the tactile cloud the student builds itself: mean and max over points of
           cos(u W + b) (F each), log(1 + n) / log(1 + capacity), centroid (3) and spread (3) of
           u, where u is a point in the workspace box mapped to [-1, 1].

The first 1083 values are exactly the first 1083 of the teacher's observation o_t. The network
sees the last `frames` frames, oldest first (at the start of an episode the first frame fills
the missing ones), or with `frame_offsets` the frames that many ticks (control steps) back,
oldest first, the newest 0 (`FrameHistory` keeps them), through an MLP with ReLU hidden layers
and a tanh output: the 12 actions in [-1, 1] (delta end-effector pose, delta hand targets;
scaled by `action_scale`).

A recurrent student (`recurrent` H > 0 in its config) has a GRU cell of H units between the last
hidden layer and the tanh output, so that it remembers beyond its frames (where it has swept, how
long it has probed a contact): `act(window, memory)` reads and updates the state `new_memory()`
gives at the start of an episode (zeros, as in training). The cell is PyTorch's and ONNX's GRU
(`linear_before_reset`): r, z, n gates in that order in `gru_wi` [E, 3H], `gru_wh` [H, 3H],
`gru_bi`, `gru_bh` [3H]:
  r = sigmoid(x Wi_r + bi_r + h Wh_r + bh_r),  z = sigmoid(x Wi_z + bi_z + h Wh_z + bh_z),
  n = tanh(x Wi_n + bi_n + r * (h Wh_n + bh_n)),  h' = (1 - z) n + z h.

Guard (`guard` in `student.json`, optional): the heuristic teacher's contact reflexes applied to
the network's action from the newest frame alone (`guard_action`): below the walls' top the
translation is held to `low_speed` of its largest step (upwards free) and may not take the
end-effector centre closer than `wall_clearance_m` to the bin's inner walls (back in is free),
while any taxel reads contact it is held to `touch_speed`, and a taxel above `backoff_threshold`
of full scale, or one hand link's taxels summing above `link_backoff`, below the walls' top,
replaces it with a retreat straight up. The teacher's own actions obey these rules (its targets
below the walls' top keep that clearance), so the guard only moves a student's action towards the
teacher's; it is the part of the teacher a 40 N force limit leaves no step to learn.

Artefact (a folder): `student.json` (format, layer sizes, feature constants, workspace, bin,
action scales, hand ranges, the vendor taxel order, the guard) and `student.npz` (weights).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np

FORMAT = "tactful-student-1"
NUM_TAXELS = 1062
FULL_SCALE_COUNTS = 4095
PROPRIO_SIZE = 9 + 6 + 6
"""p, j, h: the values before the taxel frame."""


class ArtefactError(ValueError):
    """A student artefact is missing, incomplete or of another format."""


# ----------------------------------------------------------------------------- geometry


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """[3, 3] rotation of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_xyz(q: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) of a quaternion, as the env computes them."""
    r = quat_to_mat(q)
    return np.array([np.arctan2(r[2, 1], r[2, 2]), np.arcsin(np.clip(-r[2, 0], -1, 1)), np.arctan2(r[1, 0], r[0, 0])])


def _box_sdf(p: np.ndarray, centre, half) -> np.ndarray:
    d = np.abs(p - np.asarray(centre)) - np.asarray(half)
    return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(np.max(d, axis=-1), 0.0)


def bin_walls(bin_spec: dict) -> tuple[np.ndarray, np.ndarray]:
    """The bin's four wall boxes: centres and half extents [4, 3] (m)."""
    cx, cy = bin_spec["center_m"]
    hx, hy = bin_spec["inner_half_m"]
    h, t = bin_spec["wall_height_m"], bin_spec["wall_thickness_m"]
    centres = [(cx + hx + t / 2, cy, h / 2), (cx - hx - t / 2, cy, h / 2), (cx, cy + hy + t / 2, h / 2),
               (cx, cy - hy - t / 2, h / 2)]  # fmt: skip
    halves = [(t / 2, hy + t, h / 2), (t / 2, hy + t, h / 2), (hx + t, t / 2, h / 2), (hx + t, t / 2, h / 2)]
    return np.asarray(centres), np.asarray(halves)


def bin_sdf(bin_spec: dict, points: np.ndarray, walls: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Signed distance (m) of points [P, 3] to the bin's floor plane (z = 0) and wall boxes
    (`walls`: `bin_walls(bin_spec)`, precomputed by a caller that asks often)."""
    centres, halves = bin_walls(bin_spec) if walls is None else walls
    walls_d = _box_sdf(points[:, None, :], centres, halves)  # [P, 4]
    return np.minimum(points[:, 2], walls_d.min(axis=1))


# ----------------------------------------------------------------------------- features


def cloud_features(points: np.ndarray, count: int, lower, upper, w: np.ndarray, b: np.ndarray, capacity: int):
    """[2F + 7] features of the cloud `points[:count]` (see the module docstring)."""
    lower, upper = np.asarray(lower, np.float32), np.asarray(upper, np.float32)
    u = (2 * (points[:count] - lower) / (upper - lower) - 1).astype(np.float32)
    n_feat = w.shape[1]
    if count == 0:
        return np.zeros(2 * n_feat + 7, np.float32)
    feat = np.cos(u @ w + b)
    n = np.float32(np.log1p(count) / np.log1p(capacity))
    centroid = u.mean(axis=0)
    spread = np.sqrt(np.maximum((u * u).mean(axis=0) - centroid**2, 0.0))
    return np.concatenate([feat.mean(0), feat.max(0), [n], centroid, spread]).astype(np.float32)


class TactileCloud:
    """The student's own tactile cloud, built on the robot as the env builds its own: taxels whose
    counts exceed `threshold_counts` are contact points at their world positions, points within
    `bin_margin_m` of the (known) bin are dropped, and a point joins when it is farther than
    `novelty_m` from every stored point (first come, first kept, in taxel order) until `capacity`.

    With `encoder` (lower, upper, rff_w, rff_b, as `cloud_features` takes them) the cloud keeps its
    features as it grows: the cloud only ever gains points, so the sums and maxima over points of
    cos(u W + b), u and u^2 are updated with the new points alone and `features()` costs O(F), not
    O(n F) as `cloud_features` on the whole cloud does (which it equals, up to float32 rounding)."""

    def __init__(
        self, capacity: int, novelty_m: float, threshold_counts: float, bin_spec: dict, bin_margin_m: float,
        encoder: tuple | None = None,
    ):  # fmt: skip
        self.points = np.zeros((capacity, 3), np.float32)
        self.count = 0
        self.capacity, self.novelty_m = capacity, novelty_m
        self.threshold_counts, self.bin_spec, self.bin_margin_m = threshold_counts, bin_spec, bin_margin_m
        self._walls = bin_walls(bin_spec)
        self.encoder = None
        if encoder is not None:
            lower, upper, w, b = encoder
            self.encoder = (np.asarray(lower, np.float32), np.asarray(upper, np.float32), w, b)
            self._sum = np.zeros(w.shape[1])  # float64 running sums over points
            self._max = np.full(w.shape[1], -np.inf, np.float32)
            self._u_sum, self._u_sq = np.zeros(3), np.zeros(3)

    def update(self, counts: np.ndarray, taxel_pos: np.ndarray) -> int:
        """Add the frame's contact points; returns how many were new."""
        room = self.capacity - self.count
        cand = np.asarray(taxel_pos[counts > self.threshold_counts], np.float32)
        if room <= 0 or not len(cand):
            return 0
        cand = cand[bin_sdf(self.bin_spec, cand, self._walls) > self.bin_margin_m]
        far = self._far(cand)
        # and from the frame's earlier candidates that joined (in taxel order)
        r2 = np.float32(self.novelty_m) ** 2
        conflict = (((cand[:, None] - cand[None]) ** 2).sum(axis=2) <= r2).tolist()
        keep: list[int] = []
        for i in np.flatnonzero(far).tolist():
            if len(keep) == room:
                break
            row = conflict[i]
            if not any(row[j] for j in keep):
                keep.append(i)
        new = cand[keep]
        self.points[self.count : self.count + len(new)] = new
        self.count += len(new)
        if self.encoder is not None and len(new):
            lower, upper, w, b = self.encoder
            u = (2 * (new - lower) / (upper - lower) - 1).astype(np.float32)
            feat = np.cos(u @ w + b)
            self._sum += feat.sum(axis=0, dtype=np.float64)
            self._max = np.maximum(self._max, feat.max(axis=0))
            self._u_sum += u.sum(axis=0, dtype=np.float64)
            self._u_sq += (u.astype(np.float64) ** 2).sum(axis=0)
        return len(new)

    def _far(self, cand: np.ndarray) -> np.ndarray:
        """[K] whether each candidate is farther than novelty_m from every stored point: squared
        distances |c|^2 - 2 c.p + |p|^2 (bin-centred, one matrix product) among the stored points in
        the candidates' bounding box grown by novelty_m, and where that is within rounding of the
        radius, the exact sum of squared differences (the simulator's formula)."""
        r2 = np.float32(self.novelty_m) ** 2
        if not self.count or not len(cand):
            return np.ones(len(cand), bool)
        stored = self.points[: self.count]
        r = np.float32(self.novelty_m)
        stored = stored[np.all((stored >= cand.min(0) - r) & (stored <= cand.max(0) + r), axis=1)]
        if not len(stored):
            return np.ones(len(cand), bool)
        centre = np.float32([*self.bin_spec["center_m"], 0.0])
        c, q = cand - centre, stored - centre
        d2 = ((c * c).sum(1)[:, None] - 2 * (c @ q.T) + (q * q).sum(1)[None]).min(axis=1)
        far = d2 > r2
        # the expansion's float32 error is a few 6e-8 of |c|^2 + |p|^2 + 2|c.p| (< 2 m^2 about the bin):
        # under 1e-6 m^2; candidates within 4e-6 of the radius (r^2 is 2.5e-5 at 5 mm) are recomputed
        for i in np.flatnonzero(np.abs(d2 - r2) < 4e-6):
            far[i] = ((stored - cand[i]) ** 2).sum(axis=1).min() > r2
        return far

    def features(self) -> np.ndarray:
        """[2F + 7] features of the cloud (`cloud_features`), from the running sums; needs `encoder`."""
        if self.encoder is None:
            raise ValueError("this TactileCloud has no encoder: build it with NumpyStudent.new_cloud()")
        n_feat = self._sum.shape[0]
        if self.count == 0:
            return np.zeros(2 * n_feat + 7, np.float32)
        centroid = self._u_sum / self.count
        spread = np.sqrt(np.maximum(self._u_sq / self.count - centroid**2, 0.0))
        n = np.log1p(self.count) / np.log1p(self.capacity)
        return np.concatenate([self._sum / self.count, self._max, [n], centroid, spread]).astype(np.float32)


# ----------------------------------------------------------------------------- the network


def frame_offsets(frames: int, offsets=None) -> tuple[int, ...]:
    """Ticks back of the frames a student sees, oldest first: `offsets`, or the last `frames`.
    Raises ValueError unless the offsets are `frames` many, strictly decreasing to 0."""
    if offsets is None:
        return tuple(range(frames - 1, -1, -1))
    offsets = tuple(int(o) for o in offsets)
    if len(offsets) != frames:
        raise ValueError(f"frame_offsets {list(offsets)} give {len(offsets)} frames, frames is {frames}")
    if offsets[-1] != 0 or any(a <= b for a, b in zip(offsets[:-1], offsets[1:], strict=True)):
        raise ValueError(f"frame_offsets must decrease strictly to 0 (oldest first, newest 0): {list(offsets)}")
    return offsets


class FrameHistory:
    """The frames a student needs, the newest `max(offsets) + 1`; `push` adds one and returns the
    student's input. Before there are enough, the first frame stands in for the missing older ones
    (as in training)."""

    def __init__(self, offsets: tuple[int, ...]):
        self.offsets = np.asarray(offsets)
        self.frames: np.ndarray | None = None

    def push(self, frame: np.ndarray) -> np.ndarray:
        """Add the newest frame; returns the window [len(offsets), frame_size]."""
        if self.frames is None:
            self.frames = np.repeat(np.asarray(frame, np.float32)[None], int(self.offsets[0]) + 1, axis=0)
        else:
            self.frames = np.concatenate([self.frames[1:], np.asarray(frame, np.float32)[None]])
        return self.frames[len(self.frames) - 1 - self.offsets]


GUARD_KEYS = ("low_speed", "touch_speed", "contact_threshold", "backoff_threshold", "link_backoff", "wall_clearance_m",
              "wall_top_m", "bin_lower_m", "bin_upper_m", "workspace_lower", "workspace_upper", "max_translation_m",
              "taxel_link", "links")  # fmt: skip


def check_guard(guard: dict) -> None:
    """Refuse a guard (`student.json`'s `guard`) that lacks a key or holds a value out of range."""
    missing = [k for k in GUARD_KEYS if k not in guard]
    if missing:
        raise ValueError(f"guard lacks {missing}")
    for k in ("low_speed", "touch_speed"):
        if not 0 < guard[k] <= 1:
            raise ValueError(f"guard {k} must be in (0, 1] (a fraction of the largest step), got {guard[k]}")
    for k in ("contact_threshold", "backoff_threshold", "link_backoff", "max_translation_m"):
        if not guard[k] > 0:
            raise ValueError(f"guard {k} must be > 0, got {guard[k]}")
    if not guard["wall_clearance_m"] >= 0:
        raise ValueError(f"guard wall_clearance_m must be >= 0, got {guard['wall_clearance_m']}")
    for a, b, n in (("bin_lower_m", "bin_upper_m", 2), ("workspace_lower", "workspace_upper", 3)):
        lo, hi = np.asarray(guard[a], float), np.asarray(guard[b], float)
        if lo.shape != (n,) or hi.shape != (n,) or not np.all(lo < hi):
            raise ValueError(f"guard {a} and {b} must be {n} values each, lower < upper, got {guard[a]}, {guard[b]}")
    link = np.asarray(guard["taxel_link"])
    if link.shape != (NUM_TAXELS,) or link.min() < 0 or link.max() >= guard["links"]:
        raise ValueError(f"guard taxel_link must give each of the {NUM_TAXELS} taxels a link in "
                         f"0..{guard['links'] - 1}")  # fmt: skip


def guard_arrays(guard: dict) -> dict:
    """`guard` with its lists as arrays and the taxels' link one-hot [1062, links] as `link_onehot`:
    what `guard_action` builds on each call otherwise (`NumpyStudent` keeps one)."""
    got = {k: np.asarray(v) if isinstance(v, list) else v for k, v in guard.items()}
    got["link_onehot"] = np.eye(guard["links"], dtype=np.float32)[np.asarray(guard["taxel_link"])]
    return got


def guard_action(guard: dict, action, frame, xp=np):
    """The guarded action [12] (see the module docstring) for the network's `action` [12] and the
    newest `frame` (its p and f); `xp` is the array module (NumPy here, `jax.numpy` in training).
    `guard` is `student.json`'s or `guard_arrays` of it (the same result without building arrays)."""
    guard = guard if "link_onehot" in guard else guard_arrays(guard)
    lo, hi = xp.asarray(guard["workspace_lower"]), xp.asarray(guard["workspace_upper"])
    ee = lo + (frame[:3] + 1.0) * 0.5 * (hi - lo)
    ee_z = ee[2]
    f = frame[PROPRIO_SIZE : PROPRIO_SIZE + NUM_TAXELS]
    per_link = f @ xp.asarray(guard["link_onehot"])
    touching = xp.max(f) > guard["contact_threshold"]
    low = ee_z < guard["wall_top_m"]
    speed = xp.where(touching, guard["touch_speed"], xp.where(low, guard["low_speed"], 1.0))
    up = xp.where(touching, guard["touch_speed"], 1.0)
    translate = xp.clip(action[:3], -speed, xp.stack([speed, speed, up]))
    # below the walls' top, no x, y step past wall_clearance_m from the inner walls (back in is free)
    room = xp.asarray(guard["max_translation_m"])
    c = guard["wall_clearance_m"]
    out_lo = xp.minimum((xp.asarray(guard["bin_lower_m"]) + c - ee[:2]) / room, 0.0)
    out_hi = xp.maximum((xp.asarray(guard["bin_upper_m"]) - c - ee[:2]) / room, 0.0)
    xy = xp.where(low, xp.clip(translate[:2], out_lo, out_hi), translate[:2])
    translate = xp.concatenate([xy, translate[2:]])
    pressing = ((xp.max(f) > guard["backoff_threshold"]) | (xp.max(per_link) > guard["link_backoff"])) & low
    translate = xp.where(pressing, xp.asarray([0.0, 0.0, 1.0], dtype=translate.dtype), translate)
    return xp.concatenate([translate, action[3:]]).astype(action.dtype)


def mlp_forward(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
    """ReLU hidden layers, tanh output; `x` [..., in]."""
    h = np.asarray(x, np.float32)
    for i, (w, b) in enumerate(layers):
        h = h @ w + b
        h = np.tanh(h) if i == len(layers) - 1 else np.maximum(h, 0.0)
    return h


GRU_ARRAYS = ("gru_wi", "gru_wh", "gru_bi", "gru_bh")


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (np.tanh(0.5 * x) + 1.0)  # no overflow warning for large |x|


def gru_cell(gru: dict, x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """One GRU step (module docstring): `x` [..., E], `h` [..., H] -> h' [..., H]."""
    n_h = h.shape[-1]
    gi = x @ gru["gru_wi"] + gru["gru_bi"]
    gh = h @ gru["gru_wh"] + gru["gru_bh"]
    r = _sigmoid(gi[..., :n_h] + gh[..., :n_h])
    z = _sigmoid(gi[..., n_h : 2 * n_h] + gh[..., n_h : 2 * n_h])
    n = np.tanh(gi[..., 2 * n_h :] + r * gh[..., 2 * n_h :])
    return ((1.0 - z) * n + z * h).astype(np.float32)


@dataclasses.dataclass
class Memory:
    """A recurrent student's state over one episode (`NumpyStudent.new_memory`); `act` updates it."""

    h: np.ndarray  # [H] float32


@dataclasses.dataclass
class NumpyStudent:
    """A loaded artefact: `act(window)` maps [frames, frame_size] to 12 actions in [-1, 1]."""

    config: dict
    layers: list[tuple[np.ndarray, np.ndarray]]
    rff_w: np.ndarray
    rff_b: np.ndarray
    gru: dict | None = None
    """The GRU cell's arrays (GRU_ARRAYS) of a recurrent student, between `layers[:-1]` and `layers[-1]`."""

    @property
    def frames(self) -> int:
        return int(self.config["frames"])

    @property
    def frame_size(self) -> int:
        return PROPRIO_SIZE + NUM_TAXELS + 2 * self.rff_w.shape[1] + 7

    @property
    def offsets(self) -> tuple[int, ...]:
        """Ticks back of the frames in `act`'s window, oldest first."""
        return frame_offsets(self.frames, self.config.get("frame_offsets"))

    @property
    def recurrent(self) -> int:
        """The GRU's units (0: a feed-forward student)."""
        return int(self.config.get("recurrent", 0))

    def new_history(self) -> FrameHistory:
        return FrameHistory(self.offsets)

    def new_memory(self) -> Memory | None:
        """The state at the start of an episode (None for a feed-forward student)."""
        return Memory(np.zeros(self.recurrent, np.float32)) if self.recurrent else None

    @property
    def guard(self) -> dict | None:
        """The contact reflexes `act` applies (`guard_action`), or None."""
        return self.config.get("guard")

    def act(self, window: np.ndarray, memory: Memory | None = None, guarded: bool = True) -> np.ndarray:
        """[frames, frame_size] -> 12 actions in [-1, 1]; a recurrent student needs its `memory`
        (`new_memory()` at the episode's start) and updates it. With a `guard` (and `guarded`) the
        action is the guarded one; `guarded=False` gives the network's own (what ONNX computes)."""
        a = self._network(window, memory)
        return guard_action(self._guard_arrays, a, np.asarray(window, np.float32)[-1]) if guarded and self.guard else a

    @functools.cached_property
    def _guard_arrays(self) -> dict:
        return guard_arrays(self.guard)

    def _network(self, window: np.ndarray, memory: Memory | None) -> np.ndarray:
        window = np.asarray(window, np.float32)
        if window.shape != (self.frames, self.frame_size):
            raise ValueError(f"student input must be [{self.frames}, {self.frame_size}], got {list(window.shape)}")
        if self.gru is None:
            return mlp_forward(self.layers, window.reshape(-1))
        if memory is None or np.shape(memory.h) != (self.recurrent,):
            got = None if memory is None else list(np.shape(memory.h))
            raise ValueError(f"a recurrent student needs its memory of [{self.recurrent}] (new_memory()), got {got}")
        e = window.reshape(-1)
        for w, b in self.layers[:-1]:
            e = np.maximum(e @ w + b, 0.0)
        memory.h = gru_cell(self.gru, e, np.asarray(memory.h, np.float32))
        w, b = self.layers[-1]
        return np.tanh(memory.h @ w + b)

    def frame(self, tcp_pos, flange_quat, arm_joints, hand_joints, counts, cloud: TactileCloud) -> np.ndarray:
        """One frame from hardware readings (see the module docstring)."""
        c = self.config
        lo, hi = np.asarray(c["workspace_lower"], np.float32), np.asarray(c["workspace_upper"], np.float32)
        e = euler_xyz(flange_quat)
        p = np.concatenate([2 * (np.asarray(tcp_pos) - lo) / (hi - lo) - 1, np.sin(e), np.cos(e)])
        j = np.asarray(arm_joints) / (2 * np.pi)
        r = np.asarray(c["hand_ranges"], np.float32)
        h = (np.asarray(hand_joints) - r[:, 0]) / (r[:, 1] - r[:, 0])
        f = np.asarray(counts, np.float32) / FULL_SCALE_COUNTS
        if cloud.encoder is not None and cloud.encoder[2] is self.rff_w and cloud.encoder[3] is self.rff_b:
            g = cloud.features()  # this student's cloud (new_cloud): O(F) a tick
        else:
            g = cloud_features(cloud.points, cloud.count, lo, hi, self.rff_w, self.rff_b, cloud.capacity)
        return np.concatenate([p, j, h, f, g]).astype(np.float32)

    def new_cloud(self) -> TactileCloud:
        c = self.config
        lo, hi = c["workspace_lower"], c["workspace_upper"]
        return TactileCloud(c["cloud_capacity"], c["novelty_m"], c["threshold_counts"], c["bin"], c["bin_margin_m"],
                            encoder=(lo, hi, self.rff_w, self.rff_b))  # fmt: skip


def save_artefact(path, config: dict, layers, rff_w, rff_b, gru: dict | None = None) -> Path:
    """Write `student.json` and `student.npz` into the folder `path` (with `gru`, its arrays
    GRU_ARRAYS, a recurrent student: `config["recurrent"]` is then their H)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    arrays = {"rff_w": np.asarray(rff_w, np.float32), "rff_b": np.asarray(rff_b, np.float32)}
    for i, (w, b) in enumerate(layers):
        arrays[f"w{i}"], arrays[f"b{i}"] = np.asarray(w, np.float32), np.asarray(b, np.float32)
    if gru is not None:
        arrays.update({k: np.asarray(gru[k], np.float32) for k in GRU_ARRAYS})
        config = {**config, "recurrent": int(arrays["gru_wh"].shape[0])}
    np.savez(path / "student.npz", **arrays)
    (path / "student.json").write_text(json.dumps({"format": FORMAT, "layers": len(layers), **config}, indent=2))
    return path


REQUIRED = ("frames", "workspace_lower", "workspace_upper", "hand_ranges", "hand_target_ranges", "action_scale",
            "control_dt_s", "cloud_capacity", "novelty_m", "threshold_counts", "bin", "bin_margin_m", "taxel_order",
            "layers")  # fmt: skip


def load_artefact(path) -> NumpyStudent:
    """Read an exported student folder (or its `student.json`)."""
    path = Path(path)
    if path.name == "student.json":
        path = path.parent
    meta, weights = path / "student.json", path / "student.npz"
    if not meta.is_file() or not weights.is_file():
        raise ArtefactError(f"{path} is not a student artefact (needs student.json and student.npz)")
    config = json.loads(meta.read_text())
    if config.get("format") != FORMAT:
        raise ArtefactError(f"{meta}: format {config.get('format')!r}, expected {FORMAT!r}")
    missing = [k for k in REQUIRED if k not in config]
    if missing:
        raise ArtefactError(f"{meta}: missing {missing}")
    recurrent = config.get("recurrent", 0)
    if not isinstance(recurrent, int) or recurrent < 0:
        raise ArtefactError(f"{meta}: recurrent must be a whole number of GRU units >= 0, got {recurrent!r}")
    with np.load(weights) as z:
        need = ["rff_w", "rff_b"] + [f"{p}{i}" for i in range(config["layers"]) for p in "wb"]
        need += list(GRU_ARRAYS) if recurrent else []
        absent = [k for k in need if k not in z.files]
        if absent:
            raise ArtefactError(f"{weights}: missing arrays {absent}")
        layers = [(z[f"w{i}"], z[f"b{i}"]) for i in range(config["layers"])]
        gru = {k: z[k] for k in GRU_ARRAYS} if recurrent else None
        student = NumpyStudent(config, layers, z["rff_w"], z["rff_b"], gru)
    if gru is not None:
        n_h = recurrent
        e = layers[-2][0].shape[1] if len(layers) > 1 else student.frames * student.frame_size  # the GRU's input
        want = {"gru_wi": (e, 3 * n_h), "gru_wh": (n_h, 3 * n_h), "gru_bi": (3 * n_h,), "gru_bh": (3 * n_h,)}
        bad = [f"{k} {list(gru[k].shape)} (expected {list(s)})" for k, s in want.items() if gru[k].shape != s]
        if layers[-1][0].shape[0] != n_h:
            bad.append(f"w{len(layers) - 1} takes {layers[-1][0].shape[0]} inputs, the GRU gives {n_h}")
        if bad:
            raise ArtefactError(f"{weights}: a recurrent student of {n_h} units, but {'; '.join(bad)}")
    try:
        frame_offsets(student.frames, config.get("frame_offsets"))
    except ValueError as e:
        raise ArtefactError(f"{meta}: {e}") from None
    if len(config["taxel_order"]) != NUM_TAXELS:
        raise ArtefactError(f"{meta}: taxel_order has {len(config['taxel_order'])} entries, expected {NUM_TAXELS}")
    if config.get("guard") is not None:
        try:
            check_guard(config["guard"])
        except ValueError as e:
            raise ArtefactError(f"{meta}: {e}") from None
    if layers[0][0].shape[0] != student.frames * student.frame_size:
        raise ArtefactError(f"{weights}: first layer takes {layers[0][0].shape[0]} inputs, "
                            f"config says {student.frames} x {student.frame_size}")  # fmt: skip
    return student
