"""The porosity map's in-plane window on the CPU (NumPy prefix sums) against exact references."""

import numpy as np
import pytest
from scipy import ndimage

from scaffold.imaging.porosity_map import porosity_map, window_fraction


def _reference(phase, roi, half):
    """float32(hits) / float32(valid) from SciPy's box correlation (exact integer counts)."""
    kernel = np.ones(tuple(2 * h + 1 for h in half))
    inside = np.ones_like(phase) if roi is None else roi
    hits = ndimage.correlate((phase & inside).astype(float), kernel, mode="constant")
    valid = ndimage.correlate(inside.astype(float), kernel, mode="constant")
    out = np.full(phase.shape, np.nan, np.float32)
    keep = inside & (valid > 0)
    out[keep] = hits[keep].astype(np.float32) / valid[keep].astype(np.float32)
    return out


@pytest.mark.parametrize(
    ("shape", "half"),
    [
        ((3, 17, 11), (0, 2, 3)),
        ((2, 9, 8), (0, 0, 4)),
        ((4, 6, 5), (0, 9, 9)),
        ((1, 1, 7), (0, 1, 1)),
    ],
)
@pytest.mark.parametrize("with_roi", [True, False])
def test_planar_window_equals_exact_counts(shape, half, with_roi):
    rng = np.random.default_rng(sum(shape) + half[1])
    phase = rng.random(shape) > 0.4
    roi = rng.random(shape) > 0.2 if with_roi else None
    got = window_fraction(phase, half, roi=roi, device="cpu")
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got.view(np.uint32), _reference(phase, roi, half).view(np.uint32))


def test_planar_window_with_sums_past_16_bits():
    """Wide windows on tall planes: running sums above 65535 are held in 32 bits."""
    rng = np.random.default_rng(3)
    phase = rng.random((2, 300, 260)) > 0.5
    roi = rng.random(phase.shape) > 0.1
    half = (0, 40, 120)  # 300 rows x 241 columns: y running sums up to 72,300
    got = window_fraction(phase, half, roi=roi)
    np.testing.assert_array_equal(got.view(np.uint32), _reference(phase, roi, half).view(np.uint32))


def test_planar_window_equals_the_kernels(device):
    """The NumPy planar sums give the Warp kernels' floats. The kernels run on each plane
    alone with a z half-width of 1, which the plane's edge clips to the same window."""
    rng = np.random.default_rng(8)
    phase = ndimage.gaussian_filter(rng.standard_normal((4, 40, 36)), (0, 2, 2)) > 0.2
    roi = ndimage.binary_erosion(np.ones_like(phase), iterations=3)
    for inside in (roi, None):
        flat = window_fraction(phase, (0, 4, 5), roi=inside, device="cpu")
        for z in range(phase.shape[0]):
            one = window_fraction(
                phase[z : z + 1],
                (1, 4, 5),
                roi=None if inside is None else inside[z : z + 1],
                device=device,
            )
            np.testing.assert_array_equal(flat[z].view(np.uint32), one[0].view(np.uint32))


def test_planar_porosity_map_reports_its_window():
    bone = np.zeros((2, 30, 30), bool)
    bone[:, 10:20, 5:25] = True
    pm = porosity_map(bone, (0.3, 0.1, 0.05), window_mm=0.5, planar=True)
    np.testing.assert_allclose(pm.window_mm, (0.0, 0.5, 0.55))  # h = (0, 2, 5)
    np.testing.assert_array_equal(pm.porosity, _reference(~bone, None, (0, 2, 5)))


@pytest.mark.parametrize(
    ("shape", "half", "at"),
    [
        ((13, 17, 11), (2, 3, 1), (slice(1, 12, 4), slice(None, None, 4), slice(None, None, 4))),
        ((9, 8, 21), (4, 0, 6), (slice(None), slice(2, None, 3), slice(0, 21, 5))),
        ((6, 7, 5), (9, 9, 9), (slice(5, 6), slice(None, None, 2), slice(None))),
        ((8, 8, 8), (1, 1, 1), (slice(7, 3), slice(None), slice(None))),  # no slice kept
        ((5, 12, 10), (0, 2, 3), (slice(None), slice(None, None, 4), slice(1, None, 4))),
    ],
)
@pytest.mark.parametrize("roi_kind", ["none", "all", "random"])
def test_sampled_window_equals_exact_counts(shape, half, at, roi_kind):
    """``at`` gives the full map's floats at those samples (CPU NumPy sums), bit for bit."""
    rng = np.random.default_rng(sum(shape) + sum(half))
    phase = rng.random(shape) > 0.45
    roi = {"none": None, "all": np.ones(shape, bool), "random": rng.random(shape) > 0.25}[roi_kind]
    got = window_fraction(phase, half, roi=roi, device="cpu", at=at)
    want = _reference(phase, roi, half)[at]
    assert got.shape == want.shape and got.dtype == np.float32
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))


def test_sampled_window_equals_the_kernels(device):
    """The sampled NumPy sums give the Warp kernels' floats (3-D window, with and without ROI)."""
    rng = np.random.default_rng(11)
    phase = ndimage.gaussian_filter(rng.standard_normal((20, 24, 22)), 2) > 0.1
    roi = ndimage.binary_erosion(np.ones_like(phase), iterations=2)
    at = (slice(2, 20, 3), slice(None, None, 3), slice(1, None, 3))
    for inside in (roi, None):
        full = window_fraction(phase, (3, 4, 2), roi=inside, device=device)[at]
        got = window_fraction(phase, (3, 4, 2), roi=inside, device=device, at=at)
        np.testing.assert_array_equal(got.view(np.uint32), full.view(np.uint32))


def test_sampled_window_refuses_bad_samples():
    phase = np.zeros((4, 4, 4), bool)
    with pytest.raises(ValueError, match="three slices with positive steps"):
        window_fraction(phase, (1, 1, 1), at=(slice(None, None, -1), slice(None), slice(None)))
    with pytest.raises(ValueError, match="three slices"):
        window_fraction(phase, (1, 1, 1), at=(slice(None), slice(None)))
