"""Morphometry against phantoms with known answers, and the shrew scan's measured values."""

import numpy as np
import pytest

from scaffold.imaging import morphometry as M

N = 36


def plates(t, *, period=None, n=N):
    """Plates normal to z, ``t`` voxels thick, every ``period`` voxels (one plate if None)."""
    m = np.zeros((n, n, n), dtype=bool)
    if period is None:
        m[10 : 10 + t] = True
    else:
        for z0 in range(2, n - t, period):
            m[z0 : z0 + t] = True
    return m


def ball(radius, n=None):
    n = n or 2 * int(radius) + 5
    c = n // 2
    z, y, x = np.indices((n, n, n)) - c
    return z**2 + y**2 + x**2 <= radius**2


@pytest.mark.parametrize("t", [1, 2, 3, 4, 5, 6, 7, 8])
def test_plate_thickness_and_surface(device, t):
    m = plates(t)
    th = M.local_thickness(m, 1.0, device=device)
    # H&R local thickness on voxels: exact for even t, one voxel over for odd t (the centre
    # voxel is (t + 1) / 2 voxels from the pore voxels on both sides)
    want = t if t % 2 == 0 else t + 1
    np.testing.assert_allclose(th[m], want, rtol=1e-6)
    assert np.all(th[~m] == 0)
    bs, bv = M.bone_surface(m, 1.0)
    assert bs / bv == pytest.approx(2.0 / t, rel=1e-9)
    assert M.bone_volume_fraction(m) == t / N


def test_plates_in_millimetres_with_anisotropic_voxels():
    m = plates(4, period=10)
    vox = (0.05, 0.02, 0.03)  # z y x, mm
    th = M.local_thickness(m, vox)
    np.testing.assert_allclose(th[m], 4 * 0.05, rtol=1e-6)
    bs, bv = M.bone_surface(m, vox)
    assert bs / bv == pytest.approx(2.0 / (4 * 0.05), rel=1e-6)  # float32 vertices
    # the pores between the plates are 6 voxels (0.30 mm) wide
    sp = M.local_thickness(~m, vox)
    inner = np.zeros_like(m)
    inner[6:12] = inner[16:22] = True  # the pores between two plates (z 2-5, 12-15, 22-25)
    np.testing.assert_allclose(sp[inner], 6 * 0.05, rtol=1e-6)
    da = M.degree_of_anisotropy(m, vox)
    assert da["da"] == pytest.approx(1.0, abs=1e-9)
    # the longest intercepts (main direction) run in the plates' plane, normal to z
    assert abs(da["main_direction_zyx"][0]) == pytest.approx(0.0, abs=1e-9)
    # MIL along z: each z line is 35 steps of 0.05 mm and crosses 3 plates (6 interfaces)
    dirs = map(tuple, np.round(da["mil_mm"]["directions_zyx"], 6))
    mil = dict(zip(dirs, da["mil_mm"]["values"], strict=True))
    assert mil[(1.0, 0.0, 0.0)] == pytest.approx(35 * 0.05 / 6, rel=1e-12)
    assert mil[(0.0, 1.0, 0.0)] is None  # no interface along y


