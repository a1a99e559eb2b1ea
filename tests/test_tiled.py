"""Tiled (out-of-core) generation: same triangles as untiled, closed seams, bounded memory, Dask."""

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from scaffold.design.grading import Blend, Fractal
from scaffold.design.specs import Domain, Grid, Lattice
from scaffold.generation.generate import BYTES_PER_NODE, generate
from scaffold.generation.tiled import MeshStitch, brick_seams, iter_tiled, plan_bricks, tiled_report


def canonical(mesh):
    """Triangles as rows of 9 floats, each rotated to start at its smallest corner, sorted."""
    t = mesh.vertices[mesh.faces]  # (F, 3, 3)
    keys = t[:, :, 0] * 1e6 + t[:, :, 1] * 1e3 + t[:, :, 2]
    first = np.argmin(keys, axis=1)
    order = (first[:, None] + np.arange(3)[None, :]) % 3
    rot = np.take_along_axis(t, order[:, :, None], axis=1).reshape(-1, 9)
    return rot[np.lexsort(rot.T[::-1])]


def run_tiled(lattice, domain, grid, **kw):
    bricks, summary = [], None
    for item in iter_tiled(lattice, domain, grid, **kw):
        if isinstance(item, dict):
            summary = item
        else:
            bricks.append(item)
    return bricks, summary


def merged(bricks):
    from scaffold.geometry.mesh import Mesh

    verts, faces, base = [], [], 0
    for b in bricks:
        verts.append(b.mesh.vertices)
        faces.append(b.mesh.faces + base)
        base += len(b.mesh.vertices)
    return Mesh(np.concatenate(verts), np.concatenate(faces))


def test_plan_bricks_share_planes_and_cover_grid():
    grid = Grid.covering(Domain.box(4, 4, 8), voxel=0.1)
    bricks = plan_bricks(grid, max_memory=grid.shape[1] * grid.shape[2] * 40 * 10)
    assert bricks[0].z0 == 0 and bricks[-1].z1 == grid.shape[0] - 1
    assert all(a.z1 == b.z0 for a, b in zip(bricks, bricks[1:], strict=False))
    with pytest.raises(ValueError, match="too small"):
        plan_bricks(grid, max_memory=1000)


DESIGNS = {
    "uniform": (Lattice(surface="gyroid", porosity=0.7, cell_size=2.0), Domain.box(5, 5, 5)),
    "graded": (
        Lattice(surface="schwarz-d", porosity="linear:z:0.5:0.8", cell_size=2.0),
        Domain.cylinder(5, 5),
    ),
    "islands": (Lattice(surface="gyroid", porosity=0.8, cell_size=2.5), Domain.sphere(7.3)),
    "blended": (
        Lattice(
            surface="gyroid", porosity=0.65, cell_size=2.0, blend=Blend.parse("schwarz-d:x:2.5:1")
        ),
        Domain.box(5, 4, 4),
    ),
    "fractal": (
        Lattice(
            surface="gyroid", porosity=0.7, cell_size=2.0, fractal=Fractal(ratio=3, amplitude=0.3)
        ),
        Domain.box(4, 4, 5),
    ),
    "shelled": (
        Lattice(surface="gyroid", porosity=0.7, cell_size=2.0),
        Domain.cylinder(5, 4, shell=0.4),
    ),
    # the design of issue 21's report: graded, blended, hierarchical and shelled at once
    "all": (
        Lattice(
            surface="gyroid",
            porosity="linear:z:0.6:0.8",
            cell_size=2.0,
            blend=Blend.parse("schwarz-d:radial:2:1"),
            fractal=Fractal(ratio=3, amplitude=0.3),
        ),
        Domain.cylinder(6, 3, shell=0.4),
    ),
}


def tiled_and_untiled(name, mesher, rows=7):
    lattice, domain = DESIGNS[name]
    grid = Grid.covering(domain, voxel=0.1)
    whole = generate(lattice, domain, grid, mesher=mesher)
    stitch = MeshStitch(grid, domain.origin)
    bricks, summary = run_tiled(
        lattice, domain, grid, max_memory=grid.shape[1] * grid.shape[2] * 40 * rows, mesher=mesher
    )
    for b in bricks:
        stitch.add(b)
    report = tiled_report(summary, stitch, lattice, domain, grid, mesher=mesher)
    return whole, bricks, report


