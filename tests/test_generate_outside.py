"""``scaffold generate`` tried as an outside user would (issue 21): outputs written whole and as
one unit, bad input refused before any work, promises kept or refused, files that strict
readers accept and that are the same for the same design."""

import json
import os
import stat
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from scaffold.cli import main

SMALL = ["generate", "--box", "4", "4", "4", "--cell-size", "2", "--grid", "32", "-q"]


def _run(capsys, *args):
    rc = main([*SMALL, *args])
    return rc, capsys.readouterr().err.strip()


def _one_line_refusal(rc, err, message):
    assert rc == 2, err
    assert message in err, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# item 1 ---------------------------------------------------------------------------------------

ISSUE_DESIGN = [
    "generate", "--porosity", "linear:z:0.6:0.8", "--cylinder", "6", "3", "--cell-size", "2",
    "--blend", "schwarz-d:radial:2:1", "--fractal", "3:0.3", "--shell", "0.4", "--voxel", "0.1",
    "--mesher", "skimage", "-q",
]  # fmt: skip


def _null_paths(value, path=""):
    if value is None:
        return [path]
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in _null_paths(v, f"{path}.{k}")]
    return []


@pytest.mark.parametrize("keep", [False, True])
def test_tiled_is_untiled_for_a_graded_blended_fractal_shelled_design(tmp_path, keep):
    """The issue's design with and without --max-memory: the same triangles, porosity, islands
    and report, with no null fields."""
    from scipy.spatial import cKDTree

    extra = ["--keep-islands"] if keep else []
    runs = {}
    for name, tiling in (("whole", []), ("tiled", ["--max-memory", "0.001"])):
        out, rep = tmp_path / f"{name}.stl", tmp_path / f"{name}.json"
        assert main([*ISSUE_DESIGN, *extra, *tiling, "-o", str(out), "--report", str(rep)]) == 0
        runs[name] = (trimesh.load(out), json.loads(rep.read_text()))
    (whole, u), (tiled, t) = runs["whole"], runs["tiled"]
    assert t["tiled"]["bricks"] >= 5
    assert set(u) - {"timings_s"} <= set(t)
    assert _null_paths(t) == _null_paths(u) == []
    for key in ("triangles", "vertices", "euler_number", "genus", "bodies", "islands",
                "level_corrections", "porosity_reachable", "mesher", "watertight"):  # fmt: skip
        assert t[key] == u[key], key
    assert t["porosity_voxel"] == pytest.approx(u["porosity_voxel"], abs=1e-12)
    assert t["porosity_mesh"] == pytest.approx(u["porosity_mesh"], abs=1e-7)
    assert u["islands"]["count"] > 0  # the design has loose pieces, found alike
    assert len(tiled.faces) == len(whole.faces) == u["triangles"]
    a = np.sort(whole.triangles.reshape(len(whole.faces), 9), axis=0)
    b = np.sort(tiled.triangles.reshape(len(tiled.faces), 9), axis=0)
    assert np.abs(a - b).max() < 1e-5  # each coordinate column matches
    dist, _ = cKDTree(whole.vertices).query(tiled.vertices)
    assert dist.max() < 1e-5 and len(tiled.vertices) == len(whole.vertices) == u["vertices"]


# the level from one evaluation (issue 21, Why) -------------------------------------------------


def _secant_level(builder, device, tolerance=1e-8, steps=40):
    """The secant correction on the evaluated field, run to the float32 resolution of the
    level: (level, porosity) closest to the target."""
    best = None
    for _ in range(steps):
        achieved = builder.measure(builder.evaluate(device))
        if best is None or abs(achieved - builder.target_mean) < abs(best[1] - builder.target_mean):
            best = (builder.level, achieved)
        if abs(achieved - builder.target_mean) <= tolerance:
            break
        builder.step(achieved)
    return best


