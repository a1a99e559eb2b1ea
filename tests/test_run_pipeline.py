"""The scan -> graded scaffold pipeline (compute only), on analytic maps and a random phantom."""

import numpy as np
import pytest

from scaffold.imaging.porosity_map import PorosityMap
from scaffold.imaging.volume import Volume
from scaffold.pipeline.run import PipelineSpec, print_scale, run_pipeline, scaffold_porosity


def random_phantom(seed=7):
    """40^3 voxels of 10 um: bone with probability 0.4 for x < 20 (porosity 0.6), 0.2 beyond
    (porosity 0.8), voxel by voxel independent."""
    rng = np.random.default_rng(seed)
    x = np.arange(40)[None, None, :]
    bone = rng.random((40, 40, 40)) < np.where(x < 20, 0.4, 0.2)
    return Volume(data=np.where(bone, 220, 20).astype(np.uint8), voxel_size_mm=(0.01,) * 3)


def test_print_scale():
    vol = Volume(data=np.zeros((20, 40, 50), np.uint8), voxel_size_mm=(0.02, 0.01, 0.01))
    assert print_scale(vol, size_mm=10.0) == pytest.approx(10.0 / 0.5)  # x: 50 x 0.01 mm
    assert print_scale(vol, scale=3.0) == 3.0
    with pytest.raises(ValueError, match="either"):
        print_scale(vol, size_mm=10.0, scale=3.0)


def test_scaffold_porosity_lays_the_map_onto_the_part():
    z, y, x = np.mgrid[:4, :5, :6].astype(np.float32)
    values = 0.25 + 0.125 * x  # 0.25 .. 0.875 along x (exact in float32)
    values[0, 0, 0] = np.nan
    pmap = PorosityMap(porosity=values, voxel_size_mm=(0.04, 0.02, 0.01))
    sp = scaffold_porosity(pmap, scale=100.0, limits=(0.375, 0.75), reachable=(0.03, 0.97))
    # part = shape x voxel x scale, (x, y, z)
    np.testing.assert_allclose(sp.domain.size, (6.0, 10.0, 16.0))
    np.testing.assert_allclose(sp.field.spacing, (1.0, 2.0, 4.0))
    np.testing.assert_allclose(sp.field.origin, (0.5, 1.0, 2.0))  # voxel centres
    assert sp.limits == (0.375, 0.75)
    assert sp.filled == 1
    assert sp.clipped_low == 4 * 5 - 1  # the x = 0 column, less the NaN
    assert sp.clipped_high == 4 * 5  # x = 5
    assert sp.field.values[0, 0, 0] == pytest.approx(np.nanmean(values))  # NaN -> the mean
    # sampled at a voxel centre on the part = the clipped value there
    centre = np.array([[3.5, 5.0, 6.0]])  # x index 3, y index 2, z index 1
    assert sp.field.sample(centre)[0] == pytest.approx(0.625, abs=1e-6)


def test_scaffold_porosity_limits_must_meet_the_reachable_range():
    pmap = PorosityMap(porosity=np.full((2, 2, 2), 0.5, np.float32), voxel_size_mm=0.01)
    with pytest.raises(ValueError, match="do not overlap"):
        scaffold_porosity(pmap, scale=10, limits=(0.4, 0.6), reachable=(0.7, 0.9))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"size_mm": 10.0, "scale": 2.0}, "not both"),
        ({"size_mm": -1.0}, "--size must be a positive"),
        ({"surface": "foam"}, "unknown surface 'foam'"),
        ({"porosity_limits": (0.9, 0.4)}, "0 < LO < HI < 1"),
        ({"cell_size": 0.0}, "--cell-size must be a positive"),
    ],
)
def test_bad_specs(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PipelineSpec(**kwargs)


def test_pipeline_grades_the_scaffold_by_the_scans_porosity(device):
    """Regions of the part follow the phantom's halves.

    Expected region targets, worked out by hand: the porosity window is one 2.5 mm cell at print
    scale = 0.1 mm = 11 voxels on the scan (h = 5). Away from the middle the map is 0.6 (x < 20)
    or 0.8; a window centred k = 1..5 voxels before the middle holds k right-half voxels of 11,
    so the left half's mean rises by 0.2 * (1 + 2 + 3 + 4 + 5) / 11 / 20 = 0.0136 -> 0.614, and
    the right half's falls to 0.786 (random sampling adds ~0.003).
    """
    result = run_pipeline(
        random_phantom(), PipelineSpec(size_mm=10.0, voxel=0.25, thickness=False, device=device)
    )
    assert result.scale == pytest.approx(25.0)
    assert result.report["window_mm"] == pytest.approx(0.1)
    assert result.analysis.report["porosity"] == pytest.approx(0.7, abs=0.01)
    rep = result.scaffold.report
    assert rep["watertight"] and rep["bodies"] == 1
    assert rep["domain"]["size_mm"] == pytest.approx([10.0, 10.0, 10.0])
    rows = rep["porosity_regions"]
    assert len(rows) == 8  # 5 mm regions: two per axis
    for row in rows:
        left = row["bounds_mm"][1][0] <= 5.0 + 1e-6  # [[x0, y0, z0], [x1, y1, z1]]
        assert row["target"] == pytest.approx(0.614 if left else 0.786, abs=0.01)
        assert row["achieved"] == pytest.approx(row["target"], abs=0.006)
    assert rep["porosity_voxel"] == pytest.approx(0.7, abs=0.01)
    assert result.report["porosity_map_on_part"]["clipped_low"] == 0


def test_two_dimensional_scan_needs_no_scaffold():
    vol = Volume(data=np.zeros((1, 30, 30), np.uint8), voxel_size_mm=0.1)
    with pytest.raises(ValueError, match="2-D image"):
        run_pipeline(vol, PipelineSpec())
