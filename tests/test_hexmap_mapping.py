"""TPMS cells mapped into hex meshes: checks, lattices, per-element porosity, watertightness."""

from pathlib import Path

import numpy as np
import pytest

from scaffold.fields.calibration import calibrate
from scaffold.io.hexmesh import read_hex_mesh, write_hex_mesh
from scaffold.mapping.hexmesh import (
    HexMesh,
    adapt_to_size,
    boundary_faces,
    box_face_constraints,
    check_elements,
    element_volumes,
    face_orientation_mismatches,
    shape_functions,
    structured_lattice,
)
from scaffold.mapping.mapped import MappedDesign, distortion_levels, generate_mapped, mapped_field

DATA = Path(__file__).parent / "data"


def np_gyroid(q):
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    return np.sin(x) * np.cos(y) + np.sin(y) * np.cos(z) + np.sin(z) * np.cos(x)


def np_schwarz_p(q):
    return np.cos(q[..., 0]) + np.cos(q[..., 1]) + np.cos(q[..., 2])


def np_det(corners, xi, h=1e-6):
    """det J by central differences of the NumPy forward map: (E, n)."""
    cols = []
    for c in range(3):
        d = np.zeros(3)
        d[c] = h
        plus = np.einsum("ni,eij->enj", shape_functions(xi + d), corners)
        minus = np.einsum("ni,eij->enj", shape_functions(xi - d), corners)
        cols.append((plus - minus) / (2 * h))
    return np.linalg.det(np.stack(cols, axis=-1))


def numpy_element_porosity(mesh, node_level, n_samples=20000, seed=0, phi=np_gyroid):
    """Void fraction of each element of a mapped gyroid network, by det-J-weighted Monte Carlo in
    NumPy (nodal level interpolated with the NumPy shape functions)."""
    rng = np.random.default_rng(seed)
    xi = rng.uniform(-1, 1, (n_samples, 3))
    n = shape_functions(xi)  # (S, 8)
    values = phi(np.pi * (xi + 1.0))
    level = n @ node_level[mesh.cells].T  # (S, E)
    void = values[:, None] > level
    w = np_det(mesh.corners, xi).T  # (S, E)
    return (void * w).sum(axis=0) / w.sum(axis=0)


def test_lattice_volumes_and_boundary():
    m = structured_lattice((4.0, 6.0, 2.0), (2, 3, 1))
    assert m.n_elements == 6 and len(m.points) == 3 * 4 * 2
    np.testing.assert_allclose(element_volumes(m), 8.0, rtol=1e-12)
    faces = boundary_faces(m)
    # 6 elements x 6 faces = 36; internal shared faces: x 3, y 4 -> 7 pairs = 14 faces
    assert faces.sum() == 36 - 14
    assert len(face_orientation_mismatches(m)) == 0
    check_elements(m)


def test_rotated_node_order_is_reported_as_orientation_mismatch():
    m = structured_lattice((4.0, 2.0, 2.0), (2, 1, 1))
    cells = m.cells.copy()
    cells[1] = cells[1][[1, 2, 3, 0, 5, 6, 7, 4]]  # same element, natural axes rotated about gamma
    rotated = HexMesh(points=m.points, cells=cells)
    check_elements(rotated)  # still a valid element
    pairs = face_orientation_mismatches(rotated)
    assert pairs.tolist() == [[0, 1]]


def test_inverted_element_is_refused_by_index_and_file():
    mesh = read_hex_mesh(DATA / "hex_inverted.inp")
    with pytest.raises(ValueError, match=r"element 5 of hex_inverted\.inp is inverted"):
        check_elements(mesh)


def test_degenerate_element_is_refused():
    m = structured_lattice((2.0, 2.0, 2.0), (1, 1, 1))
    p = m.points.copy()
    p[m.cells[0, 4:], 2] = 1e-5  # top face squashed onto the bottom: flat
    with pytest.raises(ValueError, match=r"element 0 is degenerate"):
        check_elements(HexMesh(points=p, cells=m.cells))


def test_distorted_element_warns_with_its_quality():
    m = structured_lattice((2.0, 2.0, 2.0), (1, 1, 1))
    p = m.points.copy()
    p[m.cells[0, 6]] = [1.4, 1.4, 1.4]  # corner (2, 2, 2) pushed in: nearly folded, not inverted
    with pytest.warns(UserWarning, match=r"worst is element 0 at 0\.18"):
        check_elements(HexMesh(points=p, cells=m.cells))
    p[m.cells[0, 6]] = [1.3, 1.3, 1.3]  # a little further: folded at that corner
    with pytest.raises(ValueError, match=r"element 0 is inverted"):
        check_elements(HexMesh(points=p, cells=m.cells))


