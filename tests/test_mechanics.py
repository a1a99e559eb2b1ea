"""Mechanical check: linear elasticity on voxels against known answers.

Exact answers: a solid block (uniaxial stress), layers in series and in parallel (Reuss and Voigt,
exact for trilinear elements when the layers follow voxel faces), the isotropic stiffness of a
solid periodic cell; a nested mesh-refinement study (minimum potential energy makes the modulus
fall monotonically); the Gibson-Ashby open-cell law for the gyroid network; other solvers
(the matrix-free default and the assembled matrix's SciPy, PyAMG and Warp CGs against each
other); a second voxeliser check (analytic volumes). The matrix-free operator itself is tested
in ``test_mechanics_voxel_fe.py``.
"""

import json

import numpy as np
import pytest

from kernels.mechanics import hooke_stress, von_mises
from scaffold.mechanics.elasticity import (
    check_load_path,
    compress,
    hex_mesh,
    homogenize,
    percolation,
    periodic_pieces,
)
from scaffold.mechanics.materials import MATERIALS, Material, parse_material
from scaffold.mechanics.model import VoxelModel, coarsen, voxelize_mesh, voxelize_unit_cell
from scaffold.runtime.device import warp

E_S = 1000.0
SOLID = Material(name="test", youngs_modulus_mpa=E_S, poisson_ratio=0.3)
NU0 = Material(name="test nu=0", youngs_modulus_mpa=E_S, poisson_ratio=0.0)
wp = warp()


def block(shape=(8, 6, 5), voxel=0.25, **kw):
    return VoxelModel(solid=np.ones(shape, bool), voxel=voxel, **kw)


# ---------------------------------------------------------------- materials


def test_named_materials_case_insensitive_and_sourced():
    ti = parse_material("ti6al4v")
    assert ti is MATERIALS["ti6al4v"]
    assert ti.youngs_modulus_mpa == pytest.approx(113.8e3)
    assert all(m.source for m in MATERIALS.values())


