"""Segmentation, GLCM texture (IBSI phantom), quantisation, profiles and the Bezier fit."""

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from scaffold.imaging.profiles import fit_bezier, mean_profiles, quantize
from scaffold.imaging.segment import (
    check_threshold,
    hu_threshold_note,
    segment,
    threshold_from_histogram,
    threshold_histogram,
)
from scaffold.imaging.texture import glcm_features, glcm_matrices

DATA = Path(__file__).parent / "data"


def blurred_ball(radius=9.0, n=40, sigma=1.5, bone=1000.0, marrow=0.0, noise=0.0, seed=0):
    """A bright ball in a dark box, blurred like a scanner's point-spread function."""
    z, y, x = np.indices((n, n, n)) - (n - 1) / 2
    # supersampled occupancy, so the true volume is known
    truth = (z**2 + y**2 + x**2) <= radius**2
    img = np.where(truth, bone, marrow).astype(np.float32)
    img = ndimage.gaussian_filter(img, sigma)
    if noise:
        img += np.random.default_rng(seed).normal(0, noise, img.shape).astype(np.float32)
    return img, truth


@pytest.mark.parametrize(("sigma", "thick", "period"), [(1.5, 6, 30), (1.0, 8, 40), (1.2, 5, 25)])
def test_gradient_threshold_finds_the_partial_volume_midpoint(sigma, thick, period):
    """Shi et al. II: the boundary where the gradient magnitude peaks, half-way between phases."""
    truth = np.zeros((60, 40, 40), dtype=bool)
    for z0 in range(3, 60 - thick, period):
        truth[z0 : z0 + thick] = True
    img = ndimage.gaussian_filter(np.where(truth, 1000.0, 0.0).astype(np.float32), sigma)
    img += np.random.default_rng(0).normal(0, 20, img.shape).astype(np.float32)
    seg = segment(img, threshold="gradient")
    assert seg.threshold == pytest.approx(500.0, abs=15.0)
    assert seg.mask.sum() == truth.sum()  # the plates' volume exactly
    # Otsu, pulled by the unequal phase fractions, lands elsewhere
    assert abs(segment(img, threshold="otsu").threshold - 500.0) > 50.0


def test_gradient_threshold_on_a_curved_boundary():
    img, _ = blurred_ball(noise=10.0)
    assert segment(img, threshold="gradient").threshold == pytest.approx(500.0, abs=40.0)


def test_threshold_choices_and_inversion():
    img, truth = blurred_ball(sigma=0.5)
    num = segment(img, threshold=500.0)
    np.testing.assert_array_equal(num.mask, img > 500.0)
    assert num.method == "number"
    assert segment(img, threshold="500").threshold == 500.0
    inv = segment(-img, threshold=-500.0, invert=True)
    np.testing.assert_array_equal(inv.mask, num.mask)
    # three classes: bone is the brightest class, above scikit-image's upper threshold
    from skimage.filters import threshold_multiotsu

    three = np.concatenate([img, img * 0.5 + 200.0], axis=0)
    seg = segment(three, threshold="multi-otsu:3")
    assert seg.threshold == pytest.approx(threshold_multiotsu(three, classes=3)[-1])
    assert seg.method == "multi-otsu:3"
    smooth = segment(img, threshold="otsu", smooth_sigma=1.0)
    assert smooth.smooth_sigma == 1.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"threshold": "bogus"}, "unknown threshold 'bogus'; valid: otsu, gradient"),
        ({"threshold": "multi-otsu:9"}, "K = 2..5"),
        ({"threshold": 1e9}, "segmentation is empty"),
        ({"threshold": -1e9}, "segmentation is all bone"),
        ({"threshold": 1e9}, r"threshold 1e\+09 is outside the image's grey range .* \(float32\)"),
        ({"threshold": -1e9, "invert": True}, r"segmentation is empty \(bone is at or below"),
        ({"threshold": 1e9, "invert": True}, "segmentation is all bone"),
        ({"smooth_sigma": -1}, "smooth_sigma must be >= 0"),
    ],
)
def test_segmentation_errors_say_what_is_wrong(kwargs, message):
    img, _ = blurred_ball(n=12, radius=3)
    with pytest.raises(ValueError, match=message):
        segment(img, **kwargs)