@pytest.mark.parametrize("radius", [4, 8, 12])
def test_rod_and_sphere_thickness_within_one_voxel(radius):
    n = 2 * radius + 5
    disc = ball(radius, n)[n // 2]
    rod = np.repeat(disc[None], 20, axis=0)  # a rod along z through the whole volume
    th = M.local_thickness(rod, 1.0)
    assert abs(th[rod].max() - 2 * radius) <= 1.0
    # the mean over the rod's cross-section: the rim is thinner only by voxel steps
    assert abs(th[rod].mean() - 2 * radius) <= 1.0 + 0.15 * radius
    b = ball(radius)
    tb = M.local_thickness(b, 1.0)
    # the central sphere covers the whole ball: uniform, diameter within one voxel of 2r
    assert np.ptp(tb[b]) == pytest.approx(0.0, abs=1e-5)
    assert abs(tb[b].mean() - 2 * radius) <= 1.0
    bs, bv = M.bone_surface(b, 1.0)
    # marching cubes on a binary image overestimates curved surfaces by up to ~10 %
    assert bs == pytest.approx(4 * np.pi * radius**2, rel=0.12)


def test_box_frame_euler_number_and_connectivity_density():
    f = np.zeros((12, 12, 12), dtype=bool)
    f[1:11, 1:11, 1:11] = True
    f[2:10, 2:10, 1:11] = False
    f[2:10, 1:11, 2:10] = False
    f[1:11, 2:10, 2:10] = False
    # a one-voxel frame: 8 corners, 12 edges, chi = V - E = -4
    assert M.euler_number(f) == -4
    assert M.bone_components(f) == 1
    # five independent loops: Conn.D = (1 - chi) / TV
    assert (1 - M.euler_number(f)) == 5


def test_euler_of_simple_shapes_and_pore_connectivity():
    hollow = ball(6)
    hollow &= ~ball(3, hollow.shape[0])  # a shell around a closed cavity
    assert M.euler_number(hollow) == 2  # sphere surface: chi = 2
    pc = M.pore_connectivity(hollow)
    cavity = int((ball(3, hollow.shape[0])).sum())
    total = int((~hollow).sum())
    assert pc["closed_pores"] == 1
    assert pc["interconnectivity"] == pytest.approx((total - cavity) / total)
    # a torus: chi = 0
    n = 30
    z, y, x = np.indices((n, n, n)) - n // 2
    torus = (np.hypot(y, x) - 8) ** 2 + z**2 <= 3**2
    assert M.euler_number(torus) == 0


def test_isotropic_structure_has_low_anisotropy():
    # three orthogonal families of identical rods (cubic symmetry): the fabric tensor is
    # isotropic, DA = 0
    n = 40
    m = np.zeros((n, n, n), dtype=bool)
    for a in range(2, n, 10):
        for b in range(2, n, 10):
            m[:, a : a + 3, b : b + 3] = True
            m[a : a + 3, :, b : b + 3] = True
            m[a : a + 3, b : b + 3, :] = True
    da = M.degree_of_anisotropy(m, 1.0)
    assert da["da"] == pytest.approx(0.0, abs=1e-9)


def test_mtpt_of_rings_and_tn_of_discs():
    # Shi et al. eq. 1: for a ring S / C = (D - d) / 2
    n = 201
    y, x = np.indices((n, n)) - n // 2
    r = np.hypot(y, x)
    ring = (r <= 80) & (r > 50)
    area, perim, mt = M.slice_mtpt(ring, (0.01, 0.01))
    assert area == pytest.approx(np.pi * (80**2 - 50**2) * 1e-4, rel=0.01)
    assert perim == pytest.approx(2 * np.pi * (80 + 50) * 0.01, rel=0.01)
    # anisotropic pixels: the marching-squares contour, a few % long on a staircase
    _, perim2, _ = M.slice_mtpt(ring, (0.01, 0.011))
    assert perim2 == pytest.approx(perim * 1.05, rel=0.06)
    assert mt == pytest.approx((80 - 50) / 2 * 0.01, rel=0.02)
    # TN: three discs; their centroids in mm (origin + index * voxel)
    img = np.zeros((2, 60, 80), dtype=bool)
    centres = [(10, 12), (30, 50), (45, 20)]
    for cy, cx in centres:
        img[:, :, :] |= (
            (np.indices((60, 80))[0] - cy) ** 2 + (np.indices((60, 80))[1] - cx) ** 2 <= 16
        )[None]
    tn = M.trabecular_number(img, (0.5, 0.1, 0.2), origin_mm=(1.0, 2.0, 3.0))
    assert tn["per_slice"] == [3, 3]
    got = sorted(tuple(np.round(c, 6)) for c in tn["centroids_mm"] if c[0] == 1.0)
    want = sorted((1.0, 2.0 + cy * 0.1, 3.0 + cx * 0.2) for cy, cx in centres)
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_roi_restricts_every_measure():
    m = plates(4, period=10)
    roi = np.zeros_like(m)
    roi[:, :, : N // 2] = True
    assert M.bone_volume_fraction(m, roi=roi) == pytest.approx(M.bone_volume_fraction(m))
    bs, bv = M.bone_surface(m, 1.0, roi=roi)
    assert bs / bv == pytest.approx(0.5, rel=1e-9)  # cut faces at the ROI edge are not surface
    th = M.local_thickness(m, 1.0, roi=roi)
    assert np.all(th[~roi] == 0)
    np.testing.assert_allclose(th[m & roi], 4.0)


def test_three_d_measures_refuse_a_single_slice():
    m = np.zeros((1, 10, 10), dtype=bool)
    m[0, 3:6] = True
    with pytest.raises(ValueError, match="needs a 3-D volume"):
        M.euler_number(m)
    with pytest.raises(ValueError, match="needs a 3-D volume"):
        M.degree_of_anisotropy(m, 1.0)


@pytest.fixture(scope="module")
def shrew():
    from importlib.resources import files

    from scaffold.io.images import load_volume

    v = load_volume(files("scaffold") / "data/shrew/shrew_trabecular_4.1um.tif")
    return v, v.data > 127


def test_shrew_topology_matches_measured_values(shrew):
    """../shared/data/README.md: BV/TV 0.2935, Euler -19 (26-conn.), one component."""
    v, m = shrew
    assert v.voxel_size_mm == pytest.approx((0.0041,) * 3)
    assert M.bone_volume_fraction(m) == pytest.approx(0.2935, abs=5e-5)
    assert M.euler_number(m) == -19
    assert M.bone_components(m) == 1


def test_slab_measures_equal_slice_by_slice_and_scikit_image():
    """MTPT, perimeters and TN regions of a whole slab at once: the per-slice answers, and
    scikit-image's Crofton perimeter and region centroids."""
    from scipy import ndimage
    from skimage.measure import label, perimeter_crofton, regionprops

    rng = np.random.default_rng(3)
    m = ndimage.gaussian_filter(rng.random((9, 40, 37)), 1.5) > 0.5
    m[3] = False  # a slice without bone
    got = M.slab_perimeters(m, (0.01, 0.01))
    want = [perimeter_crofton(np.pad(s, 1), directions=4) * 0.01 for s in m]
    np.testing.assert_array_equal(got, want)
    for pixel in ((0.01, 0.01), (0.01, 0.013)):
        per = [M.slice_mtpt(s, pixel)[2] for s in m]
        np.testing.assert_array_equal(M.slab_mtpt(m, pixel), per)
    vox, origin = (0.02, 0.01, 0.015), (1.0, 2.0, 3.0)
    counts, cents = M.slab_regions(m, 5, vox, origin_mm=origin)
    for z in range(m.shape[0]):
        regions = regionprops(label(m[z], connectivity=2))
        assert counts[z] == len(regions)
    want = [
        [origin[0] + (z + 5) * vox[0], *(np.array(origin[1:]) + np.array(r.centroid) * vox[1:])]
        for z in range(m.shape[0])
        for r in regionprops(label(m[z], connectivity=2))
    ]
    np.testing.assert_allclose(cents, want, rtol=1e-12)