@pytest.mark.parametrize("name", list(DESIGNS))
def test_tiled_equals_untiled(name):
    """Same level, same cleanup, same triangles (up to float32 rounding) and the same report."""
    whole, bricks, report = tiled_and_untiled(name, "skimage")
    assert len(bricks) >= 5
    assert report["triangles"] == whole.report["triangles"] == len(merged(bricks).faces)
    from scipy.spatial import cKDTree

    ours, theirs = canonical(merged(bricks)), canonical(whole.mesh)
    assert ours.shape == theirs.shape
    dist, _ = cKDTree(theirs).query(ours)
    assert dist.max() < 1e-5
    _same_report(report, whole.report)


@pytest.mark.parametrize("name", ["islands", "all"])
def test_tiled_equals_untiled_vtk(name):
    from scaffold.meshing.marching_cubes import vtk_available

    if not vtk_available():
        pytest.skip("VTK (the 'fast' extra) is not installed")
    whole, bricks, report = tiled_and_untiled(name, "vtk")
    ours, theirs = canonical(merged(bricks)), canonical(whole.mesh)
    assert ours.shape == theirs.shape
    from scipy.spatial import cKDTree

    assert cKDTree(theirs).query(ours)[0].max() < 1e-5
    _same_report(report, whole.report)


def _same_report(tiled, whole):
    """Every key of the untiled report, filled wherever the untiled one is, with its value."""
    for key, value in whole.items():
        assert key in tiled, key
        if value is not None:
            assert tiled[key] is not None, key
    exact = ("triangles", "vertices", "euler_number", "genus", "bodies", "watertight",
             "level_corrections", "porosity_reachable", "mesher", "device")  # fmt: skip
    for key in exact:
        assert tiled[key] == whole[key], key
    # float64 sums in another order: equal to rounding
    for key in ("porosity_target", "porosity_voxel", "porosity_region_max_error"):
        assert tiled[key] == pytest.approx(whole[key], abs=1e-12), key
    for key in ("porosity_mesh", "surface_area_mm2", "solid_volume_mm3"):
        assert tiled[key] == pytest.approx(whole[key], rel=1e-6), key
    if "level" in whole:
        assert tiled["level"] == pytest.approx(whole["level"], abs=1e-12)
    else:
        assert tiled["grading"]["offset_max"] == pytest.approx(
            whole["grading"]["offset_max"], abs=1e-9
        )
    for key in ("count", "removed", "cavities"):
        assert tiled["islands"][key] == whole["islands"][key], key
    for key in ("volume_mm3", "cavity_volume_mm3"):
        assert tiled["islands"][key] == pytest.approx(whole["islands"][key], abs=1e-12), key
    pairs = zip(tiled["porosity_regions"], whole["porosity_regions"], strict=True)
    for a, b in pairs:
        assert a["bounds_mm"] == b["bounds_mm"]
        assert a["target"] == pytest.approx(b["target"], abs=1e-12)
        assert a["achieved"] == pytest.approx(b["achieved"], abs=1e-12)