def test_constant_image_cannot_be_segmented():
    with pytest.raises(ValueError, match="single grey value"):
        segment(np.full((4, 5, 6), 7.0))
    with pytest.raises(ValueError, match=r"single grey value \(7\)"):
        segment(np.full((4, 5, 6), 7, dtype=np.uint8), threshold=7)


def test_bad_dtypes_and_grey_ranges_are_refused_in_one_line():
    img = np.zeros((3, 4, 5), dtype=bool)
    img[1] = True
    with pytest.raises(ValueError, match=r"^multi-otsu:3 needs at least 3 distinct grey values; "):
        segment(img, threshold="multi-otsu:3")
    assert segment(img, threshold="otsu").mask.sum() == 20  # Otsu on a boolean image is fine
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\)"):
        segment(img, threshold=1)
    with pytest.raises(ValueError, match="got dtype complex128"):
        segment(np.ones((2, 3, 3), dtype=complex))
    nan = np.arange(18, dtype=np.float32).reshape(2, 3, 3)
    nan[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="holds NaN or infinite values"):
        segment(nan)
    u8 = np.arange(60, dtype=np.uint8).reshape(3, 4, 5)
    with pytest.raises(ValueError, match=r"grey range 0 to 59 \(uint8\)"):
        segment(u8, threshold=300)
    # the same checks for a caller that streams the volume and knows only dtype and range
    assert check_threshold("otsu", dtype=np.uint16, value_range=(0, 4000)) == "otsu"
    with pytest.raises(ValueError, match="outside the image's grey range"):
        check_threshold(-1200, dtype=np.int16, value_range=(-1024, 3071))
    for message in (
        "a histogram needs B counts and B \\+ 1 edges",
        "needs the gradient magnitude of every voxel",
    ):
        with pytest.raises(ValueError, match=message):
            method = "gradient" if "gradient" in message else "otsu"
            edges = np.arange(4.0) if "gradient" in message else np.arange(3.0)
            threshold_from_histogram(method, np.ones(3, int), edges)


def streamed_histogram(img, roi, n_slabs=3):
    """Summed slab histograms of an image as segment() sees it (float32, ROI voxels)."""
    f = img.astype(np.float32)
    inside = f if roi is None else f[roi]
    value_range = (inside.min(), inside.max())
    total = None
    for z in np.array_split(np.arange(img.shape[0]), n_slabs):
        part = f[z] if roi is None else f[z][roi[z]]
        counts, edges = threshold_histogram(part, value_range=value_range)
        total = counts if total is None else total + counts
    return total, edges


def hu_phantom(fractions, values, n=(12, 30, 40), sigma=1.0, noise=30.0, seed=0):
    """Bands of tissues along x in HU (int16, like a CT export), blurred and noisy: the first
    ``fractions[0]`` of the columns take ``values[0]``, and so on."""
    rng = np.random.default_rng(seed)
    stops = np.round(np.cumsum(fractions) * n[2]).astype(int)
    labels = np.searchsorted(stops, np.arange(n[2]), side="right")
    img = np.broadcast_to(np.asarray(values, np.float32)[labels], n)
    img = ndimage.gaussian_filter(img, sigma)
    img += rng.normal(0, noise, img.shape).astype(np.float32)
    return np.round(img).astype(np.int16)


@pytest.mark.parametrize("method", ["otsu", "multi-otsu:3", "multi-otsu:4", 250.0])
@pytest.mark.parametrize("case", ["ball", "hu", "uint8", "roi"])
def test_threshold_from_streamed_histogram_equals_segment(case, method):
    roi = None
    if case == "ball":
        img, _ = blurred_ball(n=24, radius=6, noise=15.0)
    elif case == "hu":
        img = hu_phantom([0.4, 0.45, 0.15], [-1000.0, 40.0, 700.0])
    elif case == "uint8":
        rng = np.random.default_rng(2)
        img = ndimage.gaussian_filter(rng.integers(0, 256, size=(12, 30, 30)), 1.5)
        img = img.astype(np.uint8)
    else:
        img, _ = blurred_ball(n=24, radius=6, noise=15.0)
        roi = np.zeros(img.shape, bool)
        roi[3:20, 2:22, 4:23] = True
    if method == 250.0 and case == "uint8":
        method = 120.0
    counts, edges = streamed_histogram(img, roi)
    t = threshold_from_histogram(method, counts, edges)
    assert t == segment(img, threshold=method, roi=roi).threshold  # exactly


