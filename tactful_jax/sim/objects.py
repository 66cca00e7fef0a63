"""The object library, built procedurally with trimesh.

Every object is defined once here: a watertight ground-truth mesh (its surface sample and SDF
come from it) and a collision representation MJX supports (primitives and convex pieces; the
cup and the torus are not convex and are unions of pieces). Object frames have the footprint
centre on the floor at the origin, z up, so `z = floor` is a resting pose.

`tactful build-assets` writes `mjcf/objects/<name>.xml` (collision body) and `<name>.npz`
(surface sample, normals, SDF grid, mesh) from these builders; `load_object` reads them back.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import numpy as np
import trimesh

from tactful_jax.assets import mjcf_path

PAPER_OBJECTS = ("cube", "deformed_cylinder", "deformed_cup")
HELD_OUT_OBJECTS = ("sphere", "bottle", "torus", "l_bracket", "wedge")
OBJECT_NAMES = PAPER_OBJECTS + HELD_OUT_OBJECTS

SURFACE_SAMPLES = 4096
SDF_RESOLUTION_M = 0.003
SDF_MARGIN_M = 0.015
DENSITY_KG_M3 = 400.0  # hollow 3D-printed parts


@dataclasses.dataclass(frozen=True)
class Piece:
    """One collision geom of an object (MuJoCo conventions: half-sizes, quat [w, x, y, z])."""

    type: str  # "box" | "sphere" | "capsule" | "mesh"
    size: tuple[float, ...] = ()
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    fromto: tuple[float, ...] | None = None  # capsules
    vertices: np.ndarray | None = None  # convex meshes, [V, 3]


@dataclasses.dataclass(frozen=True)
class ObjectAsset:
    """A library object as the simulator and the perception code use it."""

    name: str
    surface_points: np.ndarray  # [S, 3] dense ground-truth surface sample, object frame (m)
    surface_normals: np.ndarray  # [S, 3] outward unit normals
    sdf: np.ndarray  # [nx, ny, nz] signed distance (m), negative inside
    sdf_lower_m: np.ndarray  # [3] position of sdf[0, 0, 0]
    sdf_resolution_m: float
    mesh_vertices: np.ndarray  # ground-truth mesh
    mesh_faces: np.ndarray

    @property
    def footprint_radius_m(self) -> float:
        """Radius of the smallest origin-centred circle holding the object's xy footprint."""
        return float(np.max(np.linalg.norm(self.mesh_vertices[:, :2], axis=1)))

    @property
    def height_m(self) -> float:
        return float(self.mesh_vertices[:, 2].max())

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.mesh_vertices, self.mesh_faces, process=False)


# ----------------------------------------------------------------------------- builders


def _revolve(profile: list[tuple[float, float]], sections: int) -> trimesh.Trimesh:
    """Solid of revolution of a closed (radius, z) profile whose ends lie on the axis."""
    return trimesh.creation.revolve(np.asarray(profile, float), sections=sections)


def _quat_from_mat(r: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return (float(w), float(x), float(y), float(z))


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _cube():
    half = 0.03
    mesh = trimesh.creation.box(extents=(2 * half,) * 3)
    mesh.apply_translation((0, 0, half))
    return mesh, [Piece("box", (half, half, half), (0, 0, half))]


def _deformed_cylinder_rings(around: int, levels: int) -> np.ndarray:
    """Elliptic, tapered, leaning and twisted cylinder: rings of points (its hull is the object)."""
    a, b, h = 0.036, 0.028, 0.10
    pts = []
    for u in np.linspace(0, 1, levels):
        scale = 1.0 - 0.2 * u
        twist = np.deg2rad(25.0) * u
        th = np.linspace(0, 2 * np.pi, around, endpoint=False) + twist
        x, y = a * scale * np.cos(th), b * scale * np.sin(th)
        c, s = np.cos(twist), np.sin(twist)
        pts.append(np.stack([c * x - s * y + 0.012 * u, s * x + c * y, np.full_like(x, h * u)], -1))
    return np.concatenate(pts)


def _deformed_cylinder():
    mesh = trimesh.convex.convex_hull(_deformed_cylinder_rings(64, 9))
    coarse = _deformed_cylinder_rings(16, 3)
    return mesh, [Piece("mesh", vertices=coarse)]


def _deformed_cup():
    r_base, r_rim, h, wall, base = 0.033, 0.040, 0.09, 0.006, 0.008
    sx, sy = 1.08, 0.92  # elliptic deformation
    profile = [(0, 0), (r_base, 0), (r_rim, h), (r_rim - wall, h), (r_base - wall + 0.0008, base), (0, base)]
    mesh = _revolve(profile, 64)
    mesh.apply_scale((sx, sy, 1.0))
    th = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    disc = np.concatenate(
        [np.stack([sx * r_base * np.cos(th), sy * r_base * np.sin(th), np.full(12, z)], -1) for z in (0.0, base)]
    )
    pieces = [Piece("mesh", vertices=disc)]
    n = 12
    tilt = np.arctan2(r_rim - r_base, h)
    length = np.hypot(h - base, (r_rim - r_base) * (h - base) / h)
    r_mid = 0.5 * (r_base + r_rim) - 0.5 * wall
    for k in range(n):
        phi = 2 * np.pi * k / n
        centre = np.array([sx * r_mid * np.cos(phi), sy * r_mid * np.sin(phi), 0.5 * (h + base)])
        chord = 2 * max(sx, sy) * (r_mid + 0.5 * wall) * np.sin(np.pi / n)
        rot = _rz(phi) @ _ry(tilt)
        pieces.append(Piece("box", (0.5 * wall, 0.5 * chord, 0.5 * length), tuple(centre), _quat_from_mat(rot)))
    return mesh, pieces


def _sphere():
    r = 0.035
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=r)
    mesh.apply_translation((0, 0, r))
    return mesh, [Piece("sphere", (r,), (0, 0, r))]