@pytest.mark.parametrize(
    ("kind", "domain", "porosity"),
    [("network", ("box", 6, 6, 6), 0.7), ("sheet", ("cylinder", 6, 5), 0.6),
     ("network", ("sphere", 6), 0.8)],
)  # fmt: skip
def test_quantile_level_is_the_secant_level(device, kind, domain, porosity):
    """The level solved from one evaluation of the field's terms gives the porosity the secant
    correction converges to, to 1e-6 of the grid, without evaluating the lattice again."""
    from scaffold.design.specs import Domain, Grid, Lattice
    from scaffold.generation.generate import UniformBuilder

    lattice = Lattice(surface="gyroid", kind=kind, porosity=porosity, cell_size=2.0)
    dom = getattr(Domain, domain[0])(*domain[1:])
    grid = Grid.covering(dom, nodes=64)
    secant_level, secant_porosity = _secant_level(UniformBuilder(lattice, dom, grid), device)

    q = UniformBuilder(lattice, dom, grid)
    start = q.level
    terms = q.terms(device)
    q.solve_level(lambda levels: q.level_counts(terms, levels))
    # the parabola through three counted levels, two or three times
    assert 1 <= q.level_passes <= 3 and q.level != start
    field = q.evaluate(device)
    # the terms' counts at a level are the evaluated field's, bit for bit, and so is the field
    # formed from them
    counts = q.level_counts(terms, [q.level - 0.01, q.level, q.level + 0.01])
    np.testing.assert_array_equal(counts[[0, 2]], q.counts(field))
    np.testing.assert_array_equal(q.field_from_terms(terms).numpy(), field.numpy())
    quantile_porosity = q.measure(field)
    assert abs(quantile_porosity - secant_porosity) <= 1e-6
    assert abs(quantile_porosity - porosity) <= 1e-6
    assert q.level == pytest.approx(secant_level, abs=1e-5)


def test_uniform_generate_corrects_from_one_evaluation():
    """Where the calibrated level misses (a dense small cube), a uniform design is brought on
    target from one evaluation of its terms: one correction, solved to 1e-6 of the target,
    the lattice evaluated once at the calibrated level and not again."""
    from scaffold.design.specs import Domain, Grid, Lattice
    from scaffold.generation.generate import UniformBuilder, generate

    lattice = Lattice(surface="gyroid", porosity=0.3, cell_size=2.5)
    domain = Domain.box(6, 6, 6)
    grid = Grid.covering(domain, nodes=64)
    evaluated = []
    real = UniformBuilder.evaluate
    UniformBuilder.evaluate = lambda self, *a, **k: evaluated.append(1) or real(self, *a, **k)
    try:
        report = generate(lattice, domain, grid, keep_islands=True).report
    finally:
        UniformBuilder.evaluate = real
    assert report["level_corrections"] == 1 and 1 <= report["level_passes"] <= 3
    assert abs(report["porosity_voxel"] - 0.3) <= 1e-6
    assert evaluated == [1]  # the field at the solved level came from the terms


# a mesh domain as cheap as an analytic one (issue 21, Why) -----------------------------------


