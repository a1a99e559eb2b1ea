"""GLCM with IBSI offsets: the digital phantom's published values in all six aggregations, a
brute-force pair loop at distance >= 2, pyradiomics' matrices (where installed), the angles that
have a lattice direction, and slabs of slices that add up to the whole volume."""

from pathlib import Path

import numpy as np
import pytest

from scaffold.imaging.texture import (
    AGGREGATIONS,
    DIRECTIONS_3D,
    FEATURES,
    glcm_counts,
    glcm_features,
    glcm_features_from_counts,
    glcm_offsets,
    merge_glcm_counts,
    merge_glcm_features,
)

DATA = Path(__file__).parent / "data"

# IBSI reference manual, "Grey level co-occurrence based features", digital phantom rows of the
# benchmark tables (theibsi/ibsi-doc, docs/03_Image_features.rst; symmetric GLCM, Chebyshev
# distance 1, no discretisation). Values are published to three significant digits.
IBSI_PHANTOM = {
    # aggregation: (joint entropy TU9B, angular second moment 8ZQL, contrast ACUI, corr. NI2N)
    "2d-averaged": (2.05, 0.368, 5.28, -0.0121),
    "2d-slice-merged": (2.24, 0.352, 5.19, 0.0173),
    "2.5d-direction-merged": (2.48, 0.286, 5.39, 0.178),
    "2.5d-merged": (2.61, 0.277, 5.29, 0.182),
    "3d-averaged": (2.4, 0.303, 5.32, 0.157),
    "3d-merged": (2.57, 0.291, 5.12, 0.183),
}


def ibsi_phantom():
    d = np.load(DATA / "ibsi-phantom" / "phantom.npz")
    # stored in NIfTI order (x, y, z): a slice is image[:, :, z].T -> [z, y, x]
    return np.transpose(d["image"], (2, 1, 0)).astype(int), np.transpose(d["mask"], (2, 1, 0)) > 0


def half_unit(x, digits=3):
    """Half a unit in the last of ``digits`` significant digits of ``x`` (published rounding)."""
    return 0.5 * 10.0 ** (np.floor(np.log10(abs(x))) - digits + 1)


@pytest.mark.parametrize("aggregation", list(IBSI_PHANTOM))
def test_ibsi_phantom_in_every_aggregation(aggregation):
    img, mask = ibsi_phantom()
    g = glcm_features(img, levels=int(img.max()) + 1, mask=mask, aggregation=aggregation)
    for name, ref in zip(
        ("entropy", "energy", "contrast", "correlation"), IBSI_PHANTOM[aggregation], strict=True
    ):
        digits = 2 if ref == 2.4 else 3  # "2.4" is printed with two digits
        assert g[name] == pytest.approx(ref, abs=half_unit(ref, digits) + 1e-12), name
    assert g["aggregation_name"] == aggregation
    assert g["aggregation_ibsi"] == AGGREGATIONS[aggregation][1]


def brute_force_counts(img, mask, offset):
    """Symmetric co-occurrence counts by a plain loop over voxels (independent of the code)."""
    levels = int(img.max()) + 1
    m = np.zeros((levels, levels), dtype=np.int64)
    nz, ny, nx = img.shape
    dz, dy, dx = offset
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                z2, y2, x2 = z + dz, y + dy, x + dx
                if not (0 <= z2 < nz and 0 <= y2 < ny and 0 <= x2 < nx):
                    continue
                if mask[z, y, x] and mask[z2, y2, x2]:
                    m[img[z, y, x], img[z2, y2, x2]] += 1
                    m[img[z2, y2, x2], img[z, y, x]] += 1
    return m


