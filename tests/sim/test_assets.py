import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh

from tactful_jax.assets import mjcf_dir, mjcf_path
from tactful_jax.cli.build_assets import bin_xml
from tactful_jax.sim import hand, objects, ur10e

ROOT = Path(__file__).resolve().parents[2]


def test_every_mjcf_compiles():
    files = sorted(mjcf_dir().rglob("*.xml"))
    assert {f.name for f in files} >= {"scene_base.xml", "rh56_hand.xml", "ur10e.xml", "bin.xml", "cube.xml"}
    for f in files:
        mujoco.MjModel.from_xml_path(str(f))


def test_hand_counts_and_names_match_constants():
    m = mujoco.MjModel.from_xml_path(str(mjcf_path("rh56_hand.xml")))
    joints = [m.joint(i).name for i in range(m.njnt) if m.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE]
    assert sorted(joints) == sorted(hand.HAND_JOINTS) and len(joints) == 12
    assert [m.actuator(i).name for i in range(m.nu)] == list(hand.HAND_ACTUATORS)
    assert m.neq == 6  # each distal (and the thumb's middle) joint coupled to its proximal joint
    assert {m.body(i).name for i in range(1, m.nbody)} == set(hand.HAND_BODIES)
    assert {m.geom(i).name for i in range(m.ngeom)} == set(hand.HAND_GEOMS)


def test_ur10e_counts_limits_masses():
    m = mujoco.MjModel.from_xml_path(str(mjcf_path("ur10e.xml")))
    assert [m.joint(i).name for i in range(m.njnt)] == list(ur10e.JOINT_NAMES)
    np.testing.assert_allclose(m.jnt_range, np.stack([ur10e.JOINT_LOWER_RAD, ur10e.JOINT_UPPER_RAD], 1), rtol=1e-6)
    np.testing.assert_allclose(m.body_mass[2:], ur10e.LINK_MASS_KG, rtol=1e-6)