def test_lame_parameters_match_textbook_relations():
    m = parse_material("E=110e3,nu=0.3")
    lam, mu = m.lame_mpa
    # E = mu (3 lambda + 2 mu) / (lambda + mu), nu = lambda / (2 (lambda + mu))
    assert mu * (3 * lam + 2 * mu) / (lam + mu) == pytest.approx(110e3)
    assert lam / (2 * (lam + mu)) == pytest.approx(0.3)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("unobtainium", "valid: Ti6Al4V, PCL, alginate"),
        ("E=-5,nu=0.3", "is not a material's"),
        ("E=1e12,nu=0.3", "is not a material's"),
        ("E=100,nu=0.5", "outside (-1, 0.49]"),
        ("E=100,nu=-1", "outside (-1, 0.49]"),
        ("E=abc", "must be a number"),
        ("nu=0.3", "E=<MPa> is missing"),
        ("E=1e3,rho=2", "expected E=<MPa>,nu=<ratio>"),
    ],
)
def test_bad_materials_are_refused_clearly(spec, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_material(spec)


@wp.kernel
def _stress_probe(
    strain: wp.array[wp.mat33d], lame: wp.vec2d, stress: wp.array[wp.mat33d], vm: wp.array[float]
):
    i = wp.tid()
    sigma = hooke_stress(strain[i], lame)
    stress[i] = sigma
    vm[i] = float(von_mises(sigma))


def test_hooke_and_von_mises_match_numpy(device):
    rng = np.random.default_rng(3)
    eps = rng.normal(size=(50, 3, 3)) * 1e-3
    eps = 0.5 * (eps + eps.transpose(0, 2, 1))
    lam, mu = SOLID.lame_mpa
    stress = wp.zeros(50, dtype=wp.mat33d, device=device)
    vm = wp.zeros(50, dtype=float, device=device)
    wp.launch(
        _stress_probe,
        dim=50,
        inputs=[wp.array(eps, dtype=wp.mat33d, device=device), wp.vec2d(lam, mu)],
        outputs=[stress, vm],
        device=device,
    )
    ref = 2 * mu * eps + lam * np.trace(eps, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    s = ref
    # von Mises from the principal-stress-free formula
    ref_vm = np.sqrt(
        0.5
        * (
            (s[:, 0, 0] - s[:, 1, 1]) ** 2
            + (s[:, 1, 1] - s[:, 2, 2]) ** 2
            + (s[:, 2, 2] - s[:, 0, 0]) ** 2
        )
        + 3 * (s[:, 0, 1] ** 2 + s[:, 1, 2] ** 2 + s[:, 0, 2] ** 2)
    )
    np.testing.assert_allclose(stress.numpy(), ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(vm.numpy(), ref_vm, rtol=1e-5)


# ---------------------------------------------------------------- exact answers


@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test_solid_block_gives_the_solid_modulus(device, axis):
    model = block()
    r = compress(model, SOLID, axis=axis, strain=0.01, device=device)
    np.testing.assert_allclose(r.youngs_modulus_mpa, E_S, rtol=1e-6)
    a = "xyz".index(axis)
    section = np.prod(model.size_mm) / model.size_mm[a]
    np.testing.assert_allclose(r.reaction_force_n, E_S * 0.01 * section, rtol=1e-6)
    # uniaxial stress: von Mises = |sigma| = E strain everywhere; energy = F delta / 2
    np.testing.assert_allclose(r.von_mises_mpa, E_S * 0.01, rtol=1e-5)
    delta = 0.01 * model.size_mm[a]
    np.testing.assert_allclose(r.strain_energy_mj, 0.5 * r.reaction_force_n * delta, rtol=1e-6)
    assert r.relative_density == 1.0


def test_solid_block_contracts_by_poisson_ratio():
    model = block()
    r = compress(model, SOLID, axis="z", strain=0.01)
    pos, u = r.mesh.positions, r.displacement_mm
    lx = model.size_mm[0]
    right, left = np.isclose(pos[:, 0], lx), np.isclose(pos[:, 0], 0.0)
    widening = u[right, 0].mean() - u[left, 0].mean()
    np.testing.assert_allclose(widening, 0.3 * 0.01 * lx, rtol=1e-5)


def test_tension_is_compression_mirrored():
    c = compress(block(), SOLID, axis="y", load="compression")
    t = compress(block(), SOLID, axis="y", load="tension")
    np.testing.assert_allclose(t.youngs_modulus_mpa, c.youngs_modulus_mpa, rtol=1e-6)
    np.testing.assert_allclose(t.displacement_mm, -c.displacement_mm, atol=1e-9)


def _layers(axis_of_layers: int, soft_fraction: float, n: int = 8):
    shape = [4, 4, 4]
    shape[2 - axis_of_layers] = n  # array axes are [z, y, x]
    k = np.ones(shape)
    cut = int(round(soft_fraction * n))
    index = [slice(None)] * 3
    index[2 - axis_of_layers] = slice(0, cut)
    k[tuple(index)] = 0.1
    return VoxelModel(solid=np.ones(shape, bool), voxel=0.5, stiffness=k), cut / n


def test_layers_in_series_give_the_reuss_bound(device):
    model, f = _layers(2, 0.5)  # layers normal to z, loaded along z
    r = compress(model, NU0, axis="z", device=device)
    reuss = 1.0 / (f / (0.1 * E_S) + (1 - f) / E_S)
    np.testing.assert_allclose(r.youngs_modulus_mpa, reuss, rtol=1e-6)


@pytest.mark.parametrize("material", [NU0, SOLID], ids=["nu=0", "nu=0.3"])
def test_layers_in_parallel_give_the_voigt_bound(material):
    model, f = _layers(0, 0.25)  # layers normal to x, loaded along z
    r = compress(model, material, axis="z")
    np.testing.assert_allclose(r.youngs_modulus_mpa, f * 0.1 * E_S + (1 - f) * E_S, rtol=1e-6)


def test_periodic_solid_cell_has_the_isotropic_stiffness(device):
    h = homogenize(block((4, 4, 4), periodic=True), SOLID, device=device)
    lam, mu = SOLID.lame_mpa
    expected = np.zeros((6, 6))
    expected[:3, :3] = lam
    expected[range(3), range(3)] = lam + 2 * mu
    expected[range(3, 6), range(3, 6)] = mu
    np.testing.assert_allclose(h.stiffness_mpa, expected, atol=1e-6 * E_S)
    c = h.engineering_constants()
    np.testing.assert_allclose([c["E_x_mpa"], c["nu_xy"], c["G_xy_mpa"]], [E_S, 0.3, mu])


def test_periodic_laminate_gives_reuss_across_and_voigt_along():
    model, f = _layers(2, 0.5)
    periodic = VoxelModel(
        solid=model.solid, voxel=model.voxel, stiffness=model.stiffness, periodic=True
    )
    c = homogenize(periodic, NU0).engineering_constants()
    np.testing.assert_allclose(c["E_z_mpa"], 1 / (f / (0.1 * E_S) + (1 - f) / E_S), rtol=1e-6)
    np.testing.assert_allclose(c["E_x_mpa"], f * 0.1 * E_S + (1 - f) * E_S, rtol=1e-6)


# ---------------------------------------------------------------- convergence and solvers


def _stepped_bar(r: int) -> VoxelModel:
    """A 2 x 2 x 2 mm block under a 1 x 1 x 2 mm column, r voxels per mm (nested meshes)."""
    s = np.zeros((4 * r, 2 * r, 2 * r), bool)
    s[: 2 * r] = True
    s[2 * r :, :r, :r] = True
    return VoxelModel(solid=s, voxel=1.0 / r)


def test_mesh_refinement_converges_monotonically():
    moduli = [compress(_stepped_bar(r), SOLID, axis="z").youngs_modulus_mpa for r in (1, 2, 4)]
    # nested trilinear spaces, prescribed displacement: the energy (so E) can only fall
    assert moduli[0] > moduli[1] > moduli[2]
    d1, d2 = moduli[0] - moduli[1], moduli[1] - moduli[2]
    assert d2 / d1 < 0.6  # the error shrinks with h (a re-entrant corner slows it below h^2)
    # Reuss-type bracket: the column alone (E/4 of the box section) and the block alone
    assert E_S / 4 < moduli[2] < E_S


def test_assembled_and_matrix_free_solvers_agree():
    """The assembled warp.fem matrix (three solvers) and the matrix-free operator (two) solve
    the same equations: the same modulus to 1e-7 and the same stress field."""
    lattice_model = _gyroid_cell(12, porosity=0.65)
    column = VoxelModel(solid=lattice_model.solid, voxel=1 / 12)
    a = compress(column, SOLID, axis="z", solver="scipy-cg", tol=1e-10)
    runs = {}
    for other in ("warp-cg", "amg-cg", "mg-cg", "jacobi-cg"):
        b = runs[other] = compress(column, SOLID, axis="z", solver=other, tol=1e-10)
        assert b.solver == other
        np.testing.assert_allclose(a.youngs_modulus_mpa, b.youngs_modulus_mpa, rtol=1e-7)
        np.testing.assert_allclose(a.strain_energy_mj, b.strain_energy_mj, rtol=1e-7)
        np.testing.assert_allclose(a.von_mises_mpa, b.von_mises_mpa, rtol=1e-5, atol=1e-6 * E_S)
        np.testing.assert_allclose(a.displacement_mm, b.displacement_mm, atol=1e-8 * 0.01)
    # the multigrid preconditioners earn their setup
    assert runs["amg-cg"].iterations < a.iterations / 3
    assert runs["mg-cg"].iterations < runs["jacobi-cg"].iterations / 3


# ---------------------------------------------------------------- TPMS


def _gyroid_cell(n, porosity):
    from scaffold.design.specs import Lattice

    lattice = Lattice(surface="gyroid", kind="network", porosity=porosity, cell_size=1.0)
    return voxelize_unit_cell(lattice, voxels_per_cell=n)


def test_unit_cell_meets_the_target_porosity():
    model = _gyroid_cell(12, porosity=0.7)
    assert model.shape == (12, 12, 12)
    assert abs(model.relative_density - 0.3) <= 0.005
    assert periodic_pieces(model.solid) == 1


def test_gyroid_network_follows_the_gibson_ashby_open_cell_law():
    """Gibson & Ashby (Cellular Solids, 2nd ed. 1997, eq. 5.6): bending-dominated open cells
    have E/Es = C rho^2 with C ~ 1. Homogenised gyroid-network cells at 12 voxels per cell give
    n = 2.2 and C = 0.97 (16 voxels: 2.11 and 0.89; 24: 2.22, 0.97 -- the voxel discretisation
    moves n by about 0.1 and C by about 10%, see bench/RESULTS.md)."""
    from scaffold.mechanics.curve import modulus_curve

    curve = modulus_curve(
        "gyroid", "network", porosities=[0.5, 0.6, 0.7, 0.8], voxels_per_cell=12, material=SOLID
    )
    assert abs(curve.exponent - 2.0) < 0.35
    assert abs(curve.constant - 1.0) < 0.2
    assert curve.r_squared > 0.99
    np.testing.assert_allclose(curve.relative_density, [0.5, 0.4, 0.3, 0.2], atol=0.005)
    # the gyroid is cubic: E_x = E_y = E_z up to voxel noise
    assert (curve.anisotropy < 0.05).all()


def test_grid_shifts_are_deterministic_and_inside_one_voxel():
    from scaffold.mechanics.elasticity import grid_shifts

    assert grid_shifts(1) == [(0.0, 0.0, 0.0)]
    shifts = np.array(grid_shifts(8))
    assert shifts.shape == (8, 3)
    assert ((shifts > 0) & (shifts < 1)).all()
    # evenly spread: every half of the voxel along every axis holds 3 to 5 of the 8
    assert (((shifts < 0.5).sum(axis=0) >= 3) & ((shifts < 0.5).sum(axis=0) <= 5)).all()
    assert len({tuple(s) for s in shifts.round(6)}) == 8
    np.testing.assert_array_equal(shifts, np.array(grid_shifts(8)))
    with pytest.raises(ValueError, match="whole number >= 1"):
        grid_shifts(0)


def test_shifted_grid_is_still_one_period_at_the_target_porosity():
    from scaffold.design.specs import Lattice

    lattice = Lattice(surface="gyroid", kind="network", porosity=0.7, cell_size=1.0)
    plain = voxelize_unit_cell(lattice, voxels_per_cell=12)
    moved = voxelize_unit_cell(lattice, voxels_per_cell=12, shift=(0.5, 0.25, 0.75))
    assert moved.shape == plain.shape
    assert abs(moved.relative_density - 0.3) <= 0.005
    assert (moved.solid != plain.solid).any()
    assert percolation(moved.solid) == (True, True, True)
    with pytest.raises(ValueError, match=r"3 fractions of a voxel in \[0, 1\)"):
        voxelize_unit_cell(lattice, voxels_per_cell=12, shift=(1.0, 0, 0))


def test_averaging_shifted_grids_removes_most_of_the_voxel_scatter():
    """On one grid the gyroid-network cell's modulus jumps by 12 % between 16 and 20 voxels per
    cell (the staircase at the struts' joints changes with where the grid falls); the mean of 8
    shifted grids agrees to 2 % from 12 to 20 voxels per cell, which is the discretisation error
    the docs state (bench/RESULTS.md, table 3a)."""
    from scaffold.design.specs import Lattice
    from scaffold.mechanics.elasticity import homogenize_lattice

    lattice = Lattice(surface="gyroid", kind="network", porosity=0.7, cell_size=1.0)

    def modulus(n, grids):
        h = homogenize_lattice(lattice, SOLID, voxels_per_cell=n, grids=grids)
        assert h.grids == grids
        return np.mean([h.engineering_constants()[f"E_{a}_mpa"] for a in "xyz"]) / E_S

    single = [modulus(n, 1) for n in (16, 20)]
    assert abs(single[0] / single[1] - 1) > 0.08
    averaged = np.array([modulus(n, 8) for n in (12, 16, 20)])
    assert np.ptp(averaged) / averaged.mean() < 0.02
    assert 0.064 < averaged.mean() < 0.070


def hashin_shtrikman_bulk_upper(material, rho):
    """Hashin & Shtrikman (1963, J. Mech. Phys. Solids 11:127) upper bound on the bulk modulus of
    a solid of volume fraction ``rho`` with voids."""
    lam, g = material.lame_mpa
    k = lam + 2 * g / 3
    return k + (1 - rho) / (-1 / k + rho / (k + 4 * g / 3))


@pytest.mark.parametrize("surface", ["gyroid", "schwarz-d"])
def test_sheet_solids_are_stiffer_than_network_solids_and_respect_hashin_shtrikman(surface):
    """Kapfer et al. (2011, Biomaterials 32:6875) found by finite elements that sheet solids of
    these minimal surfaces are stiffer than their network solids over a wide range of volume
    fractions; both must stay below the Hashin-Shtrikman bulk bound, which thin sheets of
    minimal surfaces of even thickness approach (Zhang & Liu 2025, ACM TOG 44(4)). At relative
    density 0.2 the sheet is 2.3-2.5x the network in E and reaches 0.81 (gyroid) and 0.67
    (diamond; a level-set sheet's thickness is uneven) of the bound in bulk modulus, the
    network 0.52 and 0.45."""
    from scaffold.design.specs import Lattice
    from scaffold.mechanics.elasticity import homogenize_lattice

    out = {}
    for kind in ("sheet", "network"):
        lattice = Lattice(surface=surface, kind=kind, porosity=0.8, cell_size=1.0)
        h = homogenize_lattice(lattice, SOLID, voxels_per_cell=20, grids=2)
        c, C = h.engineering_constants(), h.stiffness_mpa
        bulk = (np.trace(C[:3, :3]) + 2 * (C[0, 1] + C[0, 2] + C[1, 2])) / 9
        bound = hashin_shtrikman_bulk_upper(SOLID, h.relative_density)
        out[kind] = (np.mean([c[f"E_{a}_mpa"] for a in "xyz"]), bulk / bound)
    assert out["sheet"][0] > 2.0 * out["network"][0]
    assert 0.6 < out["sheet"][1] < 1.0
    assert 0.3 < out["network"][1] < 0.65
    assert out["sheet"][1] > 1.2 * out["network"][1]


def _compliance_tensor(stiffness_voigt):
    """(3, 3, 3, 3) compliance from a (6, 6) Voigt stiffness with engineering shear strains."""
    pairs = [(0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1)]
    s6 = np.linalg.inv(stiffness_voigt)
    s = np.zeros((3, 3, 3, 3))
    for a, (i, j) in enumerate(pairs):
        for b, (k, l) in enumerate(pairs):
            f = (1.0 if a < 3 else 0.5) * (1.0 if b < 3 else 0.5)
            for p, q in ((i, j), (j, i)):
                for r, t in ((k, l), (l, k)):
                    s[p, q, r, t] = s6[a, b] * f
    return s


def _poisson(s, load, lateral):
    n, m = (np.asarray(v, float) / np.linalg.norm(v) for v in (load, lateral))
    return -np.einsum("ijkl,i,j,k,l", s, m, m, n, n) / np.einsum("ijkl,i,j,k,l", s, n, n, n, n)


def test_gyroid_sheet_poisson_ratio_against_devalk_and_lakes_2021():
    """DeValk & Lakes (2021, "Poisson's ratio and modulus of gyroid lattices", physica status
    solidi (b)) measured a Poisson's ratio of 0.34 +- 0.06 on printed gyroid surface (sheet)
    lattices, independent of direction, specimen size and chirality. A ratio of strains is far
    less sensitive to the printing than a modulus. The homogenised sheet gyroid (relative density
    0.2, 20 voxels per cell, 2 grids; solid nu = 0.35, a printing polymer's) gives 0.32 along a
    cube axis (0.33 at 32 voxels per cell) and 0.28-0.35 over five load / lateral direction
    pairs, mean 0.32: inside their band, the [110] / [1-10] pair at its lower edge
    (bench/RESULTS.md)."""
    from scaffold.design.specs import Lattice
    from scaffold.mechanics.elasticity import homogenize_lattice

    polymer = Material(name="polymer", youngs_modulus_mpa=2000.0, poisson_ratio=0.35)
    lattice = Lattice(surface="gyroid", kind="sheet", porosity=0.8, cell_size=1.0)
    h = homogenize_lattice(lattice, polymer, voxels_per_cell=20, grids=2)
    s = _compliance_tensor(h.stiffness_mpa)
    # the tensor rotation agrees with the engineering constants on the cube axes
    assert _poisson(s, [1, 0, 0], [0, 1, 0]) == pytest.approx(h.engineering_constants()["nu_xy"])
    pairs = {
        "[100]/[010]": ([1, 0, 0], [0, 1, 0]),
        "[110]/[1-10]": ([1, 1, 0], [1, -1, 0]),
        "[110]/[001]": ([1, 1, 0], [0, 0, 1]),
        "[111]/[1-10]": ([1, 1, 1], [1, -1, 0]),
        "[111]/[11-2]": ([1, 1, 1], [1, 1, -2]),
    }
    nu = np.array([_poisson(s, *v) for v in pairs.values()])
    low, high = 0.34 - 0.06, 0.34 + 0.06
    assert low <= nu[0] <= high and low <= nu.mean() <= high
    # the spread over directions is no wider than their band
    assert np.ptp(nu) < high - low
    assert (nu > low - 0.01).all() and (nu < high).all()


MASKERY_2018 = {"gyroid": 0.060, "schwarz-d": 0.059}
"""E*/E_s of network gyroid and diamond lattices at relative density 0.3, compression tests on
laser-sintered PA2200: Maskery et al. 2018, Polymer 152:62-71, Table 3 (as quoted in the
public voxlat repository; not checked against the paper here)."""


@pytest.mark.parametrize("surface", sorted(MASKERY_2018))
def test_network_tpms_at_density_0_3_against_maskery_2018(surface):
    """Ideal cells, homogenised (16 voxels per cell, mean of 8 shifted grids: +-1-2 %
    discretisation), are 13 % (gyroid, 0.068) and 10 % (diamond, 0.065) stiffer than Maskery's
    as-built lattices. The gap is larger than the discretisation error: it is the difference
    between ideal geometry and laser-sintered parts (porosity and rough, partly fused surfaces
    of the struts), in the direction expected, and it is stated as such in docs/mechanics.md."""
    from scaffold.design.specs import Lattice
    from scaffold.mechanics.elasticity import homogenize_lattice

    lattice = Lattice(surface=surface, kind="network", porosity=0.7, cell_size=1.0)
    h = homogenize_lattice(lattice, SOLID, voxels_per_cell=16, grids=8)
    assert h.relative_density == pytest.approx(0.3, abs=0.002)
    e = np.mean([h.engineering_constants()[f"E_{a}_mpa"] for a in "xyz"]) / E_S
    assert 1.05 <= e / MASKERY_2018[surface] <= 1.20


# ---------------------------------------------------------------- bad designs


def test_floating_island_is_refused_or_dropped():
    solid = np.zeros((8, 6, 6), bool)
    solid[:, :2, :2] = True  # a column through the box
    solid[3:5, 4:, 4:] = True  # a loose cube
    model = VoxelModel(solid=solid, voxel=0.5)
    with pytest.raises(ValueError, match="disconnected: 1 floating solid piece"):
        compress(model, SOLID, axis="z")
    dropped = compress(model, SOLID, axis="z", drop_islands=True)
    # the column carries E_s over a quarter... of its 2x2 of the 6x6 section
    np.testing.assert_allclose(dropped.youngs_modulus_mpa, E_S * 4 / 36, rtol=1e-6)


def test_no_material_path_along_the_axis_is_refused():
    solid = np.zeros((8, 6, 6), bool)
    solid[:4] = True  # a slab in the lower half: spans x and y, not z
    model = VoxelModel(solid=solid, voxel=0.5)
    with pytest.raises(ValueError, match="no material path along z"):
        compress(model, SOLID, axis="z")
    assert check_load_path(model, "x") is model.solid


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"axis": "w"}, "unknown load axis 'w'; valid: x, y, z"),
        ({"strain": 0.5}, "at most 0.05"),
        ({"strain": -0.01}, "small positive number"),
        ({"load": "shear"}, "unknown load 'shear'; valid: compression, tension"),
        (
            {"solver": "lu"},
            "unknown solver 'lu'; valid: mg-cg, jacobi-cg, warp-cg, scipy-cg, amg-cg",
        ),
    ],
)
def test_bad_load_options_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        compress(block((4, 4, 4)), SOLID, **kwargs)