def contrast_of(m):
    i, j = np.indices(m.shape)
    return float(((i - j) ** 2 * m).sum() / m.sum())


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("distance", [2, 3])
def test_contrast_at_distance_two_and_three_matches_a_pair_loop(seed, distance):
    rng = np.random.default_rng(seed)
    shape = (3, 11 + seed, 9)
    # smooth-ish texture, so that contrast grows with the distance (where the rounding showed)
    img = np.cumsum(rng.integers(-1, 2, size=shape), axis=2) % 6
    mask = rng.random(shape) > 0.2
    levels = 6
    g2 = glcm_counts(img, levels=levels, distances=(distance,), mask=mask)
    ref_2d = []
    for k, angle in enumerate((0, 45, 90, 135)):
        off = glcm_offsets(distances=(distance,), angles=(angle,))[1][0, 0]
        assert max(abs(off)) == distance  # Chebyshev distance d along the lattice direction
        for z in range(shape[0]):
            ref = brute_force_counts(img[z : z + 1], mask[z : z + 1], off)
            np.testing.assert_array_equal(g2.counts[z, 0, k], ref)
            ref_2d.append(contrast_of(ref))
    feats = glcm_features(img, levels=levels, distances=(distance,), mask=mask)
    per_slice = np.reshape(ref_2d, (4, shape[0])).mean(axis=0)
    np.testing.assert_allclose(feats["contrast"], per_slice.mean(), rtol=1e-12)
    g3 = glcm_counts(img, levels=levels, distances=(distance,), mask=mask, mode="3d")
    for k, unit in enumerate(DIRECTIONS_3D):
        ref = brute_force_counts(img, mask, [distance * c for c in unit])
        np.testing.assert_array_equal(g3.counts[0, k], ref)


def test_diagonals_at_distance_two_are_not_scikit_images_rounded_offsets():
    """scikit-image's 45-degree offset at d = 2 is (1, 1)-ish (round(2 sin 45) = 1)."""
    from skimage.feature import graycomatrix

    rng = np.random.default_rng(5)
    img = (np.cumsum(rng.integers(0, 2, size=(20, 24)), axis=1) // 2) % 8
    ours = glcm_features(img, levels=8, distances=(2,), angles=(45,))
    ref = brute_force_counts(img[None], np.ones((1, *img.shape), bool), (0, -2, 2))
    assert ours["contrast"] == pytest.approx(contrast_of(ref), rel=1e-12)
    assert ours["offsets_zyx"] == [[0, -2, 2]]
    rounded = graycomatrix(img.astype(np.uint8), [2], [np.deg2rad(135)], levels=8, symmetric=True)
    assert contrast_of(rounded[:, :, 0, 0]) < 0.9 * ours["contrast"]


@pytest.mark.parametrize(
    ("angles", "used"),
    [((0, 45, 90, 135), [0.0, 45.0, 90.0, 135.0]), ((180, -45, 270), [0.0, 135.0, 90.0])],
)
def test_angles_are_lattice_directions_mod_180_and_echoed(angles, used):
    g = glcm_features(np.arange(20).reshape(4, 5) % 3, levels=3, angles=angles)
    assert g["angles_deg"] == used
    assert len(g["offsets_zyx"]) == len(used)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"angles": (30,)}, r"GLCM angle 30 deg has no lattice direction; allowed: 0, 45, 90, 135"),
        ({"angles": (0, 22.5)}, r"angle 22.5 deg has no lattice direction"),
        ({"angles": (0, 180)}, r"name the 0 deg direction twice"),
        ({"angles": (float("nan"),)}, r"has no lattice direction"),
        ({"angles": ()}, r"at least one angle"),
        ({"aggregation": "3d-averaged", "angles": (0, 90)}, r"angles apply to 2-D only"),
        ({"aggregation": "3d"}, r"unknown GLCM aggregation '3d'; valid: 2d-averaged"),
        ({"distances": (1, 1)}, r"distances repeat"),
        ({"distances": (1.5,)}, r"integers >= 1"),
    ],
)
def test_glcm_refuses_what_has_no_lattice_meaning(kwargs, message):
    with pytest.raises(ValueError, match=message):
        glcm_features(np.zeros((4, 5), int), levels=2, **kwargs)


def slabs(nz, bounds):
    edges = [0, *bounds, nz]
    return list(zip(edges[:-1], edges[1:], strict=True))


@pytest.mark.parametrize("bounds", [[1], [2, 3], [1, 2, 3, 4, 5, 6], [4]])
@pytest.mark.parametrize("aggregation", list(AGGREGATIONS))
def test_slabs_of_slices_with_their_halo_give_the_whole_volume(bounds, aggregation):
    rng = np.random.default_rng(7)
    nz, levels, distances = 8, 5, (1, 2, 3)
    img = rng.integers(0, levels, size=(nz, 10, 9))
    mask = rng.random(img.shape) > 0.15
    mode = AGGREGATIONS[aggregation][0]
    whole = glcm_counts(img, levels=levels, distances=distances, mask=mask, mode=mode)
    parts = []
    for z0, z1 in slabs(nz, bounds):
        z2 = min(z1 + max(distances), nz)  # the slab's own slices + max(distances) after it
        parts.append(
            glcm_counts(
                img[z0:z2],
                levels=levels,
                distances=distances,
                mask=mask[z0:z2],
                mode=mode,
                halo=z2 - z1,
            )
        )
    merged = merge_glcm_counts(parts)
    np.testing.assert_array_equal(merged.counts, whole.counts)
    a = glcm_features_from_counts(merged, aggregation=aggregation)
    b = glcm_features(img, levels=levels, distances=distances, mask=mask, aggregation=aggregation)
    for f in FEATURES:
        assert a[f] == b[f]  # identical, not merely close
    assert a["per_slice"] == b["per_slice"]
    if mode == "3d":
        # without the halo the pairs that cross a seam are lost
        short = merge_glcm_counts(
            [
                glcm_counts(
                    img[z0:z1], levels=levels, distances=distances, mask=mask[z0:z1], mode=mode
                )
                for z0, z1 in slabs(nz, bounds)
            ]
        )
        assert short.counts.sum() < whole.counts.sum()


