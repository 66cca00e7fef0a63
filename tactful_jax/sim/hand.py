"""The RH56DFTP-like five-fingered hand: kinematics, collision primitives and the taxel layout.

Hand frame: origin at the tool flange, +z along the fingers (the tool's approach axis), +y out of
the palm (palmar side), +x towards the thumb. 6 actuators (thumb rotation, thumb bend, index,
middle, ring, little) drive 12 joints; each finger's distal joint is coupled to its proximal
joint (and the thumb's middle and distal joints to its bend) by joint equality constraints.

Taxels: 1062 in the vendor's 17 patches, in the vendor's order (little, ring, middle, index:
tip 3x3, nail 12x8, pad 10x8; thumb: tip 3x3, nail 12x8, middle 3x3, pad 12x8; palm 8x14).
"tip" is the fingertip cap, "nail" the palmar face of the distal phalanx, "pad" that of the
proximal phalanx. Within a patch taxels are row-major (row 0 distal / towards the fingertip),
except the palm, which the vendor indexes column-major with reversed rows:
vendor index = col * 8 + (7 - row), rows across the palm from the thumb side (row 0, +x) to the
little-finger side, columns from the wrist (col 0) to the fingers.
"""

from __future__ import annotations

import dataclasses

import numpy as np

FINGERS = ("index", "middle", "ring", "little")
VENDOR_FINGER_ORDER = ("little", "ring", "middle", "index")

PALM_HALF_M = (0.040, 0.012, 0.050)
PALM_CENTER_Z_M = 0.07
FINGER_BASE_Z_M = 0.12
FINGER_X_M = {"index": 0.027, "middle": 0.009, "ring": -0.009, "little": -0.027}
FINGER_LEN_M = {  # (proximal, distal)
    "index": (0.042, 0.036),
    "middle": (0.045, 0.038),
    "ring": (0.042, 0.036),
    "little": (0.036, 0.032),
}
FINGER_RADIUS_M = (0.0085, 0.0075)
THUMB_POS_M = (0.038, 0.014, 0.040)
THUMB_DIR = np.array([1.0, 0.0, 0.25]) / np.linalg.norm([1.0, 0.0, 0.25])
THUMB_LEN_M = (0.032, 0.022, 0.026)  # proximal, middle, distal
THUMB_RADIUS_M = (0.009, 0.0085, 0.008)

# Joint ranges (rad) and couplings (distal = coef * proximal).
FINGER_J1_RANGE = (0.0, 1.47)
FINGER_COUPLING = 1.1
THUMB_ROT_RANGE = (0.0, 1.3)
THUMB_BEND_RANGE = (0.0, 0.6)
THUMB_COUPLING = (1.33, 2.0)  # middle, distal vs bend

HAND_JOINTS = (
    "thumb_rot", "thumb_j1", "thumb_j2", "thumb_j3",
    *(f"{f}_j{k}" for f in FINGERS for k in (1, 2)),
)  # fmt: skip
HAND_ACTUATORS = ("thumb_rot", "thumb_bend", "index", "middle", "ring", "little")
ACTUATOR_JOINTS = ("thumb_rot", "thumb_j1", "index_j1", "middle_j1", "ring_j1", "little_j1")
ACTUATOR_RANGES = (THUMB_ROT_RANGE, THUMB_BEND_RANGE) + (FINGER_J1_RANGE,) * 4

HAND_BODIES = ("palm", "thumb_prox", "thumb_mid", "thumb_dist") + tuple(
    f"{f}_{p}" for f in FINGERS for p in ("prox", "dist")
)
HAND_GEOMS = tuple(f"{b}_g" for b in HAND_BODIES)

NUM_TAXELS = 1062


@dataclasses.dataclass(frozen=True)
class Patch:
    name: str
    link: str
    rows: int
    cols: int