def _bottle():
    r_body, r_neck = 0.030, 0.012
    profile = [(0, 0), (r_body, 0), (r_body, 0.11), (r_neck, 0.14), (r_neck, 0.17), (0, 0.17)]
    mesh = _revolve(profile, 64)
    th = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    body = np.concatenate(
        [
            np.stack([r * np.cos(th), r * np.sin(th), np.full(16, z)], -1)
            for r, z in ((r_body, 0.0), (r_body, 0.11), (r_neck, 0.14))
        ]
    )
    neck = Piece("capsule", (r_neck,), fromto=(0, 0, 0.14, 0, 0, 0.17 - r_neck))
    return mesh, [Piece("mesh", vertices=body), neck]


def _torus():
    big, small = 0.04, 0.012
    mesh = trimesh.creation.torus(major_radius=big, minor_radius=small, major_sections=64, minor_sections=24)
    mesh.apply_translation((0, 0, small))
    n = 10
    pieces = []
    for k in range(n):
        a0, a1 = 2 * np.pi * k / n, 2 * np.pi * (k + 1) / n
        ft = (big * np.cos(a0), big * np.sin(a0), small, big * np.cos(a1), big * np.sin(a1), small)
        pieces.append(Piece("capsule", (small,), fromto=tuple(float(v) for v in ft)))
    return mesh, pieces


def _l_bracket():
    base = trimesh.creation.box(extents=(0.09, 0.04, 0.012))
    base.apply_translation((0, 0, 0.006))
    upright = trimesh.creation.box(extents=(0.012, 0.04, 0.07))
    upright.apply_translation((-0.039, 0, 0.035))
    mesh = trimesh.boolean.union([base, upright], engine="manifold")
    return mesh, [
        Piece("box", (0.045, 0.02, 0.006), (0, 0, 0.006)),
        Piece("box", (0.006, 0.02, 0.035), (-0.039, 0, 0.035)),
    ]


def _wedge():
    x0, x1, height, half_w = -0.045, 0.045, 0.05, 0.03
    verts = np.array([[x, y, z] for y in (-half_w, half_w) for x, z in ((x0, 0), (x1, 0), (x0, height))])
    mesh = trimesh.convex.convex_hull(verts)
    return mesh, [Piece("mesh", vertices=verts)]


BUILDERS: dict[str, Callable[[], tuple[trimesh.Trimesh, list[Piece]]]] = {
    "cube": _cube,
    "deformed_cylinder": _deformed_cylinder,
    "deformed_cup": _deformed_cup,
    "sphere": _sphere,
    "bottle": _bottle,
    "torus": _torus,
    "l_bracket": _l_bracket,
    "wedge": _wedge,
}


def check_object_names(names) -> tuple[str, ...]:
    """Validate a list of library object names; returns it as a tuple."""
    names = tuple(names)
    if not names:
        raise ValueError("the object list is empty: a scene needs at least one object")
    unknown = [n for n in names if n not in BUILDERS]
    if unknown:
        raise ValueError(f"unknown object name(s) {unknown}; the library has {list(OBJECT_NAMES)}")
    return names


def check_distinct(names) -> tuple[str, ...]:
    """Validate a task's bin: library names, none twice (a target is named by its object)."""
    names = check_object_names(names)
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(
            f"the bin names {repeated} more than once ({list(names)}): a target is named by its object, so the "
            "task's objects must be distinct"
        )
    return names


def build_object(name: str) -> tuple[trimesh.Trimesh, list[Piece]]:
    """Ground-truth mesh and collision pieces of a library object, freshly built."""
    check_object_names([name])
    mesh, pieces = BUILDERS[name]()
    if not mesh.is_watertight:
        raise RuntimeError(f"ground-truth mesh of {name} is not watertight")
    return mesh, pieces


# ----------------------------------------------------------------------------- writing / reading


def surface_sample(mesh: trimesh.Trimesh, count: int = SURFACE_SAMPLES, seed: int = 0):
    """Area-uniform surface points and their outward normals."""
    points, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return points.astype(np.float32), mesh.face_normals[face].astype(np.float32)