def _phantom():
    """A solid field with every case the cleanup meets, on a 40 x 24 x 32 grid: a main body,
    loose pieces (one inside a closed pore, one that is a shell round a bubble, one in a
    single row), closed pores, and pieces that cross rows shared by bricks."""
    nz, ny, nx = 40, 24, 32
    z, y, x = np.mgrid[0:nz, 0:ny, 0:nx].astype(np.float32)
    f = np.ones((nz, ny, nx), np.float32)
    body = (x > 2) & (x < 21) & (y > 2) & (y < 21) & (z > 2) & (z < 37)
    f[body] = -1.0
    f[(x > 5) & (x < 9) & (y > 5) & (y < 9) & (z > 8) & (z < 20)] = 0.5  # closed pore
    f[(x == 7) & (y == 7) & (z > 11) & (z < 15)] = -0.3  # loose piece inside it
    f[(x > 12) & (x < 18) & (y > 12) & (y < 18) & (z > 20) & (z < 28)] = 0.7  # another pore
    f[1, 1, 1:20] = -0.2  # a loose rod in one row, outside the body
    r = np.sqrt((x - 11.5) ** 2 + (y - 11.5) ** 2 + (z - 5.5) ** 2)
    shell = (r > 3.0) & (r < 4.2)
    f[shell] = 0.6  # a void shell inside the body (a closed pore) ...
    f[r <= 1.5] = -0.4  # ... round a solid ball: a loose piece
    ball = np.sqrt((x - 11.5) ** 2 + (y - 11.5) ** 2 + (z - 31.5) ** 2)
    f[(ball > 2.0) & (ball < 3.2)] = 0.8  # a void bubble ...
    f[(ball > 3.2) & (ball < 4.0)] = -0.5  # ... round solid shell, itself in a void pocket
    f[(ball >= 4.0) & (ball < 4.6)] = 0.9
    f[(x > 14) & (x < 16) & (y == 3) & (z > 4) & (z < 30)] = 0.4  # a groove open to outside
    out = np.sqrt((x - 26.5) ** 2 + (y - 11.5) ** 2 + (z - 14.5) ** 2)
    f[(out > 1.5) & (out < 3.0)] = -0.6  # a loose shell outside the body: once it is made
    # void, the bubble it holds is open to the outside and is not filled
    return f + np.float32(0.01) * np.sin(x + 2 * y + 3 * z)


@pytest.mark.parametrize("rows", [3, 4, 7, 40])
@pytest.mark.parametrize("keep", [False, True])
def test_brick_cleanup_equals_remove_islands(rows, keep):
    """Bricks labelled apart and joined give remove_islands' pieces, counts and field."""
    from scipy import ndimage

    from scaffold.fields.islands import remove_islands
    from scaffold.generation.tiled import LabelJoin, _pieces, apply_flips, summarize_labels

    f = _phantom()
    grid = Grid(origin=(0.0, 0.0, 0.0), voxel=0.1, shape=f.shape)
    whole = f.copy()
    islands = remove_islands(whole, grid, keep=keep)
    assert islands.count >= 4 and islands.cavities >= 2
    before = ndimage.label(f > 0)[1] - 1  # closed pores before the loose pieces are made void
    assert before > islands.cavities or keep  # so the order of the two steps is tested
    bricks = plan_bricks(grid, max_memory=f.shape[1] * f.shape[2] * 40 * rows)
    join, pieces = LabelJoin(), []
    for b in bricks:
        extent = f[b.e0 : b.z1 + 1].copy()
        labelled = _pieces(extent)
        join.add(summarize_labels(*labelled, extent.shape, b, None))
        pieces.append((b, extent, labelled))
    cleanup = join.cleanup(keep=keep)
    assert (cleanup.count, cleanup.cavities) == (islands.count, islands.cavities)
    assert cleanup.loose_nodes * 0.1**3 == pytest.approx(islands.volume_mm3)
    assert cleanup.cavity_nodes * 0.1**3 == pytest.approx(islands.cavity_volume_mm3)
    for b, extent, (solid, void) in pieces:
        apply_flips(extent, solid, void, cleanup.flips[b.index])
        np.testing.assert_array_equal(extent, whole[b.e0 : b.z1 + 1])  # halo rows too
    assert ndimage.label(whole <= 0)[1] == (1 if not keep else 1 + islands.count)


def test_seams_close_and_file_is_watertight(tmp_path, monkeypatch):
    import scaffold.geometry.mesh as meshes
    from scaffold.io.mesh import stl_stream

    lattice = Lattice(surface="schwarz-p", kind="sheet", porosity=0.7, cell_size=2.0)
    domain = Domain.box(4, 4, 6)
    grid = Grid.covering(domain, voxel=0.08)
    bricks, _ = run_tiled(lattice, domain, grid, max_memory=grid.shape[1] * grid.shape[2] * 40 * 9)
    path = tmp_path / "t.stl"
    with stl_stream(path) as add:
        for b in bricks:
            add(b.mesh)
    z = lambda row: np.float32(row * grid.voxel + grid.origin[2])  # noqa: E731
    seams = [brick_seams(b.mesh, z(b.brick.z0), z(b.brick.z1)) for b in bricks]
    for upper, lower in zip(seams, seams[1:], strict=False):
        assert len(upper.top) > 0
        np.testing.assert_array_equal(upper.top, lower.bottom)
    assert all(s.stray == 0 and s.overused == 0 for s in seams)
    mesh = trimesh.load(path)
    assert mesh.is_watertight and mesh.body_count == 1
    assert mesh.euler_number == sum(s.euler for s in seams)
    # the same seams from a sort of every brick's edge keys (the reference)
    monkeypatch.setattr(meshes, "edge_uses", meshes._edge_uses_sorted)
    for b, got in zip(bricks, seams, strict=True):
        ref = brick_seams(b.mesh, z(b.brick.z0), z(b.brick.z1))
        np.testing.assert_array_equal(got.bottom, ref.bottom)
        np.testing.assert_array_equal(got.top, ref.top)
        assert (got.stray, got.overused, got.euler) == (ref.stray, ref.overused, ref.euler)


