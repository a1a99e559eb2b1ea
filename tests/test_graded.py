"""Graded, hybrid and shaped scaffolds: targets honoured per region, closed, inside the domain."""

import numpy as np
import pytest
import trimesh

from scaffold.design.grading import Blend, Fractal, SampledField, parse_grading
from scaffold.design.specs import Domain, Grid, Lattice
from scaffold.generation.generate import generate
from scaffold.io.mesh import export_mesh, load_domain


def _slabs(report, axis=2):
    rows = sorted(report["porosity_regions"], key=lambda r: r["bounds_mm"][0][axis])
    return [(r["target"], r["achieved"]) for r in rows]


def test_parse_grading_forms():
    size = (10.0, 8.0, 6.0)
    lin = parse_grading("linear:z:0.5:0.8", size)
    np.testing.assert_allclose(
        lin.sample([[0, 0, 0], [3, 2, 3], [1, 1, 6]]), [0.5, 0.65, 0.8], atol=1e-6
    )
    rad = parse_grading("radial:0.6:0.8", size)
    np.testing.assert_allclose(
        rad.sample([[5, 4, 1], [5, 0, 1], [5, 2, 1]]), [0.6, 0.8, 0.7], atol=2e-3
    )
    assert parse_grading(0.7, size).is_constant
    with pytest.raises(ValueError, match="linear:AXIS:V0:V1"):
        parse_grading("linear:w:0.5:0.8", size)
    with pytest.raises(ValueError, match="is not one of"):
        parse_grading("wavy", size)


def test_linear_gradient_slab_by_slab():
    lattice = Lattice(surface="gyroid", porosity="linear:z:0.5:0.8", cell_size=2.0)
    domain = Domain.box(6.0, 6.0, 12.0)
    rep = generate(
        lattice, domain, Grid.covering(domain, voxel=0.1), region_size=(6.0, 6.0, 2.0)
    ).report
    slabs = _slabs(rep)
    assert len(slabs) == 6
    np.testing.assert_allclose(
        [t for t, _ in slabs], 0.5 + 0.3 * (np.arange(6) + 0.5) / 6, atol=0.003
    )
    for target, achieved in slabs:
        assert abs(achieved - target) <= 0.03 * target  # within a few percent per slab
    assert rep["watertight"] and rep["bodies"] == 1
    assert abs(rep["porosity_voxel"] - 0.65) <= 0.005


def test_two_halves_map_with_region_correction():
    x = np.arange(17) * 0.5  # map nodes every 0.5 mm over 0..8 mm
    values = (
        np.where(x < 4.0, 0.55, 0.8).astype(np.float32)[None, None, :].repeat(2, 0).repeat(2, 1)
    )
    halves = SampledField(values=values, spacing=(0.5, 4.0, 4.0))
    lattice = Lattice(surface="schwarz-d", porosity=halves, cell_size=2.0)
    domain = Domain.box(8.0, 4.0, 4.0)
    rep = generate(
        lattice,
        domain,
        Grid.covering(domain, voxel=0.1),
        region_size=(4, 4, 4),
        correct_regions=True,
    ).report
    rows = sorted(rep["porosity_regions"], key=lambda r: r["bounds_mm"][0][0])
    # expected targets: the map's mean over each half, sampled independently
    xs = np.linspace(0, 8, 801)
    pts = np.stack([xs, np.full_like(xs, 2.0), np.full_like(xs, 2.0)], 1)
    sampled = halves.sample(pts)
    left, right = sampled[xs < 4].mean(), sampled[xs > 4].mean()
    assert rows[0]["target"] == pytest.approx(left, abs=0.005)
    assert rows[1]["target"] == pytest.approx(right, abs=0.005)
    for r in rows:
        assert abs(r["achieved"] - r["target"]) <= 0.005
    assert rep["watertight"] and rep["bodies"] == 1


def test_cell_size_grading_is_continuous_and_follows_size():
    lattice = Lattice(surface="gyroid", porosity=0.7, cell_size="linear:x:1.5:3.0")
    domain = Domain.box(12.0, 4.0, 4.0)
    result = generate(lattice, domain, Grid.covering(domain, voxel=1.5 / 16))
    assert result.report["watertight"] and result.report["bodies"] == 1
    # more surface per volume where cells are small: compare the two ends' triangle density
    v = result.mesh.vertices
    small = np.count_nonzero(v[:, 0] < 3.0)
    large = np.count_nonzero(v[:, 0] > 9.0)
    assert small > 1.4 * large