def test_counts_of_different_settings_do_not_merge():
    img = np.zeros((2, 4, 4), int)
    a = glcm_counts(img, levels=2)
    b = glcm_counts(img, levels=3)
    with pytest.raises(ValueError, match="GLCM counts to merge differ"):
        merge_glcm_counts([a, b])
    with pytest.raises(ValueError, match="needs 3D counts, got 2D counts"):
        glcm_features_from_counts(a, aggregation="3d-merged")
    with pytest.raises(ValueError, match="halo must be 0..1 slices"):
        glcm_counts(img, levels=2, halo=2)


def pyradiomics_counts(img, mask, distance, force2d):
    """pyradiomics' symmetric matrices, keyed by offset (z, y, x) (both signs)."""
    cmatrices = pytest.importorskip("radiomics").cMatrices
    levels = int(img.max()) + 1
    p, angles = cmatrices.calculate_glcm(
        (img + 1).astype(np.int32),  # pyradiomics' grey levels start at 1
        mask.astype(np.int32),
        np.array([distance]),
        levels,
        force2d,
        0,
    )
    p = p[0] + np.swapaxes(p[0], 0, 1)
    out = {}
    for k, a in enumerate(np.asarray(angles)):
        out[tuple(int(c) for c in a)] = p[:, :, k]
        out[tuple(-int(c) for c in a)] = p[:, :, k]
    return out


@pytest.mark.parametrize("distance", [1, 2])
@pytest.mark.parametrize("case", ["phantom", "random"])
def test_matrices_match_pyradiomics(case, distance):
    """pyradiomics' GLCM for each of IBSI's directions scaled by d (it also counts the other
    offsets on the Chebyshev shell at d >= 2, 8 in 2-D and 49 in 3-D, which IBSI does not)."""
    pytest.importorskip("radiomics")
    if case == "phantom":
        img, mask = ibsi_phantom()
        img = img - 1
    else:
        rng = np.random.default_rng(11)
        img = np.cumsum(rng.integers(0, 2, size=(6, 12, 13)), axis=2) % 7
        mask = rng.random(img.shape) > 0.1
    levels = int(img.max()) + 1
    ref2 = pyradiomics_counts(img, mask, distance, True)
    ours2 = glcm_counts(img, levels=levels, distances=(distance,), mask=mask)
    for k, off in enumerate(ours2.offsets_zyx[0]):
        np.testing.assert_array_equal(ours2.counts[:, 0, k].sum(axis=0), ref2[tuple(off)])
    ref3 = pyradiomics_counts(img, mask, distance, False)
    ours3 = glcm_counts(img, levels=levels, distances=(distance,), mask=mask, mode="3d")
    for k, off in enumerate(ours3.offsets_zyx[0]):
        np.testing.assert_array_equal(ours3.counts[0, k], ref3[tuple(off)])


@pytest.mark.parametrize(
    ("force2d", "aggregation"), [(True, "2.5d-direction-merged"), (False, "3d-averaged")]
)
def test_features_match_pyradiomics_at_distance_one(force2d, aggregation):
    """pyradiomics averages over its angles the features of matrices summed over the volume:
    IBSI's 2.5-D direction-merged (force2D) and 3-D averaged aggregations."""
    sitk = pytest.importorskip("SimpleITK")
    radiomics_glcm = pytest.importorskip("radiomics.glcm")
    rng = np.random.default_rng(4)
    img = np.cumsum(rng.integers(0, 2, size=(5, 14, 12)), axis=1) % 6
    mask = rng.random(img.shape) > 0.1
    calc = radiomics_glcm.RadiomicsGLCM(
        sitk.GetImageFromArray((img + 1).astype(np.float64)),
        sitk.GetImageFromArray(mask.astype(np.uint8)),
        binWidth=1,
        force2D=force2d,
        distances=[1],
        label=1,
    )
    calc.enableAllFeatures()
    ref = calc.execute()
    g = glcm_features(img, levels=6, mask=mask, aggregation=aggregation)
    names = {"contrast": "Contrast", "entropy": "JointEntropy", "energy": "JointEnergy"}
    names["correlation"] = "Correlation"
    for ours, theirs in names.items():
        assert g[ours] == pytest.approx(float(ref[theirs]), rel=1e-9), ours