def test_memory_bounded_by_the_brick(tmp_path):
    """A grid that needs ~0.65 GB untiled runs in a fraction of that with --max-memory 0.08 GB
    (the interpreter with Warp, SciPy and VTK loaded is about 0.25 GB before any work)."""
    out, rep = tmp_path / "big.stl", tmp_path / "big.json"
    script = (
        "import sys\n"
        "from scaffold.cli import main\n"
        f"rc = main(['generate', '--box', '10', '10', '10', '--cell-size', '5', '--grid', '300',"
        f" '--max-memory', '0.08', '-o', r'{out}', '--report', r'{rep}', '-q'])\n"
        # VmHWM is this process's own peak (ru_maxrss would include the forking parent's)
        "print(next(int(l.split()[1]) * 1024 for l in open('/proc/self/status')"
        " if l.startswith('VmHWM')))\n"
        "sys.exit(rc)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr
    peak = int(proc.stdout.split()[-1])
    report = json.loads(rep.read_text())
    nodes = np.prod(report["grid_nodes_zyx"])
    untiled = nodes * BYTES_PER_NODE
    assert untiled > 0.6e9  # this grid would need over 0.6 GB in one piece
    assert peak < 0.45e9, f"peak RSS {peak / 1e9:.2f} GB"
    assert report["tiled"]["bricks"] > 5 and report["watertight"]
    assert trimesh.load(out).is_watertight


def test_dask_local_cluster_writes_the_same_file(tmp_path):
    pytest.importorskip("distributed")
    from scaffold.cli import main

    args = [
        "generate",
        "--box",
        "4",
        "4",
        "5",
        "--cell-size",
        "2",
        "--voxel",
        "0.1",
        "--max-memory",
        "0.01",
        "--mesher",
        "skimage",
        "-q",
    ]
    assert main([*args, "-o", str(tmp_path / "local.stl")]) == 0
    assert main([*args, "--scheduler", "local:2", "-o", str(tmp_path / "dask.stl")]) == 0
    assert (tmp_path / "local.stl").read_bytes() == (tmp_path / "dask.stl").read_bytes()


def test_several_devices_write_the_same_file(tmp_path):
    """Bricks spread over several workers (here two CPU workers) give the one-worker file."""
    from scaffold.io.mesh import stl_stream

    lattice = Lattice(surface="gyroid", porosity=0.7, cell_size=2.0)
    domain = Domain.box(4, 4, 6)
    grid = Grid.covering(domain, voxel=0.1)
    budget = grid.shape[1] * grid.shape[2] * 40 * 12
    paths = []
    for devices in (["cpu"], ["cpu", "cpu"]):
        bricks, summary = run_tiled(lattice, domain, grid, devices=devices, max_memory=budget)
        path = tmp_path / f"{len(devices)}.stl"
        with stl_stream(path) as add:
            for b in bricks:
                add(b.mesh)
        paths.append(path)
        assert summary["devices"] == devices
    assert paths[0].read_bytes() == paths[1].read_bytes()


def test_label_graph_components_are_scipys():
    """Union-find components of the bricks' label graph: SciPy's count and numbering."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from scaffold.generation.tiled import _components

    rng = np.random.default_rng(5)
    for n, k in [(1, 0), (7, 3), (200, 120), (5000, 4000)]:
        edges = [rng.integers(0, n, (k // 2, 2)), rng.integers(0, n, (k - k // 2, 2))]
        e = np.concatenate(edges)
        graph = coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])), shape=(n, n))
        count, labels = connected_components(graph, directed=False)
        got = _components(n, edges)
        assert got[0] == count
        np.testing.assert_array_equal(got[1], labels)
    assert _components(0, [])[0] == 0


def _summary_by_nodes(f, brick):
    """BrickLabels' fields node by node from SciPy's label volumes (np.unique of node pairs)."""
    from scipy import ndimage

    solid, ns = ndimage.label(f <= 0)
    void, nv = ndimage.label(f > 0)

    def border(labels, n):
        faces = [labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]]
        faces += [labels[0]] if brick.z0 == 0 else []
        faces += [labels[-1]] if brick.last else []
        flags = np.zeros(n + 1, bool)
        flags[np.concatenate([x.ravel() for x in faces])] = True
        return flags[1:]

    void_outside = border(void, nv)
    outside = np.concatenate([[False], void_outside])[void]
    inner = (void > 0) & ~outside
    near, pairs = np.zeros(ns + 1, bool), [np.zeros((0, 2), np.int64)]
    for axis in range(3):
        lo, hi = [slice(None)] * 3, [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        for a, b in ((tuple(lo), tuple(hi)), (tuple(hi), tuple(lo))):
            s = solid[a]
            near[s[outside[b]]] = True
            m = inner[b] & (s > 0)
            pairs.append(np.stack([s[m], void[b][m]], 1).astype(np.int64))
    own = slice(brick.halo, brick.halo + brick.owned)
    return {
        "solid_sizes": np.bincount(solid[own].ravel(), minlength=ns + 1)[1:],
        "void_sizes": np.bincount(void[own].ravel(), minlength=nv + 1)[1:],
        "solid_bottom": solid[: brick.halo + 1],
        "solid_top": solid[-2:],
        "void_bottom": void[: brick.halo + 1],
        "void_top": void[-2:],
        "void_outside": void_outside,
        "solid_outside": border(solid, ns) | near[1:],
        "pairs": np.unique(np.concatenate(pairs), axis=0),
    }


@pytest.mark.parametrize("case", ["noise", "smooth", "solid", "void", "phantom"])
def test_brick_summary_from_runs_is_the_node_by_node_one(case):
    """A brick's summary found from runs (labels, sizes, shared planes, border and contact
    flags, solid/pore pairs) equals the one computed node by node from SciPy's labels."""
    from scaffold.generation.tiled import Brick, _pieces, summarize_labels

    rng = np.random.default_rng(11)
    f = {
        "noise": lambda: rng.standard_normal((9, 11, 13)),
        "smooth": lambda: np.sin(np.mgrid[0:12, 0:10, 0:14].sum(0) * 0.7) + 0.3,
        "solid": lambda: -np.ones((5, 4, 6)),
        "void": lambda: np.ones((5, 4, 6)),
        "phantom": lambda: _phantom()[10:22],
    }[case]().astype(np.float32)
    for brick in (
        Brick(0, 0, len(f) - 1, last=True),
        Brick(0, 0, len(f) - 1),
        Brick(3, 5, 5 + len(f) - 2),
        Brick(3, 5, 5 + len(f) - 2, last=True),
    ):
        got = summarize_labels(*_pieces(f), f.shape, brick, None)
        for name, ref in _summary_by_nodes(f, brick).items():
            np.testing.assert_array_equal(getattr(got, name), ref, err_msg=name)


def test_field_buffers_give_back_what_fits():
    """A handed-back array is given out again for its shape and device only, a few at most."""
    from scaffold.generation.tiled import FieldBuffers

    buffers = FieldBuffers(most=2)
    a = buffers.take((3, 4, 5), "cpu")
    assert a.shape == (3, 4, 5) and a.numpy().dtype == np.float32
    buffers.give(a)
    assert buffers.take((3, 4, 6), "cpu") is not a
    assert buffers.take((3, 4, 5), "cpu") is a
    arrays = [buffers.take((2, 2, 2), "cpu") for _ in range(3)]
    for x in arrays:
        buffers.give(x)
    again = [buffers.take((2, 2, 2), "cpu") for _ in range(3)]
    assert again[0] is arrays[1] and again[1] is arrays[2] and again[2] is not arrays[0]