def vendor_patches() -> tuple[Patch, ...]:
    """The 17 patches in vendor order."""
    patches = []
    for f in VENDOR_FINGER_ORDER:
        patches += [Patch(f"{f}_tip", f"{f}_dist", 3, 3), Patch(f"{f}_nail", f"{f}_dist", 12, 8),
                    Patch(f"{f}_pad", f"{f}_prox", 10, 8)]  # fmt: skip
    patches += [
        Patch("thumb_tip", "thumb_dist", 3, 3),
        Patch("thumb_nail", "thumb_dist", 12, 8),
        Patch("thumb_middle", "thumb_mid", 3, 3),
        Patch("thumb_pad", "thumb_prox", 12, 8),
        Patch("palm", "palm", 8, 14),
    ]
    return tuple(patches)


def _link_dims(link: str) -> tuple[float, float]:
    """(length, radius) of a capsule link."""
    if link.startswith("thumb"):
        k = ("thumb_prox", "thumb_mid", "thumb_dist").index(link)
        return THUMB_LEN_M[k], THUMB_RADIUS_M[k]
    finger, part = link.split("_")
    k = ("prox", "dist").index(part)
    return FINGER_LEN_M[finger][k], FINGER_RADIUS_M[k]


def _cylinder_patch(length, radius, rows, cols, z0, z1, half_angle=np.deg2rad(60)):
    """Taxels on the palmar (+y) side of a capsule's cylinder; row 0 at the distal end (z1)."""
    z = np.linspace(z1, z0, rows)
    phi = np.linspace(-half_angle, half_angle, cols)
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    n = np.stack([np.sin(pp), np.cos(pp), np.zeros_like(pp)], -1)
    pos = n * radius + np.stack([0 * zz, 0 * zz, zz], -1)
    return pos.reshape(-1, 3), n.reshape(-1, 3)


def _cap_patch(length, radius, rows, cols):
    """Taxels on the distal hemispherical cap, from its apex (row 0) towards the palmar side."""
    theta = np.deg2rad(np.linspace(12, 62, rows))
    phi = np.deg2rad(np.linspace(-40, 40, cols))
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    n = np.stack([np.sin(tt) * np.sin(pp), np.sin(tt) * np.cos(pp), np.cos(tt)], -1)
    pos = n * radius + np.array([0.0, 0.0, length])
    return pos.reshape(-1, 3), n.reshape(-1, 3)


def _palm_patch(rows, cols):
    """Palm grid on the +y face; returned in vendor order (column-major, reversed rows)."""
    x = np.linspace(0.032, -0.032, rows)  # row 0 on the thumb side
    z = np.linspace(0.03, 0.115, cols)  # col 0 at the wrist
    pos = np.zeros((rows, cols, 3))
    pos[..., 0], pos[..., 1], pos[..., 2] = x[:, None], PALM_HALF_M[1], z[None, :]
    n = np.broadcast_to(np.array([0.0, 1.0, 0.0]), pos.shape)
    order = [(r, c) for c in range(cols) for r in reversed(range(rows))]
    rr, cc = np.array(order).T
    return pos[rr, cc], n[rr, cc], rr, cc


@dataclasses.dataclass(frozen=True)
class TaxelLayout:
    """Every taxel in vendor order: patch, link, grid cell, local position and outward normal."""

    patch: np.ndarray  # [1062] int, index into `patches`
    link: np.ndarray  # [1062] str, hand body name
    row: np.ndarray  # [1062] int
    col: np.ndarray  # [1062] int
    pos_m: np.ndarray  # [1062, 3] position in the link frame (m)
    normal: np.ndarray  # [1062, 3] outward unit normal in the link frame
    patches: tuple[Patch, ...]

    def __len__(self) -> int:
        return len(self.patch)


