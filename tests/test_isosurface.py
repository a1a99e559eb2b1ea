"""The fused marching-cubes backend (kernels/isosurface.py): its built case table, against
scikit-image and trimesh, exact zeros, per-slab prefix sums, bricks and CUDA."""

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from kernels.isosurface import T_MIN
from scaffold.design.specs import Grid
from scaffold.geometry.mesh import Mesh, check_mesh
from scaffold.meshing.marching_cubes import MESHERS, fused_extract, marching_cubes


def _cuda():
    from scaffold.runtime.device import warp

    return any(str(d).startswith("cuda") for d in warp().get_devices())


def _closed_gyroid(n=64, level=0.3):
    x = np.linspace(0, 4 * np.pi, n, dtype=np.float32)
    z, y, x = np.meshgrid(x, x, x, indexing="ij")
    f = np.sin(x) * np.cos(y) + np.sin(y) * np.cos(z) + np.sin(z) * np.cos(x) - level
    f = f.astype(np.float32)
    f[[0, -1]] = f[:, [0, -1]] = f[:, :, [0, -1]] = 1.0  # void outside: a closed surface
    f[f == 0] = 1e-6  # no node on the level (scikit-image drops the triangles it would make)
    return f


def _fused(f, z0=0):
    points, faces = fused_extract(f, z0=z0)
    return Mesh(points.numpy(), faces.numpy())


def test_every_case_gives_a_closed_outward_surface_with_one_sphere_per_solid_piece():
    """All 256 sign patterns of one cube, in a void shell: watertight and wound outwards, and
    as many spheres (Euler number 2 each) as the solid corners have edge-connected pieces:
    solid corners that touch only diagonally are kept apart, never cracked."""
    for case in range(256):
        f = np.ones((4, 4, 4), np.float32)
        for c in range(8):
            f[1 + (c >> 2), 1 + ((c >> 1) & 1), 1 + (c & 1)] = 1.0 if (case >> c) & 1 else -1.0
        pieces = ndimage.label(f <= 0)[1]
        mesh = _fused(f)
        if pieces == 0:
            assert len(mesh.faces) == 0
            continue
        got = check_mesh(mesh)
        assert got.watertight, case
        assert got.euler_number == 2 * pieces, case
        assert got.bodies == pieces, case
        assert mesh.volume_mm3 > 0, case
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        assert tm.is_watertight and tm.is_winding_consistent, case


def test_same_surface_as_scikit_image_on_a_smooth_field():
    f = _closed_gyroid()
    ref_index, ref_faces = MESHERS["skimage"](f)
    got_index, got_faces = MESHERS["fused"](f)
    assert len(got_faces) == len(ref_faces) and len(got_index) == len(ref_index)
    # the same edge crossings, up to the clamp away from the nodes
    for a, b in ((got_index, ref_index), (ref_index, got_index)):
        assert cKDTree(b).query(a)[0].max() <= T_MIN * 1.01
    grid = Grid(origin=(0.0, 0.0, 0.0), voxel=0.1, shape=f.shape)
    ref = marching_cubes(f, grid, backend="skimage")
    got = marching_cubes(f, grid, backend="fused")
    assert check_mesh(got) == check_mesh(ref)
    assert got.volume_mm3 == pytest.approx(ref.volume_mm3, rel=1e-4)
    assert got.area_mm2 == pytest.approx(ref.area_mm2, rel=1e-3)


def test_exact_zeros_give_no_zero_area_triangle():
    """A quantised field (many nodes exactly on the level) stays watertight with no
    degenerate triangle."""
    f = np.round(_closed_gyroid(48) * 2.0)
    assert np.count_nonzero(f == 0) > 1000
    mesh = _fused(f)
    t = mesh.vertices[mesh.faces].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    assert area.min() > 0
    got = check_mesh(mesh)
    assert got.watertight and mesh.volume_mm3 > 0
    assert got.euler_number == trimesh.Trimesh(mesh.vertices, mesh.faces).euler_number


def _fused_nodes(f):
    """The per-node kernels (CUDA's form), run on Warp's CPU."""
    from scaffold.meshing.marching_cubes import _fused_extract_nodes
    from scaffold.runtime.device import warp

    points, faces = _fused_extract_nodes(
        warp().array(f, dtype=float, device="cpu"), (0.0, 0.0, 0.0), 1.0, 0
    )
    return Mesh(points.numpy(), faces.numpy())


