"""Kernels of the image analysis against NumPy / SciPy references, on every device."""

import itertools

import numpy as np
import pytest
from scipy import ndimage

from scaffold.imaging.morphometry import local_thickness
from scaffold.imaging.porosity_map import porosity_map, window_fraction


def _blobs(shape, seed, fraction=0.5, sigma=2.0):
    rng = np.random.default_rng(seed)
    field = ndimage.gaussian_filter(rng.standard_normal(shape), sigma)
    return field > np.quantile(field, 1 - fraction)


def _box_reference(phase, roi, half):
    kernel = np.ones(tuple(2 * h + 1 for h in half))
    hits = ndimage.correlate((phase & roi).astype(float), kernel, mode="constant")
    valid = ndimage.correlate(roi.astype(float), kernel, mode="constant")
    return np.where(roi, hits / np.where(valid > 0, valid, 1), np.nan)


@pytest.mark.parametrize("half", [(0, 0, 0), (1, 2, 3), (4, 0, 1), (9, 9, 9)])
def test_window_fraction_matches_scipy_box_filter(device, half):
    phase = _blobs((13, 17, 11), 1)
    roi = _blobs((13, 17, 11), 2, fraction=0.8, sigma=1.0)
    got = window_fraction(phase, half, roi=roi, device=device)
    want = _box_reference(phase, roi, half)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[roi], want[roi], atol=1e-6)


def test_porosity_map_window_and_planar_maps(device):
    bone = _blobs((9, 20, 24), 3, fraction=0.3)
    vox = (0.2, 0.1, 0.05)
    pm = porosity_map(bone, vox, window_mm=0.5, device=device)
    half = (1, 2, 5)  # round(0.5 / (2 h)) per axis
    used = [(2 * h + 1) * v for h, v in zip(half, vox, strict=True)]
    np.testing.assert_allclose(pm.window_mm, used)
    np.testing.assert_allclose(
        pm.porosity, _box_reference(~bone, np.ones_like(bone), half), atol=1e-6
    )
    flat = porosity_map(bone, vox, window_mm=0.5, planar=True, device=device)
    np.testing.assert_allclose(
        flat.porosity, _box_reference(~bone, np.ones_like(bone), (0, 2, 5)), atol=1e-6
    )
    # a uniform window as large as the volume gives the global porosity at the centre
    big = porosity_map(bone, vox, window_mm=100.0, device=device)
    np.testing.assert_allclose(big.porosity[4, 10, 12], 1 - bone.mean(), atol=1e-6)


def _brute_thickness(phase, vox):
    """Every voxel's own sphere painted (the definition), NumPy only."""
    dist = ndimage.distance_transform_edt(phase, sampling=vox)
    out = np.zeros(phase.shape)
    grid = np.indices(phase.shape).reshape(3, -1).T * np.asarray(vox)
    for c in np.argwhere(phase):
        r = dist[tuple(c)]
        d2 = ((grid - c * np.asarray(vox)) ** 2).sum(axis=1)
        inside = (d2 < r * r * (1 - 1e-5)).reshape(phase.shape)  # strictly closer than r
        out[inside] = np.maximum(out[inside], r)
    return 2 * out


@pytest.mark.parametrize(("seed", "vox"), [(4, (1.0, 1.0, 1.0)), (5, (0.5, 0.3, 0.4))])
def test_local_thickness_equals_painting_every_sphere(device, seed, vox):
    phase = _blobs((12, 14, 13), seed, fraction=0.45, sigma=1.5)
    # the reference treats only in-volume voxels as the other phase, like local_thickness
    got = local_thickness(phase, vox, device=device)
    want = _brute_thickness(phase, vox)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_both_painting_kernels_agree(device):
    """The parallel (atomic) and the sorted sequential painters give the same map."""
    from kernels.imaging import paint_spheres, paint_spheres_sorted
    from scaffold.imaging.morphometry import paint_free_blocks
    from scaffold.runtime.device import warp

    wp = warp()
    rng = np.random.default_rng(7)
    shape = (15, 16, 17)
    centres = rng.integers(0, 15, size=(60, 3)).astype(np.int32)
    radii = rng.uniform(0.5, 6.0, size=60).astype(np.float32)
    spacing = wp.vec3(1.0, 0.7, 1.3)
    a = wp.zeros(shape, dtype=float, device=device)
    wp.launch(
        paint_spheres,
        dim=60,
        inputs=[
            wp.array(centres, dtype=wp.vec3i, device=device),
            wp.array(radii, dtype=float, device=device),
            spacing,
        ],
        outputs=[a],
        device=device,
    )
    order = np.argsort(-radii)
    # every voxel but a few is to paint: the painter leaves the others at 0
    target = rng.random(shape) < 0.9
    free, links = paint_free_blocks(target)
    b = wp.zeros(shape, dtype=float, device="cpu")
    wp.launch(
        paint_spheres_sorted,
        dim=1,
        inputs=[
            wp.array(centres[order], dtype=wp.vec3i, device="cpu"),
            wp.array(radii[order], dtype=float, device="cpu"),
            spacing,
            0,
            shape[0] - 1,
            free,
            links,
        ],
        outputs=[b],
        device="cpu",
    )
    # NumPy reference
    ref = np.zeros(shape)
    grid = np.indices(shape).reshape(3, -1).T * np.array([1.0, 0.7, 1.3])
    for c, r in zip(centres, radii, strict=True):
        d2 = ((grid - c * np.array([1.0, 0.7, 1.3])) ** 2).sum(axis=1).reshape(shape)
        ref = np.where(d2 < r * r * (1 - 1e-5), np.maximum(ref, r), ref)
    np.testing.assert_allclose(a.numpy(), ref, rtol=1e-6)
    np.testing.assert_array_equal(b.numpy(), np.where(target, ref, 0.0).astype(np.float32))