def test_bad_voxel_models_are_refused():
    with pytest.raises(ValueError, match="no solid voxel"):
        VoxelModel(solid=np.zeros((4, 4, 4), bool), voxel=0.1)
    with pytest.raises(ValueError, match="3-D"):
        VoxelModel(solid=np.ones((4, 4), bool), voxel=0.1)
    with pytest.raises(ValueError, match="positive length"):
        VoxelModel(solid=np.ones((4, 4, 4), bool), voxel=0)
    with pytest.raises(ValueError, match="booleans"):
        VoxelModel(solid=np.full((4, 4, 4), 0.5), voxel=0.1)


def test_disconnected_periodic_cell_is_refused():
    solid = np.zeros((6, 6, 6), bool)
    solid[1:3, 1:3, 1:3] = True  # a cube floating inside the cell
    solid[4:, 4:, 4:] = True  # and a second one
    with pytest.raises(ValueError, match="separate pieces"):
        homogenize(VoxelModel(solid=solid, voxel=0.5, periodic=True), SOLID)
    solid[4:, 4:, 4:] = False
    with pytest.raises(ValueError, match="neighbour cell along x, y, z"):
        homogenize(VoxelModel(solid=solid, voxel=0.5, periodic=True), SOLID)
    # a rod along z with an arm along x across the periodic faces: one piece, open along y
    rod = np.zeros((6, 6, 6), bool)
    rod[:, 2:4, 2:4] = True
    rod[0:2, 2:4, :] = True
    assert periodic_pieces(rod) == 1
    assert percolation(rod) == (True, False, True)