def test_blend_holds_porosity_across_transition():
    lattice = Lattice(
        surface="gyroid",
        porosity=0.7,
        cell_size=2.0,
        blend=Blend(surface="schwarz-d", direction="x", position=6.0, width=2.0),
    )
    domain = Domain.box(12.0, 4.0, 4.0)
    rep = generate(
        lattice,
        domain,
        Grid.covering(domain, voxel=0.1),
        region_size=(2.0, 4.0, 4.0),
        correct_regions=True,
    ).report
    assert rep["porosity_region_max_error"] <= 0.01
    assert rep["watertight"] and rep["bodies"] == 1


def test_fractal_adds_surface_and_keeps_porosity():
    base = Lattice(surface="schwarz-p", porosity=0.6, cell_size=3.0)
    fractal = Lattice(
        surface="schwarz-p", porosity=0.6, cell_size=3.0, fractal=Fractal(ratio=3, amplitude=0.3)
    )
    domain = Domain.box(6.0, 6.0, 6.0)
    grid = Grid.covering(domain, voxel=0.06)
    a = generate(base, domain, grid).report
    b = generate(fractal, domain, grid).report
    assert abs(b["porosity_voxel"] - 0.6) <= 0.005
    assert b["surface_area_mm2"] > 1.15 * a["surface_area_mm2"]  # sub-pores carve the walls
    assert b["watertight"]


def test_graded_kernel_matches_uniform_kernel():
    """The graded path with a constant map reproduces the uniform path's field."""
    from scaffold.fields.solid import graded_field, solid_field
    from scaffold.generation.generate import GradedBuilder, UniformBuilder

    lattice = Lattice(surface="iwp", porosity=0.6, cell_size=(2.0, 2.5, 3.0))
    domain = Domain.box(5.0, 5.0, 5.0)
    grid = Grid.covering(domain, voxel=0.2)
    level = UniformBuilder(lattice, domain, grid).level
    g = GradedBuilder(lattice, domain, grid, region_size=5.0)
    a = solid_field(lattice, domain, grid, level=level).numpy()
    b = graded_field(lattice, domain, grid, g.inputs, SampledField.constant(0.0)).numpy()
    np.testing.assert_allclose(a, b, atol=2e-3)


def test_shell_is_dense_skin():
    lattice = Lattice(surface="gyroid", porosity=0.8, cell_size=2.5)
    domain = Domain.cylinder(8.0, 4.0, shell=0.5)
    rep = generate(lattice, domain, Grid.covering(domain, voxel=0.1)).report
    assert rep["watertight"] and rep["bodies"] == 1  # pores open through top and bottom
    # the skin (0.5 mm wall over the sides, z from 0.5 to 3.5 mm) is dense; the core keeps 0.8
    skin = np.pi * (16 - 3.5**2) * 3.0 / rep["domain_volume_mm3"]
    assert rep["porosity_target"] == pytest.approx(0.8 * (1 - skin), abs=0.01)
    assert abs(rep["porosity_voxel"] - rep["porosity_target"]) <= 0.005


@pytest.fixture
def defect_stl(tmp_path):
    shape = trimesh.creation.capsule(height=4.0, radius=2.5, count=[24, 24])
    shape.apply_translation([10.0, -3.0, 5.0])
    path = tmp_path / "defect.stl"
    shape.export(path)
    return path, shape


def test_stl_domain_filled_with_nothing_outside(defect_stl):
    path, shape = defect_stl
    domain = load_domain(path)
    assert domain.origin == pytest.approx(tuple(shape.bounds[0]))
    lattice = Lattice(surface="gyroid", porosity=0.65, cell_size=2.0)
    result = generate(lattice, domain, Grid.covering(domain, voxel=0.1))
    rep = result.report
    assert rep["watertight"] and rep["bodies"] == 1
    assert abs(rep["porosity_voxel"] - 0.65) <= 0.005
    assert rep["domain_volume_mm3"] == pytest.approx(shape.volume, rel=1e-6)
    # every vertex lies inside the capsule (axis segment z 3..7 at x 10, y -3; radius 2.5)
    v = result.mesh.vertices.astype(np.float64)
    z = np.clip(v[:, 2], 3.0, 7.0)
    dist = np.linalg.norm(
        v - np.stack([np.full_like(z, 10.0), np.full_like(z, -3.0), z], 1), axis=1
    )
    assert dist.max() <= 2.5 + 0.02  # polygonised capsule: within its facets


def test_open_and_self_intersecting_domains_refused(tmp_path):
    box = trimesh.creation.box((4, 4, 4))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-1])
    open_box.export(tmp_path / "open.stl")
    with pytest.raises(ValueError, match="not closed"):
        load_domain(tmp_path / "open.stl")
    a = trimesh.creation.icosphere(2, radius=2.0)
    b = a.copy()
    b.apply_translation([1.5, 0, 0])
    both = trimesh.util.concatenate([a, b])
    both.export(tmp_path / "overlap.stl")
    with pytest.raises(ValueError, match="intersects itself"):
        load_domain(tmp_path / "overlap.stl")
    (tmp_path / "empty.stl").write_bytes(b"solid x\nendsolid x\n")
    with pytest.raises(ValueError, match="empty|could not be read"):
        load_domain(tmp_path / "empty.stl")