def test_slabs_of_the_prefix_sums_give_bitwise_the_same_mesh(monkeypatch):
    import scaffold.meshing.marching_cubes as meshing

    f = _closed_gyroid(40)
    whole = _fused_nodes(f)
    monkeypatch.setattr(meshing, "FUSED_SLAB_NODES", 3 * 40 * 40 + 7)  # 3 rows a slab
    sliced = _fused_nodes(f)
    np.testing.assert_array_equal(sliced.vertices, whole.vertices)
    np.testing.assert_array_equal(sliced.faces, whole.faces)


@pytest.mark.parametrize("threads", [1, 2, 3, 7, 19])
@pytest.mark.parametrize("case", ["gyroid", "noise", "zeros", "open"])
def test_cpu_rows_in_slabs_give_the_whole_grid_mesh(case, threads):
    """The CPU's row kernels in z slabs of any size (down to two planes a slab, 19 threads on
    40 planes) give bitwise the per-node kernels' mesh of the whole grid: the same vertices
    in the same order and the same faces, so slab seams are welded and nothing is lost."""
    if case == "gyroid":
        f = _closed_gyroid(40)
    elif case == "noise":
        f = _noise(3, shape=(40, 23, 31))
    elif case == "zeros":  # nodes exactly on the level
        f = np.round(_closed_gyroid(40) * 2.0)
    else:  # a brick's field: solid on its faces, so the surface is cut open there
        f = _closed_gyroid(40)[1:-1, 1:-1, 1:-1].copy()
    whole = _fused_nodes(f)
    assert len(whole.faces) > 1000
    points, faces = fused_extract(f, threads=threads)
    np.testing.assert_array_equal(points.numpy(), whole.vertices)
    np.testing.assert_array_equal(faces.numpy(), whole.faces)
    if case != "open":
        assert check_mesh(Mesh(points.numpy(), faces.numpy())).watertight


def test_bricks_sharing_a_plane_give_the_whole_grid_triangles():
    """Two bricks meshed apart (the second from grid row z0) give the whole grid's triangles,
    vertices on the shared plane bitwise equal: tiling leaves no seam."""
    f = _closed_gyroid(48)
    grid = Grid(origin=(-1.0, 2.0, 0.5), voxel=0.05, shape=f.shape)
    whole = marching_cubes(f, grid, backend="fused")
    a = marching_cubes(f[:21], grid, backend="fused")
    b = marching_cubes(f[20:], grid, backend="fused", z0=20)

    def soup(*meshes):
        tris = np.concatenate([m.vertices[m.faces] for m in meshes]).reshape(-1, 9)
        return tris[np.lexsort(tris.T[::-1])]

    np.testing.assert_array_equal(soup(a, b), soup(whole))
    # an open brick is wound outwards too: normals point up the field
    t = a.vertices[a.faces].astype(np.float64)
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    c = (t.mean(axis=1) - grid.origin) / grid.voxel
    n *= 0.2 / np.linalg.norm(n, axis=1)[:, None]
    ahead = ndimage.map_coordinates(f, (c + n)[:, ::-1].T, order=1)
    behind = ndimage.map_coordinates(f, (c - n)[:, ::-1].T, order=1)
    assert np.mean(ahead > behind) > 0.99


def test_refuses_a_brick_over_int32_indices():
    big = np.broadcast_to(np.float32(1.0), (2**11, 2**10, 2**10))  # 2^31 nodes, no memory
    with pytest.raises(ValueError, match="2\\^31 nodes per brick"):
        fused_extract(big)


@pytest.mark.skipif(not _cuda(), reason="no CUDA device")
def test_cuda_gives_the_cpu_mesh():
    from scaffold.runtime.device import warp

    wp = warp()
    f = _closed_gyroid(96)
    cpu = _fused(f)
    points, faces = fused_extract(wp.array(f, dtype=float, device="cuda"))
    np.testing.assert_array_equal(faces.numpy(), cpu.faces)
    np.testing.assert_allclose(points.numpy(), cpu.vertices, atol=1e-5)


# ------------------------------------------- cleanup and mesh check where the field lives


def _noise(seed, shape=(40, 36, 32), shift=0.0):
    rng = np.random.default_rng(seed)
    f = ndimage.gaussian_filter(rng.standard_normal(shape), 1.5).astype(np.float32) + shift
    f[[0, -1]] = f[:, [0, -1]] = f[:, :, [0, -1]] = 1.0
    return f