@pytest.mark.parametrize("mode", ["2d", "3d"])
def test_counting_in_blocks_of_slices_changes_nothing(monkeypatch, mode):
    from scaffold.imaging import texture

    rng = np.random.default_rng(9)
    img = rng.integers(0, 4, size=(7, 6, 5))
    mask = rng.random(img.shape) > 0.2
    whole = glcm_counts(img, levels=4, distances=(1, 2), mask=mask, mode=mode, halo=1)
    monkeypatch.setattr(texture, "_BLOCK_VOXELS", 1)  # one slice per block
    blocked = glcm_counts(img, levels=4, distances=(1, 2), mask=mask, mode=mode, halo=1)
    np.testing.assert_array_equal(blocked.counts, whole.counts)


@pytest.mark.parametrize("aggregation", ["2d-averaged", "2d-slice-merged"])
def test_per_slice_results_of_slabs_merge_to_the_whole_volume(aggregation):
    rng = np.random.default_rng(8)
    img = rng.integers(0, 4, size=(9, 8, 7))
    mask = rng.random(img.shape) > 0.3
    mask[4] = False  # a slice without pairs: NaN, left out of the means
    kw = {"levels": 4, "distances": (1, 2), "aggregation": aggregation}
    whole = glcm_features(img, mask=mask, **kw)
    parts = [glcm_features(img[a:b], mask=mask[a:b], **kw) for a, b in slabs(9, [2, 3, 7])]
    merged = merge_glcm_features(parts)
    assert merged.keys() == whole.keys()
    for key, value in whole.items():
        if key == "per_slice":
            np.testing.assert_array_equal(
                [merged[key][f] for f in FEATURES], [value[f] for f in FEATURES]
            )
        else:
            assert merged[key] == value or (value != value and merged[key] != merged[key]), key
    with pytest.raises(ValueError, match="merge their counts with merge_glcm_counts"):
        merge_glcm_features([glcm_features(img, levels=4, aggregation="2.5d-merged")])


@pytest.mark.parametrize("mode", ["2d", "3d"])
def test_glcm_counts_are_a_brute_force_count_of_the_pairs(mode):
    """Every (source, source + offset) pair inside the volume and the mask, counted one by one
    in Python, and symmetrised: the counts the kernel gives, for two distances, a mask and a
    volume of several blocks' worth of slices."""
    import itertools

    from scaffold.imaging import texture
    from scaffold.imaging.texture import glcm_counts, glcm_offsets

    rng = np.random.default_rng(7)
    img = rng.integers(0, 5, (7, 9, 11))
    mask = rng.random(img.shape) > 0.2
    old = texture._BLOCK_VOXELS
    texture._BLOCK_VOXELS = 2 * 9 * 11  # blocks of two source slices
    try:
        got = glcm_counts(img, levels=5, distances=(1, 2), mask=mask, mode=mode).counts
    finally:
        texture._BLOCK_VOXELS = old
    _, offsets = glcm_offsets(distances=(1, 2), mode=mode)
    shape = (img.shape[0],) if mode == "2d" else ()
    want = np.zeros((*shape, *offsets.shape[:2], 5, 5), np.int64)
    for (di, row), z, y, x in itertools.product(enumerate(offsets), *map(range, img.shape)):
        for ai, (dz, dy, dx) in enumerate(row):
            a, b, c = z + dz, y + dy, x + dx
            if not (a < img.shape[0] and 0 <= b < img.shape[1] and 0 <= c < img.shape[2]):
                continue
            if mask[z, y, x] and mask[a, b, c]:
                at = (z, di, ai) if mode == "2d" else (di, ai)
                want[(*at, img[z, y, x], img[a, b, c])] += 1
                want[(*at, img[a, b, c], img[z, y, x])] += 1
    np.testing.assert_array_equal(got, want)