def test_map_nan_and_range_handling():
    values = np.full((3, 3, 3), 0.7, np.float32)
    values[0, 0, 0] = np.nan
    values[2, 2, 2] = 0.999
    pmap = SampledField(values=values, spacing=(2.0, 2.0, 2.0))
    lattice = Lattice(surface="gyroid", porosity=pmap, cell_size=2.0)
    domain = Domain.box(4.0, 4.0, 4.0)
    with pytest.warns(UserWarning) as record:
        rep = generate(lattice, domain, Grid.covering(domain, voxel=0.125)).report
    text = " ".join(str(w.message) for w in record)
    assert "1 NaN values" in text and "clamped" in text and "x y z from" in text
    assert rep["watertight"]
    small = SampledField(values=np.full((2, 2, 2), 0.7, np.float32), spacing=(1.0, 1.0, 1.0))
    # nodes at 0 and 1 mm are the centres of voxels reaching from -0.5 to 1.5 mm
    with pytest.raises(ValueError, match=r"covers x -0\.5\.\.1\.5 mm \(its voxels\) but"):
        generate(
            Lattice(surface="gyroid", porosity=small, cell_size=2.0),
            domain,
            Grid.covering(domain, voxel=0.125),
        )
    with pytest.raises(ValueError, match="goes outside what a gyroid network reaches"):
        generate(
            Lattice(surface="gyroid", porosity="linear:z:0.5:0.99", cell_size=2.0),
            domain,
            Grid.covering(domain, voxel=0.125),
        )


def test_graded_stl_export_reloads_watertight(tmp_path):
    lattice = Lattice(surface="gyroid", porosity="radial:0.55:0.8", cell_size=2.0)
    domain = Domain.cylinder(8.0, 3.0)
    result = generate(lattice, domain, Grid.covering(domain, voxel=0.1))
    path = export_mesh(result.mesh, tmp_path / "g.stl")
    assert trimesh.load(path).is_watertight


def test_gallery_script_writes_png(tmp_path):
    import runpy
    import sys
    from pathlib import Path

    script = Path(__file__).parents[1] / "docs" / "examples" / "graded_cross_section.py"
    out = tmp_path / "graded.png"
    argv = sys.argv
    sys.argv = [str(script), "-o", str(out), "--voxel", "0.2"]
    try:
        runpy.run_path(str(script), run_name="__main__")
    finally:
        sys.argv = argv
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


DESIGNS = {
    "uniform-box": (Lattice(surface="gyroid", porosity=0.7, cell_size=1.25), Domain.box(4, 4, 5)),
    "graded-sphere": (
        Lattice(surface="gyroid", porosity="linear:z:0.5:0.8", cell_size=1.5),
        Domain.sphere(5),
    ),
    "shelled-cylinder": (
        Lattice(surface="schwarz-d", porosity=0.7, cell_size=2.0),
        Domain.cylinder(5, 4, shell=0.4),
    ),
}


@pytest.mark.parametrize("design", list(DESIGNS))
def test_one_pass_gives_region_and_voxel_sums_bitwise(design, device):
    """The region pass's whole-field totals are voxel_porosity's volumes and its regions
    region_sums', bit for bit, on a whole grid and on bricks of it (halo rows, owned rows)."""
    from scaffold.fields.solid import (
        region_and_voxel_sums,
        region_grid,
        region_sums,
        voxel_porosity,
    )
    from scaffold.generation.generate import default_region_size, make_builder

    lattice, domain = DESIGNS[design]
    grid = Grid.covering(domain, nodes=64)
    rs, _ = region_grid(domain, default_region_size(lattice, domain))
    builder = make_builder(lattice, domain, grid, region_size=rs)
    field = builder.evaluate(device)
    for z0, row0, rows in [(0, 0, None), (0, 0, 30), (31, 1, 20)]:
        part = field[z0 - row0 :] if z0 else field
        kw = dict(z0=z0, row0=row0, rows=rows)
        regions, volumes = region_and_voxel_sums(part, domain, grid, builder.target, rs, **kw)
        ref = region_sums(part, domain, grid, builder.target, rs, **kw)[0]
        np.testing.assert_array_equal(regions, ref)
        assert volumes == voxel_porosity(part, domain, grid, **kw)
        counts, regions = builder.counts_and_regions(part, rs, **kw)
        np.testing.assert_array_equal(counts, builder.counts(part, **kw))
        np.testing.assert_array_equal(regions, ref)
