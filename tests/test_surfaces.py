"""Each TPMS Warp function against an independent NumPy evaluation, plus symmetry properties."""

import math

import numpy as np
import pytest

from scaffold.design.specs import Domain, Grid, Lattice
from scaffold.fields.solid import solid_field

c, s = np.cos, np.sin

NUMPY_SURFACES = {
    "gyroid": lambda x, y, z: s(x) * c(y) + s(y) * c(z) + s(z) * c(x),
    "schwarz-p": lambda x, y, z: c(x) + c(y) + c(z),
    "schwarz-d": lambda x, y, z: c(x) * c(y) * c(z) - s(x) * s(y) * s(z),
    "iwp": lambda x, y, z: (
        2 * (c(x) * c(y) + c(y) * c(z) + c(z) * c(x)) - (c(2 * x) + c(2 * y) + c(2 * z))
    ),
    "neovius": lambda x, y, z: 3 * (c(x) + c(y) + c(z)) + 4 * c(x) * c(y) * c(z),
    "lidinoid": lambda x, y, z: (
        0.5 * (s(2 * x) * c(y) * s(z) + s(2 * y) * c(z) * s(x) + s(2 * z) * c(x) * s(y))
        - 0.5 * (c(2 * x) * c(2 * y) + c(2 * y) * c(2 * z) + c(2 * z) * c(2 * x))
        + 0.15
    ),
    "fischer-koch-s": lambda x, y, z: (
        c(2 * x) * s(y) * c(z) + c(2 * y) * s(z) * c(x) + c(2 * z) * s(x) * c(y)
    ),
    "frd": lambda x, y, z: (
        4 * c(x) * c(y) * c(z) - (c(2 * x) * c(2 * y) + c(2 * y) * c(2 * z) + c(2 * z) * c(2 * x))
    ),
    "rod": lambda x, y, z: 4 * c(2 * x) + 4 * c(2 * y) + 3,
}

CELL = (2.0, 2.5, 3.0)


def _grid_xyz(grid):
    nz, ny, nx = grid.shape
    h = grid.voxel
    z, y, x = np.meshgrid(
        *(grid.origin[a] + h * np.arange(n) for a, n in ((2, nz), (1, ny), (0, nx))), indexing="ij"
    )
    return x, y, z


def _field(surface, kind, level, device, terms=()):
    lattice = Lattice(surface=surface, kind=kind, porosity=0.5, cell_size=CELL, terms=terms)
    domain = Domain.box(6.0, 5.0, 4.0)
    grid = Grid.covering(domain, voxel=0.25)
    return solid_field(lattice, domain, grid, level=level, device=device).numpy(), grid, domain


def _numpy_solid(phi, kind, level, grid, domain):
    x, y, z = _grid_xyz(grid)
    f = phi - level if kind == "network" else np.abs(phi) - level
    half = np.asarray(domain.size) / 2
    d = np.stack(
        [
            np.abs(x - half[0]) - half[0],
            np.abs(y - half[1]) - half[1],
            np.abs(z - half[2]) - half[2],
        ]
    )
    sdf = np.linalg.norm(np.maximum(d, 0), axis=0) + np.minimum(d.max(axis=0), 0)
    out = np.maximum(f, sdf * 2 * math.pi / min(CELL))
    eps = 1e-3 * 2 * math.pi / min(CELL) * grid.voxel
    return np.where(np.abs(out) < eps, eps, out)


@pytest.mark.parametrize("surface", sorted(NUMPY_SURFACES))
@pytest.mark.parametrize("kind", ["network", "sheet"])
def test_surface_matches_numpy(surface, kind, device):
    level = 0.3
    got, grid, domain = _field(surface, kind, level, device)
    x, y, z = _grid_xyz(grid)
    phi = NUMPY_SURFACES[surface](
        2 * np.pi * x / CELL[0], 2 * np.pi * y / CELL[1], 2 * np.pi * z / CELL[2]
    )
    want = _numpy_solid(phi, kind, level, grid, domain)
    np.testing.assert_allclose(got, want, atol=2e-5)


def test_periodic_surface_reproduces_schwarz_p(device):
    """Eq. (10) with three unit terms is exactly Schwarz P."""
    terms = ((1, 1, 0, 0, 1, 0), (1, 0, 1, 0, 1, 0), (1, 0, 0, 1, 1, 0))
    got, _, _ = _field("periodic", "network", 0.2, device, terms=terms)
    want, _, _ = _field("schwarz-p", "network", 0.2, device)
    np.testing.assert_allclose(got, want, atol=2e-5)


def test_periodic_surface_phase_and_wavelength(device):
    """A cos(2 pi h.r/(a lambda) + p): a phase of pi/2 turns cos into -sin."""
    terms = ((2.0, 1, 0, 0, 2.0, math.pi / 2),)
    got, grid, domain = _field("periodic", "network", 0.0, device, terms=terms)
    x, _, _ = _grid_xyz(grid)
    phi = -2.0 * np.sin(2 * np.pi * x / CELL[0] / 2.0)
    np.testing.assert_allclose(got, _numpy_solid(phi, "network", 0.0, grid, domain), atol=5e-5)


@pytest.mark.parametrize("surface", sorted(NUMPY_SURFACES))
def test_periodicity(surface):
    """phi(r + a) = phi(r) for every surface on every axis."""
    rng = np.random.default_rng(0)
    q = rng.uniform(-10, 10, size=(3, 1000))
    f = NUMPY_SURFACES[surface]
    for axis in range(3):
        shifted = q.copy()
        shifted[axis] += 2 * np.pi
        np.testing.assert_allclose(f(*shifted), f(*q), atol=1e-9)


def test_gyroid_and_schwarz_p_symmetries():
    """Gyroid is odd under inversion; Schwarz P is even and invariant under axis swaps."""
    rng = np.random.default_rng(1)
    x, y, z = rng.uniform(-5, 5, size=(3, 500))
    g, p = NUMPY_SURFACES["gyroid"], NUMPY_SURFACES["schwarz-p"]
    np.testing.assert_allclose(g(-x, -y, -z), -g(x, y, z), atol=1e-12)
    np.testing.assert_allclose(p(-x, -y, -z), p(x, y, z), atol=1e-12)
    np.testing.assert_allclose(p(y, z, x), p(x, y, z), atol=1e-12)
    # gyroid is invariant under the cyclic permutation x -> y -> z
    np.testing.assert_allclose(g(y, z, x), g(x, y, z), atol=1e-12)


def test_every_surface_but_the_periodic_one_is_separable():
    """The CPU's row sweep reads a separable surface's x terms from a column table; a surface
    without its ``combine`` form would silently take the slower per-node path."""
    from kernels.surfaces import SEPARABLE, SURFACES

    assert set(SEPARABLE) == set(SURFACES) - {"periodic"}
    assert set(SEPARABLE) == set(NUMPY_SURFACES)
