"""Eq. (3), eq. (4), the reachable minimum, the grey-to-porosity mapping and Algorithm 2.

Expected values are worked by hand (written out in the comments), not by the code under test.
"""

import math

import numpy as np
import pytest

from scaffold.printer.spacing import (
    GreyToPorosity,
    cell_porosity,
    check_porosity,
    min_porosity,
    spacing_from_porosity,
    variational_spacing,
)


def test_eq3_hand_computed():
    # D = 0.25, theta = 90, p = 0.7: L = pi * 0.25 * (1 + 1) / (8 * 0.3) = 1.5707963 / 2.4
    assert spacing_from_porosity(0.7, diameter=0.25) == pytest.approx(0.6544985, rel=1e-6)
    # D = 0.4, theta = 60, p = 0.6: 1 + 1/sin 60 = 2.1547005;
    # L = pi * 0.4 * 2.1547005 / (8 * 0.4) = 2.7077 / 3.2 = 0.8461
    assert spacing_from_porosity(0.6, diameter=0.4, theta=60) == pytest.approx(0.846153, rel=1e-5)
    # vectorised
    np.testing.assert_allclose(
        spacing_from_porosity([0.5, 0.75], diameter=1.0), [math.pi / 2, math.pi], rtol=1e-12
    )


def test_eq4_hand_computed_and_inverse_of_eq3():
    # D = 0.25, Lx = 0.5, Ly = 1.0: p = 1 - pi * 0.25 * 1.5 / (8 * 0.5 * 1.0) = 1 - 1.1780972 / 4
    assert cell_porosity(0.5, 1.0, diameter=0.25) == pytest.approx(0.7054757, rel=1e-6)
    # equal spacings from eq. 3 give back the porosity, at any angle
    for theta in (90.0, 60.0, 45.0):
        for p in (0.4, 0.6, 0.85):
            spacing = spacing_from_porosity(p, diameter=0.3, theta=theta)
            assert cell_porosity(spacing, spacing, diameter=0.3, theta=theta) == pytest.approx(p)


def test_reachable_minimum_and_overlap_policy():
    assert min_porosity(theta=90) == pytest.approx(1 - math.pi / 4)  # 0.2146
    # theta = 30: 1 - pi * (1 + 2) / 8 < 0, so every porosity >= 0 is reachable
    assert min_porosity(theta=30) == 0.0
    # at the minimum the strands just touch: L = D
    assert spacing_from_porosity(1 - math.pi / 4, diameter=0.25) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="below 0.2146.*overlap"):
        spacing_from_porosity(0.15, diameter=0.25)
    with pytest.raises(ValueError, match="below 0.2146"):
        check_porosity(0.1)
    with pytest.warns(UserWarning, match="clamped 1 of 2"):
        out = check_porosity([0.1, 0.5], on_overlap="clamp")
    np.testing.assert_allclose(out, [1 - math.pi / 4, 0.5])
    with pytest.raises(ValueError, match="valid: raise, clamp"):
        check_porosity(0.5, on_overlap="ignore")
    with pytest.raises(ValueError, match="below 1"):
        spacing_from_porosity(1.0, diameter=0.25)
    with pytest.raises(ValueError, match="overlapping"):
        cell_porosity(0.2, 1.0, diameter=0.25)


def test_grey_to_porosity_mapping():
    m = GreyToPorosity(levels=8, porosity_min=0.3, porosity_max=0.9)
    assert m(0) == pytest.approx(0.9)  # level 0 = pore
    assert m(7) == pytest.approx(0.3)  # level l-1 = bone
    assert m(3.5) == pytest.approx(0.6)
    np.testing.assert_allclose(m([-2.0, 9.0]), [0.9, 0.3])  # overshoot clipped
    with pytest.raises(ValueError, match="levels"):
        GreyToPorosity(levels=1)
    with pytest.raises(ValueError, match="porosity range"):
        GreyToPorosity(porosity_min=0.8, porosity_max=0.5)