def generate_taxel_layout() -> TaxelLayout:
    """Build the layout from the link geometry (what `tactful build-assets` writes)."""
    patch_ids, links, rows, cols, pos, nrm = [], [], [], [], [], []
    patches = vendor_patches()
    for pid, p in enumerate(patches):
        if p.name == "palm":
            ps, ns, rr, cc = _palm_patch(p.rows, p.cols)
        else:
            length, radius = _link_dims(p.link)
            if p.name.endswith("_tip"):
                ps, ns = _cap_patch(length, radius, p.rows, p.cols)
            elif p.name == "thumb_middle":
                ps, ns = _cylinder_patch(length, radius, p.rows, p.cols, 0.3 * length, 0.7 * length)
            else:
                ps, ns = _cylinder_patch(length, radius, p.rows, p.cols, 0.1 * length, 0.9 * length)
            rr, cc = np.divmod(np.arange(p.rows * p.cols), p.cols)
        patch_ids += [pid] * len(ps)
        links += [p.link] * len(ps)
        rows.append(rr)
        cols.append(cc)
        pos.append(ps)
        nrm.append(ns)
    return TaxelLayout(
        patch=np.asarray(patch_ids),
        link=np.asarray(links),
        row=np.concatenate(rows),
        col=np.concatenate(cols),
        pos_m=np.concatenate(pos),
        normal=np.concatenate(nrm),
        patches=patches,
    )


TAXEL_CSV_HEADER = "index,patch,link,row,col,x_m,y_m,z_m,nx,ny,nz"


def taxel_csv(layout: TaxelLayout) -> str:
    lines = [TAXEL_CSV_HEADER]
    for i in range(len(layout)):
        p, n = layout.pos_m[i], layout.normal[i]
        lines.append(
            f"{i},{layout.patches[layout.patch[i]].name},{layout.link[i]},{layout.row[i]},{layout.col[i]},"
            f"{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{n[0]:.6f},{n[1]:.6f},{n[2]:.6f}"
        )
    return "\n".join(lines) + "\n"


def load_taxel_layout(path) -> TaxelLayout:
    """Read the shipped layout (`mjcf/rh56_taxels.csv`)."""
    patches = vendor_patches()
    by_name = {p.name: i for i, p in enumerate(patches)}
    raw = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    if len(raw) != NUM_TAXELS:
        raise ValueError(f"{path}: expected {NUM_TAXELS} taxels, found {len(raw)}")
    if not np.array_equal(raw["index"], np.arange(NUM_TAXELS)):
        raise ValueError(f"{path}: taxel indices are not 0..{NUM_TAXELS - 1} in order")
    unknown = sorted(set(raw["patch"]) - set(by_name))
    if unknown:
        raise ValueError(f"{path}: unknown patch names {unknown}")
    return TaxelLayout(
        patch=np.array([by_name[s] for s in raw["patch"]]),
        link=raw["link"].astype(str),
        row=raw["row"].astype(int),
        col=raw["col"].astype(int),
        pos_m=np.stack([raw["x_m"], raw["y_m"], raw["z_m"]], -1),
        normal=np.stack([raw["nx"], raw["ny"], raw["nz"]], -1),
        patches=patches,
    )


# ----------------------------------------------------------------------------- MJCF


def _quat_z_to(direction: np.ndarray) -> np.ndarray:
    """Quaternion rotating +z onto `direction` while keeping +y fixed (direction in the xz plane)."""
    angle = np.arctan2(direction[0], direction[2])
    return np.array([np.cos(angle / 2), 0.0, np.sin(angle / 2), 0.0])


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(v))