def _winding(points, tri):
    """Generalised winding numbers of ``points`` (N, 3) for triangles (F, 3, 3) (van Oosterom
    and Strackee's solid angles): 1 inside a closed mesh, 0 outside."""
    total = np.zeros(len(points))
    for p0 in range(0, len(points), 2048):
        a, b, c = (tri[None, :, m] - points[p0 : p0 + 2048, None] for m in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
        den += np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb
        total[p0 : p0 + 2048] = 2 * np.arctan2(det, den).sum(1) / (4 * np.pi)
    return total


def _closest_distance(points, tri):
    """Unsigned distance of ``points`` to triangles (F, 3, 3), by brute force (Ericson's
    closest point on a triangle, vectorised over the triangles); yields one per point."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    for p in points[:, None, :]:
        ap, bp, cp = p - a, p - b, p - c
        d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
        d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
        d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        with np.errstate(divide="ignore", invalid="ignore"):
            denom = 1.0 / (va + vb + vc)
            q = a + ab * (vb * denom)[:, None] + ac * (vc * denom)[:, None]  # interior
            cands = [q, a, b, c]
            for e0, e1 in ((a, b), (b, c), (c, a)):  # edges
                e = e1 - e0
                t = np.clip(((p - e0) * e).sum(1) / (e * e).sum(1), 0, 1)
                cands.append(e0 + e * t[:, None])
        inside = (va >= 0) & (vb >= 0) & (vc >= 0)
        dist = [np.where(inside, np.linalg.norm(p - cands[0], axis=1), np.inf)]
        dist += [np.linalg.norm(p - x, axis=1) for x in cands[1:]]
        yield float(np.min(np.stack(dist)))


@pytest.mark.parametrize("shape", ["cylinder", "torus"])
def test_mesh_domain_distance_volume_is_exact(tmp_path, shape):
    """A mesh domain's distance volume (ray parity per row, exact distance in a band): every
    node on the side a winding number puts it, in-band distances equal to a brute-force
    closest point, and the band's value beyond (a torus's rows cross it four times; the
    cylinder's mid-plane is where a pseudo-normal sign could go wrong)."""
    from scaffold.design.specs import Grid, Lattice
    from scaffold.fields.solid import _domain_args, mesh_band
    from scaffold.io.mesh import load_domain
    from scaffold.runtime.device import warp

    path = tmp_path / "domain.stl"
    if shape == "cylinder":
        trimesh.creation.cylinder(radius=3, height=5, sections=48).export(path)
    else:
        trimesh.creation.torus(major_radius=2.6, minor_radius=1.2, major_sections=24,
                               minor_sections=12).export(path)  # fmt: skip
    domain = load_domain(path)
    lattice = Lattice(surface="gyroid", porosity=0.6, cell_size=1.5)
    grid = Grid.covering(domain, voxel=0.25)
    _, vid = _domain_args(domain, "cpu", grid, None, lattice)
    wp = warp()
    from kernels.domains import mesh_grid

    @wp.kernel
    def read(vol: wp.uint64, origin: wp.vec3, h: float, out: wp.array3d(dtype=float)):
        i, j, k = wp.tid()
        p = wp.vec3(origin[0] + float(k) * h, origin[1] + float(j) * h, origin[2] + float(i) * h)
        out[i, j, k] = mesh_grid(p, wp.vec3(0.0, 0.0, 0.0), vol)

    out = wp.zeros(grid.shape, dtype=float, device="cpu")
    wp.launch(read, dim=grid.shape, inputs=[vid, wp.vec3(*grid.origin), grid.voxel, out])
    d = out.numpy().astype(np.float64)
    z, y, x = np.indices(grid.shape)
    points = np.stack([x, y, z], -1).reshape(-1, 3) * grid.voxel + np.asarray(grid.origin)
    tri = domain.vertices[domain.faces].astype(np.float64)
    band = mesh_band(lattice, grid) * grid.voxel
    w = _winding(points, tri)
    clear = np.abs(d.ravel()) > 1e-3
    np.testing.assert_array_equal((d.ravel() < 0)[clear], (w > 0.5)[clear])
    far = np.abs(d.ravel()) >= band * (1 - 1e-6)
    np.testing.assert_allclose(np.abs(d.ravel()[far]), band, rtol=1e-6)
    rng = np.random.default_rng(0)
    near = rng.choice(np.flatnonzero(~far), 200, replace=False)
    exact = np.fromiter(_closest_distance(points[near], tri), float)
    np.testing.assert_allclose(np.abs(d.ravel()[near]), exact, atol=1e-5)


# item 2 ---------------------------------------------------------------------------------------


def test_report_naming_the_mesh_file_is_refused(tmp_path, capsys):
    out = tmp_path / "o.stl"
    rc, err = _run(capsys, "-o", str(out), "--report", str(out))
    _one_line_refusal(rc, err, "would both be written to")
    assert list(tmp_path.iterdir()) == []


def test_output_naming_an_input_is_refused(tmp_path, capsys):
    shape = tmp_path / "part.stl"
    trimesh.creation.box((4, 4, 4)).export(shape)
    before = shape.read_bytes()
    rc = main(["generate", "--domain", str(shape), "--cell-size", "2", "-o", str(shape), "-q"])
    _one_line_refusal(rc, capsys.readouterr().err.strip(), "is also an input")
    assert shape.read_bytes() == before


# item 3 ---------------------------------------------------------------------------------------


def _old_pair(tmp_path):
    out, rep = tmp_path / "o.stl", tmp_path / "o.json"
    out.write_bytes(b"old mesh")
    rep.write_text('{"old": true}\n')
    return out, rep


def test_interrupt_between_the_renames_leaves_the_old_pair(tmp_path, capsys, monkeypatch):
    """A Ctrl-C just after the mesh is renamed into place: the old mesh and report stay."""
    import scaffold.io.files as files

    out, rep = _old_pair(tmp_path)
    real = os.replace
    calls = []

    def replace(src, dst):  # os.replace is patched everywhere: act on the pair's renames only
        real(src, dst)
        if Path(dst) in (out, rep):
            calls.append(dst)
            if len(calls) == 1:
                raise KeyboardInterrupt

    monkeypatch.setattr(files.os, "replace", replace)
    rc = main([*SMALL, "-o", str(out), "--report", str(rep)])
    assert rc == 130
    assert out.read_bytes() == b"old mesh" and rep.read_text() == '{"old": true}\n'
    assert _leftovers(tmp_path) == []


def test_sigint_during_the_renames_is_held_until_both_are_in_place(tmp_path, capsys, monkeypatch):
    """A real SIGINT that arrives while the files are renamed comes after both renames."""
    import signal
    import threading

    import scaffold.io.files as files

    out, rep = _old_pair(tmp_path)
    real = os.replace

    def replace(src, dst):  # not for other renames (a calibration stored on the way)
        real(src, dst)
        if Path(dst) in (out, rep):
            signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)

    monkeypatch.setattr(files.os, "replace", replace)
    # Ctrl-C's usual handler, whatever this process inherited (a background job ignores SIGINT)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        rc = main([*SMALL, "-o", str(out), "--report", str(rep)])
    finally:
        signal.signal(signal.SIGINT, previous)
    assert rc == 130
    report = json.loads(rep.read_text())
    assert trimesh.load(out).faces.shape[0] == report["triangles"]  # a matching, new pair
    assert _leftovers(tmp_path) == []