def test_taxel_layout_vendor_patches_and_order():
    layout = hand.load_taxel_layout(mjcf_path("rh56_taxels.csv"))
    assert len(layout) == hand.NUM_TAXELS == 1062
    sizes = [(p.name, p.rows, p.cols) for p in layout.patches]
    assert len(sizes) == 17
    for f in ("little", "ring", "middle", "index"):
        assert (f"{f}_tip", 3, 3) in sizes and (f"{f}_nail", 12, 8) in sizes and (f"{f}_pad", 10, 8) in sizes
    assert sizes[-5:] == [("thumb_tip", 3, 3), ("thumb_nail", 12, 8), ("thumb_middle", 3, 3),
                          ("thumb_pad", 12, 8), ("palm", 8, 14)]  # fmt: skip
    assert [s[0] for s in sizes[:3]] == ["little_tip", "little_nail", "little_pad"]
    counts = np.bincount(layout.patch)
    assert counts.tolist() == [p.rows * p.cols for p in layout.patches]
    assert sum(counts[:12]) == 4 * 185 and sum(counts[12:16]) == 210 and counts[16] == 112
    # Patches are contiguous, in vendor order.
    assert np.all(np.diff(layout.patch) >= 0)
    # Palm: column-major with reversed rows -> vendor k = col * 8 + (7 - row).
    palm = np.flatnonzero(layout.patch == 16)
    k = np.arange(112)
    assert np.array_equal(layout.col[palm], k // 8) and np.array_equal(layout.row[palm], 7 - k % 8)
    # Palm row 0 is the thumb side (+x); columns run from the wrist to the fingers (+z).
    assert layout.pos_m[palm[7], 0] > layout.pos_m[palm[0], 0]
    assert layout.pos_m[palm[8], 2] > layout.pos_m[palm[0], 2]
    # Other patches are row-major.
    tip = np.flatnonzero(layout.patch == 0)
    assert np.array_equal(layout.row[tip], np.arange(9) // 3) and np.array_equal(layout.col[tip], np.arange(9) % 3)


def test_taxels_lie_on_their_links_with_outward_normals():
    layout = hand.load_taxel_layout(mjcf_path("rh56_taxels.csv"))
    m = mujoco.MjModel.from_xml_path(str(mjcf_path("rh56_hand.xml")))
    np.testing.assert_allclose(np.linalg.norm(layout.normal, axis=1), 1.0, atol=1e-5)
    for link in np.unique(layout.link):
        g = m.geom(f"{link}_g")
        sel = layout.link == link
        p = layout.pos_m[sel]
        if g.type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            r, half = g.size[0], g.size[1]
            # Capsule along the link's z from 0 to 2 * half: distance to the axis segment is r.
            z = np.clip(p[:, 2], 0.0, 2 * half)
            d = np.linalg.norm(p - np.stack([0 * z, 0 * z, z], 1), axis=1)
            np.testing.assert_allclose(d, r, atol=1e-5)
            axis_pt = np.stack([0 * z, 0 * z, z], 1)
            np.testing.assert_allclose(layout.normal[sel], (p - axis_pt) / r, atol=1e-4)
            assert np.all(layout.normal[sel][:, 1] > 0)  # palmar side
        else:  # palm box: on its +y face
            np.testing.assert_allclose(p[:, 1], g.size[1], atol=1e-6)
            assert np.all(np.abs(p[:, 0]) <= g.size[0]) and np.all(np.abs(p[:, 2] - g.pos[2]) <= g.size[2])


def test_shipped_assets_reproduce_from_the_builders():
    assert mjcf_path("rh56_hand.xml").read_text() == hand.hand_xml()
    assert mjcf_path("ur10e.xml").read_text() == ur10e.ur10e_xml()
    assert mjcf_path("rh56_taxels.csv").read_text() == hand.taxel_csv(hand.generate_taxel_layout())
    assert mjcf_path("bin.xml").read_text() == bin_xml()
    for name in objects.OBJECT_NAMES:
        mesh, pieces = objects.build_object(name)
        assert mjcf_path("objects", f"{name}.xml").read_text() == objects.object_xml(name, pieces, mesh.volume), name
        shipped = objects.load_object(name)
        np.testing.assert_allclose(shipped.mesh_vertices, mesh.vertices, atol=1e-6)
        pts, _ = objects.surface_sample(mesh)
        np.testing.assert_allclose(shipped.surface_points, pts, atol=1e-7)


@pytest.mark.parametrize("name", objects.OBJECT_NAMES)
def test_object_surface_sdf_and_collision_agree_with_trimesh(name):
    obj = objects.load_object(name)
    mesh = obj.mesh()
    assert mesh.is_watertight
    # Surface sample lies on the mesh; normals point outward.
    _, dist, _ = trimesh.proximity.closest_point(mesh, obj.surface_points[:500])
    assert dist.max() < 1e-6
    outside = obj.surface_points[:500] + 0.002 * obj.surface_normals[:500]
    assert np.mean(trimesh.proximity.signed_distance(mesh, outside) < 0) > 0.97
    # Grid SDF (trilinear) against trimesh's signed distance near the surface.
    rng = np.random.default_rng(0)
    q = obj.surface_points[rng.choice(len(obj.surface_points), 300)] + np.clip(
        rng.normal(scale=0.006, size=(300, 3)), -0.012, 0.012
    )
    ref = -trimesh.proximity.signed_distance(mesh, q)
    from scipy.interpolate import RegularGridInterpolator

    axes = [obj.sdf_lower_m[i] + obj.sdf_resolution_m * np.arange(obj.sdf.shape[i]) for i in range(3)]
    grid = RegularGridInterpolator(axes, obj.sdf)(q)
    assert np.median(np.abs(grid - ref)) < 5e-4 and np.abs(grid - ref).max() < 3e-3
    # The body's mass is the ground truth's volume at the library density, and its collision
    # pieces occupy nearly the same space as the ground truth (IoU on random points).
    m = mujoco.MjModel.from_xml_path(str(mjcf_path("objects", f"{name}.xml")))
    assert m.nbody == 2
    np.testing.assert_allclose(m.body_mass[1], objects.DENSITY_KG_M3 * mesh.volume, rtol=1e-4)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    lo, hi = mesh.bounds
    pts = rng.uniform(lo - 0.005, hi + 0.005, size=(20000, 3))
    in_gt = mesh.contains(pts)
    in_pieces = np.zeros(len(pts), bool)
    for g in range(m.ngeom):
        if m.geom_group[g] != 3:  # group 3 is the contact hull, not a piece
            in_pieces |= _inside_geom(m, d, g, pts)
    iou = np.sum(in_gt & in_pieces) / np.sum(in_gt | in_pieces)
    assert iou > 0.85, iou


def _inside_geom(m, d, g, pts):
    """Which points lie inside geom g (box, sphere, capsule, convex mesh), from its compiled pose."""
    local = (pts - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
    size, kind = m.geom_size[g], m.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        return np.all(np.abs(local) <= size, axis=1)
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.linalg.norm(local, axis=1) <= size[0]
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        z = np.clip(local[:, 2], -size[1], size[1])
        return np.linalg.norm(local - np.stack([0 * z, 0 * z, z], 1), axis=1) <= size[0]
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        from scipy.spatial import Delaunay

        mid = m.geom_dataid[g]
        verts = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        return Delaunay(verts).find_simplex(local) >= 0
    raise AssertionError(f"unexpected geom type {kind}")


def test_unknown_and_empty_object_names():
    with pytest.raises(ValueError, match="unknown object name.*teapot"):
        objects.check_object_names(["cube", "teapot"])
    with pytest.raises(ValueError, match="empty"):
        objects.check_object_names([])
    assert objects.check_object_names(["cube", "cube"]) == ("cube", "cube")  # a scene may hold two cubes
    assert objects.check_distinct(["cube", "sphere"]) == ("cube", "sphere")
    with pytest.raises(ValueError, match=r"names \['cube'\] more than once"):
        objects.check_distinct(["cube", "sphere", "cube"])


@pytest.mark.slow
def test_assets_resolve_from_a_built_wheel(tmp_path):
    wheel_dir, target = tmp_path / "wheel", tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheel_dir), str(ROOT)], check=True)  # fmt: skip
    (wheel,) = wheel_dir.glob("tactful_jax-*.whl")
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True)  # fmt: skip
    code = (
        f"import sys; sys.path.insert(0, {str(target)!r}); from tactful_jax.assets import mjcf_path; "
        "print(mjcf_path('objects', 'deformed_cup.npz'))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=tmp_path)
    path = Path(out.stdout.strip())
    assert path.is_file() and target in path.parents