def hand_xml() -> str:
    """MJCF of the hand as a free body `palm` (the scene welds it to a mocap target)."""
    r1, r2 = FINGER_RADIUS_M
    fingers = []
    for f in FINGERS:
        l1, l2 = FINGER_LEN_M[f]
        fingers.append(
            f"""      <body name="{f}_prox" pos="{_f((FINGER_X_M[f], 0, FINGER_BASE_Z_M))}" gravcomp="1">
        <joint name="{f}_j1" axis="-1 0 0" range="{_f(FINGER_J1_RANGE)}"/>
        <geom name="{f}_prox_g" type="capsule" fromto="0 0 0 0 0 {l1:g}" size="{r1:g}" mass="0.03"/>
        <body name="{f}_dist" pos="0 0 {l1:g}" gravcomp="1">
          <joint name="{f}_j2" axis="-1 0 0" range="{_f((0, FINGER_J1_RANGE[1] * FINGER_COUPLING))}"/>
          <geom name="{f}_dist_g" type="capsule" fromto="0 0 0 0 0 {l2:g}" size="{r2:g}" mass="0.02"/>
        </body>
      </body>"""
        )
    tl, tr = THUMB_LEN_M, THUMB_RADIUS_M
    q = _quat_z_to(THUMB_DIR)
    # thumb_rot turns about the hand's z axis, expressed in the thumb frame.
    c, s = q[0], q[2]
    rot_axis = np.array([-2 * c * s, 0.0, c * c - s * s])  # R(q)^T e_z for a rotation about y
    thumb = f"""      <body name="thumb_prox" pos="{_f(THUMB_POS_M)}" quat="{_f(q)}" gravcomp="1">
        <joint name="thumb_rot" axis="{_f(rot_axis)}" range="{_f(THUMB_ROT_RANGE)}"/>
        <joint name="thumb_j1" axis="-1 0 0" range="{_f(THUMB_BEND_RANGE)}"/>
        <geom name="thumb_prox_g" type="capsule" fromto="0 0 0 0 0 {tl[0]:g}" size="{tr[0]:g}" mass="0.03"/>
        <body name="thumb_mid" pos="0 0 {tl[0]:g}" gravcomp="1">
          <joint name="thumb_j2" axis="-1 0 0" range="{_f((0, THUMB_BEND_RANGE[1] * THUMB_COUPLING[0]))}"/>
          <geom name="thumb_mid_g" type="capsule" fromto="0 0 0 0 0 {tl[1]:g}" size="{tr[1]:g}" mass="0.02"/>
          <body name="thumb_dist" pos="0 0 {tl[1]:g}" gravcomp="1">
            <joint name="thumb_j3" axis="-1 0 0" range="{_f((0, THUMB_BEND_RANGE[1] * THUMB_COUPLING[1]))}"/>
            <geom name="thumb_dist_g" type="capsule" fromto="0 0 0 0 0 {tl[2]:g}" size="{tr[2]:g}" mass="0.02"/>
          </body>
        </body>
      </body>"""
    equality = "\n".join(
        [f'    <joint joint1="{f}_j2" joint2="{f}_j1" polycoef="0 {FINGER_COUPLING:g} 0 0 0"/>' for f in FINGERS]
        + [
            f'    <joint joint1="thumb_j2" joint2="thumb_j1" polycoef="0 {THUMB_COUPLING[0]:g} 0 0 0"/>',
            f'    <joint joint1="thumb_j3" joint2="thumb_j1" polycoef="0 {THUMB_COUPLING[1]:g} 0 0 0"/>',
        ]
    )
    actuators = "\n".join(
        f'    <position name="{a}" joint="{j}" ctrlrange="{_f(rng)}" kp="4" kv="0.2" forcerange="-1.5 1.5"/>'
        for a, j, rng in zip(HAND_ACTUATORS, ACTUATOR_JOINTS, ACTUATOR_RANGES, strict=True)
    )
    return f"""<mujoco model="rh56dftp_like">
  <!-- Generated by `tactful build-assets` from tactful_jax/sim/hand.py; do not edit. -->
  <default>
    <default class="hand">
      <geom contype="0" conaffinity="0" condim="3" friction="1 0.02 0.001" rgba="0.25 0.25 0.28 1"/>
      <joint damping="0.05" armature="0.001" limited="true"/>
      <site size="0.004" rgba="1 0 0 1" group="4"/>
    </default>
  </default>
  <worldbody>
    <body name="palm" childclass="hand" gravcomp="1">
      <freejoint name="hand_free"/>
      <geom name="palm_g" type="box" size="{_f(PALM_HALF_M)}" pos="0 0 {PALM_CENTER_Z_M:g}" mass="0.35"/>
      <site name="ee_center" pos="0 0 {PALM_CENTER_Z_M:g}"/>
{chr(10).join(fingers)}
{thumb}
    </body>
  </worldbody>
  <equality>
{equality}
  </equality>
  <actuator>
{actuators}
  </actuator>
</mujoco>
"""