def test_det_j_weighted_levels_meet_the_target_where_plain_calibration_does_not():
    """A flared element (cross-section 2.5x larger at one end): det J is quadratic along alpha,
    which weights the Schwarz P's porous slabs (cos X = 1 at both ends) more than the unit cell
    does. The unit-cell level misses 0.7 by 0.01; the det-J-weighted level hits it."""
    corners = np.array(
        [
            [0, 0, 0],
            [3, -1.5, -1.5],
            [3, 3.5, -1.5],
            [0, 2, 0],
            [0, 0, 2],
            [3, -1.5, 3.5],
            [3, 3.5, 3.5],
            [0, 2, 2],
        ],
        dtype=float,
    )
    mesh = HexMesh(points=corners, cells=np.arange(8)[None])
    ours = distortion_levels(mesh, MappedDesign(surface="schwarz-p"), np.array([0.7]))[0]
    plain = calibrate("schwarz-p", "network").level_for(0.7)
    got = numpy_element_porosity(mesh, np.full(8, ours), n_samples=200000, phi=np_schwarz_p)
    naive = numpy_element_porosity(mesh, np.full(8, plain), n_samples=200000, phi=np_schwarz_p)
    assert abs(got[0] - 0.7) < 0.003
    assert abs(naive[0] - 0.7) > 0.007


def test_adapt_to_size_equidistributes_along_an_axis():
    """Springs of stiffness 1/size: nodes along x end where integral dx / size is equal."""
    m = structured_lattice((10.0, 1.0, 1.0), (10, 1, 1))
    moved = adapt_to_size(
        m, lambda p: 1.0 + 0.3 * p[:, 0], fixed=box_face_constraints(m), iterations=2000
    )
    x = np.unique(np.round(moved.points[:, 0], 9))
    # exact equidistribution of 1 + 0.3 x: ln(1 + 0.3 x) equally spaced
    want = (np.exp(np.linspace(0, np.log(4.0), 11)) - 1.0) / 0.3
    np.testing.assert_allclose(x, want, atol=0.02)
    np.testing.assert_allclose(moved.points[:, 1:], m.points[:, 1:])  # y, z kept on the faces


@pytest.fixture(scope="module")
def perturbed_result():
    mesh = read_hex_mesh(DATA / "hex_perturbed.vtu")
    design = MappedDesign(surface="gyroid")
    mf = mapped_field(mesh, design, voxel=0.1)
    return mesh, mf


def test_perturbed_lattice_per_element_porosity_on_target(perturbed_result):
    mesh, mf = perturbed_result
    assert mesh.porosity is not None and np.ptp(mesh.porosity) > 0.1
    # Warp voxel counts per element
    assert np.nanmax(np.abs(mf.achieved - mesh.porosity)) <= 0.015
    # an independent NumPy Monte Carlo of the same mapped field (no voxels, no inverse map)
    ref = numpy_element_porosity(mesh, mf.node_level, n_samples=40000)
    np.testing.assert_allclose(ref, mesh.porosity, atol=0.03)


def test_perturbed_lattice_gives_one_watertight_body(perturbed_result, tmp_path):
    mesh = read_hex_mesh(DATA / "hex_perturbed.vtu")
    result = generate_mapped(mesh, MappedDesign(surface="gyroid"), voxel=0.1)
    rep = result.report
    assert rep["watertight"] and rep["bodies"] == 1
    assert rep["islands"]["removed"]  # fragments cut off at the box's faces do not survive
    assert rep["element_error_max"] <= 0.015
    # the mesh's enclosed volume (divergence theorem) against the volume-weighted target
    vol = element_volumes(mesh)
    want = float((mesh.porosity * vol).sum() / vol.sum())
    assert rep["porosity_target"] == pytest.approx(want)
    assert abs(rep["porosity_mesh"] - want) <= 0.03
    assert rep["domain_volume_mm3"] == pytest.approx(216.0, rel=1e-9)
    els = rep["elements"]
    assert [e["index"] for e in els] == list(range(27))
    worst = max(abs(e["achieved"] - e["target"]) for e in els)
    assert rep["element_error_max"] == pytest.approx(worst)
    # the surface stays inside the mesh's box
    v = result.mesh.vertices
    assert v.min() >= -1e-3 and v.max() <= 6.0 + 1e-3