# item 4 ---------------------------------------------------------------------------------------

_SIGTERM_SCRIPT = """
import os, signal, sys
import scaffold.io.mesh as m
from scaffold.cli import main

real = m.stl_records
calls = []

def records(mesh, **kw):
    calls.append(1)
    if len(calls) == 2:
        os.kill(os.getpid(), signal.SIGTERM)
    return real(mesh, **kw)

m.stl_records = records
if "--tiled" not in sys.argv:
    real_write = m.EXPORTERS[".stl"]

    def write(mesh, fh):
        fh.write(b"x" * 1000)
        os.kill(os.getpid(), signal.SIGTERM)
        real_write(mesh, fh)

    m.EXPORTERS[".stl"] = write
sys.exit(main([a for a in sys.argv[1:] if a != "--tiled"]))
"""


@pytest.mark.parametrize("tiled", [False, True], ids=["untiled", "tiled"])
def test_sigterm_while_writing_leaves_no_part_file(tmp_path, tiled):
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(_SIGTERM_SCRIPT))
    work = tmp_path / "work"
    work.mkdir()
    extra = ["--tiled", "--max-memory", "0.0003"] if tiled else []
    proc = subprocess.run(
        [sys.executable, str(script), *SMALL, "-o", str(work / "o.stl"), *extra],
        capture_output=True,
        text=True,
        cwd=os.getcwd(),
        env={**os.environ, "PYTHONPATH": os.getcwd()},
        timeout=300,
    )
    assert proc.returncode == 130, proc.stderr
    assert "interrupted" in proc.stderr and "Traceback" not in proc.stderr
    assert list(work.iterdir()) == []


# item 5 ---------------------------------------------------------------------------------------