# ---------------------------------------------------------------- voxel models


def test_hex_mesh_shares_nodes_between_neighbours():
    m = hex_mesh(block((2, 3, 4), voxel=0.5))
    assert m.hexes.shape == (24, 8)
    assert len(m.positions) == 3 * 4 * 5
    # first corner at the voxel's low corner, VTK order: +x, +x+y, +y, then the top face
    np.testing.assert_allclose(
        m.positions[m.hexes[0]][[0, 1, 2, 3, 4]] / 0.5,
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1]],
    )


def test_voxelize_mesh_box_and_sphere(device):
    import trimesh

    box = trimesh.creation.box(extents=(2.0, 3.0, 4.0))
    m = voxelize_mesh(box.vertices, box.faces, voxel=0.25, device=device)
    assert m.shape == (16, 12, 8) and m.solid.all()
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=2.0)
    s = voxelize_mesh(sphere.vertices, sphere.faces, voxel=0.1, device=device)
    np.testing.assert_allclose(s.solid_volume_mm3, sphere.volume, rtol=0.01)


def test_coarsen_keeps_blocks_at_least_half_solid():
    solid = np.zeros((4, 4, 4), bool)
    solid[:2, :2, :2] = True
    solid[2:, 2:, 2:] = True
    solid[2, 2, 2] = False  # 7/8 of the second block
    solid[0, 2, 0] = True  # 1/8 of another
    c = coarsen(VoxelModel(solid=solid, voxel=0.1), 2)
    assert c.voxel == pytest.approx(0.2)
    assert c.solid.sum() == 2 and c.solid[0, 0, 0] and c.solid[1, 1, 1]


