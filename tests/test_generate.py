"""End-to-end generation: porosity on target, closed single-body meshes, files that reload."""

import numpy as np
import pytest
import trimesh

from scaffold.design.specs import Domain, Grid, Lattice
from scaffold.design.surfaces import SURFACE_NAMES
from scaffold.fields.calibration import calibrate
from scaffold.generation.generate import generate
from scaffold.io.mesh import EXPORTERS, export_mesh

NAMED = [s for s in SURFACE_NAMES if s != "periodic"]


def _porosity_in_range(surface, kind):
    lo, hi = calibrate(surface, kind).reachable
    if not lo <= hi:
        return None
    return round(0.5 * (lo + hi), 2)


@pytest.mark.parametrize("surface", NAMED)
@pytest.mark.parametrize("kind", ["network", "sheet"])
def test_porosity_on_target_and_watertight(surface, kind):
    p = _porosity_in_range(surface, kind)
    if p is None:
        pytest.skip(f"{surface} {kind} has no reachable porosity range")
    lattice = Lattice(surface=surface, kind=kind, porosity=p, cell_size=2.0)
    domain = Domain.box(4.0, 4.0, 4.0)
    r = generate(lattice, domain, Grid.covering(domain, voxel=2.0 / 24)).report
    assert abs(r["porosity_voxel"] - p) <= 0.005
    # marching cubes cuts corners: at 24 voxels per cell the mesh is a little more porous
    assert abs(r["porosity_mesh"] - p) <= 0.03
    assert r["watertight"]
    assert r["bodies"] == 1


def test_cylinder_domain_is_capped_and_inside():
    lattice = Lattice(surface="gyroid", porosity=0.6, cell_size=2.0)
    domain = Domain.cylinder(6.0, 4.0)
    result = generate(lattice, domain, Grid.covering(domain, voxel=0.1))
    v = result.mesh.vertices
    r = np.hypot(v[:, 0] - 3.0, v[:, 1] - 3.0)
    assert r.max() <= 3.0 + 1e-4 and v[:, 2].min() >= -1e-4 and v[:, 2].max() <= 4.0 + 1e-4
    assert result.report["watertight"] and result.report["bodies"] == 1
    assert abs(result.report["porosity_voxel"] - 0.6) <= 0.005
    assert result.report["domain_volume_mm3"] == pytest.approx(np.pi * 9 * 4)


def test_islands_removed_and_counted():
    """A gyroid cut by a sphere leaves fragments; they are removed and reported."""
    lattice = Lattice(surface="gyroid", kind="network", porosity=0.8, cell_size=2.5)
    domain = Domain.sphere(7.3)
    grid = Grid.covering(domain, voxel=0.1)
    # scikit-image's cube table keeps diagonal-only contacts apart (VTK's may join them)
    kept = generate(lattice, domain, grid, keep_islands=True, mesher="skimage").report
    cleaned = generate(lattice, domain, grid, mesher="skimage").report
    assert kept["islands"]["count"] > 0 and kept["bodies"] > 1
    assert cleaned["islands"]["count"] == kept["islands"]["count"]
    assert cleaned["bodies"] == 1 and cleaned["watertight"]


@pytest.mark.parametrize("mesher", ["skimage", "fused"])
def test_cleaning_where_the_field_is_gives_the_hosts_design(monkeypatch, mesher):
    """On CUDA ``generate`` cleans the field with the union-find where it lives and copies it
    to the host only for meshers that read it there. Forced here on Warp's CPU: the same
    islands, porosity and mesh as SciPy's labels on the host copy."""
    import scaffold.generation.generate as g

    lattice = Lattice(surface="gyroid", kind="network", porosity=0.8, cell_size=2.5)
    domain = Domain.sphere(7.3)
    grid = Grid.covering(domain, voxel=0.1)
    host = generate(lattice, domain, grid, mesher=mesher)
    monkeypatch.setattr(g, "_labels_on_device", lambda device: True)
    where = generate(lattice, domain, grid, mesher=mesher)
    assert host.report["islands"]["count"] > 0
    for key in ("islands", "porosity_voxel", "triangles", "bodies", "watertight"):
        assert where.report[key] == host.report[key], key
    np.testing.assert_array_equal(where.mesh.faces, host.mesh.faces)
    np.testing.assert_array_equal(where.mesh.vertices, host.mesh.vertices)


def test_report_measures_match_trimesh(tmp_path):
    lattice = Lattice(surface="schwarz-d", porosity=0.55, cell_size=2.5)
    domain = Domain.box(5.0, 5.0, 5.0)
    result = generate(lattice, domain, Grid.covering(domain, voxel=0.1))
    tm = trimesh.Trimesh(result.mesh.vertices, result.mesh.faces)
    rep = result.report
    assert rep["solid_volume_mm3"] == pytest.approx(tm.volume, rel=1e-6)
    assert rep["surface_area_mm2"] == pytest.approx(tm.area, rel=1e-6)
    assert rep["euler_number"] == tm.euler_number
    assert rep["porosity_mesh"] == pytest.approx(1 - tm.volume / 125.0)