def test_hu_note_only_when_soft_tissue_was_called_bone():
    # air and bone: Otsu lands far below +150 HU, and rightly so: no note
    air_bone = hu_phantom([0.6, 0.4], [-1000.0, 1000.0])
    seg = segment(air_bone, threshold="otsu")
    assert seg.threshold < 150
    assert hu_threshold_note(*streamed_histogram(air_bone, None), seg.threshold) is None
    # air, soft tissue and bone: Otsu separates air from the rest, mostly soft tissue
    three = hu_phantom([0.4, 0.45, 0.15], [-1000.0, 40.0, 700.0], seed=1)
    seg = segment(three, threshold="otsu")
    note = hu_threshold_note(*streamed_histogram(three, None), seg.threshold)
    assert note is not None and "separates air from soft tissue" in note
    assert "soft-tissue band -200..+150 HU" in note
    # multi-Otsu's upper threshold lies between soft tissue and bone: no note
    seg3 = segment(three, threshold="multi-otsu:3")
    assert seg3.threshold > 150
    assert hu_threshold_note(*streamed_histogram(three, None), seg3.threshold) is None
    # any binning will do: one bin per HU from -1100 to 1200
    counts, edges = np.histogram(three, bins=np.arange(-1100, 1201))
    assert hu_threshold_note(counts, edges, seg.threshold) is not None
    # bone taken as the dark phase (value <= threshold): soft tissue below it makes the note
    counts, edges = np.array([10, 80, 10]), np.array([-1000.0, -150.0, 100.0, 1000.0])
    assert "at or below the threshold 200 HU" in hu_threshold_note(counts, edges, 200, True)
    assert hu_threshold_note(counts, edges, -400.0, inverted=True) is None
    # a bin's count is spread over its width: half of the middle bin lies above -25 HU
    assert hu_threshold_note(counts, edges, -25.0) is not None  # about 41 of 50 in soft tissue


def ibsi_phantom():
    d = np.load(DATA / "ibsi-phantom" / "phantom.npz")
    # stored in NIfTI order (x, y, z): a slice is image[:, :, z].T -> [z, y, x]
    return np.transpose(d["image"], (2, 1, 0)), np.transpose(d["mask"], (2, 1, 0)) > 0


def test_glcm_matches_ibsi_consensus_values():
    """IBSI digital phantom, 2-D averaged, d = 1, symmetric, mask applied (IBSI manual)."""
    img, mask = ibsi_phantom()
    g = glcm_features(img.astype(int), levels=int(img.max()) + 1, mask=mask)
    assert g["entropy"] == pytest.approx(2.05, abs=0.005)
    assert g["energy"] == pytest.approx(0.368, abs=0.0005)
    assert g["contrast"] == pytest.approx(5.28, abs=0.005)
    assert g["correlation"] == pytest.approx(-0.0121, abs=0.00005)
    assert len(g["per_slice"]["contrast"]) == img.shape[0]


def test_glcm_features_match_scikit_image_where_its_offsets_are_exact():
    """At d = 1 scikit-image's offsets are IBSI's (its 45 deg, measured towards +row, is the
    135 deg here, measured towards row 0 as IBSI draws it); at d = 2 only 0 and 90 deg are."""
    from skimage.feature import graycomatrix, graycoprops

    rng = np.random.default_rng(3)
    img = rng.integers(0, 6, size=(24, 30))
    p = glcm_matrices(img, levels=6, distances=(1,), angles=(0, 45, 90, 135))
    ref = graycomatrix(
        img.astype(np.uint8),
        [1],
        np.deg2rad([0, 135, 90, 45]),
        levels=6,
        symmetric=True,
        normed=True,
    )
    np.testing.assert_allclose(p, ref, atol=1e-12)
    g = glcm_features(img, levels=6, distances=(1,))
    np.testing.assert_allclose(g["contrast"], graycoprops(ref, "contrast").mean(), rtol=1e-12)
    np.testing.assert_allclose(g["energy"], (graycoprops(ref, "energy") ** 2).mean(), rtol=1e-12)
    np.testing.assert_allclose(g["correlation"], graycoprops(ref, "correlation").mean(), rtol=1e-10)
    ent = -(ref * np.log2(np.where(ref > 0, ref, 1))).sum(axis=(0, 1)).mean()
    np.testing.assert_allclose(g["entropy"], ent, rtol=1e-12)
    p2 = glcm_matrices(img, levels=6, distances=(2,), angles=(0, 90))
    ref2 = graycomatrix(img.astype(np.uint8), [2], np.deg2rad([0, 90]), 6, True, True)
    np.testing.assert_allclose(p2, ref2, atol=1e-12)