def test_read_only_output_is_refused_and_left_alone(tmp_path, capsys):
    out = tmp_path / "o.stl"
    out.write_bytes(b"keep me")
    out.chmod(0o444)
    rc, err = _run(capsys, "-o", str(out))
    _one_line_refusal(rc, err, "read-only")
    assert out.read_bytes() == b"keep me"
    assert stat.S_IMODE(out.stat().st_mode) == 0o444
    assert _leftovers(tmp_path) == []


def test_replaced_output_keeps_its_mode(tmp_path, capsys):
    out = tmp_path / "o.stl"
    out.write_bytes(b"old")
    out.chmod(0o600)
    rc, err = _run(capsys, "-o", str(out))
    assert rc == 0, err
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    assert trimesh.load(out).is_watertight


# item 6 ---------------------------------------------------------------------------------------


def test_rod_at_the_end_of_its_range_meets_the_promise_or_is_refused(tmp_path, capsys):
    out, rep = tmp_path / "rod.stl", tmp_path / "rod.json"
    rc = main(
        [
            "generate",
            "--surface",
            "rod",
            "--porosity",
            "0.5",
            "--box",
            "8",
            "8",
            "8",
            "--grid",
            "48",
            "-o",
            str(out),
            "--report",
            str(rep),
            "-q",
        ]
    )
    err = capsys.readouterr().err.strip()
    if rc == 0:
        assert abs(json.loads(rep.read_text())["porosity_voxel"] - 0.5) <= 0.002
    else:
        _one_line_refusal(rc, err, "reached voxel porosity")
        assert list(tmp_path.iterdir()) == []


def test_library_refuses_a_missed_porosity():
    from scaffold.design.specs import Domain, Grid, Lattice
    from scaffold.generation.generate import generate

    domain = Domain.box(8.0, 8.0, 8.0)
    lattice = Lattice(surface="rod", porosity=0.5, cell_size=2.5)
    with pytest.raises(ValueError, match=r"reached voxel porosity 0\.\d+ for a target of 0\.500"):
        generate(lattice, domain, Grid.covering(domain, nodes=48))


# item 7 ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("voxel", [["--voxel", "0.1"], []], ids=["voxel", "default"])
def test_cell_larger_than_the_part_is_refused(tmp_path, capsys, voxel):
    out = tmp_path / "o.stl"
    rc = main(
        ["generate", "--box", "4", "4", "4", "--cell-size", "20", *voxel, "-o", str(out), "-q"]
    )
    err = capsys.readouterr().err.strip()
    _one_line_refusal(rc, err, "larger than the part")
    assert "--cell-size 4 or smaller" in err and "finer --voxel" not in err
    assert list(tmp_path.iterdir()) == []


# item 8 ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("sizes", [["0"], ["-1"], ["2", "0", "2"]])
def test_region_size_must_be_positive(tmp_path, capsys, sizes):
    rc, err = _run(capsys, "-o", str(tmp_path / "o.stl"), "--region-size", *sizes)
    _one_line_refusal(rc, err, "each size must be a positive number")
    assert list(tmp_path.iterdir()) == []


def test_output_naming_a_folder_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    import scaffold.generation.generate

    folder = tmp_path / "DIR.stl"
    folder.mkdir()

    def never(*a, **k):
        raise AssertionError("generated before refusing the output")

    monkeypatch.setattr(scaffold.generation.generate, "generate", never)
    rc, err = _run(capsys, "-o", str(folder))
    _one_line_refusal(rc, err, "it is a folder")
    assert "errno" not in err.lower() and ".part" not in err
    assert list(folder.iterdir()) == [] and _leftovers(tmp_path) == []


def test_text_file_as_domain_is_called_what_it_is(tmp_path, capsys):
    text = tmp_path / "notes.stl"
    text.write_text("these are my notes\nnot a mesh\n")
    rc = main(["generate", "--domain", str(text), "-o", str(tmp_path / "o.stl"), "-q"])
    err = capsys.readouterr().err.strip()
    _one_line_refusal(rc, err, "is not an STL file")
    assert "empty" not in err


def test_domain_file_without_triangles_says_so(tmp_path, capsys):
    empty = tmp_path / "e.stl"
    empty.write_text("solid nothing\nendsolid nothing\n")
    rc = main(["generate", "--domain", str(empty), "-o", str(tmp_path / "o.stl"), "-q"])
    _one_line_refusal(rc, capsys.readouterr().err.strip(), "holds no triangles")