@pytest.fixture(scope="module")
def small_mesh():
    lattice = Lattice(surface="gyroid", porosity=0.7, cell_size=2.5)
    domain = Domain.box(5.0, 5.0, 5.0)
    return generate(lattice, domain, Grid.covering(domain, voxel=0.125)).mesh


@pytest.mark.parametrize("ext", [e for e in EXPORTERS if e != ".stla"])
def test_exported_files_reload_watertight(small_mesh, tmp_path, ext):
    path = export_mesh(small_mesh, tmp_path / f"part{ext}")
    loaded = trimesh.load(path, force="mesh")
    assert loaded.is_watertight
    assert len(loaded.faces) == len(small_mesh.faces)
    metres = 1e3 if ext == ".glb" else 1.0  # glTF's unit is the metre (a node scales the mm)
    assert loaded.volume * metres**3 == pytest.approx(small_mesh.volume_mm3, rel=1e-4)
    assert not list(tmp_path.glob(".*part"))  # no temporary left


def test_ascii_stl_reloads(small_mesh, tmp_path):
    path = export_mesh(small_mesh, tmp_path / "a.stl", ascii_stl=True)
    assert path.read_bytes().startswith(b"solid")
    loaded = trimesh.load(path)
    assert loaded.is_watertight and len(loaded.faces) == len(small_mesh.faces)


def test_3mf_declares_millimetres(small_mesh, tmp_path):
    import zipfile

    path = export_mesh(small_mesh, tmp_path / "p.3mf")
    with zipfile.ZipFile(path) as z:
        model = next(n for n in z.namelist() if n.endswith(".model"))
        assert b'unit="millimeter"' in z.read(model)


def test_binary_stl_matches_trimesh_writer(small_mesh, tmp_path):
    ours = export_mesh(small_mesh, tmp_path / "ours.stl")
    ref = trimesh.Trimesh(small_mesh.vertices, small_mesh.faces, process=False)
    theirs = tmp_path / "theirs.stl"
    ref.export(theirs)
    a = np.frombuffer(
        ours.read_bytes()[84:], dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]
    )
    b = np.frombuffer(theirs.read_bytes()[84:], dtype=a.dtype)
    np.testing.assert_array_equal(a["v"], b["v"])
    np.testing.assert_allclose(a["n"], b["n"], atol=1e-5)


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    from scaffold.io import mesh as mesh_io

    def broken(mesh, fh):
        fh.write(b"half a file")
        raise KeyboardInterrupt

    monkeypatch.setitem(mesh_io.EXPORTERS, ".stl", broken)
    m = mesh_io.Mesh(np.zeros((3, 3), np.float32), np.array([[0, 1, 2]]))
    with pytest.raises(KeyboardInterrupt):
        mesh_io.export_mesh(m, tmp_path / "x.stl")
    assert list(tmp_path.iterdir()) == []


def test_generate_on_device_matches_cpu(device):
    lattice = Lattice(surface="gyroid", porosity=0.65, cell_size=2.0)
    domain = Domain.box(4.0, 4.0, 4.0)
    grid = Grid.covering(domain, voxel=0.1)
    r = generate(lattice, domain, grid, device=device).report
    assert r["device"].startswith(device.split(":")[0])
    assert r["watertight"] and r["bodies"] == 1
    assert abs(r["porosity_voxel"] - 0.65) <= 0.005


def test_unreachable_porosity_names_range():
    lattice = Lattice(surface="gyroid", porosity=0.99, cell_size=2.0)
    domain = Domain.box(4.0, 4.0, 4.0)
    with pytest.raises(
        ValueError, match=r"outside what a gyroid network reaches \(0\.\d\d-0\.\d\d\)"
    ):
        generate(lattice, domain, Grid.covering(domain, voxel=0.1))


def test_too_few_voxels_per_cell():
    lattice = Lattice(surface="gyroid", porosity=0.7, cell_size=1.0)
    domain = Domain.box(4.0, 4.0, 4.0)
    with pytest.raises(ValueError, match="voxels per cell"):
        generate(lattice, domain, Grid.covering(domain, voxel=0.5))
    with pytest.warns(UserWarning, match="voxels per cell"):
        generate(lattice, domain, Grid.covering(domain, voxel=1 / 6))


def test_mesh_check_agrees_with_trimesh():
    from scaffold.geometry.mesh import Mesh, check_mesh

    lattice = Lattice(surface="gyroid", kind="network", porosity=0.8, cell_size=2.5)
    domain = Domain.sphere(7.3)
    grid = Grid.covering(domain, voxel=0.1)
    mesh = generate(lattice, domain, grid, keep_islands=True, mesher="skimage").mesh
    for m in (mesh, Mesh(mesh.vertices, mesh.faces[:-7])):  # closed with islands; then opened
        tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
        got = check_mesh(m)
        assert got.watertight == (tm.is_watertight and tm.is_winding_consistent)
        assert got.euler_number == tm.euler_number
        assert got.bodies == tm.body_count
    flipped = Mesh(mesh.vertices, np.concatenate([mesh.faces[:-1], mesh.faces[-1:, ::-1]]))
    assert not check_mesh(flipped).watertight