# ---------------------------------------------------------------- command line


def _run(argv):
    from scaffold.cli import main

    return main(["mechanics", *argv])


def test_cli_on_a_voxel_volume_writes_report_vtu_and_png(tmp_path, capsys):
    import meshio

    np.save(tmp_path / "v.npy", np.ones((8, 4, 4), bool))
    report, vtu, png = tmp_path / "r.json", tmp_path / "s.vtu", tmp_path / "s.png"
    rc = _run(
        [
            str(tmp_path / "v.npy"),
            "--voxel",
            "0.5",
            "--material",
            "E=2000,nu=0.25",
            "--load",
            "compression:z",
            "--all-axes",
            "--report",
            str(report),
            "--vtu",
            str(vtu),
            "--png",
            str(png),
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "E = 2,000.0 MPa" in out
    r = json.loads(report.read_text())
    for key in ("youngs_modulus_mpa", "relative_density", "von_mises_max_mpa", "reaction_force_n"):
        assert key in r
    np.testing.assert_allclose(r["youngs_modulus_mpa"], 2000.0, rtol=1e-6)
    np.testing.assert_allclose(r["reaction_force_n"], 2000.0 * 0.01 * 4.0, rtol=1e-6)
    np.testing.assert_allclose(
        list(r["all_axes"]["youngs_modulus_mpa"].values()), 2000.0, rtol=1e-6
    )
    back = meshio.read(vtu)
    assert back.cells_dict["hexahedron"].shape == (128, 8)
    np.testing.assert_allclose(back.cell_data["von_mises_mpa"][0], 20.0, rtol=1e-5)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _write_gyroid_report(path):
    """A generate report's design part: gyroid network, 1.5 mm cells, 3 mm box, porosity 0.7."""
    design = {
        "surface": "gyroid",
        "kind": "network",
        "cell_size_mm": [1.5, 1.5, 1.5],
        "domain": {"shape": "box", "size_mm": [3.0, 3.0, 3.0]},
        "porosity_target": 0.7,
    }
    path.write_text(json.dumps(design))


def test_cli_rebuilds_a_generate_report(tmp_path, capsys):
    _write_gyroid_report(tmp_path / "g.json")
    rc = _run([str(tmp_path / "g.json"), "--voxel", "0.125", "--json", "--material", "PCL"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert abs(r["relative_density"] - 0.3) <= 0.006
    assert r["model"]["shape_zyx"] == [24, 24, 24]
    # a 2 x 2 x 2-cell sample of a bending-dominated lattice: well below Voigt (rho Es)
    assert 0.01 * 330 < r["youngs_modulus_mpa"] < 0.3 * 330
    assert r["von_mises_max_mpa"] > r["von_mises_p99_mpa"] > r["von_mises_p50_mpa"] > 0


def test_cli_periodic_report_cell_averages_shifted_grids(tmp_path, capsys):
    from scaffold.design.specs import Lattice
    from scaffold.mechanics.elasticity import homogenize_lattice

    _write_gyroid_report(tmp_path / "g.json")
    argv = [str(tmp_path / "g.json"), "--periodic", "--voxel", "0.125", "--material", "PCL"]
    assert _run([*argv, "--grids", "3", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["voxel_grids"]["count"] == 3 and r["voxel_grids"]["modulus_spread"] > 0
    lattice = Lattice(surface="gyroid", kind="network", porosity=0.7, cell_size=1.5)
    ref = homogenize_lattice(lattice, MATERIALS["pcl"], voxels_per_cell=12, grids=3)
    np.testing.assert_allclose(r["homogenized"]["stiffness_mpa"], ref.stiffness_mpa, rtol=1e-6)
    assert _run([*argv]) == 0
    assert "mean of" not in capsys.readouterr().out
    assert _run([*argv, "--grids", "3"]) == 0
    assert "mean of 3 shifted voxel grids" in capsys.readouterr().out


def test_coarse_voxel_warns_and_too_coarse_is_refused():
    from scaffold.design.specs import Domain, Lattice
    from scaffold.mechanics.model import voxelize_design

    lattice = Lattice(surface="gyroid", kind="network", porosity=0.7, cell_size=2.0)
    with pytest.warns(UserWarning, match="8.0 voxels per cell"):
        voxelize_design(lattice, Domain.box(4, 4, 4), voxel=0.25)
    with pytest.raises(ValueError, match="at least 6 are needed"):
        voxelize_design(lattice, Domain.box(4, 4, 4), voxel=0.5)


def test_cli_on_a_closed_stl(tmp_path, capsys):
    import trimesh

    path = tmp_path / "bar.stl"
    trimesh.creation.box(extents=(2.0, 2.0, 4.0)).export(path)
    rc = _run([str(path), "--voxel", "0.5", "--material", "E=500,nu=0.2", "--json"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(r["youngs_modulus_mpa"], 500.0, rtol=1e-6)
    assert r["model"]["shape_zyx"] == [8, 4, 4]


def test_cli_periodic_cell_prints_orthotropic_constants(tmp_path, capsys):
    np.save(tmp_path / "cell.npy", np.ones((4, 4, 4), bool))
    rc = _run(
        [
            str(tmp_path / "cell.npy"),
            "--voxel",
            "0.25",
            "--periodic",
            "--json",
            "--material",
            "E=1000,nu=0.3",
        ]
    )
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(r["youngs_modulus_mpa"], 1000.0, rtol=1e-9)
    np.testing.assert_allclose(r["homogenized"]["nu_xy"], 0.3, rtol=1e-9)
    np.testing.assert_allclose(r["homogenized"]["G_xy_mpa"], 1000.0 / 2.6, rtol=1e-9)


def test_cli_curve_prints_fit_and_plots(tmp_path, capsys):
    png, report = tmp_path / "c.png", tmp_path / "c.json"
    rc = _run(
        [
            "--curve",
            "gyroid",
            "--kind",
            "network",
            "--porosities",
            "0.55",
            "0.75",
            "--voxels-per-cell",
            "8",
            "--png",
            str(png),
            "--report",
            str(report),
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "Gibson-Ashby fit: E/Es =" in out
    r = json.loads(report.read_text())
    assert len(r["points"]) == 2 and r["gibson_ashby"]["exponent"] > 1.5
    assert r["grids"] == 1
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_cli_curve_averages_shifted_grids(tmp_path, capsys):
    report = tmp_path / "c.json"
    argv = ["--curve", "gyroid", "--porosities", "0.6", "0.7", "--voxels-per-cell", "12"]
    assert _run([*argv, "--grids", "2", "--report", str(report)]) == 0
    assert "each the mean of 2 shifted grids" in capsys.readouterr().out
    two = json.loads(report.read_text())
    assert two["grids"] == 2
    assert _run([*argv, "--report", str(report), "-q"]) == 0
    one = json.loads(report.read_text())
    # a different staircase, the same lattice: the moduli move by a few percent, not more
    e1, e2 = ([p["relative_modulus"] for p in r["points"]] for r in (one, two))
    assert e1 != e2
    np.testing.assert_allclose(e2, e1, rtol=0.15)
    assert _run([*argv, "--grids", "0"]) == 2
    assert "number of voxel grids must be a whole number >= 1, got 0" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--material", "kryptonite"], "unknown material 'kryptonite'; valid: Ti6Al4V"),
        (["--material", "E=0,nu=0.3"], "is not a material's"),
        (["--load", "compression:q"], "expected KIND:AXIS"),
        (["--vtu", "OUT.txt"], "must end in .vtu"),
        (["--grids", "4"], "--grids averages periodic unit cells: use it with --curve"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line_and_no_file(tmp_path, capsys, argv, message):
    np.save(tmp_path / "v.npy", np.ones((4, 4, 4), bool))
    report = tmp_path / "r.json"
    argv = [a.replace("OUT", str(tmp_path / "out")) for a in argv]
    rc = _run([str(tmp_path / "v.npy"), "--voxel", "0.5", "--report", str(report), *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not report.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["v.npy"]


def test_cli_disconnected_design_exits_2(tmp_path, capsys):
    solid = np.zeros((8, 6, 6), bool)
    solid[:, :2, :2] = True
    solid[3:5, 4:, 4:] = True
    np.save(tmp_path / "v.npy", solid)
    rc = _run([str(tmp_path / "v.npy"), "--voxel", "0.5", "--report", str(tmp_path / "r.json")])
    assert rc == 2
    assert "floating solid piece" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()