# item 9 ---------------------------------------------------------------------------------------


def test_3mf_is_the_same_file_for_the_same_design(tmp_path, capsys):
    a, b = tmp_path / "a.3mf", tmp_path / "b.3mf"
    assert _run(capsys, "-o", str(a))[0] == 0
    assert _run(capsys, "-o", str(b))[0] == 0
    assert a.read_bytes() == b.read_bytes()
    with zipfile.ZipFile(a) as z:
        assert {i.date_time for i in z.infolist()} == {(1980, 1, 1, 0, 0, 0)}
        model = z.read("3D/3dmodel.model").decode()
    # one namespace declaration of each, at the model root; p:UUIDs are present and distinct
    assert model.count('xmlns="') == 1 and model.count("xmlns:p=") == 1
    assert model.index("xmlns:p=") < model.index("<resources>")
    uuids = [part.split('"')[1] for part in model.split('p:UUID="')[1:]]
    assert len(uuids) == 3 and len(set(uuids)) == 3


def test_3mf_uuids_follow_the_content(tmp_path):
    from scaffold.geometry.mesh import Mesh
    from scaffold.io.mesh import export_mesh

    box = trimesh.creation.box((1, 2, 3))
    export_mesh(Mesh(box.vertices.astype(np.float32), box.faces), tmp_path / "a.3mf")
    export_mesh(Mesh(box.vertices.astype(np.float32) * 2, box.faces), tmp_path / "b.3mf")
    ua, ub = (
        zipfile.ZipFile(tmp_path / n).read("3D/3dmodel.model").split(b'p:UUID="')[1][:36]
        for n in ("a.3mf", "b.3mf")
    )
    assert ua != ub


def test_3mf_passes_lib3mf_strict_reader(tmp_path, capsys):
    lib3mf = pytest.importorskip("lib3mf")
    out, rep = tmp_path / "s.3mf", tmp_path / "s.json"
    assert _run(capsys, "-o", str(out), "--report", str(rep))[0] == 0
    wrapper = lib3mf.get_wrapper()
    model = wrapper.CreateModel()
    reader = model.QueryReader("3mf")
    reader.SetStrictModeActive(True)
    reader.ReadFromFile(str(out))
    assert reader.GetWarningCount() == 0
    objects = model.GetMeshObjects()
    assert objects.MoveNext()
    mesh = objects.GetCurrentMeshObject()
    report = json.loads(rep.read_text())
    assert mesh.GetTriangleCount() == report["triangles"]
    assert mesh.GetVertexCount() == report["vertices"]
    assert model.GetUnit() == lib3mf.ModelUnit.MilliMeter
    loaded = trimesh.load(out, force="mesh")
    assert loaded.is_watertight
    assert loaded.volume == pytest.approx(report["solid_volume_mm3"], rel=1e-5)


# porosity maps as images ----------------------------------------------------------------------


def test_map_of_n_voxels_covers_n_voxels(tmp_path, capsys):
    """An 8x8x8 map of 1 mm voxels fills an 8 mm box; each value is its voxel's."""
    values = np.full((8, 8, 8), 0.6, np.float32)
    values[:, :, 4:] = 0.8  # x >= 4 mm
    path = tmp_path / "map.npy"
    np.save(path, values)
    rep = tmp_path / "r.json"
    rc, err = _run(
        capsys,
        "--porosity",
        str(path),
        "--map-voxel",
        "1.0",
        "--box",
        "8",
        "8",
        "8",
        "--grid",
        "48",
        "--region-size",
        "4",
        "-o",
        str(tmp_path / "m.stl"),
        "--report",
        str(rep),
    )
    assert rc == 0, err
    rows = json.loads(rep.read_text())["porosity_regions"]
    low = [r["target"] for r in rows if r["bounds_mm"][1][0] <= 4.0 + 1e-9]
    high = [r["target"] for r in rows if r["bounds_mm"][0][0] >= 4.0 - 1e-9]
    assert len(low) == len(high) == 4
    # region x 0..4: voxels 0-3 (0.6 up to the centre of voxel 3, 3.5 mm), then half of the
    # ramp between the centres 3.5 and 4.5 mm (mean 0.65 over 3.5..4 mm)
    np.testing.assert_allclose(low, (0.6 * 3.5 + 0.65 * 0.5) / 4, atol=2e-4)
    np.testing.assert_allclose(high, (0.8 * 3.5 + 0.75 * 0.5) / 4, atol=2e-4)