def test_field_is_continuous_across_shared_faces():
    """NumPy: on a face shared by two elements of a perturbed lattice, phi(q) from either side
    agrees (TPMS periodic in q = pi (xi + 1), node orders consistent)."""
    mesh = read_hex_mesh(DATA / "hex_perturbed.vtu")
    rng = np.random.default_rng(1)
    t = rng.uniform(-1, 1, (50, 2))
    # elements 0 and 1 share the face alpha = +1 of 0 / alpha = -1 of 1 (x neighbours)
    left = np.column_stack([np.ones(50), t])
    right = np.column_stack([-np.ones(50), t])
    xl = np.einsum("ni,ij->nj", shape_functions(left), mesh.corners[0])
    xr = np.einsum("ni,ij->nj", shape_functions(right), mesh.corners[1])
    np.testing.assert_allclose(xl, xr, atol=1e-12)  # the same physical points
    np.testing.assert_allclose(
        np_gyroid(np.pi * (left + 1)), np_gyroid(np.pi * (right + 1)), atol=1e-12
    )


def test_identity_lattice_matches_plain_tpms(device):
    """A regular lattice of 2 mm cubes: the mapped field is the ordinary gyroid of cell 2 mm."""
    mesh = structured_lattice((4.0, 4.0, 4.0), (2, 2, 2))
    mf = mapped_field(mesh, MappedDesign(surface="gyroid"), voxel=0.1, porosity=0.6, device=device)
    g = mf.grid
    nz, ny, nx = g.shape
    z, y, x = np.meshgrid(
        *(g.origin[a] + np.arange(n) * g.voxel for a, n in ((2, nz), (1, ny), (0, nx))),
        indexing="ij",
    )
    inner = (x > 0.3) & (x < 3.7) & (y > 0.3) & (y < 3.7) & (z > 0.3) & (z < 3.7)
    level = mf.node_level[0]
    np.testing.assert_allclose(mf.node_level, level, atol=1e-9)  # uniform: one level
    want = np_gyroid(np.stack([x, y, z], -1) * np.pi) - level
    np.testing.assert_allclose(mf.field[inner], want[inner], atol=2e-4)


def test_hex_mesh_round_trip_through_formats(tmp_path):
    mesh = read_hex_mesh(DATA / "hex_perturbed.vtu")
    for ext in (".vtu", ".vtk", ".msh", ".inp"):
        path = write_hex_mesh(tmp_path / f"m{ext}", mesh)
        back = read_hex_mesh(path)
        np.testing.assert_array_equal(back.cells, mesh.cells)
        np.testing.assert_allclose(back.points, mesh.points, rtol=1e-12)
        if ext in (".vtu", ".vtk"):
            np.testing.assert_allclose(back.porosity, mesh.porosity)


def test_reader_refuses_non_hex_meshes(tmp_path):
    import meshio

    tet = meshio.Mesh(np.eye(4, 3), [("tetra", np.array([[0, 1, 2, 3]]))])
    meshio.write(tmp_path / "tet.vtu", tet)
    with pytest.raises(ValueError, match="tetra cells; only hexahedra"):
        read_hex_mesh(tmp_path / "tet.vtu")
    with pytest.raises(ValueError, match="does not exist"):
        read_hex_mesh(tmp_path / "missing.vtu")
    (tmp_path / "junk.vtu").write_text("not a mesh")
    with pytest.raises(ValueError, match="cannot read hex mesh junk.vtu"):
        read_hex_mesh(tmp_path / "junk.vtu")


def test_porosity_outside_reachable_range_names_the_element():
    mesh = structured_lattice((4.0, 2.0, 2.0), (2, 1, 1)).with_porosity([0.6, 0.995])
    with pytest.raises(ValueError, match=r"element 1 .*asks for porosity 0.995, outside"):
        mapped_field(mesh, MappedDesign(surface="gyroid"), voxel=0.1)


def np_inverse(corners, points, steps=12):
    """Vectorised NumPy Newton inversion of the trilinear map: (n, 3) natural coordinates."""
    from scaffold.mapping.hexmesh import CORNER_SIGNS as S

    xi = np.zeros((len(points), 3))
    for _ in range(steps):
        f = 1.0 + S[None] * xi[:, None, :]
        r = np.einsum("pi,pij->pj", f.prod(axis=2) / 8.0, corners) - points
        g = np.stack(
            [
                S[None, :, 0] * f[..., 1] * f[..., 2],
                S[None, :, 1] * f[..., 0] * f[..., 2],
                S[None, :, 2] * f[..., 0] * f[..., 1],
            ],
            axis=-1,
        )
        jac = np.einsum("pir,pic->prc", corners, g / 8.0)
        xi -= np.linalg.solve(jac, r[..., None])[..., 0]
    return xi