def test_algorithm2_step_profile():
    # D = 0.25, theta = 90: p = 0.5 -> L = pi*0.25*2/(8*0.5) = 0.3927; p = 0.8 -> 0.9817
    d = 0.25
    l1, l2 = math.pi * d * 2 / 4.0, math.pi * d * 2 / 1.6

    def porosity(x):
        return 0.5 if x < 2.0 else 0.8

    pos, spc = variational_spacing(porosity, start=0.0, stop=6.0, diameter=d)
    # strands at k * l1 while below 2 mm: 0, 0.3927, ..., 1.9635 (6 strands), then steps of l2
    n1 = int(math.floor(2.0 / l1)) + 1
    expected = [k * l1 for k in range(n1)]
    x = expected[-1] + l1
    while x <= 6.0:
        expected.append(x)
        x += l2
    np.testing.assert_allclose(pos, expected, rtol=1e-12)
    np.testing.assert_allclose(np.diff(pos), spc[:-1], rtol=1e-12)
    assert set(np.round(spc, 6)) == {round(l1, 6), round(l2, 6)}


def test_algorithm2_clamps_with_warning_or_refuses():
    with pytest.warns(UserWarning, match="clamped to it"):
        pos, spc = variational_spacing(lambda x: 0.1, start=0.0, stop=1.0, diameter=0.25)
    np.testing.assert_allclose(spc, 0.25)  # L = D: strands touch, never overlap
    np.testing.assert_allclose(pos, np.arange(5) * 0.25)
    with pytest.raises(ValueError, match="below 0.2146"):
        variational_spacing(lambda x: 0.1, start=0.0, stop=1.0, diameter=0.25, on_overlap="raise")


def _irls_reference(s, w, ia, ib, na, nb, k, lo, hi, u, v, iterations=30, inner=3):
    """fit_separable_density's IRLS written plainly: every gather and bin sum afresh, in the
    samples' own order (bincount adds each bin's samples in that order)."""
    target = s / k

    def objective(u, v):
        return float(np.sum(w * np.abs(k * (u[ia] + v[ib]) - s)))

    best = (objective(u, v), u.copy(), v.copy())
    eps = 1e-2 / k
    for _ in range(iterations):
        c = w / np.maximum(np.abs(u[ia] + v[ib] - target), eps)
        den_a, den_b = np.bincount(ia, c, na), np.bincount(ib, c, nb)
        for _ in range(inner):
            num = np.bincount(ia, c * (target - v[ib]), na)
            u[den_a > 0] = np.clip(num[den_a > 0] / den_a[den_a > 0], lo, hi)
            num = np.bincount(ib, c * (target - u[ia]), nb)
            v[den_b > 0] = np.clip(num[den_b > 0] / den_b[den_b > 0], lo, hi)
        obj = objective(u, v)
        if obj < best[0]:
            best = (obj, u.copy(), v.copy())
        if eps <= 1e-6 / k and obj > best[0] * (1 - 1e-9):
            break
        eps = max(0.5 * eps, 1e-6 / k)
    return best


@pytest.mark.parametrize("layout", ["rows", "columns", "diagonal", "empty bins"])
def test_separable_fit_equals_the_plain_irls(layout):
    """The fit (its bin sums over a second, interleaved order of the samples) returns the
    plain IRLS's densities and objective, floats equal, for bins along rows (sorted: one bin
    after another), columns, a diagonal, and with bins no sample falls in."""
    from scaffold.printer.spacing import fit_separable_density, solid_factor

    rng = np.random.default_rng(len(layout))
    ny, nx = 23, 31
    yy, xx = np.mgrid[:ny, :nx]
    keep = rng.random((ny, nx)) > 0.2
    a, b = {
        "rows": (xx, yy),
        "columns": (yy, xx),
        "diagonal": (xx + yy, xx - yy + ny),
        "empty bins": (2 * xx, 3 * yy),
    }[layout]
    ia, ib = a[keep].ravel(), b[keep].ravel()
    na, nb = int(ia.max()) + 2, int(ib.max()) + 1
    p = np.clip(0.3 + 0.4 * rng.random(ia.size), 0.05, 0.95)
    s, w = 1.0 - p, 1.0 / p
    k = solid_factor(diameter=0.25)
    lo, hi = 1 / 2.0, 1 / 0.25
    u0, v0 = rng.uniform(lo, hi, na), rng.uniform(lo, hi, nb)
    got = fit_separable_density(
        s, w, ia, ib, size=(na, nb), factor=k, density_range=(lo, hi), start=(u0, v0)
    )
    want = _irls_reference(s, w, ia, ib, na, nb, k, lo, hi, u0.copy(), v0.copy())
    assert got[2] == want[0]
    np.testing.assert_array_equal(got[0], want[1])
    np.testing.assert_array_equal(got[1], want[2])
