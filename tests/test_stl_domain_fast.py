"""A mesh (STL) domain's distance grid: exact against independent references, band edge
included; the narrow band changes no output; tiled = untiled; watertight, one body, on target."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from test_tiled import merged, run_tiled

from scaffold.design.specs import Domain, Grid, Lattice
from scaffold.generation.generate import generate
from scaffold.runtime.device import warp


def _brute_distance(points, tri):
    """Unsigned distance from each point (N, 3) to the closest of triangles (F, 3, 3), by
    checking every triangle's face, edges and corners in float64 (NumPy)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    out = np.empty(len(points))
    for s in range(0, len(points), 512):
        p = points[s : s + 512, None, :]  # (P, 1, 3) against (F, 3)
        h = ((p - a) * n).sum(-1)  # signed height over each plane
        q = p - h[..., None] * n  # projection onto the plane
        inside = np.ones(h.shape, bool)
        for e0, e1 in ((a, b), (b, c), (c, a)):
            inside &= (np.cross(e1 - e0, q - e0) * n).sum(-1) >= 0
        best = np.where(inside, np.abs(h), np.inf)
        for e0, e1 in ((a, b), (b, c), (c, a)):
            e = e1 - e0
            t = np.clip(((p - e0) * e).sum(-1) / (e * e).sum(-1), 0.0, 1.0)
            best = np.minimum(best, np.linalg.norm(p - (e0 + t[..., None] * e), axis=-1))
        out[s : s + 512] = best.min(1)
    return out


def test_face_plane_bounds_the_distance_from_below():
    """The half-space a block keeps for each face (:func:`kernels.domains.face_plane`) never
    puts a point farther from the face than it is (brute force in float64), and is tight for
    points straight off the face, so skipping a face by it changes no closest face."""
    from kernels.domains import face_plane, triangle_closest

    wp = warp()

    @wp.kernel
    def planes(
        tri: wp.array2d(dtype=wp.vec3),
        c: wp.array(dtype=wp.vec3),
        p: wp.array2d(dtype=wp.vec3),
        out: wp.array2d(dtype=float),
    ):
        f, k = wp.tid()
        a, b, d = tri[f, 0], tri[f, 1], tri[f, 2]
        uv = triangle_closest(a, b, d, c[f])
        q = uv[0] * a + uv[1] * b + (1.0 - uv[0] - uv[1]) * d
        h = face_plane(a, b, d, c[f], q, wp.length(q - c[f]))
        o = p[f, k] - c[f]
        out[f, k] = o[0] * h[0] + o[1] * h[1] + o[2] * h[2] - h[3]

    rng = np.random.default_rng(7)
    n, m = 300, 64
    tri = rng.uniform(0, 10, (n, 3, 3)).astype(np.float32)
    centre = (tri.mean(axis=1) + rng.normal(0, 0.5, (n, 3))).astype(np.float32)
    centre[:20] = tri[:20].mean(axis=1)  # centres on their face: the normal is the direction
    points = (centre[:, None] + rng.normal(0, 0.3, (n, m, 3))).astype(np.float32)
    out = wp.zeros((n, m), dtype=float, device="cpu")
    arrays = [wp.array(v, dtype=wp.vec3) for v in (tri, centre, points)]
    wp.launch(planes, dim=(n, m), inputs=[*arrays, out])
    bound = out.numpy()
    exact = np.stack(
        [_brute_distance(points[f].astype(np.float64), tri[f : f + 1].astype(np.float64))
         for f in range(n)]
    )  # fmt: skip
    assert (bound <= exact).all()
    assert (bound > exact - 0.01).mean() > 0.2  # not a vacuous bound


