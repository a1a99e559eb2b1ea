"""The fitted bi-layer design against answers known independently: a brute-force optimum on a
tiny map, the constrained grey mapping against a grid search, eq. 4 and the uniform design's
error computed by hand, synthetic maps (radial, diagonal, checkerboard), a z-graded stack, and
the vectorised Bernstein basis against its textbook formula."""

import json
import math
from itertools import product

import numpy as np
import pytest

from scaffold.cli import main
from scaffold.imaging.profiles import _bernstein, fit_bezier
from scaffold.printer.spacing import (
    cell_porosity,
    fit_separable_density,
    min_porosity,
    solid_factor,
    spacing_from_porosity,
    strands_from_density,
)
from scaffold.printer.toolpath import _box_line_fit


def test_solid_factor_is_eq4_by_hand():
    # D = 0.25, theta = 90: k = pi * 0.25 * 2 / 16 = 0.0981748; eq. 4 with Lx = 0.5, Ly = 1.0
    k = solid_factor(diameter=0.25)
    assert k == pytest.approx(0.0981748, rel=1e-6)
    assert 1 - k * (1 / 0.5 + 1 / 1.0) == pytest.approx(cell_porosity(0.5, 1.0, diameter=0.25))


def _l1_optimum(s, w, ia, ib, na, nb, k, lo, hi):
    """min sum w |k (u[ia] + v[ib]) - s| over the box, as an LP with slacks e >= |r|."""
    from scipy.optimize import linprog

    m = len(s)
    a = np.zeros((m, na + nb))
    a[np.arange(m), ia] = k
    a[np.arange(m), na + ib] = k
    eye = np.eye(m)
    a_ub = np.block([[a, -eye], [-a, -eye]])
    b_ub = np.concatenate([s, -s])
    c = np.concatenate([np.zeros(na + nb), w])
    bounds = [(lo, hi)] * (na + nb) + [(0, None)] * m
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
    assert res.status == 0
    return res.fun