def test_glcm_rejects_bad_levels_and_distances():
    with pytest.raises(ValueError, match="grey levels must lie in 0..3"):
        glcm_features(np.arange(10).reshape(2, 5), levels=4)
    with pytest.raises(ValueError, match="distances must be integers >= 1"):
        glcm_features(np.zeros((3, 3), int), levels=2, distances=(0,))
    with pytest.raises(TypeError, match="integer grey levels"):
        glcm_features(np.zeros((3, 3)), levels=2)


def test_quantize_and_mean_profiles():
    img = np.linspace(0.0, 1.0, 17)[None, :].repeat(5, axis=0)
    q = quantize(img, 8)
    assert q.min() == 0 and q.max() == 7
    np.testing.assert_array_equal(q[0], np.minimum(np.floor(8 * np.linspace(0, 1, 17)), 7))
    rng = np.random.default_rng(1)
    a = rng.random((6, 9))
    px, py = mean_profiles(a)
    np.testing.assert_allclose(px, [a[:, k].mean() for k in range(9)])  # along x (columns)
    np.testing.assert_allclose(py, [a[j, :].mean() for j in range(6)])  # along y (rows)


def test_bezier_reproduces_linear_profiles_in_one_segment():
    # Bernstein polynomials reproduce linear functions: zero error, one segment
    p = 0.25 * np.arange(50) + 1.0
    fit = fit_bezier(p, initial_points=4, mse_threshold=1e-6)
    assert len(fit.segments) == 1 and fit.segments[0].mse == pytest.approx(0.0, abs=1e-20)
    np.testing.assert_allclose(fit.evaluate([0.0, 10.5, 49.0]), [1.0, 3.625, 13.25])


def test_bezier_segments_are_connected_and_respect_the_threshold():
    x = np.arange(120)
    p = np.where(x < 60, 1.0, 5.0) + 0.3 * np.sin(x / 5.0)
    e = 0.02
    fit = fit_bezier(p, initial_points=5, mse_threshold=e)
    segs = fit.segments
    assert segs[0].start == 0 and segs[-1].stop == 119
    for a, b in zip(segs, segs[1:], strict=False):
        assert a.stop == b.start  # consecutive segments share their end point
        # continuity: both curves pass through the shared sample
        assert a.evaluate(a.stop) == pytest.approx(p[a.stop])
        assert b.evaluate(b.start) == pytest.approx(p[b.start])
    for s in segs:
        # every grown segment stays under E_thr; only a first, 5-point one may exceed it
        assert s.mse < e or s.stop - s.start == 4
        # eq. 2, recomputed: curve at u_i = i / n against the control points
        n = s.stop - s.start
        from scipy.stats import binom

        u = np.arange(n + 1) / n
        curve = binom.pmf(np.arange(n + 1)[None, :], n, u[:, None]) @ p[s.start : s.stop + 1]
        assert s.mse == pytest.approx(np.mean((p[s.start : s.stop + 1] - curve) ** 2), rel=1e-9)
    # the step needs several segments, and the fit follows the data
    assert len(segs) >= 3
    t = np.linspace(0, 119, 500)
    assert np.abs(fit.evaluate(t) - np.interp(t, x, p)).max() < 1.5
    with pytest.raises(ValueError, match="positions must lie in 0..119"):
        fit.evaluate(130.0)


def test_bezier_rejects_bad_parameters():
    with pytest.raises(ValueError, match=r"initial_points \(s\) must be >= 2"):
        fit_bezier(np.ones(5), initial_points=1)
    with pytest.raises(ValueError, match=r"mse_threshold \(E_thr\) must be > 0"):
        fit_bezier(np.ones(5), mse_threshold=0)
