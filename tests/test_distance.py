"""The exact Euclidean distance transform against SciPy and the ``edt`` package, on each device.

References: :func:`scipy.ndimage.distance_transform_edt` of ``~features`` (squared), its nearest
feature indices turned into exact squared distances, and seung-lab's ``edt.edtsq`` (a second,
independent implementation). Also the property the brick-wise local thickness relies on: the
transform of a z-slab equals the whole volume's, bitwise, where the nearest feature is inside.
"""

import numpy as np
import pytest
from scipy import ndimage

from scaffold.imaging import distance as dist_mod
from scaffold.imaging.distance import NO_FEATURE, distance_transform, distance_transform_sq
from scaffold.runtime.device import warp


def ours(features, vox, device):
    return distance_transform_sq(features, vox, device=device).numpy()


def exact_sq(features, vox):
    """Squared distance [mm^2] to SciPy's nearest feature, in float64 from integer offsets."""
    _, idx = ndimage.distance_transform_edt(~features, return_indices=True, sampling=vox)
    grid = np.indices(features.shape)
    h = np.broadcast_to(np.asarray(vox, dtype=np.float64), (3,)).reshape(3, 1, 1, 1)
    return (((idx - grid) * h) ** 2).sum(axis=0)


def scipy_sq(features, vox):
    return ndimage.distance_transform_edt(~features, sampling=vox) ** 2


def random_mask(shape, density, seed):
    return np.random.default_rng(seed).random(shape) < density


def sphere_shell(shape, radius):
    c = (np.asarray(shape) - 1) / 2.0
    r = np.sqrt(sum((g - ci) ** 2 for g, ci in zip(np.indices(shape), c, strict=True)))
    return np.abs(r - radius) < 0.6


def single_point(shape, at):
    f = np.zeros(shape, dtype=bool)
    f[at] = True
    return f


def plane(shape, axis, index):
    f = np.zeros(shape, dtype=bool)
    f[(slice(None),) * axis + (index,)] = True
    return f