def test_separable_fit_matches_a_brute_force_optimum_on_a_tiny_map():
    # 2 x 2 pixels, not separable; bins: u per column, v per row
    p = np.array([[0.35, 0.70], [0.55, 0.60]])
    k = solid_factor(diameter=0.3)
    lo, hi = 1 / 3.0, 1 / 0.3
    rows, cols = np.mgrid[:2, :2]
    s, w = (1 - p).ravel(), (1 / p).ravel()
    u, v, obj = fit_separable_density(
        s, w, cols.ravel(), rows.ravel(), size=(2, 2), factor=k, density_range=(lo, hi)
    )
    model = k * (u[cols.ravel()] + v[rows.ravel()])
    assert obj == pytest.approx(np.sum(w * np.abs(model - s)))
    assert np.all((u >= lo) & (u <= hi)) and np.all((v >= lo) & (v <= hi))
    grid = np.linspace(lo, hi, 41)
    best = np.inf
    v_all = np.stack(np.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
    for u0, u1 in product(grid, grid):
        uu = np.array([u0, u1])[cols.ravel()]
        m = k * (uu[None, :] + v_all[:, rows.ravel()])
        best = min(best, float(np.min(np.sum(w * np.abs(m - s), axis=1))))
    assert obj <= best + 1e-9
    # the exact optimum: the same problem as a linear programme (SciPy's HiGHS); IRLS comes
    # within 1 % of it
    assert obj <= 1.01 * _l1_optimum(s, w, cols.ravel(), rows.ravel(), 2, 2, k, lo, hi)
    # a separable target is met exactly
    pt = 1 - k * (np.array([1.0, 2.0])[cols] + np.array([0.5, 1.5])[rows])
    _, _, obj0 = fit_separable_density(
        (1 - pt).ravel(), (1 / pt).ravel(), cols.ravel(), rows.ravel(), size=(2, 2),
        factor=k, density_range=(lo, hi),
    )  # fmt: skip
    assert obj0 < 1e-6
    # a larger smooth, non-separable map: still within 1 % of the LP optimum
    yy, xx = np.mgrid[:12, :15]
    p3 = 0.5 + 0.2 * np.sin(xx / 3) + 0.15 * np.cos(yy / 2.5) + 0.1 * np.sin((xx + yy) / 2)
    s3, w3 = (1 - p3).ravel(), (1 / p3).ravel()
    _, _, obj3 = fit_separable_density(
        s3, w3, xx.ravel(), yy.ravel(), size=(15, 12), factor=k, density_range=(lo, hi)
    )
    assert obj3 <= 1.01 * _l1_optimum(s3, w3, xx.ravel(), yy.ravel(), 15, 12, k, lo, hi)


def test_strands_from_density_constant_step_and_gap_change_bound():
    edges = np.linspace(0.0, 10.0, 101)
    pos, spc = strands_from_density(
        np.full(100, 2.0), edges=edges, start=0.0, stop=10.0, diameter=0.25, max_gap=3.0
    )
    np.testing.assert_allclose(pos, 0.25 + 0.5 * np.arange(20))  # half a gap in, then 1/u
    np.testing.assert_allclose(spc, 0.5)
    # density 2 /mm below x = 5, 1 /mm above: the gap across the step holds 1/2 strand of each
    u = np.where(edges[:-1] < 5.0, 2.0, 1.0)
    pos, _ = strands_from_density(u, edges=edges, start=0.0, stop=10.0, diameter=0.25, max_gap=3)
    np.testing.assert_allclose(pos[:10], 0.25 + 0.5 * np.arange(10))
    assert pos[10] == pytest.approx(4.75 + 0.25 + 0.5)  # 0.25 mm at 2/mm + 0.5 mm at 1/mm
    np.testing.assert_allclose(np.diff(pos[10:]), 1.0)
    pos, spc = strands_from_density(
        u, edges=edges, start=0.0, stop=10.0, diameter=0.25, max_gap=3.0, max_gap_change=0.1
    )
    gaps = np.diff(pos)
    assert np.abs(np.diff(gaps)).max() <= 0.1 + 1e-12
    assert gaps.min() >= 0.25 and pos[-1] <= 10.0 and pos[-1] + gaps[-1] > 10.0 - 1e-9


def test_grey_mapping_fit_is_the_constrained_least_squares():
    rng = np.random.default_rng(3)
    t = rng.uniform(0, 1, 400)
    p = 1.1 - 1.5 * t + rng.normal(0, 0.02, t.size)  # free fit: 1.1 at pore, -0.4 at bone
    lo, hi = min_porosity(), 0.95
    a, b, active = _box_line_fit(t, p, lo, hi)
    assert lo <= b <= a <= hi
    grid = np.linspace(lo, hi, 401)
    aa, bb = np.meshgrid(grid, grid, indexing="ij")
    ok = bb <= aa
    sse = ((aa[..., None] * (1 - t) + bb[..., None] * t - p) ** 2).sum(-1)
    assert float(((a * (1 - t) + b * t - p) ** 2).sum()) <= sse[ok].min() + 1e-9
    assert b == pytest.approx(lo) and a < hi  # bone rests on the reachable minimum
    assert active == ("top level (bone) at the lower bound 0.2146",)
    a3, b3, active3 = _box_line_fit(t, 1.4 - 0.3 * t, lo, hi)  # pore above the cap
    assert a3 == pytest.approx(hi) and "level 0 (pore) at the upper bound 0.9500" in active3
    # inside the bounds: the ordinary least-squares line, nothing active
    p2 = 0.8 - 0.4 * t
    a2, b2, active2 = _box_line_fit(t, p2, lo, hi)
    assert (a2, b2) == pytest.approx((0.8, 0.4)) and active2 == ()


def test_grey_mapping_sums_are_the_exact_sums_to_rounding():
    from scaffold.printer.toolpath import _line_sums

    rng = np.random.default_rng(5)
    t = rng.uniform(0, 1, 185_001)
    p = np.clip(0.9 - 0.6 * t + rng.normal(0, 0.05, t.size), 0, 1)
    exact = [t.size, math.fsum(t), math.fsum(t * t), math.fsum(p), math.fsum(t * p),
             math.fsum(p * p)]  # fmt: skip
    np.testing.assert_allclose(_line_sums(t, p), exact, rtol=1e-13)


_GREY_FIT_SCRIPT = """
import numpy as np
from scaffold.imaging.profiles import fit_bezier
from scaffold.printer.toolpath import fit_grey_mapping

rng = np.random.default_rng(19)
ny, nx = 300, 400
yy, xx = np.mgrid[:ny, :nx]
fits, regions, maps = [], [], []
for layer in range(3):
    walk = [np.cumsum(rng.normal(0, 0.3, n)) for n in (nx, ny)]
    px, py = (7 * (w - w.min()) / np.ptp(w) for w in walk)
    fits.append(tuple(fit_bezier(v, initial_points=4, mse_threshold=0.05) for v in (px, py)))
    regions.append((yy - ny / 2) ** 2 + (xx - nx / 2) ** 2 < (0.45 * ny) ** 2 + layer)
    noise = rng.normal(0, 0.05, (ny, nx))
    maps.append(np.clip(0.9 - 0.04 * (px[None, :] + py[:, None]) + noise, 0, 1))
mapping, _ = fit_grey_mapping(fits, regions, maps, levels=8, theta=90.0)
print(float(mapping.porosity_min).hex(), float(mapping.porosity_max).hex())
"""


def test_grey_mapping_is_the_same_whatever_the_blas_thread_count():
    # 3 x ~110,000 pixels: long enough for OpenBLAS to split a dot product over its threads
    # (which rounds differently with 1 and 2); the fit must not depend on the machine
    import os
    import subprocess
    import sys
    from pathlib import Path

    import scaffold

    root = Path(scaffold.__file__).resolve().parent.parent  # this checkout's package
    got = {}
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads}
        env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
        out = subprocess.run(
            [sys.executable, "-c", _GREY_FIT_SCRIPT],
            capture_output=True, text=True, check=True, cwd=root, env=env,
        )  # fmt: skip
        got[threads] = out.stdout.split()
    assert len(got["1"]) == 2
    assert got["1"] == got["2"], f"porosity_min, porosity_max (hex) by thread count: {got}"