def _grid_values(domain, grid, lattice):
    """The distance grid a generate run reads, at every node (mm)."""
    from kernels.domains import mesh_grid
    from scaffold.fields.solid import _domain_args

    wp = warp()
    _, address = _domain_args(domain, "cpu", grid, None, lattice)

    @wp.kernel
    def read(grid_id: wp.uint64, origin: wp.vec3, h: float, out: wp.array3d(dtype=float)):
        i, j, k = wp.tid()
        p = wp.vec3(origin[0] + float(k) * h, origin[1] + float(j) * h, origin[2] + float(i) * h)
        out[i, j, k] = mesh_grid(p, wp.vec3(0.0, 0.0, 0.0), grid_id)

    out = wp.zeros(grid.shape, dtype=float, device="cpu")
    wp.launch(read, dim=grid.shape, inputs=[address, wp.vec3(*grid.origin), grid.voxel, out])
    return out.numpy().astype(np.float64)


def _nodes(grid):
    z, y, x = np.indices(grid.shape)
    return np.stack([x, y, z], -1).reshape(-1, 3) * grid.voxel + np.asarray(grid.origin)


def _domain(tmp_path, mesh, name="domain.stl"):
    from scaffold.io.mesh import load_domain

    path = tmp_path / name
    mesh.export(path)
    return load_domain(path), path


@pytest.mark.parametrize("shape", ["torus", "sphere"])
def test_distance_grid_is_exact_to_the_band_edge(tmp_path, shape):
    """Every node: the side a winding number gives, the brute-force distance within the
    band, the band's value beyond, on both sides of the band's edge."""
    from scaffold.fields.solid import mesh_band

    if shape == "torus":
        m = trimesh.creation.torus(major_radius=2.6, minor_radius=1.2, major_sections=20,
                                   minor_sections=10)  # fmt: skip
    else:
        m = trimesh.creation.icosphere(subdivisions=2, radius=2.5)
    domain, _ = _domain(tmp_path, m)
    lattice = Lattice(surface="gyroid", porosity=0.6, cell_size=1.5)
    grid = Grid.covering(domain, voxel=0.2)
    d = _grid_values(domain, grid, lattice).ravel()
    points = _nodes(grid)
    exact = _brute_distance(points, domain.vertices[domain.faces].astype(np.float64))
    band = mesh_band(lattice, grid) * grid.voxel
    inner, outer = exact < band * (1 - 1e-5), exact > band * (1 + 1e-5)
    edge = np.abs(exact - band) < grid.voxel
    assert (edge & inner).sum() > 50 and (edge & outer).sum() > 50  # the edge is exercised
    np.testing.assert_allclose(np.abs(d[inner]), exact[inner], atol=2e-6)
    np.testing.assert_allclose(np.abs(d[outer]), band, rtol=1e-6)
    from test_generate_outside import _winding

    inside = _winding(points, domain.vertices[domain.faces].astype(np.float64)) > 0.5
    clear = exact > 1e-3
    np.testing.assert_array_equal((d < 0)[clear], inside[clear])


def test_distance_grid_matches_the_analytic_cylinder(tmp_path):
    """A finely faceted STL cylinder's distance grid against the analytic cylinder's signed
    distance, within the facets' chord error, inside the band."""
    from scaffold.fields.solid import mesh_band

    sections, r = 256, 2.5
    m = trimesh.creation.cylinder(radius=r, height=4.0, sections=sections)
    domain, _ = _domain(tmp_path, m)
    lattice = Lattice(surface="gyroid", porosity=0.7, cell_size=2.0)
    grid = Grid.covering(domain, voxel=0.1)
    d = _grid_values(domain, grid, lattice).ravel()
    p = _nodes(grid)  # the domain's frame: its bounding box starts at 0
    dr = np.hypot(p[:, 0] - r, p[:, 1] - r) - r
    dz = np.abs(p[:, 2] - 2.0) - 2.0
    analytic = np.hypot(np.maximum(dr, 0), np.maximum(dz, 0)) + np.minimum(np.maximum(dr, dz), 0)
    band = mesh_band(lattice, grid) * grid.voxel
    chord = r * (1 - np.cos(np.pi / sections))
    within = np.abs(analytic) < band - chord - 1e-4
    assert within.sum() > 1000
    np.testing.assert_allclose(d[within], analytic[within], atol=chord + 1e-5)
    beyond = np.abs(analytic) > band + chord + 1e-4
    np.testing.assert_array_equal(np.sign(d[beyond]), np.sign(analytic[beyond]))