CASES = {
    "random 5%": random_mask((13, 17, 19), 0.05, 1),
    "random 0.3%": random_mask((24, 20, 22), 0.003, 2),
    "random 60%": random_mask((9, 10, 11), 0.6, 3),
    "sphere shell": sphere_shell((21, 23, 25), 8.0),
    "ball": ~sphere_shell((15, 15, 15), 6.0) & (np.indices((15,) * 3).sum(0) % 2 == 0),
    "point centre": single_point((11, 12, 13), (5, 6, 6)),
    "point corner": single_point((9, 8, 31), (0, 7, 30)),
    "plane z": plane((12, 7, 9), 0, 3),
    "plane y": plane((6, 13, 8), 1, 12),
    "plane x": plane((5, 6, 17), 2, 0),
    "all features": np.ones((4, 5, 6), dtype=bool),
    "one slice": random_mask((1, 23, 29), 0.02, 4),
    "one row": random_mask((1, 1, 41), 0.1, 5),
    "one column z": single_point((37, 1, 1), (20, 0, 0)),
    "thin y": random_mask((15, 1, 14), 0.03, 6),
    "odd shape": random_mask((3, 29, 2), 0.05, 7),
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("vox", [1.0, (2.0, 1.0, 3.0)], ids=["unit", "integer aniso"])
def test_integer_voxels_bitwise_scipy(device, name, vox):
    f = CASES[name]
    got = ours(f, vox, device)
    assert got.dtype == np.float32 and got.shape == f.shape
    ref = exact_sq(f, vox)
    np.testing.assert_array_equal(got, ref.astype(np.float32))
    # SciPy's own distances, squared: integers up to the rounding of sqrt.
    np.testing.assert_array_equal(got, np.rint(scipy_sq(f, vox)).astype(np.float32))


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize(
    "vox", [(0.7, 0.5, 0.3), (0.0041, 0.0123, 0.0087), (100.0, 0.001, 1.0)], ids=["a", "b", "c"]
)
def test_anisotropic_against_scipy(device, name, vox):
    f = CASES[name]
    got = ours(f, vox, device)
    np.testing.assert_allclose(got, scipy_sq(f, vox), rtol=1e-6, atol=0)
    np.testing.assert_allclose(got, exact_sq(f, vox), rtol=1e-6, atol=0)
    assert np.all(got[f] == 0)


@pytest.mark.parametrize("name", ["random 5%", "sphere shell", "point corner", "thin y"])
@pytest.mark.parametrize("vox", [1.0, (0.7, 0.5, 0.3)], ids=["unit", "aniso"])
def test_against_edt_package(device, name, vox):
    edt = pytest.importorskip("edt")
    f = CASES[name]
    aniso = tuple(np.broadcast_to(np.asarray(vox, dtype=float), (3,)))
    ref = edt.edtsq(np.ascontiguousarray(~f), anisotropy=aniso, black_border=False, parallel=1)
    np.testing.assert_allclose(ours(f, vox, device), ref, rtol=1e-6, atol=0)


def test_no_feature_is_inf(device):
    got = ours(np.zeros((4, 6, 5), dtype=np.uint8), (0.1, 0.2, 0.3), device)
    assert NO_FEATURE == np.inf
    assert np.all(got == np.inf)


def test_long_line_exact(device):
    # Offsets up to several hundred voxels along each axis; integer values stay exact.
    for shape, at in [
        ((300, 2, 3), (0, 1, 2)),
        ((2, 300, 3), (1, 299, 0)),
        ((3, 2, 300), (2, 0, 0)),
    ]:
        f = single_point(shape, at)
        np.testing.assert_array_equal(ours(f, 1.0, device), exact_sq(f, 1.0).astype(np.float32))


def test_random_masks_many_seeds(device):
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        shape = tuple(int(s) for s in rng.integers(1, 24, size=3))
        f = rng.random(shape) < rng.choice([0.002, 0.02, 0.2])
        if not f.any():
            f[tuple(s // 2 for s in shape)] = True
        vox = tuple(rng.uniform(0.2, 2.0, size=3))
        np.testing.assert_allclose(ours(f, vox, device), exact_sq(f, vox), rtol=1e-6, atol=0)
        np.testing.assert_array_equal(ours(f, 1.0, device), exact_sq(f, 1.0).astype(np.float32))


# --- slabs give the whole volume's values --------------------------------------------------


def _inside_strictly_nearer(f, vox, z0, z1):
    """Voxels of ``f[z0:z1]`` whose nearest features (all of them) lie inside the slab."""
    inside = np.zeros_like(f)
    inside[z0:z1] = f[z0:z1]
    outside = f & ~inside
    d_in = exact_sq(inside, vox)[z0:z1] if inside.any() else np.inf
    d_out = exact_sq(outside, vox)[z0:z1] if outside.any() else np.inf
    return d_in < d_out * (1.0 - 1e-9)


@pytest.mark.parametrize("vox", [(0.7, 0.5, 0.3), (0.61803, 0.5, 0.41421), 1.0])
def test_slab_equals_whole_bitwise(device, vox):
    rng = np.random.default_rng(7)
    for density in (0.004, 0.03):
        f = rng.random((40, 19, 23)) < density
        whole = ours(f, vox, device)
        checked = 0
        for z0, z1 in [(0, 40), (0, 9), (5, 17), (13, 14), (22, 40), (31, 37)]:
            slab = ours(np.ascontiguousarray(f[z0:z1]), vox, device)
            sel = _inside_strictly_nearer(f, vox, z0, z1)
            np.testing.assert_array_equal(slab[sel], whole[z0:z1][sel])
            checked += int(sel.sum())
            # Voxels whose nearest feature is outside see a farther (or no) feature instead.
            assert np.all(slab[~sel] >= whole[z0:z1][~sel])
        assert checked > 0.3 * f.size


@pytest.mark.parametrize("vox", [1.0, (3.0, 1.0, 2.0)], ids=["unit", "integer aniso"])
def test_slab_equals_whole_with_ties(device, vox):
    """Integer voxel sizes: exact arithmetic, so a tie with a feature outside changes nothing."""
    rng = np.random.default_rng(8)
    f = rng.random((30, 14, 16)) < 0.01
    whole = ours(f, vox, device)
    ties = 0
    for z0, z1 in [(0, 7), (4, 19), (11, 12), (20, 30)]:
        slab = ours(np.ascontiguousarray(f[z0:z1]), vox, device)
        inside = np.zeros_like(f)
        inside[z0:z1] = f[z0:z1]
        d_in = exact_sq(inside, vox)[z0:z1] if inside.any() else np.inf
        d_out = exact_sq(f & ~inside, vox)[z0:z1]
        sel = d_in <= d_out
        ties += int(np.count_nonzero(d_in == d_out))
        np.testing.assert_array_equal(slab[sel], whole[z0:z1][sel])
    assert ties > 0


def test_brick_with_halo_equals_whole(device):
    """The caller's use: bricks of a z-slab size with a halo as wide as the largest distance."""
    rng = np.random.default_rng(11)
    vox = (0.9, 0.55, 0.35)
    f = rng.random((48, 21, 18)) < 0.01
    whole = ours(f, vox, device)
    halo = int(np.ceil(np.sqrt(whole.max()) / vox[0]))
    assert 0 < halo < 12
    for brick in (5, 8, 13):
        for z0 in range(0, f.shape[0], brick):
            z1 = min(z0 + brick, f.shape[0])
            lo, hi = max(z0 - halo, 0), min(z1 + halo, f.shape[0])
            slab = ours(np.ascontiguousarray(f[lo:hi]), vox, device)
            np.testing.assert_array_equal(slab[z0 - lo : z1 - lo], whole[z0:z1])


def test_rows_of_a_halo_slab_equal_whole(device):
    """Distances only on the core's planes (``rows``), the halo's features counted: the whole
    volume's values, and the same bits as the slab's full transform there."""
    rng = np.random.default_rng(13)
    vox = (0.9, 0.55, 0.35)
    f = rng.random((48, 21, 18)) < 0.01
    whole = ours(f, vox, device)
    halo = int(np.ceil(np.sqrt(whole.max()) / vox[0]))
    for brick in (1, 6, 11):
        for z0 in range(0, f.shape[0], brick):
            z1 = min(z0 + brick, f.shape[0])
            lo, hi = max(z0 - halo, 0), min(z1 + halo, f.shape[0])
            slab = np.ascontiguousarray(f[lo:hi])
            part = distance_transform_sq(slab, vox, device=device, rows=(z0 - lo, z1 - lo))
            assert part.shape == (z1 - z0, *f.shape[1:])
            np.testing.assert_array_equal(part.numpy(), whole[z0:z1])
            np.testing.assert_array_equal(part.numpy(), ours(slab, vox, device)[z0 - lo : z1 - lo])
    # the features' planes count even where no distance is asked: a point below the rows
    point = single_point((20, 5, 6), (2, 1, 1))
    got = distance_transform_sq(point, 1.0, device=device, rows=(10, 12)).numpy()
    np.testing.assert_array_equal(got, exact_sq(point, 1.0)[10:12].astype(np.float32))
    d = distance_transform(point, 1.0, device=device, rows=(19, 20))
    np.testing.assert_allclose(d, np.sqrt(exact_sq(point, 1.0)[19:20]), rtol=1e-7)


@pytest.mark.parametrize("rows", [(-1, 3), (2, 1), (0, 9)])
def test_bad_rows(rows):
    with pytest.raises(ValueError, match="rows") as info:
        distance_transform_sq(np.zeros((8, 3, 4), dtype=np.uint8), 1.0, rows=rows)
    assert "\n" not in str(info.value)


def test_cpu_threads_do_not_change_values(monkeypatch):
    f = random_mask((11, 13, 17), 0.02, 9)
    vox = (0.7, 0.5, 0.3)
    results = []
    for threads in (1, 2, 3, 7):
        monkeypatch.setattr(dist_mod, "_cpu_threads", lambda lines, t=threads: min(t, lines))
        results.append(ours(f, vox, "cpu"))
    for r in results[1:]:
        np.testing.assert_array_equal(r, results[0])


def test_per_line_launches_on_cpu(monkeypatch):
    """The CUDA launch layout (one thread per line, chunks sharing a scratch), run on the CPU."""
    f = random_mask((11, 13, 17), 0.02, 10)
    vox = (0.7, 0.5, 0.3)
    ref = ours(f, vox, "cpu")

    def per_line(kernel, head, out, *, lines, n, dev):
        dist_mod._launch_per_line(kernel, head, out, lines=lines, n=n, dev=dev, chunk=23)

    monkeypatch.setattr(dist_mod, "_run_lines", per_line)
    np.testing.assert_array_equal(ours(f, vox, "cpu"), ref)


def test_device_matches_cpu_bitwise(device):
    f = random_mask((17, 19, 23), 0.01, 12)
    vox = (0.7, 0.5, 0.3)
    np.testing.assert_array_equal(ours(f, vox, device), ours(f, vox, "cpu"))


# --- array types, out, the NumPy wrapper ---------------------------------------------------


def test_warp_array_input_and_out(device):
    wp = warp()
    f = CASES["random 5%"]
    vox = (0.7, 0.5, 0.3)
    ref = ours(f, vox, "cpu")
    for arr in (
        wp.array(f.astype(np.uint8) * 255, dtype=wp.uint8, device=device),
        wp.array(f, dtype=wp.bool, device=device),
    ):
        res = distance_transform_sq(arr, vox)
        assert isinstance(res, wp.array) and str(res.device) == str(arr.device)
        np.testing.assert_array_equal(res.numpy(), ref)
    out = wp.zeros(f.shape, dtype=wp.float32, device=device)
    res = distance_transform_sq(f, vox, out=out, device=device)
    assert res is out
    np.testing.assert_array_equal(out.numpy(), ref)


def test_distance_transform_numpy(device):
    f = CASES["sphere shell"]
    vox = (0.7, 0.5, 0.3)
    d = distance_transform(f, vox, device=device)
    assert isinstance(d, np.ndarray) and d.dtype == np.float32 and d.shape == f.shape
    np.testing.assert_allclose(d, ndimage.distance_transform_edt(~f, sampling=vox), rtol=1e-6)


@pytest.mark.parametrize(
    ("features", "vox", "match"),
    [
        (np.zeros((4, 5), dtype=np.uint8), 1.0, "3-D"),
        (np.zeros((2, 3, 4, 5), dtype=np.uint8), 1.0, "3-D"),
        (np.zeros((3, 4, 5), dtype=np.float32), 1.0, "uint8 or bool"),
        (np.zeros((3, 4, 5), dtype=np.int32), 1.0, "uint8 or bool"),
        (np.zeros((3, 4, 5), dtype=np.uint8), 0.0, "positive"),
        (np.zeros((3, 4, 5), dtype=np.uint8), (1.0, -0.5, 1.0), "positive"),
        (np.zeros((3, 4, 5), dtype=np.uint8), (1.0, float("nan"), 1.0), "positive"),
        (np.zeros((3, 4, 5), dtype=np.uint8), (1.0, 1.0), "three"),
    ],
)
def test_bad_input(features, vox, match):
    with pytest.raises(ValueError, match=match) as info:
        distance_transform_sq(features, vox)
    assert "\n" not in str(info.value)


def test_bad_warp_input_and_out():
    wp = warp()
    with pytest.raises(ValueError, match="uint8 or bool"):
        distance_transform_sq(wp.zeros((2, 3, 4), dtype=wp.float32, device="cpu"), 1.0)
    with pytest.raises(ValueError, match="3-D"):
        distance_transform_sq(wp.zeros((2, 3), dtype=wp.uint8, device="cpu"), 1.0)
    f = np.zeros((2, 3, 4), dtype=np.uint8)
    with pytest.raises(ValueError, match="out must be"):
        distance_transform_sq(f, 1.0, out=wp.zeros((2, 3, 5), dtype=wp.float32, device="cpu"))
    with pytest.raises(ValueError, match="out must be"):
        distance_transform_sq(f, 1.0, out=np.zeros((2, 3, 4), dtype=np.float32))