def test_bernstein_basis_is_the_textbook_formula():
    u = np.linspace(0, 1, 11)
    for n in (0, 1, 3, 7, 20):
        expected = np.array(
            [[math.comb(n, i) * x**i * (1 - x) ** (n - i) for i in range(n + 1)] for x in u]
        )
        np.testing.assert_allclose(_bernstein(n, u), expected, rtol=1e-12, atol=1e-15)
    big = _bernstein(900, np.linspace(0, 1, 33))
    np.testing.assert_allclose(big.sum(axis=1), 1.0, rtol=1e-12)  # partition of unity
    np.testing.assert_allclose(big @ np.arange(901) / 900, np.linspace(0, 1, 33), atol=1e-12)
    # a fitted curve interpolates its end control points
    prof = np.sin(np.linspace(0, 6, 200)) * 3 + 3
    fit = fit_bezier(prof, initial_points=4, mse_threshold=0.01)
    ends = [s.start for s in fit.segments] + [fit.segments[-1].stop]
    np.testing.assert_allclose(fit.evaluate(np.array(ends, float)), prof[ends], atol=1e-12)
    np.testing.assert_allclose(fit.samples(), fit.evaluate(np.arange(200.0)), atol=1e-12)


def _map(tmp_path, name, p, voxel=0.25):
    src = tmp_path / f"{name}.npz"
    p = np.asarray(p, dtype=np.float32)
    p = p[None] if p.ndim == 2 else p
    np.savez(src, porosity=p, voxel_size_mm=np.full(3, voxel), origin_mm=np.zeros(3))
    return src