def _mesh_arrays(result):
    return np.asarray(result.mesh.vertices), np.asarray(result.mesh.faces)


@pytest.mark.parametrize(
    "lattice",
    [
        Lattice(surface="gyroid", porosity=0.7, cell_size=2.0),
        Lattice(surface="schwarz-d", kind="sheet", porosity=0.75, cell_size=(2.0, 2.0, 1.5)),
    ],
    ids=["gyroid", "schwarz-d-sheet"],
)
def test_narrow_band_gives_the_wide_bands_mesh(tmp_path, monkeypatch, lattice):
    """A uniform design's band (as wide as its consumers need) gives bitwise the mesh, level
    and porosity of the wide band used before (3 L, at least 6 voxels), whose clamp was
    already invisible."""
    import dataclasses

    import scaffold.fields.solid as solid

    m = trimesh.creation.cylinder(radius=2.5, height=4.0, sections=64)
    domain, _ = _domain(tmp_path, m)
    grid = Grid.covering(domain, voxel=0.1)
    narrow = generate(lattice, domain, grid)
    band = solid.mesh_band(lattice, grid)
    solid._MESHES.clear()
    graded = dataclasses.replace(
        lattice, porosity=f"linear:z:{lattice.porosity}:{lattice.porosity}"
    )
    wide = solid.mesh_band(graded, grid)
    assert wide >= 1.5 * band  # the old rule
    monkeypatch.setattr(solid, "mesh_band", lambda lat, g: wide)
    before = generate(lattice, domain, grid)
    solid._MESHES.clear()
    for a, b in zip(_mesh_arrays(narrow), _mesh_arrays(before), strict=True):
        np.testing.assert_array_equal(a, b)
    assert narrow.report["level"] == before.report["level"]
    assert narrow.report["porosity_voxel"] == before.report["porosity_voxel"]


def _tiled_and_whole(tmp_path, monkeypatch):
    """A torus STL generated whole and in bricks; every distance grid either run builds."""
    import scaffold.fields.solid as solid
    from kernels.domains import DISTANCE_HEADER

    built = []
    build = solid.mesh_distance_volume

    def recorded(mesh, domain, grid, rows, **kw):
        buffer = build(mesh, domain, grid, rows, **kw)
        n = rows[1] - rows[0] + 1
        values = buffer.numpy()[DISTANCE_HEADER:].reshape(n, *grid.shape[1:]).copy()
        built.append((rows, kw.get("band_voxels"), values))
        return buffer

    monkeypatch.setattr(solid, "mesh_distance_volume", recorded)
    m = trimesh.creation.torus(major_radius=2.4, minor_radius=1.1, major_sections=32,
                               minor_sections=16)  # fmt: skip
    domain, _ = _domain(tmp_path, m)
    lattice = Lattice(surface="gyroid", porosity=0.7, cell_size=1.5)
    grid = Grid.covering(domain, voxel=0.08)
    whole = generate(lattice, domain, grid)
    solid._MESHES.clear()
    untiled = len(built)
    bricks, _ = run_tiled(lattice, domain, grid, max_memory=grid.shape[1] * grid.shape[2] * 40 * 8)
    assert len(bricks) >= 4
    joined = merged(bricks)  # in the grid's frame; the whole mesh is where the STL is
    from scaffold.geometry.mesh import Mesh

    ours = Mesh(joined.vertices + np.asarray(domain.origin, np.float32), joined.faces)
    return whole, ours, built[:untiled], built[untiled:], grid