def test_sampled_field_from_voxels_puts_values_at_voxel_centres():
    from scaffold.design.grading import SampledField

    values = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    f = SampledField.from_voxels(values, voxel=(1.0, 2.0, 0.5), corner=(10.0, 0.0, 1.0))
    z, y, x = np.meshgrid(range(2), range(3), range(4), indexing="ij")
    centres = np.stack([10.0 + (x + 0.5), (y + 0.5) * 2.0, 1.0 + (z + 0.5) * 0.5], -1)
    np.testing.assert_allclose(f.sample(centres.reshape(-1, 3)), values.ravel())
    # the outer corners hold the corner voxels' values
    np.testing.assert_allclose(f.sample([[10.0, 0.0, 1.0], [14.0, 6.0, 2.0]]), [0.0, 23.0])


def test_map_short_of_the_box_is_still_refused(tmp_path, capsys):
    path = tmp_path / "map.npy"
    np.save(path, np.full((7, 7, 7), 0.7, np.float32))
    box = ["--box", "8", "8", "8", "--grid", "48"]
    rc, err = _run(
        capsys, "--porosity", str(path), "--map-voxel", "1", *box, "-o", str(tmp_path / "m.stl")
    )
    _one_line_refusal(rc, err, "covers x 0..7 mm (its voxels) but the domain spans 0..8 mm")


# --threads ------------------------------------------------------------------------------------


def test_threads_option_sets_every_pool_and_is_reported(tmp_path, capsys):
    cores = len(os.sched_getaffinity(0))
    reports = {}
    for n in sorted({1, cores}):
        rep = tmp_path / f"r{n}.json"
        out = tmp_path / f"o{n}.stl"
        rc, err = _run(capsys, "-o", str(out), "--report", str(rep), "--threads", str(n))
        assert rc == 0, err
        reports[n] = json.loads(rep.read_text())
        threads = reports[n]["threads"]
        assert threads["cores"] == threads["warp_cpu_slabs"] == n
        assert threads["blas"] in (n, None) and threads["vtk"] in (n, None)
    # the slab split is bitwise: the same mesh whatever the thread count
    meshes = [(tmp_path / f"o{n}.stl").read_bytes() for n in reports]
    assert all(m == meshes[0] for m in meshes)
    default = tmp_path / "d.json"
    assert _run(capsys, "-o", str(tmp_path / "d.stl"), "--report", str(default))[0] == 0
    assert json.loads(default.read_text())["threads"]["cores"] == cores


def test_thread_limit_holds_warp_vtk_and_blas_then_restores():
    from threadpoolctl import threadpool_info

    from scaffold.fields.solid import cpu_threads
    from scaffold.runtime.device import thread_counts, thread_limit, usable_cores

    before = usable_cores()
    with thread_limit(1) as counts:
        assert counts == thread_counts()
        assert cpu_threads() == 1
        assert all(p["num_threads"] == 1 for p in threadpool_info() if p["user_api"] == "blas")
        vtk = pytest.importorskip("vtkmodules.vtkCommonCore")
        assert vtk.vtkSMPTools.GetEstimatedNumberOfThreads() == 1
    assert usable_cores() == before == cpu_threads()


@pytest.mark.parametrize("n", ["0", "-2", "100000"])
def test_threads_out_of_range_is_refused(tmp_path, capsys, n):
    rc, err = _run(capsys, "-o", str(tmp_path / "o.stl"), "--threads", n)
    _one_line_refusal(rc, err, "threads must be a whole number from 1 to")
    assert list(tmp_path.iterdir()) == []