def test_level_painter_equals_brute_force(device):
    """The GPU painter (one launch per distinct radius, its spheres in parallel) gives the
    brute-force maximum on the target voxels, with many spheres sharing each radius."""
    from scaffold.imaging.morphometry import _largest_first, _paint_levels
    from scaffold.runtime.device import warp

    wp = warp()
    rng = np.random.default_rng(11)
    shape = (18, 13, 21)
    vox = (1.0, 0.7, 1.3)
    centres = rng.integers(0, 13, size=(300, 3)).astype(np.int32)
    radii = rng.choice([1.5, 2.0, 3.25, 4.0, 5.5], size=300).astype(np.float32)
    target = rng.random(shape) < 0.8
    got = wp.zeros(shape, dtype=float, device=device)
    _paint_levels(*_largest_first(centres, radii), target, vox, got)
    ref = np.zeros(shape, dtype=np.float32)
    grid = np.indices(shape).reshape(3, -1).T * np.array(vox)
    for c, r in zip(centres, radii, strict=True):
        d2 = ((grid - c * np.array(vox)) ** 2).sum(axis=1).reshape(shape)
        ref = np.where(d2 < float(r) ** 2 * (1 - 1e-5), np.maximum(ref, r), ref)
    np.testing.assert_array_equal(got.numpy(), np.where(target, ref, 0.0))


def test_ball_reach_table_matches_direct_maximum():
    from scaffold.imaging.morphometry import ball_reach_table

    vox = np.array([0.5, 0.3, 0.4])
    keys, reach = ball_reach_table(2.0, vox, hood=2)
    pts = np.array(list(itertools.product(range(-8, 9), repeat=3))) * vox
    k2 = (pts**2).sum(axis=1)
    for j in (0, 5, len(keys) // 2, len(keys) - 1):
        ball = pts[k2 <= keys[j] * (1 + 1e-6)]
        col = 0
        for a, b, c in itertools.product(range(3), repeat=3):
            if a or b or c:
                o = np.array([a, b, c]) * vox
                want = ((ball**2).sum(axis=1) - 2 * ball @ o).max()
                assert reach[j, col] == pytest.approx(want, rel=1e-5, abs=1e-6)
                col += 1


def test_slab_threads_paint_the_same_map(monkeypatch):
    """Two z-slabs painted concurrently give the map of one sequential pass."""
    from scaffold.imaging import morphometry

    phase = _blobs((70, 24, 26), 9, fraction=0.6, sigma=2.5)
    vox = (0.4, 0.3, 0.3)
    monkeypatch.setattr(morphometry, "PAINT_THREADS", 2)
    two = local_thickness(phase, vox)
    monkeypatch.setattr(morphometry, "PAINT_THREADS", 1)
    one = local_thickness(phase, vox)
    np.testing.assert_array_equal(two, one)
    sub = phase[:, :12, :12]
    np.testing.assert_allclose(local_thickness(sub, vox), _brute_thickness(sub, vox), rtol=1e-5)


def test_porosity_window_splits_give_one_launchs_fractions(monkeypatch):
    """The porosity map's box sums and fractions, split over 1, 2 or 5 CPU threads (z- and
    y-ranges), equal a brute-force window count (NaN outside the ROI)."""
    import scaffold.runtime.device as D
    from scaffold.imaging.porosity_map import window_fraction

    rng = np.random.default_rng(11)
    m = rng.random((7, 13, 9)) > 0.45
    roi = rng.random(m.shape) > 0.15
    half = (1, 2, 3)
    want = np.full(m.shape, np.nan, np.float32)
    for z, y, x in zip(*np.nonzero(roi), strict=True):
        box = tuple(slice(max(c - h, 0), c + h + 1) for c, h in zip((z, y, x), half, strict=True))
        want[z, y, x] = np.float32(np.count_nonzero(m[box] & roi[box])) / np.float32(
            np.count_nonzero(roi[box])
        )
    for threads in (1, 2, 5):
        monkeypatch.setattr(D, "usable_cores", lambda threads=threads: threads)
        got = window_fraction(m, half, roi=roi)
        np.testing.assert_array_equal(got, want)
        plain = window_fraction(m, half)
        np.testing.assert_allclose(plain[roi], window_fraction(m, half, roi=np.ones_like(m))[roi])