def _hollow_balls():
    """Two solid shells, one with a closed pore inside: a loose piece and a cavity."""
    z, y, x = np.mgrid[0:40, 0:40, 0:60].astype(np.float32)
    r1 = np.sqrt((x - 18) ** 2 + (y - 20) ** 2 + (z - 20) ** 2)
    r2 = np.sqrt((x - 46) ** 2 + (y - 20) ** 2 + (z - 20) ** 2)
    shell = np.maximum(r1 - 14, 7 - r1)
    return np.minimum(shell, r2 - 6).astype(np.float32)


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not _cuda(), reason="no CUDA"))]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", ["noise-0", "noise-1", "noise-2", "hollow"])
@pytest.mark.parametrize("keep", [True, False])
def test_device_cleanup_is_scipys(case, keep, device):
    """Union-find labelling on a Warp array finds SciPy's pieces and changes the same nodes."""
    from scaffold.fields.islands import _remove_islands_scipy, remove_islands
    from scaffold.runtime.device import warp

    wp = warp()
    if case == "hollow":
        f = _hollow_balls()
    else:
        seed = int(case[-1])
        f = _noise(seed, shift=0.05 * seed)
    grid = Grid(origin=(0.0, 0.0, 0.0), voxel=0.1, shape=f.shape)
    host = f.copy()
    ref = _remove_islands_scipy(host, grid, keep)
    dev = wp.array(f, dtype=float, device=device)
    got = remove_islands(dev, grid, keep=keep)
    assert got == ref
    assert ref.count >= 1 and (case != "hollow" or ref.cavities == 1)
    np.testing.assert_array_equal(dev.numpy(), host)


@pytest.mark.parametrize("threads", [1, 2, 5])
@pytest.mark.parametrize("case", ["noise-0", "noise-1", "noise-2", "hollow", "thin", "solid"])
@pytest.mark.parametrize("keep", [True, False])
def test_host_cleanup_by_runs_is_scipys(case, keep, threads):
    """The host's cleanup (runs along x joined by union-find, z slabs in parallel, forced down
    to a few planes a slab) finds SciPy's pieces, keeps the same largest one (ties: the first
    in raster order) and changes the same nodes to the same values."""
    from scaffold.fields.islands import _remove_islands_runs, _remove_islands_scipy

    if case == "hollow":
        f = _hollow_balls()
    elif case == "thin":  # pieces one node wide and equal in size, open to every face
        f = _noise(4, shape=(11, 3, 29), shift=0.3)
        f[:, :, ::4] = -1.0
    elif case == "solid":  # one piece, nothing to do
        f = np.full((6, 5, 4), -1.0, np.float32)
    else:
        seed = int(case[-1])
        f = _noise(seed, shape=(30, 17, 41), shift=0.05 * seed)
        if seed == 1:
            f[[0, -1]] = -0.5  # solid on the border: void pieces enclosed by it
    grid = Grid(origin=(0.0, 0.0, 0.0), voxel=0.1, shape=f.shape)
    ref_field, got_field = f.copy(), f.copy()
    ref = _remove_islands_scipy(ref_field, grid, keep)
    got = _remove_islands_runs(got_field, grid, keep, threads=threads)
    assert got == ref
    np.testing.assert_array_equal(got_field, ref_field)
    if case.startswith("noise") or case == "hollow":
        assert ref.count >= 1 and (case != "hollow" or ref.cavities == 1)


