"""Brick-wise analysis gives the whole volume's answers, whatever the brick size.

Every phantom is analysed once as one brick and again in bricks forced small (a few slices,
so that halos, seams and the thickness reach are all exercised); the reports must be equal
(every measure, bit for bit) and so must the porosity maps and the local-thickness maps. The
window tables are checked against scikit-image, and the thickness map against the
whole-volume reference :func:`scaffold.imaging.morphometry.local_thickness`.
"""

from pathlib import Path

import numpy as np
import pytest

from scaffold.imaging import bricks as bk
from scaffold.imaging import morphometry as M
from scaffold.imaging import thickness as th
from scaffold.imaging.analysis import AnalysisOptions, analyze
from scaffold.imaging.volume import LazyVolume, Volume

ROOT = Path(__file__).resolve().parents[1]
SHREW = ROOT / "scaffold/data/shrew/shrew_trabecular_4.1um.tif"
IBSI = ROOT / "tests/data/ibsi-phantom"


def plates(n=28):
    m = np.zeros((n, n, n), bool)
    for z0 in range(2, n - 3, 7):
        m[z0 : z0 + 3] = True
    return m


def rods(n=30, period=10, r=2.2):
    z, y, x = np.indices((n, n, n))
    m = np.zeros((n, n, n), bool)
    for a, b in ((z, y), (y, x), (z, x)):  # rods along x, z and y
        m |= ((a % period - period / 2) ** 2 + (b % period - period / 2) ** 2) <= r * r
    return m