def _toolpath(tmp_path, src, *extra):
    out, rep, plan = tmp_path / "o.gcode", tmp_path / "r.json", tmp_path / "p.json"
    argv = ["toolpath", str(src), "--nozzle", "0.3", "-o", str(out), "--report", str(rep),
            "--plan", str(plan), "-q", *extra]  # fmt: skip
    assert main(argv) == 0
    assert main(["verify", str(out), "--plan", str(plan), "-q"]) == 0
    return json.loads(rep.read_text())


N = 120
YY, XX = np.mgrid[:N, :N]
R = np.hypot(YY - (N - 1) / 2, XX - (N - 1) / 2) / ((N - 1) / 2)
MAPS = {
    # a bone's cross-section: dense rim, porous core
    "radial": np.where(R <= 1, 0.85 - 0.55 * R**2, np.nan),
    "diagonal": 0.3 + 0.55 * (XX + YY) / (2 * (N - 1)),
    # no separable design follows a checkerboard
    "checkerboard": np.where(((XX // 16) + (YY // 16)) % 2 == 0, 0.4, 0.8),
}


@pytest.mark.parametrize("name", list(MAPS))
def test_fit_is_never_worse_than_uniform_or_paper(tmp_path, name):
    r = _toolpath(tmp_path, _map(tmp_path, name, MAPS[name]), "--layers", "2")
    fit, paper, uniform = (r[f"porosity_error_{m}"] for m in ("fit", "paper", "uniform"))
    assert r["porosity_error_proposed"] == fit
    assert fit <= uniform and fit <= paper
    if name != "checkerboard":
        assert fit < 0.6 * uniform and fit < paper
    if name == "diagonal":
        # the uniform design's error by hand: every pixel is compared, the design is the mean
        p = MAPS[name].astype(np.float32).astype(np.float64)
        assert r["uniform_porosity"] == pytest.approx(p.mean(), rel=1e-6)
        expected = np.mean(np.abs(p.mean() - p) / p) * 100
        assert uniform == pytest.approx(expected, rel=1e-5)
        assert fit < 2.0  # a plane is separable: only the strands' discreteness is left


def test_paper_and_uniform_spacing_print_those_designs(tmp_path):
    src = _map(tmp_path, "diag", MAPS["diagonal"])
    u = _toolpath(tmp_path, src, "--layers", "2", "--spacing", "uniform")
    assert u["porosity_error_proposed"] == u["porosity_error_uniform"]
    l_uniform = spacing_from_porosity(u["uniform_porosity"], diameter=0.3)
    for layer in u["spacing_mm"]:
        np.testing.assert_allclose(layer, l_uniform, rtol=1e-4)
    p = _toolpath(tmp_path, src, "--layers", "2", "--spacing", "paper")
    assert p["porosity_error_proposed"] == p["porosity_error_paper"]
    assert p["porosity_error_fit"] == pytest.approx(u["porosity_error_fit"])


def test_max_gap_change_bounds_the_fitted_gaps(tmp_path):
    src = _map(tmp_path, "radial", MAPS["radial"])
    r = _toolpath(tmp_path, src, "--layers", "2", "--max-gap-change", "0.05")
    assert r["max_gap_change_mm"] == 0.05
    for layer in r["spacing_mm"]:
        gaps = np.asarray(layer[:-1])
        assert np.abs(np.diff(gaps)).max() <= 0.05 + 2e-5  # report rounds to 1e-5 mm
    assert r["porosity_error_fit"] <= r["porosity_error_uniform"]


def test_compare_cells_is_seeded_table_1(tmp_path):
    src = _map(tmp_path, "radial", MAPS["radial"])
    a = _toolpath(tmp_path, src, "--layers", "2", "--compare-cells", "5", "--seed", "7")
    b = _toolpath(tmp_path, src, "--layers", "2", "--compare-cells", "5", "--seed", "7")
    assert a["compare_cells"] == b["compare_cells"]
    cells = a["compare_cells"]
    assert cells["cells"] == 5 and len(cells["locations"]) == 5
    for m in ("fit", "paper", "uniform"):
        assert cells[f"error_{m}"] >= 0
    # a constant map: the uniform design is eq. 3 of it, so every cell is exact
    c = _toolpath(tmp_path, _map(tmp_path, "flat", np.full((40, 40), 0.6)), "--layers", "2",
                  "--compare-cells", "4")  # fmt: skip
    assert c["uniform_porosity"] == pytest.approx(0.6, abs=1e-6)
    assert c["compare_cells"]["error_uniform"] == pytest.approx(0.0, abs=1e-4)
    assert c["porosity_error_uniform"] == pytest.approx(0.0, abs=1e-4)
    assert c["porosity_error_fit"] <= c["porosity_error_uniform"]


def test_stack_layers_follow_their_own_slices(tmp_path):
    # 40 slices: the lower half porosity 0.4 in a disc of radius 25 px, the upper half 0.8 in
    # a disc of radius 15 px (0.5 mm pixels); 4 layers sample slices 5, 15, 25, 35
    n = 60
    yy, xx = np.mgrid[:n, :n]
    rr = np.hypot(yy - n / 2 + 0.5, xx - n / 2 + 0.5)
    stack = np.full((40, n, n), np.nan)
    stack[:20][:, rr <= 25] = 0.4
    stack[20:][:, rr <= 15] = 0.8
    src = _map(tmp_path, "stack", stack, voxel=0.5)
    r = _toolpath(tmp_path, src, "--layers", "4", "--nozzle", "0.4")
    assert r["input"]["slices"] == [5, 15, 25, 35]
    assert "slice_mapping" in r["input"]
    plan = json.loads((tmp_path / "p.json").read_text())
    import shapely

    from scaffold.printer.toolpath import outline_from_rings

    areas = [outline_from_rings(layer["outline"]).area for layer in plan["layers"]]
    np.testing.assert_allclose(areas[:2], math.pi * 12.5**2, rtol=0.03)
    np.testing.assert_allclose(areas[2:], math.pi * 7.5**2, rtol=0.03)
    # each bi-layer's cell porosity (eq. 4 on its mean gaps) is its own slices' porosity
    gaps = [np.mean(np.diff(layer["offsets_mm"])) for layer in plan["layers"]]
    assert cell_porosity(gaps[0], gaps[1], diameter=0.4) == pytest.approx(0.4, abs=0.02)
    assert cell_porosity(gaps[2], gaps[3], diameter=0.4) == pytest.approx(0.8, abs=0.02)
    assert r["porosity_error_fit"] < 3.0
    del shapely


@pytest.mark.parametrize(("points", "mse"), [(4, 0.05), (2, 0.01), (5, 0.5)])
def test_batched_bezier_fits_equal_fit_bezier(points, mse):
    """The design's Algorithm 1, all profiles in lockstep, gives ``fit_bezier``'s fits: the
    same segments, control points and eq.-2 errors (floats equal), on smooth, noisy, flat,
    stepped and two-sample profiles."""
    from scaffold.printer.toolpath import _fit_profiles

    rng = np.random.default_rng(points)
    x = np.linspace(0, 1, 200)
    profiles = [
        3 + 2 * np.sin(6 * x),
        np.cumsum(rng.normal(size=300)) * 0.3,
        rng.random(int(rng.integers(2, 60))) * 7,
        np.full(40, 2.5),
        np.repeat(rng.integers(0, 8, 12), 9).astype(float),
        np.array([1.0, 4.0]),
        np.array([2.0]),
    ]
    got = _fit_profiles(profiles, initial_points=points, mse_threshold=mse)
    for p, fit in zip(profiles, got, strict=True):
        ref = fit_bezier(p, initial_points=points, mse_threshold=mse)
        assert (fit.length, fit.initial_points, fit.mse_threshold) == (
            ref.length,
            ref.initial_points,
            ref.mse_threshold,
        )
        assert [(s.start, s.stop, s.mse) for s in fit.segments] == [
            (s.start, s.stop, s.mse) for s in ref.segments
        ]
        for a, b in zip(fit.segments, ref.segments, strict=True):
            np.testing.assert_array_equal(a.control_points, b.control_points)
    with pytest.raises(ValueError, match="initial_points"):
        _fit_profiles(profiles[:1], initial_points=1, mse_threshold=mse)


def test_one_position_porosity_in_floats_is_the_array_value():
    """Algorithm 2's one-position lookup in Python floats gives the one-element array's float,
    bit for bit: inside the profile, at and beyond its ends, on segment joins, through the grey
    mapping (with its clips active) and through any other mapping."""
    from scaffold.printer.spacing import GreyToPorosity
    from scaffold.printer.toolpath import _profile_porosity, _walk_scalar, walk_porosity

    rng = np.random.default_rng(3)
    profile = np.cumsum(rng.normal(0, 0.8, 90)) % 8  # overshooting Bezier curves as well
    fit = fit_bezier(profile, initial_points=4, mse_threshold=0.05)
    joins = [float(s.stop) for s in fit.segments]
    mappings = [
        GreyToPorosity(levels=8, porosity_min=0.2146, porosity_max=0.95),
        GreyToPorosity(levels=8, porosity_min=0.0, porosity_max=0.9995),  # both clips bite
        lambda g: np.clip(np.asarray(g, dtype=np.float64) * 0.1, 0.0, 0.999),
    ]
    origin, pitch = 3.25, 0.082
    vs = np.concatenate(
        [
            origin + pitch * np.array(joins),
            origin + pitch * rng.uniform(-5, 95, 400),
            [origin, origin + pitch * 89, -1e3, 1e3],
        ]
    )
    for mapping in mappings:
        fn = _profile_porosity(fit, origin, pitch, profile.size, [mapping])
        for v in vs.tolist():
            want = float(np.asarray(fn(np.asarray([v])))[0])
            got = fn.scalar(v)
            assert np.float64(got).tobytes() == np.float64(want).tobytes(), (v, got, want)
        for walk in (0.0, 90.0, 30.0):
            centre = (origin + 2.0, origin + 1.5)
            arr = walk_porosity(walk, fn, fn, centre)
            flt = _walk_scalar(walk, fn, fn, centre)
            for v in vs[::7].tolist():
                want = float(arr(np.asarray([v]))[0])
                assert np.float64(flt(v)).tobytes() == np.float64(want).tobytes(), (walk, v)


def test_grey_mapping_scalar_matches_call():
    from scaffold.printer.spacing import GreyToPorosity

    m = GreyToPorosity(levels=8, porosity_min=0.0, porosity_max=0.9995)
    for g in [-1.0, -0.0, 0.0, 1e-300, 3.5, 7.0, 7.0000001, 9.0, math.nan]:
        want, got = float(m(np.asarray([g]))[0]), m.scalar(g)
        assert np.float64(got).tobytes() == np.float64(want).tobytes(), g


def test_design_reads_integer_and_float32_layers_as_float64():
    """Quantised levels as int32 and a float32 porosity map give the design (and its G-code)
    that the same stacks converted to float64 first give: each layer is read as float64."""
    from scaffold.printer.gcode import to_gcode
    from scaffold.printer.profiles import load_profile
    from scaffold.printer.toolpath import design_from_slices

    rng = np.random.default_rng(5)
    n = 48
    yy, xx = np.mgrid[:n, :n]
    rr = np.hypot(yy - n / 2, xx - n / 2)
    masks = np.stack([rr < 18, rr < 16, rr < 17])
    levels = np.stack([np.clip((rr / 3 + rng.integers(0, 2, rr.shape)), 0, 7)] * 3).astype(int)
    levels = levels.astype(np.int32)
    pmap = np.where(masks, 0.7 - 0.05 * levels, np.nan).astype(np.float32)

    def design(values, porosity):
        d = design_from_slices(
            values, masks, porosity, pixel_mm=(0.1, 0.1), to_porosity="fit", diameter=0.25
        )
        return d, to_gcode(d.toolpath, load_profile("marlin-pneumatic"))

    (d32, g32), (d64, g64) = design(levels, pmap), design(levels.astype(float), pmap.astype(float))
    assert g32 == g64
    assert d32.porosity_error_fit == d64.porosity_error_fit
    assert d32.porosity_error_paper == d64.porosity_error_paper