def _triangle_mismatch(a, b):
    """Largest corner distance [mm] between the triangles of meshes ``a`` and ``b`` paired by
    centroid, each pair compared in the best of its three rotations (winding kept); ``inf``
    if the counts differ or the pairing is not one to one."""
    ta = a.vertices.astype(np.float64)[a.faces]
    tb = b.vertices.astype(np.float64)[b.faces]
    if ta.shape != tb.shape:
        return np.inf
    _, pair = cKDTree(tb.mean(axis=1)).query(ta.mean(axis=1))
    if len(np.unique(pair)) != len(pair):
        return np.inf
    tb = tb[pair]
    rotations = [np.abs(ta - np.roll(tb, r, axis=1)).max(axis=(1, 2)) for r in range(3)]
    return float(np.min(rotations, axis=0).max())


def test_stl_domain_distance_grid_is_the_same_in_bricks(tmp_path, monkeypatch):
    """Each brick's distance grid is bitwise the whole grid's rows: the closest of equally close
    triangles (mirror images about the torus's diagonal planes) does not depend on where the
    brick starts its 4^3 blocks."""
    _, _, whole, tiled, grid = _tiled_and_whole(tmp_path, monkeypatch)
    full = {band: values for rows, band, values in whole if rows == (0, grid.shape[0] - 1)}
    assert tiled and full
    for (first, last), band, values in tiled:
        np.testing.assert_array_equal(values, full[band][first : last + 1])


def test_stl_domain_tiled_equals_untiled(tmp_path, monkeypatch):
    """Brick by brick: the untiled mesh, every triangle's corners bitwise (the bricks' grid
    frame moved by the origin in float32, as the whole run's); watertight, one body, on
    target."""
    whole, ours, _, _, _ = _tiled_and_whole(tmp_path, monkeypatch)
    assert _triangle_mismatch(ours, whole.mesh) == 0.0
    r = whole.report
    assert r["watertight"] and r["bodies"] == 1
    assert abs(r["porosity_voxel"] - 0.7) <= 0.002


def test_triangle_mismatch_sees_a_moved_or_flipped_triangle():
    """The comparison above is not blind: a corner moved by 1e-4 mm, or one triangle's winding
    reversed, is found."""
    m = trimesh.creation.icosphere(subdivisions=2, radius=2.0)
    from scaffold.geometry.mesh import Mesh

    a = Mesh(m.vertices.astype(np.float32), m.faces)
    assert _triangle_mismatch(a, Mesh(a.vertices, np.roll(a.faces, 1, axis=1))) == 0.0
    moved = a.vertices.copy()
    moved[5, 0] += 1e-4
    assert _triangle_mismatch(a, Mesh(moved, a.faces)) > 9e-5
    flipped = a.faces.copy()
    flipped[7] = flipped[7][::-1]
    assert _triangle_mismatch(a, Mesh(a.vertices, flipped)) > 0.1


def test_stl_domain_is_the_analytic_domain(tmp_path):
    """The same cylinder as an STL and analytically: watertight, one body, on target, and
    nearly the same solid volume (the facets' chord error is ~1e-4 of the radius)."""
    m = trimesh.creation.cylinder(radius=3.0, height=5.0, sections=256)
    stl, _ = _domain(tmp_path, m)
    lattice = Lattice(surface="gyroid", porosity=0.7, cell_size=2.0)
    a = generate(lattice, Domain.cylinder(6.0, 5.0), Grid.covering(Domain.cylinder(6.0, 5.0),
                                                                  voxel=0.1))  # fmt: skip
    s = generate(lattice, stl, Grid.covering(stl, voxel=0.1))
    for r in (a.report, s.report):
        assert r["watertight"] and r["bodies"] == 1
        assert abs(r["porosity_voxel"] - 0.7) <= 0.002
    assert abs(s.report["solid_volume_mm3"] / a.report["solid_volume_mm3"] - 1) < 0.01