def spheres(n=32, seed=3):
    rng = np.random.default_rng(seed)
    z, y, x = np.indices((n, n, n))
    m = np.zeros((n, n, n), bool)
    for _ in range(9):
        c = rng.uniform(4, n - 4, 3)
        r = rng.uniform(2, 5)
        m |= (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 <= r * r
    return m


def box_frame(n=30, t=3):
    m = np.zeros((n, n, n), bool)
    lo, hi = 4, n - 4
    e = [slice(lo, lo + t), slice(hi - t, hi)]
    full = slice(lo, hi)
    for a in e:
        for b in e:
            m[full, a, b] = m[a, full, b] = m[a, b, full] = True
    return m


PHANTOMS = {"plates": plates, "rods": rods, "spheres": spheres, "box-frame": box_frame}

VOLATILE = {"timings_s", "versions", "bricks", "brick_plan", "thickness_bricks"}


def _same_report(a: dict, b: dict):
    a = {k: v for k, v in a.items() if k not in VOLATILE}
    b = {k: v for k, v in b.items() if k not in VOLATILE}
    for r in (a, b):
        r["parameters"] = {k: v for k, v in r["parameters"].items() if k != "max_memory_gb"}
    assert a.keys() == b.keys()
    for key in a:
        assert a[key] == b[key], key


def _volume(mask, vox=1.0, noise=0):
    grey = mask.astype(np.uint8) * 200 + 20
    if noise:
        rng = np.random.default_rng(0)
        grey = (grey + rng.integers(0, noise, grey.shape)).astype(np.uint8)
    return Volume(data=grey, voxel_size_mm=vox)


def _pair(volume, slices, **opts):
    options = AnalysisOptions(window_mm=opts.pop("window_mm", 3.0), **opts)
    whole = analyze(volume, options, brick_slices=volume.shape[0])  # one brick
    parts = analyze(volume, options, brick_slices=slices)
    return whole, parts


def test_measure_threads_give_the_one_brick_report(monkeypatch):
    """By default the measures run a brick per core in threads: the one-brick report."""
    import scaffold.imaging.analysis as an

    monkeypatch.setattr(an.os, "cpu_count", lambda: 3)
    monkeypatch.setattr(an, "MIN_THREAD_SLICES", 8)
    volume = _volume(rods(), noise=30)
    options = AnalysisOptions(window_mm=3.0)
    one = analyze(volume, options, brick_slices=volume.shape[0])
    threaded = analyze(volume, options)
    assert one.report["bricks"] == 1 and threaded.report["bricks"] == 3
    _same_report(one.report, threaded.report)
    np.testing.assert_array_equal(one.porosity_map.porosity, threaded.porosity_map.porosity)


@pytest.mark.parametrize("name", PHANTOMS)
@pytest.mark.parametrize("slices", [1, 4, 9])
def test_bricks_give_the_whole_volumes_report(name, slices):
    whole, parts = _pair(_volume(PHANTOMS[name](), noise=30), slices)
    assert whole.report["bricks"] == 1
    assert parts.report["bricks"] == -(-whole.volume.shape[0] // slices)
    _same_report(whole.report, parts.report)
    np.testing.assert_array_equal(whole.porosity_map.porosity, parts.porosity_map.porosity)
    np.testing.assert_array_equal(whole.porosity_slices.porosity, parts.porosity_slices.porosity)
    np.testing.assert_array_equal(whole.slice_thickness_mm, parts.slice_thickness_mm)
    np.testing.assert_array_equal(whole.slice_spacing_mm, parts.slice_spacing_mm)


def test_bricks_with_smoothing_an_roi_and_anisotropic_voxels():
    m = rods(n=26)
    vol = _volume(m, vox=(0.05, 0.03, 0.04), noise=60)
    roi = np.zeros(m.shape, bool)
    roi[2:-3, 3:-2, 1:] = True
    roi[10:14, 5:9, 5:9] = False  # a hole: its rim is "outside" for the pores
    options = AnalysisOptions(window_mm=0.3, smooth_sigma=0.8)
    whole = analyze(vol, options, roi=roi)
    for slices in (2, 5):
        parts = analyze(vol, options, roi=roi, brick_slices=slices)
        _same_report(whole.report, parts.report)
        np.testing.assert_array_equal(whole.porosity_map.porosity, parts.porosity_map.porosity)


def test_brick_measures_match_the_whole_volume_references():
    """The sums over bricks against the whole-volume library functions."""
    from skimage.measure import euler_number

    m = spheres(n=30) | rods(n=30, r=1.5)
    vol = _volume(m)
    a = analyze(vol, AnalysisOptions(thickness=False), brick_slices=4).report
    assert a["euler_number"] == euler_number(np.pad(m, 1), connectivity=3)
    assert a["bone_components"] == M.bone_components(m)
    assert a["pore_interconnectivity"] == M.pore_connectivity(m)
    bs, bv = M.bone_surface(m, 1.0)
    assert a["bs_mm2"] == pytest.approx(bs, rel=1e-6)  # scikit-image sums float32 vertices
    assert a["bs_bv_per_mm"] == pytest.approx(bs / bv, rel=1e-6)  # BV there sums float32
    da = M.degree_of_anisotropy(m, 1.0)
    assert a["da"] == pytest.approx(da["da"], rel=1e-12)
    assert a["tn"]["per_slice"] == M.trabecular_number(m, 1.0)["per_slice"]
    assert a["mtpt_mm"]["mean"] == pytest.approx(M.mtpt(m, 1.0)["mean"], rel=1e-12)


@pytest.mark.parametrize("phase", ["bone", "pores"])
def test_brick_thickness_maps_equal_the_whole_volume_map(phase):
    m = spheres(n=30) | plates(n=30)
    vox = (0.02, 0.025, 0.02)
    lazy = LazyVolume.from_volume(_volume(m, vox=vox))
    inp = bk.SlabInput(
        volume=lazy, roi=None, smooth_sigma=0.0, threshold=100.0, bone_above=True,
        grey_range=(20.0, 220.0), glcm_levels=8, glcm_distances=(1,), glcm_angles=(0.0,),
        map_half=None,
    )  # fmt: skip
    target = m if phase == "bone" else ~m
    want = M.local_thickness(target, vox)
    whole = bk.plan_bricks(m.shape, budget_bytes=1e9, bytes_per_voxel=1, halo=0)
    assert len(whole) == 1
    one = th.thickness_brick(whole[0], inp=inp, phase=phase, keep=True)
    np.testing.assert_array_equal(one.core_map, want)
    for slices, first_halo, paint_slices in ((3, 1, 4), (7, 16, 2), (5, 2, 30)):
        bricks = bk.plan_bricks(m.shape, budget_bytes=1e9, bytes_per_voxel=1, halo=0,
                                core_slices=slices)  # fmt: skip
        parts = [th.ridge_brick(b, inp=inp, phase=phase, first_halo=first_halo) for b in bricks]
        # the halo grows only as far as the largest sphere needs (doubling at most once past it)
        reach = int(np.ceil(one.radius_mm / vox[0])) + 1
        assert first_halo <= max(p.halo for p in parts) <= max(first_halo, 2 * reach)
        balls = th.RidgeSpheres(parts, m.shape)
        # radii kept as level indices give back the parts' floats; largest first is the stable
        # sort of the slice order by decreasing radius
        c, r = balls.between(0, m.shape[0])
        np.testing.assert_array_equal(r, np.concatenate([p.radii for p in parts]))
        c2, r2 = balls.between(2, m.shape[0] - 3, z_origin=2, largest_first=True)
        c1, r1 = balls.between(2, m.shape[0] - 3, z_origin=2)
        order = np.argsort(-r1, kind="stable")
        np.testing.assert_array_equal(c2, c1[order])
        np.testing.assert_array_equal(r2, r1[order])
        # pass 1 finds the whole volume's ridge, sphere for sphere
        assert len(balls) == one.ridge_spheres
        assert balls.max_radius_mm == one.radius_mm
        painted = bk.plan_bricks(m.shape, budget_bytes=1e9, bytes_per_voxel=1, halo=0,
                                 core_slices=paint_slices)  # fmt: skip
        got = np.concatenate(
            [th.paint_brick(b, inp=inp, phase=phase, spheres=balls, keep=True).core_map
             for b in painted]
        )  # fmt: skip
        np.testing.assert_array_equal(got, want)
        # the figure's slice and the value table, without the whole map kept
        z = m.shape[0] // 2
        part = next(
            th.paint_brick(b, inp=inp, phase=phase, spheres=balls, shown=z)
            for b in painted if b.z0 <= z < b.z1
        )  # fmt: skip
        assert part.core_map is None
        np.testing.assert_array_equal(part.shown, want[z])
        assert part.shown.dtype == np.float32
        whole_table = M.ValueCounts.of(want[target])
        tables = [th.paint_brick(b, inp=inp, phase=phase, spheres=balls).table for b in painted]
        merged = M.ValueCounts.merge(tables)
        np.testing.assert_array_equal(merged.values, whole_table.values)
        np.testing.assert_array_equal(merged.counts, whole_table.counts)


def test_value_table_statistics_equal_numpys():
    rng = np.random.default_rng(1)
    values = rng.choice(np.float32([0.1, 0.2, 0.25, 0.7, 1.3]), size=1001)
    parts = [M.ValueCounts.of(values[:300]), M.ValueCounts.of(values[300:])]
    s = M.table_stats(M.ValueCounts.merge(parts))
    v64 = values.astype(np.float64)
    assert s["mean_mm"] == pytest.approx(v64.mean(), rel=1e-12)
    assert s["sd_mm"] == pytest.approx(v64.std(), rel=1e-12)
    for q, key in ((10, "d10_mm"), (50, "d50_mm"), (90, "d90_mm")):
        assert s[key] == pytest.approx(float(np.percentile(values, q)), rel=1e-6)
    counts, _ = np.histogram(values, bins=20, range=(0, values.max()))
    np.testing.assert_allclose(s["histogram"]["volume_fraction"], counts / values.size)


def test_value_table_of_scratch_equals_numpys_unique():
    rng = np.random.default_rng(4)
    for size in (0, 1, 7, 5000):
        values = rng.choice(np.float32([0.0, 0.1, 0.2, 0.25, 0.7, 1.3]), size=size)
        want_v, want_c = np.unique(values, return_counts=True)
        got = M.ValueCounts.of_scratch(values.copy())
        np.testing.assert_array_equal(got.values, want_v)
        np.testing.assert_array_equal(got.counts, want_c)
        assert got.values.dtype == np.float32 and got.counts.dtype == np.int64


def test_window_tables_against_scikit_image():
    from skimage.measure import euler_number, marching_cubes, mesh_surface_area

    rng = np.random.default_rng(5)
    vox = (0.7, 1.1, 0.9)
    for p in (0.3, 0.5, 0.8):
        m = rng.random((12, 13, 11)) > p
        codes = np.bincount(bk.window_codes(np.pad(m, 1)).ravel(), minlength=256)
        assert codes @ bk.euler_table() == euler_number(np.pad(m, 1), connectivity=3)
        cells = np.bincount(bk.window_codes(m).ravel(), minlength=256)
        v, f, _, _ = marching_cubes(m.astype(np.float32), 0.5, spacing=vox, allow_degenerate=False)
        # scikit-image's vertices are float32; the table sums each cell in float64
        assert cells @ bk.surface_table(vox) == pytest.approx(mesh_surface_area(v, f), rel=1e-6)


def test_shrew_scan_in_bricks_equals_one_brick():
    from scaffold.io.images import load_volume

    vol = load_volume(SHREW)
    whole, parts = _pair(vol, 29, window_mm=0.1)
    assert parts.report["bricks"] == 4
    _same_report(whole.report, parts.report)
    np.testing.assert_array_equal(whole.porosity_map.porosity, parts.porosity_map.porosity)
    np.testing.assert_array_equal(whole.slice_spacing_mm, parts.slice_spacing_mm)
    # the values measured elsewhere for this scan (../shared/data/README.md)
    assert parts.report["euler_number"] == -19
    assert parts.report["tb_th_mm"] == pytest.approx(0.0611, abs=0.001)


@pytest.mark.filterwarnings("ignore:Tb.Th .* is under 4 voxels")
def test_ibsi_phantom_in_bricks_equals_one_brick():
    from scaffold.io.images import load_volume

    files = sorted(IBSI.glob("*.npz")) + sorted(IBSI.glob("*.nii*"))
    if not files:
        pytest.skip(f"no IBSI phantom under {IBSI}")
    vol = load_volume(files[0])
    options = AnalysisOptions(threshold="multi-otsu:3", window_mm=4 * max(vol.voxel_size_mm))
    whole = analyze(vol, options)
    parts = analyze(vol, options, brick_slices=3)
    _same_report(whole.report, parts.report)


def test_budget_too_small_for_one_brick_is_refused():
    vol = _volume(plates())
    with pytest.raises(ValueError, match="too small for one brick.*--max-memory"):
        analyze(vol, AnalysisOptions(window_mm=3.0), max_memory=1e3)


def test_a_small_budget_gives_several_bricks_with_the_same_answer():
    vol = _volume(rods(n=40), noise=20)
    options = AnalysisOptions(thickness=False)
    one = analyze(vol, options)
    slab = 40 * 40 * bk.MEASURE_BYTES_PER_VOXEL
    few = analyze(vol, options, max_memory=12 * slab)
    assert few.report["bricks"] > 1
    _same_report(one.report, few.report)


@pytest.mark.parametrize("slices", [None, 5])
def test_map_stride_keeps_every_nth_voxel_of_the_full_map(slices):
    vol = _volume(spheres(n=30), vox=0.1, noise=20)
    full = analyze(vol, AnalysisOptions(window_mm=0.5, thickness=False))
    strided = analyze(vol, AnalysisOptions(window_mm=0.5, thickness=False, map_stride=3),
                      brick_slices=slices)  # fmt: skip
    np.testing.assert_array_equal(
        strided.porosity_map.porosity, full.porosity_map.porosity[::3, ::3, ::3]
    )
    np.testing.assert_array_equal(
        strided.porosity_slices.porosity, full.porosity_slices.porosity[::3, ::3, ::3]
    )
    assert strided.porosity_map.voxel_size_mm == pytest.approx((0.3, 0.3, 0.3))
    assert strided.porosity_map.origin_mm == full.porosity_map.origin_mm


@pytest.mark.parametrize("paint_on_device", [True, False])
def test_bricks_on_each_device_give_the_cpu_whole_volume_report(
    device, paint_on_device, monkeypatch
):
    """The same report (every measure) on the CPU and on each CUDA device, whole or in bricks;
    on CUDA with the spheres painted on the GPU or by the host's sorted painter."""
    monkeypatch.setattr(th, "PAINT_ON_DEVICE", paint_on_device)
    vol = _volume(spheres(n=30) | rods(n=30, r=1.5), vox=(0.02, 0.025, 0.02), noise=30)
    ref = analyze(vol, AnalysisOptions(window_mm=0.2, device="cpu"))
    for slices in (None, 7):
        got = analyze(vol, AnalysisOptions(window_mm=0.2, device=device), brick_slices=slices)
        want = {**ref.report, "parameters": {**ref.report["parameters"], "device": device}}
        _same_report(want, got.report)
        np.testing.assert_array_equal(ref.porosity_map.porosity, got.porosity_map.porosity)
        np.testing.assert_array_equal(ref.slice_spacing_mm, got.slice_spacing_mm)


def test_bricks_on_a_local_dask_cluster_of_two_workers(tmp_path):
    """``--scheduler local:2``: the bricks of a scan read lazily from TIFF slices run as tasks
    on two worker processes, with the same report as one brick here."""
    pytest.importorskip("distributed")
    import json

    import tifffile

    from scaffold.cli import main

    m = rods(n=24) | spheres(n=24)
    grey = (m * 200 + 20).astype(np.uint8)
    folder = tmp_path / "slices"
    folder.mkdir()
    for z in range(grey.shape[0]):
        tifffile.imwrite(folder / f"s{z:03d}.tif", grey[z])
    want = analyze(Volume(data=grey, voxel_size_mm=0.01), AnalysisOptions(window_mm=0.05))
    rep = tmp_path / "r.json"
    argv = ["analyze", str(folder), "--voxel-size", "0.01", "--window", "0.05",
            "--porosity-map", str(tmp_path / "p.npz"), "--report", str(rep), "-q",
            "--brick-slices", "5", "--scheduler", "local:2"]  # fmt: skip
    assert main(argv) == 0
    got = json.loads(rep.read_text())
    assert got["bricks"] > 1 and got["brick_plan"]["scheduler"] == "dask"
    for key in (
        "bv_tv",
        "euler_number",
        "bone_components",
        "pore_interconnectivity",
        "bs_mm2",
        "da",
        "tb_th_mm",
        "tb_sp_mm",
        "pore_size_mm",
        "glcm",
        "tn",
        "mtpt_mm",
    ):
        assert got[key] == want.report[key], key  # fmt: skip
    with np.load(tmp_path / "p.npz") as z:
        np.testing.assert_array_equal(z["porosity"], want.porosity_map.porosity)


@pytest.mark.parametrize("threshold", ["otsu", "multi-otsu:3", 150.0])
def test_segment_slices_equals_segmenting_the_whole_volume(threshold):
    """What ``scaffold toolpath`` reads from a big stack: the chosen slices, thresholded as the
    whole volume would be, with the whole volume's bone fraction, in bricks."""
    from scaffold.imaging.analysis import segment_slices
    from scaffold.imaging.segment import segment

    m = spheres(n=30) | rods(n=30, r=1.5)
    vol = _volume(m, noise=90)
    whole = segment(vol, threshold=threshold, smooth_sigma=0.7)
    slab = 30 * 30 * bk.MEASURE_BYTES_PER_VOXEL
    idx = [0, 3, 3, 17, 29]
    got = segment_slices(vol, idx, threshold=threshold, smooth_sigma=0.7, max_memory=14 * slab)
    assert got.threshold == whole.threshold
    assert got.bone_fraction == float(whole.mask.mean())
    np.testing.assert_array_equal(got.masks, whole.mask[idx])
    np.testing.assert_array_equal(got.grey, vol.data[idx])


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, bool, np.int16])
def test_quantize_by_table_equals_the_formula(dtype):
    """8- and 16-bit scans are quantised through a table of their possible values: the same
    levels as floor(l (v - lo) / (hi - lo)) on every voxel."""
    from scaffold.imaging.profiles import quantize

    rng = np.random.default_rng(2)
    top = {np.uint8: 255, np.uint16: 60000, bool: 2, np.int16: 3000}[dtype]
    a = rng.integers(0, top, (7, 9, 11)).astype(dtype)
    mask = rng.random(a.shape) > 0.3
    for value_range in (None, (3.0, 200.5)):
        img = a.astype(np.float64)
        lo, hi = (img[mask].min(), img[mask].max()) if value_range is None else value_range
        want = np.clip(np.floor(8 * (img - lo) / (hi - lo)), 0, 7).astype(np.int32)
        np.testing.assert_array_equal(quantize(a, 8, mask=mask, value_range=value_range), want)


def test_open_pores_without_roi_equal_the_general_rule():
    """The no-ROI shortcut (labels on the volume's faces) against the 6-neighbour rule with an
    all-True ROI, for bricks at the bottom, the middle and the top of a volume."""
    from scipy import ndimage

    rng = np.random.default_rng(12)
    nz = 12
    pores = rng.random((nz, 9, 10)) < 0.45
    roi = np.ones_like(pores)
    for z0, z1 in ((0, 4), (4, 8), (8, 12), (0, 12)):
        a, b = max(z0 - 1, 0), min(z1 + 1, nz)
        lab, n = ndimage.label(pores[z0:z1])
        args = (lab, n, pores[z0:z1], roi[a:b])
        fast = bk._open_pores(*args, True, a, z0, z1, nz)
        slow = bk._open_pores(*args, False, a, z0, z1, nz)
        np.testing.assert_array_equal(fast, slow)
        assert fast[1:].any() and not fast[0]