def sdf_grid(mesh: trimesh.Trimesh, resolution_m: float = SDF_RESOLUTION_M, margin_m: float = SDF_MARGIN_M):
    """Signed distance (negative inside) on a regular grid around the mesh: (sdf, lower corner)."""
    lower = mesh.bounds[0] - margin_m
    shape = np.ceil((mesh.bounds[1] + margin_m - lower) / resolution_m).astype(int) + 1
    axes = [lower[i] + resolution_m * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sdf = -trimesh.proximity.signed_distance(mesh, grid)  # trimesh: positive inside
    return sdf.reshape(shape).astype(np.float32), lower.astype(np.float32)


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def object_xml(name: str, pieces: list[Piece], volume_m3: float) -> str:
    """Standalone MJCF of the object's free body (what the scene attaches).

    The pieces' density is scaled so that the body's mass is DENSITY_KG_M3 x `volume_m3` (the
    ground truth's volume), whatever the pieces' overlaps.
    """
    import mujoco

    unit = mujoco.MjModel.from_xml_string(_object_xml(name, pieces, 1.0))
    density = DENSITY_KG_M3 * volume_m3 / unit.body_mass[1]
    return _object_xml(name, pieces, density)


def _object_xml(name: str, pieces: list[Piece], density: float) -> str:
    assets, geoms = [], []
    for i, p in enumerate(pieces):
        gname = f'name="{name}_g{i}"'
        common = f'{gname} class="object"'
        if p.type == "mesh":
            assets.append(f'    <mesh name="{name}_m{i}" vertex="{_fmt(p.vertices)}"/>')
            geoms.append(f'      <geom {common} type="mesh" mesh="{name}_m{i}"/>')
        elif p.type == "capsule":
            geoms.append(f'      <geom {common} type="capsule" size="{_fmt(p.size)}" fromto="{_fmt(p.fromto)}"/>')
        else:
            geoms.append(
                f'      <geom {common} type="{p.type}" size="{_fmt(p.size)}" pos="{_fmt(p.pos)}" '
                f'quat="{_fmt(p.quat)}"/>'
            )
    if len(pieces) > 1:  # non-convex: a convex hull geom carries contacts with the bin and other objects
        assets.append(f'    <mesh name="{name}_hull_m" vertex="{_fmt(hull_vertices(name))}"/>')
        geoms.append(
            f'      <geom name="{name}_hull" class="object" type="mesh" mesh="{name}_hull_m" '
            'density="0" group="3" rgba="0 0 0 0"/>'
        )
    asset_block = "  <asset>\n" + "\n".join(assets) + "\n  </asset>\n" if assets else ""
    return (
        f'<mujoco model="{name}">\n'
        f"  <!-- Generated by `tactful build-assets` from tactful_jax/sim/objects.py; do not edit. -->\n"
        f'  <default>\n    <default class="object">\n'
        f'      <geom density="{density:.6g}" contype="0" conaffinity="0" condim="3" '
        'friction="0.8 0.02 0.001" rgba="0.8 0.6 0.3 1"/>\n'
        f"    </default>\n  </default>\n"
        f"{asset_block}"
        f'  <worldbody>\n    <body name="{name}">\n      <freejoint name="{name}_free"/>\n'
        + "\n".join(geoms)
        + "\n    </body>\n  </worldbody>\n</mujoco>\n"
    )


def hull_vertices(name: str, max_vertices: int = 24) -> np.ndarray:
    """Vertices of a coarse convex hull of the object (farthest-point subset of the exact hull)."""
    mesh, _ = build_object(name)
    v = np.asarray(mesh.convex_hull.vertices)
    chosen = [int(np.argmin(v[:, 2]))]
    dist = np.linalg.norm(v - v[chosen[0]], axis=1)
    while len(chosen) < min(max_vertices, len(v)):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(v - v[chosen[-1]], axis=1))
    return v[chosen]


def object_arrays(name: str, mesh: trimesh.Trimesh) -> dict[str, np.ndarray]:
    points, normals = surface_sample(mesh)
    sdf, lower = sdf_grid(mesh)
    return {
        "surface_points": points,
        "surface_normals": normals,
        "sdf": sdf,
        "sdf_lower_m": lower,
        "sdf_resolution_m": np.float32(SDF_RESOLUTION_M),
        "mesh_vertices": mesh.vertices.astype(np.float32),
        "mesh_faces": mesh.faces.astype(np.int32),
    }


@functools.cache
def load_object(name: str) -> ObjectAsset:
    """Read a shipped library object (`mjcf/objects/<name>.npz`)."""
    check_object_names([name])
    with np.load(mjcf_path("objects", f"{name}.npz")) as z:
        return ObjectAsset(
            name=name,
            surface_points=z["surface_points"],
            surface_normals=z["surface_normals"],
            sdf=z["sdf"],
            sdf_lower_m=z["sdf_lower_m"],
            sdf_resolution_m=float(z["sdf_resolution_m"]),
            mesh_vertices=z["mesh_vertices"],
            mesh_faces=z["mesh_faces"],
        )