def test_mapped_field_matches_numpy_on_distorted_elements(device):
    """The Warp field at interior voxel nodes of the perturbed lattice equals phi - level at the
    natural coordinates found by a NumPy Newton inversion (nodes nudged off the surface aside)."""
    mesh = read_hex_mesh(DATA / "hex_perturbed.vtu")
    mf = mapped_field(mesh, MappedDesign(surface="gyroid"), voxel=0.2, device=device)
    g = mf.grid
    idx = np.argwhere((mf.element >= 0) & (mf.inside_fraction >= 1.0))  # well inside the mesh
    pts = np.asarray(g.origin) + idx[:, ::-1] * g.voxel
    inner = np.all((pts > 2.0) & (pts < 4.0), axis=1)  # the middle element, away from the cap
    inner |= np.random.default_rng(0).random(len(pts)) < 0.05  # and a sample of the rest
    idx, pts = idx[inner], pts[inner]
    elem = mf.element[tuple(idx.T)]
    xi = np_inverse(mesh.corners[elem], pts)
    assert np.abs(xi).max() <= 1.0 + 1e-6  # each node lies in the element the kernel chose
    level = np.einsum("pi,pi->p", shape_functions(xi), mf.node_level[mesh.cells[elem]])
    want = np_gyroid(np.pi * (xi + 1.0)) - level
    got = mf.field[tuple(idx.T)]
    cap = np.abs(got) > 0.01  # away from the level set (and its +eps nudge)
    centre = np.all((pts > 2.0) & (pts < 4.0), axis=1) & cap
    np.testing.assert_allclose(got[centre], want[centre], atol=1e-4)
    # elsewhere the boundary cap may only raise f (more void near the outside), never lower it
    assert (got[cap] >= want[cap] - 1e-4).all()


def test_mismatched_orientation_warns_of_a_seam():
    m = structured_lattice((4.0, 2.0, 2.0), (2, 1, 1))
    cells = m.cells.copy()
    cells[1] = cells[1][[1, 2, 3, 0, 5, 6, 7, 4]]
    rotated = HexMesh(points=m.points, cells=cells, porosity=np.full(2, 0.6))
    with pytest.warns(UserWarning, match=r"oriented differently .* elements 0 and 1"):
        mapped_field(rotated, MappedDesign(surface="gyroid"), voxel=0.1)


def test_reader_keeps_hexahedra_only_and_uses_quadratic_corners(tmp_path):
    import meshio

    lattice = structured_lattice((2.0, 2.0, 2.0), (1, 1, 1))
    quads = lattice.cells[:, [0, 1, 2, 3]]  # a boundary face, as Gmsh files carry them
    m = meshio.Mesh(lattice.points, [("quad", quads), ("hexahedron", lattice.cells)])
    meshio.write(tmp_path / "mixed.msh", m, file_format="gmsh22", binary=False)
    back = read_hex_mesh(tmp_path / "mixed.msh")
    np.testing.assert_array_equal(back.cells, lattice.cells)
    # a 20-node hexahedron: the first 8 nodes are the corners (VTK order), the rest mid-edge
    c = lattice.corners[0]
    mids = 0.5 * (c[[0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3]] + c[[1, 2, 3, 0, 5, 6, 7, 4, 4, 5, 6, 7]])
    q = meshio.Mesh(np.vstack([c, mids]), [("hexahedron20", np.arange(20)[None])])
    meshio.write(tmp_path / "quadratic.vtu", q)
    with pytest.warns(UserWarning, match="hexahedron20 elements are used through their 8 corner"):
        back = read_hex_mesh(tmp_path / "quadratic.vtu")
    np.testing.assert_array_equal(back.cells, [np.arange(8)])
    np.testing.assert_allclose(back.points[:8], c)


def test_periodic_terms_that_do_not_repeat_over_an_element_warn():
    MappedDesign(surface="periodic", terms=((1, 1, 0, 0, 1, 0), (1, 0, 2, 0, 1, 0)))  # whole
    with pytest.warns(UserWarning, match=r"h / lambda = \[0\.5, 0\.0, 0\.0\] is not whole"):
        MappedDesign(surface="periodic", terms=((1, 1, 0, 0, 2, 0),))