def _contacts_brute(f: np.ndarray, flagged: np.ndarray):
    """SciPy's labels of both phases, and node by node over the six face neighbours: the solid
    labels next to a void label ``flagged`` (bool over labels 1..), and ``np.unique`` of the
    (solid, void) label pairs of the other face-adjacent nodes."""
    from scipy import ndimage

    solid, ns = ndimage.label(f <= 0)
    void, _ = ndimage.label(f > 0)
    flags = np.concatenate([[False], flagged])
    near, pairs = np.zeros(ns + 1, bool), []
    for axis in range(3):
        lo, hi = [slice(None)] * 3, [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        for a, b in ((tuple(lo), tuple(hi)), (tuple(hi), tuple(lo))):
            s, v = solid[a], void[b]
            touch = (s > 0) & (v > 0)
            near[s[touch & flags[v]]] = True
            inner = touch & ~flags[v]
            pairs.append(np.stack([s[inner], v[inner]], 1).astype(np.int64))
    return solid, void, near[1:], np.unique(np.concatenate(pairs), axis=0)


@pytest.mark.parametrize("threads", [1, 2, 5])
@pytest.mark.parametrize("case", ["noise-0", "noise-1", "smooth", "hollow", "thin", "tiny"])
def test_runs_give_scipys_labels_and_contacts(case, threads):
    """Runs expanded to labels are SciPy's label volumes (the void's runs found as the gaps
    between the solid's are the ones found from the field); the contacts between solid and
    void pieces are the brute-force node pairs' (flagged void pieces only marked); the distinct
    pairs equal ``np.unique(..., axis=0)``."""
    from scaffold.fields.islands import (
        phase_pieces,
        piece_contacts,
        solid_and_void_pieces,
        unique_pairs,
    )

    rng = np.random.default_rng(7)
    if case == "hollow":
        f = _hollow_balls()
    elif case == "thin":
        f = _noise(4, shape=(11, 3, 29), shift=0.3)
        f[:, :, ::4] = -1.0
    elif case == "tiny":
        f = rng.standard_normal((2, 1, 3)).astype(np.float32)
    elif case == "smooth":
        f = _noise(3, shape=(37, 26, 45))
    else:
        f = rng.standard_normal((13, 9, 21)).astype(np.float32) + float(case[-1]) * 0.3
    solid, void = solid_and_void_pieces(f, threads=threads)
    for got, phase in ((solid, 1), (void, 0)):
        ref = phase_pieces(f, phase, threads=threads)
        for name in ("first", "counts", "starts", "ends", "root"):
            np.testing.assert_array_equal(getattr(got, name), getattr(ref, name))
    s_labels, v_labels = solid.labels(), void.labels()
    nz, _, nx = f.shape
    flagged = rng.random(int(v_labels.max(initial=0))) < 0.4
    ref_solid, ref_void, ref_near, ref_pairs = _contacts_brute(f, flagged)
    np.testing.assert_array_equal(solid.label_rows(s_labels, 0, nz, nx), ref_solid)
    np.testing.assert_array_equal(void.label_rows(v_labels, 0, nz, nx), ref_void)
    np.testing.assert_array_equal(void.label_rows(v_labels, 1, nz, nx), ref_void[1:])
    near, pairs = piece_contacts(solid, void, flagged[v_labels - 1], threads=threads)
    got_near = np.zeros(len(ref_near) + 1, bool)
    got_near[s_labels[near]] = True
    np.testing.assert_array_equal(got_near[1:], ref_near)
    np.testing.assert_array_equal(pairs, ref_pairs)
    assert pairs.dtype == np.int64 and pairs.shape[1] == 2
    a, b = rng.integers(0, 40, 500), rng.integers(0, 9, 500)
    np.testing.assert_array_equal(
        unique_pairs(a, b, 8), np.unique(np.stack([a, b], 1).astype(np.int64), axis=0)
    )


@pytest.mark.parametrize("case", ["closed", "opened", "flipped", "doubled", "fan", "pieces"])
def test_host_mesh_check_agrees_with_the_sorted_check_and_trimesh(case):
    """The linear host check (out-edge lists, pairing in z slabs) and the sorted one agree,
    and agree with trimesh, on closed, open, mis-wound, doubled, wide-fan and many-piece
    meshes."""
    from scaffold.geometry.mesh import _check_mesh_sorted

    mesh = marching_cubes(
        _closed_gyroid(40), Grid(origin=(0.0, 0.0, 0.0), voxel=0.1, shape=(40,) * 3),
        backend="fused",
    )  # fmt: skip
    vertices, faces = mesh.vertices, mesh.faces.copy()
    if case == "opened":
        faces = faces[:-5]
    elif case == "flipped":
        faces[::97] = faces[::97, ::-1]
    elif case == "doubled":
        faces = np.concatenate([faces, faces[:4]])
    elif case == "fan":  # a cone of 300 sides: one vertex with 300 edges (the sorted path)
        cone = trimesh.creation.cone(1.0, 2.0, sections=300)
        vertices, faces = cone.vertices.astype(np.float32), cone.faces
    elif case == "pieces":
        balls = marching_cubes(
            _hollow_balls(), Grid(origin=(0.0, 0.0, 0.0), voxel=0.1, shape=(40, 40, 60))
        )
        vertices, faces = balls.vertices, balls.faces
    m = Mesh(vertices, faces)
    got, ref = check_mesh(m), _check_mesh_sorted(m)
    assert got == ref
    tm = trimesh.Trimesh(vertices, faces, process=False)
    assert got.watertight == (tm.is_watertight and tm.is_winding_consistent)
    assert got.euler_number == tm.euler_number
    assert got.bodies == tm.body_count
    assert got.watertight == (case in ("closed", "fan", "pieces"))


@pytest.mark.parametrize(
    "case", ["closed", "slab", "flipped", "doubled", "degenerate", "fan", "pieces", "empty"]
)
def test_edge_uses_and_vertex_pieces_agree_with_sorting_and_trimesh(case):
    """Edges counted from out-edge lists (no sort) are the sorted count's and trimesh's: the
    distinct edges, those one face uses, those more than two use; vertex pieces are trimesh's
    connected components (numbered by their smallest vertex)."""
    from scaffold.geometry.mesh import _edge_uses_sorted, edge_uses, vertex_pieces

    f = _hollow_balls() if case == "pieces" else _closed_gyroid(40)
    mesh = marching_cubes(
        f[:17] if case == "slab" else f, Grid(origin=(0.0, 0.0, 0.0), voxel=0.1, shape=f.shape),
        backend="fused",
    )  # fmt: skip
    vertices, faces = mesh.vertices, mesh.faces.astype(np.int64)
    if case == "flipped":
        faces[::97] = faces[::97, ::-1]
    elif case == "doubled":  # edges used three and four times
        faces = np.concatenate([faces, faces[:4], faces[10:11], faces[10:11]])
    elif case == "degenerate":  # a face with a repeated corner, and an unused vertex
        faces = np.concatenate([faces, [[faces[0, 0], faces[0, 0], faces[5, 1]]]])
        vertices = np.concatenate([vertices, [[9.0, 9.0, 9.0]]]).astype(np.float32)
    elif case == "fan":  # one vertex with 300 edges: the sorted path
        cone = trimesh.creation.cone(1.0, 2.0, sections=300)
        vertices, faces = cone.vertices.astype(np.float32), cone.faces
    elif case == "empty":
        faces = faces[:0]
    m = Mesh(vertices, faces)
    got, ref = edge_uses(m), _edge_uses_sorted(m)
    assert (got.edges, got.overused, got.used_vertices) == (
        ref.edges, ref.overused, ref.used_vertices,
    )  # fmt: skip
    np.testing.assert_array_equal(got.open, ref.open.reshape(-1, 2))
    assert got.open.dtype == np.int64
    pieces, piece = vertex_pieces(m)
    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True
    assert np.all((piece >= 0) == used)
    if case == "empty":
        assert got.edges == 0 and pieces == 0
        return
    tm = trimesh.Trimesh(vertices, faces, process=False)
    if case != "degenerate":  # trimesh drops the repeated corner's edge
        uses = np.bincount(tm.edges_unique_inverse)
        assert got.edges == len(tm.edges_unique)
        edges = tm.edges_unique[uses == 1]
        np.testing.assert_array_equal(got.open, edges[np.lexsort((edges[:, 1], edges[:, 0]))])
        assert got.overused == int(np.count_nonzero(uses > 2))
        assert got.euler_number(len(faces)) == tm.euler_number
    labels = trimesh.graph.connected_component_labels(tm.edges, node_count=len(vertices))
    np.testing.assert_array_equal(piece[used], np.unique(labels[used], return_inverse=True)[1])
    assert pieces == len(np.unique(labels[used]))
    some = np.random.default_rng(2).integers(0, len(vertices), 50)
    assert vertex_pieces(m, at=some)[0] == pieces
    np.testing.assert_array_equal(vertex_pieces(m, used, at=some)[1], piece[some])
    assert (case == "pieces") == (pieces > 1)
    assert (case in ("slab", "doubled", "degenerate")) == (got.overused > 0 or len(got.open) > 0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", ["closed", "islands", "opened", "flipped"])
def test_device_mesh_check_and_measures_are_the_hosts(case, device):
    from scaffold.runtime.device import warp

    wp = warp()
    f = _hollow_balls() if case == "islands" else _closed_gyroid(48)
    mesh = marching_cubes(
        f, Grid(origin=(0.0, 0.0, 0.0), voxel=0.1, shape=f.shape), backend="fused"
    )
    faces = mesh.faces.copy()
    if case == "opened":
        faces = faces[:-5]
    if case == "flipped":
        faces[7] = faces[7, ::-1]
    host = Mesh(mesh.vertices, faces)
    on_device = Mesh(
        mesh.vertices,
        faces,
        on_device=(
            wp.array(mesh.vertices, dtype=wp.vec3, device=device),
            wp.array(faces, dtype=wp.int32, device=device),
        ),
    )
    ref, got = check_mesh(host), check_mesh(on_device)
    assert got == ref
    assert ref.watertight == (case in ("closed", "islands"))
    assert ref.bodies == (3 if case == "islands" else 1)
    # float64 per triangle and in the sums: only the order of the atomic sums differs
    assert on_device.area_mm2 == pytest.approx(host.area_mm2, rel=1e-10)
    assert on_device.volume_mm3 == pytest.approx(host.volume_mm3, rel=1e-10)