def test_mesh_check_refuses_doubled_and_edge_sharing_surfaces():
    """Each edge once each way, not merely an even count: a surface listed twice, and two
    closed tetrahedra sharing one edge (four faces on it), are not watertight (trimesh agrees)."""
    from scaffold.geometry.mesh import Mesh, check_mesh

    tet = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, -1], [-1, -1, 0]], float)
    one = Mesh(v[:4], tet)
    assert check_mesh(one).watertight and check_mesh(one).euler_number == 2
    doubled = Mesh(v[:4], np.concatenate([tet, tet]))
    # the second tetrahedron reuses vertices 0 and 1 (the shared edge) and adds 4 and 5
    other = np.array([[0, 1, 4], [0, 5, 1], [1, 5, 4], [0, 4, 5]])
    shared = Mesh(v, np.concatenate([tet, other]))
    for m in (doubled, shared):
        tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
        got = check_mesh(m)
        assert not got.watertight and not tm.is_watertight
        assert got.euler_number == tm.euler_number
        assert got.bodies == tm.body_count


@pytest.mark.parametrize("mesher", ["skimage", "vtk", "warp", "fused"])
def test_meshers_agree(mesher):
    """Every marching-cubes backend gives the same closed surface (volume, topology)."""
    from scaffold.meshing.marching_cubes import vtk_available

    if mesher == "vtk" and not vtk_available():
        pytest.skip("VTK (the 'fast' extra) is not installed")
    lattice = Lattice(surface="schwarz-d", porosity=0.6, cell_size=2.0)
    domain = Domain.cylinder(4.0, 3.0)
    grid = Grid.covering(domain, voxel=0.1)
    ref = generate(lattice, domain, grid, mesher="skimage").report
    got = generate(lattice, domain, grid, mesher=mesher).report
    assert got["watertight"] and got["bodies"] == 1
    assert got["euler_number"] == ref["euler_number"]
    # ambiguous cubes (at the domain's edges) are split differently: 0.1 % of volume
    assert got["solid_volume_mm3"] == pytest.approx(ref["solid_volume_mm3"], rel=2e-3)
    assert got["surface_area_mm2"] == pytest.approx(ref["surface_area_mm2"], rel=2e-3)


@pytest.mark.parametrize(
    "surface, kind", [("gyroid", "network"), ("lidinoid", "sheet"), ("rod", "network"),
                      ("iwp", "sheet"), ("fischer-koch-s", "network"), ("periodic", "network")],
)  # fmt: skip
def test_threaded_cpu_rows_are_bitwise_one_thread_per_node(surface, kind):
    """The CPU's threaded row sweep (a separable surface's x terms from the column table) is
    bitwise one launch of a thread per node evaluating the surface's own function."""
    from kernels.fields import solid_field_kernel
    from scaffold.fields.solid import launch_z, solid_field, terms_array
    from scaffold.runtime.device import warp

    wp = warp()
    terms = ((1.0, 1.0, 1.0, 0.0, 1.0, 0.3), (0.5, 0.0, 2.0, 1.0, 1.0, 0.0))
    terms = terms if surface == "periodic" else ()
    lattice = Lattice(surface=surface, kind=kind, porosity=0.5, cell_size=(2.5, 2.0, 1.5),
                      terms=terms)  # fmt: skip
    domain = Domain.cylinder(5.0, 4.0)
    grid = Grid.covering(domain, voxel=0.1)
    threaded = solid_field(lattice, domain, grid, level=0.3).numpy()
    single = wp.empty(grid.shape, dtype=float)
    launch_z(
        solid_field_kernel(surface, kind, "cylinder"),
        grid.shape,
        [wp.vec3(*grid.origin), wp.vec3(grid.voxel, grid.voxel, grid.voxel)],
        [
            wp.vec3(1 / 2.5, 1 / 2.0, 1 / 1.5),
            0.3,
            terms_array(terms, "cpu"),
            wp.vec3(5.0, 5.0, 4.0),
            wp.uint64(0),
            2 * np.pi / 1.5,
            wp.zeros(1, dtype=wp.vec4),  # the per-node form computes its own x terms
        ],
        [single],
        "cpu",
        threads=1,
    )
    np.testing.assert_array_equal(threaded.view(np.uint32), single.numpy().view(np.uint32))


def test_written_files_get_the_usual_permissions(small_mesh, tmp_path):
    """Atomic writes go through mkstemp (0600); the finished file gets 0666 minus the umask."""
    import os

    umask = os.umask(0)
    os.umask(umask)
    path = export_mesh(small_mesh, tmp_path / "p.stl")
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
